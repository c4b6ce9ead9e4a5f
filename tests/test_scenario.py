"""agent.scenario and tools.scenario_files: dict <-> Scenario, validation, overrides, built-ins."""

from __future__ import annotations

import dataclasses
import math
import tomllib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.params import (
    TABLES,
    ControlParams,
    InitialParams,
    RobotParams,
    RunParams,
    Scenario,
    ScheduleParams,
)
from agent.scenario import (
    AT_LEAST_ONE,
    CHOICES,
    NON_NEGATIVE,
    POSITIVE,
    ScenarioError,
    apply_overrides,
    load_toml_file,
    scenario_from_dict,
    scenario_to_dict,
)
from tools.scenario_files import (
    BUILTIN_SPECS,
    BUILTINS,
    COMMENTS,
    builtin_text,
    load_scenario,
    render_builtin,
)

# ------------------------------------------------------------------------------ built-ins

EXPECTED = {
    "follow": Scenario(
        name="follow",
        run=RunParams(mode="follow", robots=1),
        initial=InitialParams(robots=((-15.0, 0.0, 0.0, 0.0, 0.0),)),
    ),
    "hunt": Scenario(name="hunt"),
    "cover": Scenario(
        name="cover",
        run=RunParams(mode="cover", robots=4),
        initial=InitialParams(robots=((-14.0, 3.0, 120.0, 0.0, 0.0),)),
    ),
    "crash": Scenario(
        name="crash",
        run=RunParams(mode="follow", robots=2, duration_s=20.0, window_s=(10.0, 20.0)),
        control=ControlParams(safety=False),
        initial=InitialParams(target=(0.0, 0.0, 40.0, 0.0),
                              robots=((-4.0, 0.0, 0.0, 3.0, 0.0), (4.0, 0.0, 180.0, 3.0, 0.0))),
    ),
}


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_equals_defaults_except_documented_differences(name):
    assert load_scenario(name) == EXPECTED[name]


def test_builtin_specific_fields():
    follow, hunt, cover = (load_scenario(n) for n in ("follow", "hunt", "cover"))
    assert (follow.run.mode, follow.run.robots) == ("follow", 1)
    assert follow.initial.robots == ((-15.0, 0.0, 0.0, 0.0, 0.0),)
    assert (hunt.run.mode, hunt.run.robots, hunt.initial.robots) == ("hunt", 4, ())
    assert (cover.run.mode, cover.run.robots) == ("cover", 4)
    assert len(cover.initial.robots) == 1 and cover.initial.robots[0][2] == 120.0
    for s in (follow, hunt, cover):
        assert s.robot == RobotParams() and s.control == ControlParams()
        assert s.control.R_R is None and s.robot.I is None
        assert s.robot.steer_limit == math.pi / 2
        assert s.schedule == ScheduleParams()


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_writes_out_every_key_with_a_comment(name):
    text = builtin_text(name)
    parsed = tomllib.loads(text)
    assert set(parsed) == set(TABLES)
    for table, cls in TABLES.items():
        assert set(parsed[table]) == {f.name for f in dataclasses.fields(cls)}, table
    for line in text.splitlines():
        if "=" in line and not line.lstrip().startswith("#"):
            assert "#" in line, f"{name}.toml: no comment on {line!r}"


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_file_is_rendered_from_params(name):
    assert builtin_text(name) == render_builtin(name), (
        f"tools/scenarios/{name}.toml is stale: run python -m tools.scenario_files --write"
    )


def test_curated_comments_name_fields_of_params():
    fields = {f"{t}.{f.name}" for t, cls in TABLES.items() for f in dataclasses.fields(cls)}
    assert [key for key in COMMENTS if key not in fields] == []
    for _, _, notes in BUILTIN_SPECS.values():
        assert [key for key in notes if key not in fields] == []


@pytest.mark.parametrize("name", BUILTINS)
def test_round_trip_builtins(name):
    s = load_scenario(name)
    assert scenario_from_dict(scenario_to_dict(s)) == s


def test_to_dict_is_plain_data():
    d = scenario_to_dict(load_scenario("cover"))
    assert d["name"] == "cover"
    assert d["control"]["R_R"] == "none"
    assert d["initial"]["robots"] == [[-14.0, 3.0, 120.0, 0.0, 0.0]]
    assert d["run"]["window_s"] == [60.0, 110.0]


finite = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)
positive = st.floats(min_value=1e-3, max_value=1e3, allow_nan=False)


