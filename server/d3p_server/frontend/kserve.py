"""The Open Inference Protocol (KServe v2) over ``PolicyService``: what both of its transports share.

A loaded policy is a model (version "1"). Its inputs are the observation keys, FP32 (FP64 is
converted), each of the key's shape with an optional leading batch dimension of 1. Its outputs
are ``actions`` (FP32, [Tp, Da], or [1, Tp, Da] when the inputs had the batch dimension), ``nfe``
(INT32 [1]) and ``levels`` (INT32 [nfe + 1], from N down to 0). The D3P options travel as request
parameters (``mode``, ``steps``, ``max_nfe``, ``min_nfe``, ``seed``; ``timeout`` in microseconds
as Triton's clients send it) and the answer's timing and facts as response parameters
(``queue_ms``, ``compute_ms``, ``total_ms``, ``policy``, ``mode``, ``checkpoint_digest``,
``act_steps``, ``nfe_cap``). Validation, errors and admission are ``PolicyService``'s, so a bad
request is refused with the same message as on ``d3p.v1``.

``kserve_grpc`` and ``kserve_http`` put this on the wire.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from d3p.v1.codec import clip, show_shape

from ..wire.errors import InvalidArgument, NotFound
from ..wire.facts import PolicyFacts
from ..wire.messages import ChunkResult, EngineRequest
from .service import Options, PolicyService

SERVER_NAME = "d3p"
MODEL_VERSION = "1"
PLATFORM = "d3p_diffusion_policy"
OUTPUTS = ("actions", "nfe", "levels")
# Datatypes the server reads, with their numpy types (little-endian, as the protocol sends them).
INPUT_DTYPES: dict[str, np.dtype] = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8")}
INT_PARAMETERS = ("steps", "max_nfe", "min_nfe", "seed", "timeout")
PARAMETERS = ("mode", *INT_PARAMETERS)


@dataclass
class InputTensor:
    """One input as a transport decoded it: raw little-endian bytes or a list of numbers."""

    name: str
    datatype: str
    shape: list[int]
    raw: bytes | None = None
    values: Sequence[float] | np.ndarray | None = None


@dataclass
class OutputTensor:
    name: str
    datatype: str  # "FP32" or "INT32"
    shape: list[int]
    array: np.ndarray  # little-endian, C-contiguous


def _field(name: str) -> str:
    return f"inputs[{clip(name)!r}]"


def model(service: PolicyService, name: str, version: str = "") -> PolicyFacts:
    """The policy a model name and version refer to, or NotFound (the error lists the models)."""
    if name not in service.policies:
        raise NotFound(f"no model named {clip(name)!r}; loaded: {', '.join(sorted(service.policies))}")
    if version not in ("", MODEL_VERSION):
        raise NotFound(f"model {name!r} has no version {clip(version)!r}; its only version is {MODEL_VERSION!r}")
    return service.policies[name]


def metadata(f: PolicyFacts) -> dict[str, Any]:
    """The model's metadata (the protocol's model metadata response, as JSON)."""
    return {
        "name": f.name,
        "versions": [MODEL_VERSION],
        "platform": PLATFORM,
        "inputs": [{"name": k, "datatype": "FP32", "shape": list(f.obs_shapes[k])} for k in f.obs_keys],
        "outputs": [
            {"name": "actions", "datatype": "FP32", "shape": [f.horizon_steps, f.action_dim]},
            {"name": "nfe", "datatype": "INT32", "shape": [1]},
            {"name": "levels", "datatype": "INT32", "shape": [-1]},
        ],
        "properties": {
            "task": f.task,
            "act_steps": str(f.act_steps),
            "num_levels": str(f.num_levels),
            "default_mode": f.default_mode,
            "has_adaptor": str(f.has_adaptor).lower(),
            "checkpoint_digest": f.digest,
        },
    }


def options(params: Mapping[str, Any], request_id: str) -> tuple[Options, float | None]:
    """The request parameters as ``Options`` and a timeout in seconds (None: the server's default).
    An unknown parameter or one of the wrong type is refused, naming it."""
    for key in params:
        if key not in PARAMETERS:
            raise InvalidArgument(f"parameters[{clip(key)!r}]", f"unknown parameter; this server takes {list(PARAMETERS)}")
    mode = params.get("mode", "")
    if not isinstance(mode, str):
        raise InvalidArgument("parameters['mode']", f"must be a string ('d3p', 'fixed' or 'cp'), got {type(mode).__name__}")
    ints: dict[str, int | None] = {}
    for key in INT_PARAMETERS:
        v = params.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
            raise InvalidArgument(f"parameters[{key!r}]", f"must be an integer, got {type(v).__name__}")
        ints[key] = v
    timeout_us = ints["timeout"]
    if timeout_us is not None and timeout_us <= 0:
        raise InvalidArgument("parameters['timeout']", f"must be a positive number of microseconds, got {timeout_us}")
    opts = Options(
        mode=mode,
        steps=ints["steps"] or 0,
        max_nfe=ints["max_nfe"] or 0,
        min_nfe=ints["min_nfe"] or 0,
        seed=ints["seed"],
        request_id=request_id,
    )
    for key in ("steps", "max_nfe", "min_nfe"):
        if getattr(opts, key) < 0:
            raise InvalidArgument(f"parameters[{key!r}]", f"must be ≥ 0, got {getattr(opts, key)}")
    return opts, (timeout_us / 1e6 if timeout_us is not None else None)


def engine_request(service: PolicyService, f: PolicyFacts, inputs: Sequence[InputTensor], opts: Options) -> tuple[EngineRequest, bool]:
    """The engine's request for model ``f`` and whether the inputs carried the batch dimension.

    Raw FP32 inputs of exactly the spec's keys and shapes are joined as they are (the engine
    screens their values); anything else is decoded and checked in full by ``PolicyService.validate``."""
    names = [t.name for t in inputs]
    for t in inputs:
        if t.name not in f.obs_shapes:
            raise InvalidArgument(_field(t.name), f"unknown input; model {f.name!r} takes {list(f.obs_keys)}")
        if names.count(t.name) > 1:
            raise InvalidArgument(_field(t.name), "given twice")
    missing = [k for k in f.obs_keys if k not in names]
    if missing:
        raise InvalidArgument(_field(missing[0]), f"missing; model {f.name!r} takes {list(f.obs_keys)}")
    batched = None
    checked = []
    for t in inputs:
        want = list(f.obs_shapes[t.name])
        if list(t.shape) == want:
            has_batch = False
        elif list(t.shape) == [1, *want]:
            has_batch = True
        else:
            raise InvalidArgument(_field(t.name), f"shape must be {want} or [1, {', '.join(map(str, want))}], got {show_shape(t.shape)}")
        if batched is not None and has_batch != batched:
            raise InvalidArgument(_field(t.name), "either every input has the leading batch dimension of 1 or none has")
        batched = has_batch
        dtype = INPUT_DTYPES.get(t.datatype)
        if dtype is None:
            raise InvalidArgument(_field(t.name), f"datatype must be FP32 or FP64, got {clip(t.datatype)!r}")
        count = math.prod(want)
        if t.raw is not None and len(t.raw) != count * dtype.itemsize:
            raise InvalidArgument(
                _field(t.name), f"{t.datatype} {show_shape(t.shape)} needs {count * dtype.itemsize} bytes, got {len(t.raw)}"
            )
        given = 0 if t.values is None else len(t.values)
        if t.raw is None and given != count:
            raise InvalidArgument(_field(t.name), f"shape {show_shape(t.shape)} holds {count} values, got {given}")
        checked.append((t, want, dtype))
    if all(t.raw is not None and t.datatype == "FP32" for t in inputs):
        raws = {t.name: t.raw or b"" for t in inputs}
        return service.request(f, b"".join(raws[k] for k in f.obs_keys), opts), bool(batched)
    arrays = {}
    for t, want, dtype in checked:
        if t.raw is not None:
            arrays[t.name] = np.frombuffer(t.raw, dtype=dtype).reshape(want)
            continue
        try:
            arrays[t.name] = np.asarray(t.values, dtype=np.float64).reshape(want)
        except (TypeError, ValueError, OverflowError):
            raise InvalidArgument(_field(t.name), "data must be numbers") from None
    return service.validate(arrays, opts), bool(batched)


def check_outputs(requested: Sequence[str]) -> None:
    """Refuse a requested output the model does not have (before the request is admitted)."""
    for name in requested:
        if name not in OUTPUTS:
            raise InvalidArgument(f"outputs[{clip(name)!r}]", f"unknown output; the model gives {list(OUTPUTS)}")
        if list(requested).count(name) > 1:
            raise InvalidArgument(f"outputs[{clip(name)!r}]", "requested twice")


def outputs(result: ChunkResult, batched: bool, requested: Sequence[str] | None = None) -> list[OutputTensor]:
    """The answer's output tensors, those ``requested`` (None or empty: all, in ``OUTPUTS`` order)."""
    check_outputs(requested or ())
    actions = result.chunk
    tensors = {
        "actions": OutputTensor("actions", "FP32", [1, *actions.shape] if batched else list(actions.shape), actions),
        "nfe": OutputTensor("nfe", "INT32", [1], np.array([result.nfe], dtype="<i4")),
        "levels": OutputTensor("levels", "INT32", [len(result.levels)], np.asarray(result.levels, dtype="<i4")),
    }
    return [tensors[n] for n in (requested or OUTPUTS)]


def response_parameters(result: ChunkResult) -> dict[str, Any]:
    return {
        "queue_ms": float(result.queue_ms),
        "compute_ms": float(result.compute_ms),
        "total_ms": float(result.total_ms),
        "policy": result.policy,
        "mode": result.mode,
        "checkpoint_digest": result.checkpoint_digest,
        "act_steps": int(result.act_steps),
        "nfe_cap": int(result.nfe_cap),
    }
