global:
  scrape_interval: 5s
scrape_configs:
  - job_name: d3p
    static_configs:
      - targets: ["d3p:8000"]
