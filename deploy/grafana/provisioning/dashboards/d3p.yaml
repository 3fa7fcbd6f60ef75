apiVersion: 1
providers:
  - name: d3p
    folder: D3P
    type: file
    disableDeletion: true
    options:
      path: /var/lib/grafana/dashboards/d3p
