# `docker compose up server` from the repository root. The stack is defined in docker/compose.yaml
# (paths there are relative to docker/); see that file for its profiles (cpu, gpu, sim, router, fleet).
include:
  - docker/compose.yaml
