"""The compose stack end to end (issues 5 and 12), with Docker Compose v2 (`docker compose`).

* A fresh clone (no secrets, nothing in runs/), EXACTLY `docker compose up` run by a non-root
  user of the docker group (not uid 1000): exits 0 by itself, the recording belongs to the
  owner of runs/ and `hunt report` reads it; the second `up` works the same; `down -v` leaves
  nothing behind.
* A world that fails (a missing scenario file; a world killed mid-run) makes `up` exit non-zero
  and every container end.
* Runtime membership with the README's commands: scale robots up during a realtime run, `docker
  kill` and `docker stop` of robots: joins and leaves in the recording.
* Access control: a robot container sees only its own secret; the per-robot override and the
  role-level user attacked from a container on the stack's network (tests/compose_probe.py);
  your own credentials through docker/compose.secrets-dir.yaml.

Marked `integration` (and `slow`): `pytest -q -m integration` (`-n 0`: one stack at a time;
under pytest-xdist the workers build the image one after the other and run stacks side by
side, which the tests tolerate). Skips on a machine without a
Docker engine and Compose v2, except when CI=true: there that is a failure. The image is built
once per session by docker/build-offline.sh (cold on a machine with no images: debootstrap +
import of the base, host wheels, docker build; warm: the cached base, wheels and layers). Every
test uses its own compose project, run name and recordings folder, and `down -v` in a finalizer.
"""

from __future__ import annotations

