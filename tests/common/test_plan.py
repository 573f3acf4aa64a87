"""Mission files: QGroundControl .plan and QGC WPL 110 to mission items, errors naming the item and field."""

import json
import math

import pytest

from services.common import plan

QGC = {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
       "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2, "cruiseSpeed": 15, "hoverSpeed": 5,
                   "plannedHomePosition": [47.3977, 8.5456, 488.0],
                   "items": [{"type": "SimpleItem", "command": 22, "frame": 3, "autoContinue": True,
                              "doJumpId": 1, "params": [0, 0, 0, None, 47.3977, 8.5456, 10]},
                             {"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True,
                              "doJumpId": 2, "params": [2.5, 0, 0, None, 47.3979, 8.5458, 12]},
                             {"type": "SimpleItem", "command": 20, "frame": 2, "autoContinue": True,
                              "doJumpId": 3, "params": [0, 0, 0, 0, 0, 0, 0]}]},
       "geoFence": {"circles": [], "polygons": [], "version": 2}, "rallyPoints": {"points": [], "version": 2}}


def test_given_a_qgc_plan_then_its_simple_items_with_null_as_nan():
    items = plan.from_qgc_plan(QGC)
    assert [(i.command, i.frame) for i in items] == [(22, 3), (16, 3), (20, 2)]
    wp = items[1]
    assert (wp.seq, wp.param1, wp.x, wp.y, wp.z) == (1, 2.5, 473_979_000, 85_458_000, 12.0)
    assert math.isnan(wp.param4) and items[2].param4 == 0.0


@pytest.mark.parametrize("change, words", [
    (lambda d: d.update(fileType="Mission"), "fileType"),
    (lambda d: d["mission"].pop("items"), "mission.items"),
    (lambda d: d["mission"]["items"][1].update(type="ComplexItem"), "mission.items.1.type"),
    (lambda d: d["mission"]["items"][0]["params"].pop(), "mission.items.0.params"),
    (lambda d: d["mission"]["items"][1]["params"].__setitem__(4, "north"), "mission.items.1.params.4"),
    (lambda d: d["mission"]["items"][2].update(command="RTL"), "mission.items.2.command"),
])
def test_given_a_bad_qgc_plan_then_the_error_names_the_item_and_field(change, words):
    doc = json.loads(json.dumps(QGC))
    change(doc)
    with pytest.raises(plan.PlanError, match=words.replace(".", r"\.")):
        plan.from_qgc_plan(doc)


def test_given_wpl_text_then_read_and_written_back_the_same(tmp_path):
    text = ("QGC WPL 110\n"
            "0\t1\t3\t22\t0\t0\t0\t0\t47.3977858\t8.5455801\t6\t1\n"
            "1\t0\t3\t16\t1\t0\t0\tnan\t47.3978127\t8.5455801\t6\t1\n"
            "2\t0\t3\t21\t0\t0\t0\t0\t47.3978127\t8.5455801\t0\t1\n")
    items = plan.from_wpl(text)
    assert [i.command for i in items] == [22, 16, 21] and items[0].current == 1 and math.isnan(items[1].param4)
    again = plan.from_wpl(plan.to_wpl(items))
    key = lambda i: (i.seq, i.frame, i.command, i.param1, i.x, i.y, i.z, i.current)  # noqa: E731
    assert [key(i) for i in again] == [key(i) for i in items]
    f = tmp_path / "m.txt"
    f.write_text(text)
    assert [key(i) for i in plan.load(f)] == [key(i) for i in items]
    g = tmp_path / "m.plan"
    g.write_text(json.dumps(QGC))
    assert len(plan.load(g)) == 3


@pytest.mark.parametrize("text, words", [
    ("QGC WPL 100\n", "line 1"),
    ("QGC WPL 110\n0\t1\t3\t22\t0\t0\t0\t0\t47\t8\t6\n", "line 2: 12 fields"),
    ("QGC WPL 110\n1\t1\t3\t22\t0\t0\t0\t0\t47\t8\t6\t1\n", "sequence number 1, expected 0"),
    ("QGC WPL 110\n0\t1\t3\tTAKEOFF\t0\t0\t0\t0\t47\t8\t6\t1\n", "line 2"),
    # values MAVLink cannot carry (MISSION_ITEM_INT's uint8/uint16 and float32 fields)
    ("QGC WPL 110\n0\t0\t3\t70000\t0\t0\t0\t0\t47.1\t8.5\t10\t1\n", "line 2: command 70000"),
    ("QGC WPL 110\n0\t300\t3\t16\t0\t0\t0\t0\t47.1\t8.5\t10\t1\n", "line 2: current 300"),
    ("QGC WPL 110\n0\t0\t3\t16\t0\t0\t0\t0\t47.1\t8.5\t10\t-1\n", "line 2: autocontinue -1"),
    ("QGC WPL 110\n0\t0\t3\t16\t1e39\t0\t0\t0\t47.1\t8.5\t10\t1\n", "line 2: param1"),
])
def test_given_bad_wpl_then_the_error_names_the_line(text, words):
    with pytest.raises(plan.PlanError, match=words):
        plan.from_wpl(text)


