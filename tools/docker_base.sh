#!/bin/sh
# A local stand-in for the `python:3.11-slim` base image, for machines that reach Debian's package
# mirror but no container registry: Debian bookworm (minbase) with its python3.11, python3-venv
# and CA certificates, made with debootstrap and loaded with `docker import`. bookworm's python3
# is 3.11, as in the official image; `python` is python3 (python-is-python3), as there.
#
#   tools/docker_base.sh [TAG]        (default python:3.11-slim; root, debootstrap installed)
#
# The mirror is the one apt uses on this machine (the first URIs/deb line under /etc/apt),
# or CSP_DEBIAN_MIRROR. Nothing of the host (CA bundle, pip configuration) goes into the image.
set -eu
TAG="${1:-python:3.11-slim}"
MIRROR="${CSP_DEBIAN_MIRROR:-}"
if [ -z "$MIRROR" ]; then
  MIRROR=$(cat /etc/apt/sources.list.d/*.sources 2>/dev/null | sed -n 's/^URIs: *\([^ ]*debian\)$/\1/p' | head -n1)
fi
if [ -z "$MIRROR" ]; then
  MIRROR=$(sed -n 's/^deb \(http[^ ]*debian\) .*/\1/p' /etc/apt/sources.list 2>/dev/null | head -n1)
fi
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
ROOTFS=$(mktemp -d /var/tmp/csp-base.XXXXXX)
trap 'rm -rf "$ROOTFS"' EXIT
debootstrap --variant=minbase \
  --include=python3,python3-venv,python-is-python3,ca-certificates \
  bookworm "$ROOTFS" "$MIRROR" >&2
printf 'deb %s bookworm main\ndeb %s bookworm-updates main\n' "$MIRROR" "$MIRROR" >"$ROOTFS/etc/apt/sources.list"
rm -rf "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/var/cache/apt/*.bin "$ROOTFS"/var/cache/apt/archives/*.deb
tar -C "$ROOTFS" -c . | docker import \
  --change 'ENV LANG=C.UTF-8' \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["python3"]' \
  --message "csp: local python:3.11-slim stand-in (debootstrap bookworm minbase)" \
  - "$TAG"
