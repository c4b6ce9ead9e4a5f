# huntswarm as a compose stack: router, recorder, world and N robots, one container each.
#
#   docker/build-offline.sh      # once, or: docker compose build (with a registry)
#   docker compose up            # the 4-robot hunt -> runs/compose.mcap; returns when it is done
#   docker compose down -v       # containers, network and the credentials volumes
#
# Services, in the order they start (README "Docker"):
#   init      checks the scenario (HUNT_SCENARIO, HUNT_ARGS), then makes random credentials on
#             the first up, one named volume per service (later ups reuse them), and exits
#   router    zenoh router with authentication and the default-deny ACL of docs/SECURITY.md;
#             --exit-after-run: it ends once the world said "done" and every participant left
#   recorder  starts as root and drops to the owner of the runs/ folder (setpriv), so the
#             recording belongs to whoever owns the clone's runs/; serves the live view
#             (Foxglove WebSocket) on 127.0.0.1:${HUNT_LIVE_PORT:-8765} of the host
#   world     waits for the recorder's token (nothing is lost), then for run.robots robots
#   robot     scaled; each retries its join for up to 120 s; the world assigns the ids
#   report    prints `hunt report` of the recording once world, recorder and router ended with
#             status 0. It is the reason `docker compose up` exits non-zero when the world fails:
#             Compose v2 returns 0 whatever the containers' statuses, but not when a
#             `service_completed_successfully` dependency fails. (`up -d` waits for it too, so
#             detached runs start `up -d robot`, the stack without the report: README.)
#
# Access control is always on: each service mounts only its own secret volume at /run/secrets;
# the router's holds the dictionary. The robot service is scaled, so all its replicas share the
# role-level user `robot`: no robot can read truth or pose as the world, but robots of the
# service can pose as each other. One user per robot: docker/compose.per-robot.yaml. Your own
# credentials (`hunt credentials DIR --for-compose`): docker/compose.secrets-dir.yaml.
#
# Ordering is done by the entrypoint (docker/entrypoint.sh: wait for the router's port, for the
# recorder's token), not by health checks: on Docker 20.10 a check runs every `interval` for
# the container's whole life and costs the engine ~45 ms CPU each, whatever it runs. The checks
# below are for `docker compose ps` only: a file the entrypoint touches once the service is
# ready, looked at every 30 s.
#
# Environment (all optional):
#   HUNT_SCENARIO  built-in name (hunt, follow, cover) or /scenarios/FILE.toml (./scenarios is
#                  mounted there); default hunt. `hunt world` waits for run.robots robots:
#                  keep the robot replicas >= the scenario's run.robots.
#   HUNT_ARGS      scenario overrides given to the init check, the world and the recorder, e.g.
#                  "--duration 20 --seed 3 --set control.kp=4"; default none
#   HUNT_CLOCK     lockstep | realtime; default lockstep
#   HUNT_RUN       run name (keys hunt/NAME/**) and recording name runs/NAME.mcap; default compose
#   HUNT_ROBOTS    robot containers at start; default 4 (`--scale robot=6` overrides)
#   HUNT_RUNS_DIR  host folder of the recordings, bind-mounted at /runs; default ./runs (in the
#                  repository, so it exists owned by whoever cloned it)
#   HUNT_IMAGE     the image; default huntswarm:latest
#   HUNT_LIVE_PORT the host port of the live view, ws://127.0.0.1:PORT (loopback only); default
#                  8765, the Foxglove app's default connection
x-hunt: &hunt
  image: ${HUNT_IMAGE:-huntswarm:latest}
  build: .
  entrypoint: ["/opt/hunt-docker/entrypoint.sh"]
  init: false

x-ready: &ready
  test: ["CMD", "test", "-f", "/tmp/ready"]
  interval: 30s
  timeout: 5s
  retries: 3

# Two networks: the robots (and every service without its own list) are on `default` with
# the router; the router, world and recorder are also on `core`. Robots reach the router and
# nothing else, so the recorder's live view (the truth, unauthenticated) is out of their reach.
networks:
  default: {}
  core: {}

volumes:
  secret-users: {}     # the router's dictionary: every user and its password
  secret-world: {}
  secret-recorder: {}
  secret-robot: {}

