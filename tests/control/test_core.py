"""The control plane's pure core, driven directly (no Zenoh, no clock)."""

from __future__ import annotations

import itertools
import math

import pytest

from services.common import keys
from services.common.messages import (Clock, CollisionEvent, EstopAck, EstopCommand, MissionProgress,
                                      VehicleState, WorldState)
from services.common.scenario import parse_scenario
from services.control import core

T0 = 1_800_000_000.0


def _scenario(drones: int = 3, duration_s: float = 60.0):
    return parse_scenario({
        "name": "t", "duration_s": duration_s,
        "drones": [{"start_enu_m": [i * 10.0, 0, 0], "waypoints_enu_m": [[i * 10.0, 50, 15]]} for i in range(drones)],
    })


def _clock(run, t, paused=False, rtf=1.0):
    return Clock(run_id=run, t_sim_s=t, step=int(t * 250), t_wall_s=T0 + t, rtf=rtf, mode="realtime", paused=paused)


def _mp(run, uav, phase, t=1.0, success=False):
    return MissionProgress(run_id=run, t_sim_s=t, uav_id=uav, phase=phase, waypoint_index=1, waypoint_count=1,
                           success=success)


def _vs(uav, pos, t=0.0):
    return VehicleState(uav_id=uav, t_sim_s=t, pos_enu_m=pos, vel_enu_mps=(0.0, 0.0, 0.0),
                        quat_wxyz=(1.0, 0.0, 0.0, 0.0), ang_vel_flu_radps=(0.0, 0.0, 0.0),
                        motor_cmd=(0.0, 0.0, 0.0, 0.0), airspeed_mps=math.nan, collided=False, alive=True)


def _running(book=None, **kw):
    book = book or core.RunBook()
    rec = book.begin(_scenario(**kw), T0)
    ann = book.started(rec.run_id, T0 + 0.1)
    return book, rec, ann


# -- lifecycle ----------------------------------------------------------------------------------
def test_given_a_started_run_then_it_is_announced_running_with_its_scenario():
    book, rec, ann = _running()
    assert rec.state == core.RUNNING and book.active_id == rec.run_id
    assert ann.run_id == rec.run_id and ann.state == "running"
    assert parse_scenario(__import__("json").loads(ann.scenario_json)) == rec.scenario
    keys.check_chunk(rec.run_id, "run")
    assert book.announce(T0 + 1).state == "running"


def test_only_one_active_run_and_a_new_one_after_stop():
    book, rec, _ = _running()
    with pytest.raises(core.RunBusy):
        book.begin(_scenario(), T0 + 1)
    assert book.request_stop(rec.run_id, core.END_REQUEST) is True
    assert book.request_stop(rec.run_id, core.END_REQUEST) is False  # ends once
    with pytest.raises(core.RunBusy):  # still stopping
        book.begin(_scenario(), T0 + 1)
    ann = book.finished(rec.run_id, T0 + 2)
    assert ann.state == "stopped" and rec.state == core.STOPPED and book.active_id is None
    assert book.announce(T0 + 3).state == "stopped"
    rec2 = book.begin(_scenario(), T0 + 2)  # same second: still a fresh id
    assert rec2.run_id != rec.run_id
    assert [r.run_id for r in book.all()] == [rec.run_id, rec2.run_id]


def test_start_failure_clears_the_active_run_and_keeps_the_error():
    book = core.RunBook()
    rec = book.begin(_scenario(), T0)
    book.start_failed(rec.run_id, "no pybullet", T0 + 1)
    assert rec.state == core.FAILED and rec.error == "no pybullet" and book.active_id is None
    assert book.announce(T0) is None
    with pytest.raises(core.BadState):
        book.started(rec.run_id, T0)
    book.begin(_scenario(), T0 + 2)


def test_a_stop_requested_while_starting_is_kept_for_when_the_run_has_started():
    book = core.RunBook()
    rec = book.begin(_scenario(), T0)
    assert book.request_stop(rec.run_id, core.END_REQUEST) is False  # nothing to stop in physics yet
    assert book.request_stop(rec.run_id, core.END_SHUTDOWN) is False
    assert rec.state == core.STARTING and rec.stop_requested == core.END_REQUEST  # the first reason
    assert rec.view()["stop_requested"] == core.END_REQUEST
    book.started(rec.run_id, T0 + 1)
    assert rec.stop_requested == core.END_REQUEST  # the adapter stops it now
    assert book.request_stop(rec.run_id, rec.stop_requested) is True and rec.end_reason == core.END_REQUEST


