"""The monitor core, driven directly: episodes, hysteresis, actions, geofence, collisions, staleness."""

import math

import pytest

from services.common.messages import CollisionEvent
from services.common.scenario import SafetySpec
from services.safety.core import MonitorConfig, SafetyMonitor

from .helpers import head_on, world


def run_head_on(monitor, t_end=8.0, dt=0.1, **kw):
    events, actions = [], []
    t = 0.0
    while t <= t_end + 1e-9:
        out = monitor.world_state(head_on(t, **kw), now_s=t)
        events += out.events
        actions += out.actions
        t = round(t + dt, 6)
    return events, actions


def kinds(events):
    return [(e.kind, e.phase) for e in events]


def test_head_on_gives_one_conflict_then_one_loss_of_separation_not_a_flood():
    # given two drones 120 m apart closing at 10 m/s, separation 5 m, look-ahead 10 s
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False), "r1")
    # when they fly through each other (the sim does not stop them) and apart again
    events, actions = run_head_on(m, t_end=16.0, gap0=120.0)
    # then: conflict starts when entering 5 m is <= 10 s away (gap 105 m, t=1.5 s), LoS when < 5 m (t > 11.5 s)
    starts = [(e.kind, round(e.t_sim_s, 1)) for e in events if e.phase == "start"]
    assert starts == [("conflict", 1.5), ("loss_of_separation", 11.6)]
    conflict = events[0]
    assert conflict.uav_ids == [0, 1] and conflict.severity == "warning" and conflict.action == "none"
    assert conflict.t_cpa_s == pytest.approx(10.5) and conflict.distance_m == pytest.approx(0.0, abs=1e-6)
    los = events[1]
    assert los.severity == "critical" and los.distance_m < 5.0
    # and both episodes end once clear of 5.5 m for 1 s (min distance reported on the end event)
    ends = [e for e in events if e.phase == "end"]
    assert sorted(e.kind for e in ends) == ["conflict", "loss_of_separation"]
    assert all(e.distance_m == pytest.approx(0.0, abs=1.0) for e in ends)
    assert actions == []


def test_separation_dithering_inside_the_margin_does_not_restart_the_episode():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, lookahead_s=0.0), "r1")
    gaps = [6.0, 4.9, 5.2, 4.95, 5.3, 4.99, 5.4, 6.0, 6.0, 6.0, 6.0, 6.0, 6.0, 6.0, 6.0, 6.0, 6.0, 6.0]
    events = []
    for k, gap in enumerate(gaps):
        t = k * 0.1
        events += m.world_state(world(t, [(0, (0, 0, 10), (0, 0, 0)), (1, (gap, 0, 10), (0, 0, 0))]), t).events
    los = [e for e in events if e.kind == "loss_of_separation"]
    assert [e.phase for e in los] == ["start", "end"]
    # the end comes 1 s (clear_hold_s) after the gap reached 6 m >= 5.5 m at t=0.7
    assert los[1].t_sim_s == pytest.approx(1.7)


def test_drones_on_the_ground_are_not_checked_for_separation():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False), "r1")
    out = m.world_state(world(0, [(0, (0, 0, 0.3), (0, 0, 0)), (1, (2, 0, 0.3), (0, 0, 0))]), 0)
    assert out.events == []
    out = m.world_state(world(0.1, [(0, (0, 0, 3), (0, 0, 1)), (1, (2, 0, 3), (0, 0, 1))]), 0.1)
    assert [e.kind for e in out.events] == ["conflict", "loss_of_separation"]


def test_estop_on_loss_of_separation_is_sent_once_and_latched():
    cfg = MonitorConfig(require_heartbeat=False, on_loss_of_separation="estop", estop_behaviour="land")
    m = SafetyMonitor(cfg, "r1")
    events, actions = run_head_on(m)
    assert [(a.kind, a.uav_ids, a.behaviour) for a in actions] == [("estop", [], "land")]
    assert [e.action for e in events if e.kind == "loss_of_separation" and e.phase == "start"] == ["estop"]
    assert m.estop_latched
    # a second pair losing separation does not e-stop again; a resume after the pause unlatches
    m.clock(True, 10.0)
    m.clock(False, 11.0)
    assert not m.estop_latched