services:
  init:
    <<: *hunt
    user: "0:0"  # writes the fresh (root-owned) volumes
    entrypoint: ["python3", "/opt/hunt-docker/init.py"]
    command: ${HUNT_SCENARIO:-hunt} ${HUNT_ARGS:-}
    volumes:
      - secret-users:/secrets/users
      - secret-world:/secrets/world
      - secret-recorder:/secrets/recorder
      - secret-robot:/secrets/robot
      - ./scenarios:/scenarios:ro

  router:
    <<: *hunt
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--dictionary", "/run/secrets/users",
              "--run", "${HUNT_RUN:-compose}", "--exit-after-run"]
    environment:
      HUNT_READY: tcp:127.0.0.1:7447
    volumes:
      - secret-users:/run/secrets:ro
    networks: [default, core]
    depends_on:
      init:
        condition: service_completed_successfully
    healthcheck: *ready

  recorder:
    <<: *hunt
    user: "0:0"  # the entrypoint drops to the owner of /runs before anything else runs
    environment:
      HUNT_AS_OWNER_OF: /runs
      HUNT_WAIT_TCP: router:7447
      HUNT_READY: alive:hunt/${HUNT_RUN:-compose}/recorder/alive
      HOME: /tmp
      HUNT_ZENOH_USER: recorder
      HUNT_ZENOH_PASSWORD_FILE: /run/secrets/recorder
    # --live: the run live over the Foxglove WebSocket protocol (README "Watch a run live"); it
    # listens on every address of its container (network `core` only: no robot reaches it),
    # published on the host's loopback only
    command: >-
      record /runs/${HUNT_RUN:-compose}.mcap ${HUNT_SCENARIO:-hunt} ${HUNT_ARGS:-}
      --clock ${HUNT_CLOCK:-lockstep} --connect tcp/router:7447 --run ${HUNT_RUN:-compose}
      --live 0.0.0.0:8765
    ports:
      - "127.0.0.1:${HUNT_LIVE_PORT:-8765}:8765"
    networks: [core]
    volumes:
      - secret-recorder:/run/secrets:ro
      - ${HUNT_RUNS_DIR:-./runs}:/runs
      - ./scenarios:/scenarios:ro
    depends_on:
      router:
        condition: service_started
    healthcheck: *ready
    stop_grace_period: 120s  # on SIGTERM it writes what it has received: let it finish

  world:
    <<: *hunt
    environment:
      HUNT_WAIT_TCP: router:7447
      HUNT_WAIT_ALIVE: hunt/${HUNT_RUN:-compose}/recorder/alive
      HUNT_ZENOH_USER: world
      HUNT_ZENOH_PASSWORD_FILE: /run/secrets/world
    command: >-
      world ${HUNT_SCENARIO:-hunt} ${HUNT_ARGS:-} --clock ${HUNT_CLOCK:-lockstep}
      --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --start-timeout-s 120
    networks: [core]
    volumes:
      - secret-world:/run/secrets:ro
      - ./scenarios:/scenarios:ro
    depends_on:
      recorder:
        condition: service_started

  robot:
    <<: *hunt
    environment:
      HUNT_WAIT_TCP: router:7447
      HUNT_ZENOH_USER: robot  # role-level: any robot id (docs/SECURITY.md)
      HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot
    # no --id: the world's join assigns one; retries until the world answers
    command: >-
      agent --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --join-timeout-s 120
    volumes:
      - secret-robot:/run/secrets:ro
    scale: ${HUNT_ROBOTS:-4}
    depends_on:
      world:
        condition: service_started

  report:
    <<: *hunt
    user: "0:0"  # drops to the owner of /runs, like the recorder
    environment:
      HUNT_AS_OWNER_OF: /runs
      HOME: /tmp
    command: ["report", "/runs/${HUNT_RUN:-compose}.mcap"]
    volumes:
      - ${HUNT_RUNS_DIR:-./runs}:/runs:ro
    depends_on:
      world:
        condition: service_completed_successfully
      recorder:
        condition: service_completed_successfully
      router:
        condition: service_completed_successfully
