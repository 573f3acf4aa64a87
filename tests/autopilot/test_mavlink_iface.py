"""MAVLink interface: lockstep replies, PX4 heartbeat/modes, command ACKs, offboard rules, type_mask, targeting."""

from __future__ import annotations

import math

import pytest

from services.autopilot import fastmav
from services.autopilot.commander import State
from services.autopilot.core import Autopilot
from services.autopilot.mavlink_iface import MavlinkInterface, setpoint_from_mavlink
from services.common import mavlink as mavdefs
from services.common.mavlink import MavEndpoint, TextAssembler, mavlink
from services.common.vehicle import GRAVITY_MPS2

SIM = MavEndpoint(0, 0)
GCS = MavEndpoint(255, 190)
LAT, LON = mavdefs.gps_from_ned(3.0, 4.0)


def sensor(t_us: int) -> bytes:
    m = mavdefs.WORLD_MAG_NED_GAUSS
    return SIM.pack(mavlink.MAVLink_hil_sensor_message(
        t_us, 0.0, 0.0, -GRAVITY_MPS2, 0.0, 0.0, 0.0, m[0], m[1], m[2], 955.0, 0.0, 500.0, 15.0, 0x1FFF, 0))


def gps(t_us: int) -> bytes:
    return SIM.pack(mavlink.MAVLink_hil_gps_message(
        t_us, 3, int(LAT * 1e7), int(LON * 1e7), 490_000, 30, 50, 0, 0, 0, 0, 65535, 12))


def whole_text(msgs) -> str:
    """The STATUSTEXTs of ``msgs`` put back together (chunked when longer than 50 bytes)."""
    asm = TextAssembler()
    return " | ".join(t for t in (asm.feed(m) for m in msgs if m.get_type() == "STATUSTEXT") if t is not None)


