# Envoy in front of one `gssc serve` (REST + OIP on 8000): the limits the service itself enforces
# (service/connections.py, docs/service.md "Connection limits"), at the edge too. The values match the
# service's defaults (tests/unit/test_proxy_limits.py checks them); change both together.
#
#   envoy -c deploy/proxy/envoy.yaml             # listens on 8080
static_resources:
  listeners:
    - name: gssc
      address:
        socket_address: {address: 0.0.0.0, port_value: 8080}
      per_connection_buffer_limit_bytes: 1048576
      filter_chains:
        - filters:
            # open connections: at most 1000 (GSSC_MAX_CONNECTIONS); one more is closed at once
            - name: envoy.filters.network.connection_limit
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.connection_limit.v3.ConnectionLimit
                stat_prefix: gssc_connections
                max_connections: 1000
                delay: 0s
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: gssc
                codec_type: AUTO
                # request line and headers within 10 s (GSSC_HEADER_TIMEOUT_S)
                request_headers_timeout: 10s
                # headers: at most 32 KiB (GSSC_MAX_HEADER_BYTES), 100 fields (GSSC_MAX_HEADER_COUNT)
                max_request_headers_kb: 32
                common_http_protocol_options:
                  # a connection with no request under way: closed after 5 s (GSSC_KEEP_ALIVE_TIMEOUT_S)
                  idle_timeout: 5s
                  max_headers_count: 100
                  headers_with_underscores_action: REJECT_REQUEST
                # a body that stalls for 20 s (GSSC_BODY_READ_TIMEOUT_S)
                stream_idle_timeout: 20s
                # the whole request within the service's deadline (GSSC_REQUEST_DEADLINE_S) plus a margin
                request_timeout: 310s
                route_config:
                  virtual_hosts:
                    - name: gssc
                      domains: ["*"]
                      routes:
                        - match: {prefix: "/"}
                          route: {cluster: gssc_http, timeout: 310s}
                http_filters:
                  - name: envoy.filters.http.buffer
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.buffer.v3.Buffer
                      max_request_bytes: 25165824  # 24 MiB (GSSC_MAX_BODY_BYTES)
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
  clusters:
    - name: gssc_http
      type: STATIC
      connect_timeout: 1s
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          common_http_protocol_options:
            # shorter than the service's idle timeout: Envoy closes an idle upstream connection first
            idle_timeout: 4s
          explicit_http_config:
            http_protocol_options: {}
      load_assignment:
        cluster_name: gssc_http
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: {address: 127.0.0.1, port_value: 8000}
