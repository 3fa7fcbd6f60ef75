# d3p-server: the bundled policies, or a checkpoint mounted from a volume (see docs/deploy.md).
#   kubectl apply -f deploy/k8s/
apiVersion: apps/v1
kind: Deployment
metadata:
  name: d3p-server
  labels: {app.kubernetes.io/name: d3p-server}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: d3p-server}
  template:
    metadata:
      labels: {app.kubernetes.io/name: d3p-server}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # Above the server's drain timeout (D3P_DRAIN_TIMEOUT_S), so SIGTERM's drain always finishes.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: d3p-server
          image: d3p-server:latest
          imagePullPolicy: IfNotPresent
          env:
            - {name: D3P_DRAIN_TIMEOUT_S, value: "30"}
            - {name: D3P_MAX_INFLIGHT, value: "256"}
            # A checkpoint of your own: mount it (the volume below) and name it here.
            # - {name: D3P_POLICIES, value: "lift=/checkpoints/my-lift-d3p"}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: http, containerPort: 8000}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 4Gi}
          # Loading and warming the networks takes seconds; liveness waits for it.
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:  # false while warming up and while draining after SIGTERM
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 1
          # /healthz answers while the process serves, draining included (the gRPC health service
          # turns NOT_SERVING on SIGTERM, so it would restart a draining pod).
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 3
          volumeMounts:
            - {name: checkpoints, mountPath: /checkpoints, readOnly: true}
      volumes:
        - name: checkpoints
          emptyDir: {}  # replace with a PersistentVolumeClaim or a ConfigMap holding a checkpoint
