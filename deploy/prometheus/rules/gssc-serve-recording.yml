# Recording rules of gssc-serve (any Prometheus build; loaded by ../prometheus.yml and ../kubernetes.yml).
#
# Inference requests are those of the three protocols' inference routes: REST /v1/complete and
# /v1/evaluate, the Open Inference Protocol over HTTP /v2/models/{name}[/versions/{version}]/infer,
# and gRPC ModelInfer / ModelStreamInfer (gssc_requests_total{protocol="grpc"}: route = the full
# method name, status = the gRPC status code's name). Among their answers:
# - rejected: the service refused the work or gave up on it by design: HTTP 429 (queue full),
#   503 (not ready, draining), 504 (deadline); gRPC RESOURCE_EXHAUSTED, UNAVAILABLE, DEADLINE_EXCEEDED;
# - errors: the service failed: HTTP 5xx other than 503 and 504; gRPC INTERNAL, UNKNOWN, DATA_LOSS.
#   A client's bad request (4xx, INVALID_ARGUMENT) is neither.
# Both ratios read 0 (not nothing) while there are requests and none of the kind.
groups:
  - name: gssc-serve.recording
    rules:
      - record: gssc:inference_requests:rate5m
        expr: |
          sum by (job, protocol, route, status) (
            rate(gssc_requests_total{route=~"/v1/(complete|evaluate)|/v2/models/[^/]+(/versions/[^/]+)?/infer|/inference.GRPCInferenceService/Model(Stream)?Infer"}[5m])
          )
      - record: gssc:inference_error_ratio:rate5m
        expr: |
          (
            sum by (job) (gssc:inference_requests:rate5m{status=~"5..|INTERNAL|UNKNOWN|DATA_LOSS", status!~"503|504"})
            or 0 * sum by (job) (gssc:inference_requests:rate5m)
          )
          / sum by (job) (gssc:inference_requests:rate5m)
      - record: gssc:inference_rejection_ratio:rate5m
        expr: |
          (
            sum by (job) (gssc:inference_requests:rate5m{status=~"429|503|504|RESOURCE_EXHAUSTED|UNAVAILABLE|DEADLINE_EXCEEDED"})
            or 0 * sum by (job) (gssc:inference_requests:rate5m)
          )
          / sum by (job) (gssc:inference_requests:rate5m)
      # NaN for a stage no request went through (tta without test-time augmentation)
      - record: gssc:stage_latency_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (job, model, stage, le) (rate(gssc_stage_latency_seconds_bucket[5m])))
      # the mean share of the queue taken over 5 minutes, per instance (1: every request beyond is answered 429)
      - record: gssc:queue_saturation:avg5m
        expr: avg_over_time(gssc_queue_depth[5m]) / gssc_queue_capacity
