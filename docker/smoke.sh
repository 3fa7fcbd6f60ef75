#!/usr/bin/env bash
# Build the d3p-server image, run it, call it through the client on both transports, stop it.
# Works on a bare machine as root: starts a Docker engine if none answers, and builds a local
# Debian base image with debootstrap when the public one cannot be pulled.
#   docker/smoke.sh            (CI runs this)
# Where packages come from is the machine's own configuration: the Debian mirror of apt's sources
# (or DEBIAN_MIRROR), the torch wheel pip's find-links hold (or TORCH_INDEX, an extra index).
set -euo pipefail
cd "$(dirname "$0")/.."
IMAGE=${IMAGE:-d3p-server}
BASE=${BASE_IMAGE:-}
log() { echo "[docker-smoke] $*"; }

if ! docker info >/dev/null 2>&1; then
  if ! command -v dockerd >/dev/null 2>&1 || ! command -v debootstrap >/dev/null 2>&1; then
    log "installing docker.io and debootstrap"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker.io debootstrap >/dev/null
  fi
  log "starting dockerd"
  (dockerd --iptables=false --bridge=none >/tmp/d3p-dockerd.log 2>&1 &)
  for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
  docker info >/dev/null 2>&1 || { log "dockerd did not start"; tail -20 /tmp/d3p-dockerd.log; exit 1; }
fi

