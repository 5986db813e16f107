#!/usr/bin/env bash
# Build the local Debian bookworm base image (default local/debian:bookworm) with debootstrap,
# for machines that reach Debian's mirror but no container registry (CI). Skipped when the image
# exists already. Usage: scripts/docker-base-image.sh [IMAGE]   (root; needs docker; installs
# debootstrap if missing)
# The mirror is the one apt already uses here, or $DEBIAN_MIRROR.
set -euo pipefail
image="${1:-local/debian:bookworm}"
if docker image inspect "$image" >/dev/null 2>&1; then
  echo "base image $image exists: debootstrap skipped"
  exit 0
fi
mirror="${DEBIAN_MIRROR:-}"
if [ -z "$mirror" ]; then
  # deb822 (URIs: ...) or one-line (deb URL bookworm ...) sources, the first Debian main mirror,
  # from the files apt reads (not e.g. a disabled foo.sources.disabled)
  mirror="$(grep -hsE '^(URIs:|deb )' /etc/apt/sources.list /etc/apt/sources.list.d/*.list \
    /etc/apt/sources.list.d/*.sources \
    | grep -oE 'https?://[^ ]*/debian/?( |$)' | head -n1 | tr -d ' ')" || true
fi
mirror="${mirror:-http://deb.debian.org/debian}"
apt_install=(bash "$(dirname "${BASH_SOURCE[0]}")/apt-install.sh")
"${apt_install[@]}" debootstrap:debootstrap
include=()
case "$mirror" in
  https://*)
    # an https mirror: debootstrap's wget here and apt in the image need the CA certificates
    "${apt_install[@]}" ca-certificates:update-ca-certificates
    include=(--include=ca-certificates) ;;
esac
rootfs="$(mktemp -d /tmp/gaitpref-rootfs.XXXXXX)"
trap 'rm -rf "$rootfs"' EXIT
echo "debootstrap bookworm from $mirror into $rootfs"
debootstrap --variant=minbase "${include[@]}" bookworm "$rootfs" "$mirror" >"$rootfs.log" 2>&1 || {
  tail -n 30 "$rootfs.log" >&2
  exit 1
}
rm -f "$rootfs.log"
tar -C "$rootfs" -c . | docker import - "$image" >/dev/null
echo "base image $image imported"
