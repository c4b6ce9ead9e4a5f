# huntswarm on Docker Swarm (`docker stack deploy`): one router per node, world, recorder and
# robots on any node, credentials as Swarm secrets (README "Several machines").
#
#   hunt credentials creds --robots 0 --for-compose --router swarm=NODE1_IP,NODE2_IP,...
#   docker/build-offline.sh                      # on every node (or push the image to a registry)
#   HUNT_CREDS=$PWD/creds HUNT_RUNS_DIR=$PWD/runs docker stack deploy -c docker/stack.yaml hunt
#   docker service logs -f hunt_world            # the run; the recording: runs/$HUNT_RUN.mcap
#   docker stack rm hunt
#
# Every service is on the node's own network (`host`): a process connects to the router of its
# own node on tcp/127.0.0.1:$HUNT_PORT (loopback: nothing but the router is reachable from the
# network), which is why the router is a global service (one task per node). The routers of
# several nodes link with mutual TLS: on every node the router listens on tls/0.0.0.0:7448 and
# connects to HUNT_MESH_CONNECT (e.g. tls/NODE1_IP:7448, the first node's; that node's own
# router then tries a link to itself, which never comes up: measured, no error, no link). The one router
# certificate (`--router swarm=...`) names every node's address, since a global service has one
# set of secrets. One node: leave HUNT_MESH_CONNECT empty (the default) and HUNT_MESH_LISTEN too.
#
# Robots are a replicated service, so they share the role-level user `robot` (docs/SECURITY.md:
# no truth, no other robot's sense, never the world, but they can pose as each other).
# The recorder runs on a manager node (its file goes to HUNT_RUNS_DIR of that node). Each task
# runs once (restart on failure only): the routers (--exit-after-run), the world, the recorder
# and the robots end with the run; `docker stack rm` then removes the stack.
#
# Environment (HUNT_CREDS required):
#   HUNT_CREDS        absolute path of the `hunt credentials --router` directory (Swarm secrets)
#   HUNT_RUNS_DIR     absolute path of the recordings' folder on the manager; default /tmp
#   HUNT_IMAGE        default huntswarm:latest;  HUNT_PORT  the routers' local port, default 7447
#   HUNT_SCENARIO, HUNT_ARGS, HUNT_CLOCK, HUNT_RUN, HUNT_ROBOTS: as in compose.yaml
#   HUNT_MESH_LISTEN  e.g. tls/0.0.0.0:7448 (several nodes); default: none
#   HUNT_MESH_CONNECT e.g. tls/NODE1_IP:7448 (several nodes); default: none
version: "3.8"

x-hunt: &hunt
  image: ${HUNT_IMAGE:-huntswarm:latest}
  entrypoint: ["/opt/hunt-docker/entrypoint.sh"]
  networks: [hostnet]

x-once: &once
  restart_policy:
    condition: on-failure
    max_attempts: 3

networks:
  hostnet:
    external: true
    name: host

secrets:
  users: {file: "${HUNT_CREDS}/users"}  # HUNT_CREDS unset: "open /users: no such file"
  world: {file: "${HUNT_CREDS}/world"}
  recorder: {file: "${HUNT_CREDS}/recorder"}
  robot: {file: "${HUNT_CREDS}/robot"}
  router: {file: "${HUNT_CREDS}/router"}
  tls-ca: {file: "${HUNT_CREDS}/tls/ca.pem"}
  tls-cert: {file: "${HUNT_CREDS}/tls/swarm.pem"}
  tls-key: {file: "${HUNT_CREDS}/tls/swarm.key"}

services:
  router:
    <<: *hunt
    # HUNT_MESH: the mesh options, read by the entrypoint (empty on one node)
    environment:
      HUNT_MESH_LISTEN: "${HUNT_MESH_LISTEN:-}"
      HUNT_MESH_CONNECT: "${HUNT_MESH_CONNECT:-}"
    command: ["router", "--listen", "tcp/127.0.0.1:${HUNT_PORT:-7447}", "--dictionary", "/run/secrets/users",
              "--run", "${HUNT_RUN:-swarm}", "--exit-after-run",
              "--tls-ca", "/run/secrets/tls-ca", "--tls-cert", "/run/secrets/tls-cert",
              "--tls-key", "/run/secrets/tls-key"]
    secrets: [users, router, tls-ca, tls-cert, tls-key]
    deploy:
      mode: global
      <<: *once

  recorder:
    <<: *hunt
    user: "0:0"  # the entrypoint drops to the owner of /runs
    environment:
      HUNT_AS_OWNER_OF: /runs
      HUNT_WAIT_TCP: 127.0.0.1:${HUNT_PORT:-7447}
      HUNT_CONNECT: tcp/127.0.0.1:${HUNT_PORT:-7447}
      HOME: /tmp
      HUNT_ZENOH_USER: recorder
      HUNT_ZENOH_PASSWORD_FILE: /run/secrets/recorder
    command: >-
      record /runs/${HUNT_RUN:-swarm}.mcap ${HUNT_SCENARIO:-hunt} ${HUNT_ARGS:-}
      --clock ${HUNT_CLOCK:-lockstep} --connect tcp/127.0.0.1:${HUNT_PORT:-7447} --run ${HUNT_RUN:-swarm}
    secrets: [recorder]
    volumes:
      - ${HUNT_RUNS_DIR:-/tmp}:/runs
    stop_grace_period: 120s
    deploy:
      placement:
        constraints: [node.role == manager]
      <<: *once

  world:
    <<: *hunt
    environment:
      HUNT_WAIT_TCP: 127.0.0.1:${HUNT_PORT:-7447}
      HUNT_CONNECT: tcp/127.0.0.1:${HUNT_PORT:-7447}
      HUNT_WAIT_ALIVE: hunt/${HUNT_RUN:-swarm}/recorder/alive
      HUNT_ZENOH_USER: world
      HUNT_ZENOH_PASSWORD_FILE: /run/secrets/world
    command: >-
      world ${HUNT_SCENARIO:-hunt} ${HUNT_ARGS:-} --clock ${HUNT_CLOCK:-lockstep}
      --connect tcp/127.0.0.1:${HUNT_PORT:-7447} --run ${HUNT_RUN:-swarm} --start-timeout-s 120
    secrets: [world]
    deploy:
      <<: *once

  robot:
    <<: *hunt
    environment:
      HUNT_WAIT_TCP: 127.0.0.1:${HUNT_PORT:-7447}
      HUNT_ZENOH_USER: robot
      HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot
    # on a node other than the world's, ride out a cut of the link between the nodes' routers
    command: >-
      agent --connect tcp/127.0.0.1:${HUNT_PORT:-7447} --run ${HUNT_RUN:-swarm} --join-timeout-s 120
      --world-timeout-s 30 --world-grace-s 30
    secrets: [robot]
    deploy:
      replicas: ${HUNT_ROBOTS:-4}
      <<: *once
