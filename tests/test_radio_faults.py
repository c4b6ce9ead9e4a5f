"""Radio faults of the world's medium ([radio]: loss, delay, range, partitions), issue 6.

The medium (world/core.py) is tested on its own (what is delivered, to whom, when; the loss
draws come from their own generator) and through whole hunts: at 30 % loss the group still
encircles the target, and after a 20 s partition of two robots from the other two the
teammate filters come back and re-converge. Numbers: docs/RELIABILITY.md.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.params import RadioParams, Scenario
from agent.protocol import Radio
from agent.scenario import ScenarioError, scenario_from_dict, scenario_to_dict
from tools.metrics import robot_robot_rmse, summarize
from tools.scenario_files import load_scenario
from tools.sim import run
from world.core import World

SEEDS = (1, 2, 3)
ENCIRCLEMENT_BAR = 0.1  # issue 6: encirclement_error < 0.1
LOSS_RATE_TOL = 0.02  # |measured - set| loss fraction over ~12 000 packets (binomial sd 0.004)
PARTITION = (40.0, 60.0)  # s
LAST_40_S = "run.window_s=[80.0, 120.0]"
CUT = f"radio.partitions=[[{PARTITION[0]}, {PARTITION[1]}, [0, 1], [2, 3]]]"
RECONVERGED_RR_M = 0.16  # m: robot-robot RMSE over 70-80 s (no partition: 0.124-0.126)
REFILTER_S = 0.1  # s after the partition ends by which every robot has all its filters again


def _radios(world: World) -> list[Radio]:
    return [Radio(robot=i, k=world.k, theta=0.0, v=0.0, phi=0.0, tau=(0.0, 0.0)) for i in world.ids()]


def _world(n: int = 4, **radio) -> World:
    sc = dataclasses.replace(Scenario(), radio=RadioParams(**radio))
    w = World(sc, seed=7)
    for i in range(n):
        w.add_robot(i)
    return w


def _heard(senses) -> dict[int, list[int]]:
    return {i: [r.sender for r in s.receptions] for i, s in senses.items()}


def test_defaults_draw_nothing_from_the_radio_generator_and_change_nothing():
    w = _world()
    before = {i: g.bit_generator.state for i, g in w.rng_radio.items()}
    for _ in range(3):
        w.sense()
        w.radio(_radios(w))
        w.step({})
    assert {i: g.bit_generator.state for i, g in w.rng_radio.items()} == before
    assert _heard(w.sense()) == {i: [j for j in range(4) if j != i] for i in range(4)}
    assert w.radio_lost == {"loss": 0, "range": 0, "partition": 0}


def test_loss_rate_matches_the_probability_and_sensor_noise_is_unchanged():
    lossy, clean = _world(loss=0.3), _world()
    for _ in range(1000):
        for w in (lossy, clean):
            w.sense()
            w.radio(_radios(w))
    sent = 1000 * 4 * 3
    assert abs(lossy.radio_lost["loss"] / sent - 0.3) < LOSS_RATE_TOL
    assert lossy.radio_delivered + lossy.radio_lost["loss"] == sent
    # the reception noise is drawn for every packet before the loss decides
    assert all(lossy.rng_sensors[i].bit_generator.state == clean.rng_sensors[i].bit_generator.state for i in range(4))


def test_delay_delivers_d_ticks_later_with_the_payload_of_the_send_tick():
    w = _world(delay_ticks=3)
    got = []
    for k in range(6):
        senses = w.sense()
        got.append(len(senses[0].receptions))
        w.radio([Radio(robot=i, k=k, theta=0.1 * k, v=0.0, phi=0.0, tau=(0.0, 0.0)) for i in w.ids()])
        w.step({})
    assert got == [0, 0, 0, 0, 3, 3]  # sent at tick 0, delivered with sense_{0+1+3}
    # payload theta of tick 1 (+ noise sigma_theta = 0.01) arrives with sense_5
    assert all(abs(r.theta - 0.1) < 0.05 for r in senses[0].receptions)


def test_a_robot_that_leaves_takes_its_packets_in_flight_with_it():
    w = _world(delay_ticks=2)
    w.sense()
    w.radio(_radios(w))
    w.remove_robot(2)
    w.step({})
    for _ in range(2):  # ticks 1, 2: in flight
        assert all(not s.receptions for s in w.sense().values())
        w.step({})
    heard = _heard(w.sense())  # tick 3 = 0 + 1 + delay
    assert heard == {0: [1, 3], 1: [0, 3], 3: [0, 1]}


MEDIUM_TOL = 1e-12  # relative: the numpy medium and the packet-by-packet one differ by an ulp of log, atan2


@pytest.mark.parametrize("radio", [
    {},
    {"loss": 0.3, "max_range_m": 12.0, "partitions": ((0.2, 0.6, (0, 1, 2), (5, 6)),), "delay_ticks": 2},
], ids=["clean", "loss-range-partition-delay"])
def test_the_numpy_medium_delivers_what_the_packet_by_packet_one_does(monkeypatch, radio):
    """8 robots (56 pairs: World.radio's numpy path) against the same world sent packet by
    packet (RADIO_NUMPY_MIN_PAIRS out of reach), 20 ticks of a spread-out crowd, robot 3's
    radio silent on odd ticks (it hears all seven, nobody hears it: a receiver that is not a
    sender): the same packets to the same receivers in the same order, the same counts of
    faults, the same generators' states after, the values to an ulp."""
    import world.core as core

    default = core.RADIO_NUMPY_MIN_PAIRS
    assert 8 * 7 >= default
    worlds = []
    for numpy_path in (True, False):
        w = _world(8, **radio)
        for i in range(8):  # 8 bodies 0-21 m apart, so that max_range_m cuts some links
            w.robots[i][0], w.robots[i][2] = 3.0 * i, 1.5 * (i % 3)
        worlds.append(w)
    got = [[], []]
    for k in range(20):
        for n, w in enumerate(worlds):
            monkeypatch.setattr(core, "RADIO_NUMPY_MIN_PAIRS", default if n == 0 else 10**9)
            senses = w.sense()
            got[n].append({i: s.receptions for i, s in senses.items()})
            w.radio([Radio(robot=i, k=k, theta=0.1 * i, v=0.2, phi=-0.1, tau=(0.3, -0.4)) for i in w.ids()
                     if not (k % 2 and i == 3)])
            w.step({})
    a, b = worlds
    assert sum(len(r) for tick in got[0] for r in tick.values()) > 0
    if not radio:  # robot 3 silent on tick 1: nobody has its packet in sense 2, it has all 7
        assert all(3 not in r.senders() for i, r in got[0][2].items() if i != 3)
        assert list(got[0][2][3].senders()) == [0, 1, 2, 4, 5, 6, 7]
    for ta, tb in zip(*got):
        for i in ta:
            assert ta[i].senders() == tb[i].senders()
            np.testing.assert_allclose(ta[i].array, tb[i].array, rtol=MEDIUM_TOL, atol=MEDIUM_TOL)
    assert (a.radio_delivered, a.radio_lost) == (b.radio_delivered, b.radio_lost)
    if radio:
        assert all(a.radio_lost[c] > 0 for c in ("loss", "range", "partition")), a.radio_lost
    for i in range(8):
        assert a.rng_sensors[i].bit_generator.state == b.rng_sensors[i].bit_generator.state
        assert a.rng_radio[i].bit_generator.state == b.rng_radio[i].bit_generator.state


def test_range_and_partition_cut_the_right_links():
    w = _world(max_range_m=1e-3)
    w.sense()
    w.radio(_radios(w))
    assert all(not s.receptions for s in w.sense().values())
    w = _world(partitions=((0.0, 0.1, (0, 1), (2,)),))
    w.sense()
    w.radio(_radios(w))
    assert _heard(w.sense()) == {0: [1, 3], 1: [0, 3], 2: [3], 3: [0, 1, 2]}
    w.step({})
    w.step({})  # t = 0.1: the partition is over
    w.radio(_radios(w))
    assert _heard(w.sense()) == {i: [j for j in range(4) if j != i] for i in range(4)}


@pytest.mark.parametrize(
    "radio, message",
    [
        ({"loss": 1.5}, "radio.loss must be <= 1"),
        ({"loss": -0.1}, "radio.loss must be >= 0"),
        ({"delay_ticks": -1}, "radio.delay_ticks must be >= 0"),
        ({"max_range_m": 0.0}, "radio.max_range_m must be > 0"),
        ({"partitions": [[10.0, 5.0, [0], [1]]]}, "t0_s < t1_s"),
        ({"partitions": [[0.0, 5.0, [0, 1], [1]]]}, "disjoint"),
        ({"partitions": [[0.0, 5.0, [0]]]}, "radio.partitions[0]"),
    ],
)
def test_bad_radio_keys_are_refused_by_name(radio, message):
    with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("]", r"\]")):
        scenario_from_dict({"radio": radio})