@pytest.mark.parametrize("lat", [float("inf"), 500.0, -91.0])
def test_given_a_latitude_out_of_range_then_a_plan_error_not_a_crash(lat):
    doc = json.loads(json.dumps(QGC))
    doc["mission"]["items"][1]["params"][4] = lat
    with pytest.raises(plan.PlanError, match=r"mission\.items\.1\.params\.4 \(latitude\)"):
        plan.from_qgc_plan(doc)
    with pytest.raises(plan.PlanError, match="line 2: latitude"):
        plan.from_wpl(f"QGC WPL 110\n0\t0\t3\t16\t0\t0\t0\t0\t{lat}\t8.5\t6\t1\n")


FENCED = {**json.loads(json.dumps(QGC)),
          "geoFence": {"version": 2,
                       "polygons": [{"inclusion": True, "version": 1,
                                     "polygon": [[47.3970, 8.5450], [47.3970, 8.5470], [47.3990, 8.5470],
                                                 [47.3990, 8.5450]]},
                                    {"inclusion": False, "version": 1,
                                     "polygon": [[47.3980, 8.5455], [47.3980, 8.5460], [47.3985, 8.5458]]}],
                       "circles": [{"inclusion": False, "version": 1,
                                    "circle": {"center": [47.3975, 8.5462], "radius": 12.5}}],
                       "breachReturn": [47.3977, 8.5457, 25.0]},
          "rallyPoints": {"version": 2, "points": [[47.3972, 8.5452, 0.0], [47.3988, 8.5468, 15.0]]}}


def test_given_a_qgc_plan_with_a_geofence_and_rally_points_then_the_items_qgc_uploads(tmp_path):
    f = tmp_path / "fenced.plan"
    f.write_text(json.dumps(FENCED))
    doc = plan.load_plan(f)
    assert len(doc.mission) == 3
    incl, excl = 5001, 5002
    assert [(i.seq, i.command, i.param1) for i in doc.fence] == \
        [(k, incl, 4.0) for k in range(4)] + [(4 + k, excl, 3.0) for k in range(3)] + [(7, 5004, 12.5), (8, 5000, 0.0)]
    assert all(i.frame == 0 for i in doc.fence[:8]) and all(i.autocontinue == 0 for i in doc.fence)
    assert (doc.fence[8].frame, doc.fence[8].x, doc.fence[8].z) == (3, 473_977_000, 25.0)  # the breach return point
    assert (doc.fence[2].x, doc.fence[2].y) == (473_990_000, 85_470_000)
    assert (doc.fence[7].x, doc.fence[7].y) == (473_975_000, 85_462_000)
    assert [(i.seq, i.command, i.frame, i.x, i.y, i.z) for i in doc.rally] == [
        (0, 5100, 3, 473_972_000, 85_452_000, 0.0), (1, 5100, 3, 473_988_000, 85_468_000, 15.0)]
    # an empty section (as QGC writes it, breachReturn unset) is an empty list: it clears the vehicle's;
    # a missing section, or a WPL file, leaves the vehicle's list as it is
    unset = {**json.loads(json.dumps(QGC))}
    unset["geoFence"]["breachReturn"] = [None, None, None]
    empty = plan.load_plan(_write(tmp_path / "empty.plan", unset))
    assert empty.fence == [] and empty.rally == []
    bare = {k: v for k, v in QGC.items() if k not in ("geoFence", "rallyPoints")}
    none = plan.load_plan(_write(tmp_path / "bare.plan", bare))
    assert none.fence is None and none.rally is None and len(none.mission) == 3
    wpl = tmp_path / "m.txt"
    wpl.write_text(plan.to_wpl(doc.mission))
    w = plan.load_plan(wpl)
    assert len(w.mission) == 3 and w.fence is None and w.rally is None


