# The prometheus-adapter rule that publishes d3p_inflight_requests (summed over policies) per pod
# in the custom metrics API, for hpa.yaml. Merge it into your prometheus-adapter configuration
# (Helm: the chart's rules.custom); KEDA's Prometheus scaler is the alternative (docs/deploy.md).
apiVersion: v1
kind: ConfigMap
metadata:
  name: d3p-prometheus-adapter-rules
data:
  config.yaml: |
    rules:
      - seriesQuery: 'd3p_inflight_requests{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: namespace}
            pod: {resource: pod}
        name:
          matches: ^d3p_inflight_requests$
          as: d3p_inflight_requests
        metricsQuery: sum(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)
