# huntswarm as a compose stack: router, recorder, world and N robots, one container each.
#
#   docker/build-offline.sh                    # or: docker compose build (with a registry)
#   hunt credentials secrets --for-compose     # once: random passwords (docs/SECURITY.md)
#   mkdir -p runs && UID=$(id -u) GID=$(id -g) docker compose up --exit-code-from world
#
# Access control is always on: the router authenticates every container (usrpwd) and applies
# the default-deny ACL of docs/SECURITY.md. Each service gets only its own secret. The robot
# service is scaled, so all its replicas share the role-level user `robot`: no robot can read
# truth or pose as the world, but robots of the service can pose as each other. For one user
# per robot, declare the robots one by one: docker/compose.per-robot.yaml.
#
# Environment (all optional):
#   HUNT_SCENARIO  built-in name (hunt, follow, cover) or /scenarios/FILE.toml (./scenarios is
#                  mounted there); default hunt. Note `hunt world` waits for run.robots robots:
#                  keep the robot replicas >= the scenario's run.robots.
#   HUNT_ARGS      scenario overrides given to both the world and the recorder, e.g.
#                  "--duration 20 --seed 3 --set control.kp=4"; default none
#   HUNT_CLOCK     lockstep | realtime; default lockstep
#   HUNT_RUN       run name (keys hunt/NAME/**) and recording name runs/NAME.mcap; default compose
#   HUNT_ROBOTS    robot containers at start; default 4 (`--scale robot=6` overrides)
#   HUNT_RUNS_DIR  host folder of the recordings, bind-mounted at /runs; default ./runs (create it
#                  first, else Docker creates it owned by root)
#   UID, GID       owner of the recording (bash does not export UID: pass it); default 1000
#   HUNT_SECRETS_DIR  the directory of `hunt credentials DIR --for-compose`; default ./secrets
x-hunt: &hunt
  image: ${HUNT_IMAGE:-huntswarm:latest}
  build: .
  entrypoint: ["/opt/hunt-docker/entrypoint.sh"]
  init: false

secrets:
  users:  # the router's dictionary: every user and its password
    file: ${HUNT_SECRETS_DIR:-./secrets}/users
  world:
    file: ${HUNT_SECRETS_DIR:-./secrets}/world
  recorder:
    file: ${HUNT_SECRETS_DIR:-./secrets}/recorder
  robot:
    file: ${HUNT_SECRETS_DIR:-./secrets}/robot

services:
  router:
    <<: *hunt
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--dictionary", "/run/secrets/users",
              "--run", "${HUNT_RUN:-compose}"]
    secrets: [users]
    healthcheck:
      test: ["CMD", "python3", "/opt/hunt-docker/probe.py", "tcp", "127.0.0.1:7447"]
      interval: 1s
      timeout: 3s
      retries: 30

  recorder:
    <<: *hunt
    user: "${UID:-1000}:${GID:-1000}"
    environment:
      HUNT_HOLD: "1"
      HOME: /tmp
      HUNT_ZENOH_USER: recorder
      HUNT_ZENOH_PASSWORD_FILE: /run/secrets/recorder
    secrets: [recorder]
    command: >-
      record /runs/${HUNT_RUN:-compose}.mcap ${HUNT_SCENARIO:-hunt} ${HUNT_ARGS:-}
      --clock ${HUNT_CLOCK:-lockstep} --connect tcp/router:7447 --run ${HUNT_RUN:-compose}
    volumes:
      - ${HUNT_RUNS_DIR:-./runs}:/runs
      - ./scenarios:/scenarios:ro
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      # its liveliness token is declared once it has subscribed to hunt/RUN/**
      test: ["CMD", "python3", "/opt/hunt-docker/probe.py", "alive", "hunt/${HUNT_RUN:-compose}/recorder/alive"]
      interval: 1s
      timeout: 5s
      retries: 30
    stop_grace_period: 120s  # on SIGTERM it writes what it has received: let it finish

  world:
    <<: *hunt
    environment:
      HUNT_WAIT_GONE: "hunt/${HUNT_RUN:-compose}/recorder/alive"
      HUNT_ZENOH_USER: world
      HUNT_ZENOH_PASSWORD_FILE: /run/secrets/world
    secrets: [world]
    command: >-
      world ${HUNT_SCENARIO:-hunt} ${HUNT_ARGS:-} --clock ${HUNT_CLOCK:-lockstep}
      --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --start-timeout-s 120
    volumes:
      - ./scenarios:/scenarios:ro
    depends_on:
      router:
        condition: service_healthy
      recorder:
        condition: service_healthy

  robot:
    <<: *hunt
    environment:
      HUNT_HOLD: "1"
      HUNT_ZENOH_USER: robot  # role-level: any robot id (docs/SECURITY.md)
      HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot
    secrets: [robot]
    # no --id: the world's join assigns one; retries until the world answers
    command: >-
      agent --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --join-timeout-s 120
    scale: ${HUNT_ROBOTS:-4}
    depends_on:
      router:
        condition: service_healthy
      world:
        condition: service_started