def test_hold_on_conflict_commands_both_vehicles_once_and_land_escalates():
    cfg = MonitorConfig(require_heartbeat=False, on_conflict="hold", on_loss_of_separation="land")
    m = SafetyMonitor(cfg, "r1")
    _, actions = run_head_on(m)
    assert [(a.kind, a.uav_ids) for a in actions] == [("hold", [0, 1]), ("land", [0, 1])]


def test_geofence_breach_starts_once_holds_the_vehicle_and_ends_inside_the_margin():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, geofence_xy_m=100, ceiling_m=50), "r1")
    xs = [99.0, 100.5, 101.0, 99.8, 100.2] + [99.0] * 11  # clear from t=0.5 s, end 1 s later
    events, actions = [], []
    for k, x in enumerate(xs):
        out = m.world_state(world(k * 0.1, [(3, (x, 0, 20), (1, 0, 0))]), k * 0.1)
        events += out.events
        actions += out.actions
    assert kinds(events) == [("geofence", "start"), ("geofence", "end")]
    assert "|x|=100.5" in events[0].detail and events[0].action == "hold"
    assert [(a.kind, a.uav_ids) for a in actions] == [("hold", [3])]
    ceiling = m.world_state(world(2.0, [(3, (0, 0, 50.5), (0, 0, 1))]), 2.0).events
    assert [(e.kind, "ceiling" in e.detail) for e in ceiling] == [("geofence", True)]


def test_collisions_group_repeated_reports_and_ignore_soft_landings():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, on_collision="estop", ground_crash_speed_mps=3.0), "r1")
    m.world_state(world(0.0, [(0, (0, 0, 0.4), (0, 0, -0.5)), (1, (10, 0, 20), (0, 0, -6))]), 0.0)
    # a touch-down at 0.5 m/s is a landing
    assert m.collision(CollisionEvent("r1", 0.0, 0, "ground", (0, 0, 0))).events == []
    # a drop onto the ground at 6 m/s is a crash; reports every step of the contact are one episode
    out = m.collision(CollisionEvent("r1", 0.02, 1, "ground", (10, 0, 0)))
    assert [(e.kind, e.uav_ids, e.action) for e in out.events] == [("collision", [1], "estop")]
    for k in range(2, 10):
        assert m.collision(CollisionEvent("r1", 0.02 * k, 1, "ground", (10, 0, 0))).events == []
    # drone-drone, reported by both: one episode for the pair
    a = m.collision(CollisionEvent("r1", 0.3, 0, "uav_1", (5, 0, 10))).events
    b = m.collision(CollisionEvent("r1", 0.3, 1, "uav_0", (5, 0, 10))).events
    assert [e.uav_ids for e in a] == [[0, 1]] and b == []
    # the episodes end 1 s (sim) after the last contact
    ends = m.world_state(world(1.5, [(0, (0, 0, 0.4), (0, 0, 0)), (1, (10, 0, 0.4), (0, 0, 0))]), 1.5).events
    assert sorted((e.kind, tuple(e.uav_ids), e.phase) for e in ends) == [
        ("collision", (0, 1), "end"), ("collision", (1,), "end")]


