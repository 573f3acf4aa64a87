"""Scenario files: the built-ins load, and invalid scenarios fail naming the field at fault."""

from __future__ import annotations

import itertools
import json
import math

import pytest

from services.common.scenario import (MAX_SEED, MAX_WAYPOINTS, Scenario, ScenarioError, builtin_names,
                                      load_scenario, parse_scenario)

MINIMAL = {"name": "t", "drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 0, 10]]}]}

# Default world: streets (building-free) along x = +-17.5, +-52.5 and y = 0, +-35; buildings
# 15 m wide at x in {-70, -35, 0, 35, 70}, y in {-52.5, -17.5, 17.5, 52.5}, 40 m tall.
BUILDING_XS = (-70.0, -35.0, 0.0, 35.0, 70.0)
BUILDING_YS = (-52.5, -17.5, 17.5, 52.5)
HALF_WIDTH_M = 7.5


def _inside_building(x: float, y: float, margin_m: float = 2.0) -> bool:
    return any(abs(x - bx) < HALF_WIDTH_M + margin_m and abs(y - by) < HALF_WIDTH_M + margin_m
               for bx in BUILDING_XS for by in BUILDING_YS)


def _legs(drone) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    pts = [drone.start_enu_m, *drone.waypoints_enu_m]
    return list(zip(pts, pts[1:]))


def _samples(drone, step_m: float = 0.5):
    for a, b in _legs(drone):
        n = max(1, int(math.dist(a, b) / step_m))
        for k in range(n + 1):
            t = k / n
            yield tuple(a[i] + t * (b[i] - a[i]) for i in range(3))


def _min_route_distance_xy(d1, d2) -> float:
    """Smallest horizontal distance between any two points of two routes (ignores timing)."""
    p1 = [(p[0], p[1]) for p in _samples(d1, 1.0) if p[2] > 1.0]
    p2 = [(p[0], p[1]) for p in _samples(d2, 1.0) if p[2] > 1.0]
    return min(math.dist(a, b) for a in p1 for b in p2)


def test_builtins_include_dense_and_sparse():
    assert {"dense", "sparse"} <= set(builtin_names())


@pytest.mark.parametrize("name", ["dense", "sparse"])
def test_builtin_has_three_drones_starting_on_the_ground_in_streets(name):
    sc = load_scenario(name)
    assert sc.name == name
    assert len(sc.drones) == 3
    for i, d in enumerate(sc.drones):
        assert d.start_enu_m[2] == 0.0, f"drone {i} does not start on the ground"
        for p in _samples(d):
            assert not _inside_building(p[0], p[1]), f"{name} drone {i} route passes through a building at {p}"
        for w in d.waypoints_enu_m:
            assert 10.0 <= w[2] <= 20.0, f"{name} drone {i} waypoint {w} not at 10-20 m"


def test_dense_routes_cross_and_sparse_routes_do_not():
    dense, sparse = load_scenario("dense"), load_scenario("sparse")
    dense_pairs = [_min_route_distance_xy(a, b) for a, b in itertools.combinations(dense.drones, 2)]
    sparse_pairs = [_min_route_distance_xy(a, b) for a, b in itertools.combinations(sparse.drones, 2)]
    assert sum(d < 1.0 for d in dense_pairs) >= 2, dense_pairs  # at least two crossings
    assert min(sparse_pairs) >= 30.0, sparse_pairs  # parallel streets 35 m apart


def test_builtin_round_trips_through_json():
    sc = load_scenario("dense")
    again = parse_scenario(json.loads(sc.to_json()))
    assert again == sc
    assert parse_scenario(sc.model_dump(mode="json")) == sc


def test_minimal_scenario_gets_defaults():
    sc = parse_scenario(MINIMAL)
    assert isinstance(sc, Scenario)
    assert sc.clock == "realtime" and sc.controller == "scripted" and sc.safety.estop_behaviour == "hover"


def _with(path: str, value):
    data = json.loads(json.dumps(MINIMAL))
    node = data
    parts = path.split(".")
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
    last = parts[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return data


@pytest.mark.parametrize("path,value,field", [
    ("drones.0.waypoints_enu_m", [], "drones.0.waypoints_enu_m"),
    ("drones.0.waypoints_enu_m", [[0, 0, -1]], "drones.0.waypoints_enu_m"),
    ("drones.0.waypoints_enu_m", [[0, 0]], "drones.0.waypoints_enu_m.0"),
    ("drones.0.start_enu_m", [500, 0, 0], "drones.0.start_enu_m"),
    ("drones.0.speed_mps", 0, "drones.0.speed_mps"),
    ("drones", [], "drones"),
    ("clock", "fast", "clock"),
    ("duration_s", -1, "duration_s"),
    ("controller", "policy", "policy_checkpoint"),
    ("safety.estop_behaviour", "crash", "safety.estop_behaviour"),
    ("name", "has space", "name"),
    ("typo_field", 1, "typo_field"),
    ("randomization", {"wind_mps": [4, 1]}, "randomization.wind_mps"),
    ("randomization", {"wind_mps": [math.nan, 1.0]}, "randomization.wind_mps"),
    ("randomization", {"wind_mps": [1.0, math.inf]}, "randomization.wind_mps"),
    ("randomization", {"building_height_m": math.nan}, "randomization.building_height_m"),
    ("randomization", {"tree_position_m": math.nan}, "randomization.tree_position_m"),
    ("randomization", {"tree_count": [0, 10**12]}, "randomization.tree_count"),
    ("drones.0.waypoints_enu_m", [[0, 0, 10]] * (MAX_WAYPOINTS + 1), "drones.0.waypoints_enu_m"),
    ("seed", 2**64, "seed"),
    ("seed", -1, "seed"),
    ("world", {"seed": 2**64}, "world.seed"),
])
def test_invalid_scenario_names_the_field(path, value, field):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_with(path, value))
    fields = [loc for loc, _ in err.value.errors]
    assert any(f == field or f.startswith(field + ".") for f in fields), (fields, str(err.value))
    assert field in str(err.value)


def test_the_limits_themselves_are_valid():
    sc = parse_scenario(_with("drones.0.waypoints_enu_m", [[0, 0, 10]] * MAX_WAYPOINTS))
    assert len(sc.drones[0].waypoints_enu_m) == MAX_WAYPOINTS
    assert parse_scenario(_with("seed", MAX_SEED)).seed == MAX_SEED == 2**64 - 1  # msgpack's largest integer


def test_unknown_builtin_lists_the_builtins():
    with pytest.raises(ScenarioError) as err:
        load_scenario("no-such-scenario")
    assert "dense" in str(err.value)


def test_scenario_file_by_path(tmp_path):
    p = tmp_path / "mine.json"
    p.write_text(json.dumps(MINIMAL))
    assert load_scenario(p).name == "t"
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed")
    with pytest.raises(ScenarioError) as err:
        load_scenario(bad)
    assert "cannot parse" in str(err.value)


def test_a_scenario_from_json_text_that_is_no_json_or_nested_too_deep_is_a_scenario_error():
    from services.common.scenario import ScenarioError, scenario_from_json
    with pytest.raises(ScenarioError, match="not JSON: JSONDecodeError"):
        scenario_from_json("{nope")
    with pytest.raises(ScenarioError, match="not JSON: RecursionError"):
        scenario_from_json('{"drones": ' + "[" * 100_000 + "]" * 100_000 + "}")
