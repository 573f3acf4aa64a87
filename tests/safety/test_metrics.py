"""Run metrics: compliance counting rule, minimum distance, collisions, success and mission time."""

import json

import pytest

from services.common.messages import CollisionEvent, MissionProgress, SafetyEvent
from services.safety.metrics import RunMetrics, format_summary

from .helpers import world


def progress(t, uav, phase, idx, n, success):
    return MissionProgress(run_id="r1", t_sim_s=t, uav_id=uav, phase=phase, waypoint_index=idx, waypoint_count=n,
                           success=success)


def test_compliance_counts_only_samples_with_two_airborne_and_requires_every_pair():
    m = RunMetrics("r1", separation_m=5.0)
    # 1: all on the ground, parked 2 m apart -> not counted
    m.add_world_state(world(0.0, [(0, (0, 0, 0.3), (0, 0, 0)), (1, (2, 0, 0.3), (0, 0, 0)), (2, (4, 0, 0.3), (0, 0, 0))]))
    # 2: only one airborne -> not counted
    m.add_world_state(world(0.1, [(0, (0, 0, 5), (0, 0, 0)), (1, (2, 0, 0.3), (0, 0, 0)), (2, (4, 0, 0.3), (0, 0, 0))]))
    # 3: 0 and 1 airborne 10 m apart, 2 on the ground 2 m from 1 -> counted, compliant
    m.add_world_state(world(0.2, [(0, (0, 0, 5), (0, 0, 0)), (1, (10, 0, 5), (0, 0, 0)), (2, (10, 2, 0.3), (0, 0, 0))]))
    # 4: all airborne; 0-1 10 m, 1-2 exactly 5 m (>= is compliant) -> compliant
    m.add_world_state(world(0.3, [(0, (0, 0, 5), (0, 0, 0)), (1, (10, 0, 5), (0, 0, 0)), (2, (10, 5, 5), (0, 0, 0))]))
    # 5: one pair at 4.9 m -> counted, not compliant
    m.add_world_state(world(0.4, [(0, (0, 0, 5), (0, 0, 0)), (1, (10, 0, 5), (0, 0, 0)), (2, (10, 4.9, 5), (0, 0, 0))]))
    # a repeated sample is ignored
    m.add_world_state(world(0.4, [(0, (0, 0, 5), (0, 0, 0)), (1, (10, 0, 5), (0, 0, 0)), (2, (10, 4.9, 5), (0, 0, 0))]))
    s = m.summary()
    assert (s.samples, s.counted_samples, s.compliant_samples) == (5, 3, 2)
    assert s.separation_compliance == pytest.approx(2 / 3)
    assert s.min_distance_m == pytest.approx(4.9) and s.min_distance_pair == [1, 2]
    per = {d.uav_id: d for d in s.per_drone}
    # uav 0 is never closer than 10 m: 3 counted, all compliant; uav 2 airborne with others in 2 samples
    assert (per[0].counted_samples, per[0].separation_compliance, per[0].min_distance_m) == (3, 1.0, 10.0)
    assert (per[2].counted_samples, per[2].compliant_samples) == (2, 1)
    assert per[2].min_distance_m == pytest.approx(4.9)


def test_no_counted_samples_gives_none_not_a_fake_percentage():
    m = RunMetrics("r1")
    m.add_world_state(world(0.0, [(0, (0, 0, 5), (0, 0, 0))]))
    s = m.summary()
    assert s.separation_compliance is None and s.min_distance_m is None and s.counted_samples == 0


def test_success_needs_progress_success_and_no_collision_and_gives_mission_time():
    m = RunMetrics("r1")
    m.add_world_state(world(2.0, [(0, (0, 0, 0.3), (0, 0, 0)), (1, (20, 0, 0.3), (0, 0, 0)), (2, (40, 0, 0.3), (0, 0, 0))]))
    m.add_world_state(world(3.0, [(0, (0, 0, 5), (0, 0, 0)), (1, (20, 0, 5), (0, 0, -8)), (2, (40, 0, 5), (0, 0, 0))]))
    m.add_progress(progress(10.0, 0, "enroute", 1, 3, False))
    m.add_progress(progress(32.0, 0, "done", 3, 3, True))
    m.add_progress(progress(33.0, 0, "done", 3, 3, True))  # repeats do not move the mission time
    m.add_progress(progress(30.0, 1, "done", 3, 3, True))
    m.add_collision(CollisionEvent("r1", 3.0, 1, "building_3", (20, 0, 5)))  # collided, so no success
    m.add_progress(progress(20.0, 2, "enroute", 2, 3, False))
    s = m.summary()
    per = {d.uav_id: d for d in s.per_drone}
    assert per[0].success and per[0].mission_time_s == pytest.approx(30.0) and per[0].phase == "done"
    assert not per[1].success and per[1].collisions == 1 and per[1].mission_time_s is None
    assert not per[2].success and (per[2].waypoints_reached, per[2].waypoint_count) == (2, 3)
    assert (s.successes, s.drones, s.mission_success, s.mission_time_s) == (1, 3, False, None)
    assert s.success_rate == pytest.approx(1 / 3)
    assert s.collisions_by_kind == {"drone": 0, "obstacle": 1, "ground": 0}
    assert s.sim_time_s == pytest.approx(31.0)


