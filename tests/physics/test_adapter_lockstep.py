"""The lockstep claim/step logic of the physics adapter, driven directly (an in-process Zenoh session
with no endpoints: puts go nowhere, which is all these tests need)."""

import struct
import threading

import pytest

from services.common.zenoh_settings import ZenohSettings
from services.physics import adapter, hil, runspec, world as w


@pytest.fixture
def phys():
    session = ZenohSettings(mode="peer", connect=[], listen=[]).open()
    a = adapter.PhysicsAdapter(session, adapter.PhysicsSettings(drones=2), w.generate())
    run = a._begin_run(runspec.default_spec("t", w.generate(), 2, "lockstep", 0))
    with a._cv:
        a._run = run
        run.started = True
        for lk in run.links:
            lk.alive = True
    a._prepare_step(run, run.core.time_usec)
    yield a, run
    a.close()
    session.close()


def _answer_all(a, run):
    cmd = hil.ActuatorCommand(run.awaiting_usec, (0.6, 0.6, 0.6, 0.6), True, True)
    with a._cv:
        for lk in run.links:
            lk.answered, lk.step_cmd = True, cmd


def test_one_claim_per_step_and_none_while_paused_or_a_command_waits(phys):
    a, run = phys
    _answer_all(a, run)
    with a._cv:
        a.paused = True
        assert not a._claim(run)
        a.paused = False
        a._commands.append(("stop", None, threading.Event(), {}))
        assert not a._claim(run)
        a._commands.clear()
        assert a._claim(run)
        assert not a._claim(run)  # the same step is never claimed twice
    t0 = run.awaiting_usec
    a._advance(run)
    assert run.core.step_count == 1 and run.awaiting_usec == t0 + 4000
    with a._cv:
        assert not a._claim(run)  # nobody answered the new step yet


def test_stale_frames_are_not_sent_after_a_newer_step(phys):
    a, run = phys
    sent = []

    class Pub:
        def put(self, data):
            sent.append(data)

    t_old = run.awaiting_usec
    _answer_all(a, run)
    with a._cv:
        assert a._claim(run)
    a._advance(run)  # a callback stepped: t_old is no longer pending
    run.sensor_pubs = [Pub() for _ in run.sensor_pubs]  # a note of what is put from here on
    a._put_pending(run, t_old, [1])
    assert sent == []
    a._put_pending(run, run.awaiting_usec, [1])
    assert sent == [run.pending[1]] and run.pending[1] != run.pending[0]


def test_a_step_that_fails_in_a_callback_stops_the_main_loop_loudly(phys, monkeypatch):
    a, run = phys
    _answer_all(a, run)

    def boom():
        raise ValueError("pybullet went away")

    monkeypatch.setattr(run.core, "advance", boom)
    with a._cv:
        assert a._claim(run)
    a._advance(run)  # as a Zenoh callback thread would: it must not raise there, nor stall silently
    assert isinstance(a._fault, ValueError)
    with pytest.raises(RuntimeError, match="failed in a Zenoh callback"):
        a._lockstep_once(run, threading.Event())


def _wait_for(cond, timeout_s=10.0):
    import time
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def test_the_last_reply_steps_and_the_pipelined_step_is_core_step_to_the_bit(phys):
    """Lockstep over the adapter's own Zenoh session: the first reply only waits, the last one steps; the
    step puts each vehicle's frame as soon as it is computed, and its states are one core.step()'s."""
    from services.common import keys
    from services.common.mavlink import MavEndpoint
    from services.physics.core import PhysicsCore

    a, run = phys
    cmds = [(0.7, 0.69, 0.71, 0.7), (0.55, 0.56, 0.55, 0.54)]
    put = a.session.put  # the adapter's own session: Zenoh delivers these to its wildcard subscriber
    put(keys.uav_key("t", 0, "sim_actuator"), hil.pack_actuator(hil.HilPacker(1), 0, cmds[0]))
    _wait_for(lambda: run.links[0].answered)
    assert run.core.step_count == 0 and run.awaiting_usec == 0
    put(keys.uav_key("t", 1, "sim_actuator"), hil.pack_actuator(hil.HilPacker(2), 0, cmds[1]))
    _wait_for(lambda: run.awaiting_usec == 4000 and set(run.pending) == {0, 1})
    assert run.core.step_count == 1 and not any(lk.answered for lk in run.links)
    spec = run.spec
    with PhysicsCore(run.core.world, spec.starts, run.core.config, wind_enu_mps=spec.wind_enu_mps) as ref:
        for i, m in enumerate(cmds):
            ref.set_motor_commands(i, struct.unpack("<4f", struct.pack("<4f", *m)))  # as HIL floats carry them
        ref.step()
        for d, r in zip(run.core.drones, ref.drones):
            for name in ("pos", "vel", "quat", "imu", "motor", "mag", "baro", "gps", "ranges"):
                assert getattr(d, name) == getattr(r, name), name
        # the frame put for vehicle 1 carries the new step's IMU reading
        sensor = next(m for m in MavEndpoint(0, 0).parse(run.pending[1]) if m.get_type() == "HIL_SENSOR")
        imu = struct.unpack("<3f", struct.pack("<3f", *ref.drones[1].imu[:3]))
        assert sensor.time_usec == 4000 and (sensor.xacc, sensor.yacc, sensor.zacc) == imu