@st.composite
def scenarios(draw):
    n = draw(st.integers(1, 8))
    dt = draw(st.floats(min_value=1e-3, max_value=0.5))
    pose = st.tuples(finite, finite, finite, finite, st.floats(-90.0, 90.0))
    event = st.tuples(st.floats(0.0, 1e3), st.sampled_from(["join", "leave"]), st.integers(0, 20))
    w0 = draw(st.floats(0.0, 100.0))
    return Scenario(
        name=draw(st.text(min_size=1, max_size=10)),
        run=RunParams(
            mode=draw(st.sampled_from(["follow", "hunt", "cover"])),
            robots=n,
            dt_s=dt,
            duration_s=dt * draw(st.integers(1, 10_000)),
            seed=draw(st.integers(0, 2**32)),
            window_s=(w0, w0 + draw(positive)),
        ),
        robot=RobotParams(I=draw(st.none() | positive), steering_stop=draw(st.booleans())),
        # an explicit R_R only with spacing = "fixed" (by_count derives it: refused otherwise)
        control=(lambda spacing: ControlParams(
            R_R=draw(st.none() | positive) if spacing == "fixed" else None, spacing=spacing
        ))(draw(st.sampled_from(["fixed", "by_count"]))),
        # a robot exactly on the target (the origin) is refused by validation
        initial=InitialParams(robots=tuple(draw(st.lists(pose.filter(lambda p: (p[0], p[1]) != (0.0, 0.0)),
                                                        max_size=n)))),
        schedule=ScheduleParams(events=tuple(draw(st.lists(event, max_size=4)))),
    )


@settings(deadline=None)  # a property of values, not of time: the default 200 ms failed under load
@given(scenarios())
def test_round_trip_property(s):
    assert scenario_from_dict(scenario_to_dict(s)) == s


# ----------------------------------------------------------------------------- from_dict


def test_empty_dict_is_defaults_with_the_given_name():
    assert scenario_from_dict({}) == Scenario(name="custom")
    assert scenario_from_dict({}, name="x") == Scenario(name="x")


def test_int_given_for_float_becomes_float():
    s = scenario_from_dict({"run": {"duration_s": 10}})
    assert s.run.duration_s == 10.0 and isinstance(s.run.duration_s, float)


@pytest.mark.parametrize("word", ["none", "auto", "None", "AUTO"])
def test_none_words_for_optional_fields(word):
    assert scenario_from_dict({"control": {"R_R": word}}).control.R_R is None


def test_optional_field_accepts_a_number():
    assert scenario_from_dict({"robot": {"I": 2}}).robot.I == 2.0


