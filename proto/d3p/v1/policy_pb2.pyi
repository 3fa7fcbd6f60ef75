from collections.abc import Iterable as _Iterable
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar

from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper

DESCRIPTOR: _descriptor.FileDescriptor

class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_UNSPECIFIED: _ClassVar[DType]
    DTYPE_FLOAT32: _ClassVar[DType]
    DTYPE_FLOAT64: _ClassVar[DType]

class Mode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MODE_UNSPECIFIED: _ClassVar[Mode]
    MODE_D3P: _ClassVar[Mode]
    MODE_FIXED: _ClassVar[Mode]

DTYPE_UNSPECIFIED: DType
DTYPE_FLOAT32: DType
DTYPE_FLOAT64: DType
MODE_UNSPECIFIED: Mode
MODE_D3P: Mode
MODE_FIXED: Mode

class Tensor(_message.Message):
    __slots__ = ("name", "shape", "dtype", "data")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    name: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: DType
    data: bytes
    def __init__(
        self, name: str | None = ..., shape: _Iterable[int] | None = ..., dtype: DType | str | None = ..., data: bytes | None = ...
    ) -> None: ...

class ActOptions(_message.Message):
    __slots__ = ("policy", "mode", "steps", "max_nfe", "min_nfe", "seed", "request_id")
    POLICY_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    MAX_NFE_FIELD_NUMBER: _ClassVar[int]
    MIN_NFE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    policy: str
    mode: Mode
    steps: int
    max_nfe: int
    min_nfe: int
    seed: int
    request_id: str
    def __init__(
        self,
        policy: str | None = ...,
        mode: Mode | str | None = ...,
        steps: int | None = ...,
        max_nfe: int | None = ...,
        min_nfe: int | None = ...,
        seed: int | None = ...,
        request_id: str | None = ...,
    ) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("observation", "options")
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    observation: _containers.RepeatedCompositeFieldContainer[Tensor]
    options: ActOptions
    def __init__(self, observation: _Iterable[Tensor | _Mapping] | None = ..., options: ActOptions | _Mapping | None = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue_ms", "compute_ms", "total_ms")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    compute_ms: float
    total_ms: float
    def __init__(self, queue_ms: float | None = ..., compute_ms: float | None = ..., total_ms: float | None = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("actions", "nfe", "levels", "timing", "policy", "checkpoint_digest", "request_id", "act_steps", "mode")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    NFE_FIELD_NUMBER: _ClassVar[int]
    LEVELS_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    POLICY_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_DIGEST_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    ACT_STEPS_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    actions: Tensor
    nfe: int
    levels: _containers.RepeatedScalarFieldContainer[int]
    timing: Timing
    policy: str
    checkpoint_digest: str
    request_id: str
    act_steps: int
    mode: Mode
    def __init__(
        self,
        actions: Tensor | _Mapping | None = ...,
        nfe: int | None = ...,
        levels: _Iterable[int] | None = ...,
        timing: Timing | _Mapping | None = ...,
        policy: str | None = ...,
        checkpoint_digest: str | None = ...,
        request_id: str | None = ...,
        act_steps: int | None = ...,
        mode: Mode | str | None = ...,
    ) -> None: ...

class TensorSpec(_message.Message):
    __slots__ = ("name", "shape", "dtype")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    name: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: DType
    def __init__(self, name: str | None = ..., shape: _Iterable[int] | None = ..., dtype: DType | str | None = ...) -> None: ...

class PolicyInfo(_message.Message):
    __slots__ = (
        "name",
        "task",
        "observation",
        "action",
        "act_steps",
        "num_levels",
        "has_adaptor",
        "adaptor_trained",
        "default_mode",
        "checkpoint_digest",
        "description",
        "is_default",
    )
    NAME_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    ACT_STEPS_FIELD_NUMBER: _ClassVar[int]
    NUM_LEVELS_FIELD_NUMBER: _ClassVar[int]
    HAS_ADAPTOR_FIELD_NUMBER: _ClassVar[int]
    ADAPTOR_TRAINED_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_MODE_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_DIGEST_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTION_FIELD_NUMBER: _ClassVar[int]
    IS_DEFAULT_FIELD_NUMBER: _ClassVar[int]
    name: str
    task: str
    observation: _containers.RepeatedCompositeFieldContainer[TensorSpec]
    action: TensorSpec
    act_steps: int
    num_levels: int
    has_adaptor: bool
    adaptor_trained: bool
    default_mode: Mode
    checkpoint_digest: str
    description: str
    is_default: bool
    def __init__(
        self,
        name: str | None = ...,
        task: str | None = ...,
        observation: _Iterable[TensorSpec | _Mapping] | None = ...,
        action: TensorSpec | _Mapping | None = ...,
        act_steps: int | None = ...,
        num_levels: int | None = ...,
        has_adaptor: bool | None = ...,
        adaptor_trained: bool | None = ...,
        default_mode: Mode | str | None = ...,
        checkpoint_digest: str | None = ...,
        description: str | None = ...,
        is_default: bool | None = ...,
    ) -> None: ...

class GetPolicyInfoRequest(_message.Message):
    __slots__ = ("policy",)
    POLICY_FIELD_NUMBER: _ClassVar[int]
    policy: str
    def __init__(self, policy: str | None = ...) -> None: ...

class ListPoliciesRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListPoliciesResponse(_message.Message):
    __slots__ = ("policies",)
    POLICIES_FIELD_NUMBER: _ClassVar[int]
    policies: _containers.RepeatedCompositeFieldContainer[PolicyInfo]
    def __init__(self, policies: _Iterable[PolicyInfo | _Mapping] | None = ...) -> None: ...
