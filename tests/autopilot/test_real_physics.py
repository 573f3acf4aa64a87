"""Slow: the autopilot flying the real physics server (lockstep): takeoff, offboard, return, land."""

from __future__ import annotations

import ast
import math
import re
import time
from pathlib import Path

import pytest

from services.common import codec, keys
from services.common.mavclient import ZenohMavClient
from services.common.mavlink import PX4_MAIN_OFFBOARD, mavlink
from services.common.messages import WorldState
from services.deploy.harness import local_stack

pytestmark = [pytest.mark.slow, pytest.mark.integration]
POS_ONLY = 0b110111111000


def test_given_real_physics_when_flying_a_mission_then_returns_lands_disarms_and_estimates_well(tmp_path):
    with local_stack(drones=1, clock="lockstep", work_dir=tmp_path, log_level="INFO") as st:
        client = ZenohMavClient(st.session, st.cfg.run, 0)
        last: dict = {}
        sub = st.session.declare_subscriber(
            keys.run_key(st.cfg.run, "world_state"),
            lambda s: last.__setitem__("ws", codec.decode(WorldState, s.payload.to_bytes())))
        try:
            deadline = time.monotonic() + 60
            while "ws" not in last and time.monotonic() < deadline:
                time.sleep(0.1)
            armed = False
            while not armed and time.monotonic() < deadline:
                mark = client.mark()
                client.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                ack = client.wait_message("COMMAND_ACK", 1.0, where=lambda m: m.command == 400, since=mark)
                armed = ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
                time.sleep(0.2)
            assert armed
            start = last["ws"].vehicles[0].pos_enu_m
            client.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 8.0)

            def sim_wait(seconds, every=None):
                t0 = last["ws"].t_sim_s
                while last["ws"].t_sim_s < t0 + seconds:
                    if every:
                        every()
                    client.wait_message("LOCAL_POSITION_NED", 5.0)

            sim_wait(8.0)
            assert abs(last["ws"].vehicles[0].pos_enu_m[2] - start[2] - 8.0) < 0.5

            def setpoint():  # 2 m east, 2 m up: stays in the start street
                client.send(mavlink.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY, 0.0, 2.0, -10.0, 0, 0, 0, 0, 0, 0, 0, 0))

            sim_wait(0.5, setpoint)
            client.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD, 0)
            sim_wait(8.0, setpoint)
            v = last["ws"].vehicles[0]
            assert math.dist(v.pos_enu_m, (start[0] + 2.0, start[1], start[2] + 10.0)) < 0.8
            client.command_long(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
            t0 = last["ws"].t_sim_s
            disarmed = False
            while not disarmed and last["ws"].t_sim_s < t0 + 120:
                hb = client.wait_message("HEARTBEAT", 5.0)
                disarmed = hb is not None and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert disarmed, "RTL never landed and disarmed"
            v = last["ws"].vehicles[0]
            assert math.hypot(v.pos_enu_m[0] - start[0], v.pos_enu_m[1] - start[1]) < 1.5
            assert not v.collided
        finally:
            sub.undeclare()
            client.close()
    text = next(Path(tmp_path, "logs").glob("autopilot-0*")).read_text()
    m = re.search(r"estimator vs ground truth \(HIL_STATE_QUATERNION\): (\{.*\})", text)
    assert m, "no estimator diagnostics in the autopilot log"
    diag = ast.literal_eval(m.group(1))
    assert diag["samples"] > 1000
    assert diag["att_rms_deg"] < 1.5 and diag["pos_max_m"] < 1.0 and diag["vel_rms_mps"] < 0.2
