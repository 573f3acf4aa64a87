"""The safety adapter across run changes, on the recording stand-in session of test_adapter_estop: what is
queued for the previous run stays out of the new one, a stopped run is never reset, and a resume sends
what the e-stop held back."""

import msgpack

from services.common import codec, keys
from services.common.mavlink import MavEndpoint, mavlink
from services.common.messages import Clock, CollisionEvent, MissionProgress, RunAnnounce
from services.safety.adapter import SafetyAdapter
from services.safety.settings import SafetySettings

from .helpers import world
from .test_adapter_estop import RecordingSession


def announce(run, state):
    return ("announce", keys.run_announce_key(), codec.encode(RunAnnounce(run, state, "", 0.0)))


def progress(run, uav=7, t=50.0):
    return ("progress", keys.run_key(run, "mission_progress"),
            codec.encode(MissionProgress(run, t, uav, "enroute", 1, 3, False)))


def heartbeat(run, uav=7):
    frame = MavEndpoint(1 + uav, 1).pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    return ("mavlink", keys.uav_key(run, uav, "mavlink_out"), frame)


def clock(run, paused, t=1.0):
    return ("clock", keys.run_key(run, "clock"), codec.encode(Clock(run, t, int(t * 250), 0.0, 1.0, "lockstep", paused)))


def feed(adapter, *items):
    for item in items:
        adapter._inbox.put(item)
    adapter._drain()


def world_state(run, t, vehicles):
    return keys.run_key(run, "world_state"), codec.encode(world(t, vehicles, run=run))


def test_messages_of_the_previous_run_queued_behind_the_announce_do_not_reach_the_new_run():
    a = SafetyAdapter(RecordingSession(), SafetySettings(run="runA"))
    collision = CollisionEvent("runA", 50.0, 7, "tree_1", (0.0, 0.0, 5.0))
    # in arrival order: the new run's announce, then what was already in flight for the old run
    feed(a, announce("runB", "starting"), progress("runA"), heartbeat("runA"), clock("runA", True),
         ("collision", keys.run_key("runA", "world_collision"), codec.encode(collision)))
    assert a.run == "runB" and a.counters["other_run_dropped"] == 4
    assert a.metrics.summary().per_drone == [] and a.metrics.t0 is None
    assert a.metrics.summary().collisions == 0
    assert a.monitor.stale.known() == set() and a._mavlink_in == {} and not a.monitor.snapshot()["paused"]
    assert a.monitor.counts["collision"] == 0 and a.rejects.total == 0
    # a WorldState of the old run that a subscriber callback still pushed after the unbind
    a._ws_backlog.append(world_state("runA", 1.0, [(3, (0, 0, 10), (0, 0, 0))]))
    a._drain()
    assert a.metrics.samples == 0 and a.monitor.samples == 0 and a.counters["other_run_dropped"] == 5
    # the new run's own messages are used; one naming another run on the new run's key is rejected
    feed(a, progress("runB", uav=1), heartbeat("runB", uav=1),
         ("progress", keys.run_key("runB", "mission_progress"),
          codec.encode(MissionProgress("runA", 51.0, 2, "enroute", 1, 3, False))))
    assert [d.uav_id for d in a.metrics.summary().per_drone] == [1] and list(a._mavlink_in) == [1]
    assert a.rejects.by_key == {keys.run_key("runB", "mission_progress"): 1}


def test_a_late_announce_of_a_stopped_run_neither_resets_it_nor_rebinds_to_it():
    a = SafetyAdapter(RecordingSession(), SafetySettings(run="r1"))
    feed(a, announce("r1", "running"))
    a._ws_backlog.append(world_state("r1", 1.0, [(0, (0, 0, 10), (0, 0, 0)), (1, (3, 0, 10), (0, 0, 0))]))
    a._drain()
    feed(a, announce("r1", "stopped"))
    assert a.monitor.stopped and a.metrics.samples == 1
    changes = a.counters["run_changes"]
    feed(a, announce("r1", "running"))  # e.g. the startup query's reply, overtaken by the stop
    assert a.run == "r1" and a.monitor.stopped and a.metrics.samples == 1 and a.monitor.counts["conflict"] == 1
    feed(a, announce("r2", "starting"))  # the next run is bound as usual ...
    assert a.run == "r2" and a.counters["run_changes"] == changes + 1
    feed(a, announce("r1", "running"), announce("r1", "starting"))  # ... and the stopped run is not bound again
    assert a.run == "r2" and a.counters["run_changes"] == changes + 1 and not a.monitor.stopped


