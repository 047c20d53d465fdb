# Prometheus configuration for gssc-serve on Kubernetes, for an upstream Prometheus build
# (prom/prometheus, the release tarballs): Debian's build has no Kubernetes service discovery and
# rejects this file (`kubernetes_sd_configs` unknown); prometheus.yml beside it is for that build.
# Scrapes the pods of deploy/k8s, honouring their prometheus.io/* annotations, with the shipped
# recording and alerting rules.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
rule_files:
  - rules/*.yml
scrape_configs:
  - job_name: gssc-serve
    metrics_path: /metrics
    kubernetes_sd_configs:
      - role: pod
    relabel_configs:
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name]
        regex: gssc-serve
        action: keep
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
        regex: "true"
        action: keep
      - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
        regex: ([^:]+)(?::\d+)?;(\d+)
        replacement: $1:$2
        target_label: __address__
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: pod
      - source_labels: [__meta_kubernetes_namespace]
        target_label: namespace
