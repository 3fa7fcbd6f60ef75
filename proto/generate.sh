#!/usr/bin/env bash
# Regenerate the Python stubs next to the .protos (committed; tests/test_proto.py checks they match).
#   proto/generate.sh [OUT_DIR]     (default: proto/)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-$here}"
python="${PYTHON:-python3}"
"$python" -m grpc_tools.protoc -I "$here" --python_out="$out" --pyi_out="$out" --grpc_python_out="$out" "$here/d3p/v1/policy.proto" "$here/d3p/kserve/v2/inference.proto"
