#!/bin/sh
# csp-run-as-owner ROOT SUBDIR COMMAND [ARGS...]
#
# Why: a bind-mounted output folder that does not exist yet is created by the Docker daemon as
# root 0755, and a client running as the image's uid 10001 then cannot write its first video.
# This starts as root, picks the owner of ROOT (a folder that exists: the checkout, by default)
# or CSP_UID/CSP_GID when set, makes ROOT/SUBDIR as that owner (so no root-owned folder is
# left behind), and runs COMMAND there as that owner with no other groups. Nothing else runs
# as root.
set -eu
root="$1"
sub="$2"
shift 2
[ -d "$root" ] || { echo "error: $root is not a folder (mount the output's parent there)" >&2; exit 2; }
uid="${CSP_UID:-$(stat -c %u "$root")}"
gid="${CSP_GID:-$(stat -c %g "$root")}"
case "$uid$gid" in
  *[!0-9]*) echo "error: CSP_UID/CSP_GID must be numbers, got '$uid' '$gid'" >&2; exit 2 ;;
esac
case "/$sub/" in
  */../*) echo "error: the output folder '$sub' must stay inside $root" >&2; exit 2 ;;
esac
as_owner() { setpriv --reuid="$uid" --regid="$gid" --clear-groups --no-new-privs -- "$@"; }
cd "$root"  # relative from here: the owner needs no access to the folders above ROOT
as_owner mkdir -p -- "$sub"
cd -- "$sub"
export HOME=/tmp  # the owner may have no home in the image (mujoco, matplotlib caches)
exec setpriv --reuid="$uid" --regid="$gid" --clear-groups --no-new-privs -- "$@"