@pytest.mark.parametrize(
    ("d", "needle"),
    [
        ({"runn": {}}, "unknown table 'runn'"),
        ({"control": {"kpp": 1.0}}, "unknown key 'control.kpp' (did you mean 'kp'?"),
        ({"run": 3}, "[run] must be a table"),
        ({"run": {"dt_s": "abc"}}, "run.dt_s must be a float, got str 'abc'"),
        ({"run": {"dt_s": True}}, "run.dt_s must be a float, got bool True"),
        ({"run": {"robots": 3.5}}, "run.robots must be an integer, got float 3.5"),
        ({"run": {"robots": True}}, "run.robots must be an integer, got bool True"),
        ({"run": {"mode": 1}}, "run.mode must be a string, got int 1"),
        ({"robot": {"steering_stop": 1}}, "robot.steering_stop must be true or false, got int 1"),
        ({"run": {"dt_s": math.inf}}, "run.dt_s must be finite, got inf"),
        ({"run": {"duration_s": math.nan}}, "run.duration_s must be finite, got nan"),
        ({"control": {"R_R": "big"}}, "control.R_R must be float or \"none\", got str 'big'"),
        ({"control": {"R_R": math.inf}}, "control.R_R must be finite, got inf"),
        ({"control": {"R_R": 3.3}}, "control.R_R = 3.3 has no effect with control.spacing = \"by_count\""),
        ({"run": {"dt_s": -0.1}}, "run.dt_s must be > 0, got -0.1"),
        ({"run": {"duration_s": 0}}, "run.duration_s must be > 0, got 0.0"),
        ({"run": {"robots": 0}}, "run.robots must be >= 1, got 0"),
        ({"run": {"seed": -1}}, "run.seed must be >= 0, got -1"),
        ({"run": {"mode": "chase"}}, "run.mode must be one of follow, hunt, cover, got 'chase'"),
        ({"run": {"window_s": [5, 5]}}, "run.window_s must have start < end, got [5.0, 5.0]"),
        ({"run": {"window_s": [1.0]}}, "run.window_s must be a list of 2 elements"),
        ({"run": {"window_s": 60}}, "run.window_s must be a list, got int 60"),
        ({"control": {"spacing": "loose"}}, "control.spacing must be one of fixed, by_count"),
        ({"control": {"robot_spring": "x"}}, "control.robot_spring must be one of"),
        ({"control": {"desired_velocity": "x"}}, "control.desired_velocity must be one of"),
        ({"control": {"steering_law": "x"}}, "control.steering_law must be one of smooth, paper"),
        ({"robot": {"m": 0}}, "robot.m must be > 0, got 0.0"),
        ({"robot": {"I": -1}}, "robot.I must be > 0, got -1.0"),
        ({"robot": {"rho": 0}}, "robot.rho must be > 0"),
        ({"robot": {"tau1_max": -1}}, "robot.tau1_max must be > 0"),
        ({"target": {"m_t": 0}}, "target.m_t must be > 0"),
        ({"target": {"sigma_t": -0.1}}, "target.sigma_t must be >= 0, got -0.1"),
        ({"sensors": {"sigma_R": -1}}, "sensors.sigma_R must be >= 0, got -1.0"),
        ({"initial": {"robots": [[0, 0, 0, 0]]}}, "initial.robots[0] must be a list of 5"),
        ({"initial": {"robots": [[0, 0, "a", 0, 0]]}}, "initial.robots[0][2] must be a float"),
        (
            {"run": {"robots": 1}, "initial": {"robots": [[0, 0, 0, 0, 0]] * 2}},
            "initial.robots lists 2 robots but run.robots = 1",
        ),
        ({"schedule": {"events": [[1.0, "jump", 0]]}}, "schedule.events[0] event must be one of"),
        ({"initial": {"robots": [[0.0, 0.0, 0.0, 0.0, 0.0]]}}, "initial.robots[0] is at the target's position"),
        ({"schedule": {"events": [[-1.0, "join", 0]]}}, "schedule.events[0] t_s must be >= 0"),
        (
            {"schedule": {"events": [[1.0, "join", 0.5]]}},
            "schedule.events[0][2] must be an integer",
        ),
        ({"name": 3}, "scenario name must be a non-empty string"),
    ],
)
def test_bad_values_name_key_and_value(d, needle):
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(d)
    message = str(info.value)
    assert needle in message
    assert "\n" not in message


def test_every_range_rule_names_a_field_of_params():
    fields = {f"{t}.{f.name}" for t, cls in TABLES.items() for f in dataclasses.fields(cls)}
    rules = [*POSITIVE, *NON_NEGATIVE, *AT_LEAST_ONE, *CHOICES]
    assert [key for key in rules if key not in fields] == []


@pytest.mark.parametrize(
    "key", ["sensors.sigma_psi_cam", "target.sigma_t", "estimator.target_sigma_t",
            "estimator.initial_velocity_sigma"]
)  # fmt: skip
def test_every_sigma_must_be_non_negative(key):
    table, name = key.split(".")
    with pytest.raises(ScenarioError, match=f"{key} must be >= 0, got -0.5"):
        scenario_from_dict({table: {name: -0.5}})


# ----------------------------------------------------------------------------- overrides


@pytest.mark.parametrize(
    ("item", "table", "key", "value"),
    [
        ("run.dt_s=0.1", "run", "dt_s", 0.1),
        ("run.robots=6", "run", "robots", 6),
        ("robot.steering_stop=false", "robot", "steering_stop", False),
        ('run.mode="cover"', "run", "mode", "cover"),
        ("run.mode=cover", "run", "mode", "cover"),  # not TOML -> bare string
        ("run.window_s=[50, 100.5]", "run", "window_s", [50, 100.5]),
        ("initial.robots=[[1, 2, 3, 4, 5]]", "initial", "robots", [[1, 2, 3, 4, 5]]),
        (" control.R_R = none ", "control", "R_R", "none"),
        ("run.mode=a=b", "run", "mode", "a=b"),
    ],
)
def test_override_parsing(item, table, key, value):
    out = apply_overrides({}, [item])
    assert out[table][key] == value
    assert type(out[table][key]) is type(value)


def test_overrides_apply_in_order_and_copy():
    d = {"run": {"robots": 2, "window_s": [1.0, 2.0]}}
    out = apply_overrides(d, ["run.robots=3", "run.robots=5", "control.kp=2"])
    assert out == {"run": {"robots": 5, "window_s": [1.0, 2.0]}, "control": {"kp": 2}}
    assert d == {"run": {"robots": 2, "window_s": [1.0, 2.0]}}
    out["run"]["window_s"].append(3.0)
    assert d["run"]["window_s"] == [1.0, 2.0]


