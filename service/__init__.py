"""gssc-serve HTTP service: REST, the Open Inference Protocol v2, batching and telemetry. Owns no math."""
