# csp on one CPU host: the policy server, the Zenoh router in front of it (the robots' entry
# point), and the sim robot client. From the repository root (the root compose.yaml includes
# this file and names the project `csp`):
#
#   docker compose up server            # the server alone
#   docker compose up -d --wait         # server + Zenoh router  (make docker-up)
#   docker compose --profile sim up     # + the sim client: one peg_insert episode, its video in
#                                       #   demo_out/compose, owned by the checkout's owner
#   docker compose down                 # stops and removes everything `up` started
#   docker compose --profile '*' down   # also the exited sim client's container (make docker-down)
#
# Only the one-shot sim client has a profile: every service that keeps running has none, so a
# plain `down` stops them all. The GPU server and the fleet (Triton + gateway) are separate
# projects with their own files (compose.gpu.yaml, compose.fleet.yaml), so no profile can put
# two servers on the same host ports.
#
# The bundle (what csp-export wrote) is mounted read-only at /bundle from CSP_BUNDLE_DIR
# (default demo_out/bundle, what `make demo` writes; an absolute path, or relative to docker/).
# A missing folder is refused before anything starts (nothing is created on the host); a folder
# without manifest.json is refused by bundle-check, which says how to make one, and the server
# is not started. Host ports come from CSP_*_PORT (defaults below); the server's ports and the
# router are published on the host's loopback only: set CSP_ROUTER_ADDR=0.0.0.0 for robots on
# the network, after setting a token (CSP_SERVER_TOKEN_FILE and the commented `secrets` lines).
# Image builds take pip's index and CA from build secrets (CSP_PIP_CONF, CSP_PIP_CA; README).
name: csp

x-server-env: &server-env
  CSP_SERVER_BUNDLE: /bundle
  CSP_SERVER_MAX_BATCH: "16"
  CSP_SERVER_MAX_WAIT_MS: "1.0"
  # CSP_SERVER_TOKEN_FILE: /run/secrets/csp_token

x-build-secrets: &build-secrets [pip_conf, pip_ca]

x-bundle: &bundle
  type: bind
  source: ${CSP_BUNDLE_DIR:-../demo_out/bundle}
  target: /bundle
  read_only: true
  bind:
    create_host_path: false # a missing bundle is an error, never an empty root-owned folder

x-server: &server
  environment: *server-env
  # The image's user is 10001:10001. Compose mounts a file secret as the host file is (owner,
  # mode 0600): set CSP_UID/CSP_GID to its owner (`id -u`, `id -g`) so the server can read it.
  user: "${CSP_UID:-10001}:${CSP_GID:-10001}"
  volumes:
    - *bundle
  # secrets: [csp_token]
  ports:
    - "127.0.0.1:${CSP_GRPC_PORT:-50051}:50051" # gRPC  csp.v1.PolicyService + grpc.health.v1
    - "127.0.0.1:${CSP_HTTP_PORT:-8000}:8000" # HTTP  /livez /readyz /healthz /metrics /v1/spec
    - "127.0.0.1:${CSP_OPENPI_PORT:-8001}:8001" # openpi-compatible WebSocket
    - "127.0.0.1:${CSP_ZENOH_PORT:-7447}:7447" # Zenoh (tcp)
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
  # restarted after a crash, a bounded number of times: a bundle that fails to load stops
  # instead of looping forever
  restart: ${CSP_RESTART:-on-failure:5}
  depends_on:
    bundle-check:
      condition: service_completed_successfully

services:
  bundle-check:
    # Runs before the server and exits: no manifest.json under /bundle is refused at once, with
    # how to make a bundle, and the server is not started (no restart loop).
    build: &server-build
      context: ..
      dockerfile: docker/Dockerfile
      secrets: *build-secrets
    image: &server-image ${CSP_IMAGE_REPO:-causal-spectral-policy}/server:${CSP_IMAGE_TAG:-latest}
    user: "${CSP_UID:-10001}:${CSP_GID:-10001}"
    entrypoint:
      - python
      - -c
      - "import pathlib, sys; sys.exit(0 if pathlib.Path('/bundle/manifest.json').is_file() else 'error: no policy bundle: the folder mounted at /bundle (CSP_BUNDLE_DIR, default demo_out/bundle) has no manifest.json. Make one with `make demo` (writes demo_out/bundle), or `csp-export --checkpoint CKPT --out DIR` and set CSP_BUNDLE_DIR to DIR (an absolute path).')"
    volumes:
      - *bundle
    restart: "no"

  server:
    <<: *server
    build: *server-build
    image: *server-image

  zenoh-router:
    # Robots connect here (host port CSP_ROUTER_PORT, default 7448); the router connects to the
    # server. CSP_ZENOH_IMAGE: the image (where eclipse/zenoh cannot be pulled, the stand-in
    # docker/zenohd/Dockerfile takes the same flags).
    image: ${CSP_ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    # docker/zenoh-router.json5 (listen, no multicast scouting; how to turn on TLS); -e: the backend
    command: ["-c", "/etc/zenoh/router.json5", "-e", "tcp/server:7447", "--no-multicast-scouting"]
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
      server:
        condition: service_healthy
    stop_grace_period: 10s
    restart: unless-stopped

  sim-client:
    profiles: [sim]
    build:
      context: ..
      dockerfile: docker/Dockerfile.client
      secrets: *build-secrets
    image: ${CSP_IMAGE_REPO:-causal-spectral-policy}/client:${CSP_IMAGE_TAG:-latest}
    # Starts as root only so that csp-run-as-owner (docker/run-as-owner.sh) can make the output
    # folder CSP_CLIENT_ROOT/CSP_CLIENT_OUT as the owner of CSP_CLIENT_ROOT (the checkout by
    # default; CSP_UID/CSP_GID when set) and run csp-client as that owner: the videos belong to
    # whoever cloned the repository, and no root-owned folder is left behind.
    user: "0:0"
    cap_drop: [ALL]
    cap_add: [SETUID, SETGID] # to drop to the owner, nothing else
    security_opt: ["no-new-privileges:true"]
    environment:
      CSP_UID: ${CSP_UID:-}
      CSP_GID: ${CSP_GID:-}
    entrypoint: [csp-run-as-owner, /out, "${CSP_CLIENT_OUT:-demo_out/compose}", csp-client]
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
      - episode-{episode}.mp4
    volumes:
      - type: bind
        source: ${CSP_CLIENT_ROOT:-..}
        target: /out
        bind:
          create_host_path: false
    depends_on:
      server:
        condition: service_healthy
    restart: "no"

secrets:
  # build secrets for pip (docker/README.md "Builds behind a proxy or a mirror"); /dev/null: none
  pip_conf:
    file: ${CSP_PIP_CONF:-/dev/null}
  pip_ca:
    file: ${CSP_PIP_CA:-/dev/null}
#   csp_token:
#     file: ${CSP_TOKEN_FILE:-../artifacts/token}