def test_each_vehicle_frame_is_put_as_soon_as_it_is_computed_and_contacts_after_the_puts(phys, monkeypatch):
    a, run = phys
    order = []
    core = run.core
    for name in ("finish_drone", "end_step"):
        real = getattr(core, name)
        monkeypatch.setattr(core, name, lambda *args, _r=real, _n=name: (order.append((_n, *args)), _r(*args))[1])

    class Recording:  # the real publisher, and a note of each put
        def __init__(self, i, pub):
            self.i, self.pub = i, pub

        def put(self, data):
            order.append(("put", self.i))
            self.pub.put(data)

    run.sensor_pubs = [Recording(i, p) for i, p in enumerate(run.sensor_pubs)]
    _answer_all(a, run)
    with a._cv:
        assert a._claim(run)
    a._advance(run)
    assert order == [("finish_drone", 0), ("put", 0), ("finish_drone", 1), ("put", 1), ("end_step",)]


def test_a_reply_to_another_step_answers_nothing(phys):
    from services.common import keys

    a, run = phys
    a.session.put(keys.uav_key("t", 0, "sim_actuator"), hil.pack_actuator(hil.HilPacker(1), 8000, (0.7,) * 4))
    _wait_for(lambda: run.links[0].replies == 1)
    assert not run.links[0].answered and run.core.step_count == 0


@pytest.fixture
def realtime(request):
    session = ZenohSettings(mode="peer", connect=[], listen=[]).open()
    a = adapter.PhysicsAdapter(session, adapter.PhysicsSettings(drones=2, realtime_drain=request.param), w.generate())
    run = a._begin_run(runspec.default_spec("t", w.generate(), 2, "realtime", 0))
    with a._cv:
        a._run = run
    yield a, run, session
    a.close()
    session.close()


@pytest.mark.parametrize("realtime", [True], indirect=True)
def test_realtime_drains_actuator_replies_right_before_a_step(realtime):
    """Real time with the FIFO: replies wait in Zenoh's channel until the main thread steps, then every
    one is handled (the latest command held, a bad payload or a stranger's key rejected and counted)."""
    from services.common import keys

    a, run, session = realtime
    assert run.act_fifo is not None
    put = session.put  # the same session: Zenoh delivers these to its own subscriber
    put(keys.uav_key("t", 1, "sim_actuator"), hil.pack_actuator(hil.HilPacker(2), 0, (0.25,) * 4))
    put(keys.uav_key("t", 1, "sim_actuator"), hil.pack_actuator(hil.HilPacker(2), 0, (0.75,) * 4))
    put(keys.uav_key("t", 0, "sim_actuator"), b"\xfd garbage")
    put(keys.uav_key("t", 7, "sim_actuator"), hil.pack_actuator(hil.HilPacker(8), 0, (0.5,) * 4))
    assert run.links[1].latest is None and a.rejects.total == 0  # nothing is handled before the step
    a._realtime_once(run, threading.Event())
    assert run.links[1].alive and run.links[1].latest.motors == (0.75,) * 4 and run.links[1].replies == 2
    assert not run.links[0].alive and a.rejects.total == 2
    assert set(a.rejects.by_key) == {keys.uav_key("t", 0, "sim_actuator"), keys.uav_key("t", 7, "sim_actuator")}
    assert run.core.step_count == 1 and run.core.drones[1].cmd == pytest.approx((0.75,) * 4)
    assert a._drain_actuators(run) == 0  # all taken


