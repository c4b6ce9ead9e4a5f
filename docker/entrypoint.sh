#!/bin/sh
# Entrypoint of the compose services: runs `hunt "$@"` as a child, forwards SIGTERM/SIGINT to it
# and waits until it has really ended (the recorder finishes its file on SIGTERM), then:
#
#   HUNT_HOLD=1           after a clean exit (status 0) keep the container up, idle, until it is
#                         stopped (then exit 0). Robots and the recorder end by themselves when
#                         the run is done; holding them means the first container to exit is
#                         the world, so `docker compose up --exit-code-from world` ends the stack
#                         when the run ends and reports the world's status.
#   HUNT_WAIT_GONE=KEY    after hunt exits, wait (at most HUNT_WAIT_GONE_S s, default 30) until
#                         the liveliness token KEY vanished: the world waits for the recorder to
#                         finish before its exit stops the stack.
#
# Without these variables it behaves like `hunt` itself, exit status included.
set -u

child=
stopping=0
forward() { stopping=1; [ -n "$child" ] && kill -s "$1" "$child" 2>/dev/null; }
trap 'forward TERM' TERM
trap 'forward INT' INT

hunt "$@" &
child=$!
# `wait` returns early (status > 128) when a trapped signal arrives: wait again until it is gone
while :; do
    wait "$child"
    status=$?
    kill -0 "$child" 2>/dev/null || break
done
child=

if [ -n "${HUNT_WAIT_GONE:-}" ] && [ "$stopping" = 0 ]; then
    python3 /opt/hunt-docker/probe.py wait-gone "$HUNT_WAIT_GONE" \
        --connect "${HUNT_CONNECT:-tcp/router:7447}" --timeout-s "${HUNT_WAIT_GONE_S:-30}" \
        || echo "entrypoint: $HUNT_WAIT_GONE still alive after ${HUNT_WAIT_GONE_S:-30} s" >&2
fi

if [ "${HUNT_HOLD:-0}" = 1 ] && [ "$status" = 0 ] && [ "$stopping" = 0 ]; then
    echo "entrypoint: hunt $1 ended (status 0); holding until the stack stops" >&2
    trap 'exit 0' TERM INT
    while :; do sleep 3600 & wait $!; done
fi
exit "$status"
