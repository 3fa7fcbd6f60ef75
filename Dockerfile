# d3p-server with the bundled policies (Lift D3P, the Lift BC it started from, Square D3P).
#   docker build -t d3p-server .
#   docker run -p 50051:50051 -p 8000:8000 d3p-server
# Build arguments:
#   BASE_IMAGE   a Debian bookworm image (default the public one; docker/smoke.sh can build a local one)
#   TORCH_SPEC   the torch requirement; a wheel placed in docker/wheels/ is preferred over any index
#   TORCH_INDEX  an extra package index for torch, e.g. PyTorch's CPU wheel index (default empty: torch
#                comes from docker/wheels/ or the default index, where it is the large CUDA build)
# pip may need the machine's CA bundle to reach the registry: put it at docker/certs/ca.crt before
# building (docker/smoke.sh does); it is a public certificate list, used only by pip.
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}
ARG BASE_IMAGE

ARG TORCH_SPEC="torch==2.13.0"
ARG TORCH_INDEX=""
LABEL org.opencontainers.image.title="d3p-server" \
      org.opencontainers.image.description="Batched gRPC + HTTP server for D3P diffusion policies (d3p.v1, KServe v2, openpi websocket), with bundled Lift and Square policies" \
      org.opencontainers.image.version="0.1.0" \
      org.opencontainers.image.base.name="${BASE_IMAGE}"

RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 10001 d3p

WORKDIR /app
COPY docker/wheels/ /tmp/wheels/
COPY docker/certs/ /tmp/certs/
COPY requirements.lock /app/requirements.lock
COPY proto/ /app/proto/
COPY policy/ /app/policy/
COPY client/ /app/client/
COPY server/ /app/server/
RUN set -e; \
    if [ -s /tmp/certs/ca.crt ]; then export PIP_CERT=/tmp/certs/ca.crt; fi; \
    python3 -m venv /opt/venv; \
    /opt/venv/bin/pip install --no-cache-dir --disable-pip-version-check --find-links /tmp/wheels -c /app/requirements.lock \
        ${TORCH_INDEX:+--extra-index-url "$TORCH_INDEX"} "$TORCH_SPEC"; \
    /opt/venv/bin/pip install --no-cache-dir --disable-pip-version-check --find-links /tmp/wheels -c /app/requirements.lock \
        /app/proto /app/policy /app/client /app/server "$TORCH_SPEC"; \
    rm -rf /tmp/wheels /tmp/certs

COPY checkpoints/lift-d3p/manifest.json checkpoints/lift-d3p/model.safetensors /app/checkpoints/lift-d3p/
COPY checkpoints/lift-bc/manifest.json checkpoints/lift-bc/model.safetensors /app/checkpoints/lift-bc/
COPY checkpoints/square-d3p-t-s1/manifest.json checkpoints/square-d3p-t-s1/model.safetensors /app/checkpoints/square-d3p-t-s1/

ENV D3P_POLICIES="lift=/app/checkpoints/lift-d3p,lift-bc=/app/checkpoints/lift-bc,square=/app/checkpoints/square-d3p-t-s1" \
    D3P_HOST=0.0.0.0 \
    PYTHONUNBUFFERED=1
USER d3p
EXPOSE 50051 8000
COPY docker/healthcheck.py /app/healthcheck.py
# /readyz on the port the server was given (D3P_HTTP_PORT), over TLS when it serves TLS.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 CMD ["/opt/venv/bin/python", "/app/healthcheck.py"]
STOPSIGNAL SIGTERM
CMD ["/opt/venv/bin/d3p-server"]
