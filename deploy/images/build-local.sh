#!/usr/bin/env bash
# Builds, from Debian's own packages, the images docker-compose.yml takes from variables, for
# a machine that cannot pull images (CI here): nothing is pulled, every package comes from
# Debian (apt) or PyPI (the locked set). The official images stay the stack's defaults.
#
#   deploy/images/build-local.sh               # build what is missing (or whose inputs changed)
#   deploy/images/build-local.sh --print-env   # the variables that point the stack at them
#   eval "$(deploy/images/build-local.sh --print-env | sed 's/^/export /')"
#   docker-compose up -d
#
# The images (their names are the values --print-env prints):
#   DEBIAN_IMAGE              debootstrap --variant=minbase bookworm, `docker import`ed
#   PYTHON_IMAGE              python/: Debian's python3.11 in a venv first on PATH
#   BEACONLOC_IMAGE           the Dockerfile's runtime stage FROM PYTHON_IMAGE (the locked set,
#                             hashes checked, then the package), under compose's default name
#   BEACONLOC_ZENOH_IMAGE     zenoh/: `beaconloc router` taking zenohd's `--config FILE` (a
#                             stand-in: there is no zenohd to install here)
#   BEACONLOC_POSTGRES_IMAGE  postgres/: Debian's PostgreSQL 15, the official image's contract
#   BEACONLOC_PROXY_IMAGE     nginx/: Debian's nginx-light, templates rendered by envsubst
#
# Inside the builds, apt and pip reach the package registries on the host's network
# (`docker build --network host`) and trust the host's CA bundle (BEACONLOC_CA_BUNDLE, default
# /etc/ssl/certs/ca-certificates.crt), which the Debian image carries as
# /etc/ssl/host-ca-certificates.crt with SSL_CERT_FILE, PIP_CERT and REQUESTS_CA_BUNDLE
# pointing at it. PostgreSQL and nginx are built beside the Python chain (two at a time).
# Cache: the Debian image is made again only when it is missing, or this script's Debian
# inputs change (its label); the others are `docker build`s, whose layer cache does the rest.
# DOCKER (default: docker) is the client to use; BEACONLOC_LOCAL_PREFIX names the images.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
DOCKER="${DOCKER:-docker}"
prefix="${BEACONLOC_LOCAL_PREFIX:-beaconloc-local}"
suite=bookworm
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
ca="${BEACONLOC_CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}"

DEBIAN_IMAGE="$prefix/debian:$suite"
PYTHON_IMAGE="$prefix/python:3.11-$suite"
BEACONLOC_IMAGE="${BEACONLOC_IMAGE:-beaconloc:0.1.0}"
BEACONLOC_ZENOH_IMAGE="$prefix/zenoh:python-router"
BEACONLOC_POSTGRES_IMAGE="$prefix/postgres:15-$suite"
BEACONLOC_PROXY_IMAGE="$prefix/nginx:$suite"

print_env() {
  local v
  for v in DEBIAN_IMAGE PYTHON_IMAGE BEACONLOC_IMAGE BEACONLOC_ZENOH_IMAGE \
    BEACONLOC_POSTGRES_IMAGE BEACONLOC_PROXY_IMAGE; do
    printf '%s=%s\n' "$v" "${!v}"
  done
}

rebuild=0
case "${1:-}" in
  --print-env) print_env; exit 0 ;;
  --rebuild) rebuild=1 ;;
  "") ;;
  *) echo "usage: $0 [--print-env | --rebuild]" >&2; exit 2 ;;
esac

step() {  # step NAME COMMAND...: run it, say how long it took; its status
  local name="$1" start=$SECONDS rc=0
  shift
  echo "== build-local: $name"
  "$@"  # where errexit is off (a `cmd || ...` list), its status is the step's
  rc=$?
  if [ "$rc" != 0 ]; then
    echo "== build-local: $name FAILED ($rc)" >&2
    return "$rc"
  fi
  echo "== build-local: $name took $((SECONDS - start)) s"
}

