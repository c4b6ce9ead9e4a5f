"""In-process runner: the same World and Brain objects as the distributed run, no network.

Per tick k: scheduled membership events at t_k, sense, every brain steps (sorted ids),
the medium takes the broadcasts, the world integrates. The loop is the lockstep protocol
with function calls instead of Zenoh messages.
"""

from __future__ import annotations

import time
from itertools import chain

import numpy as np

from agent.brain import Brain
from agent.params import Scenario
from tools.runlog import RunLog, contact_dict, round_estimates
from world.core import World


class LogBuilder:
    """Preallocated RunLog arrays; slots are robot ids 0..n_slots-1.

    Rows are kept as flat lists of plain numbers and written into the arrays in bulk by
    `build` (a few numpy calls for the whole run instead of several per robot and tick);
    the true escape force of each row is computed there too, from the recorded states, as
    World.true_force does (Eq 41, robots in id order).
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
        self.contacts: list[dict] = []
        self._clear()

    def _clear(self) -> None:
        # world rows: ticks with their targets (4 values); (k, robot) of every robot and
        # its state (8); (k, robot) of every applied torque (2)
        self._ticks: list[int] = []
        self._targets: list[float] = []
        self._states: list[int] = []
        self._state_values: list[float] = []
        self._taus: list[int] = []
        self._tau_values: list[float] = []
        # agent rows: (k, robot, u, target, force, teammates, rel_pos), the messages' tuples
        self._agent: list[tuple] = []

    def world_row(self, k: int, world: World) -> None:
        self._ticks.append(k)
        self._targets += world.target.tolist()
        for i, X in world.robots.items():
            self._states += (k, i)
            self._state_values += X.tolist()

    def agent_row(self, k, robot, act, est) -> None:
        # the messages are frozen and these fields tuples of numbers: safe to keep
        self._agent.append((k, robot, act.u, est.target, est.force, est.teammates, est.rel_pos))

    def tau_row(self, k, world: World) -> None:
        for i, tau in world.tau.items():
            self._taus += (k, i)
            self._tau_values += tau.tolist()

    def _write_rows(self) -> None:
        """Every row recorded so far into the arrays (in the order recorded)."""

        def index(flat, n):
            return np.array(flat, dtype=np.intp).reshape(-1, n).T

        def values(flat, n):
            return np.array(flat, dtype=float).reshape(-1, n)

        if self._ticks:
            ticks = np.array(self._ticks, dtype=np.intp)
            self.target[ticks] = values(self._targets, 4)
            present = np.zeros(self.robots.shape[:2], dtype=bool)
            if self._states:
                k, i = index(self._states, 2)
                self.robots[k, i] = values(self._state_values, 8)
                present[k, i] = True
            # World.true_force at each recorded tick: robots in id order (slot order here)
            F = np.zeros((ticks.size, 2))
            with np.errstate(divide="ignore", invalid="ignore"):  # a robot on the target: NaN
                for slot in range(self.robots.shape[1]):
                    r = self.target[ticks][:, [0, 2]] - self.robots[ticks, slot][:, [0, 2]]  # Eq 42
                    d2 = r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1]
                    F += np.where(present[ticks, slot][:, None], r / d2[:, None], 0.0)
            self.force[ticks] = F
        if self._taus:
            k, i = index(self._taus, 2)
            self.tau[k, i] = values(self._tau_values, 2)
        rows = self._agent
        if rows:
            k = np.fromiter((r[0] for r in rows), np.intp, len(rows))
            robot = np.fromiter((r[1] for r in rows), np.intp, len(rows))
            for col, out, n in ((2, self.u, 2), (3, self.est_target, 4), (4, self.est_force, 2)):
                flat = chain.from_iterable(r[col] for r in rows)
                out[k, robot] = np.fromiter(flat, float, n * len(rows)).reshape(-1, n)
            counts = np.fromiter((len(r[5]) for r in rows), np.intp, len(rows))
            total = int(counts.sum())
            if total:
                j = np.fromiter(chain.from_iterable(r[5] for r in rows), np.intp, total)
                p = np.fromiter(chain.from_iterable(chain.from_iterable(r[6] for r in rows)), float, 2 * total)
                k, robot, p = np.repeat(k, counts), np.repeat(robot, counts), p.reshape(-1, 2)
                keep = j < self.est_rel.shape[2]  # teammate slots beyond the log are not recorded
                self.est_rel[k[keep], robot[keep], j[keep]] = p[keep]
        self._clear()

    def build(self, clock: str = "inprocess") -> RunLog:
        self._write_rows()
        round_estimates(self.est_rel, self.est_target, self.est_force)  # as a recording holds them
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
            contacts=self.contacts,
            **RunLog.facts(sc, clock),
        )


def n_slots(sc: Scenario) -> int:
    joins = sum(1 for e in sc.schedule.events if e[1] == "join")
    return sc.run.robots + joins


STATUS_EVERY = 10  # ticks between two looks at the status line's clock


def run(sc: Scenario, status=None) -> RunLog:
    """Run `sc` in this process and return its RunLog (K = steps + 1 rows). `status`: a
    tools.status.StatusLine kept up to date (None: none)."""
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
    enc = None
    if status is not None and status.enabled:
        from tools.status import Encirclement, run_text

        enc = Encirclement(sc.control.R_t, tuple(sc.run.window_s))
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
        if enc is not None:
            enc.add(t, (world.target[0], world.target[2]), [(world.robots[i][0], world.robots[i][2]) for i in brains])
            if k % STATUS_EVERY == 0 and status.due():
                el = time.monotonic() - t_wall
                status.show(run_text(t, sc.run.duration_s, len(brains), t / el if el > 0 else None, None,
                                     enc.text(t)))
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
        if world.new_contacts:
            log.contacts += [contact_dict(c) for c in world.new_contacts]
    return log.build()
