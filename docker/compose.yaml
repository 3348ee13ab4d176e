# csp stack: the policy server, a Zenoh router in front of it, and the sim robot client.
#
#   docker compose -f docker/compose.yaml up server      # or, from the repository root:
#   docker compose up server                             # (the root compose.yaml includes this file)
#   docker compose --profile sim up                      # server + router + sim client
#   docker compose --profile gpu up server-gpu           # the onnxruntime-gpu image instead
#
# The bundle directory (what csp-export wrote) is mounted read-only at /bundle; set
# CSP_BUNDLE_DIR to choose it (default: demo_out/bundle, what `make demo` writes). Ports are
# published on the host's loopback only; put a token in CSP_TOKEN_FILE's file and uncomment the
# secret lines to expose them further. Paths here are relative to this file (docker/).
name: csp

x-server: &server
  environment:
    CSP_SERVER_BUNDLE: /bundle
    CSP_SERVER_MAX_BATCH: "16"
    CSP_SERVER_MAX_WAIT_MS: "1.0"
    # CSP_SERVER_TOKEN_FILE: /run/secrets/csp_token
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
    test:
      - CMD
      - python
      - -c
      - "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status == 200 else 1)"
    interval: 5s
    timeout: 3s
    retries: 5
    start_period: 60s
  stop_signal: SIGTERM
  stop_grace_period: 20s
  restart: unless-stopped

services:
  server:
    <<: *server
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: causal-spectral-policy/server:latest

  server-gpu:
    <<: *server
    profiles: [gpu]
    build:
      context: ..
      dockerfile: docker/Dockerfile.gpu
    image: causal-spectral-policy/server-gpu:latest
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  zenoh-router:
    # Robots on the network connect here (host port 7448); the router connects to the server.
    image: eclipse/zenoh:1.10.2
    command: ["-l", "tcp/0.0.0.0:7447", "-e", "tcp/server:7447", "--no-multicast-scouting"]
    ports:
      - "127.0.0.1:7448:7447"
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
    command: ["--robot", "sim", "--server", "grpc://server:50051"]
    depends_on:
      server:
        condition: service_healthy

# secrets:
#   csp_token:
#     file: ${CSP_TOKEN_FILE:-../artifacts/token}