debian_image() {
  local key have rootfs
  key="$(printf '%s\n' "$suite" "$mirror" minbase 2 | cat - "$ca" | sha256sum | cut -c1-16)"
  have="$("$DOCKER" image inspect -f '{{ index .Config.Labels "org.beaconloc.inputs" }}' \
    "$DEBIAN_IMAGE" 2>/dev/null || true)"
  if [ "$rebuild" = 0 ] && [ "$have" = "$key" ]; then
    echo "$DEBIAN_IMAGE is there (inputs $key)"
    return
  fi
  command -v debootstrap >/dev/null || { echo "debootstrap is not installed" >&2; return 1; }
  rootfs="$(mktemp -d /var/tmp/beaconloc-rootfs.XXXXXX)"
  # shellcheck disable=SC2064  # on a failure too (set -e leaves the script, not the function)
  trap "rm -rf '$rootfs' '$rootfs.log'" EXIT
  debootstrap --variant=minbase "$suite" "$rootfs" "$mirror" >"$rootfs.log" 2>&1 \
    || { tail -20 "$rootfs.log" >&2; return 1; }
  chmod 0755 "$rootfs"  # mktemp's 0700 would become the image's / (no one else could enter)
  # The host's bundle, where no package overwrites it (ca-certificates, which some packages
  # pull in, writes its own stock /etc/ssl/certs/ca-certificates.crt, which fails here).
  install -D -m 0644 "$ca" "$rootfs/etc/ssl/host-ca-certificates.crt"
  install -D -m 0644 "$ca" "$rootfs/etc/ssl/certs/ca-certificates.crt"
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
  tar -C "$rootfs" --numeric-owner -c . | "$DOCKER" import \
    --change "LABEL org.beaconloc.inputs=$key" \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV SSL_CERT_FILE=/etc/ssl/host-ca-certificates.crt' \
    --change 'ENV PIP_CERT=/etc/ssl/host-ca-certificates.crt' \
    --change 'ENV REQUESTS_CA_BUNDLE=/etc/ssl/host-ca-certificates.crt' \
    --change 'CMD ["bash"]' \
    - "$DEBIAN_IMAGE" >/dev/null
  rm -rf "$rootfs" "$rootfs.log"
}

build() {  # build TAG CONTEXT [docker build args...]
  local tag="$1" context="$2"
  shift 2
  "$DOCKER" build --network host --quiet -t "$tag" "$@" "$context" >/dev/null
}

total=$SECONDS
step "$DEBIAN_IMAGE (debootstrap)" debian_image
# PostgreSQL and nginx (mostly apt's downloads and unpacking) beside the Python chain.
side_log="$(mktemp /var/tmp/beaconloc-build-side.XXXXXX)"
(
  step "$BEACONLOC_POSTGRES_IMAGE" build "$BEACONLOC_POSTGRES_IMAGE" "$here/postgres" \
    --build-arg "DEBIAN_IMAGE=$DEBIAN_IMAGE"
  step "$BEACONLOC_PROXY_IMAGE" build "$BEACONLOC_PROXY_IMAGE" "$here/nginx" \
    --build-arg "DEBIAN_IMAGE=$DEBIAN_IMAGE"
) >"$side_log" 2>&1 &
side=$!
chain=0
{
  step "$PYTHON_IMAGE" build "$PYTHON_IMAGE" "$here/python" --build-arg "DEBIAN_IMAGE=$DEBIAN_IMAGE" \
    && step "$BEACONLOC_IMAGE (the Dockerfile's runtime stage)" build "$BEACONLOC_IMAGE" "$repo" \
      --target runtime --build-arg "PYTHON_IMAGE=$PYTHON_IMAGE" \
    && step "$BEACONLOC_ZENOH_IMAGE" build "$BEACONLOC_ZENOH_IMAGE" "$here/zenoh" \
      --build-arg "BEACONLOC_IMAGE=$BEACONLOC_IMAGE"
} || chain=$?
wait "$side" && side_rc=0 || side_rc=$?
cat "$side_log"
rm -f "$side_log"
if [ "$chain" != 0 ] || [ "$side_rc" != 0 ]; then
  echo "== build-local: FAILED (Python chain: $chain, PostgreSQL and nginx: $side_rc)" >&2
  exit 1
fi
echo "== build-local: every image in $((SECONDS - total)) s"
