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

import functools
import math

import numpy as np

from agent import model
from agent.estimate import NO_RECEPTIONS, RECEPTION_FIELDS, Receptions
from agent.params import Scenario
from agent.protocol import Radio, Sense
from world import collide, sensors
from world.physics import _step_bodies_lists, step_bodies_kernel
from world.target import _escape_force_xy, force_noise

# spawn keys of the per-entity generators (SeedSequence(seed, spawn_key=...))
KEY_TARGET = 0
KEY_SENSORS = 1
KEY_SPAWN = 2
KEY_RADIO = 3  # radio faults: packet-loss draws, per receiver
KEY_PROXIMITY = 4  # proximity sensor noise, per robot (its own stream: no other draw moves)
RADIO_NUMPY_MIN_PAIRS = 42  # (receiver, sender) pairs from which World.radio works in numpy (7 robots)
PROXIMITY_NUMPY_MIN_ROBOTS = 8  # robots from which World._proximity finds its pairs in numpy
SPAWN_TRIES = 200  # spawn rule: draws in one box before it widens
SPAWN_WIDEN = 1.25  # spawn rule: the box's growth when SPAWN_TRIES draws found no free spot
SPAWN_MAX_WIDENINGS = 40  # spawn rule: boxes it tries before it gives up (the last ~1.25^39 ~ 6000x the first)


@functools.lru_cache(maxsize=64)
def _pairs_upper(n: int) -> tuple[np.ndarray, np.ndarray]:
    """np.triu_indices(n, 1), read-only: ~80 us a call at n = 32, the same every tick."""
    a, b = np.triu_indices(n, 1)
    a.flags.writeable = b.flags.writeable = False
    return a, b


