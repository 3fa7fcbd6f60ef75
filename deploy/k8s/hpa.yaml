# Scale on requests in flight per pod (d3p_inflight_requests), through the custom metrics API that
# prometheus-adapter serves (its rule: prometheus-adapter-rules.yaml). The target is about a
# quarter of --max-inflight: well before admission control starts refusing.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: d3p-server
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: d3p-server}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric: {name: d3p_inflight_requests}
        target: {type: AverageValue, averageValue: "64"}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
