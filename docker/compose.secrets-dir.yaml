# Your own credentials instead of the ones `init` makes:
#
#   hunt credentials secrets --for-compose        # or any directory; --robots N for per-robot users
#   docker compose -f compose.yaml -f docker/compose.secrets-dir.yaml up
#   HUNT_SECRETS_DIR=/path/to/dir docker compose -f compose.yaml -f docker/compose.secrets-dir.yaml up
#
# The init service copies the directory's dictionary and each mounted user's password into the
# secret volumes (each service still mounts only its own), on every up: change the directory and
# the next up uses the new passwords. Without this file, init keeps what the volumes hold.
services:
  init:
    volumes:
      - ${HUNT_SECRETS_DIR:-./secrets}:/import:ro
