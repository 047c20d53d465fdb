# gssc-serve on CPU nodes. Probes use the service's health routes (Open Inference Protocol v2):
# liveness = the process answers, readiness = models loaded and warmed (503 until then).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gssc-serve
  labels: {app.kubernetes.io/name: gssc-serve, app.kubernetes.io/component: inference}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: gssc-serve}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: gssc-serve, app.kubernetes.io/component: inference}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      # preStop sleep (5 s: the endpoint removal reaches the proxies while the pod still serves) + the
      # drain (GSSC_DRAIN_TIMEOUT_S, 30 s) + uvicorn's margin after it (service.server.SHUTDOWN_MARGIN_S, 5 s)
      # + 2 s for the process to end: a batch still running at the drain timeout is answered with a
      # JSON 503 and left behind (service.batching.Batcher.close), so no batch length adds to this
      terminationGracePeriodSeconds: 42
      containers:
        - name: gssc-serve
          image: gssc-serve:cpu
          imagePullPolicy: IfNotPresent
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
            - {name: grpc, containerPort: 8001, protocol: TCP}
          env:
            - {name: GSSC_HOST, value: "0.0.0.0"}
            # Host names the pods answer besides IP addresses (probes, scrapes) and loopback: the Service's DNS names
            - {name: GSSC_ALLOWED_HOSTS, value: "gssc-serve,*.svc,*.svc.cluster.local"}
            - {name: GSSC_PORT, value: "8000"}
            - {name: GSSC_GRPC_PORT, value: "8001"}
            # compiled kernels survive container restarts in the pod (a PersistentVolume keeps them across pods)
            - {name: GSSC_COMPILE_CACHE_DIR, value: /var/cache/gssc/inductor}
            - {name: GSSC_DRAIN_TIMEOUT_S, value: "30"}
            - {name: GSSC_DEVICE, value: cpu}
            - {name: GSSC_TORCH_THREADS, value: "4"}
            - {name: GSSC_MAX_BATCH_SIZE, value: "1"}
            - {name: GSSC_QUEUE_SIZE, value: "16"}
            # the p95 the GsscLatencyOverObjective alert holds a CPU pod to (deploy/prometheus/rules)
            - {name: GSSC_LATENCY_OBJECTIVE_S, value: "30"}
          resources:
            requests: {cpu: "4", memory: 8Gi}
            limits: {cpu: "4", memory: 12Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
            - {name: compile-cache, mountPath: /var/cache/gssc}
          lifecycle:
            preStop:
              exec: {command: [sleep, "5"]}
          startupProbe:
            httpGet: {path: /v2/health/ready, port: http}
            periodSeconds: 10
            failureThreshold: 60  # up to 10 minutes of model loading and warm-up
          readinessProbe:
            httpGet: {path: /v2/health/ready, port: http}
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 3
          livenessProbe:
            httpGet: {path: /v2/health/live, port: http}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 6
      volumes:
        - name: tmp
          emptyDir: {}
        - name: compile-cache
          emptyDir: {}
