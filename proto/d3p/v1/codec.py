"""numpy <-> ``d3p.v1.Tensor``: shape, dtype and raw little-endian bytes (no pickle, no float lists)."""

from __future__ import annotations

import numpy as np

from . import policy_pb2 as pb

_TO_NP = {pb.DTYPE_FLOAT32: np.dtype("<f4"), pb.DTYPE_FLOAT64: np.dtype("<f8")}
_TO_PB = {np.dtype("float32"): pb.DTYPE_FLOAT32, np.dtype("float64"): pb.DTYPE_FLOAT64}
DTYPE_NAMES = {pb.DTYPE_FLOAT32: "float32", pb.DTYPE_FLOAT64: "float64"}


class TensorDecodeError(ValueError):
    """A Tensor message whose dtype, shape and bytes do not agree. ``field`` names the tensor."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


def encode(name: str, array: np.ndarray) -> pb.Tensor:
    """A float32/float64 array as a Tensor message."""
    a = np.asarray(array)
    if a.dtype not in _TO_PB:
        a = a.astype(np.float32)
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return pb.Tensor(name=name, shape=list(a.shape), dtype=_TO_PB[np.dtype(a.dtype.name)], data=a.tobytes())


def decode(t: pb.Tensor, field: str | None = None) -> np.ndarray:
    """A Tensor message as a read-only array; raises TensorDecodeError naming the tensor."""
    where = field or f"observation[{t.name!r}]"
    if t.dtype not in _TO_NP:
        raise TensorDecodeError(
            where,
            f"unsupported dtype {pb.DType.Name(t.dtype) if t.dtype in pb.DType.values() else t.dtype}; use DTYPE_FLOAT32 or DTYPE_FLOAT64",
        )
    if any(d < 0 for d in t.shape):
        raise TensorDecodeError(where, f"negative dimension in shape {list(t.shape)}")
    dt = _TO_NP[t.dtype]
    n = int(np.prod(t.shape)) if len(t.shape) else 1
    if len(t.data) != n * dt.itemsize:
        raise TensorDecodeError(where, f"shape {list(t.shape)} of {DTYPE_NAMES[t.dtype]} needs {n * dt.itemsize} bytes, got {len(t.data)}")
    return np.frombuffer(t.data, dtype=dt).reshape(tuple(t.shape))
