# A Ray cluster on plain machines (Ray's cluster launcher, `ray up deploy/ray/cluster.yaml`), for
# running `gssc refine --ray auto ...` without Kubernetes. Every node needs the same shared path
# (NFS or similar) for the dataset, the base predictions and the output folder.
cluster_name: gssc-refine
max_workers: 4
provider:
  type: local
  head_ip: 10.0.0.10
  worker_ips: [10.0.0.11, 10.0.0.12, 10.0.0.13, 10.0.0.14]
auth:
  ssh_user: gssc
setup_commands:
  - python3.11 -m venv ~/gssc && ~/gssc/bin/pip install -q 'gssc-serve[ray]'
head_start_ray_commands:
  - ~/gssc/bin/ray stop
  - ~/gssc/bin/ray start --head --port=6379 --num-cpus=0
worker_start_ray_commands:
  - ~/gssc/bin/ray stop
  - ~/gssc/bin/ray start --address=$RAY_HEAD_IP:6379