def test_radio_keys_round_trip_through_the_join_reply_dict():
    sc = load_scenario("hunt", sets=["radio.loss=0.2", "radio.delay_ticks=1", "radio.max_range_m=30.0", CUT])
    assert scenario_from_dict(scenario_to_dict(sc)) == sc
    assert sc.radio.partitions == ((40.0, 60.0, (0, 1), (2, 3)),)


@pytest.mark.slow
def test_at_30_percent_loss_the_group_still_encircles():
    for seed in SEEDS:
        s = summarize(run(load_scenario("hunt", sets=["radio.loss=0.3"], seed=seed)))
        assert s["encirclement_error"] < ENCIRCLEMENT_BAR, (seed, s["encirclement_error"])


@pytest.fixture(scope="module")
def partition_run():
    """seed -> (scenario, log) of the partitioned hunt, run once per seed for the two tests
    below (the run is deterministic: both see the very run they would have made)."""
    cache: dict = {}

    def get(seed: int):
        if seed not in cache:
            sc = load_scenario("hunt", sets=[LAST_40_S, CUT], seed=seed)
            cache[seed] = sc, run(sc)
        return cache[seed]

    return get


@pytest.mark.slow  # a whole 120 s hunt
@pytest.mark.parametrize("seed", SEEDS)
def test_after_a_partition_the_teammate_filters_come_back_and_reconverge(partition_run, seed):
    sc, log = partition_run(seed)
    t = log.t
    filters = np.isfinite(log.est_rel[..., 0]).sum(axis=2)  # (K, N)
    during = (t > PARTITION[0] + 2 * sc.estimator.teammate_timeout_s) & (t < PARTITION[1])
    assert (filters[during] == 1).all()  # each robot keeps only its partner's filter
    back = (t >= PARTITION[1] + REFILTER_S)
    assert (filters[back] == 3).all()
    rr = robot_robot_rmse(log.robots, log.est_rel, (t >= 70.0) & (t < 80.0))
    assert rr < RECONVERGED_RR_M, rr