@pytest.mark.parametrize("realtime", [True], indirect=True)
def test_realtime_main_thread_survives_any_actuator_payload(realtime, monkeypatch):
    """The main thread parses the drained replies: a longer (newer-dialect) frame is a command, and an error
    nobody foresaw inside the parser is a counted reject, never the end of the main loop."""
    from services.common import keys

    a, run, session = realtime
    key = keys.uav_key("t", 1, "sim_actuator")
    session.put(key, _longer_actuator_frame(1, 0, (0.4,) * 4))
    a._realtime_once(run, threading.Event())
    assert run.links[1].latest.motors == pytest.approx((0.4,) * 4) and a.rejects.total == 0

    def boom(*_args):
        raise RuntimeError("unforeseen")

    monkeypatch.setattr(hil, "_command", boom)
    session.put(key, hil.pack_actuator(hil.HilPacker(2), 4000, (0.5,) * 4))
    a._realtime_once(run, threading.Event())  # drains (and parses) before it waits for the next deadline
    assert a.rejects.total == 1 and a.rejects.by_key == {key: 1}


@pytest.mark.parametrize("realtime", [False], indirect=True)
def test_realtime_callbacks_variant_has_no_fifo(realtime):
    a, run, _session = realtime
    assert run.act_fifo is None and a._drain_actuators(run) == 0


def _longer_actuator_frame(uav, time_usec, motors):
    """HIL_ACTUATOR_CONTROLS with one payload byte past the known fields (a newer dialect's extension)."""
    act = hil._ACT
    payload = act.unpacker.pack(time_usec, hil.FLAG_LOCKSTEP, *motors, *([0.0] * 12), hil.ARMED) + b"\x07"
    return hil.HilPacker(uav + 1, 1).frame(act.id, act.crc_extra, payload)


def _sample(key, data):
    import types
    return types.SimpleNamespace(key_expr=key, payload=types.SimpleNamespace(to_bytes=lambda: data))


def test_a_longer_actuator_payload_answers_the_step_in_the_callback(phys):
    from services.common import keys

    a, run = phys
    a._on_actuator(run, 0, _sample(keys.uav_key("t", 0, "sim_actuator"),
                                   _longer_actuator_frame(0, run.awaiting_usec, (0.6,) * 4)))
    assert run.links[0].answered and run.links[0].step_cmd.motors == pytest.approx((0.6,) * 4)
    assert a.rejects.total == 0


@pytest.mark.parametrize("instance", ["-1", "01", "0_1", "1_0", "00"])
def test_a_liveliness_token_that_is_no_canonical_vehicle_id_is_ignored(phys, instance):
    """Only ``@live/autopilot/<str(id)>`` is vehicle ``id``'s autopilot: "-1" is not the last vehicle, "01" not 1."""
    import types

    import zenoh

    from services.common import keys

    a, run = phys
    key = f"{keys.PREFIX}/@live/autopilot/{instance}"
    a._on_token(types.SimpleNamespace(key_expr=key, kind=zenoh.SampleKind.PUT))
    assert a._tokens == set()
    a._on_token(types.SimpleNamespace(key_expr=key, kind=zenoh.SampleKind.DELETE))
    assert [lk.alive for lk in run.links] == [True, True] and not any(lk.token_gone for lk in run.links)
    a._on_token(types.SimpleNamespace(key_expr=keys.liveliness_key("autopilot", "1"), kind=zenoh.SampleKind.DELETE))
    assert [lk.alive for lk in run.links] == [True, False] and run.links[1].token_gone  # a real one counts


def test_a_state_gone_bad_is_logged_once_and_its_frames_still_go_out(phys, caplog):
    import math

    from services.common.mavlink import MavEndpoint

    a, run = phys
    d = run.core.drones[0]
    d.pos, d.vel, d.gps = (math.nan,) * 3, (math.nan,) * 3, (math.nan,) * 6
    with caplog.at_level("ERROR", logger="skylane.physics"):
        frames = [a._sensor_payload(run, 0, run.core.time_usec) for _ in range(2)]
    assert [r.getMessage() for r in caplog.records if "not finite" in r.getMessage()] == \
        [f"run t: vehicle 0's state is not finite at t=0.000 s (pos {d.pos})"]
    kinds = [m.get_type() for m in MavEndpoint(0, 0).parse(frames[1])]
    assert kinds[:3] == ["HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"]