class Rig:
    def __init__(self, vehicle_id: int = 0):
        self.ap = Autopilot()
        self.mi = MavlinkInterface(self.ap, vehicle_id)
        self.t = 1_000_000
        self.tele: list = []

    def run(self, seconds: float) -> list:
        """Lockstep for ``seconds`` of sim time; returns the actuator replies (parsed)."""
        replies = []
        for _ in range(int(seconds * 250)):
            data = sensor(self.t) + (gps(self.t) if (self.t // 4000) % 25 == 0 else b"")
            rep, tele, err = self.mi.handle_sim(data)
            assert err is None
            replies += rep
            self.tele += tele
            self.t += 4000
        return replies

    def send(self, msg) -> list:
        return GCS.parse(b"".join(self.mi.handle_mavlink(GCS.pack(msg))))

    def command(self, cmd: int, *params, target=1):
        p = list(params) + [0.0] * (7 - len(params))
        out = self.send(mavlink.MAVLink_command_long_message(target, 1, cmd, 0, *p))
        acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
        return acks[0] if acks else None

    def telemetry(self, kind: str) -> list:
        return [m for m in GCS.parse(b"".join(self.tele)) if m.get_type() == kind]


def sp_msg(type_mask: int, x=1.0, y=2.0, z=-5.0, vx=0.5, vy=0.0, vz=0.0, yaw=0.3, target=1,
           frame=mavlink.MAV_FRAME_LOCAL_NED, t=0):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        t, target, 1, frame, type_mask, x, y, z, vx, vy, vz, 0.0, 0.0, 0.0, yaw, 0.0)


POS_ONLY = 0b110111111000  # PX4 docs: position setpoint, yaw and yaw rate ignored
VEL_ONLY = 0b110111000111


def test_given_hil_sensor_when_handled_then_one_reply_with_same_time_usec_and_zero_when_disarmed():
    r = Rig()
    rx = MavEndpoint(1, 1)
    for k in range(10):
        rep, _, err = r.mi.handle_sim(sensor(5_000_000 + 4000 * k) + gps(5_000_000 + 4000 * k))
        (m,) = rx.parse(rep[0])
        assert m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == 5_000_000 + 4000 * k
        assert list(m.controls) == [0.0] * 16 and m.flags == 1
        assert m.get_srcSystem() == 1


def test_given_two_hil_sensors_in_one_payload_when_handled_then_two_replies():
    r = Rig()
    rep, _, _ = r.mi.handle_sim(sensor(1000) + sensor(5000))
    assert [m.time_usec for m in (MavEndpoint(1).parse(x)[0] for x in rep)] == [1000, 5000]


@pytest.mark.parametrize("payload", [b"", b"\xfd\x01", b"garbage", sensor(1000)[:-1], sensor(1000)[:5] + b"x" + sensor(1000)[6:]])
def test_given_malformed_sim_payload_when_handled_then_rejected_with_reason(payload):
    r = Rig()
    rep, tele, err = r.mi.handle_sim(payload)
    assert rep == [] and (err is not None or payload == b"")


def test_given_stream_when_running_then_px4_heartbeat_and_telemetry_at_sim_rates(rig):
    rig.tele.clear()
    rig.run(2.0)
    hb = rig.telemetry("HEARTBEAT")
    assert len(hb) == 2
    assert hb[0].autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb[0].type == mavlink.MAV_TYPE_QUADROTOR
    assert hb[0].base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb[0].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert mavdefs.px4_mode_parts(hb[0].custom_mode) == (mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_LOITER)
    for kind, hz in (("ATTITUDE", 50), ("LOCAL_POSITION_NED", 30), ("GLOBAL_POSITION_INT", 10),
                     ("SYS_STATUS", 2), ("EXTENDED_SYS_STATE", 5), ("GPS_RAW_INT", 5), ("HOME_POSITION", 0.5)):
        n = len(rig.telemetry(kind))
        assert abs(n - 2 * hz) <= 1, (kind, n)
    ss = rig.telemetry("SYS_STATUS")[-1]
    assert ss.battery_remaining == 100 and ss.voltage_battery > 16000
    assert rig.telemetry("EXTENDED_SYS_STATE")[-1].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    raw = rig.telemetry("GPS_RAW_INT")[-1]
    assert raw.fix_type == 3 and raw.satellites_visible == 12 and raw.lat == int(LAT * 1e7)
    g = rig.telemetry("GLOBAL_POSITION_INT")[-1]
    assert g.lat == pytest.approx(LAT * 1e7, abs=30) and g.lon == pytest.approx(LON * 1e7, abs=30)
    lp = rig.telemetry("LOCAL_POSITION_NED")[-1]
    assert abs(lp.x) < 0.2 and abs(lp.y) < 0.2  # origin = first fix (own start point)


def test_given_converged_when_arm_command_then_accepted_and_heartbeat_armed(rig):
    ack = rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert ack.target_system == 255 and ack.target_component == 190
    hb = MavEndpoint(1).parse(rig.mi.heartbeat())[0]
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mavlink.MAV_STATE_ACTIVE
    (m,) = MavEndpoint(1).parse(rig.run(0.004)[0])
    assert m.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and all(c > 0 for c in m.controls[:4])
    ack = rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and rig.ap.cmd.state is State.DISARMED


def test_given_not_converged_when_arm_then_temporarily_rejected_and_force_magic_accepted():
    r = Rig()
    r.run(0.1)
    ack = r.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    ack = r.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and r.ap.cmd.armed


def test_given_flying_when_disarm_then_denied_and_force_accepted(rig):
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    rig.ap.land.landed = False  # as if airborne
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0).result == mavlink.MAV_RESULT_ACCEPTED


def test_given_armed_when_takeoff_with_amsl_altitude_then_climbs_to_it(rig):
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    home = rig.ap.home_amsl_m
    ack = rig.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), home + 7.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.ap.cmd.state is State.TAKEOFF and rig.ap.cmd.takeoff_alt_m == pytest.approx(7.0)
    hb = MavEndpoint(1).parse(rig.mi.heartbeat())[0]
    assert mavdefs.px4_mode_parts(hb.custom_mode) == (mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_TAKEOFF)
    # a small value is taken as metres above home; NaN uses MIS_TAKEOFF_ALT
    rig.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 12.0)
    assert rig.ap.cmd.takeoff_alt_m == pytest.approx(12.0)
    rig.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, float("nan"))
    assert rig.ap.cmd.takeoff_alt_m == pytest.approx(rig.ap.p.MIS_TAKEOFF_ALT)


