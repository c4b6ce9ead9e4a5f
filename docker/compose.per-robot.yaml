# One user per robot: robots declared one by one instead of the scaled `robot` service.
#
#   HUNT_ROBOTS=0 docker compose -f compose.yaml -f docker/compose.per-robot.yaml up
#
# HUNT_ROBOTS=0 scales the role-level `robot` service to nothing. robot-<i> may publish only
# hunt/RUN/robot/<i>/..., so no robot can pose as another one (docs/SECURITY.md). The init
# service makes one secret volume per robot user too (it makes every mounted user's secret,
# and new ones for all when a user is added). Add robot4, ... by copying a block (its volume,
# its mount in init); keep the count >= the scenario's run.robots. With your own credentials
# (docker/compose.secrets-dir.yaml): `hunt credentials DIR --for-compose --robots 4`.
x-robot: &robot
  image: ${HUNT_IMAGE:-huntswarm:latest}
  entrypoint: ["/opt/hunt-docker/entrypoint.sh"]
  init: false
  depends_on:
    world:
      condition: service_started

volumes:
  secret-robot-0: {}
  secret-robot-1: {}
  secret-robot-2: {}
  secret-robot-3: {}

services:
  init:
    volumes:
      - secret-robot-0:/secrets/robot-0
      - secret-robot-1:/secrets/robot-1
      - secret-robot-2:/secrets/robot-2
      - secret-robot-3:/secrets/robot-3

  robot0:
    <<: *robot
    environment: {HUNT_WAIT_TCP: "router:7447", HUNT_ZENOH_USER: robot-0, HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot-0}
    volumes: ["secret-robot-0:/run/secrets:ro"]
    command: agent --id 0 --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --join-timeout-s 120
  robot1:
    <<: *robot
    environment: {HUNT_WAIT_TCP: "router:7447", HUNT_ZENOH_USER: robot-1, HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot-1}
    volumes: ["secret-robot-1:/run/secrets:ro"]
    command: agent --id 1 --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --join-timeout-s 120
  robot2:
    <<: *robot
    environment: {HUNT_WAIT_TCP: "router:7447", HUNT_ZENOH_USER: robot-2, HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot-2}
    volumes: ["secret-robot-2:/run/secrets:ro"]
    command: agent --id 2 --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --join-timeout-s 120
  robot3:
    <<: *robot
    environment: {HUNT_WAIT_TCP: "router:7447", HUNT_ZENOH_USER: robot-3, HUNT_ZENOH_PASSWORD_FILE: /run/secrets/robot-3}
    volumes: ["secret-robot-3:/run/secrets:ro"]
    command: agent --id 3 --connect tcp/router:7447 --run ${HUNT_RUN:-compose} --join-timeout-s 120
