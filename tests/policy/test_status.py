"""The policy service's status queryable (``@ctl/policy/status``) on a local Zenoh session."""

import time

import pytest

from services.common import codec, keys
from services.common.messages import PolicyStatus, RunAnnounce
from services.common.scenario import parse_scenario
from services.common.zenoh_settings import ZenohSettings
from services.policy.service import PolicyService

SCENARIO = parse_scenario({"name": "two", "drones": [
    {"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 5, 5]]},
    {"start_enu_m": [10, 0, 0], "waypoints_enu_m": [[10, 5, 5]]}]})


def _ask(session, payload: bytes | None = None) -> PolicyStatus:
    replies = list(session.get(keys.ctl_key("policy", "status"), payload=payload, timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is not None, replies
    assert str(replies[0].ok.key_expr) == keys.ctl_key("policy", "status")
    return codec.decode(PolicyStatus, replies[0].ok.payload.to_bytes())


@pytest.fixture
def session():
    with ZenohSettings(mode="peer", connect=[], listen=[]).open() as s:
        yield s


def test_the_policy_answers_its_status_with_the_bound_run_and_its_reject_counters(session):
    svc = PolicyService(session)
    try:
        st = _ask(session)
        assert (st.run_id, st.rejects_total, st.rejects_by_key, st.progress, st.runs_finished) == ("", 0, {}, [], {})
        svc.handle_announce(RunAnnounce(run_id="r1", state="running", scenario_json=SCENARIO.to_json(), t_wall_s=0.0))
        out_key = keys.uav_key("r1", 1, "mavlink_out")
        session.put(out_key, b"\xfd\x09not mavlink at all")
        session.put(keys.run_announce_key(), b"\xc1")
        deadline = time.monotonic() + 5
        while (st := _ask(session)).rejects_total < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert st.rejects_by_key == {out_key: 1, keys.run_announce_key(): 1}, st
        assert st.run_id == "r1" and [(p.uav_id, p.phase) for p in st.progress] == [(0, "idle"), (1, "idle")]
        assert st.counters["frames_in"] == 1
        for payload in (b"\xc1\x00garbage", b"\x81\x01\x02", b""):  # a garbage query is answered all the same
            assert _ask(session, payload).run_id == "r1"
        svc.handle_announce(RunAnnounce(run_id="r1", state="stopped", scenario_json="", t_wall_s=1.0))
        st = _ask(session)
        assert (st.run_id, st.progress, st.counters, st.runs_finished) == ("", [], {}, {"r1": False})
    finally:
        svc.close()
    assert list(session.get(keys.ctl_key("policy", "status"), timeout=0.5)) == []  # undeclared


def test_the_policy_keeps_only_the_last_finished_runs(session):
    """``runs_finished`` does not grow with every run: the last MAX_FINISHED_RUNS are kept, as the status shows."""
    from services.common.messages import MAX_FINISHED_RUNS

    one = parse_scenario({"name": "one", "drones": [{"start_enu_m": [0, 0, 0], "waypoints_enu_m": [[0, 5, 5]]}]})
    svc = PolicyService(session)
    try:
        n = MAX_FINISHED_RUNS + 5
        for i in range(n):
            svc.handle_announce(RunAnnounce(run_id=f"r{i}", state="running", scenario_json=one.to_json(),
                                            t_wall_s=float(i)))
            svc.handle_announce(RunAnnounce(run_id=f"r{i}", state="stopped", scenario_json="", t_wall_s=i + 0.5))
        want = [(f"r{i}", False) for i in range(n - MAX_FINISHED_RUNS, n)]
        assert svc.runs_finished == want
        assert list(_ask(session).runs_finished.items()) == want
        svc.handle_announce(RunAnnounce(run_id=f"r{n - 1}", state="running", scenario_json=one.to_json(),
                                        t_wall_s=float(n)))
        assert svc.run_id is None  # a kept run is still known to be over
    finally:
        svc.close()
