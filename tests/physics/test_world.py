"""World generator: counts, sizes, clearances, determinism, randomization ranges, SDF validity, PyBullet load."""

import math
import xml.etree.ElementTree as ET

import pybullet as pb
import pytest

from services.physics import world as w
from services.physics.core import _quiet_stdout


def _gap(a: w.Building, b: w.Building) -> float:
    dx = abs(a.center_enu_m[0] - b.center_enu_m[0]) - (a.size_m[0] + b.size_m[0]) / 2
    dy = abs(a.center_enu_m[1] - b.center_enu_m[1]) - (a.size_m[1] + b.size_m[1]) / 2
    return max(dx, dy)


def test_default_world_matches_the_paper():
    d = w.generate()
    assert len(d.buildings) == 20 and len(d.trees) == 10 and len(d.roads) == 2 and len(d.pedestrians) == 3
    assert all(b.size_m == (15.0, 15.0, 40.0) for b in d.buildings)
    assert all(b.center_enu_m[2] == 20.0 for b in d.buildings)
    xs = sorted({b.center_enu_m[0] for b in d.buildings})
    ys = sorted({b.center_enu_m[1] for b in d.buildings})
    assert len(xs) == 5 and len(ys) == 4
    assert all(t.radius_m == 1.0 and t.height_m == 8.0 for t in d.trees)
    assert len({t.center_enu_m[0] for t in d.trees}) == 5  # five columns
    r0, r1 = d.roads
    assert (r0.length_m, r0.width_m) == (100.0, 3.0) == (r1.length_m, r1.width_m)
    assert abs(abs(r1.yaw_rad - r0.yaw_rad) - math.pi / 2) < 1e-3
    assert math.hypot(*r0.center_enu_m[:2]) < 35.0  # crossing near the centre
    assert d.wind_enu_mps == (2.5, 0.0, 0.0)
    assert (d.ambient, d.background, d.shadows, d.humidity) == (0.8, 0.7, True, 0.5)
    assert d.geofence_xy_m == 100.0 and d.ceiling_m > 50


@pytest.mark.parametrize("seed", [0, 1, 7])
@pytest.mark.parametrize("randomize", [False, True])
def test_clearances_and_nothing_overlaps(seed, randomize):
    d = w.generate(w.WorldParams(seed=seed, randomize=randomize))
    for i, a in enumerate(d.buildings):
        for b in d.buildings[i + 1:]:
            assert _gap(a, b) >= 20.0 - 1e-9
        assert abs(a.center_enu_m[0]) + a.size_m[0] / 2 <= d.geofence_xy_m
    for t in d.trees:
        assert all(w._box_distance(t.center_enu_m[0], t.center_enu_m[1], b.center_enu_m, b.size_m) > t.radius_m
                   for b in d.buildings)
    for p in d.pedestrians:
        assert all(w._box_distance(p.center_enu_m[0], p.center_enu_m[1], b.center_enu_m, b.size_m) > 1.0
                   for b in d.buildings)
        assert not any(w._on_road(p.center_enu_m[0], p.center_enu_m[1], r, margin=0.0) for r in d.roads)


def test_streets_are_flyable_along_both_axes():
    """Above the trees (8 m) and below the roofs, every street centre line is 10 m from any building."""
    d = w.generate()
    for y in d.street_y_m:
        assert all(all(w._box_distance(x10 / 10, y, b.center_enu_m, b.size_m) >= 10.0 for b in d.buildings)
                   for x10 in range(-900, 901, 5))
    for x in d.street_x_m:
        assert all(all(w._box_distance(x, y10 / 10, b.center_enu_m, b.size_m) >= 10.0 for b in d.buildings)
                   for y10 in range(-900, 901, 5))
    assert max(t.height_m for t in d.trees) < 10.0 < min(b.size_m[2] for b in d.buildings)


def test_deterministic_per_seed():
    a = w.generate(w.WorldParams(seed=5, randomize=True))
    b = w.generate(w.WorldParams(seed=5, randomize=True))
    c = w.generate(w.WorldParams(seed=6, randomize=True))
    assert w.to_sdf(a) == w.to_sdf(b)
    assert a.to_dict() != c.to_dict()