def test_the_rtf_falls_to_zero_when_nothing_steps_any_more(phys):
    a, run = phys
    run.rtf_hist.extend([(100.0, 0.0), (101.0, 10.0)])  # 10x over the last second
    assert a._rtf(run, now=101.1) == pytest.approx(10.0)
    assert a._rtf(run, now=104.0) == 0.0  # stalled (every vehicle lost): not the last rate it had


def test_a_slow_run_that_still_steps_reads_its_rate_not_zero(phys):
    """0.005x: a telemetry step (every 20 ms of sim) only every 4 s of wall time, a physics step every 0.8 s."""
    a, run = phys
    run.rtf_hist.extend([(100.0, 0.0), (104.0, 0.02)])
    run.core.step_count = 6  # 24 ms of sim: the steps after the last telemetry step
    run.last_step_wall = 107.4
    assert a._rtf(run, now=108.0) == pytest.approx(0.024 / 8.0)
    assert a._rtf(run, now=109.5) == 0.0  # and once it stops stepping, it is stalled


def test_a_vehicle_vehicle_contact_counts_once_in_the_run_though_each_vehicle_gets_its_event(phys):
    from services.physics.core import Contact
    a, run = phys
    a._after_step(run, [Contact(0, "uav_1", (0.0, 0.0, 5.0), 1), Contact(1, "uav_0", (0.0, 0.0, 5.0), 0),
                        Contact(0, "building_3", (1.0, 0.0, 5.0))])
    assert run.collisions == 2


def test_wait_for_holds_the_first_run_only_so_a_dead_autopilot_cannot_stall_later_runs():
    session = ZenohSettings(mode="peer", connect=[], listen=[]).open()
    a = adapter.PhysicsAdapter(session, adapter.PhysicsSettings(drones=2, wait_for=2), w.generate())
    try:
        first = a._begin_run(runspec.default_spec("t1", w.generate(), 2, "lockstep", 0))
        with a._cv:
            first.links[0].alive = True
            assert a._waiting(first)  # the second autopilot is not up yet
            first.links[1].alive = True
            assert not a._waiting(first) and first.started
        a._end_run(first)
        second = a._begin_run(runspec.default_spec("t2", w.generate(), 2, "lockstep", 0))
        with a._cv:
            second.links[0].alive = True  # autopilot 1 died meanwhile
            assert not a._waiting(second)
            second.links[0].alive = False
            assert a._waiting(second)  # nobody live: no step
    finally:
        a.close()
        session.close()


def test_an_infinite_state_still_gets_its_frames_out(phys):
    """HIL_STATE_QUATERNION's lat/lon of an infinite position raised a math domain error in the step."""
    import math

    from services.common.mavlink import MavEndpoint

    a, run = phys
    d = run.core.drones[0]
    d.pos, d.vel, d.gps = (math.inf,) * 3, (math.inf,) * 3, (math.inf,) * 6
    kinds = [m.get_type() for m in MavEndpoint(0, 0).parse(a._sensor_payload(run, 0, run.core.time_usec))]
    assert kinds[:3] == ["HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"]


@pytest.mark.parametrize("realtime", [True], indirect=True)
def test_realtime_a_stall_of_physics_itself_does_not_declare_every_autopilot_lost(realtime):
    """The autopilots answer sensor frames: while physics stalls (a loaded host, a long GC) none is sent,
    so none is answered. After the stall the clock is re-based; the silence is physics' own, and each
    vehicle must keep its latest command (the others' timeouts start again), not have its motors cut."""
    import time

    a, run, _session = realtime
    cmd = hil.ActuatorCommand(0, (0.6,) * 4, True, False)
    stall = 3 * a.s.lockstep_timeout_s
    now = time.monotonic()
    with a._cv:
        for lk in run.links:
            lk.alive, lk.latest, lk.since_wall, lk.last_wall = True, cmd, now - stall, now - stall
        run.rt_base_wall = now - stall  # the last step was due `stall` s ago
    a._realtime_once(run, threading.Event())
    assert run.core.step_count == 1
    assert [lk.alive for lk in run.links] == [True, True]
    assert run.core.drones[0].cmd == pytest.approx([0.6] * 4)
    with a._cv:  # a vehicle that stays silent after the stall is lost one timeout later, as ever
        for lk in run.links:
            lk.since_wall -= a.s.lockstep_timeout_s + 0.01
    a._realtime_once(run, threading.Event())
    while run.core.step_count < 2:
        a._realtime_once(run, threading.Event())
    assert [lk.alive for lk in run.links] == [False, False]