def test_stale_when_world_state_or_heartbeat_stops_and_fresh_again():
    # realtime run: sim time = wall - 100
    m = SafetyMonitor(MonitorConfig(stale_timeout_s=2.0), "r1")

    def sample(wall):
        m.world_state(world(wall - 100, [(0, (0, 0, 5), (0, 0, 0)), (1, (20, 0, 5), (0, 0, 0))]), now_s=wall)

    sample(100.0)
    m.heartbeat(0, 100.0)
    assert m.tick(101.0).events == []
    # uav 1 never sent a HEARTBEAT: stale after the timeout; uav 0 stays fresh with heartbeats + states
    m.heartbeat(0, 101.9)
    sample(102.1)
    ev = m.tick(102.2).events
    assert [(e.kind, e.uav_ids) for e in ev] == [("stale", [1])] and "no HEARTBEAT ever" in ev[0].detail
    assert m.tick(102.3).events == []  # no flood
    # uav 0's heartbeats stop: stale by heartbeat only
    sample(104.0)
    ev = m.tick(104.05).events
    assert [(e.kind, e.uav_ids) for e in ev] == [("stale", [0])]
    assert "no HEARTBEAT for 2.1" in ev[0].detail and "WorldState" not in ev[0].detail
    # heartbeats come back for both -> fresh again (end events)
    m.heartbeat(0, 104.1)
    m.heartbeat(1, 104.1)
    ev = m.tick(104.2).events
    assert sorted((e.uav_ids[0], e.phase) for e in ev) == [(0, "end"), (1, "end")]
    # WorldStates stop (the physics died): both stale by WorldState, whatever the heartbeats say
    m.heartbeat(0, 106.5)
    m.heartbeat(1, 106.5)
    ev = m.tick(106.6).events
    assert [(e.uav_ids, "no WorldState entry for 2.6 s" in e.detail) for e in ev] == [([0], True), ([1], True)]


def test_heartbeat_staleness_needs_the_timeout_in_sim_time_too():
    # a lockstep run at RTF 0.25: the autopilot's 1 Hz (sim) HEARTBEAT comes every 4 s of wall time
    m = SafetyMonitor(MonitorConfig(stale_timeout_s=2.0), "r1")
    wall = 0.0
    events = []
    for k in range(200):
        wall = k * 0.08  # 50 Hz sim telemetry = 12.5 Hz wall
        t_sim = k * 0.02
        m.world_state(world(t_sim, [(0, (0, 0, 5), (0, 0, 0))]), now_s=wall)
        if k % 50 == 0:
            m.heartbeat(0, wall)
        events += m.tick(wall).events
    assert events == []
    # the autopilot dies: 2 s of sim (8 s of wall) later it is stale
    for k in range(200, 320):
        wall, t_sim = k * 0.08, k * 0.02
        m.world_state(world(t_sim, [(0, (0, 0, 5), (0, 0, 0))]), now_s=wall)
        events += m.tick(wall).events
    assert [(e.kind, e.uav_ids) for e in events] == [("stale", [0])]
    assert events[0].t_sim_s == pytest.approx(150 * 0.02 + 2.0, abs=0.03)  # last HEARTBEAT at k=150


def test_no_staleness_while_paused():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, stale_timeout_s=1.0), "r1")
    m.world_state(world(0.0, [(0, (0, 0, 5), (0, 0, 0))]), now_s=0.0)
    m.clock(True, 0.5)
    assert m.tick(10.0).events == []
    m.clock(False, 10.0)
    assert m.tick(10.5).events == []
    assert [e.kind for e in m.tick(11.2).events] == ["stale"]


def test_no_staleness_once_the_run_is_stopped():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, stale_timeout_s=1.0), "r1")
    m.world_state(world(0.0, [(0, (0, 0, 5), (0, 0, 0))]), now_s=0.0)
    m.run_stopped()
    m.clock(False, 0.5)  # a late Clock does not switch the checks back on
    assert m.tick(10.0).events == [] and m.snapshot()["stopped"]


def test_sim_restart_starts_a_new_epoch():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False), "r1")
    run_head_on(m, t_end=6.0)
    assert m.snapshot()["active"]
    out = m.world_state(world(0.0, [(0, (0, 0, 10), (0, 0, 0)), (1, (50, 0, 10), (0, 0, 0))]), 7.0)
    assert out.events == [] and m.epochs == 1 and m.snapshot()["active"] == []