def test_given_disarmed_when_takeoff_land_rtl_then_temporarily_rejected_as_px4(rig):
    nan = float("nan")  # takeoff at the default altitude (0 m would be refused as out of range: DENIED)
    for cmd in (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH):
        assert rig.command(cmd, 0, 0, 0, nan, nan, nan, nan).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, 5000.0).result == mavlink.MAV_RESULT_DENIED


def test_given_unknown_command_when_received_then_unsupported(rig):
    assert rig.command(mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500).result == mavlink.MAV_RESULT_UNSUPPORTED


def _offboard_mode_cmd(rig):
    return rig.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                       mavdefs.PX4_MAIN_OFFBOARD, 0)


def test_given_no_setpoint_stream_when_offboard_requested_then_denied(rig):
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert _offboard_mode_cmd(rig).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.ap.cmd.state is State.IDLE


def test_given_setpoint_stream_when_offboard_requested_then_accepted_and_heartbeat_offboard(rig):
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    for _ in range(5):  # 5 setpoints over 0.4 s sim: > 2 Hz
        out = rig.send(sp_msg(POS_ONLY, z=-3.0))
        assert [m.get_type() for m in out] == ["POSITION_TARGET_LOCAL_NED"]
        rig.run(0.1)
    assert _offboard_mode_cmd(rig).result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.ap.cmd.state is State.OFFBOARD
    hb = MavEndpoint(1).parse(rig.mi.heartbeat())[0]
    assert mavdefs.px4_mode_parts(hb.custom_mode)[0] == mavdefs.PX4_MAIN_OFFBOARD
    # SET_MODE (the other way in) also works, to hold
    out = rig.send(mavlink.MAVLink_set_mode_message(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                    mavdefs.px4_custom_mode(mavdefs.PX4_MAIN_AUTO, mavdefs.PX4_SUB_AUTO_LOITER)))
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [mavlink.MAV_RESULT_ACCEPTED]
    assert rig.ap.cmd.state is State.IDLE  # hold on the ground is idle


def test_given_setpoint_when_applied_then_echoed_at_once_with_the_applied_fields(rig):
    out = rig.send(sp_msg(POS_ONLY, x=4.0, y=-2.0, z=-6.0))
    (echo,) = out
    assert echo.get_type() == "POSITION_TARGET_LOCAL_NED"
    assert (echo.x, echo.y, echo.z) == (4.0, -2.0, -6.0) and echo.type_mask == POS_ONLY
    assert math.isnan(echo.vx) and echo.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED


@pytest.mark.parametrize("mask, pos_set, vel_set, yaw_set", [
    (POS_ONLY, True, False, False),
    (VEL_ONLY, False, True, False),
    (0b100111000000, True, True, True),  # pos + vel + yaw
    (0b010111111000 | 1024, True, False, False),  # yaw ignored, yaw rate given
])
def test_given_type_mask_when_setpoint_parsed_then_ignored_fields_are_nan(mask, pos_set, vel_set, yaw_set):
    sp = setpoint_from_mavlink(sp_msg(mask))
    assert all((v == v) == pos_set for v in sp.pos)
    assert all((v == v) == vel_set for v in sp.vel)
    assert all(v != v for v in sp.acc)
    assert (sp.yaw == sp.yaw) == yaw_set


FORCE_WITH_ACC = (POS_ONLY & ~0b111000000) | 512  # position + acceleration, the FORCE bit set


def test_given_force_bit_when_setpoint_received_then_rejected_not_applied(rig):
    out = rig.send(sp_msg(FORCE_WITH_ACC))
    assert {m.get_type() for m in out} == {"STATUSTEXT"}  # its reason, in chunks if longer than 50 bytes
    assert "force" in whole_text(out)
    assert rig.mi.counts["setpoints_rejected"] == 1 and rig.ap.cmd.last_sp_us < 0