# Seed 2 used to miss the bar (0.329): the one-sided spring, unbounded, threw robots out of
# the ring when R_R jumped at the partition's start and when the pairs re-merged (~20 m/s^2
# commanded). Three defaults (ours, docs/PAPER.md rows 24-25) make every seed of 1-10 re-form:
# control.group_memory_s (a teammate unheard for a while still counts in N: no R_R jump),
# spring_accel_max (the spring bounded near the ring) and spring_guard_m (a collision guard
# under the bound). Numbers: docs/RELIABILITY.md.
@pytest.mark.slow  # a whole 120 s hunt
@pytest.mark.parametrize("seed", SEEDS)
def test_after_a_partition_the_group_reforms(partition_run, seed):
    _, log = partition_run(seed)
    enc = summarize(log)["encirclement_error"]
    assert enc < ENCIRCLEMENT_BAR, enc


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("spring_accel_max", 0.0, "control.spring_accel_max must be > 0"),
        ("spring_accel_max", -1.0, "control.spring_accel_max must be > 0"),
        ("spring_bound_radius", 0.0, "control.spring_bound_radius must be > 0"),
        ("spring_guard_m", -2.5, "control.spring_guard_m must be > 0"),
    ],
)
def test_bad_spring_bound_keys_are_refused_by_name(key, value, message):
    with pytest.raises(ScenarioError, match=message):
        scenario_from_dict({"control": {key: value}})
    assert scenario_from_dict({"control": {"spring_accel_max": "none"}}).control.spring_accel_max is None


@pytest.mark.slow  # a whole 120 s hunt
def test_without_the_spring_bound_and_group_memory_seed_2_does_not_reform():
    """The previous defaults (Eq 100 spring unbounded, group_memory_s = 0) on seed 2: the
    robots thrown out at the re-merge are still 6.7 and 7.1 m from the target on average
    (0.329; the defaults: 0.029). Either key alone is not enough (docs/RELIABILITY.md). The
    previous defaults had no safety layer and no ring slide either (with the safety layer: 0.294;
    with the ring slide: 0.270)."""
    sc = load_scenario("hunt", sets=[LAST_40_S, CUT, "control.spring_accel_max=none", "control.group_memory_s=0",
                                     "control.safety=false", "control.ring_slide=0"], seed=2)
    s = summarize(run(sc))
    assert s["encirclement_error"] > 3 * ENCIRCLEMENT_BAR, s["encirclement_error"]
    assert max(s["distance_to_target_m"]["per_robot_mean"]) > 7.0, s["distance_to_target_m"]

