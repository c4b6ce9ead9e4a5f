#!/bin/sh
# Make `docker compose` (Compose v2, the CLI plugin) available when it is missing.
#
# Debian bookworm has only Compose v1 (`docker-compose` 1.29). Debian trixie's `docker-compose`
# package carries the v2 plugin as one static-enough binary
# (usr/libexec/docker/cli-plugins/docker-compose, needs libc6 >= 2.34: bookworm has 2.36).
# This script fetches that package with apt-get pointed at a temporary sources list naming the
# trixie suite of this machine's own Debian mirror (read from the apt sources at run time),
# unpacks it with dpkg-deb and copies the binary to ~/.docker/cli-plugins/. The machine's apt
# state (sources, lists, caches) is not touched.
#
# Usage: docker/get-compose-v2.sh       (idempotent: does nothing when `docker compose` works)
# Env:   HUNT_COMPOSE_SUITE (default trixie), HUNT_COMPOSE_PLUGIN_DIR (default ~/.docker/cli-plugins)
set -eu

SUITE=${HUNT_COMPOSE_SUITE:-trixie}
DEST=${HUNT_COMPOSE_PLUGIN_DIR:-$HOME/.docker/cli-plugins}
say() { echo "get-compose-v2: $*" >&2; }

if docker compose version >/dev/null 2>&1; then
    say "$(docker compose version) already available"
    exit 0
fi
command -v apt-get >/dev/null 2>&1 || { say "needs apt-get (a Debian host)"; exit 1; }

# The first http(s) URI of the host's apt sources that is a Debian archive (not -security).
apt_mirror() {
    {
        for f in /etc/apt/sources.list.d/*.sources; do
            [ -f "$f" ] || continue
            awk '
                /^[[:space:]]*$/ { if (u != "" && s ~ /(^| )(bookworm|trixie|stable|testing)( |$)/) print u; u = ""; s = ""; next }
                tolower($1) == "uris:"   { u = $2 }
                tolower($1) == "suites:" { $1 = ""; s = $0 " " }
                END { if (u != "" && s ~ /(^| )(bookworm|trixie|stable|testing)( |$)/) print u }' "$f"
        done
        for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
            [ -f "$f" ] || continue
            awk '$1 == "deb" {
                i = 2; if ($i ~ /^\[/) { while ($i !~ /\]$/) i++; i++ }
                if ($(i + 1) ~ /^(bookworm|trixie|stable|testing)$/) print $i }' "$f"
        done
    } | grep -E '^https?://' | grep -v security | head -n 1
}

MIRROR=$(apt_mirror)
[ -n "$MIRROR" ] || { say "no Debian mirror in this machine's apt sources"; exit 1; }
TMP=$(mktemp -d /tmp/hunt-compose-v2.XXXXXX)
trap 'rm -rf "$TMP"' EXIT
mkdir -p "$TMP/lists/partial" "$TMP/deb"
KEYRING=/usr/share/keyrings/debian-archive-keyring.gpg
if [ -f "$KEYRING" ]; then
    echo "deb [signed-by=$KEYRING] $MIRROR $SUITE main" >"$TMP/sources.list"
else
    echo "deb $MIRROR $SUITE main" >"$TMP/sources.list"
fi
# only the temporary list, lists and no package caches: the host's apt state stays as it was
set -- -o "Dir::Etc::sourcelist=$TMP/sources.list" -o "Dir::Etc::sourceparts=-" \
    -o "Dir::State::Lists=$TMP/lists" -o "Dir::Cache::pkgcache=" -o "Dir::Cache::srcpkgcache=" \
    -o "APT::Get::List-Cleanup=0"
say "fetching Debian $SUITE's docker-compose package from the host's mirror"
apt-get "$@" -qq update >"$TMP/log" 2>&1 || { cat "$TMP/log" >&2; exit 1; }
(cd "$TMP/deb" && apt-get "$@" -qq download docker-compose) >"$TMP/log" 2>&1 \
    || { cat "$TMP/log" >&2; exit 1; }
dpkg-deb -x "$TMP"/deb/docker-compose_*.deb "$TMP/root"
BIN="$TMP/root/usr/libexec/docker/cli-plugins/docker-compose"
[ -x "$BIN" ] || { say "the package has no usr/libexec/docker/cli-plugins/docker-compose"; exit 1; }
mkdir -p "$DEST"
cp "$BIN" "$DEST/docker-compose.tmp" && mv "$DEST/docker-compose.tmp" "$DEST/docker-compose"
say "installed $DEST/docker-compose: $(docker compose version)"
