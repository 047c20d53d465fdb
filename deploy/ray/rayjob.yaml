# The batch refinement of a leaderboard submission on a Ray cluster (KubeRay operator):
# one head and CPU workers sharing a volume that holds the dataset, the base predictions and the output.
# Each worker runs an actor holding the loaded refiner; `gssc refine --ray auto` joins the cluster
# the job runs on. Outputs are byte-identical to a local `gssc refine` run and resumable (--resume).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: gssc-refine-test-split
spec:
  entrypoint: >-
    gssc refine --ray auto --dataset /data/semantickitti --base-predictions /data/base/scpnet
    --output /data/refined/s2d2 --split test --steps 1 --tta none --workers 4 --resume
    --zip /data/refined/s2d2-test-submission.zip
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams: {num-cpus: "0"}  # the head schedules; the workers refine
      template:
        spec:
          securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
          containers:
            - name: ray-head
              image: gssc-serve:cpu
              command: ["/bin/sh", "-c"]
              args: ["ray start --head --dashboard-host=0.0.0.0 --block"]
              resources:
                requests: {cpu: "1", memory: 4Gi}
                limits: {cpu: "2", memory: 8Gi}
              volumeMounts:
                - {name: data, mountPath: /data}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: gssc-semantickitti}
    workerGroupSpecs:
      - groupName: refiners
        replicas: 4
        minReplicas: 1
        maxReplicas: 8
        rayStartParams: {num-cpus: "4"}
        template:
          spec:
            securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
            containers:
              - name: ray-worker
                image: gssc-serve:cpu
                command: ["/bin/sh", "-c"]
                args: ["ray start --address=$RAY_ADDRESS --block"]
                resources:
                  requests: {cpu: "4", memory: 8Gi}
                  limits: {cpu: "4", memory: 12Gi}
                volumeMounts:
                  - {name: data, mountPath: /data}
            volumes:
              - name: data
                persistentVolumeClaim: {claimName: gssc-semantickitti}