class _Query:
    """A control request as the adapter reads it: key, payload, and the replies it gets."""

    def __init__(self, verb, raw):
        import types

        from services.common import keys

        self.key_expr = keys.ctl_key("physics", verb)
        self.payload = types.SimpleNamespace(to_bytes=lambda: raw)
        self.replies = []

    def reply(self, key, data):
        self.replies.append(data)


@pytest.mark.parametrize("verb", ["stop", "pause", "start"])
@pytest.mark.parametrize("raw", [b"\xc0", b"\x92\x01\x02", b"\xa4stop", b"\x07", b"\xc1"],
                         ids=["nil", "list", "string", "int", "not-msgpack"])
def test_a_control_request_whose_payload_is_no_map_is_refused_counted_and_changes_nothing(phys, verb, raw):
    from services.common import codec, messages

    a, run = phys
    q = _Query(verb, raw)
    t = threading.Thread(target=a._on_query, args=(verb, q))
    t.start()
    while t.is_alive():  # the main thread's part of a stop or a start
        a._handle_commands()
        t.join(0.01)
    reply = codec.decode(messages.PhysicsReply, q.replies[0])
    assert not reply.ok and ("payload must be a map" in reply.error or "payload is not msgpack" in reply.error)
    assert a._run is run and not a.paused
    assert a.rejects.by_key == {str(q.key_expr): 1}


@pytest.mark.parametrize("over", [{"behaviour": "fly"}, {"run_id": "x" * 65}, {"uav_ids": [2**64 - 1]}])
def test_an_estop_that_is_no_estop_is_rejected_and_does_not_pause(phys, over):
    import types

    import msgpack

    from services.common import codec, keys, messages

    a, run = phys
    key = keys.run_key("t", "safety_estop")
    wire = {**msgpack.unpackb(codec.encode(messages.EstopCommand("t", "req", 0.0))), **over}
    a._on_estop(run, types.SimpleNamespace(key_expr=key, payload=types.SimpleNamespace(
        to_bytes=lambda: msgpack.packb(wire))))
    assert not a.paused and a.rejects.by_key == {key: 1}


def test_an_estop_for_another_run_on_this_runs_key_is_rejected_and_does_not_pause(phys):
    from services.common import codec, keys, messages

    a, run = phys
    key = keys.run_key("t", "safety_estop")
    a._on_estop(run, _sample(key, codec.encode(messages.EstopCommand("other", "req", 0.0))))
    assert not a.paused and a.rejects.by_key == {key: 1}
    a._on_estop(run, _sample(key, codec.encode(messages.EstopCommand("t", "req", 0.0))))
    assert a.paused and a.rejects.total == 1


@pytest.mark.parametrize("verb", ["pause", "resume"])
def test_a_pause_or_resume_naming_another_run_is_refused_counted_and_changes_nothing(phys, verb):
    import msgpack

    from services.common import codec, messages

    a, run = phys
    a.paused = verb == "resume"
    q = _Query(verb, msgpack.packb({"run_id": "other"}))
    a._on_query(verb, q)
    reply = codec.decode(messages.PhysicsReply, q.replies[0])
    assert not reply.ok and "'other' is not the current run 't'" in reply.error
    assert a.paused is (verb == "resume") and a.rejects.by_key == {str(q.key_expr): 1}
    for raw in (msgpack.packb({"run_id": "t"}), msgpack.packb({}), b""):  # its own run, or no run named
        q = _Query(verb, raw)
        a._on_query(verb, q)
        assert codec.decode(messages.PhysicsReply, q.replies[0]).ok and a.paused is (verb == "pause")
        a.paused = verb == "resume"
    assert a.rejects.total == 1