def test_an_estop_requested_while_starting_is_kept_for_when_the_run_has_started():
    book = core.RunBook()
    rec = book.begin(_scenario(drones=3), T0)
    first = core.PendingEstop("land", (1,), True, "operator", t_request_s=5.0)
    second = core.PendingEstop(None, (), False, "", t_request_s=6.0)
    assert book.keep_estop(rec.run_id, first) and book.keep_estop(rec.run_id, second)
    assert not book.keep_estop(rec.run_id, core.PendingEstop(None, (7,), True, "", 7.0))  # not one of its drones
    assert rec.view()["estops_pending"] == 2
    book.started(rec.run_id, T0 + 1)
    assert not book.keep_estop(rec.run_id, first)  # running: e-stopped directly, nothing kept
    assert book.take_estops(rec.run_id) == [first, second]  # in order, each once
    assert book.take_estops(rec.run_id) == [] and rec.view()["estops_pending"] == 0


def test_announce_bytes_is_the_encoded_size_of_the_scenario_announcement():
    for sc in (_scenario(1), _scenario(5)):  # the scenario JSON, the longest run id and a few bytes of framing
        assert len(sc.to_json()) + 64 < core.announce_bytes(sc) < len(sc.to_json()) + 200


def test_unknown_run():
    with pytest.raises(core.UnknownRun):
        core.RunBook().get("nope")


def test_run_ends_once_every_drone_is_done_or_failed_whatever_the_order():
    for phases in itertools.product(["done", "failed", "aborted"], repeat=3):
        for order in itertools.permutations(range(3)):
            book, rec, _ = _running()
            reasons = []
            for k, uav in enumerate(order):
                assert book.on_progress(rec.run_id, _mp(rec.run_id, uav, "enroute")) is None
                reasons.append(book.on_progress(rec.run_id, _mp(rec.run_id, uav, phases[uav])))
            if "aborted" in phases:  # e-stopped: the run holds for the operator
                assert reasons == [None, None, None], (phases, order)
            else:
                assert reasons == [None, None, core.END_MISSIONS], (phases, order)


def test_non_terminal_phases_never_end_the_run():
    book, rec, _ = _running()
    for phase in ("idle", "arming", "takeoff", "enroute", "landing"):
        for uav in range(3):
            assert book.on_progress(rec.run_id, _mp(rec.run_id, uav, phase)) is None


def test_run_ends_when_sim_time_passes_the_duration_and_clock_is_recorded():
    book, rec, _ = _running(duration_s=10.0)
    assert book.on_clock(rec.run_id, _clock(rec.run_id, 5.0, rtf=0.97)) is None
    assert (rec.t_sim_s, rec.rtf, rec.paused) == (5.0, 0.97, False)
    assert book.on_clock(rec.run_id, _clock(rec.run_id, 10.0)) is None  # not past it yet
    assert book.on_clock(rec.run_id, _clock(rec.run_id, 10.004)) == core.END_DURATION
    ws = WorldState(run_id=rec.run_id, t_sim_s=11.0, step=1, wind_enu_mps=(0.0, 0.0, 0.0), vehicles=[])
    assert book.on_world_state(rec.run_id, ws) is None  # signalled once only
    book2, rec2, _ = _running(duration_s=10.0)
    ws.run_id = rec2.run_id
    assert book2.on_world_state(rec2.run_id, ws) == core.END_DURATION  # also from world-state time


def test_inputs_after_the_run_stopped_are_ignored_and_the_summary_is_frozen():
    book, rec, _ = _running()
    book.on_collision(rec.run_id, CollisionEvent(rec.run_id, 1.0, 0, "building_3", (0.0, 0.0, 5.0)))
    book.request_stop(rec.run_id, core.END_REQUEST)
    book.finished(rec.run_id, T0 + 5)
    frozen = rec.summary()
    assert frozen["collisions"] == 1
    book.on_collision(rec.run_id, CollisionEvent(rec.run_id, 2.0, 1, "ground", (0.0, 0.0, 0.0)))
    assert book.on_progress(rec.run_id, _mp(rec.run_id, 0, "done")) is None
    assert book.on_clock(rec.run_id, _clock(rec.run_id, 999.0)) is None
    assert rec.summary() == frozen and rec.t_sim_s == 0.0


def test_view_is_json_safe():
    import json
    book, rec, _ = _running()
    view = rec.view()
    json.dumps(view, allow_nan=False)  # rtf is NaN before the first clock
    assert view["rtf"] is None and view["state"] == "running" and view["drones"] == 3


def test_progress_changed_only_on_phase_or_waypoint():
    book, rec, _ = _running()
    mp = _mp(rec.run_id, 0, "enroute")
    assert book.progress_changed(rec.run_id, mp)
    book.on_progress(rec.run_id, mp)
    assert not book.progress_changed(rec.run_id, _mp(rec.run_id, 0, "enroute", t=2.0))
    assert book.progress_changed(rec.run_id, _mp(rec.run_id, 0, "landing"))


