# One ClusterIP Service in front of the CPU and GPU pods (both carry app.kubernetes.io/name: gssc-serve).
apiVersion: v1
kind: Service
metadata:
  name: gssc-serve
  labels: {app.kubernetes.io/name: gssc-serve}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: gssc-serve}
  ports:
    - {name: http, port: 80, targetPort: http, protocol: TCP}
    - {name: grpc, port: 8001, targetPort: grpc, protocol: TCP}
