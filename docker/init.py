"""The compose stack's `init` service: checks the scenario, then makes (or reuses) credentials.

    python3 /opt/hunt-docker/init.py SCENARIO [OVERRIDES...]

1. The scenario and its overrides (HUNT_SCENARIO, HUNT_ARGS) are loaded as `hunt world` will
   load them, so a missing file or a bad override ends the stack before anything starts, with
   one line: for /scenarios/FILE.toml, which file and which host folder (./scenarios).
2. Credentials: every volume mounted at /secrets/NAME is one secret. /secrets/users gets the
   router's dictionary (file `users`), /secrets/USER the password of USER (file `USER`;
   users world, recorder, robot, robot-<i>). Each service mounts only its own volume at
   /run/secrets, so a container sees its own secret and no other.
   - /import mounted (docker/compose.secrets-dir.yaml: a `hunt credentials DIR --for-compose`
     directory): its files are copied into the volumes.
   - else, when the volumes already hold a consistent set (the dictionary names exactly the
     mounted users, with the passwords of their files): reused (the second `docker compose up`).
   - else: new random passwords for every mounted user (first up; `down -v` removes them).
   Files are 0644 in 0755 directories: the recorder runs as the owner of runs/, whatever its
   uid, and must read its file; the volume is visible to its own container only.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

SECRETS = Path("/secrets")
IMPORT = Path("/import")
SCENARIOS_HOST = "./scenarios"  # compose.yaml mounts it at /scenarios
SCENARIOS = "/scenarios"


def say(msg: str) -> None:
    print(f"init: {msg}", file=sys.stderr, flush=True)


def check_scenario(argv: list[str]) -> int:
    from agent.scenario import ScenarioError
    from tools.cli import UsageError, _load, build_parser

    scenario = argv[0] if argv else "hunt"
    if scenario.startswith("/") and not os.path.isfile(scenario):
        where = (f"put {Path(scenario).name} into {SCENARIOS_HOST} on the host (compose mounts it "
                 f"at {SCENARIOS})") if scenario.startswith(SCENARIOS + "/") else (
                 f"scenario files must be under {SCENARIOS}, i.e. in {SCENARIOS_HOST} on the host")
        say(f"error: scenario file {scenario} not found: {where}")
        return 2
    try:
        args = build_parser().parse_args(["world", scenario, *argv[1:]])
        sc = _load(args)
    except (UsageError, ScenarioError) as e:
        say(f"error: HUNT_SCENARIO / HUNT_ARGS ({' '.join(argv)}): {' '.join(str(e).split())}")
        return 2
    say(f"scenario {scenario}: {sc.run.robots} robots, {sc.run.duration_s:g} s")
    return 0


def _write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.chmod(tmp, 0o644)
    tmp.replace(path)


def _read(path: Path) -> str | None:
    try:
        return path.read_text()
    except OSError:
        return None


def _dictionary(text: str | None) -> dict[str, str] | None:
    if text is None:
        return None
    out = {}
    for line in text.splitlines():
        if line.strip():
            user, sep, password = line.partition(":")
            if not sep:
                return None
            out[user] = password
    return out


def credentials() -> int:
    from tools.acl import AclError, dictionary_text, new_password, user_role

    users = sorted(p.name for p in SECRETS.iterdir() if p.is_dir() and p.name != "users")
    if not (SECRETS / "users").is_dir() or not users:
        say("error: mount the volumes at /secrets/users and /secrets/USER (compose.yaml)")
        return 2
    try:
        for u in users:
            user_role(u)
    except AclError as e:
        say(f"error: {e}")
        return 2
    for d in [SECRETS / "users", *(SECRETS / u for u in users)]:
        os.chmod(d, 0o755)

    if IMPORT.is_dir():
        have = _dictionary(_read(IMPORT / "users"))
        missing = [u for u in users if have is None or u not in have or _read(IMPORT / u) is None]
        if missing:
            say(f"error: {IMPORT} (HUNT_SECRETS_DIR) lacks users or the password of: "
                f"{', '.join(missing)} (make it with `hunt credentials DIR --for-compose`)")
            return 2
        passwords = {u: _read(IMPORT / u).strip() for u in users}
        if any(have[u] != passwords[u] for u in users):
            say(f"error: {IMPORT}: the password files do not match its dictionary")
            return 2
        how = f"copied from HUNT_SECRETS_DIR into the volumes of {', '.join(users)}"
    else:
        have = _dictionary(_read(SECRETS / "users" / "users"))
        current = {u: (_read(SECRETS / u / u) or "").strip() for u in users}
        if have is not None and set(have) == set(users) and all(have[u] == current[u] for u in users):
            say(f"credentials: reusing those of the volumes ({', '.join(users)})")
            return 0
        passwords = {u: new_password() for u in users}
        how = f"made new random passwords, one volume each: {', '.join(users)}"
    _write(SECRETS / "users" / "users", dictionary_text(passwords))
    for u in users:
        _write(SECRETS / u / u, passwords[u] + "\n")
    say(f"credentials: {how}")
    return 0


def main(argv: list[str]) -> int:
    return check_scenario(argv) or credentials()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