def test_duplicate_and_non_finite_samples_are_ignored():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False), "r1")
    ws = world(1.0, [(0, (0, 0, 10), (0, 0, 0)), (1, (1, 0, 10), (0, 0, 0))])
    assert len(m.world_state(ws, 1.0).events) == 2
    assert m.world_state(ws, 1.0).events == [] and m.samples == 1
    # a vehicle with a NaN position is left out (the pair is then clear, ending after the hold)
    bad = world(1.1, [(0, (math.nan, 0, 10), (0, 0, 0)), (1, (1, 0, 10), (0, 0, 0))])
    assert m.world_state(bad, 1.1).events == [] and m.samples == 2
    assert [e.phase for e in m.world_state(world(2.2, [(1, (1, 0, 10), (0, 0, 0))]), 2.2).events] == ["end", "end"]


def test_config_from_scenario_spec_and_field_named_errors():
    spec = SafetySpec(separation_m=8, on_conflict="land")
    cfg = MonitorConfig.from_spec(spec, geofence_xy_m=50, ceiling_m=60, clear_hold_s=0.5)
    assert (cfg.separation_m, cfg.on_conflict, cfg.geofence_xy_m, cfg.clear_hold_s) == (8, "land", 50, 0.5)
    with pytest.raises(ValueError, match="^separation_m"):
        MonitorConfig(separation_m=0)
    with pytest.raises(ValueError, match="^on_geofence"):
        MonitorConfig(on_geofence="explode")
    with pytest.raises(ValueError, match="^cpa_mode"):
        MonitorConfig(cpa_mode="cube")


def test_without_a_physics_pause_the_estop_latch_ends_with_the_episodes_that_asked_for_it():
    """Nothing will be resumed when the e-stop does not pause physics: once what caused it is over, the
    monitor acts again (it used to stay latched, every later hold, land or e-stop suppressed)."""
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, on_collision="estop", on_geofence="land",
                                    estop_pause_physics=False, collision_quiet_s=0.5, clear_hold_s=0.2), "r1")
    m.world_state(world(0.0, [(0, (0, 0, 10), (0, 0, 0))]), 0.0)
    out = m.collision(CollisionEvent(run_id="r1", t_sim_s=0.1, uav_id=0, other="building_3", pos_enu_m=(0, 0, 10)))
    assert [(a.kind, a.pause_physics) for a in out.actions] == [("estop", False)] and m.estop_latched
    for k in range(2, 12):  # the collision episode ends 0.5 s after the last contact
        m.world_state(world(k * 0.1, [(0, (0, 0, 10), (0, 0, 0))]), k * 0.1)
    assert not m.estop_latched
    out = m.world_state(world(1.5, [(0, (150, 0, 10), (0, 0, 0))]), 1.5)  # then a geofence breach: acted on
    assert [(a.kind, a.uav_ids) for a in out.actions] == [("land", [0])]


def test_with_a_physics_pause_the_estop_latch_waits_for_the_resume():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, on_collision="estop", collision_quiet_s=0.5), "r1")
    m.world_state(world(0.0, [(0, (0, 0, 10), (0, 0, 0))]), 0.0)
    m.collision(CollisionEvent(run_id="r1", t_sim_s=0.1, uav_id=0, other="building_3", pos_enu_m=(0, 0, 10)))
    for k in range(2, 12):
        m.world_state(world(k * 0.1, [(0, (0, 0, 10), (0, 0, 0))]), k * 0.1)
    assert m.estop_latched  # the episode ended, but the pause is not resumed yet
    m.clock(True, 2.0)
    m.clock(False, 3.0)
    assert not m.estop_latched


