# Prometheus configuration for gssc-serve on any Prometheus build, Debian's included (its build has no
# Kubernetes service discovery): the service on loopback, with the shipped recording and alerting
# rules. On Kubernetes, with an upstream build (prom/prometheus, the release tarballs), use
# kubernetes.yml beside this file instead. Check either with `promtool check config FILE`.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
rule_files:
  - rules/*.yml
scrape_configs:
  - job_name: gssc-serve-local
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:8000"]