def test_randomization_ranges_honoured():
    heights, counts, winds = [], [], []
    for seed in range(40):
        p = w.WorldParams(seed=seed, randomize=True)
        d = w.generate(p)
        heights += [b.size_m[2] for b in d.buildings]
        counts.append(len(d.trees))
        winds.append(d.wind_enu_mps[0])
        base = w.generate(w.WorldParams(seed=seed, tree_count=len(d.trees)))
        for t, t0 in zip(d.trees, base.trees):
            assert abs(t.center_enu_m[0] - t0.center_enu_m[0]) <= 5.0 + 1e-6
            assert abs(t.center_enu_m[1] - t0.center_enu_m[1]) <= 5.0 + 1e-6
    assert 30.0 <= min(heights) and max(heights) <= 50.0 and max(heights) - min(heights) > 15
    assert 5 <= min(counts) and max(counts) <= 15 and len(set(counts)) > 3
    assert 1.0 <= min(winds) and max(winds) <= 4.0
    d = w.generate(w.WorldParams(seed=1, randomize=True, rand_building_height_m=2.0, rand_tree_count=(7, 7),
                                 rand_wind_mps=(3.0, 3.0)))
    assert all(38.0 <= b.size_m[2] <= 42.0 for b in d.buildings) and len(d.trees) == 7 and d.wind_enu_mps[0] == 3.0


def test_grid_spacing_and_validation():
    d = w.generate(w.WorldParams(rows=3, cols=3, spacing_m=50.0))
    assert len(d.buildings) == 9 and min(b.center_enu_m[0] for b in d.buildings) == -50.0
    with pytest.raises(w.WorldError, match="spacing_m"):
        w.generate(w.WorldParams(spacing_m=30.0))  # 15 m clearance < 20
    with pytest.raises(w.WorldError, match="geofence"):
        w.generate(w.WorldParams(cols=8, spacing_m=40.0))
    with pytest.raises(w.WorldError, match="unknown"):
        w.WorldParams.from_dict({"rowz": 3})


def test_sdf_structure_and_roundtrip(tmp_path):
    d = w.generate(w.WorldParams(seed=3, randomize=True))
    path = w.write(d, tmp_path / "city.sdf")
    root = ET.parse(path).getroot()
    assert root.tag == "sdf" and root.get("version") == "1.6"
    wd = root.find("world")
    models = wd.findall("model")
    assert len(models) == 1 + 20 + len(d.trees) + 2 + 3
    assert all(m.findtext("static") == "1" for m in models)
    assert wd.find("wind/linear_velocity").text.split()[0] == f"{d.wind_enu_mps[0]:.6g}"
    assert wd.findtext("scene/shadows") == "1"
    assert wd.findtext("scene/ambient").split()[0] == "0.8"
    assert wd.findtext("scene/background").split()[0] == "0.7"
    for m in models:  # every link has a visual; every geometry is a box or cylinder with sizes
        geo = m.find("link/visual/geometry")
        assert geo.find("box/size") is not None or geo.find("cylinder/radius") is not None
    assert w.load(path).to_dict() == d.to_dict()
    assert w.load(w.write(d, tmp_path / "city.json")).to_dict() == d.to_dict()
    with pytest.raises(w.WorldError):
        w.load(tmp_path / "missing.sdf")
    (tmp_path / "plain.sdf").write_text("<sdf/>")
    with pytest.raises(w.WorldError, match="no skylane-world"):
        w.load(tmp_path / "plain.sdf")


def test_sdf_loads_in_pybullet_with_every_model_fixed(tmp_path):
    d = w.generate(w.WorldParams(seed=2, randomize=True))
    path = w.write(d, tmp_path / "city.sdf")
    cid = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        with _quiet_stdout():
            bodies = pb.loadSDF(str(path), physicsClientId=cid)
        names = {pb.getBodyInfo(b, physicsClientId=cid)[1].decode(): b for b in bodies}
        assert set(names) == set(d.model_names())
        before = {b: pb.getBasePositionAndOrientation(b, physicsClientId=cid) for b in bodies}
        for _ in range(250):
            pb.stepSimulation(physicsClientId=cid)
        for b in bodies:
            assert pb.getDynamicsInfo(b, -1, physicsClientId=cid)[0] == 0.0  # mass 0: fixed
            assert pb.getBasePositionAndOrientation(b, physicsClientId=cid) == before[b]
        b3 = d.buildings[3]
        pos = pb.getBasePositionAndOrientation(names["building_3"], physicsClientId=cid)[0]
        assert pos == pytest.approx(b3.center_enu_m)
        # a ray hits building_3 where the description says its wall is
        x, y, _ = b3.center_enu_m
        hit = pb.rayTest((x - 30, y, 5), (x, y, 5), physicsClientId=cid)[0]
        assert hit[0] == names["building_3"] and hit[3][0] == pytest.approx(x - 7.5, abs=0.05)
    finally:
        pb.disconnect(physicsClientId=cid)


