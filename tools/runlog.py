"""RunLog: everything a run produced, as arrays. The one input of metrics and plots.

The in-process runner (`tools.sim`), the distributed launcher and the MCAP reader all build a
RunLog, so `hunt sim`, `hunt up` and `hunt report` compute their numbers with one code path.

Shapes (K ticks, N robot slots; a slot is NaN while that robot is absent):
    t            (K,)         s, time of tick k (t[0] = 0)
    robots       (K, N, 8)    true robot states [x, x_dot, y, y_dot, theta, theta_dot, v, Phi]
    target       (K, 4)       true target state [x, x_dot, y, y_dot]
    u            (K, N, 2)    ideal commanded torques [u1, u2] of tick k (controller output)
    tau          (K, N, 2)    applied torques after saturation + filter (Eqs 37-39)
    force        (K, 2)       true escape force F_t (Eq 41)
    est_rel      (K, N, N, 2) robot i's estimate of p_j - p_i (NaN where i has no filter for j)
    est_target   (K, N, 4)    robot i's estimate of X_it = X_t - X_Ci (Eq 76)
    est_force    (K, N, 2)    robot i's estimate of F_t (Eq 90)
                 (the estimates at the precision a recording holds them, 32-bit floats:
                 every producer rounds them with `round_estimates`, so `hunt sim`, `hunt up`
                 and `hunt report` compute the estimate errors from the same numbers)
    membership   list of {"t_s": float, "robot": int, "event": "join" | "leave"}
    contacts     list of {"t_s": float, "a": int, "b": int, "relative_speed_mps": float}, the
                 world's contact events (a body is a robot id or -1, the target; a < b)
Row k holds the state at t[k] and what the agents computed from the sense message of tick k.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np


ESTIMATE_DTYPE = np.float32  # the estimates' precision in a recording (tools/hunt_pb.py)
_ROUND_CHUNK = 1 << 20  # elements rounded at a time (a long 32-robot run's est_rel is ~GB)


def round_estimates(*arrays: np.ndarray) -> None:
    """Round float64 estimate arrays in place to the nearest ESTIMATE_DTYPE value (as a
    recording stores them): a relative step of 6e-8, against estimation errors of ~1e-2."""
    for a in arrays:
        if not a.flags.c_contiguous:
            a[...] = a.astype(ESTIMATE_DTYPE)
            continue
        flat = a.reshape(-1)  # a view
        for s in range(0, flat.size, _ROUND_CHUNK):
            part = flat[s:s + _ROUND_CHUNK]
            part[...] = part.astype(ESTIMATE_DTYPE)


def contact_dict(c) -> dict:
    """A contact event (t_s, a, b, relative speed) of world.core.World / Truth as a RunLog row."""
    t_s, a, b, speed = c
    return {"t_s": float(t_s), "a": int(a), "b": int(b), "relative_speed_mps": float(speed)}


@dataclass
class RunLog:
    t: np.ndarray
    robots: np.ndarray
    target: np.ndarray
    u: np.ndarray
    tau: np.ndarray
    force: np.ndarray
    est_rel: np.ndarray
    est_target: np.ndarray
    est_force: np.ndarray
    membership: list[dict] = field(default_factory=list)
    contacts: list[dict] = field(default_factory=list)
    # run facts for the summary (filled by whoever produced the log)
    scenario: str = ""
    seed: int = 0
    clock: str = "inprocess"
    window_s: tuple[float, float] = (60.0, 110.0)
    R_t: float = 5.0
    L: float = 2.0
    W: float = 1.0  # car footprint width (robot.width_m)
    r_t: float = 0.5  # target footprint radius (target.radius_m)
    tau1_max: float = 1.0
    tau2_max: float = 5.0
    k_t: float = 1.0
    c_t: float = 1.0

    @staticmethod
    def facts(sc, clock: str) -> dict:
        """The run facts of a RunLog of scenario `sc` (agent.params.Scenario) run on `clock`:
        what every producer (tools.sim, the launcher, the MCAP reader) fills in the same way."""
        return {
            "scenario": sc.name, "seed": sc.run.seed, "clock": clock, "window_s": tuple(sc.run.window_s),
            "R_t": sc.control.R_t, "L": sc.robot.L,
            "W": sc.robot.width_m, "r_t": sc.target.radius_m, "tau1_max": sc.robot.tau1_max,
            "tau2_max": sc.robot.tau2_max, "k_t": sc.target.k_t, "c_t": sc.target.c_t,
        }

    def first(self, K: int) -> "RunLog":
        """The log of ticks 0..K-1 only (a run that ended early: its steps and duration are
        what it held); the same log when it has no more than K ticks."""
        if K >= len(self.t):
            return self
        per_tick = ("t", "robots", "target", "u", "tau", "force", "est_rel", "est_target", "est_force")
        cut = {name: getattr(self, name)[:K] for name in per_tick}
        t_end = float(self.t[K - 1]) if K > 0 else 0.0
        membership = [e for e in self.membership if e["t_s"] <= t_end + 1e-9]
        contacts = [e for e in self.contacts if e["t_s"] <= t_end + 1e-9]
        return replace(self, membership=membership, contacts=contacts, **cut)

    @property
    def n_slots(self) -> int:
        return self.robots.shape[1]

    def save_trajectory(self, path: str | Path) -> None:
        """`--trajectory FILE.npz`: the true states only (t, robots, target)."""
        np.savez(path, t=self.t, robots=self.robots, target=self.target)