# -- e-stop -------------------------------------------------------------------------------------
def _cmd(run="r1", req="q1"):
    return EstopCommand(run_id=run, request_id=req, t_wall_s=T0)


def _ack(source, run="r1", req="q1"):
    return EstopAck(run_id=run, request_id=req, source=source, t_wall_s=T0)


def test_estop_complete_after_every_expected_source_in_any_order():
    expected = core.expected_sources([0, 1, 2], pause_physics=True)
    assert expected == {"autopilot-0", "autopilot-1", "autopilot-2", "physics"}
    for order in itertools.permutations(sorted(expected)):
        c = core.EstopCollector(_cmd(), expected, t_sent_s=10.0)
        done = [c.add(_ack(s), 10.0 + 0.001 * (k + 1)) for k, s in enumerate(order)]
        assert done == [False, False, False, True]
        r = c.result()
        assert r.complete and r.missing == [] and r.acked == list(order)
        assert r.latency_ms == pytest.approx(4.0)


def test_estop_ignores_other_requests_runs_and_duplicates_and_reports_missing():
    c = core.EstopCollector(_cmd(), {"autopilot-0", "physics"}, t_sent_s=0.0)
    assert not c.add(_ack("autopilot-0", req="other"), 0.001)
    assert not c.add(_ack("physics", run="r2"), 0.001)
    assert not c.add(_ack("autopilot-0"), 0.002)
    assert not c.add(_ack("autopilot-0"), 0.009)  # duplicate keeps its first time
    assert not c.add(_ack("safety"), 0.003)  # unexpected: listed, not required
    r = c.result()
    assert not r.complete and r.missing == ["physics"] and r.latency_ms is None
    assert r.acked == ["autopilot-0", "safety"] and r.ack_latency_ms["autopilot-0"] == pytest.approx(2.0)


def test_an_estop_nobody_was_expected_to_acknowledge_is_not_complete():
    """It was complete with a latency of 0 ms: an e-stop that stopped nobody reported as a success."""
    c = core.EstopCollector(_cmd(), set(), t_sent_s=0.0)
    assert c.complete is False
    assert c.add(_ack("autopilot-3"), 0.001) is False  # an unexpected ack does not make it complete
    r = c.result()
    assert r.complete is False and r.latency_ms is None and r.expected == [] and r.missing == []
    assert "nobody was expected" in r.detail
    assert core.EstopCollector(_cmd(), {"physics"}, 0.0).result().detail == ""


def test_estop_without_physics_pause_does_not_wait_for_physics():
    assert core.expected_sources([1], pause_physics=False) == {"autopilot-1"}


def test_expected_from_liveliness():
    alive = {keys.liveliness_key("autopilot", "0"), keys.liveliness_key("autopilot", "4"),
             keys.liveliness_key("physics", "123"), keys.liveliness_key("safety", "9"), "garbage/key"}
    assert core.expected_from_liveliness(alive, True) == {"autopilot-0", "autopilot-4", "physics"}
    assert core.expected_from_liveliness(alive, False) == {"autopilot-0", "autopilot-4"}


# -- telemetry ----------------------------------------------------------------------------------
@pytest.mark.parametrize("in_hz,out_hz", [(50, 10), (250, 10), (50, 25), (5, 10)])
def test_rate_limiter_downsamples_to_at_most_the_rate(in_hz, out_hz):
    lim = core.RateLimiter(out_hz)
    n = sum(lim.accept(k / in_hz) for k in range(in_hz * 10))  # 10 s
    assert n == pytest.approx(10 * min(in_hz, out_hz), abs=2)


def test_rate_limiter_rejects_bad_rate():
    with pytest.raises(ValueError):
        core.RateLimiter(0)


def test_world_state_frame_is_json_safe():
    import json
    ws = WorldState(run_id="r", t_sim_s=1.0, step=250, wind_enu_mps=(1.0, 0.0, 0.0),
                    vehicles=[_vs(0, (1.0, 2.0, 3.0))])
    frame = core.world_state_frame(ws)
    json.dumps(frame, allow_nan=False)
    assert frame["type"] == "world_state" and frame["vehicles"][0]["pos_enu_m"] == [1.0, 2.0, 3.0]
    assert frame["vehicles"][0]["airspeed_mps"] is None


