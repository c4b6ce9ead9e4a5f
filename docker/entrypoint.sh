#!/bin/sh
# Entrypoint of the compose services: runs `hunt "$@"` as a child, forwards SIGTERM/SIGINT to it
# and waits until it has really ended (the recorder finishes its file on SIGTERM), then exits
# with its status. Optional steps, each set by one variable:
#
#   HUNT_AS_OWNER_OF=DIR  started as root: run hunt (and the probes below) as the owner (uid and
#                         gid) of DIR, through `setpriv --reuid --regid --clear-groups`. The
#                         recorder writes the host's runs/ folder as whoever owns it.
#   HUNT_WAIT_TCP=H:P     before hunt: wait until H:P accepts TCP (the router), at most
#                         HUNT_WAIT_S s (default 120); status 1 if it never does.
#   HUNT_WAIT_ALIVE=KEY   before hunt: wait until the liveliness token KEY is visible through the
#                         router (the world waits for the recorder's token: nothing is lost),
#                         at most HUNT_WAIT_S s; status 1 if it never is.
#   HUNT_MESH_LISTEN=EP, HUNT_MESH_CONNECT=EP
#                         `hunt router` only: add --listen EP / --connect EP --user router
#                         --password-file /run/secrets/router (docker/stack.yaml, several nodes)
#   HUNT_READY=tcp:H:P | alive:KEY
#                         once hunt runs and H:P accepts TCP / the token KEY is visible, touch
#                         /tmp/ready (the health check is `test -f /tmp/ready`: no python, no
#                         zenoh session per check). Removed at start: a restarted container (the
#                         second `docker compose up`) is not ready before its process is.
#
# The ordering of the stack is done here, not by health checks: Docker 20.10 runs a health check
# every `interval` for the container's whole life, and each check costs the engine ~45 ms of CPU
# whatever its command (measured, docs: README "Docker"), so fast checks for a fast start-up
# would cost a few % of a core for ever.
set -u

READY=/tmp/ready
rm -f "$READY"
child=
stopping=0
forward() { stopping=1; [ -n "$child" ] && kill -s "$1" "$child" 2>/dev/null; }
trap 'forward TERM' TERM
trap 'forward INT' INT

as_user=
if [ -n "${HUNT_AS_OWNER_OF:-}" ] && [ "$(id -u)" = 0 ]; then
    owner=$(stat -c %u "$HUNT_AS_OWNER_OF") && group=$(stat -c %g "$HUNT_AS_OWNER_OF") || exit 1
    as_user="setpriv --reuid=$owner --regid=$group --clear-groups --"
fi

# run "$@" as a child, in the background, and wait for it (signals interrupt `wait`, not a
# foreground command); sets $status
run_child() {
    # shellcheck disable=SC2086
    $as_user "$@" &
    child=$!
    while :; do
        wait "$child"
        status=$?
        kill -0 "$child" 2>/dev/null || break
    done
    child=
}

tcp_open() {  # HOST:PORT accepts a connection (bash's /dev/tcp; python without bash)
    if command -v bash >/dev/null 2>&1; then
        bash -c "exec 3<>/dev/tcp/${1%:*}/${1##*:}" 2>/dev/null
    else
        python3 /opt/hunt-docker/probe.py tcp "$1"
    fi
}

wait_tcp() {  # HOST:PORT [seconds]
    t=0
    while ! tcp_open "$1"; do
        [ "$stopping" = 1 ] && return 1
        t=$((t + 1))
        [ "$t" -gt $(( ${2:-${HUNT_WAIT_S:-120}} * 10 )) ] && return 1
        sleep 0.1
    done
}

probe() { python3 /opt/hunt-docker/probe.py "$@" --connect "${HUNT_CONNECT:-tcp/router:7447}"; }

if [ -n "${HUNT_WAIT_TCP:-}" ]; then
    wait_tcp "$HUNT_WAIT_TCP" || {
        [ "$stopping" = 1 ] && exit 143
        echo "entrypoint: $HUNT_WAIT_TCP accepted no connection within ${HUNT_WAIT_S:-120} s" >&2; exit 1; }
fi
if [ -n "${HUNT_WAIT_ALIVE:-}" ]; then
    run_child python3 /opt/hunt-docker/probe.py wait-alive "$HUNT_WAIT_ALIVE" \
        --connect "${HUNT_CONNECT:-tcp/router:7447}" --timeout-s "${HUNT_WAIT_S:-120}"
    [ "$stopping" = 1 ] && exit 143
    [ "$status" = 0 ] || { echo "entrypoint: no $HUNT_WAIT_ALIVE within ${HUNT_WAIT_S:-120} s" >&2; exit 1; }
fi

if [ -n "${HUNT_READY:-}" ]; then
    (
        case "$HUNT_READY" in
            tcp:*) wait_tcp "${HUNT_READY#tcp:}" 60 ;;
            alive:*) $as_user python3 /opt/hunt-docker/probe.py wait-alive "${HUNT_READY#alive:}" \
                         --connect "${HUNT_CONNECT:-tcp/router:7447}" --timeout-s 60 ;;
            *) false ;;
        esac && touch "$READY"
    ) &
fi

# the router of the Swarm stack (docker/stack.yaml): its mesh endpoints from the environment,
# so one global service serves one node (none) and several (a tls/ listener and link)
if [ "${1:-}" = router ]; then
    [ -n "${HUNT_MESH_LISTEN:-}" ] && set -- "$@" --listen "$HUNT_MESH_LISTEN"
    [ -n "${HUNT_MESH_CONNECT:-}" ] && set -- "$@" --connect "$HUNT_MESH_CONNECT" \
        --user router --password-file "${HUNT_ROUTER_PASSWORD_FILE:-/run/secrets/router}"
fi

run_child hunt "$@"
exit "$status"
