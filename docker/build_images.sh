#!/usr/bin/env bash
# Builds GVX's container images with podman from binaries already built on the host (Debian 12):
#   docker/build_images.sh [BUILD_DIR]        (default: $GVX_BUILD, else build/)
# Images: gvx-base (runtime libraries, user gvx), gvx-brickstore, gvx-render (CPU render node).
# If the base image docker.io/library/debian:bookworm-slim is missing (no registry reachable),
# it is made here: debootstrap --variant=minbase bookworm, packed with `podman import`.
# Idempotent: a second run reuses the base image and podman's layer cache.
# Environment: CONTAINERS_CONF (default: docker/containers.conf), DEBIAN_MIRROR, GVX_IMAGE_TAG.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
build="$(realpath "${1:-${GVX_BUILD:-$root/build}}")"
tag="${GVX_IMAGE_TAG:-latest}"
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
base_image="docker.io/library/debian:bookworm-slim"
export CONTAINERS_CONF="${CONTAINERS_CONF:-$here/containers.conf}"

for t in podman debootstrap; do
  command -v "$t" >/dev/null || { echo "build_images.sh: $t is not installed" >&2; exit 2; }
done
bins=(gvx-brickstore gvx-inspect gvx-render gvx-snap)
for b in "${bins[@]}"; do
  [ -x "$build/$b" ] || { echo "build_images.sh: $build/$b is missing: build GVX first" >&2; exit 2; }
done

tmp="$(mktemp -d "${TMPDIR:-/tmp}/gvx-images.XXXXXX")"
trap 'rm -rf "$tmp"' EXIT

t0=$(date +%s)
if ! podman image exists "$base_image"; then
  [ "$(id -u)" = 0 ] || { echo "build_images.sh: making $base_image needs root (debootstrap)" >&2; exit 2; }
  echo "build_images.sh: $base_image not found; making it with debootstrap from $mirror"
  rootfs="$tmp/rootfs"
  debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >"$tmp/debootstrap.log" 2>&1 || {
    tail -20 "$tmp/debootstrap.log" >&2; exit 1; }
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/log/*.log
  tar -C "$rootfs" --numeric-owner -c . | podman import --quiet \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["bash"]' - "$base_image" >/dev/null
  rm -rf "$rootfs"
  echo "build_images.sh: $base_image made in $(( $(date +%s) - t0 )) s"
fi

# Build context: the Dockerfiles and the host's binaries (stripped copies), nothing else.
ctx="$tmp/context"
mkdir -p "$ctx/bin"
cp "$here"/Dockerfile.* "$ctx/"
for b in "${bins[@]}"; do
  cp "$build/$b" "$ctx/bin/$b"
  strip --strip-unneeded "$ctx/bin/$b" 2>/dev/null || true
  touch -d @0 "$ctx/bin/$b"   # same bytes, same layer: podman's cache hits on a rebuild
done

# --format docker keeps HEALTHCHECK (the OCI format has no field for it).
pb() { podman build --format docker --pull=never -q --build-arg "GVX_IMAGE_TAG=$tag" \
         -f "$ctx/$1" -t "$2:$tag" "$ctx" >/dev/null; }
pb Dockerfile.base gvx-base
pb Dockerfile.brickstore gvx-brickstore
pb Dockerfile.render gvx-render

# Every shared library the binaries need is in the image.
missing="$(podman run --rm --no-healthcheck --entrypoint sh "gvx-render:$tag" -c \
  'ldd /usr/local/bin/gvx-* | grep "not found" || true')"
[ -z "$missing" ] || { echo "build_images.sh: libraries missing in the image:" >&2; echo "$missing" >&2; exit 1; }
echo "build_images.sh: gvx-base, gvx-brickstore, gvx-render:$tag built in $(( $(date +%s) - t0 )) s"
