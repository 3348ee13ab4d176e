# `docker compose up server` from the repository root. The stack is defined in docker/compose.yaml
# (paths there are relative to docker/; its header lists the commands). The project is `csp`
# from here too: an included file's `name:` is not the project's, this one is.
# The GPU server and the fleet are other projects: docker compose -f docker/compose.gpu.yaml ...,
# docker compose -f docker/compose.fleet.yaml ... (docker/README.md).
name: csp
include:
  - docker/compose.yaml