@pytest.mark.parametrize("n", [1, 3, 10])
def test_start_positions_are_clear(n):
    d = w.generate()
    starts = w.start_positions(d, n)
    assert len(starts) == n
    for i, s in enumerate(starts):
        assert s[2] == 0.0 and d.inside_geofence(s)
        assert d.obstacle_distance_xy(s[0], s[1]) >= 4.0
        assert not any(w._on_road(s[0], s[1], r, 1.0) for r in d.roads)
        for t in starts[i + 1:]:
            assert math.hypot(s[0] - t[0], s[1] - t[1]) >= 6.0
    assert w.start_positions(d, n) == starts


def test_world_cli(tmp_path, capsys):
    from services.physics import world_cli
    out = tmp_path / "w.sdf"
    assert world_cli.main(["generate", "--out", str(out), "--seed", "4", "--randomize"]) == 0
    assert world_cli.main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "buildings   20" in text and "starts" in text
    assert world_cli.main(["generate", "--out", str(out), "--spacing", "25"]) == 2


def test_committed_default_world_is_current():
    from pathlib import Path
    path = Path(__file__).resolve().parents[2] / "deploy" / "worlds" / "default.sdf"
    assert path.read_text() == w.to_sdf(w.generate()), \
        "regenerate: skylane world generate --out deploy/worlds/default.sdf"


@pytest.mark.parametrize("field, value", [
    ("rand_wind_mps", (1.0, math.inf)),  # an infinite wind: NaN states, then HIL_GPS packing raised
    ("rand_wind_mps", (1.0, 1e300)),
    ("rand_wind_mps", 3.0),
    ("rand_building_height_m", math.nan),
    ("rand_tree_position_m", math.nan),
    ("rand_tree_position_m", math.inf),
    ("rand_tree_position_m", -1.0),
    ("rand_tree_count", (5, 15, 20)),
    ("rand_tree_count", (5.0, 15.0)),
    ("building_height_m", math.inf),
    ("building_size_m", math.nan),
    ("min_clearance_m", math.nan),
    ("tree_radius_m", math.nan),
    ("tree_height_m", math.inf),
    ("road_length_m", math.nan),
    ("road_width_m", math.inf),
    ("wind_mps", math.inf),
    ("wind_mps", math.nan),
    ("ceiling_m", math.nan),
    ("geofence_xy_m", math.inf),
    ("spacing_m", math.nan),
    ("rows", True),
    ("tree_count", 3.5),
    ("pedestrian_count", 3.5),
    ("seed", "1"),
    ("randomize", "yes"),
])
def test_every_generator_parameter_must_be_finite_and_in_range(field, value):
    with pytest.raises(w.WorldError, match=f"^world\\.{field}: "):
        w.generate(w.WorldParams(**{"randomize": True, field: value}))


@pytest.mark.parametrize("change, field", [
    (lambda d: d.update(wind_enu_mps=[math.inf, 0.0, 0.0]), "world.wind_enu_mps.0"),
    (lambda d: d["buildings"][3]["size_m"].__setitem__(2, math.nan), "world.buildings.3.size_m.2"),
    (lambda d: d.update(origin_lat_deg=math.nan), "world.origin_lat_deg"),
    (lambda d: d.update(origin_lat_deg=91.0), "world.origin_lat_deg"),
    (lambda d: d.update(origin_lon_deg="east"), "world.origin_lon_deg"),
    (lambda d: d.update(origin_alt_m=50_000.0), "world.origin_alt_m"),
    # a legal origin, but not the one every service places the world by (the autopilots' geofence box, the
    # policy's start check): refused, not flown 600 km away
    (lambda d: d.update(origin_lat_deg=52.0), "world.origin_lat_deg"),
    (lambda d: d.update(origin_alt_m=35.0), "world.origin_alt_m"),
])
def test_a_world_file_with_a_non_finite_or_out_of_range_number_names_it(tmp_path, change, field):
    import json

    d = json.loads(w.generate().to_json())
    change(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))  # Python's json writes (and reads) NaN and Infinity
    with pytest.raises(w.WorldError, match=f"^{field.replace('.', r'[.]')}: "):
        w.load(path)