@pytest.mark.parametrize("mask", [0b0000111111111000, 0b0000111111000111])  # 4088, 4039: FORCE bit, no acceleration
def test_given_force_bit_with_accelerations_ignored_when_setpoint_received_then_applied_as_px4(rig, mask):
    """PX4 refuses the FORCE bit only with an acceleration given (ocm.acceleration && FORCE_SET): the
    widespread position (4088) and velocity (4039) masks of dronekit/MAVROS examples set it."""
    out = rig.send(sp_msg(mask))
    assert [m.get_type() for m in out] == ["POSITION_TARGET_LOCAL_NED"]
    assert rig.mi.counts["setpoints_rejected"] == 0 and rig.ap.cmd.last_sp_us == rig.ap.now_us
    sp = rig.ap.offboard_sp
    assert all(v != v for v in sp.acc)
    assert (sp.pos == (1.0, 2.0, -5.0)) if mask == 4088 else (sp.vel == (0.5, 0.0, 0.0))


@pytest.mark.parametrize("msg", [
    sp_msg(POS_ONLY, x=float("inf")),
    sp_msg(VEL_ONLY, vx=30.0),
    sp_msg(POS_ONLY, x=1e7),
    sp_msg(0b110111111111),  # everything ignored: no axis controlled
    sp_msg(POS_ONLY, frame=mavlink.MAV_FRAME_GLOBAL_INT),
])
def test_given_bad_setpoint_when_received_then_rejected_and_no_stream_started(rig, msg):
    out = rig.send(msg)
    assert "POSITION_TARGET_LOCAL_NED" not in [m.get_type() for m in out]
    assert rig.mi.counts["setpoints_rejected"] == 1 and rig.ap.cmd.last_sp_us < 0


def test_given_other_target_system_when_commands_arrive_then_ignored():
    r = Rig(vehicle_id=2)  # system id 3
    r.run(2.0)
    assert r.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target=1) is None
    assert r.send(sp_msg(POS_ONLY, target=1)) == []
    assert r.mi.counts["wrong_target"] == 2 and not r.ap.cmd.armed
    assert r.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target=0).result == mavlink.MAV_RESULT_ACCEPTED
    r.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, target=3)
    assert not r.ap.cmd.armed


def test_given_gcs_heartbeat_when_received_then_data_link_tracked(rig):
    rig.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    assert rig.ap.cmd.gcs_seen
    r2 = Rig()
    r2.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3))
    assert not r2.ap.cmd.gcs_seen


def test_given_garbage_on_client_link_when_handled_then_counted_and_ignored(rig):
    assert rig.mi.handle_mavlink(b"\xfd\x09garbage-garbage") == []
    assert rig.mi.counts["bad_frames"] >= 1


def test_given_fast_framer_when_compared_with_pymavlink_then_crc_and_frames_agree():
    data = sensor(123) + gps(456)
    frames = fastmav.split_frames(data)
    assert [f[0] for f in frames] == [mavlink.MAVLINK_MSG_ID_HIL_SENSOR, mavlink.MAVLINK_MSG_ID_HIL_GPS]
    s = fastmav.decode_hil_sensor(frames[0][3])
    assert s[0] == 123 and s[3] == pytest.approx(-GRAVITY_MPS2)
    packed = fastmav.FramePacker(7).hil_actuator_controls(99, (0.5,) * 4 + (0.0,) * 12, 128, 1)
    rx = MavEndpoint(1)
    (m,) = rx.parse(packed)
    assert rx.bad_frames == 0 and m.time_usec == 99 and list(m.controls[:4]) == [0.5] * 4 and m.get_srcSystem() == 7


def test_given_sim_restarts_when_time_goes_back_then_telemetry_resumes_at_once(rig):
    rig.t = 1_000_000  # back from ~3 s to 1 s
    rig.tele.clear()
    rig.run(0.1)
    assert rig.ap.restarts == 1
    assert rig.telemetry("HEARTBEAT") and rig.telemetry("ATTITUDE")


def test_given_message_interval_command_when_set_then_stream_rate_follows(rig):
    ack = rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    rig.tele.clear()
    rig.run(1.0)
    assert abs(len(rig.telemetry("ATTITUDE")) - 10) <= 1
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1)
    rig.tele.clear()
    rig.run(0.5)
    assert rig.telemetry("ATTITUDE") == []
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0)
    rig.tele.clear()
    rig.run(1.0)
    assert abs(len(rig.telemetry("ATTITUDE")) - 50) <= 1
    assert rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000).result == mavlink.MAV_RESULT_UNSUPPORTED