@functools.lru_cache(maxsize=64)
def _others(m: int) -> tuple[np.ndarray, ...]:
    """For m senders in order: the indices of every sender (a receiver that is not one of
    them), then for n = 0..m-1 those of every sender but the n-th, read-only (World.radio:
    ~2.4 us a receiver, the same every tick while the senders are)."""
    everyone = np.arange(m)
    rows = [everyone] + [np.concatenate([everyone[:n], everyone[n + 1:]]) for n in range(m)]
    for r in rows:
        r.flags.writeable = False
    return tuple(rows)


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
        # receiver -> its packets for the next sense, as (c, 8) blocks of Receptions rows
        self.pending: dict[int, list[np.ndarray]] = {}
        self.rejected_commands = 0
        self.rng_radio: dict[int, np.random.Generator] = {}
        # delayed packets: delivery tick -> receiver -> receptions (radio.delay_ticks > 0)
        self.in_flight: dict[int, dict[int, list[np.ndarray]]] = {}
        # packets the medium did not deliver, by cause (a packet is counted once, first cause)
        self.radio_lost = {"loss": 0, "range": 0, "partition": 0}
        self.radio_delivered = 0
        self.rng_prox: dict[int, np.random.Generator] = {}
        # bodies (world/collide.py): car half extents, target radius, bounding radius of a car
        self.hl, self.hw, self.r_t = sc.robot.d, 0.5 * sc.robot.width_m, sc.target.radius_m
        self.rc = math.hypot(self.hl, self.hw)
        self.contacts: list[tuple[float, int, int, float]] = []  # every contact event of the run
        self.new_contacts: tuple[tuple[float, int, int, float], ...] = ()  # those of the last step
        self.in_contact: set[tuple[int, int]] = set()  # pairs (a < b) touching since their event

    @property
    def t(self) -> float:
        return self.k * self.dt

    # ------------------------------------------------------------------ membership
    def spawn_state(self, robot: int) -> np.ndarray:
        """Initial state of `robot`: from [initial].robots if listed, else the spawn rule.

        Spawn rule: uniform in a box of half extents spawn_half_extent around
        target + spawn_center, heading U(-spread, spread) (0 = +x), v = 0, Phi = 0. A draw is
        kept when its centre lies at least max(spawn_min_separation, 2 hypot(d, w/2)) from every
        present robot and max(spawn_min_separation, hypot(d, w/2) + target radius) from the
        target, so no spawned footprint overlaps another body; after SPAWN_TRIES draws without
        room the box grows by SPAWN_WIDEN (the default box holds about a dozen robots 3 m apart;
        until session 17 a crowd's later robots kept their 200th draw wherever it fell, inside
        another car). A robot that joins after t = 0 uses join_spawn_center /
        join_spawn_half_extent where set (nearer the target: the group it joins is already there).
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
        sep = max(ini.spawn_min_separation, 2.0 * self.rc)  # no two spawned footprints overlap
        sep_t = max(ini.spawn_min_separation, self.rc + self.r_t)  # nor one the target's disc
        tx, ty = self.target[0], self.target[2]
        hx, hy = half
        for attempt in range(1, SPAWN_TRIES * SPAWN_MAX_WIDENINGS + 1):
            x = cx + rng.uniform(-hx, hx)
            y = cy + rng.uniform(-hy, hy)
            if math.hypot(x - tx, y - ty) >= sep_t and all(math.hypot(x - o[0], y - o[1]) >= sep for o in others):
                break
            if attempt % SPAWN_TRIES == 0:  # the box is full: widen it
                hx, hy = max(hx * SPAWN_WIDEN, sep), max(hy * SPAWN_WIDEN, sep)
        else:
            raise ValueError(f"robot {robot}: no spawn spot {sep:g} m from the {len(others)} robots present "
                             f"and {sep_t:g} m from the target in {SPAWN_TRIES * SPAWN_MAX_WIDENINGS} draws")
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
        self.rng_prox[robot] = generator(self.seed, KEY_PROXIMITY, robot)
        self.pending[robot] = []
        return X

    def remove_robot(self, robot: int) -> None:
        for d in (self.robots, self.tau, self.u_prev, self.rng_sensors, self.rng_radio, self.pending,
                  self.rng_prox):
            d.pop(robot, None)
        self.in_contact = {p for p in self.in_contact if robot not in p}
        for lst in self.pending.values():
            lst[:] = [b[b[:, 0] != robot] for b in lst]
        for by_receiver in self.in_flight.values():
            by_receiver.pop(robot, None)
            for lst in by_receiver.values():
                lst[:] = [b[b[:, 0] != robot] for b in lst]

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
        prox = self._proximity() if s.proximity_radius_m > 0.0 and n else {}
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
                receptions=_block(self.pending[i]),
                n_alive=n,
                proximity=prox.get(i, ()),
            )
            self.pending[i] = []
        return out

    def _proximity(self) -> dict[int, tuple[tuple[float, float], ...]]:
        """The proximity sensor at t_k: per robot, (range, bearing) of the nearest point of
        every other body's footprint whose distance from the robot's centre is at most
        sensors.proximity_radius_m, nearest first; range and bearing noise drawn from the
        robot's own proximity generator, 2 normals per body seen (none when nothing is near).

        From PROXIMITY_NUMPY_MIN_ROBOTS robots on the pairs are found and their nearest points
        computed in numpy (`_proximity_pairs_numpy`: the same IEEE operations, the same
        numbers); below, pair by pair (`_proximity_pairs`)."""
        s = self.sc.sensors
        R = s.proximity_radius_m
        ids = self.ids()
        states = [self.robots[i].tolist() for i in ids]
        if len(ids) >= PROXIMITY_NUMPY_MIN_ROBOTS:
            seen = self._proximity_pairs_numpy(ids, states, R)
        else:
            seen = self._proximity_pairs(ids, states, R)
        T = self.target.tolist()
        tx, ty, r_t = T[0], T[2], self.r_t
        for a, Xa in enumerate(states):
            dx, dy = tx - Xa[0], ty - Xa[2]
            if abs(dx) <= R + r_t and abs(dy) <= R + r_t:
                dc = math.hypot(dx, dy)
                if dc - r_t <= R:
                    seen.setdefault(ids[a], []).append((max(dc - r_t, 0.0), math.atan2(dy, dx)))
        out = {}
        s_r, s_psi = s.sigma_prox_R, s.sigma_prox_psi
        for i in sorted(seen):
            ret = sorted(seen[i])
            w = self.rng_prox[i].standard_normal(2 * len(ret)).tolist()
            out[i] = tuple([(max(0.0, rho + s_r * w_r), psi + s_psi * w_psi)
                            for (rho, psi), w_r, w_psi in zip(ret, w[0::2], w[1::2])])
        return out

    def _proximity_pairs(self, ids, states, R) -> dict[int, list[tuple[float, float]]]:
        """The robot-robot returns of `_proximity` (true range, bearing; unsorted), pair by pair."""
        hl, hw = self.hl, self.hw
        reach = R + self.rc  # a car whose centre is farther than this (per axis) is out of range
        seen: dict[int, list] = {}
        n = len(ids)
        for a in range(n):
            Xa = states[a]
            xa, ya = Xa[0], Xa[2]
            for b in range(a + 1, n):
                Xb = states[b]
                xb, yb = Xb[0], Xb[2]
                if abs(xb - xa) > reach or abs(yb - ya) > reach:
                    continue
                for (i, x, y), (X, bx, by) in (((ids[a], xa, ya), (Xb, xb, yb)), ((ids[b], xb, yb), (Xa, xa, ya))):
                    qx, qy = collide.nearest_point_rect(x, y, bx, by, math.cos(X[4]), math.sin(X[4]), hl, hw)
                    rho = math.hypot(qx - x, qy - y)
                    if rho <= R:
                        seen.setdefault(i, []).append((rho, math.atan2(qy - y, qx - x)))
        return seen

    def _proximity_pairs_numpy(self, ids, states, R) -> dict[int, list[tuple[float, float]]]:
        """`_proximity_pairs` over all pairs at once (issue 15: `_proximity` took 1.6 ms a tick
        in a 32-robot hunt pair by pair, 0.83 ms so). Only IEEE +, -, *, min and max run in numpy, exactly as collide.nearest_point_rect
        does them on floats; cos, sin, hypot and atan2 stay math's: the returns are the same
        floats in the same order (tests/test_collide.py compares the two)."""
        hl, hw = self.hl, self.hw
        reach = R + self.rc
        n = len(ids)
        X = np.array(states)
        x, y = X[:, 0], X[:, 2]
        c = np.array([math.cos(th) for th in X[:, 4].tolist()])
        sn = np.array([math.sin(th) for th in X[:, 4].tolist()])
        a_idx, b_idx = _pairs_upper(n)
        near = (np.abs(x[b_idx] - x[a_idx]) <= reach) & (np.abs(y[b_idx] - y[a_idx]) <= reach)
        a_idx, b_idx = a_idx[near], b_idx[near]
        if not len(a_idx):
            return {}
        # both directions of each pair, in the scalar loop's order: observer a sees b, then b sees a
        obs = np.stack([a_idx, b_idx], axis=1).ravel()
        car = np.stack([b_idx, a_idx], axis=1).ravel()
        px, py, cx, cy, cc, ss = x[obs], y[obs], x[car], y[car], c[car], sn[car]
        dx, dy = px - cx, py - cy
        u = np.maximum(-hl, np.minimum(hl, dx * cc + dy * ss))
        w = np.maximum(-hw, np.minimum(hw, dy * cc - dx * ss))
        gx = (cx + u * cc - w * ss) - px  # nearest point - observer
        gy = (cy + u * ss + w * cc) - py
        gx, gy = gx.tolist(), gy.tolist()
        rho = list(map(math.hypot, gx, gy))
        seen: dict[int, list] = {}
        for o, r, ex, ey in zip(obs.tolist(), rho, gx, gy):
            if r <= R:
                seen.setdefault(ids[o], []).append((r, math.atan2(ey, ex)))
        return seen

    def radio(self, radios: list[Radio]) -> None:
        """The medium: each broadcast of tick k reaches every other live robot, measured on
        the geometry of t_k, delivered with sense_{k+1}.

        sensors.reception for every (receiver, sender) pair, in numpy over all pairs at once
        (992 pairs a tick at 32 robots; issue 15) from RADIO_NUMPY_MIN_PAIRS pairs on, packet
        by packet below (the numbers then agree to an ulp of the log and atan2): receiver i
        draws its 7 normals per packet from its own generator, in sender order, as
        sensors.reception would one by one."""
        s = self.sc.sensors
        by_sender = sorted((r for r in radios if r.robot in self.robots), key=lambda r: r.robot)
        if not by_sender:
            return
        senders = [r.robot for r in by_sender]
        m = len(senders)
        at = {j: n for n, j in enumerate(senders)}
        ids = self.ids()
        xy = {i: (X[0], X[2]) for i, X in ((i, self.robots[i].tolist()) for i in ids)}
        f = self.sc.radio
        cuts = [(set(a), set(b)) for t0, t1, a, b in f.partitions if t0 <= self.t < t1]
        faulty = f.loss > 0.0 or f.max_range_m is not None or bool(cuts)
        nw = sensors.RECEPTION_NORMALS
        others = _others(m)  # [every sender, every sender but the 0th, but the 1st, ...]
        receivers, heard, draws = [], [], []
        for i in ids:
            n = at.get(i)
            idx = others[0 if n is None else n + 1]  # every sender but i
            if not len(idx):
                continue
            receivers.append(i)
            heard.append(idx)
            draws.append(self.rng_sensors[i].standard_normal((len(idx), nw)))
        if not receivers:
            return
        counts = [len(h) for h in heard]
        if sum(counts) < RADIO_NUMPY_MIN_PAIRS:  # a few packets: numpy's per-call cost loses
            self._radio_scalar(receivers, heard, draws, senders, by_sender, xy, cuts, faulty)
            return
        S = np.concatenate(heard)
        W = np.concatenate(draws)
        rxy = np.repeat(np.array([xy[i] for i in receivers]), counts, axis=0)
        sxy = np.array([xy[j] for j in senders])[S]
        pay = np.array([(r.theta, r.v, r.phi, r.tau[0], r.tau[1]) for r in by_sender])[S]
        dx, dy = sxy[:, 0] - rxy[:, 0], sxy[:, 1] - rxy[:, 1]
        out = np.empty((len(S), nw))
        # Eq 43: p0 + alpha ln R + w_p (R >= 1e-12: two bodies cannot share a centre, and a
        # log of 0 would be -inf on the wire); bearing; Eqs 53, 68: the noisy payload
        out[:, 0] = s.p0 + s.alpha * np.log(np.maximum(np.hypot(dx, dy), 1e-12)) + s.sigma_p * W[:, 0]
        out[:, 1] = np.arctan2(dy, dx) + s.sigma_psi * W[:, 1]
        sig = np.array([s.sigma_theta, s.sigma_v, s.sigma_phi, s.sigma_tau, s.sigma_tau])
        out[:, 2:] = pay + sig * W[:, 2:]
        # the packets as Receptions rows, (sender, 7 floats): no Python object per packet
        block = np.empty((len(S), RECEPTION_FIELDS))
        block[:, 0] = np.array(senders, dtype=float)[S]
        block[:, 1:] = out
        if faulty:  # each receiver's survivors, in receiver order (their loss draws too)
            names = [senders[n] for n in S.tolist()]
            keep, kept, pos = [], [], 0
            for i, c in zip(receivers, counts):
                mine = self._survivors(i, names[pos:pos + c], xy, cuts)
                keep += mine
                kept.append(sum(mine))
                pos += c
            block, counts = block[np.array(keep, dtype=bool)], kept
        self._deliver(receivers, counts, block)

    def _radio_scalar(self, receivers, heard, draws, senders, by_sender, xy, cuts, faulty) -> None:
        """`radio` packet by packet with sensors._reception (math on floats), for few pairs."""
        s = self.sc.sensors
        payload = [(r.theta, r.v, r.phi, r.tau[0], r.tau[1]) for r in by_sender]
        flat, counts = [], []  # every receiver's packets as one block's items, sliced below
        for i, idx, w in zip(receivers, heard, draws):
            idx, w = idx.tolist(), w.tolist()
            names = [senders[n] for n in idx]
            keep = self._survivors(i, names, xy, cuts) if faulty else None
            rx = xy[i]
            c = 0
            for q, (n, j) in enumerate(zip(idx, names)):
                if keep is None or keep[q]:
                    flat.extend(sensors._reception(rx, xy[j], j, payload[n], w[q], s))
                    c += 1
            counts.append(c)
        self._deliver(receivers, counts, np.array(flat, dtype=float).reshape(-1, RECEPTION_FIELDS))

    def _deliver(self, receivers: list[int], counts: list[int], block: np.ndarray) -> None:
        """Receiver receivers[n] gets the next counts[n] rows of `block` (Receptions rows, in
        order): with its next sense, or radio.delay_ticks ticks later."""
        delay = self.sc.radio.delay_ticks
        pos = 0
        for i, c in zip(receivers, counts):
            if delay:
                pending = self.in_flight.setdefault(self.k + 1 + delay, {}).setdefault(i, [])
            else:
                pending = self.pending[i]
            pending.append(block[pos:pos + c])
            self.radio_delivered += c
            pos += c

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
            tau = model._actuator_pair(t1, p1, u1, t2, p2, u2, rp.tau1_max, rp.tau2_max, dt, rp.rho)
            taus.append(tau)
            self.tau[i] = np.array(tau)
            self.u_prev[i] = np.array([u1, u2])
        noise = force_noise(self.rng_target, self.sc.target, dt)
        # physics.step_bodies on the floats it would convert to
        before = [self.robots[i].tolist() for i in ids]
        target0 = self.target.tolist()
        fast = step_bodies_kernel(np.array(before, dtype=float).reshape(-1, 8), np.array(taus, dtype=float).reshape(-1, 2),
                                  np.array(target0), noise, dt, rp, self.sc.target)
        if fast is not None:  # the same floats, compiled
            states, target = fast[0].tolist(), fast[1].tolist()
        else:
            states, target = _step_bodies_lists(before, target0, taus, noise.tolist(), dt, rp, self.sc.target)
        clip = rp.steering_stop
        for n, X in enumerate(states):
            if clip and abs(X[7]) > rp.steer_limit:  # step_bodies' clip_steering, per robot
                states[n] = model.clip_steering(np.array(X), rp).tolist()
        self.k += 1
        self._contact(ids, before, states, target0, target)
        for i, X in zip(ids, states):
            self.robots[i] = np.array(X)
        self.target = np.array(target)

    def _contact(self, ids, before, states, target0, target) -> None:
        """Contacts of the step just taken (t_k -> t_k+1); states, target: the bodies at
        t_k+1, changed in place by the response.

        A pair touches when its footprints overlap at t_k+1 (world/collide.py). With
        contact.response = "stop" the two bodies of each such pair halt where they first
        touch: their poses (x, y, theta) are moved back along the step's straight line to the
        last fraction at which the pair does not overlap (bisection), and every velocity
        (x_dot, y_dot, theta_dot, v; the target's x_dot, y_dot) is set to 0 - a perfectly
        inelastic stop, so no energy is created and no overlap remains (a stopped body that
        now overlaps a third one is moved back again; after 8 such rounds every body of a
        pair still overlapping goes back to its pose at t_k, until none overlaps). A pair that already overlapped at t_k (e.g. with response "none") is left as it
        is. Each pair that touches and was not in contact gives one event (t_k+1, a, b,
        |relative centre velocity| at t_k+1 before the response); the pair stays in contact
        until its clearance exceeds contact.release_m."""
        c = self.sc.contact
        hl, hw, r_t = self.hl, self.hw, self.r_t
        T = collide.TARGET
        tx, ty = target[0], target[2]
        # pairs near at t_k+1, or near enough for a body moved back towards its pose at t_k
        # to reach the other: the margin grows by twice the largest step of any body
        step = math.hypot(tx - target0[0], ty - target0[2])
        for X, X0 in zip(states, before):
            step = max(step, abs(X[0] - X0[0]) + abs(X[2] - X0[2]))
        reach = 2.0 * self.rc + c.release_m + 2.0 * step
        reach_t = self.rc + r_t + c.release_m + 2.0 * step
        near = []  # (a, b) with a < b whose bounding circles come within release_m
        n = len(ids)
        for m in range(n):
            Xa = states[m]
            ax, ay = Xa[0], Xa[2]
            if abs(tx - ax) <= reach_t and abs(ty - ay) <= reach_t and math.hypot(tx - ax, ty - ay) <= reach_t:
                near.append((T, ids[m]))
            for q in range(m + 1, n):
                Xb = states[q]
                if abs(Xb[0] - ax) <= reach and abs(Xb[2] - ay) <= reach:
                    near.append((ids[m], ids[q]))
        if not near and not self.in_contact:
            self.new_contacts = ()
            return
        new = {i: (X[0], X[2], X[4]) for i, X in zip(ids, states)}
        new[T] = (tx, ty, None)
        # exact footprint distances only where they can matter: a pair whose centres are
        # farther apart than its two bounding radii + release_m neither touches nor stays in
        # contact (its distance is > release_m), so it needs none (issue 15: at 48 robots in
        # a crowd this halves the separating-axes tests)
        far_rr, far_rt = (2.0 * self.rc + c.release_m) ** 2, (self.rc + r_t + c.release_m) ** 2

        def close(p) -> bool:
            a, b = new[p[0]], new[p[1]]
            return (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 <= (far_rt if T in p else far_rr)

        dist = {p: collide.signed_distance(new[p[0]], new[p[1]], hl, hw, r_t) for p in near if close(p)}
        hits = [p for p, dd in dist.items() if dd < 0.0]
        vel = {i: (X[1], X[3]) for i, X in zip(ids, states)}
        vel[T] = (target[1], target[3])
        events = []
        t = self.t
        for a, b in hits:
            if (a, b) not in self.in_contact:
                va, vb = vel[a], vel[b]
                events.append((t, a, b, math.hypot(va[0] - vb[0], va[1] - vb[1])))
        if hits and c.response == "stop":
            old = {i: (X[0], X[2], X[4]) for i, X in zip(ids, before)}
            old[T] = (target0[0], target0[2], None)
            cur = dict(new)
            stopped: set[int] = set()
            todo = hits
            for round_ in range(8):
                moved = set()
                for a, b in todo:
                    if collide.signed_distance(old[a], old[b], hl, hw, r_t) < 0.0:
                        continue  # overlapping already at t_k: nothing to go back to
                    f = collide.first_touch(old[a], cur[a], old[b], cur[b], hl, hw, r_t)
                    for x in (a, b):
                        cur[x] = collide._lerp_pose(old[x], cur[x], f)
                        moved.add(x)
                stopped |= moved
                if not moved:  # every pair left overlapped already at t_k: left as it is
                    todo = []
                    break
                todo = [p for p in near if (p[0] in moved or p[1] in moved)
                        and collide.signed_distance(cur[p[0]], cur[p[1]], hl, hw, r_t) < 0.0
                        and collide.signed_distance(old[p[0]], old[p[1]], hl, hw, r_t) >= 0.0]
                if not todo:
                    break
            while todo:  # not settled in 8 rounds (bodies pushing each other back in turn):
                for a, b in todo:  # the bodies of each pair still overlapping go back to t_k
                    cur[a], cur[b] = old[a], old[b]
                    stopped |= {a, b}
                todo = [p for p in near if (cur[p[0]] != old[p[0]] or cur[p[1]] != old[p[1]])
                        and collide.signed_distance(cur[p[0]], cur[p[1]], hl, hw, r_t) < 0.0
                        and collide.signed_distance(old[p[0]], old[p[1]], hl, hw, r_t) >= 0.0]
            index = {i: n for n, i in enumerate(ids)}
            for x in stopped:
                px, py, th = cur[x]
                if x == T:
                    target[0], target[1], target[2], target[3] = px, 0.0, py, 0.0
                else:
                    X = states[index[x]]
                    X[0], X[1], X[2], X[3], X[4], X[5], X[6] = px, 0.0, py, 0.0, th, 0.0, 0.0
            new = cur
            # only pairs with a stopped body moved: the others keep their distance; and only
            # the distances of pairs in contact are read below (whether they stay in contact)
            for p in self.in_contact.intersection(near):
                if p[0] in stopped or p[1] in stopped:
                    if close(p):
                        dist[p] = collide.signed_distance(new[p[0]], new[p[1]], hl, hw, r_t)
                    else:
                        dist.pop(p, None)
        self.in_contact = set(hits) | {p for p in self.in_contact if dist.get(p, math.inf) <= c.release_m}
        self.new_contacts = tuple(events)
        self.contacts.extend(events)

    def true_force(self) -> np.ndarray:
        ids = self.ids()
        if not ids:
            return np.zeros(2)
        xy = [(X[0], X[2]) for X in (self.robots[i].tolist() for i in ids)]
        tx, _, ty, _ = self.target.tolist()
        return np.array(_escape_force_xy(xy, tx, ty))


def _block(chunks: list[np.ndarray]) -> Receptions:
    """A receiver's pending blocks as one Receptions (in the order they were delivered)."""
    if not chunks:
        return NO_RECEPTIONS
    return Receptions(chunks[0] if len(chunks) == 1 else np.concatenate(chunks))
