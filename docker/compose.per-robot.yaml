# One user per robot: robots declared one by one instead of the scaled `robot` service.
#
#   hunt credentials secrets --for-compose --robots 4
#   UID=$(id -u) GID=$(id -g) HUNT_ROBOTS=0 \
#     docker compose -f compose.yaml -f docker/compose.per-robot.yaml up --exit-code-from world
#
# HUNT_ROBOTS=0 scales the role-level `robot` service to nothing. robot-<i> may publish only
# hunt/RUN/robot/<i>/..., so no robot can pose as another one (docs/SECURITY.md). Add robot4,
# ... by copying a block (and `--robots N` to `hunt credentials`); keep the count >= the
# scenario's run.robots.
x-robot: &robot
  image: ${HUNT_IMAGE:-huntswarm:latest}
  entrypoint: ["/opt/hunt-docker/entrypoint.sh"]
  init: false
  depends_on:
    router:
      condition: service_healthy
    world:
      condition: service_started

secrets:
  robot-0: {file: "${HUNT_SECRETS_DIR:-./secrets}/robot-0"}
  robot-1: {file: "${HUNT_SECRETS_DIR:-./secrets}/robot-1"}
  robot-2: {file: "${HUNT_SECRETS_DIR:-./secrets}/robot-2"}
  robot-3: {file: "${HUNT_SECRETS_DIR:-./secrets}/robot-3"}

services:
  robot0:
    <<: *robot
    environment: {HUNT_HOLD: "1", HUNT_ZENOH_USER: robot-0, HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot-0}
    secrets: [robot-0]
    command: agent --id 0 --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --join-timeout-s 120
  robot1:
    <<: *robot
    environment: {HUNT_HOLD: "1", HUNT_ZENOH_USER: robot-1, HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot-1}
    secrets: [robot-1]
    command: agent --id 1 --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --join-timeout-s 120
  robot2:
    <<: *robot
    environment: {HUNT_HOLD: "1", HUNT_ZENOH_USER: robot-2, HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot-2}
    secrets: [robot-2]
    command: agent --id 2 --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --join-timeout-s 120
  robot3:
    <<: *robot
    environment: {HUNT_HOLD: "1", HUNT_ZENOH_USER: robot-3, HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot-3}
    secrets: [robot-3]
    command: agent --id 3 --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --join-timeout-s 120
