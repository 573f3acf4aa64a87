"""The autopilot adapter's status queryable (``@ctl/autopilot/<id>/status``) on a local Zenoh session."""

import time

import pytest
import zenoh

from services.autopilot.adapter import AutopilotAdapter, AutopilotSettings
from services.common import codec, keys
from services.common.messages import AutopilotStatus, EstopCommand
from services.common.zenoh_settings import ZenohSettings
from tests.autopilot.test_mavlink_iface import sensor


def _ask(session, key: str, payload: bytes | None = None) -> list[tuple[AutopilotStatus, str]]:
    replies = list(session.get(key, payload=payload, target=zenoh.QueryTarget.ALL, timeout=5.0))
    assert all(r.ok is not None for r in replies), [r.err.payload.to_bytes() for r in replies if r.ok is None]
    got = [(codec.decode(AutopilotStatus, r.ok.payload.to_bytes()), str(r.ok.key_expr)) for r in replies]
    return sorted(got, key=lambda g: g[0].uav_id)


@pytest.fixture
def session():
    with ZenohSettings(mode="peer", connect=[], listen=[]).open() as s:
        yield s


def test_every_autopilot_answers_a_wildcard_status_query_with_its_counters_and_rejects(session):
    aps = [AutopilotAdapter(session, AutopilotSettings(vehicle_id=i, udp=False, run="st")) for i in (0, 3)]
    for a in aps:
        a.start()
    try:
        every = keys.ctl_vehicle_wildcard("autopilot", "status")
        got = _ask(session, every)
        assert [(st.uav_id, key) for st, key in got] == [(i, keys.ctl_vehicle_key("autopilot", i, "status"))
                                                         for i in (0, 3)]
        st0 = got[0][0]
        assert (st0.run_id, st0.steps, st0.rejects_total, st0.rejects_by_key, st0.mode, st0.armed) == \
            ("st", 0, 0, {}, "disarmed", False)

        # vehicle 0 steps, then gets garbage on its sensor key and a malformed e-stop
        sensor_key, estop_key = keys.uav_key("st", 0, "sim_sensor"), keys.run_key("st", "safety_estop")
        for k in range(5):
            session.put(sensor_key, sensor(1_000_000 + 4000 * k))
        session.put(sensor_key, b"\xfdgarbage")
        session.put(estop_key, codec.encode(EstopCommand(run_id="st", request_id="x", t_wall_s=0.0, behaviour="fly")))
        deadline = time.monotonic() + 5
        while True:
            (st0, _), = _ask(session, keys.ctl_vehicle_key("autopilot", 0, "status"))
            if st0.rejects_total == 2 and st0.steps == 5 or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        assert st0.rejects_by_key == {sensor_key: 1, estop_key: 1} and st0.steps == 5, st0
        assert st0.sim_payloads == 6 and st0.link_counts["hil_sensor"] == 5 and st0.t_sim_s == pytest.approx(1.016)
        (st3, _), = _ask(session, keys.ctl_vehicle_key("autopilot", 3, "status"))
        assert st3.rejects_by_key == {estop_key: 1} and st3.steps == 0  # the e-stop key is the run's: both saw it

        # a query with a garbage payload is answered all the same
        for payload in (b"\xc1\x00garbage", b"\x81\x01\x02", b""):
            assert [st.uav_id for st, _ in _ask(session, every, payload)] == [0, 3]
    finally:
        for a in aps:
            a.close()
    # closed: the queryables are undeclared
    assert list(session.get(keys.ctl_vehicle_wildcard("autopilot", "status"), timeout=0.5)) == []