def test_a_hold_held_back_by_the_estop_is_sent_when_the_clock_resumes():
    s = RecordingSession()
    a = SafetyAdapter(s, SafetySettings(run="r1"))  # defaults: on_geofence=hold, on_collision=estop
    inside, outside = (0, (0, 0, 10), (0, 0, 0)), (1, (150, 0, 10), (0, 0, 0))
    a._ws_backlog.append(world_state("r1", 0.0, [inside, (1, (50, 0, 10), (0, 0, 0))]))
    feed(a, ("collision", keys.run_key("r1", "world_collision"),
             codec.encode(CollisionEvent("r1", 0.1, 0, "tree_1", (0.0, 0.0, 10.0)))), clock("r1", True, 0.1))
    a._ws_backlog.append(world_state("r1", 0.2, [inside, outside]))
    a._drain()
    assert a.monitor.estop_latched and a._pending == {}  # uav 1 is outside: no hold while e-stopped
    feed(a, clock("r1", False, 0.3))
    assert [uav for uav, _ in a._pending] == [1]
    sent = [m for k, d in s.puts if k == keys.uav_key("r1", 1, "mavlink_in") for m in MavEndpoint(2).parse(d)]
    assert [(m.command, m.target_system) for m in sent] == [(mavlink.MAV_CMD_DO_SET_MODE, 2)]



def test_an_announce_of_the_watched_run_with_a_scenario_that_cannot_be_read_resets_nothing():
    """Rejected (counted), and the run's monitor and metrics are kept: it is no new scenario to reset to."""
    a = SafetyAdapter(RecordingSession(), SafetySettings(run="r1"))
    a._ws_backlog.append(world_state("r1", 1.0, [(0, (0, 0, 10), (0, 0, 0)), (1, (3, 0, 10), (0, 0, 0))]))
    a._drain()
    monitor, changes = a.monitor, a.counters["run_changes"]
    feed(a, ("announce", keys.run_announce_key(), codec.encode(RunAnnounce("r1", "running", "x" * 1000, 0.0))))
    assert a.rejects.by_key == {keys.run_announce_key(): 1}
    assert a.monitor is monitor and a.metrics.samples == 1 and a.counters["run_changes"] == changes


def test_a_collision_of_no_vehicle_id_is_rejected_and_stops_nothing():
    s = RecordingSession()
    a = SafetyAdapter(s, SafetySettings(run="r1"))  # on_collision: estop
    bad = {**msgpack.unpackb(codec.encode(CollisionEvent("r1", 1.0, 0, "building_1", (0.0, 0.0, 5.0)))),
           "uav_id": 2**64 - 1}
    feed(a, ("collision", keys.run_key("r1", "world_collision"), msgpack.packb(bad)))
    assert a.rejects.by_key == {keys.run_key("r1", "world_collision"): 1}
    assert a.counters["estops"] == 0 and a.metrics.summary().collisions == 0 and a.monitor.counts["collision"] == 0
    assert not s.puts