def test_a_nan_time_does_not_keep_an_episode_open_forever():
    from services.safety.hysteresis import EpisodeTracker
    tr = EpisodeTracker(clear_hold_s=1.0)
    assert tr.update("k", True, False, 0.0).started
    assert tr.update("k", False, True, math.nan) is None  # a clear sample whose time is NaN
    assert tr.update("k", False, True, 1.0) is None
    edge = tr.update("k", False, True, 2.0)
    assert edge is not None and not edge.started and "k" not in tr.active


def test_a_world_state_with_a_nan_time_or_a_vehicle_twice_is_rejected_at_decode():
    from services.common import codec
    from services.common.messages import CollisionEvent, WorldState
    from services.recorder import synthetic
    ws = synthetic.world_state("r", 3)
    ws.vehicles[1].uav_id = 0
    with pytest.raises(codec.DecodeError, match="listed twice"):
        codec.decode(WorldState, codec.encode(ws))
    with pytest.raises(codec.DecodeError, match="t_sim_s"):
        codec.decode(CollisionEvent, codec.encode(CollisionEvent("r", math.nan, 0, "ground", (0.0, 0.0, 0.0))))


def test_a_vehicle_with_a_nan_velocity_is_still_checked_and_predicted_standing_still():
    """Only the velocity is broken: the position is still checked for separation and the geofence (the metrics
    see the vehicle too), the conflict prediction takes it as standing still, and it is counted."""
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, on_loss_of_separation="land", on_geofence="hold"), "r1")
    nan = (math.nan, 0, 0)
    out = m.world_state(world(0.0, [(0, (0, 0, 10), (0, 0, 0)), (1, (1, 0, 10), nan)]), 0.0)
    assert sorted(kinds(out.events)) == [("conflict", "start"), ("loss_of_separation", "start")]
    assert [(a.kind, a.uav_ids) for a in out.actions] == [("land", [0, 1])]
    # 30 m ahead of uav 0 flying at it at 5 m/s: inside 5 m in 5 s if uav 2 stands still (with NaN: no conflict)
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False), "r1")
    out = m.world_state(world(0.0, [(0, (0, 0, 10), (5, 0, 0)), (2, (30, 0, 10), (math.inf, 0, 0))]), 0.0)
    (ev,) = out.events
    assert (ev.kind, ev.uav_ids) == ("conflict", [0, 2]) and ev.t_cpa_s == pytest.approx(6.0)
    # outside the 100 m box with a NaN velocity: a geofence breach, held
    out = m.world_state(world(0.1, [(0, (0, 0, 10), (0, 0, 0)), (2, (150, 0, 10), nan)]), 0.1)
    assert ("geofence", "start") in kinds(out.events) and [(a.kind, a.uav_ids) for a in out.actions] == [("hold", [2])]
    assert m.snapshot()["nonfinite_velocity"] == 2 and m.stale.known() == {0, 2}
    # its speed is unknown (not the zero used for the prediction): touching the ground is a crash, not a landing
    hit = m.collision(CollisionEvent(run_id="r1", t_sim_s=0.1, uav_id=2, other="ground", pos_enu_m=(150, 0, 0)))
    assert kinds(hit.events) == [("collision", "start")]


def test_holds_held_back_by_the_estop_are_sent_when_the_resume_clears_the_latch():
    """A geofence breach that starts while e-stopped gets no hold then (its start edge passes); the resume must
    send it, once, as long as the episode is open."""
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, on_geofence="hold", on_collision="estop"), "r1")
    inside, outside = (0, (0, 0, 10), (0, 0, 0)), (1, (150, 0, 10), (0, 0, 0))
    m.world_state(world(0.0, [inside, (1, (50, 0, 10), (0, 0, 0))]), 0.0)
    out = m.collision(CollisionEvent(run_id="r1", t_sim_s=0.1, uav_id=0, other="tree_1", pos_enu_m=(0, 0, 10)))
    assert [a.kind for a in out.actions] == ["estop"]
    m.clock(True, 0.2)  # physics paused by the e-stop
    out = m.world_state(world(0.2, [inside, outside]), 0.2)
    assert [(e.kind, e.action) for e in out.events] == [("geofence", "none")] and out.actions == []
    out = m.clock(False, 0.3)  # the operator resumes
    assert not m.estop_latched
    assert [(a.kind, a.uav_ids) for a in out.actions] == [("hold", [1])]  # not another e-stop for the collision
    later = [a for k in range(1, 200) for a in m.world_state(world(0.2 + k * 0.02, [inside, outside]), 1 + k).actions]
    assert later == [] and m.actions_taken == {"hold": 1, "land": 0, "estop": 1}
    assert m.clock(True, 9.0).actions == [] and m.clock(False, 9.5).actions == []  # a plain pause: nothing again


