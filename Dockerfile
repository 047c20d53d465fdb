# gssc-serve: the SSC inference service (REST + Open Inference Protocol v2) on the bundled models.
#
#   CPU (default):  docker build -t gssc-serve:cpu .
#   CUDA variant:   docker build -t gssc-serve:cuda --build-arg VARIANT=cuda .
#                   docker run --gpus all -p 8000:8000 gssc-serve:cuda
#
# The torch wheel comes from the PyTorch index of the chosen variant; everything else from PyPI.
# The service runs as an unprivileged user and binds 0.0.0.0 inside the container only; the device
# setting follows the variant (GSSC_DEVICE=cpu or cuda, the torch device names).
# Bound to 0.0.0.0 the service answers IP-address and loopback Host headers only: a DNS name in front of
# it (a proxy, an ingress) goes into GSSC_ALLOWED_HOSTS (docs/service.md, closed by default).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ARG VARIANT=cpu
ARG CUDA_TAG=cu124
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY models ./models
COPY service ./service
COPY clients ./clients
RUN set -eux; \
    case "${VARIANT}" in \
      cpu)  TORCH_INDEX=https://download.pytorch.org/whl/cpu ;; \
      cuda) TORCH_INDEX=https://download.pytorch.org/whl/${CUDA_TAG} ;; \
      *) echo "unknown VARIANT=${VARIANT} (cpu|cuda)" >&2; exit 1 ;; \
    esac; \
    pip install --index-url "${TORCH_INDEX}" --extra-index-url https://pypi.org/simple "torch==2.13.0"; \
    pip install .

FROM ${PYTHON_IMAGE} AS runtime
ARG VARIANT=cpu
LABEL org.opencontainers.image.title="gssc-serve" \
      org.opencontainers.image.description="LiDAR semantic scene completion service with the S2D2 refiner" \
      org.opencontainers.image.licenses="Apache-2.0"
RUN groupadd --system --gid 10001 gssc \
 && useradd --system --uid 10001 --gid gssc --home-dir /home/gssc --create-home --shell /usr/sbin/nologin gssc
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    GSSC_HOST=0.0.0.0 \
    GSSC_PORT=8000 \
    GSSC_GRPC_PORT=8001 \
    GSSC_COMPILE_CACHE_DIR=/home/gssc/.cache/gssc/inductor \
    GSSC_DEVICE=${VARIANT}
USER 10001:10001
WORKDIR /home/gssc
# compiled kernels of the compiling execution paths: mount a volume here so a new container skips the compile
VOLUME ["/home/gssc/.cache/gssc"]
# HTTP (REST, OIP) and gRPC (KServe v2 / Triton)
EXPOSE 8000
EXPOSE 8001
# Ready (models loaded and warmed) is the container's health; warm-up gets a generous start period.
HEALTHCHECK --interval=15s --timeout=5s --start-period=180s --retries=3 \
  CMD ["python", "-c", "import os, sys, urllib.request; port = os.environ.get('GSSC_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(f'http://127.0.0.1:{port}/v2/health/ready', timeout=4).status == 200 else 1)"]
# `docker run IMAGE --config /etc/gssc/settings.yaml` passes options on to `gssc serve`.
ENTRYPOINT ["gssc", "serve"]
