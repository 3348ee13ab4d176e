# csp stack: the policy server, a Zenoh router in front of it, the sim robot client, and a
# fleet (NVIDIA Triton computing, csp-server as the robots' gateway).
#
#   docker compose up server                        # CPU server (from the repository root too:
#                                                   #  the root compose.yaml includes this file)
#   docker compose --profile sim up                 # server + Zenoh router + sim client
#   docker compose --profile gpu up                 # the onnxruntime-gpu server (+ nothing else)
#   docker compose --profile fleet up               # Triton on the GPU + gateway + Zenoh router
#
# Every service has a profile, and each profile runs one server, so the host ports never clash:
# `docker compose up server` still works without --profile (a service named on the command line
# enables its profile). The bundle directory (what csp-export wrote) is mounted read-only at
# /bundle: CSP_BUNDLE_DIR (default demo_out/bundle, what `make demo` writes). The fleet's Triton
# serves CSP_TRITON_REPO (default demo_out/triton), written from the same bundle with
#   csp-triton repo --bundle demo_out/bundle --out demo_out/triton
# Server ports are published on the host's loopback only; the Zenoh router, the robots' entry
# point, on CSP_ROUTER_ADDR (default all interfaces). Before exposing anything, set a token:
# CSP_TOKEN_FILE and the commented `secrets` lines. Paths here are relative to this file.
name: csp

x-server-env: &server-env
  CSP_SERVER_BUNDLE: /bundle
  CSP_SERVER_MAX_BATCH: "16"
  CSP_SERVER_MAX_WAIT_MS: "1.0"
  # CSP_SERVER_TOKEN_FILE: /run/secrets/csp_token

x-server: &server
  environment: *server-env
  # The image's user is 10001:10001. Compose mounts a file secret as the host file is (owner,
  # mode 0600): set CSP_UID/CSP_GID to its owner (`id -u`, `id -g`) so the server can read it.
  user: "${CSP_UID:-10001}:${CSP_GID:-10001}"
  volumes:
    - type: bind
      source: ${CSP_BUNDLE_DIR:-../demo_out/bundle}
      target: /bundle
      read_only: true
  # secrets: [csp_token]
  ports:
    - "127.0.0.1:50051:50051" # gRPC  csp.v1.PolicyService + grpc.health.v1
    - "127.0.0.1:8000:8000" # HTTP  /livez /readyz /healthz /metrics /v1/spec
    - "127.0.0.1:8001:8001" # openpi-compatible WebSocket
    - "127.0.0.1:7447:7447" # Zenoh (tcp)
  healthcheck:
    # straight to the server's own HTTP port (CSP_SERVER_HTTP), never through an http_proxy
    test:
      - CMD
      - python
      - -c
      - "import os, sys, urllib.request as u; port = os.environ.get('CSP_SERVER_HTTP', '0.0.0.0:8000').rpartition(':')[2]; no_proxy = u.build_opener(u.ProxyHandler({})); sys.exit(0 if no_proxy.open(f'http://127.0.0.1:{port}/readyz', timeout=2).status == 200 else 1)"
    interval: 5s
    timeout: 3s
    retries: 5
    start_period: 60s
  stop_signal: SIGTERM
  stop_grace_period: 20s
  restart: unless-stopped

x-gpu: &gpu
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

services:
  server:
    <<: *server
    profiles: [cpu, sim, router]
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: causal-spectral-policy/server:latest

  server-gpu:
    <<: [*server, *gpu]
    profiles: [gpu]
    build:
      context: ..
      dockerfile: docker/Dockerfile.gpu
    image: causal-spectral-policy/server-gpu:latest

  zenoh-router:
    # Robots on the network connect here (host port 7448); the router connects to the server.
    image: eclipse/zenoh:1.10.2
    # docker/zenoh-router.json5 (listen, no multicast scouting; how to turn on TLS); -e: the backend
    command: ["-c", "/etc/zenoh/router.json5", "-e", "tcp/server:7447", "--no-multicast-scouting"]
    volumes:
      - type: bind
        source: ${CSP_ROUTER_CONFIG:-./zenoh-router.json5}
        target: /etc/zenoh/router.json5
        read_only: true
    ports:
      - "${CSP_ROUTER_ADDR:-0.0.0.0}:7448:7447"
    depends_on:
      server:
        condition: service_healthy
    profiles: [sim, router]
    restart: unless-stopped

  sim-client:
    profiles: [sim]
    build:
      context: ..
      dockerfile: docker/Dockerfile.client
    image: causal-spectral-policy/client:latest
    user: "${CSP_UID:-10001}:${CSP_GID:-10001}"
    command:
      - --robot
      - sim
      - --server
      - grpc://server:50051
      - --task
      - ${CSP_SIM_TASK:-peg_insert}
      - --episodes
      - "1"
      - --video
      - /data/episode-{episode}.mp4
    volumes:
      - type: bind
        source: ${CSP_CLIENT_OUT:-../demo_out/compose}
        target: /data
        bind:
          create_host_path: true
    depends_on:
      server:
        condition: service_healthy

  # -- fleet: NVIDIA Triton computes, csp-server is the robots' gateway ------------------------
  triton:
    <<: *gpu
    profiles: [fleet]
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
    shm_size: 1gb
    ulimits:
      memlock: -1
      stack: 67108864
    ports:
      - "127.0.0.1:8002:8002" # Triton's Prometheus metrics (GPU utilisation, queue times)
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

  gateway:
    <<: *server
    profiles: [fleet]
    image: causal-spectral-policy/server:latest
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      <<: *server-env
      # more GPU hosts: triton://gpu-a:8001,triton://gpu-b:8001 (failover between them)
      CSP_SERVER_ENGINE: triton://triton:8001
      CSP_SERVER_MAX_BATCH: "16"
    depends_on:
      triton:
        condition: service_healthy

  fleet-router:
    # the robots' Zenoh entry point in front of the gateway
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5", "-e", "tcp/gateway:7447", "--no-multicast-scouting"]
    volumes:
      - type: bind
        source: ${CSP_ROUTER_CONFIG:-./zenoh-router.json5}
        target: /etc/zenoh/router.json5
        read_only: true
    ports:
      - "${CSP_ROUTER_ADDR:-0.0.0.0}:7448:7447"
    depends_on:
      gateway:
        condition: service_healthy
    profiles: [fleet]
    restart: unless-stopped

# secrets:
#   csp_token:
#     file: ${CSP_TOKEN_FILE:-../artifacts/token}