# -- summary ------------------------------------------------------------------------------------
def test_run_summary_is_fed_by_the_run_and_json_safe():
    import json
    book, rec, _ = _running(drones=3)
    json.dumps(rec.summary(), allow_nan=False)  # empty run
    for k in range(11):  # drone 1 walks from 10 m to 2 m of drone 0, both airborne
        ws = WorldState(run_id=rec.run_id, t_sim_s=k * 0.1, step=k, wind_enu_mps=(0.0, 0.0, 0.0), vehicles=[
            _vs(0, (0.0, 0.0, 10.0)), _vs(1, (10.0 - 0.8 * k, 0.0, 10.0)), _vs(2, (0.0, 50.0, 10.0))])
        book.on_world_state(rec.run_id, ws)
    book.on_progress(rec.run_id, _mp(rec.run_id, 0, "done", t=0.9, success=True))
    s = rec.summary()
    json.dumps(s, allow_nan=False)
    assert s["run_id"] == rec.run_id and s["samples"] == 11
    assert s["min_distance_m"] == pytest.approx(2.0) and s["min_distance_pair"] == [0, 1]
    assert s["successes"] == 1
    assert rec.view()["metrics"] == s


def test_messages_about_a_vehicle_not_in_the_run_are_rejected_by_the_bus_and_add_no_drone(tmp_path):
    """uav 5 in a 2-drone run: its MissionProgress, WorldState entries and collisions are rejected (counted),
    not added to the run's progress and summary."""
    import types

    from services.common import codec
    from services.control.bus import ControlBus
    from services.control.prom import ControlMetrics
    from services.control.settings import ControlSettings

    bus = ControlBus(None, ControlSettings(token="t" * 32, recordings_dir=tmp_path), ControlMetrics())
    rec = bus.book.begin(_scenario(drones=2), T0)
    run = rec.run_id
    bus.book.started(run, T0 + 0.1)

    def put(channel, cls, fn, msg):
        key = keys.run_key(run, channel)
        bus._callback(run, key, cls, fn)(types.SimpleNamespace(
            payload=types.SimpleNamespace(to_bytes=lambda: codec.encode(msg))))

    put("mission_progress", MissionProgress, bus._on_progress, _mp(run, 5, "enroute"))
    put("world_state", WorldState, bus._on_world_state,
        WorldState(run, 1.0, 250, (0.0, 0.0, 0.0), [_vs(0, (0.0, 0.0, 5.0)), _vs(5, (50.0, 0.0, 5.0))]))
    put("world_collision", CollisionEvent, bus._on_collision, CollisionEvent(run, 1.0, 5, "tree_1", (0.0, 0.0, 5.0)))
    assert rec.progress == {} and rec.summary()["drones"] == 0 and rec.summary()["collisions"] == 0
    assert bus.rejects.total == 3
    put("mission_progress", MissionProgress, bus._on_progress, _mp(run, 1, "enroute"))
    assert list(rec.progress) == [1] and bus.rejects.total == 3
    assert core.RunBook().vehicles_problem("nope", _mp("nope", 5, "enroute")) is None  # an unknown run: no verdict


def test_a_safety_event_about_a_vehicle_not_in_the_run_is_rejected_by_the_bus_and_not_summarised(tmp_path, caplog):
    """uav 7 in a 3-drone run: the SafetyEvent is rejected (counted, its reason logged), not in the run's summary
    nor sent to its telemetry listeners; one about the run's drones is taken in."""
    import types

    from services.common import codec
    from services.common.messages import SafetyEvent
    from services.control.bus import ControlBus
    from services.control.prom import ControlMetrics
    from services.control.settings import ControlSettings

    metrics = ControlMetrics()
    bus = ControlBus(None, ControlSettings(token="t" * 32, recordings_dir=tmp_path), metrics)
    rec = bus.book.begin(_scenario(drones=3), T0)
    run = rec.run_id
    bus.book.started(run, T0 + 0.1)
    frames = []
    bus.subscribe_telemetry(run, frames.append)
    key = keys.run_key(run, "safety_event")

    def put(uav_ids):
        ev = SafetyEvent(run_id=run, t_sim_s=1.0, kind="conflict", uav_ids=uav_ids, severity="warning", detail="x")
        bus._callback(run, key, SafetyEvent, bus._on_safety_event)(types.SimpleNamespace(
            payload=types.SimpleNamespace(to_bytes=lambda: codec.encode(ev))))

    with caplog.at_level("WARNING", logger="skylane.control"):
        put([1, 7])
        put([-1])
    assert bus.rejects.by_key == {key: 2} and rec.summary()["safety_events"] == {} and frames == []
    assert f"SafetyEvent: uav [7] not in run {run!r} (3 drones)" in caplog.text
    assert metrics.rejected.labels("safety_event")._value.get() == 2
    put([0, 2])
    assert rec.summary()["safety_events"] == {"conflict": 1} and [f["type"] for f in frames] == ["safety_event"]
    assert bus.rejects.total == 2
    assert core.RunBook().vehicles_problem("nope", SafetyEvent("nope", 1.0, "stale", [9], "info", "")) is None
