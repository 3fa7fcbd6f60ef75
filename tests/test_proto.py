"""The committed stubs match the .proto, and the tensor codec round-trips."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb

PROTO = Path(__file__).resolve().parent.parent / "proto"
STUBS = [
    f"d3p/{d}/{name}{suffix}"
    for d, name in (("v1", "policy"), ("kserve/v2", "inference"))
    for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py")
]


def test_committed_stubs_match_the_proto(tmp_path: Path) -> None:
    subprocess.run(["bash", str(PROTO / "generate.sh"), str(tmp_path)], check=True, env={"PYTHON": sys.executable, "PATH": "/usr/bin:/bin"})
    for name in STUBS:
        fresh = (tmp_path / name).read_text()
        committed = (PROTO / name).read_text()
        assert fresh == committed, f"proto/{name} is stale: run `make proto`"


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_codec_round_trip(dtype) -> None:
    a = np.arange(12, dtype=dtype).reshape(3, 4) / 7
    t = codec.encode("x", a)
    assert t.dtype == (pb.DTYPE_FLOAT32 if dtype == np.float32 else pb.DTYPE_FLOAT64)
    np.testing.assert_array_equal(codec.decode(t), a)
    assert len(t.data) == a.nbytes  # raw bytes, no per-element encoding


def test_codec_rejects_inconsistent_tensors() -> None:
    with pytest.raises(codec.TensorDecodeError, match="needs 16 bytes, got 15"):
        codec.decode(pb.Tensor(name="x", shape=[4], dtype=pb.DTYPE_FLOAT32, data=b"\0" * 15))
    with pytest.raises(codec.TensorDecodeError, match="unsupported dtype"):
        codec.decode(pb.Tensor(name="x", shape=[1], dtype=pb.DTYPE_UNSPECIFIED, data=b"\0" * 4))
    with pytest.raises(codec.TensorDecodeError, match="negative"):
        codec.decode(pb.Tensor(name="x", shape=[-1], dtype=pb.DTYPE_FLOAT32))
