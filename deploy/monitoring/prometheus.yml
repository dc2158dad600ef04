# Prometheus for `docker compose --profile monitoring up`: the gateway's /metrics and every replica
# of every stage (DNS service discovery finds all replicas of a scaled compose service).
global:
  scrape_interval: 5s
  evaluation_interval: 15s
scrape_configs:
  - job_name: gateway
    metrics_path: /metrics
    dns_sd_configs:
      - names: [gateway]
        type: A
        port: 8000
  - job_name: stages
    dns_sd_configs:
      - names: [pose, ik, geometry, render]
        type: A
        port: 9100
    relabel_configs:
      - source_labels: [__meta_dns_name]
        target_label: service