import fcntl
import grp
import itertools
import json
import os
import pwd
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BUILD_TIMEOUT_S = 900.0  # s, cold build: debootstrap + wheels + image
UP_TIMEOUT_S = 300.0  # s, a plain `up` of the default hunt (120 s simulated, lockstep)
START_TIMEOUT_S = 120.0  # s, `up -d` -> the world's first tick
JOIN_TIMEOUT_S = 60.0  # s, `--scale` -> the new robots joined
END_TIMEOUT_S = 180.0  # s, kill -> the world's end
EXIT_TIMEOUT_S = 60.0  # s, the world's end -> every container ended by itself
POLL_S = 0.2  # s
DT_S = 0.05  # s, run.dt_s of the built-in hunt
DEFAULT_DURATION_S = 120.0  # s, run.duration_s of the built-in hunt
JOINED = re.compile(r"joined run '[^']*' as robot (\d+)")
CLEAN_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
_names = itertools.count()

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _compose_v2() -> bool:
    try:
        proc = subprocess.run(["docker", "compose", "version", "--short"], capture_output=True,
                              text=True, timeout=30, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return proc.returncode == 0 and proc.stdout.strip().lstrip("v").startswith("2")


def _engine_up() -> bool:
    try:
        return subprocess.run(["docker", "info"], capture_output=True, timeout=30, check=False).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def run(cmd: list[str], timeout_s: float, env: dict | None = None, check: bool = True,
        cwd: Path = REPO) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s,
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


def _project_objects(project: str) -> dict[str, list[str]]:
    """Containers, networks and volumes Docker still has of compose project `project`."""
    label = f"label=com.docker.compose.project={project}"
    return {
        "containers": run(["docker", "ps", "-aq", "--filter", label], 30).stdout.split(),
        "networks": run(["docker", "network", "ls", "-q", "--filter", label], 30).stdout.split(),
        "volumes": run(["docker", "volume", "ls", "-q", "--filter", label], 30).stdout.split(),
    }


def _stray_processes(needle: str) -> list[str]:
    stray = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if needle in cmdline and int(pid) != os.getpid():
            stray.append(f"{pid}: {cmdline}")
    return stray


def _report(recording: Path) -> dict:
    assert recording.is_file(), f"no recording at {recording}"
    out = run([sys.executable, "-m", "tools", "report", str(recording), "--json"], 120).stdout
    return json.loads(out)


def _events(summary: dict, kind: str) -> list[int]:
    return sorted(e["robot"] for e in summary["membership_events"] if e["event"] == kind)


def _volume_file(volume: str, name: str) -> str:
    """A file of a named volume, read on the host (the tests run as root)."""
    mount = run(["docker", "volume", "inspect", "--format", "{{.Mountpoint}}", volume], 30).stdout.strip()
    return (Path(mount) / name).read_text()


@pytest.fixture(scope="module")
def image() -> str:
    """Compose v2 and an engine (CI: required), and the image, built by docker/build-offline.sh."""
    ci = os.environ.get("CI", "").lower() == "true"
    why = None
    if not _engine_up():
        why = "no Docker engine on this machine"
    elif not _compose_v2():
        why = "no Docker Compose v2 (`docker compose`): docker/get-compose-v2.sh installs it"
    if why is not None:
        if ci:
            pytest.fail(f"{why} (CI=true: the compose tests must run)")
        pytest.skip(why)
    # one build at a time (pytest-xdist workers each set this fixture up): the later ones find
    # the base, the wheels and every layer cached
    with open(Path(tempfile.gettempdir()) / "huntswarm-build-offline.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        t0 = time.monotonic()
        run([str(REPO / "docker" / "build-offline.sh")], BUILD_TIMEOUT_S)
        print(f"docker/build-offline.sh: {time.monotonic() - t0:.1f} s", file=sys.stderr)
    return os.environ.get("HUNT_IMAGE", "huntswarm:latest")


def _compose_plugin() -> Path:
    """The `docker compose` plugin binary the CLI uses (to give the test user the same one)."""
    out = run(["docker", "info", "--format",
               '{{range .ClientInfo.Plugins}}{{.Name}} {{.Path}}{{"\\n"}}{{end}}'], 30).stdout
    for line in out.splitlines():
        name, _, path = line.partition(" ")
        if name == "compose" and path:
            return Path(path)
    pytest.fail(f"docker info lists no compose plugin:\n{out}")


class User:
    """A non-root user of the docker group, not uid 1000, with a home of its own."""

    def __init__(self):
        self.name = f"hunttest{os.getpid() % 100000}"
        taken = {p.pw_uid for p in pwd.getpwall()}
        self.uid = next(u for u in range(23100, 60000) if u not in taken and u != 1000)
        try:
            grp.getgrnam("docker")
        except KeyError:
            pytest.fail("no docker group: a non-root user cannot reach the engine")
        self.home = Path(tempfile.mkdtemp(prefix="huntswarm-user-", dir="/tmp"))
        run(["useradd", "--uid", str(self.uid), "--user-group", "--groups", "docker",
             "--home-dir", str(self.home), "--no-create-home", "--shell", "/bin/sh", self.name], 30)
        self.gid = pwd.getpwnam(self.name).pw_gid
        plugins = self.home / ".docker" / "cli-plugins"
        plugins.mkdir(parents=True)
        shutil.copy2(_compose_plugin(), plugins / "docker-compose")
        run(["chown", "-R", f"{self.uid}:{self.gid}", str(self.home)], 30)
        os.chmod(self.home, 0o755)

    def cmd(self, *argv: str) -> list[str]:
        """argv as this user, in a clean environment: no HUNT_*, no COMPOSE_*, no UID/GID."""
        return ["runuser", "-u", self.name, "--", "env", "-i", f"HOME={self.home}",
                f"PATH={CLEAN_PATH}", f"USER={self.name}", *argv]

    def remove(self) -> None:
        subprocess.run(["userdel", self.name], capture_output=True, check=False)
        shutil.rmtree(self.home, ignore_errors=True)


@pytest.fixture(scope="module")
def user(image):
    u = User()
    yield u
    u.remove()


def test_plain_compose_up_in_a_fresh_clone_as_a_non_root_user(user):
    """EXACTLY `docker compose up`, twice, in a fresh clone owned by a non-root user."""
    # the directory's name is the compose project's name: unique per test session
    clone = user.home / f"hs{os.getpid()}clone"
    run(["git", "clone", "-q", str(REPO), str(clone)], 120)
    run(["chown", "-R", f"{user.uid}:{user.gid}", str(clone)], 60)
    project = clone.name
    assert not (clone / "secrets").exists()
    assert sorted(p.name for p in (clone / "runs").iterdir()) == [".gitkeep"]
    recording = clone / "runs" / "compose.mcap"
    try:
        mtimes = []
        for attempt in (1, 2):
            t0 = time.monotonic()
            up = run(user.cmd("docker", "compose", "up"), UP_TIMEOUT_S, cwd=clone, check=False)
            wall = time.monotonic() - t0
            print(f"plain `docker compose up` #{attempt}: {wall:.1f} s wall, rc {up.returncode}", file=sys.stderr)
            assert up.returncode == 0, f"up #{attempt} -> {up.returncode}\n{up.stdout[-6000:]}\n{up.stderr[-3000:]}"
            assert wall < DEFAULT_DURATION_S + START_TIMEOUT_S
            out = up.stdout + up.stderr
            assert ("made new random passwords" if attempt == 1 else "reusing those of the volumes") in out, out[-3000:]
            assert "encirclement_error" in out, "the report service printed no summary"
            # every service ended by itself, each with status 0
            states = run(["docker", "ps", "-a", "--filter", f"label=com.docker.compose.project={project}",
                          "--format", "{{.Names}} {{.State}} {{.Status}}"], 30).stdout.splitlines()
            assert states and all(" exited Exited (0)" in s for s in states), states
            assert {s.split()[0].rsplit("-", 2)[1] for s in states} == {
                "init", "router", "recorder", "world", "robot", "report"}, states

            st = recording.stat()
            assert (st.st_uid, st.st_gid) == (user.uid, user.gid), "the recording is not the runs/ owner's"
            mtimes.append(st.st_mtime_ns)
            summary = _report(recording)
            assert summary["robots"] == 4
            assert _events(summary, "join") == [0, 1, 2, 3] and _events(summary, "leave") == []
            assert summary["steps"] == round(DEFAULT_DURATION_S / DT_S)
            assert summary["encirclement_error"] < 0.1, summary["encirclement_error"]
        assert mtimes[1] > mtimes[0], "the second up did not write the recording again"
        assert not (clone / "secrets").exists()
    finally:
        down = run(user.cmd("docker", "compose", "down", "-v"), 180, cwd=clone, check=False)
    assert down.returncode == 0, down.stderr[-3000:]
    assert _project_objects(project) == {"containers": [], "networks": [], "volumes": []}
    assert _stray_processes(str(clone)) == []


class Stack:
    """One compose project in the checkout, run as root: its name, environment, recordings
    folder and docker queries."""

    def __init__(self, runs: Path, files: tuple[str, ...] = (), **env: str):
        self.project = f"huntswarm-test-{os.getpid()}-{next(_names)}"
        self.run_name = self.project.replace("-", "_")
        self.runs = runs
        self.cli = ["docker", "compose", "-p", self.project, "-f", str(REPO / "compose.yaml"),
                    *(a for f in files for a in ("-f", str(REPO / f)))]
        self.image = os.environ.get("HUNT_IMAGE", "huntswarm:latest")
        self.env = {**{k: v for k, v in os.environ.items() if not k.startswith(("HUNT_", "COMPOSE_"))},
                    "HUNT_RUN": self.run_name, "HUNT_RUNS_DIR": str(runs), "HUNT_IMAGE": self.image,
                    "HUNT_LIVE_PORT": str(free_port()), **env}  # stacks side by side: a live port each

    @property
    def recording(self) -> Path:
        return self.runs / f"{self.run_name}.mcap"

    def compose(self, *args: str, timeout_s: float = 120.0, check: bool = True):
        return run([*self.cli, *args], timeout_s, env=self.env, check=check)

    def containers(self, service: str | None = None, number: int | None = None, running: bool = False) -> list[str]:
        cmd = ["docker", "ps", "-q", "--filter", f"label=com.docker.compose.project={self.project}"]
        if not running:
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

    def volume(self, name: str) -> str:
        return f"{self.project}_{name}"

    def down(self) -> None:
        self.compose("down", "-v", "--remove-orphans", "--timeout", "30", timeout_s=180.0, check=False)

    def assert_gone(self) -> None:
        """No container, network, volume or process of this project is left."""
        assert _project_objects(self.project) == {"containers": [], "networks": [], "volumes": []}
        assert _stray_processes(self.run_name) == []

    def report(self) -> dict:
        return _report(self.recording)


@pytest.fixture()
def stack_factory(image, tmp_path):
    made: list[Stack] = []

    def make(files: tuple[str, ...] = (), **env: str) -> Stack:
        runs = tmp_path / f"runs{len(made)}"
        runs.mkdir()
        made.append(Stack(runs, files, **env))
        return made[-1]

    yield make
    for s in made:
        s.down()


def test_compose_up_exits_non_zero_when_the_scenario_file_is_missing(stack_factory):
    stack = stack_factory(HUNT_SCENARIO="/scenarios/my-missing.toml")
    up = stack.compose("up", timeout_s=UP_TIMEOUT_S, check=False)
    assert up.returncode != 0
    out = up.stdout + up.stderr
    lines = [ln for ln in out.splitlines() if "my-missing.toml" in ln]
    assert len(lines) == 1, out[-3000:]
    assert "/scenarios/my-missing.toml" in lines[0] and "./scenarios" in lines[0], lines[0]
    assert stack.containers(running=True) == [], "containers still running"
    assert not stack.recording.exists()
    stack.down()
    stack.assert_gone()


def test_compose_up_exits_non_zero_when_the_world_dies_and_every_service_ends(stack_factory):
    stack = stack_factory(HUNT_ARGS="--duration 60", HUNT_CLOCK="realtime")
    proc = subprocess.Popen([*stack.cli, "up"], cwd=REPO, env=stack.env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        world = wait_for(lambda: stack.containers("world"), START_TIMEOUT_S, "the world's container")[0]
        wait_for(lambda: "starting" in stack.logs(world), START_TIMEOUT_S, "the world's first tick")
        time.sleep(2.0)
        run(["docker", "kill", world], 30)
        t0 = time.monotonic()
        out, _ = proc.communicate(timeout=EXIT_TIMEOUT_S)
        print(f"world killed -> up returned in {time.monotonic() - t0:.1f} s, rc {proc.returncode}", file=sys.stderr)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0, out[-3000:]
    wait_for(lambda: stack.containers(running=True) == [], EXIT_TIMEOUT_S, "every container ended")
    assert stack.state(stack.containers("router")[0])["ExitCode"] == 1
    stack.down()
    stack.assert_gone()


def _only_own_secret(stack: Stack, container: str, own: str, others: list[str]) -> None:
    """`container` mounts only its own secret volume, at /run/secrets, holding `own` only; no
    file it can see (but the image's own /usr and /opt/venv, made before any secret existed) and
    not its environment hold a password of `others` or the router's dictionary (read from their
    volumes on the host)."""
    mounts = json.loads(run(["docker", "inspect", "--format", "{{json .Mounts}}", container], 30).stdout)
    assert [(m["Type"], m.get("Name"), m["Destination"]) for m in mounts] == [
        ("volume", stack.volume(f"secret-{own}"), "/run/secrets")], mounts
    listing = run(["docker", "exec", container, "ls", "-A", "/run/secrets"], 30).stdout.split()
    assert listing == [own], listing
    passwords = [_volume_file(stack.volume(f"secret-{u}"), u).strip() for u in others]
    passwords += [ln.partition(":")[2] for ln in _volume_file(stack.volume("secret-users"), "users").splitlines()
                  if ln.partition(":")[0] != own]
    assert len(passwords) > len(others) and all(len(p) >= 20 for p in passwords)
    pattern = [a for p in passwords for a in ("-e", p)]
    for where in (["env"], ["grep", "-rlsF", *pattern, "/", "--exclude-dir=proc", "--exclude-dir=sys",
                            "--exclude-dir=dev", "--exclude-dir=usr", "--exclude-dir=venv"]):
        out = run(["docker", "exec", container, *where], 120, check=False).stdout
        leak = out if where[0] == "grep" else [p for p in passwords if p in out]
        assert not leak, f"another service's secret in {container} ({where[0]}): {leak}"


def test_compose_scale_adds_robots_and_kill_and_stop_remove_them_while_the_world_runs(stack_factory):
    """The README's commands: `up -d robot` (the stack without the final report), scale up,
    `docker kill` one robot and `docker stop` another; the stack still ends by itself."""
    duration_s = 40.0
    stack = stack_factory(HUNT_ARGS=f"--duration {duration_s:g}", HUNT_CLOCK="realtime")
    stack.compose("up", "-d", "robot", timeout_s=START_TIMEOUT_S)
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
    # a scaled robot sees the role-level robot secret and nothing of the other services
    _only_own_secret(stack, robots[0], "robot", ["world", "recorder"])
    time.sleep(1.0)

    (killed,) = stack.containers("robot", number=1)
    run(["docker", "kill", killed], 30)
    time.sleep(2.0)
    (stopped,) = stack.containers("robot", number=2)
    run(["docker", "stop", stopped], 60)
    time.sleep(1.0)
    assert stack.state(world)["Running"], "the world stopped when robots left"
    for c in robots:
        if c not in (killed, stopped):
            assert stack.state(c)["Running"], f"robot {ids[c]} stopped when another left"

    status = run(["docker", "wait", world], END_TIMEOUT_S).stdout.strip()
    assert status == "0", f"world exit status {status}\n{stack.logs(world)[-4000:]}"
    (recorder,) = stack.containers("recorder")
    wait_for(lambda: "hunt record: wrote" in stack.logs(recorder), 120, "the recorder's file")
    # the router and the robots end by themselves too
    wait_for(lambda: stack.containers(running=True) == [], EXIT_TIMEOUT_S, "every container ended")
    (router,) = stack.containers("router")
    assert stack.state(router)["ExitCode"] == 0, stack.logs(router)[-2000:]

    summary = stack.report()
    assert summary["robots"] == 6
    assert _events(summary, "join") == [0, 1, 2, 3, 4, 5]
    assert _events(summary, "leave") == sorted([ids[killed], ids[stopped]])
    leaves = sorted(e["t_s"] for e in summary["membership_events"] if e["event"] == "leave")
    late_joins = [e["t_s"] for e in summary["membership_events"] if e["event"] == "join" and e["t_s"] > 0]
    assert len(late_joins) == 2 and 0 < max(late_joins) < leaves[0] < leaves[1] < duration_s
    assert summary["steps"] == round(duration_s / DT_S)

    stack.down()
    stack.assert_gone()


PROBE_S = 4.0  # s wall of spoofing and listening per probe


def _probe(stack: Stack, user: str, *extra: str) -> dict:
    """tests/compose_probe.py in a container on the robots' network with `user`'s secret volume only."""
    net = f"{stack.project}_default"  # the robots' (`core` holds router, world and recorder)
    out = run(["docker", "run", "--rm", "--network", net, "--entrypoint", "python3",
               "-v", f"{REPO / 'tests' / 'compose_probe.py'}:/probe.py:ro",
               "-v", f"{stack.volume('secret-' + user)}:/run/secrets:ro", stack.image, "/probe.py",
               "--connect", "tcp/router:7447", "--run", stack.run_name, "--user", user,
               "--password-file", f"/run/secrets/{user}", "--seconds", str(PROBE_S), *extra], 120).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_compose_access_control_isolates_robots(stack_factory):
    """Per-robot users (docker/compose.per-robot.yaml) and the role-level user, attacked from a
    container on the stack's network while the world is up (waiting for its robots: it
    publishes the clock and answers joins), then the robots run the hunt; a robot container
    holds its own secret and no other service's or robot's."""
    stack = stack_factory(("docker/compose.per-robot.yaml",), HUNT_ARGS="--duration 10",
                          HUNT_CLOCK="realtime", HUNT_ROBOTS="0")
    stack.compose("up", "-d", "world", timeout_s=START_TIMEOUT_S)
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

    stack.compose("up", "-d", "robot0", "robot1", "robot2", "robot3", timeout_s=START_TIMEOUT_S)  # the run starts
    (robot1,) = stack.containers("robot1")
    _only_own_secret(stack, robot1, "robot-1", ["world", "recorder", "robot", "robot-0", "robot-2"])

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


def test_compose_uses_your_own_credentials_with_the_secrets_dir_override(stack_factory, tmp_path):
    secrets = tmp_path / "secrets"
    run([sys.executable, "-m", "tools", "credentials", str(secrets), "--for-compose"], 60)
    stack = stack_factory(("docker/compose.secrets-dir.yaml",), HUNT_ARGS="--duration 10",
                          HUNT_SECRETS_DIR=str(secrets))
    up = stack.compose("up", timeout_s=UP_TIMEOUT_S, check=False)
    assert up.returncode == 0, f"{up.stdout[-4000:]}\n{up.stderr[-3000:]}"
    assert "copied from HUNT_SECRETS_DIR" in up.stdout + up.stderr
    for u in ("world", "recorder", "robot"):
        assert _volume_file(stack.volume(f"secret-{u}"), u) == (secrets / u).read_text()
    assert stack.report()["robots"] == 4
    stack.down()
    stack.assert_gone()


def test_compose_serves_the_live_view_on_the_host_loopback_only(stack_factory):
    """The recorder's live view (README "Watch a run live"): published on 127.0.0.1 of the host
    only; a Foxglove WebSocket client there gets the scene of the running hunt; a container on
    the robots' network cannot reach it (it carries the truth)."""
    sys.path.insert(0, str(REPO))
    from tests.live_client import Decoder, LiveClient

    stack = stack_factory(HUNT_ARGS="--duration 20", HUNT_CLOCK="realtime")
    port = stack.env["HUNT_LIVE_PORT"]
    stack.compose("up", "-d", "robot", timeout_s=START_TIMEOUT_S)
    (recorder,) = stack.containers("recorder")
    wait_for(lambda: "live view on ws://0.0.0.0:8765" in stack.logs(recorder), START_TIMEOUT_S, "the live view")
    published = stack.compose("port", "recorder", "8765").stdout.split()
    assert published == [f"127.0.0.1:{port}"], published
    client = LiveClient(f"ws://127.0.0.1:{port}", topics=("/foxglove/scene",)).connect(timeout_s=30)
    wait_for(lambda: len(client.of("/foxglove/scene")) >= 40, START_TIMEOUT_S, "40 scene updates")
    client.close()
    ids = {e["id"] for e in Decoder(client.channel("/foxglove/scene")).validate(client.of("/foxglove/scene")[-1].data)["entities"]}
    assert ids == {"robot/0", "robot/1", "robot/2", "robot/3", "target"}, ids
    # from the robots' network: the name does not resolve, or nothing answers
    code = ("import socket, sys\n"
            "try:\n    socket.create_connection(('recorder', 8765), timeout=3).close()\n"
            "except OSError as e:\n    print('unreachable', e); sys.exit(0)\n"
            "print('reached'); sys.exit(1)\n")
    probe = run(["docker", "run", "--rm", "--network", f"{stack.project}_default", "--entrypoint", "python3",
                 stack.image, "-c", code], 60, check=False)
    assert probe.returncode == 0, probe.stdout + probe.stderr
    (world,) = stack.containers("world")
    status = run(["docker", "wait", world], END_TIMEOUT_S).stdout.strip()
    assert status == "0", stack.logs(world)[-3000:]
    stack.down()
    stack.assert_gone()
