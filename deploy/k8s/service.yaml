# ClusterIP for HTTP and gRPC. gRPC keeps one HTTP/2 connection per client, so a ClusterIP spreads
# connections, not requests: see docs/deploy.md (headless service below + dns:/// round-robin,
# or an L7 proxy).
apiVersion: v1
kind: Service
metadata:
  name: d3p-server
  labels: {app.kubernetes.io/name: d3p-server}
spec:
  selector: {app.kubernetes.io/name: d3p-server}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: http, port: 8000, targetPort: http}
---
# Headless: DNS answers every ready pod's address, for clients that balance per request
# (PolicyClient("grpc://d3p-server-pods:50051", load_balancing="round_robin")).
apiVersion: v1
kind: Service
metadata:
  name: d3p-server-pods
  labels: {app.kubernetes.io/name: d3p-server}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: d3p-server}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