if [ -z "$BASE" ]; then
  if docker image inspect debian:bookworm-slim >/dev/null 2>&1 || timeout 60 docker pull -q debian:bookworm-slim >/dev/null 2>&1; then
    BASE=debian:bookworm-slim
  else
    BASE=d3p-base:bookworm
    if ! docker image inspect "$BASE" >/dev/null 2>&1; then
      command -v debootstrap >/dev/null || { apt-get update -qq && apt-get install -y -qq debootstrap >/dev/null; }
      mirror=${DEBIAN_MIRROR:-}
      [ -n "$mirror" ] || mirror=$(grep -hoE '^URIs: *http[^ ]*debian/?$' /etc/apt/sources.list.d/*.sources 2>/dev/null | head -1 | awk '{print $2}')
      [ -n "$mirror" ] || mirror=$(grep -hoE '^deb +http[^ ]*debian/? +bookworm' /etc/apt/sources.list 2>/dev/null | head -1 | awk '{print $2}')
      [ -n "$mirror" ] || { log "no Debian mirror in apt's sources: set DEBIAN_MIRROR"; exit 1; }
      rootfs=$(mktemp -d)
      log "building a local base image from $mirror (debootstrap)"
      debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >/tmp/d3p-debootstrap.log 2>&1 \
        || { tail -20 /tmp/d3p-debootstrap.log; exit 1; }
      tar -C "$rootfs" -c . | docker import - "$BASE" >/dev/null
      rm -rf "$rootfs"
    fi
  fi
fi

# The CPU torch wheel pip finds on this machine, if any, goes into the build context.
wheel_dirs=$(pip config list 2>/dev/null | sed -n "s/.*find-links='\(.*\)'/\1/p" | tr ' ' '\n')
for d in $wheel_dirs /opt/wheels; do
  w=$(ls "$d"/torch-2.13.0*cp311*.whl 2>/dev/null | head -1 || true)
  if [ -n "$w" ]; then cp -n "$w" docker/wheels/ 2>/dev/null || true; break; fi
done
torch_index=${TORCH_INDEX:-}
if ! ls docker/wheels/torch-*.whl >/dev/null 2>&1 && [ -z "$torch_index" ]; then
  log "no torch wheel found and TORCH_INDEX unset: torch comes from the default index (the large CUDA build)"
fi

# pip in the build trusts the same CA bundle as pip on this machine.
[ -f /etc/ssl/certs/ca-certificates.crt ] && cp /etc/ssl/certs/ca-certificates.crt docker/certs/ca.crt
log "building $IMAGE on $BASE"
# The classic builder: BuildKit needs the buildx plugin, which this machine does not have.
DOCKER_BUILDKIT=0 docker build --network host \
  --build-arg BASE_IMAGE="$BASE" --build-arg TORCH_INDEX="$torch_index" -t "$IMAGE" . >/tmp/d3p-docker-build.log 2>&1 \
  || { tail -40 /tmp/d3p-docker-build.log; exit 1; }

GRPC_PORT=${GRPC_PORT:-50061}; HTTP_PORT=${HTTP_PORT:-8061}
PY=${PYTHON:-.venv/bin/python}
names=()
cleanup() { for n in "${names[@]}"; do docker rm -f "$n" >/dev/null 2>&1 || true; done; }
trap cleanup EXIT

# Run the image with extra environment ($@), call it on both transports, stop it with SIGTERM.
smoke() {
  local name="d3p-smoke-$$-${#names[@]}"
  names+=("$name")
  log "running $IMAGE $* (gRPC :$GRPC_PORT, HTTP :$HTTP_PORT)"
  docker run -d --name "$name" --network host -e D3P_GRPC_PORT=$GRPC_PORT -e D3P_HTTP_PORT=$HTTP_PORT "$@" "$IMAGE" >/dev/null
  # Docker's own HEALTHCHECK must find the server on the port it was given (not 8000).
  local health=""
  for _ in $(seq 90); do
    [ "$(docker inspect -f '{{.State.Running}}' "$name")" = true ] || { log "container exited:"; docker logs "$name" 2>&1 | tail -20; exit 1; }
    health=$(docker inspect -f '{{.State.Health.Status}}' "$name" 2>/dev/null || true)
    [ "$health" = healthy ] && break
    sleep 1
  done
  [ "$health" = healthy ] || { log "HEALTHCHECK never reported healthy (status: $health)"; docker logs "$name" 2>&1 | tail -20; exit 1; }
  "$PY" - "$GRPC_PORT" "$HTTP_PORT" <<'PYEOF'
import sys
import numpy as np
from d3p_client import PolicyClient
grpc_port, http_port = sys.argv[1:3]
for url in (f"grpc://127.0.0.1:{grpc_port}", f"http://127.0.0.1:{http_port}"):
    with PolicyClient(url, timeout=5) as c:
        info = c.info()
        obs = {s.name: np.zeros(s.shape, np.float32) for s in info.observation}
        r = c.act(obs, mode="fixed", steps=5, seed=0)
        d = c.act(obs, seed=0)  # the default policy (Lift D3P) in its default mode
        b = c.act(obs, policy="lift-bc", seed=0)
        assert r.nfe == 5 and r.actions.shape == (4, 7) and d.mode == "d3p" and b.mode == "fixed" and b.nfe == 10, (r, d, b)
        sq = c.info("square")
        s = c.act({o.name: np.zeros(o.shape, np.float32) for o in sq.observation}, policy="square", seed=0)
        assert sq.task == "square" and s.mode == "d3p" and 1 <= s.nfe <= 10 and s.actions.shape == (4, 7), (sq, s)
        print(f"[docker-smoke] {url}: policy {info.name}, nfe {r.nfe}, latency {r.latency_ms:.1f} ms, d3p nfe {d.nfe}")
# The Open Inference Protocol on the same ports, through Triton's client.
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
for mod, port in ((tgrpc, grpc_port), (thttp, http_port)):
    c = mod.InferenceServerClient(f"127.0.0.1:{port}")
    assert c.is_server_ready() and c.is_model_ready("lift")
    inputs = []
    for o in info.observation:
        t = mod.InferInput(o.name, list(o.shape), "FP32")
        t.set_data_from_numpy(np.zeros(o.shape, np.float32))
        inputs.append(t)
    k = c.infer("lift", inputs, parameters={"mode": "fixed", "steps": 3, "seed": 0})
    assert k.as_numpy("actions").shape == (4, 7) and k.as_numpy("nfe").tolist() == [3]
    print(f"[docker-smoke] KServe v2 over {mod.__name__.split('.')[-1]}: model lift, nfe {k.as_numpy('nfe')[0]}")
PYEOF
  log "stopping (SIGTERM)"
  docker stop -t 20 "$name" >/dev/null
  local code
  code=$(docker inspect -f '{{.State.ExitCode}}' "$name")
  [ "$code" = 0 ] || { log "server exited with $code after SIGTERM"; docker logs "$name" | tail -20; exit 1; }
}

smoke
log "ok: built, healthy, served (frontend + engine process), answered d3p.v1 and KServe v2 on both transports, drained on SIGTERM (exit 0)"
