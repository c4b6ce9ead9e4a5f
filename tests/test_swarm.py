"""docker/stack.yaml on a one-node Docker Swarm (issue 16): `docker stack deploy` runs a hunt to
the end with the routers as a global service, the credentials as Swarm secrets.

The test makes the swarm (`docker swarm init --advertise-addr 127.0.0.1`) and leaves it at the
end, also on failure; a swarm that was already active (someone else's) is used as it is and
left alone. The stack's own name, run name, router port (a free one: the stack is on the host's
network) and recordings folder are the test's. The image is the compose tests' (built by
docker/build-offline.sh; HUNT_IMAGE selects the tag). Marked `integration`: skips without a
Docker engine, fails instead when CI=true.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from tests.test_compose import image  # noqa: F401  (the fixture: engine checked, image built)
from tools.launcher import free_port

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the quick pass (-m "not slow") leaves them out too

REPO = Path(__file__).resolve().parents[1]
DEPLOY_TIMEOUT_S = 120.0
RUN_TIMEOUT_S = 240.0  # s wall, from the deploy to the world's task complete (10 s simulated)
DURATION_S = 10.0
ROBOTS = 4


def sh(cmd: list[str], timeout: float = 60.0, check: bool = True, env=None) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return r


def swarm_state() -> str:
    return sh(["docker", "info", "--format", "{{.Swarm.LocalNodeState}}"]).stdout.strip()


@pytest.fixture
def swarm(image):  # noqa: F811
    made = False
    if swarm_state() != "active":
        sh(["docker", "swarm", "init", "--advertise-addr", "127.0.0.1"])
        made = True
    try:
        yield image
    finally:
        if made:
            sh(["docker", "swarm", "leave", "--force"], check=False)
            assert swarm_state() != "active", "the test's swarm is still active"


def tasks(stack: str, service: str) -> list[dict]:
    out = sh(["docker", "service", "ps", f"{stack}_{service}", "--no-trunc", "--format", "{{json .}}"], check=False)
    return [json.loads(ln) for ln in out.stdout.splitlines() if ln.strip()]


def logs(stack: str, service: str) -> str:
    r = sh(["docker", "service", "logs", "--raw", f"{stack}_{service}"], check=False, timeout=60)
    return r.stdout + r.stderr


def test_a_stack_on_a_one_node_swarm_runs_a_hunt_to_the_end(swarm, tmp_path):
    img = swarm
    stack = f"hs{os.getpid()}{uuid.uuid4().hex[:4]}"
    run = f"swarm-{uuid.uuid4().hex[:6]}"
    creds, runs = tmp_path / "creds", tmp_path / "runs"
    runs.mkdir()
    r = sh([sys.executable, "-m", "tools", "credentials", str(creds), "--robots", "0", "--for-compose",
            "--router", "swarm=127.0.0.1"])
    env = {**os.environ, "HUNT_CREDS": str(creds), "HUNT_RUNS_DIR": str(runs), "HUNT_IMAGE": img,
           "HUNT_PORT": str(free_port()), "HUNT_RUN": run, "HUNT_ARGS": f"--duration {DURATION_S:g} --seed 3",
           "HUNT_ROBOTS": str(ROBOTS)}
    try:
        sh(["docker", "stack", "deploy", "-c", str(REPO / "docker" / "stack.yaml"), stack], DEPLOY_TIMEOUT_S, env=env)
        t0 = time.monotonic()
        while True:
            world = tasks(stack, "world")
            if world and world[0]["CurrentState"].startswith(("Complete", "Failed", "Rejected")):
                break
            assert time.monotonic() - t0 < RUN_TIMEOUT_S, f"the world did not end: {world}\n{logs(stack, 'world')[-3000:]}"
            time.sleep(1.0)
        assert world[0]["CurrentState"].startswith("Complete"), (world, logs(stack, "world")[-3000:])
        rec = runs / f"{run}.mcap"
        while time.monotonic() - t0 < RUN_TIMEOUT_S and not all(
                t["CurrentState"].startswith("Complete") for s in ("recorder", "router", "robot") for t in tasks(stack, s)):
            time.sleep(1.0)
        for s in ("recorder", "router", "robot"):
            states = [t["CurrentState"] for t in tasks(stack, s)]
            assert states and all(st.startswith("Complete") for st in states), (s, states, logs(stack, s)[-2000:])
        assert len(tasks(stack, "robot")) == ROBOTS and len(tasks(stack, "router")) == 1
        rep = sh([sys.executable, "-m", "tools", "report", str(rec), "--json"], 120)
        summary = json.loads(rep.stdout.strip().splitlines()[-1])
        assert summary["steps"] == round(DURATION_S / 0.05), summary
        assert sorted(e["robot"] for e in summary["membership_events"] if e["event"] == "join") == list(range(ROBOTS))
        assert summary["messages"]["rejected"] == 0, summary["messages"]
        world_log = logs(stack, "world")
        assert "done: 200 ticks" in world_log, world_log[-2000:]
        print(f"\n[swarm] stack {stack}: {summary['steps']} steps, robots {ROBOTS}, recording {rec.stat().st_size} bytes, "
              f"{time.monotonic() - t0:.0f} s from deploy to the end")
    finally:
        sh(["docker", "stack", "rm", stack], check=False)
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and sh(["docker", "ps", "-q", "--filter", f"label=com.docker.stack.namespace={stack}"],
                                              check=False).stdout.strip():
            time.sleep(1.0)
