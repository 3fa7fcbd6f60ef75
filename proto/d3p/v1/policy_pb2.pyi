from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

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
    MODE_CP: _ClassVar[Mode]
    MODE_FALCON: _ClassVar[Mode]
DTYPE_UNSPECIFIED: DType
DTYPE_FLOAT32: DType
DTYPE_FLOAT64: DType
MODE_UNSPECIFIED: Mode
MODE_D3P: Mode
MODE_FIXED: Mode
MODE_CP: Mode
MODE_FALCON: Mode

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
    def __init__(self, name: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., dtype: _Optional[_Union[DType, str]] = ..., data: _Optional[bytes] = ...) -> None: ...

class ActOptions(_message.Message):
    __slots__ = ("policy", "mode", "steps", "max_nfe", "min_nfe", "seed", "request_id", "falcon_epsilon", "falcon_kappa", "falcon")
    POLICY_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    MAX_NFE_FIELD_NUMBER: _ClassVar[int]
    MIN_NFE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    FALCON_EPSILON_FIELD_NUMBER: _ClassVar[int]
    FALCON_KAPPA_FIELD_NUMBER: _ClassVar[int]
    FALCON_FIELD_NUMBER: _ClassVar[int]
    policy: str
    mode: Mode
    steps: int
    max_nfe: int
    min_nfe: int
    seed: int
    request_id: str
    falcon_epsilon: float
    falcon_kappa: float
    falcon: FalconParams
    def __init__(self, policy: _Optional[str] = ..., mode: _Optional[_Union[Mode, str]] = ..., steps: _Optional[int] = ..., max_nfe: _Optional[int] = ..., min_nfe: _Optional[int] = ..., seed: _Optional[int] = ..., request_id: _Optional[str] = ..., falcon_epsilon: _Optional[float] = ..., falcon_kappa: _Optional[float] = ..., falcon: _Optional[_Union[FalconParams, _Mapping]] = ...) -> None: ...

class FalconParams(_message.Message):
    __slots__ = ("epsilon", "kappa")
    EPSILON_FIELD_NUMBER: _ClassVar[int]
    KAPPA_FIELD_NUMBER: _ClassVar[int]
    epsilon: float
    kappa: float
    def __init__(self, epsilon: _Optional[float] = ..., kappa: _Optional[float] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("observation", "options")
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    observation: _containers.RepeatedCompositeFieldContainer[Tensor]
    options: ActOptions
    def __init__(self, observation: _Optional[_Iterable[_Union[Tensor, _Mapping]]] = ..., options: _Optional[_Union[ActOptions, _Mapping]] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue_ms", "compute_ms", "total_ms")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    compute_ms: float
    total_ms: float
    def __init__(self, queue_ms: _Optional[float] = ..., compute_ms: _Optional[float] = ..., total_ms: _Optional[float] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("actions", "nfe", "levels", "timing", "policy", "checkpoint_digest", "request_id", "act_steps", "mode", "nfe_cap", "error")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    NFE_FIELD_NUMBER: _ClassVar[int]
    LEVELS_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    POLICY_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_DIGEST_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    ACT_STEPS_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    NFE_CAP_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    actions: Tensor
    nfe: int
    levels: _containers.RepeatedScalarFieldContainer[int]
    timing: Timing
    policy: str
    checkpoint_digest: str
    request_id: str
    act_steps: int
    mode: Mode
    nfe_cap: int
    error: Error
    def __init__(self, actions: _Optional[_Union[Tensor, _Mapping]] = ..., nfe: _Optional[int] = ..., levels: _Optional[_Iterable[int]] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., policy: _Optional[str] = ..., checkpoint_digest: _Optional[str] = ..., request_id: _Optional[str] = ..., act_steps: _Optional[int] = ..., mode: _Optional[_Union[Mode, str]] = ..., nfe_cap: _Optional[int] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message", "field", "retry_after_ms")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    RETRY_AFTER_MS_FIELD_NUMBER: _ClassVar[int]
    code: str
    message: str
    field: str
    retry_after_ms: int
    def __init__(self, code: _Optional[str] = ..., message: _Optional[str] = ..., field: _Optional[str] = ..., retry_after_ms: _Optional[int] = ...) -> None: ...

class TensorSpec(_message.Message):
    __slots__ = ("name", "shape", "dtype")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    name: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: DType
    def __init__(self, name: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., dtype: _Optional[_Union[DType, str]] = ...) -> None: ...

class PolicyInfo(_message.Message):
    __slots__ = ("name", "task", "observation", "action", "act_steps", "num_levels", "has_adaptor", "adaptor_trained", "default_mode", "checkpoint_digest", "description", "is_default")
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
    def __init__(self, name: _Optional[str] = ..., task: _Optional[str] = ..., observation: _Optional[_Iterable[_Union[TensorSpec, _Mapping]]] = ..., action: _Optional[_Union[TensorSpec, _Mapping]] = ..., act_steps: _Optional[int] = ..., num_levels: _Optional[int] = ..., has_adaptor: bool = ..., adaptor_trained: bool = ..., default_mode: _Optional[_Union[Mode, str]] = ..., checkpoint_digest: _Optional[str] = ..., description: _Optional[str] = ..., is_default: bool = ...) -> None: ...

class GetPolicyInfoRequest(_message.Message):
    __slots__ = ("policy",)
    POLICY_FIELD_NUMBER: _ClassVar[int]
    policy: str
    def __init__(self, policy: _Optional[str] = ...) -> None: ...

class ListPoliciesRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListPoliciesResponse(_message.Message):
    __slots__ = ("policies",)
    POLICIES_FIELD_NUMBER: _ClassVar[int]
    policies: _containers.RepeatedCompositeFieldContainer[PolicyInfo]
    def __init__(self, policies: _Optional[_Iterable[_Union[PolicyInfo, _Mapping]]] = ...) -> None: ...