def test_given_request_message_when_autopilot_version_asked_then_acked_and_sent(rig):
    out = rig.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
    kinds = [m.get_type() for m in out]
    assert kinds == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert out[1].capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    out = rig.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0, 0, 0, 0, 0, 0))
    assert [m.get_type() for m in out] == ["COMMAND_ACK", "LOCAL_POSITION_NED"]


def test_given_body_ned_velocity_when_received_then_rotated_by_heading_into_local_ned(rig):
    rig.ap.est.yaw = math.pi / 2  # facing east
    out = rig.send(sp_msg(VEL_ONLY | 1024, vx=2.0, vy=0.0, vz=-0.5, frame=mavlink.MAV_FRAME_BODY_NED))
    (echo,) = out
    assert echo.vx == pytest.approx(0.0, abs=1e-6) and echo.vy == pytest.approx(2.0) and echo.vz == pytest.approx(-0.5)
    out = rig.send(sp_msg(POS_ONLY, frame=mavlink.MAV_FRAME_BODY_NED))
    assert {m.get_type() for m in out} == {"STATUSTEXT"}
    assert "setpoint rejected" in whole_text(out)


# -- parameter protocol ---------------------------------------------------------------------------
def _values(out) -> list:
    return [m for m in out if m.get_type() == "PARAM_VALUE"]


def test_given_param_request_list_then_every_parameter_once_with_count_and_index():
    from services.autopilot.params import PARAMS

    r = Rig()
    vals = _values(r.send(mavlink.MAVLink_param_request_list_message(1, 1)))
    assert [v.param_id for v in vals] == list(PARAMS)  # every name fits MAVLink's 16 characters
    assert [v.param_index for v in vals] == list(range(len(PARAMS)))
    assert {v.param_count for v in vals} == {len(PARAMS)}
    assert {v.param_type for v in vals} == {mavlink.MAV_PARAM_TYPE_REAL32}
    by_name = {v.param_id: v.param_value for v in vals}
    assert by_name["MPC_XY_VEL_MAX"] == pytest.approx(r.ap.p.MPC_XY_VEL_MAX)
    assert _values(r.send(mavlink.MAVLink_param_request_list_message(7, 1))) == []  # another vehicle's