def test_all_succeeding_gives_run_mission_time_as_the_longest():
    m = RunMetrics("r1")
    m.add_world_state(world(0.0, [(0, (0, 0, 0.3), (0, 0, 0)), (1, (20, 0, 0.3), (0, 0, 0))]))
    m.add_progress(progress(40.0, 0, "done", 2, 2, True))
    m.add_progress(progress(55.5, 1, "done", 2, 2, True))
    s = m.summary()
    assert s.mission_success and s.mission_time_s == pytest.approx(55.5) and s.success_rate == 1.0


def test_mission_time_counts_from_the_given_run_start():
    m = RunMetrics("r1", start_t_sim_s=0.0)
    m.add_world_state(world(12.0, [(0, (0, 0, 0.3), (0, 0, 0))]))  # joined late
    m.add_progress(progress(40.0, 0, "done", 2, 2, True))
    s = m.summary()
    assert s.mission_time_s == pytest.approx(40.0) and s.sim_time_s == pytest.approx(40.0)


def test_collision_episodes_landings_and_drone_pairs():
    m = RunMetrics("r1", collision_quiet_s=1.0, ground_crash_speed_mps=3.0)
    m.add_world_state(world(0.0, [(0, (0, 0, 0.4), (0, 0, -0.6)), (1, (10, 0, 5), (0, 0, -7)), (2, (30, 0, 5), (1, 0, 0))]))
    for k in range(10):  # a gentle landing reported every step: not a collision
        m.add_collision(CollisionEvent("r1", 0.02 * k, 0, "ground", (0, 0, 0)))
    for k in range(10):  # a 7 m/s impact reported every step: one ground collision
        m.add_collision(CollisionEvent("r1", 0.02 * k, 1, "ground", (10, 0, 0)))
    m.add_collision(CollisionEvent("r1", 5.0, 1, "uav_2", (20, 0, 5)))  # drone-drone seen from both sides
    m.add_collision(CollisionEvent("r1", 5.0, 2, "uav_1", (20, 0, 5)))
    m.add_collision(CollisionEvent("r1", 9.0, 2, "tree_1", (30, 0, 5)))  # later: a new collision
    m.add_collision(CollisionEvent("r1", 9.5, 2, "tree_1", (30, 0, 5)))
    s = m.summary()
    per = {d.uav_id: d.collisions for d in s.per_drone}
    assert s.collisions_by_kind == {"drone": 1, "obstacle": 1, "ground": 1} and s.collisions == 3
    assert per == {0: 0, 1: 2, 2: 2}


def test_safety_events_are_counted_by_start_and_summary_is_plain_json():
    m = RunMetrics("r1")
    m.feed(world(0.0, [(0, (0, 0, 5), (1, 0, 0)), (1, (6, 0, 5), (0, 0, 0))]))
    m.feed(world(1.0, [(0, (1, 0, 5), (1, 0, 0)), (1, (6, 0, 5), (0, 0, 0))]))
    for phase in ("start", "end", "start"):
        m.feed(SafetyEvent("r1", 0.0, "conflict", [0, 1], "warning", "", phase=phase))
    s = m.summary()
    assert s.safety_events == {"conflict": 2}
    d = json.loads(json.dumps(s.to_dict()))
    assert d["per_drone"][0]["path_length_m"] == pytest.approx(1.0)
    assert d["per_drone"][0]["airborne_time_s"] == pytest.approx(1.0)
    table = s.format_table()
    assert "separation compliance 100.0% of 2 samples" in table and table == format_summary(d)
    assert table.splitlines()[-1].split()[:3] == ["1", "False", "-"]


def test_by_default_every_ground_collision_event_counts_as_the_physics_already_filters_landings():
    m = RunMetrics("r1")
    m.add_world_state(world(0.0, [(0, (0, 0, 0.4), (0, 0, -0.5))]))
    m.add_collision(CollisionEvent("r1", 0.0, 0, "ground", (0, 0, 0)))
    assert m.summary().collisions_by_kind["ground"] == 1


def test_bad_separation_is_refused():
    with pytest.raises(ValueError, match="separation_m"):
        RunMetrics("r1", separation_m=0)
