# Shared by docker/smoke.sh and docker/faults.sh (sourced, from the repository root): which
# container engine to use, the compose command, and the images' build.
#
# With podman and no BASE_IMAGE given, the base image is built from Debian's packages
# with debootstrap (no Docker Hub needed) as localhost/debian-py:bookworm.

# Print the engine to use (docker, else podman with podman-compose); fail if none is usable.
detect() {
  if command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1 && docker compose version >/dev/null 2>&1; then
    echo docker
  elif command -v podman >/dev/null 2>&1 && podman info >/dev/null 2>&1 && compose_cmd >/dev/null 2>&1; then
    echo podman
  else
    return 1
  fi
}

compose_cmd() {
  if command -v podman-compose >/dev/null 2>&1; then command -v podman-compose
  elif [ -x .venv/bin/podman-compose ]; then echo .venv/bin/podman-compose
  else return 1
  fi
}

# The compose command line for engine $1 and project $2, in the array "compose".
set_compose() {
  if [ "$1" = docker ]; then
    compose=(docker compose)
  else
    compose=("$(compose_cmd)")
  fi
  compose+=(-f docker/compose.yaml -p "$2")
}

# Build localhost/trfp-service:latest and localhost/trfp-lb:latest with engine $1 (the
# "compose" array set); $2 names the caller in its messages.
build_images() {
  local engine=$1 who=$2
  if [ "$engine" = podman ]; then
    local base=${BASE_IMAGE:-localhost/debian-py:bookworm}
    if [ -z "${BASE_IMAGE:-}" ] && ! podman image exists "$base"; then
      command -v debootstrap >/dev/null || { echo "$who: need debootstrap to build $base" >&2; return 1; }
      local mirror rootfs
      mirror=$(awk '/^URIs:/ { print $2; exit } /^deb / { print $2; exit }' /etc/apt/sources.list.d/* /etc/apt/sources.list 2>/dev/null || true)
      rootfs=$(mktemp -d)
      echo "$who: building $base with debootstrap from ${mirror:-http://deb.debian.org/debian}"
      debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
        bookworm "$rootfs" "${mirror:-http://deb.debian.org/debian}" >/dev/null
      # Package caches, docs and locales are of no use in an image.
      rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
        "$rootfs"/usr/share/doc "$rootfs"/usr/share/man "$rootfs"/usr/share/locale
      tar -C "$rootfs" -c . | podman import - "$base" >/dev/null 2>&1
      rm -rf "$rootfs"
    fi
    # pip and apt inside the build reach their registries through the host's network and CA bundle.
    local ca=/etc/ssl/certs/ca-certificates.crt
    local build=(podman build -q --format docker --network=host -v "$ca:$ca:ro" --build-arg "BASE_IMAGE=$base")
    echo "$who: building images with podman on $base"
    "${build[@]}" -f docker/Dockerfile -t localhost/trfp-service:latest . >/dev/null
    "${build[@]}" -f docker/Dockerfile.lb -t localhost/trfp-lb:latest . >/dev/null
  else
    echo "$who: building images with docker"
    "${compose[@]}" build -q
  fi
}
