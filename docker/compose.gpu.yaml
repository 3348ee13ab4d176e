# The onnxruntime-gpu server on an NVIDIA GPU: a project of its own (`csp-gpu`), so it never
# runs beside the CPU server on the same host ports, and a plain `down` stops it.
#
#   docker compose -f docker/compose.gpu.yaml up -d --wait
#   docker compose -f docker/compose.gpu.yaml down
#
# Everything else (bundle, ports, healthcheck, bounded restarts, bundle-check) is the CPU
# server's, from compose.yaml; the host needs the NVIDIA driver (R580+) and container toolkit.
name: csp-gpu

services:
  bundle-check:
    extends: {file: compose.yaml, service: bundle-check}
    build:
      dockerfile: docker/Dockerfile.gpu
    image: ${CSP_IMAGE_REPO:-causal-spectral-policy}/server-gpu:${CSP_IMAGE_TAG:-latest}

  server-gpu:
    extends: {file: compose.yaml, service: server}
    build:
      dockerfile: docker/Dockerfile.gpu
    image: ${CSP_IMAGE_REPO:-causal-spectral-policy}/server-gpu:${CSP_IMAGE_TAG:-latest}
    healthcheck:
      start_period: 120s # the CUDA provider's first session takes longer
    depends_on:
      bundle-check:
        condition: service_completed_successfully
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

secrets:
  pip_conf:
    file: ${CSP_PIP_CONF:-/dev/null}
  pip_ca:
    file: ${CSP_PIP_CA:-/dev/null}