def test_without_a_physics_pause_the_end_of_the_latch_sends_the_held_back_land():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, on_collision="estop", on_geofence="land",
                                    estop_pause_physics=False, collision_quiet_s=0.5), "r1")
    m.world_state(world(0.0, [(0, (0, 0, 10), (0, 0, 0))]), 0.0)
    m.collision(CollisionEvent(run_id="r1", t_sim_s=0.0, uav_id=0, other="building_3", pos_enu_m=(0, 0, 10)))
    actions = []
    for k in range(1, 12):  # uav 0 is pushed out of the fence while e-stopped; the collision ends at 0.6 s
        out = m.world_state(world(k * 0.1, [(0, (150, 0, 10), (0, 0, 0))]), k * 0.1)
        actions += [(a.kind, a.uav_ids, round(k * 0.1, 1)) for a in out.actions]
    assert not m.estop_latched and actions == [("land", [0], 0.6)]


def test_a_stale_vehicle_stays_one_stale_episode_across_a_pause_and_the_run_stop():
    """Paused (or stopped) is not fresh: no "fresh again" at the pause, no second start after the resume."""
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, stale_timeout_s=1.0), "r1")
    uav0, uav1 = (0, (0, 0, 10), (0, 0, 0)), (1, (50, 0, 10), (0, 0, 0))
    m.world_state(world(0.0, [uav0, uav1]), 0.0)
    events = []
    for k in range(1, 30):  # uav 1 falls silent
        m.world_state(world(k * 0.1, [uav0]), k * 0.1)
        events += m.tick(k * 0.1).events
    assert [(e.kind, e.phase, e.uav_ids) for e in events] == [("stale", "start", [1])]
    m.clock(True, 3.0)
    assert m.tick(3.05).events == [] and m.tick(60.0).events == []
    m.clock(False, 60.0)
    for k in range(1, 40):  # uav 0 flies on, uav 1 is still silent
        m.world_state(world(3.0 + k * 0.1, [uav0]), 60.0 + k * 0.1)
        events += m.tick(60.0 + k * 0.1).events
    assert len(events) == 1 and m.counts["stale"] == 1
    assert [a["uav_ids"] for a in m.snapshot()["active"]] == [[1]]
    m.run_stopped()
    assert m.tick(70.0).events == [] and [a["uav_ids"] for a in m.snapshot()["active"]] == [[1]]


def test_after_a_resume_a_vehicle_heard_just_before_the_pause_is_fresh_and_one_heard_during_it_too():
    m = SafetyMonitor(MonitorConfig(require_heartbeat=False, stale_timeout_s=1.0), "r1")
    m.world_state(world(0.0, [(0, (0, 0, 10), (0, 0, 0)), (1, (50, 0, 10), (0, 0, 0))]), 0.0)
    m.clock(True, 0.2)
    m.world_state(world(0.02, [(1, (50, 0, 10), (0, 0, 0))]), 50.0)  # a sample during the pause
    m.clock(False, 100.0)
    assert m.tick(100.7).events == []
    assert [e.uav_ids for e in m.tick(100.9).events] == [[0]]  # 0.2 s before the pause + 0.9 s after it
    assert [e.uav_ids for e in m.tick(101.1).events] == [[1]]  # heard during the pause: a full timeout
