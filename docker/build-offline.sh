#!/bin/sh
# Build the huntswarm image on a machine without an image registry (and, in the build, without
# PyPI). Works from a clean checkout; every step is skipped when its result already exists.
#
#   1. Base image: if huntswarm-base:bookworm (a project tag, so the official python image of
#      the user's machine is never shadowed) is not present locally, debootstrap a minimal Debian
#      bookworm root file system with python3 + venv and `docker import` it under that tag. The
#      Debian mirror is read from this machine's apt sources at run time. Installs debootstrap
#      with apt-get if it is missing.
#   2. Wheels: the host's pip builds/downloads the project's dependencies (plus the build
#      backend) into build/wheels/ (inside the build context, gitignored). The Dockerfile then
#      installs with `pip install --no-index --find-links build/wheels`.
#   3. docker build --build-arg BASE_IMAGE=huntswarm-base:bookworm -t "$HUNT_IMAGE" .
#      (the Dockerfile's own default base is the official python:3.11-slim)
#
# Usage: docker/build-offline.sh            (from anywhere inside the checkout)
# Env:   HUNT_IMAGE (default huntswarm:latest), HUNT_BASE_IMAGE (default huntswarm-base:bookworm;
#        an existing image such as python:3.11-slim is used as it is), PYTHON (host python 3.11 with pip; default python3),
#        HUNT_REBUILD_BASE=1 to re-import the base image, HUNT_REBUILD_WHEELS=1 to refetch wheels.
set -eu

ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
IMAGE=${HUNT_IMAGE:-huntswarm:latest}
PYTHON=${PYTHON:-python3}
WHEELS=build/wheels
BASE=${HUNT_BASE_IMAGE:-huntswarm-base:bookworm}
SUITE=bookworm  # Debian 12: python3 is 3.11
t0=$(date +%s)
say() { echo "build-offline: [$(( $(date +%s) - t0 )) s] $*" >&2; }

# The first http(s) Debian mirror of the host's apt sources that serves $SUITE (not -security).
apt_mirror() {
    {
        # deb822 (.sources): pair each URIs: with the Suites: of the same stanza
        for f in /etc/apt/sources.list.d/*.sources; do
            [ -f "$f" ] || continue
            awk -v suite="$SUITE" '
                /^[[:space:]]*$/ { if (u != "" && s ~ ("(^| )" suite "( |$)")) print u; u = ""; s = ""; next }
                tolower($1) == "uris:"   { u = $2 }
                tolower($1) == "suites:" { $1 = ""; s = $0 " " }
                END { if (u != "" && s ~ ("(^| )" suite "( |$)")) print u }' "$f"
        done
        # one-line format
        for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
            [ -f "$f" ] || continue
            awk -v suite="$SUITE" '$1 == "deb" {
                i = 2; if ($i ~ /^\[/) { while ($i !~ /\]$/) i++; i++ }
                if ($(i + 1) == suite) print $i }' "$f"
        done
    } | grep -E '^https?://' | grep -v security | head -n 1
}

# ------------------------------------------------------------------ 1. base image
if [ "${HUNT_REBUILD_BASE:-0}" != 1 ] && docker image inspect "$BASE" >/dev/null 2>&1; then
    say "base image $BASE present; not importing"
else
    case "$BASE" in
        huntswarm-base:*) ;;
        *) echo "build-offline: base image $BASE is not present (only huntswarm-base:* tags are made here)" >&2
           exit 1 ;;
    esac
    MIRROR=$(apt_mirror)
    [ -n "$MIRROR" ] || { echo "build-offline: no $SUITE mirror in this machine's apt sources" >&2; exit 1; }
    if ! command -v debootstrap >/dev/null 2>&1; then
        say "installing debootstrap with apt-get"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null
    fi
    ROOTFS=$(mktemp -d /var/tmp/huntswarm-rootfs.XXXXXX)
    trap 'rm -rf "$ROOTFS"' EXIT
    say "debootstrap $SUITE (python3, python3-venv) from the host's mirror into $ROOTFS"
    debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
        "$SUITE" "$ROOTFS" "$MIRROR" >"$ROOTFS.log" 2>&1 \
        || { tail -n 20 "$ROOTFS.log" >&2; rm -f "$ROOTFS.log"; exit 1; }
    rm -f "$ROOTFS.log"
    rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/*
    say "docker import as $BASE"
    tar -C "$ROOTFS" -c . | docker import \
        -c 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        -c 'ENV LANG=C.UTF-8' -c 'CMD ["python3"]' \
        -m "debootstrap --variant=minbase $SUITE + python3 (huntswarm docker/build-offline.sh)" \
        - "$BASE" >/dev/null
    rm -rf "$ROOTFS"
    trap - EXIT
fi

# ------------------------------------------------------------------ 2. wheels
STAMP=$( (cat pyproject.toml; "$PYTHON" -c 'import sys, platform; print(sys.version_info[:2], platform.machine())') | sha256sum | cut -d' ' -f1)
if [ "${HUNT_REBUILD_WHEELS:-0}" != 1 ] && [ -f "$WHEELS/.stamp" ] && [ "$(cat "$WHEELS/.stamp")" = "$STAMP" ]; then
    say "wheels in $WHEELS up to date; not fetching"
else
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' \
        || echo "build-offline: warning: $PYTHON is not Python 3.11; its wheels may not fit the image" >&2
    rm -rf "$WHEELS" && mkdir -p "$WHEELS"
    say "pip wheel: the project's dependencies into $WHEELS"
    "$PYTHON" -m pip wheel -q --wheel-dir "$WHEELS" . 
    rm -f "$WHEELS"/huntswarm-*.whl  # the image builds the project from the source it copies
    say "pip download: the build backend (setuptools, wheel)"
    "$PYTHON" -m pip download -q --only-binary=:all: --dest "$WHEELS" 'setuptools>=64' wheel
    echo "$STAMP" >"$WHEELS/.stamp"
fi

# ------------------------------------------------------------------ 3. the image
say "docker build --build-arg BASE_IMAGE=$BASE -t $IMAGE ."
docker build -q --build-arg BASE_IMAGE="$BASE" -t "$IMAGE" . >/dev/null
say "built $IMAGE"
