# The fleet: NVIDIA Triton computes on the GPU, csp-server is the robots' gateway (auth,
# sessions, decoding, metrics), a Zenoh router in front of it. A project of its own
# (`csp-fleet`): it never runs beside the CPU server on the same host ports, and a plain
# `down` stops it. The Triton repository is written from the gateway's bundle:
#
#   csp-triton repo --bundle demo_out/bundle --out demo_out/triton --gpus 0 --instances 2
#   docker compose -f docker/compose.fleet.yaml up -d --wait
#   docker compose -f docker/compose.fleet.yaml down
#
# The gateway, its bundle-check and the router are compose.yaml's services with another engine
# and backend; CSP_TRITON_REPO (default demo_out/triton), CSP_TRITON_TAG, CSP_TRITON_METRICS_PORT.
name: csp-fleet

x-gpu: &gpu
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

services:
  triton:
    <<: *gpu
    # any release with the ONNX Runtime backend; the repository is the `onnxruntime` kind
    image: nvcr.io/nvidia/tritonserver:${CSP_TRITON_TAG:-25.08-py3}
    command:
      - tritonserver
      - --model-repository=/models
      - --model-control-mode=poll # a new version written into the repository is loaded
      - --repository-poll-secs=10
      - --grpc-port=8001
      - --http-port=8000
      - --metrics-port=8002
      - --exit-timeout-secs=20
    volumes:
      - type: bind
        source: ${CSP_TRITON_REPO:-../demo_out/triton}
        target: /models
        read_only: true
        bind:
          create_host_path: false
    shm_size: 1gb
    ulimits:
      memlock: -1
      stack: 67108864
    ports:
      - "127.0.0.1:${CSP_TRITON_METRICS_PORT:-8002}:8002" # Prometheus metrics (GPU utilisation, queues)
    healthcheck:
      test:
        - CMD
        - python3
        - -c
        - "import sys, urllib.request as u; sys.exit(0 if u.build_opener(u.ProxyHandler({})).open('http://127.0.0.1:8000/v2/health/ready', timeout=2).status == 200 else 1)"
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 120s
    stop_grace_period: 30s
    restart: unless-stopped

  bundle-check:
    extends: {file: compose.yaml, service: bundle-check}

  gateway:
    extends: {file: compose.yaml, service: server}
    environment:
      # more GPU hosts: triton://gpu-a:8001,triton://gpu-b:8001 (failover between them)
      CSP_SERVER_ENGINE: ${CSP_TRITON_ENGINE:-triton://triton:8001}
      CSP_SERVER_MAX_BATCH: "16"
    depends_on:
      bundle-check:
        condition: service_completed_successfully
      triton:
        condition: service_healthy

  fleet-router:
    # the robots' Zenoh entry point in front of the gateway (compose.yaml's zenoh-router, another
    # backend; written out: `extends` would carry the router's dependency on `server` along)
    image: ${CSP_ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    command: ["-c", "/etc/zenoh/router.json5", "-e", "tcp/gateway:7447", "--no-multicast-scouting"]
    volumes:
      - type: bind
        source: ${CSP_ROUTER_CONFIG:-./zenoh-router.json5}
        target: /etc/zenoh/router.json5
        read_only: true
        bind:
          create_host_path: false
    ports:
      - "${CSP_ROUTER_ADDR:-127.0.0.1}:${CSP_ROUTER_PORT:-7448}:7447"
    depends_on:
      gateway:
        condition: service_healthy
    stop_grace_period: 10s
    restart: unless-stopped

secrets:
  pip_conf:
    file: ${CSP_PIP_CONF:-/dev/null}
  pip_ca:
    file: ${CSP_PIP_CA:-/dev/null}
