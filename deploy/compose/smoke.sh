#!/usr/bin/env bash
# Bring up deploy/compose's server and Prometheus with docker-compose (Debian's), check that Prometheus
# scrapes a d3p metric from the server, tear it down. Offline: Prometheus runs from an image built
# here from Debian's prometheus package on the same base image as the server (no registry pull),
# and the server image is the one docker/smoke.sh built (IMAGE, default d3p-server).
#   deploy/compose/smoke.sh            (after docker/smoke.sh; CI runs both)
set -euo pipefail
cd "$(dirname "$0")/../.."
IMAGE=${IMAGE:-d3p-server}
PROM_IMAGE=${PROM_IMAGE:-d3p-prometheus:local}
PROJECT=d3p-smoke-$$
log() { echo "[compose-smoke] $*"; }

docker image inspect "$IMAGE" >/dev/null 2>&1 || { log "no image $IMAGE: run docker/smoke.sh first"; exit 1; }
if ! command -v docker-compose >/dev/null 2>&1; then
  log "installing docker-compose"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker-compose >/dev/null
fi

# The server image's base (FROM line of its build) also carries Prometheus.
base=$(docker image inspect -f '{{index .Config.Labels "org.opencontainers.image.base.name"}}' "$IMAGE" 2>/dev/null || true)
[ -n "$base" ] && [ "$base" != "<no value>" ] || base=$(docker image ls --format '{{.Repository}}:{{.Tag}}' | grep -m1 -E '^(debian:bookworm-slim|d3p-base:bookworm)$' || true)
[ -n "$base" ] || { log "no Debian base image found (docker_smoke.sh makes one)"; exit 1; }
log "building $PROM_IMAGE on $base"
build=$(mktemp -d)
cat >"$build/Dockerfile" <<EOF
FROM $base
RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends prometheus && rm -rf /var/lib/apt/lists/*
ENTRYPOINT ["/usr/bin/prometheus"]
EOF
DOCKER_BUILDKIT=0 docker build --network host -q -t "$PROM_IMAGE" "$build" >/dev/null
rm -rf "$build"

compose() { D3P_IMAGE=$IMAGE PROMETHEUS_IMAGE=$PROM_IMAGE docker-compose -p "$PROJECT" -f deploy/compose/docker-compose.yml "$@"; }
cleanup() { compose down -v --remove-orphans >/dev/null 2>&1 || true; }
trap cleanup EXIT

log "up: d3p + prometheus"
compose up -d --no-build d3p prometheus >/tmp/d3p-compose.log 2>&1 || { tail -20 /tmp/d3p-compose.log; exit 1; }
for _ in $(seq 120); do
  n=$(curl -fs 'http://127.0.0.1:9090/api/v1/query?query=d3p_build_info' 2>/dev/null \
      | python3 -c 'import json,sys; print(len(json.load(sys.stdin)["data"]["result"]))' 2>/dev/null || echo 0)
  [ "$n" -gt 0 ] && break
  sleep 1
done
[ "${n:-0}" -gt 0 ] || { log "Prometheus never scraped d3p_build_info"; compose logs --tail 20; exit 1; }
log "ok: Prometheus scraped d3p_build_info from the server ($n series: one per bundled policy)"
