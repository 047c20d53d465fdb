# Alerting rules of gssc-serve (any Prometheus build; loaded by ../prometheus.yml and ../kubernetes.yml),
# on the recording rules of gssc-serve-recording.yml. The latency objective is a setting of each
# deployment (GSSC_LATENCY_OBJECTIVE_S, exported as gssc_latency_objective_seconds: a CPU and a GPU
# deployment differ by a factor of a hundred); the other thresholds are the numbers below, to be edited
# here. docs/service.md ("Monitoring") describes each.
groups:
  - name: gssc-serve.alerts
    rules:
      - alert: GsscTargetDown
        expr: up{job=~"gssc-serve.*"} == 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "gssc-serve {{ $labels.instance }} does not answer its /metrics scrape"
      # a cold start compiles the execution paths (minutes on a loaded CPU): 10 minutes before it counts
      - alert: GsscNotReady
        expr: gssc_ready == 0
        for: 10m
        labels:
          severity: critical
        annotations:
          summary: "gssc-serve {{ $labels.instance }} has not been ready for 10 minutes"
          description: "/readyz answers 503: the models are loading, failed to load (the log and /readyz say why) or the process is draining."
      - alert: GsscHighErrorRatio
        expr: gssc:inference_error_ratio:rate5m > 0.01
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "{{ $value | humanizePercentage }} of gssc-serve's inference requests fail (job {{ $labels.job }})"
      - alert: GsscHighRejectionRatio
        expr: gssc:inference_rejection_ratio:rate5m > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of gssc-serve's inference requests are rejected (job {{ $labels.job }})"
          description: "429 (queue full), 503 (not ready) or 504 (deadline) and their gRPC codes: add replicas, or raise queue_size or request_deadline_s."
      - alert: GsscQueueSaturated
        expr: gssc:queue_saturation:avg5m > 0.8
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "gssc-serve {{ $labels.instance }}'s queue is {{ $value | humanizePercentage }} full on average"
          description: "Requests beyond queue_size are answered 429; the requests waiting add their queue time to every answer."
      - alert: GsscLatencyOverObjective
        expr: |
          gssc:stage_latency_seconds:p95_5m{stage="total"}
            > on (job) group_left () max by (job) (gssc_latency_objective_seconds)
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "gssc-serve's p95 end-to-end latency for {{ $labels.model }} is {{ $value | humanizeDuration }}, over its objective (job {{ $labels.job }})"
          description: "The objective is the deployment's latency_objective_s (GSSC_LATENCY_OBJECTIVE_S)."
