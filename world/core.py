"""The world as a pure state machine (no clock, no network): bodies, actuators, noise, medium.

One tick k, driven by whoever owns the clock (the in-process runner or world/node.py):
    senses = world.sense()            # Sense for every live robot, state at t_k
    ... robots answer with Actuate_k and Radio_k ...
    world.radio(radios)               # the medium: receptions delivered with sense_{k+1}
    world.step(commands)              # actuators (Eqs 37-39) + RK4 to t_{k+1}

Radio faults ([radio], all off by default; docs/RELIABILITY.md): a packet (sender j ->
receiver i) is lost with probability radio.loss (a uniform from receiver i's own radio
generator, drawn only when loss > 0), lost beyond radio.max_range_m and lost while a
partition separates j and i; the survivors are delivered radio.delay_ticks later. The
reception noise is drawn for every packet before the faults decide, so a fault changes the
sensor noise stream of no robot.
"""

from __future__ import annotations

import math

import numpy as np

from agent import model
from agent.estimate import Reception
from agent.params import Scenario
from agent.protocol import Radio, Sense
from world import sensors
from world.physics import _step_bodies_lists
from world.target import _escape_force_xy, force_noise

# spawn keys of the per-entity generators (SeedSequence(seed, spawn_key=...))
KEY_TARGET = 0
KEY_SENSORS = 1
KEY_SPAWN = 2
KEY_RADIO = 3  # radio faults: packet-loss draws, per receiver


def generator(seed: int, *key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))


