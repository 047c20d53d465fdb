# kubectl apply -k deploy/k8s   (add deployment-gpu.yaml to resources on a cluster with GPU nodes)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