def _write(path, doc):
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("change, words", [
    (lambda d: d["geoFence"]["polygons"][1]["polygon"].pop(), "geoFence.polygons.1.polygon: 2 vertices"),
    (lambda d: d["geoFence"]["polygons"][0]["polygon"][2].__setitem__(0, 95.0), "geoFence.polygons.0.polygon.2.0"),
    (lambda d: d["geoFence"]["polygons"][0].update(inclusion="yes"), "geoFence.polygons.0.inclusion"),
    (lambda d: d["geoFence"]["circles"][0]["circle"].pop("radius"), "geoFence.circles.0.circle.radius"),
    (lambda d: d["geoFence"]["circles"][0].pop("circle"), "geoFence.circles.0.circle"),
    (lambda d: d["rallyPoints"]["points"][1].__setitem__(2, "high"), "rallyPoints.points.1.2"),
    (lambda d: d["rallyPoints"].update(points={}), "rallyPoints.points"),
    (lambda d: d["geoFence"]["polygons"][0].pop("inclusion"), "geoFence.polygons.0.inclusion"),
    (lambda d: d["geoFence"]["polygons"][0]["polygon"][1].__setitem__(0, None), "geoFence.polygons.0.polygon.1.0"),
    (lambda d: d["geoFence"]["circles"][0]["circle"]["center"].__setitem__(1, None), "geoFence.circles.0.circle.center.1"),
    (lambda d: d["rallyPoints"]["points"][0].__setitem__(2, None), "rallyPoints.points.0.2"),
    (lambda d: d["geoFence"].update(version=1), "geoFence.version"),
    (lambda d: d.update(geoFence=[]), "geoFence: not an object"),
    (lambda d: d.update(rallyPoints=[]), "rallyPoints: not an object"),
    (lambda d: d["geoFence"].update(breachReturn="home"), "geoFence.breachReturn"),
])
def test_given_a_bad_geofence_or_rally_section_then_the_error_names_it(tmp_path, change, words):
    doc = json.loads(json.dumps(FENCED))
    change(doc)
    with pytest.raises(plan.PlanError, match=words.replace(".", r"\.")):
        plan.load_plan(_write(tmp_path / "bad.plan", doc))


@pytest.mark.parametrize("change, words", [
    (lambda d: d.update(mission=[1]), "mission: not an object"),
    (lambda d: d.update(mission="items"), "mission: not an object"),
    (lambda d: d["mission"]["items"][0]["params"].__setitem__(6, 10 ** 400), "mission.items.0.params.6"),
])
def test_given_a_plan_of_the_wrong_shape_then_a_plan_error_naming_the_field(change, words):
    doc = json.loads(json.dumps(QGC))
    change(doc)
    with pytest.raises(plan.PlanError, match=words.replace(".", r"\.")):
        plan.from_qgc_plan(doc)


def _nodes(v, path=()):
    yield path
    children = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
    for k, x in children:
        yield from _nodes(x, path + (k,))


def test_given_any_part_of_a_plan_replaced_by_another_json_type_then_only_plan_errors():
    """Every place of a .plan document where a value of the wrong type (a list for an object, a number for a
    list, a huge integer, ...) would raise AttributeError, TypeError, KeyError or OverflowError."""
    found = []
    for path in _nodes(FENCED):
        for value in ([1], "x", 1, None, {}, [], {"a": 1}, [[1]], True, 10 ** 400, [None]):
            doc = json.loads(json.dumps(FENCED))
            if path:
                node = doc
                for k in path[:-1]:
                    node = node[k]
                node[path[-1]] = value
            else:
                doc = value
            for read in (plan.from_qgc_plan, plan.fence_from_qgc_plan, plan.rally_from_qgc_plan):
                try:
                    read(doc)
                except plan.PlanError:
                    pass
                except Exception as exc:  # noqa: BLE001 - what the test is looking for
                    found.append((read.__name__, path, value if value != 10 ** 400 else "10**400", repr(exc)))
    assert found == []


def test_given_a_json_integer_beyond_the_parser_limit_then_a_plan_error(tmp_path):
    f = tmp_path / "huge.plan"
    f.write_text('{"fileType": "Plan", "mission": {"items": [' + "1" * 5000 + "]}}")
    with pytest.raises(plan.PlanError, match="not JSON"):
        plan.load_plan(f)