class World:
    def __init__(self, sc: Scenario, seed: int | None = None):
        self.sc = sc
        self.seed = sc.run.seed if seed is None else seed
        self.dt = sc.run.dt_s
        self.k = 0
        self.robots: dict[int, np.ndarray] = {}
        self.tau: dict[int, np.ndarray] = {}
        self.u_prev: dict[int, np.ndarray] = {}
        self.target = np.array(sc.initial.target, dtype=float)
        self.rng_target = generator(self.seed, KEY_TARGET)
        self.rng_sensors: dict[int, np.random.Generator] = {}
        self.pending: dict[int, list[Reception]] = {}
        self.rejected_commands = 0
        self.rng_radio: dict[int, np.random.Generator] = {}
        # delayed packets: delivery tick -> receiver -> receptions (radio.delay_ticks > 0)
        self.in_flight: dict[int, dict[int, list[Reception]]] = {}
        # packets the medium did not deliver, by cause (a packet is counted once, first cause)
        self.radio_lost = {"loss": 0, "range": 0, "partition": 0}
        self.radio_delivered = 0

    @property
    def t(self) -> float:
        return self.k * self.dt

    # ------------------------------------------------------------------ membership
    def spawn_state(self, robot: int) -> np.ndarray:
        """Initial state of `robot`: from [initial].robots if listed, else the spawn rule.

        Spawn rule: uniform in a box of half extents spawn_half_extent around
        target + spawn_center, heading U(-spread, spread) (0 = +x), v = 0, Phi = 0, at least
        spawn_min_separation from every present robot (rejection sampling, 200 tries). A
        robot that joins after t = 0 uses join_spawn_center / join_spawn_half_extent where
        set (nearer the target: the group it joins is already there).
        """
        ini = self.sc.initial
        rp = self.sc.robot
        if robot < len(ini.robots):
            x, y, th_deg, v, ph_deg = ini.robots[robot]
            X = np.array([x, 0.0, y, 0.0, math.radians(th_deg), 0.0, v, math.radians(ph_deg)])
            return model.project_to_constraints(X, rp)
        rng = generator(self.seed, KEY_SPAWN, robot)
        late = self.k > 0
        center = ini.join_spawn_center if late and ini.join_spawn_center is not None else ini.spawn_center
        half = (ini.join_spawn_half_extent if late and ini.join_spawn_half_extent is not None
                else ini.spawn_half_extent)
        cx = self.target[0] + center[0]
        cy = self.target[2] + center[1]
        others = [s[[0, 2]] for s in self.robots.values()]
        for _ in range(200):
            x = cx + rng.uniform(-half[0], half[0])
            y = cy + rng.uniform(-half[1], half[1])
            if all(math.hypot(x - o[0], y - o[1]) >= ini.spawn_min_separation for o in others):
                break
        th = math.radians(rng.uniform(-ini.spawn_heading_spread_deg, ini.spawn_heading_spread_deg))
        return np.array([x, 0.0, y, 0.0, th, 0.0, 0.0, 0.0])

    def add_robot(self, robot: int, state: np.ndarray | None = None) -> np.ndarray:
        if robot in self.robots:
            raise ValueError(f"robot id {robot} is already in the run")
        X = self.spawn_state(robot) if state is None else np.asarray(state, dtype=float)
        self.robots[robot] = X
        self.tau[robot] = np.zeros(2)
        self.u_prev[robot] = np.zeros(2)
        self.rng_sensors[robot] = generator(self.seed, KEY_SENSORS, robot)
        self.rng_radio[robot] = generator(self.seed, KEY_RADIO, robot)
        self.pending[robot] = []
        return X

    def remove_robot(self, robot: int) -> None:
        for d in (self.robots, self.tau, self.u_prev, self.rng_sensors, self.rng_radio, self.pending):
            d.pop(robot, None)
        for lst in self.pending.values():
            lst[:] = [r for r in lst if r.sender != robot]
        for by_receiver in self.in_flight.values():
            by_receiver.pop(robot, None)
            for lst in by_receiver.values():
                lst[:] = [r for r in lst if r.sender != robot]

    def ids(self) -> list[int]:
        return sorted(self.robots)

    # ------------------------------------------------------------------ tick
    def sense(self) -> dict[int, Sense]:
        """Sense_k for every live robot (sorted ids; noise from each robot's own generator)."""
        s = self.sc.sensors
        T = self.target.tolist()
        txy = (T[0], T[2])
        n = len(self.robots)
        t, k = self.t, self.k
        arrived = self.in_flight.pop(k, None) if self.in_flight else None
        if arrived:
            for i, recs in arrived.items():
                if i in self.pending:
                    self.pending[i] += recs
        out = {}
        for i in self.ids():
            X = self.robots[i].tolist()
            rng = self.rng_sensors[i]
            rxy = (X[0], X[2])
            tau = self.tau[i].tolist()
            u_prev = self.u_prev[i].tolist()
            w = rng.standard_normal(sensors.CAMERA_NORMALS + sensors.TRACER_NORMALS).tolist()
            out[i] = Sense(
                robot=i,
                k=k,
                t_s=t,
                theta=X[4],
                v=X[6],
                phi=X[7],
                tau_prev=(tau[0], tau[1]),
                u_prev=(u_prev[0], u_prev[1]),
                # sensors.camera then sensors.tracer, their normals drawn in one call
                camera=sensors._camera(rxy, txy, w[: sensors.CAMERA_NORMALS], s),
                tracer=sensors._tracer(rxy, txy, w[sensors.CAMERA_NORMALS :], s),
                receptions=tuple(self.pending[i]),
                n_alive=n,
            )
            self.pending[i] = []
        return out

    def radio(self, radios: list[Radio]) -> None:
        """The medium: each broadcast of tick k reaches every other live robot, measured on
        the geometry of t_k, delivered with sense_{k+1}."""
        s = self.sc.sensors
        by_sender = sorted((r for r in radios if r.robot in self.robots), key=lambda r: r.robot)
        xy = {i: (X[0], X[2]) for i, X in ((i, X.tolist()) for i, X in self.robots.items())}
        nw = sensors.RECEPTION_NORMALS
        packets = [(r.robot, (r.theta, r.v, r.phi, r.tau[0], r.tau[1])) for r in by_sender]
        f = self.sc.radio
        cuts = [(set(a), set(b)) for t0, t1, a, b in f.partitions if t0 <= self.t < t1]
        faulty = f.loss > 0.0 or f.max_range_m is not None or bool(cuts)
        for i in self.ids():
            heard = [p for p in packets if p[0] != i]
            if not heard:
                continue
            # sensors.reception per packet, in sender order; the normals drawn in one call
            w = self.rng_sensors[i].standard_normal(nw * len(heard)).tolist()
            if f.delay_ticks:
                pending = self.in_flight.setdefault(self.k + 1 + f.delay_ticks, {}).setdefault(i, [])
            else:
                pending = self.pending[i]
            rx_xy = xy[i]
            keep = self._survivors(i, [p[0] for p in heard], xy, cuts) if faulty else None
            for n, (j, payload) in enumerate(heard):
                if keep is None or keep[n]:
                    pending.append(sensors._reception(rx_xy, xy[j], j, payload, w[n * nw : (n + 1) * nw], s))
            self.radio_delivered += len(heard) if keep is None else sum(keep)

    def _survivors(self, i: int, senders: list[int], xy: dict, cuts: list) -> list[bool]:
        """Per packet to receiver i (senders in order): True if the radio faults let it through.

        Loss uniforms come from receiver i's radio generator, one per packet (also for a
        packet that range or a partition removes), drawn only when radio.loss > 0."""
        f = self.sc.radio
        lost = self.rng_radio[i].random(len(senders)).tolist() if f.loss > 0.0 else None
        rx, ry = xy[i]
        keep = []
        for n, j in enumerate(senders):
            if any((i in a and j in b) or (i in b and j in a) for a, b in cuts):
                cause = "partition"
            elif f.max_range_m is not None and math.hypot(xy[j][0] - rx, xy[j][1] - ry) > f.max_range_m:
                cause = "range"
            elif lost is not None and lost[n] < f.loss:
                cause = "loss"
            else:
                keep.append(True)
                continue
            self.radio_lost[cause] += 1
            keep.append(False)
        return keep

    def step(self, commands: dict[int, tuple[float, float]]) -> None:
        """Actuators then RK4 to t_{k+1}. A missing or non-finite command holds u_{k-1}."""
        rp, dt = self.sc.robot, self.dt
        ids = self.ids()
        taus = []
        for i in ids:
            u = commands.get(i)
            if u is None or not (math.isfinite(u[0]) and math.isfinite(u[1])):
                if u is not None:
                    self.rejected_commands += 1
                u = self.u_prev[i]
            u1, u2 = float(u[0]), float(u[1])
            (t1, t2), (p1, p2) = self.tau[i].tolist(), self.u_prev[i].tolist()
            # model.actuator_step (Eqs 37-39) on floats
            tau = (
                model._actuator_scalar(t1, p1, u1, rp.tau1_max, dt, rp.rho),
                model._actuator_scalar(t2, p2, u2, rp.tau2_max, dt, rp.rho),
            )
            taus.append(tau)
            self.tau[i] = np.array(tau)
            self.u_prev[i] = np.array([u1, u2])
        noise = force_noise(self.rng_target, self.sc.target, dt)
        # physics.step_bodies on the floats it would convert to
        states = [self.robots[i].tolist() for i in ids]
        target = self.target.tolist()
        states, target = _step_bodies_lists(states, target, taus, noise.tolist(), dt, rp, self.sc.target)
        clip = rp.steering_stop
        for i, X in zip(ids, states):
            over = clip and abs(X[7]) > rp.steer_limit  # step_bodies' clip_steering, per robot
            self.robots[i] = model.clip_steering(np.array(X), rp) if over else np.array(X)
        self.target = np.array(target)
        self.k += 1

    def true_force(self) -> np.ndarray:
        ids = self.ids()
        if not ids:
            return np.zeros(2)
        xy = [(X[0], X[2]) for X in (self.robots[i].tolist() for i in ids)]
        tx, _, ty, _ = self.target.tolist()
        return np.array(_escape_force_xy(xy, tx, ty))
