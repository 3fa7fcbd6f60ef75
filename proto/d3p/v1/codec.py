"""numpy <-> ``d3p.v1.Tensor``: shape, dtype and raw little-endian bytes (no pickle, no float lists).

``decode`` checks a tensor's header before numpy sees it: rank, every dimension and the element
count are checked with Python integers (which cannot overflow), against the shape the caller
expects when it knows one, so an impossible shape is a named error rather than a numpy exception.
"""

from __future__ import annotations

import math

import numpy as np

from . import modes
from . import policy_pb2 as pb

_TO_NP = {pb.DTYPE_FLOAT32: np.dtype("<f4"), pb.DTYPE_FLOAT64: np.dtype("<f8")}
_TO_PB = {np.dtype("float32"): pb.DTYPE_FLOAT32, np.dtype("float64"): pb.DTYPE_FLOAT64}
DTYPE_NAMES = {pb.DTYPE_FLOAT32: "float32", pb.DTYPE_FLOAT64: "float64"}
DTYPES = {name: enum for enum, name in DTYPE_NAMES.items()}
MODES = dict(modes.ENUMS)  # mode name -> d3p.v1.Mode, "" = unspecified (the table: d3p.v1.modes)
MODE_NAMES = dict(modes.BY_ENUM)

MAX_RANK = 8  # no observation or action of a policy has more dimensions; numpy's own limit is 64
MAX_DIM = 2**31 - 1
MAX_ECHO = 200  # characters of a client-supplied name or value quoted back in an error


def clip(text: str, limit: int = MAX_ECHO) -> str:
    """``text`` cut to ``limit`` characters, saying how much was cut (error messages quote user input)."""
    return text if len(text) <= limit else f"{text[:limit]}…(+{len(text) - limit} characters)"


def tensor_field(name: str) -> str:
    """How errors name an observation tensor: ``observation['object']`` (long names clipped)."""
    return f"observation[{clip(name)!r}]"


def show_shape(shape) -> str:
    """A shape for an error message: at most 8 dimensions, then the rank."""
    dims = list(shape)
    if len(dims) <= 8:
        return str(dims)
    return f"[{', '.join(str(d) for d in dims[:8])}, …] (rank {len(dims)})"


class TensorDecodeError(ValueError):
    """A Tensor message whose dtype, shape and bytes do not agree. ``field`` names the tensor."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message


def encode(name: str, array: np.ndarray) -> pb.Tensor:
    """A float32/float64 array as a Tensor message."""
    a = np.asarray(array)
    if a.dtype not in _TO_PB:
        a = a.astype(np.float32)
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return pb.Tensor(name=name, shape=list(a.shape), dtype=_TO_PB[np.dtype(a.dtype.name)], data=a.tobytes())


def decode(t: pb.Tensor, field: str | None = None, expected_shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A Tensor message as a read-only array; raises TensorDecodeError naming the tensor.

    ``expected_shape``: refuse any other shape before the bytes are looked at.
    """
    where = field or tensor_field(t.name)
    if t.dtype not in _TO_NP:
        name = pb.DType.Name(t.dtype) if t.dtype in pb.DType.values() else str(t.dtype)
        raise TensorDecodeError(where, f"unsupported dtype {name}; use DTYPE_FLOAT32 or DTYPE_FLOAT64")
    shape = list(t.shape)
    if len(shape) > MAX_RANK:
        raise TensorDecodeError(where, f"rank {len(shape)} exceeds the limit of {MAX_RANK}")
    if any(d < 0 for d in shape):
        raise TensorDecodeError(where, f"negative dimension in shape {show_shape(shape)}")
    if expected_shape is not None and tuple(shape) != tuple(expected_shape):
        raise TensorDecodeError(where, f"shape must be {list(expected_shape)}, got {show_shape(shape)}")
    if any(d > MAX_DIM for d in shape):
        raise TensorDecodeError(where, f"dimension larger than {MAX_DIM} in shape {show_shape(shape)}")
    dt = _TO_NP[t.dtype]
    need = math.prod(shape) * dt.itemsize  # Python ints: exact for any shape
    if len(t.data) != need:
        raise TensorDecodeError(where, f"shape {show_shape(shape)} of {DTYPE_NAMES[t.dtype]} needs {need} bytes, got {len(t.data)}")
    return np.frombuffer(t.data, dtype=dt).reshape(tuple(shape))
