"""The compose stack end to end (issue 5): build the image without a registry, run a hunt in
containers, record it on the host, scale and kill robots mid-run, and leave nothing behind.
Access control (issue 6) is on in every stack (`hunt credentials` makes each stack's secrets);
one test runs the per-robot override and attacks the router from a container with robot
credentials (tests/compose_probe.py).

Skips on a machine without a Docker engine and Compose, except when CI=true: there a missing
engine is a failure. The image is built once per session by docker/build-offline.sh (cold on a
machine with no images: debootstrap + import of the base, host wheels, docker build; warm: the
cached base, wheels and layers). Every test uses its own compose project (`-p
huntswarm-test-<pid>-<n>`), run name and recordings folder, and `down -v` in a finalizer.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BUILD_TIMEOUT_S = 900.0  # s, cold build: debootstrap + wheels + image
UP_TIMEOUT_S = 300.0  # s, `up --exit-code-from world` of a 20 s lockstep hunt
START_TIMEOUT_S = 120.0  # s, `up -d` -> the world's first tick
JOIN_TIMEOUT_S = 60.0  # s, `--scale` -> the new robots joined
END_TIMEOUT_S = 180.0  # s, kill -> the world's end
POLL_S = 0.2  # s
DT_S = 0.05  # s, run.dt_s of the built-in hunt
JOINED = re.compile(r"joined run '[^']*' as robot (\d+)")
_names = itertools.count()

pytestmark = pytest.mark.slow


def _compose_cli() -> list[str] | None:
    """`docker compose` (v2 plugin) or `docker-compose` (v1), whichever works; None if neither."""
    for cmd in (["docker", "compose"], ["docker-compose"]):
        if shutil.which(cmd[0]) is None:
            continue
        try:
            ok = subprocess.run([*cmd, "version"], capture_output=True, timeout=30,
                                check=False).returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            ok = False
        if ok:
            return cmd
    return None


def _engine_up() -> bool:
    try:
        return subprocess.run(["docker", "info"], capture_output=True, timeout=30, check=False).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def run(cmd: list[str], timeout_s: float, env: dict | None = None, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s,
                          check=False)
    if check and proc.returncode != 0:
        pytest.fail(f"{' '.join(cmd)} -> {proc.returncode}\n--- stdout\n{proc.stdout[-4000:]}\n"
                    f"--- stderr\n{proc.stderr[-4000:]}")
    return proc


def wait_for(predicate, timeout_s: float, what: str):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        value = predicate()
        if value:
            return value
        time.sleep(POLL_S)
    pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")


@pytest.fixture(scope="module")
def compose_cli() -> list[str]:
    ci = os.environ.get("CI", "").lower() == "true"
    cli = _compose_cli()
    if cli is None or not _engine_up():
        why = "no Docker engine or Compose on this machine"
        if ci:
            pytest.fail(f"{why} (CI=true: the compose test must run)")
        pytest.skip(why)
    t0 = time.monotonic()
    run([str(REPO / "docker" / "build-offline.sh")], BUILD_TIMEOUT_S)
    print(f"docker/build-offline.sh: {time.monotonic() - t0:.1f} s", file=sys.stderr)
    return cli


class Stack:
    """One compose project: its name, environment, recordings folder, secrets and docker queries."""

    def __init__(self, cli: list[str], runs: Path, files: tuple[str, ...] = (), **env: str):
        self.project = f"huntswarm-test-{os.getpid()}-{next(_names)}"
        self.run_name = self.project.replace("-", "_")
        self.runs = runs
        self.secrets = runs.parent / f"{runs.name}-secrets"
        run([sys.executable, "-m", "tools", "credentials", str(self.secrets), "--for-compose", "--robots", "4"], 60)
        self.cli = [*cli, "-p", self.project, "-f", str(REPO / "compose.yaml"),
                    *(a for f in files for a in ("-f", str(REPO / f)))]
        self.env = {**os.environ, "HUNT_RUN": self.run_name, "HUNT_RUNS_DIR": str(runs),
                    "HUNT_SECRETS_DIR": str(self.secrets),
                    "UID": str(os.getuid()), "GID": str(os.getgid()), **env}
        self.env.pop("COMPOSE_PROJECT_NAME", None)

    @property
    def recording(self) -> Path:
        return self.runs / f"{self.run_name}.mcap"

    def compose(self, *args: str, timeout_s: float = 120.0, check: bool = True):
        return run([*self.cli, *args], timeout_s, env=self.env, check=check)

    def containers(self, service: str | None = None, number: int | None = None, all_: bool = True) -> list[str]:
        cmd = ["docker", "ps", "-q", "--filter", f"label=com.docker.compose.project={self.project}"]
        if all_:
            cmd.append("-a")
        if service is not None:
            cmd += ["--filter", f"label=com.docker.compose.service={service}"]
        if number is not None:
            cmd += ["--filter", f"label=com.docker.compose.container-number={number}"]
        return run(cmd, 30).stdout.split()

    def logs(self, container: str) -> str:
        proc = run(["docker", "logs", container], 30, check=False)
        return proc.stdout + proc.stderr

    def robot_id(self, container: str) -> int | None:
        m = JOINED.search(self.logs(container))
        return int(m.group(1)) if m else None

    def state(self, container: str) -> dict:
        out = run(["docker", "inspect", "--format", "{{json .State}}", container], 30).stdout
        return json.loads(out)

    def networks(self) -> list[str]:
        return run(["docker", "network", "ls", "-q", "--filter",
                    f"label=com.docker.compose.project={self.project}"], 30).stdout.split()

    def down(self) -> None:
        self.compose("down", "-v", "--remove-orphans", "--timeout", "30", timeout_s=180.0, check=False)

    def assert_gone(self) -> None:
        """No container, network or process of this project is left."""
        assert self.containers() == [], "containers left after down"
        assert self.networks() == [], "networks left after down"
        names = run(["docker", "network", "ls", "--format", "{{.Name}}"], 30).stdout.split()
        assert not [n for n in names if n.startswith(self.project)], names
        stray = []
        for pid in filter(str.isdigit, os.listdir("/proc")):
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if self.run_name in cmdline and int(pid) != os.getpid():
                stray.append(f"{pid}: {cmdline}")
        assert stray == [], f"processes left after down: {stray}"

    def report(self) -> dict:
        assert self.recording.is_file(), f"no recording at {self.recording}"
        out = run([sys.executable, "-m", "tools", "report", str(self.recording), "--json"], 120).stdout
        return json.loads(out)


@pytest.fixture()
def stack_factory(compose_cli, tmp_path):
    made: list[Stack] = []

    def make(files: tuple[str, ...] = (), **env: str) -> Stack:
        runs = tmp_path / f"runs{len(made)}"
        runs.mkdir()
        made.append(Stack(compose_cli, runs, files, **env))
        return made[-1]

    yield make
    for s in made:
        s.down()


def _events(summary: dict, kind: str) -> list[int]:
    return sorted(e["robot"] for e in summary["membership_events"] if e["event"] == kind)


def test_compose_up_runs_a_four_robot_hunt_and_records_it(stack_factory):
    stack = stack_factory(HUNT_ARGS="--duration 20")
    up = stack.compose("up", "--exit-code-from", "world", timeout_s=UP_TIMEOUT_S, check=False)
    assert up.returncode == 0, f"up -> {up.returncode}\n{up.stdout[-4000:]}\n{up.stderr[-4000:]}"

    assert stack.recording.stat().st_uid == os.getuid(), "the recording is not owned by the invoking user"
    summary = stack.report()
    assert summary["robots"] == 4
    assert _events(summary, "join") == [0, 1, 2, 3]
    assert _events(summary, "leave") == []
    assert summary["steps"] == round(20 / DT_S)
    assert summary["clock"] == "lockstep"

    stack.down()
    stack.assert_gone()


def test_compose_scale_adds_robots_and_kill_removes_one_while_the_world_runs(stack_factory):
    duration_s = 40.0
    stack = stack_factory(HUNT_ARGS=f"--duration {duration_s:g}", HUNT_CLOCK="realtime")
    stack.compose("up", "-d", timeout_s=START_TIMEOUT_S)
    (world,) = stack.containers("world")
    wait_for(lambda: "starting" in stack.logs(world), START_TIMEOUT_S, "the world's first tick")

    # two more robots, mid-run: only the robot service, nothing else recreated
    stack.compose("up", "-d", "--no-deps", "--no-recreate", "--scale", "robot=6", "robot",
                  timeout_s=START_TIMEOUT_S)
    robots = wait_for(lambda: len(c := stack.containers("robot")) == 6 and c, 30, "6 robot containers")

    def joined() -> dict[str, int] | None:
        found = {c: stack.robot_id(c) for c in robots}
        return found if None not in found.values() else None

    ids = wait_for(joined, JOIN_TIMEOUT_S, "all 6 robots joined")
    assert sorted(ids.values()) == [0, 1, 2, 3, 4, 5]
    time.sleep(2.0)

    (victim,) = stack.containers("robot", number=1)
    run(["docker", "kill", victim], 30)
    time.sleep(2.0)
    assert stack.state(world)["Running"], "the world stopped when a robot was killed"
    for c in robots:
        if c != victim:
            assert stack.state(c)["Running"], f"robot {ids[c]} stopped when another was killed"

    status = run(["docker", "wait", world], END_TIMEOUT_S).stdout.strip()
    assert status == "0", f"world exit status {status}\n{stack.logs(world)[-4000:]}"
    (recorder,) = stack.containers("recorder")
    wait_for(lambda: "hunt record: wrote" in stack.logs(recorder), 120, "the recorder's file")

    summary = stack.report()
    assert summary["robots"] == 6
    assert _events(summary, "join") == [0, 1, 2, 3, 4, 5]
    assert _events(summary, "leave") == [ids[victim]]
    leave_t = next(e["t_s"] for e in summary["membership_events"] if e["event"] == "leave")
    late_joins = [e["t_s"] for e in summary["membership_events"] if e["event"] == "join" and e["t_s"] > 0]
    assert len(late_joins) == 2 and 0 < max(late_joins) < leave_t < duration_s
    assert summary["steps"] == round(duration_s / DT_S)

    stack.down()
    stack.assert_gone()


PROBE_S = 4.0  # s wall of spoofing and listening per probe


def _probe(stack: Stack, user: str, *extra: str) -> dict:
    """tests/compose_probe.py in a container on the stack's network with `user`'s secret only."""
    (net,) = run(["docker", "network", "ls", "--format", "{{.Name}}", "--filter",
                  f"label=com.docker.compose.project={stack.project}"], 30).stdout.split()
    image = stack.env.get("HUNT_IMAGE", "huntswarm:latest")
    out = run(["docker", "run", "--rm", "--network", net, "--entrypoint", "python3",
               "-v", f"{REPO / 'tests' / 'compose_probe.py'}:/probe.py:ro",
               "-v", f"{stack.secrets / user}:/run/secrets/{user}:ro", image, "/probe.py",
               "--connect", "tcp/router:7447", "--run", stack.run_name, "--user", user,
               "--password-file", f"/run/secrets/{user}", "--seconds", str(PROBE_S), *extra], 120).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_compose_access_control_isolates_robots(stack_factory):
    """Per-robot users (docker/compose.per-robot.yaml) and the role-level user, attacked from a
    container on the stack's network while the world is up (waiting for its robots: it
    publishes the clock and answers joins), then the robots run the hunt."""
    stack = stack_factory(("docker/compose.per-robot.yaml",), HUNT_ARGS="--duration 10", HUNT_ROBOTS="0")
    stack.compose("up", "-d", "router", "recorder", "world", timeout_s=START_TIMEOUT_S)
    (world,) = stack.containers("world")
    wait_for(lambda: "waiting for 4 robot" in stack.logs(world), START_TIMEOUT_S, "the world waiting for robots")
    root = f"hunt/{stack.run_name}"

    per_robot = _probe(stack, "robot-1", "--other", "0")
    role = _probe(stack, "robot")
    for name, r in (("robot-1", per_robot), ("robot", role)):
        assert r["refused_without_credentials"] and r["refused_wrong_password"], (name, r)
        assert r["query_replies"] == 0, (name, r)
        assert not [k for k in r["received"] if "truth" in k or k.endswith("/stats")], (name, r["received"])
        assert r["spoofed_puts"] > 0
    # positive control: the probes' sessions worked, they got the waiting world's clock
    for r in (per_robot, role):
        assert r["received"].get(f"{root}/world/clock", 0) > 0, r["received"]
        assert set(r["received"]) == {f"{root}/world/clock"}, r["received"]
        assert r["tokens"] == [], r["tokens"]  # a liveliness watch on ** sees no token

    stack.compose("up", "-d", timeout_s=START_TIMEOUT_S)  # the four robots: the run starts

    status = run(["docker", "wait", world], END_TIMEOUT_S).stdout.strip()
    assert status == "0", f"world exit status {status}\n{stack.logs(world)[-4000:]}"
    (recorder,) = stack.containers("recorder")
    wait_for(lambda: "hunt record: wrote" in stack.logs(recorder), 120, "the recorder's file")
    # nothing spoofed reached the world (it counts undecodable actuate/radio as rejected) or
    # the recorder (which records every key of the run and counts what it cannot decode)
    assert "; rejected 0;" in stack.logs(recorder), stack.logs(recorder)[-3000:]
    summary = stack.report()
    assert summary["robots"] == 4 and _events(summary, "join") == [0, 1, 2, 3]
    assert summary["messages"]["rejected"] == 0, summary["messages"]

    stack.down()
    stack.assert_gone()
