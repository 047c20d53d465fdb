# Prometheus scrape configuration for gssc-serve: the pods (Kubernetes service discovery, honouring the
# prometheus.io/* annotations of deploy/k8s) and, for a local run, the service on loopback.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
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
  - job_name: gssc-serve-local
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:8000"]
