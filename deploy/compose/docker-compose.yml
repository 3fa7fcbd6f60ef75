# The server, Prometheus scraping it, and Grafana with the datasource and the d3p dashboard.
#   docker compose -f deploy/compose/docker-compose.yml up --build
# then Grafana on http://localhost:3000 (admin / admin), Prometheus on :9090, the server on
# :50051 (gRPC) and :8000 (HTTP). deploy/compose/smoke.sh brings up the first two offline.
services:
  d3p:
    build:
      context: ../..
      args:
        BASE_IMAGE: ${BASE_IMAGE:-debian:bookworm-slim}
    image: ${D3P_IMAGE:-d3p-server}
    ports: ["50051:50051", "8000:8000"]
    stop_grace_period: 45s  # above the server's 30 s drain timeout
  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v3.5.0}
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports: ["9090:9090"]
    depends_on: [d3p]
  grafana:
    image: grafana/grafana:12.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
    volumes:
      - ../grafana/provisioning:/etc/grafana/provisioning:ro
      - ../../server/grafana:/var/lib/grafana/dashboards/d3p:ro
    ports: ["3000:3000"]
    depends_on: [prometheus]
