# Scale the CPU deployment on CPU utilisation (the refiner is compute bound), 2..8 replicas.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: gssc-serve
  labels: {app.kubernetes.io/name: gssc-serve}
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: gssc-serve
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
    scaleUp:
      stabilizationWindowSeconds: 30