def test_given_param_request_read_then_by_name_or_index_and_unknown_names_get_a_statustext():
    r = Rig()
    (v,) = _values(r.send(mavlink.MAVLink_param_request_read_message(1, 1, b"MC_ROLL_P", -1)))
    assert v.param_id == "MC_ROLL_P" and v.param_value == pytest.approx(6.5)
    (w,) = _values(r.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", v.param_index)))
    assert w.param_id == "MC_ROLL_P"
    out = r.send(mavlink.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
    assert _values(out) == [] and "unknown parameter NO_SUCH_PARAM" in out[0].text
    assert r.mi.counts["param_unknown"] == 1


def test_given_param_set_then_the_value_is_in_force_and_the_controllers_use_it(rig):
    att, rate = rig.ap.ctl.att_ctl, rig.ap.ctl.rate_ctl
    (v,) = _values(rig.send(mavlink.MAVLink_param_set_message(1, 1, b"MC_ROLL_P", 8.0, mavlink.MAV_PARAM_TYPE_REAL32)))
    assert v.param_id == "MC_ROLL_P" and v.param_value == 8.0 and rig.ap.p.MC_ROLL_P == 8.0
    assert att.gain[0] == 8.0  # derived gains refreshed, as on PX4's parameter_update
    rig.send(mavlink.MAVLink_param_set_message(1, 1, b"MC_RR_P", 30.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert rate.kp[:2] == (30.0, 30.0)
    # float32 on the wire: 0.8f must still pass the 0.8 upper limit of MPC_THR_HOVER
    (h,) = _values(rig.send(mavlink.MAVLink_param_set_message(1, 1, b"MPC_THR_HOVER", 0.8, 9)))
    assert rig.ap.p.MPC_THR_HOVER == 0.8 and h.param_value == pytest.approx(0.8)
    assert rig.mi.counts["param_set"] == 3


def test_given_out_of_range_param_set_then_refused_with_the_old_value_and_a_reason(rig):
    out = rig.send(mavlink.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 99.0, mavlink.MAV_PARAM_TYPE_REAL32))
    (v,) = _values(out)
    assert v.param_value == 12.0 and rig.ap.p.MPC_XY_VEL_MAX == 12.0
    assert any(m.get_type() == "STATUSTEXT" and "MPC_XY_VEL_MAX" in m.text for m in out)
    out = rig.send(mavlink.MAVLink_param_set_message(1, 1, b"MC_ROLL_P", float("nan"), mavlink.MAV_PARAM_TYPE_REAL32))
    assert _values(out)[0].param_value == 6.5 and rig.mi.counts["param_refused"] == 2
    out = rig.send(mavlink.MAVLink_param_set_message(1, 1, b"NOPE", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert _values(out) == [] and rig.mi.counts["param_unknown"] == 1


def test_given_new_battery_capacity_then_the_remaining_fraction_is_kept(rig):
    bat = rig.ap.battery
    bat.energy_j = 0.5 * bat.capacity_j
    rig.send(mavlink.MAVLink_param_set_message(1, 1, b"BAT_CAPACITY_WH", 200.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert bat.capacity_j == 200.0 * 3600.0 and bat.remaining == pytest.approx(0.5)


def test_given_proximity_readings_from_the_sim_when_running_then_each_is_sent_on_once_as_obstacle_distance(rig):
    """The simulator's OBSTACLE_DISTANCE (physics' HilPacker) reaches MAVLink clients as this vehicle's
    telemetry, each reading once, as PX4 streams obstacle distances; the stream obeys SET_MESSAGE_INTERVAL
    and MAV_CMD_REQUEST_MESSAGE gets the latest."""
    from services.physics.hil import HilPacker

    sim = HilPacker(1, 0)
    ranges = [math.inf] * 16
    ranges[0], ranges[4] = 5.0, 12.34

    def run_with_obstacles(seconds):
        for _ in range(int(seconds * 250)):
            data = sensor(rig.t)
            if (rig.t // 4000) % 25 == 0:  # 10 Hz, as physics' ray_hz
                data += sim.obstacles(rig.t - 4000, ranges, 30.0)
            rep, tele, err = rig.mi.handle_sim(data)
            assert err is None and len(rep) == 1
            rig.tele += tele
            rig.t += 4000

    rig.tele.clear()
    run_with_obstacles(1.0)
    obs = rig.telemetry("OBSTACLE_DISTANCE")
    assert len(obs) == 10 and len({m.time_usec for m in obs}) == 10  # each reading once
    m = obs[-1]
    assert m.get_srcSystem() == 1 and m.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
    assert m.distances[0] == 500 and m.distances[4] == 1234 and m.distances[8] == 3001  # cm; max + 1: nothing
    assert m.frame == mavlink.MAV_FRAME_BODY_FRD and m.increment_f == 22.5 and m.max_distance == 3000
    rig.tele.clear()
    rig.run(0.5)  # no readings: nothing to send on
    assert rig.telemetry("OBSTACLE_DISTANCE") == []
    assert rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE,
                       -1).result == mavlink.MAV_RESULT_ACCEPTED
    run_with_obstacles(0.5)
    assert rig.telemetry("OBSTACLE_DISTANCE") == []
    out = rig.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                        mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, 0, 0, 0, 0, 0, 0))
    assert [x.get_type() for x in out] == ["COMMAND_ACK", "OBSTACLE_DISTANCE"]
    assert out[1].distances[4] == 1234 and out[1].get_srcSystem() == 1


def test_given_a_resent_sim_payload_when_handled_twice_then_its_proximity_reading_goes_out_once(rig):
    """A lockstep re-send repeats a payload: its OBSTACLE_DISTANCE is not a new reading; an older one
    (a late payload) does not replace the latest either."""
    from services.physics.hil import HilPacker

    sim = HilPacker(1, 0)
    reading = sim.obstacles(rig.t - 4000, [7.0] * 16, 30.0)
    older = sim.obstacles(rig.t - 8000, [3.0] * 16, 30.0)
    rig.tele.clear()
    for data in (sensor(rig.t) + reading, sensor(rig.t) + reading, sensor(rig.t + 4000) + older):
        _rep, tele, err = rig.mi.handle_sim(data)
        assert err is None
        rig.tele += tele
    rig.t += 8000
    rig.run(0.2)
    obs = rig.telemetry("OBSTACLE_DISTANCE")
    assert len(obs) == 1 and obs[0].distances[0] == 700


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("cmd, params", [
    (mavlink.MAV_CMD_DO_SET_MODE, (NAN, 4, 3)),
    (mavlink.MAV_CMD_DO_SET_MODE, (1, NAN, 3)),
    (mavlink.MAV_CMD_DO_SET_MODE, (1, 4, INF)),
    (mavlink.MAV_CMD_REQUEST_MESSAGE, (NAN,)),
    (mavlink.MAV_CMD_REQUEST_MESSAGE, (INF,)),
    (mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, (INF,)),
    (mavlink.MAV_CMD_MISSION_START, (INF,)),
    (mavlink.MAV_CMD_MISSION_START, (1.5,)),
    (mavlink.MAV_CMD_MISSION_START, (NAN,)),  # PX4's commander refuses it too (PX4_ISFINITE)
    (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (INF, 1000)),
    (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (30, INF)),
])
def test_given_a_command_with_non_finite_or_fractional_params_then_an_error_ack_not_an_exception(cmd, params):
    rig = Rig()
    rig.run(0.1)
    ack = rig.command(cmd, *params)
    assert ack is not None and ack.result in (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED)
    assert rig.mi.counts["handler_errors"] == 0  # answered by the checks, not by the safety net
    # an infinite force parameter is not the magic number: a normal arm (refused before convergence)
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, INF).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_given_a_float_mission_item_with_nan_or_huge_coordinates_then_no_exception():
    rig = Rig()
    rig.run(0.1)
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2, 0))
    rtl = mavlink.MAVLink_mission_item_message(1, 1, 0, 2, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 1,
                                               0, 0, 0, 0, NAN, NAN, 0, 0)
    rig.send(rtl)  # no position: NaN is "not given"
    for x, y, code in ((INF, 8.5, mavlink.MAV_MISSION_INVALID_PARAM5_X), (500.0, 8.5, mavlink.MAV_MISSION_INVALID_PARAM5_X),
                       (NAN, 8.5, mavlink.MAV_MISSION_INVALID_PARAM5_X), (47.4, INF, mavlink.MAV_MISSION_INVALID_PARAM6_Y)):
        bad = mavlink.MAVLink_mission_item_message(1, 1, 1, 3, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                                   0, 0, 0, 0, x, y, 10, 0)
        out = rig.send(bad)
        acks = [m for m in out if m.get_type() == "MISSION_ACK"]
        assert [a.type for a in acks] == [code], (x, y)
        rig.send(mavlink.MAVLink_mission_count_message(1, 1, 2, 0))
        rig.send(rtl)
    assert rig.mi.counts["handler_errors"] == 0
    # a take-off "here" (NaN, NaN) is stored as MISSION_ITEM_INT's 0, 0 and accepted, as a .plan's null
    rig.send(mavlink.MAVLink_mission_count_message(1, 1, 1, 0))
    out = rig.send(mavlink.MAVLink_mission_item_message(1, 1, 0, 3, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 1,
                                                        0, 0, 0, NAN, NAN, NAN, 5.0, 0))
    assert [a.type for a in out if a.get_type() == "MISSION_ACK"] == [mavlink.MAV_MISSION_ACCEPTED]
    assert (rig.ap.mission.items[0].x, rig.ap.mission.items[0].y) == (0, 0)


def test_a_handler_bug_costs_that_message_only(monkeypatch):
    rig = Rig()
    rig.run(0.1)
    from services.autopilot import mavlink_iface
    monkeypatch.setitem(mavlink_iface._HANDLERS, "HEARTBEAT", lambda self, m, out: 1 / 0)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    data = GCS.pack(hb) + GCS.pack(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_SERVO, 0,
                                                                        1, 1500, 0, 0, 0, 0, 0))
    out = GCS.parse(b"".join(rig.mi.handle_mavlink(data)))  # does not raise
    assert rig.mi.counts["handler_errors"] == 1
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [mavlink.MAV_RESULT_UNSUPPORTED]