@pytest.mark.parametrize("item", ["nodot", "run.dt_s", "=1", "run.=1", ".dt_s=1", "a.b.c=1"])
def test_malformed_override_names_the_item(item):
    with pytest.raises(ScenarioError, match="malformed --set") as info:
        apply_overrides({}, [item])
    assert repr(item) in str(info.value)


def test_load_scenario_flags_win_over_sets():
    s = load_scenario("hunt", sets=["run.robots=2", "run.seed=9"], robots=6, duration=30.0, seed=4)
    assert (s.run.robots, s.run.duration_s, s.run.seed) == (6, 30.0, 4)
    assert load_scenario("hunt", sets=["run.seed=9"]).run.seed == 9


def test_load_scenario_flags_are_validated():
    with pytest.raises(ScenarioError, match=r"run\.robots must be >= 1, got 0"):
        load_scenario("hunt", robots=0)
    with pytest.raises(ScenarioError, match=r"run\.duration_s must be > 0, got 0\.0"):
        load_scenario("hunt", duration=0.0)


CAR_L, CAR_W = 2.0, 1.0  # the default footprint (2 d x robot.width_m)


def test_listed_poses_whose_bodies_overlap_at_t0_are_a_scenario_error():
    """[initial].robots that start inside each other or inside the target's disc: the stop
    response has no pose of first touch for them. One line names the pair and the depth."""
    side = ["initial.robots=[[-15, 0, 0, 0, 0], [-15, 0.8, 0, 0, 0]]"]  # side by side, 0.2 m deep
    with pytest.raises(ScenarioError, match=r"initial\.robots\[1\] at \(-15, 0\.8\) overlaps "
                       r"initial\.robots\[0\] by 0\.2 m at t = 0.*contact\.response = \"none\""):
        load_scenario("follow", sets=side, robots=2)
    # a car over the target's centre (0.5 m from the car's sides, disc radius 0.5): 1 m deep
    with pytest.raises(ScenarioError, match=r"initial\.robots\[0\] at \(-0\.2, 0\) overlaps the target by 1 m"):
        load_scenario("follow", sets=["initial.robots=[[-0.2, 0, 0, 0, 0]]"])
    # turned by 90 degrees: 1.2 m deep along the long axes, 1 m across (the depth is the least)
    with pytest.raises(ScenarioError, match=r"overlaps initial\.robots\[0\] by 1 m"):
        load_scenario("follow", sets=["initial.robots=[[-15, 0, 90, 0, 0], [-15, 0.8, 90, 0, 0]]"], robots=2)
    # touching is not overlapping; the paper's point robots (no response) may overlap
    touching = [f"initial.robots=[[-15, 0, 0, 0, 0], [-15, {CAR_W}, 0, 0, 0], [{-15 + CAR_L}, 0, 0, 0, 0]]"]
    assert len(load_scenario("follow", sets=touching, robots=3).initial.robots) == 3
    assert load_scenario("follow", sets=[*side, "contact.response=none"], robots=2).contact.response == "none"


def test_follow_with_more_robots_keeps_its_one_pose():
    s = load_scenario("follow", robots=3)
    assert s.run.robots == 3 and len(s.initial.robots) == 1


# ---------------------------------------------------------------------------------- files


def test_file_name_is_the_stem(tmp_path):
    path = tmp_path / "my_run.toml"
    path.write_text(builtin_text("hunt").replace("seed = 1 ", "seed = 7 "))
    s = load_scenario(str(path))
    assert s.name == "my_run" and s.run.seed == 7


def test_partial_file_takes_defaults(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text('[run]\nmode = "cover"\n')
    assert load_scenario(str(path)) == Scenario(name="short", run=RunParams(mode="cover"))


def test_missing_file(tmp_path):
    path = tmp_path / "absent.toml"
    with pytest.raises(ScenarioError, match="scenario file not found: .*absent.toml"):
        load_toml_file(path)
    with pytest.raises(ScenarioError, match="scenario file not found"):
        load_scenario(str(path))


def test_unknown_bare_name():
    with pytest.raises(ScenarioError, match="unknown scenario 'hnt'"):
        load_scenario("hnt")


def test_toml_syntax_error_names_file_and_position(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[run]\ndt_s = = 1\n")
    with pytest.raises(ScenarioError) as info:
        load_toml_file(path)
    message = str(info.value)
    assert str(path) in message and "TOML syntax error" in message and "line 2" in message
