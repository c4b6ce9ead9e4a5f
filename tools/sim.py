"""In-process runner: the same World and Brain objects as the distributed run, no network.

Per tick k: scheduled membership events at t_k, sense, every brain steps (sorted ids),
the medium takes the broadcasts, the world integrates. The loop is the lockstep protocol
with function calls instead of Zenoh messages.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from agent.brain import Brain
from agent.params import Scenario
from tools.runlog import RunLog
from world.core import World


class LogBuilder:
    """Preallocated RunLog arrays; slots are robot ids 0..n_slots-1.

    The agents' rows are kept as the messages' tuples and written into the arrays in bulk
    by `build` (a few numpy calls for the whole run instead of several per robot and tick).
    """

    def __init__(self, sc: Scenario, n_ticks: int, n_slots: int):
        K, N = n_ticks, n_slots
        nan = np.nan
        self.sc = sc
        self.t = np.arange(K) * sc.run.dt_s
        self.robots = np.full((K, N, 8), nan)
        self.target = np.full((K, 4), nan)
        self.u = np.full((K, N, 2), nan)
        self.tau = np.full((K, N, 2), nan)
        self.force = np.full((K, 2), nan)
        self.est_rel = np.full((K, N, N, 2), nan)
        self.est_target = np.full((K, N, 4), nan)
        self.est_force = np.full((K, N, 2), nan)
        self.membership: list[dict] = []
        self._rows: list[tuple[int, int]] = []  # see agent_row
        self._row_values: list[float] = []
        self._rel: list[tuple[int, int, int]] = []
        self._rel_values: list[float] = []

    def world_row(self, k: int, world: World) -> None:
        for i, X in world.robots.items():
            self.robots[k, i] = X
        self.target[k] = world.target
        self.force[k] = world.true_force()

    def agent_row(self, k, robot, act, est) -> None:
        # flat lists of plain numbers, written into the arrays by _write_agent_rows
        self._rows.append((k, robot))
        self._row_values.extend(act.u)
        self._row_values.extend(est.target)
        self._row_values.extend(est.force)
        for j, p in zip(est.teammates, est.rel_pos):
            self._rel.append((k, robot, j))
            self._rel_values.extend(p)

    def _write_agent_rows(self) -> None:
        """u, est_target, est_force and est_rel of every agent_row so far (in order)."""
        if self._rows:
            k, robot = np.array(self._rows, dtype=np.intp).T
            values = np.array(self._row_values, dtype=float).reshape(-1, 8)  # u 2, target 4, force 2
            self.u[k, robot] = values[:, 0:2]
            self.est_target[k, robot] = values[:, 2:6]
            self.est_force[k, robot] = values[:, 6:8]
        if self._rel:
            k, robot, j = np.array(self._rel, dtype=np.intp).T
            p = np.array(self._rel_values, dtype=float).reshape(-1, 2)
            keep = j < self.est_rel.shape[2]  # teammate slots beyond the log are not recorded
            self.est_rel[k[keep], robot[keep], j[keep]] = p[keep]
        self._rows, self._row_values, self._rel, self._rel_values = [], [], [], []

    def tau_row(self, k, world: World) -> None:
        for i, tau in world.tau.items():
            self.tau[k, i] = tau

    def build(self, clock: str = "inprocess") -> RunLog:
        self._write_agent_rows()
        sc = self.sc
        return RunLog(
            t=self.t,
            robots=self.robots,
            target=self.target,
            u=self.u,
            tau=self.tau,
            force=self.force,
            est_rel=self.est_rel,
            est_target=self.est_target,
            est_force=self.est_force,
            membership=self.membership,
            scenario=sc.name,
            seed=sc.run.seed,
            clock=clock,
            window_s=tuple(sc.run.window_s),
            R_t=sc.control.R_t,
            L=sc.robot.L,
            tau1_max=sc.robot.tau1_max,
            tau2_max=sc.robot.tau2_max,
            k_t=sc.target.k_t,
            c_t=sc.target.c_t,
        )


def n_slots(sc: Scenario) -> int:
    joins = sum(1 for e in sc.schedule.events if e[1] == "join")
    return sc.run.robots + joins


def run(sc: Scenario, progress: bool = False) -> RunLog:
    """Run `sc` in this process and return its RunLog (K = steps + 1 rows)."""
    steps = sc.run.steps
    world = World(sc)
    brains: dict[int, Brain] = {}
    log = LogBuilder(sc, steps + 1, n_slots(sc))
    for i in range(sc.run.robots):
        world.add_robot(i)
        brains[i] = Brain(sc, i)
        log.membership.append({"t_s": 0.0, "robot": i, "event": "join"})
    events = sorted(sc.schedule.events, key=lambda e: e[0])
    next_id = sc.run.robots
    ev = 0
    t_wall = time.monotonic()
    for k in range(steps + 1):
        t = k * sc.run.dt_s
        while ev < len(events) and events[ev][0] <= t + 1e-9:
            _, kind, robot = events[ev]
            ev += 1
            if kind == "join":
                rid = next_id
                next_id += 1
                world.add_robot(rid)
                brains[rid] = Brain(sc, rid)
                log.membership.append({"t_s": t, "robot": rid, "event": "join"})
            elif robot in brains:
                world.remove_robot(robot)
                del brains[robot]
                log.membership.append({"t_s": t, "robot": robot, "event": "leave"})
        log.world_row(k, world)
        senses = world.sense()
        commands, radios = {}, []
        for i in sorted(brains):
            act, radio, est = brains[i].step(senses[i])
            commands[i] = act.u
            radios.append(radio)
            log.agent_row(k, i, act, est)
        if k == steps:
            break
        world.radio(radios)
        world.step(commands)
        log.tau_row(k, world)
        if progress and k % 200 == 0:
            el = time.monotonic() - t_wall
            print(f"\r  t = {t:7.1f} s / {sc.run.duration_s:g} s  ({el:5.1f} s wall)", end="", file=sys.stderr)
    if progress:
        print(file=sys.stderr)
    return log.build()