def test_messages_about_a_vehicle_not_in_the_announced_run_are_rejected_and_change_nothing():
    """uav 5 in a 2-drone run: a collision of it does not e-stop the run, its progress and WorldState entries
    add no drone to the summary."""
    from services.common.scenario import parse_scenario

    sc = parse_scenario({"name": "two", "drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 5, 5]]},
                                                   {"start_enu_m": [10, 0, 0], "waypoints_enu_m": [[10, 5, 5]]}]})
    s = RecordingSession()
    a = SafetyAdapter(s, SafetySettings(run="r0"))  # on_collision: estop
    feed(a, ("announce", keys.run_announce_key(), codec.encode(RunAnnounce("r1", "running", sc.to_json(), 0.0))))
    assert a.run == "r1"
    coll_key = keys.run_key("r1", "world_collision")
    feed(a, ("collision", coll_key, codec.encode(CollisionEvent("r1", 1.0, 5, "building_1", (0.0, 0.0, 5.0)))),
         ("collision", coll_key, codec.encode(CollisionEvent("r1", 1.0, 0, "uav_5", (0.0, 0.0, 5.0)))),
         progress("r1", uav=5))
    a._ws_backlog.append(world_state("r1", 1.0, [(0, (0, 0, 10), (0, 0, 0)), (5, (30, 0, 10), (0, 0, 0))]))
    a._drain()
    assert a.counters["estops"] == 0 and a.monitor.counts["collision"] == 0 and a.metrics.summary().collisions == 0
    assert a.metrics.summary().per_drone == [] and a.metrics.samples == 0 and a._mavlink_in == {}
    assert a.rejects.by_key == {coll_key: 2, keys.run_key("r1", "mission_progress"): 1,
                                keys.run_key("r1", "world_state"): 1}
    # the run's own vehicles are used
    feed(a, progress("r1", uav=1))
    a._ws_backlog.append(world_state("r1", 2.0, [(0, (0, 0, 10), (0, 0, 0)), (1, (30, 0, 10), (0, 0, 0))]))
    a._drain()
    assert [d.uav_id for d in a.metrics.summary().per_drone] == [0, 1] and a.metrics.samples == 1
    feed(a, ("collision", coll_key, codec.encode(CollisionEvent("r1", 2.0, 1, "building_1", (30.0, 0.0, 5.0)))))
    assert a.counters["estops"] == 1 and a.rejects.total == 4


def _two_drones():
    from services.common.scenario import parse_scenario

    return parse_scenario({"name": "two", "drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 5, 5]]},
                                                     {"start_enu_m": [10, 0, 0], "waypoints_enu_m": [[10, 5, 5]]}]})


def test_before_any_announce_every_vehicle_physics_simulates_is_watched_whatever_the_scenario_says():
    """The run physics simulates before an announce has physics' own --drones: safety started with a 2-drone
    --scenario on a 3-vehicle stack still watches all three (it went blind: every WorldState rejected)."""
    a = SafetyAdapter(RecordingSession(), SafetySettings(run="default", scenario=_two_drones()))
    a._ws_backlog.append(world_state("default", 1.0, [(0, (0, 0, 10), (0, 0, 0)), (1, (30, 0, 10), (0, 0, 0)),
                                                      (2, (60, 0, 10), (0, 0, 0))]))
    a._drain()
    assert a.metrics.samples == 1 and a.rejects.total == 0 and sorted(a._mavlink_in) == [0, 1, 2]
    feed(a, ("collision", keys.run_key("default", "world_collision"),
             codec.encode(CollisionEvent("default", 1.0, 2, "building_1", (60.0, 0.0, 5.0)))))
    assert a.counters["estops"] == 1


def test_the_heartbeats_of_an_autopilot_that_is_no_drone_of_the_run_are_not_watched():
    """A 2-drone run on a 3-vehicle stack: autopilot 2 binds to the run's keys and keeps its heartbeat; safety
    does not track it (it would report it stale when it stops) and counts it apart, not as a reject."""
    a = SafetyAdapter(RecordingSession(), SafetySettings(run="r0"))
    feed(a, ("announce", keys.run_announce_key(), codec.encode(RunAnnounce("r1", "running", _two_drones().to_json(),
                                                                           0.0))))
    feed(a, heartbeat("r1", uav=2), heartbeat("r1", uav=1))
    assert a.monitor.stale.known() == {1} and a.counters["heartbeats"] == 1
    assert a.counters["other_vehicle_mavlink"] == 1 and a.rejects.total == 0
