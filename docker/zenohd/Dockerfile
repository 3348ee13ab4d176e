# A stand-in for the eclipse/zenoh router image (docker/zenohd/zenohd.py says why), built by
# tools/docker_test.py where no container registry is reachable. Same flags as zenohd.
# Build from the repository root:  docker build -f docker/zenohd/Dockerfile -t csp-zenohd .
FROM python:3.11-slim
COPY constraints/dev.txt /tmp/constraints.txt
# pip's index and CA: the same build secrets as the other images (docker/README.md)
RUN --mount=type=secret,id=pip_conf --mount=type=secret,id=pip_ca \
    if [ -s /run/secrets/pip_conf ]; then export PIP_CONFIG_FILE=/run/secrets/pip_conf; fi \
 && if [ -s /run/secrets/pip_ca ]; then export PIP_CERT=/run/secrets/pip_ca; fi \
 && python -m venv /opt/venv \
 && /opt/venv/bin/pip install --no-cache-dir -c /tmp/constraints.txt eclipse-zenoh \
 && rm /tmp/constraints.txt
COPY docker/zenohd/zenohd.py /opt/zenohd.py
USER 10001:10001
STOPSIGNAL SIGTERM
ENTRYPOINT ["/opt/venv/bin/python", "/opt/zenohd.py"]
