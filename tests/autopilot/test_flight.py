"""Closed-loop flights: the whole core (estimator, commander, cascade, mixer) flying the rigid-body model."""

from __future__ import annotations

import math

import pytest

from services.autopilot.commander import Result, State
from services.autopilot.core import MAX_STEP_DT_S
from services.autopilot.control import Setpoint
from services.autopilot.params import Params
from tests.autopilot.harness import GPS_EVERY, STEP_US, Loop

NAN = float("nan")


def airborne(alt=10.0, **kw) -> Loop:
    lp = Loop(noise=1.0, **kw)
    lp.converge()
    assert lp.ap.arm()[0] is Result.ACCEPTED
    assert lp.ap.takeoff(alt)[0] is Result.ACCEPTED
    assert lp.run(20, lambda l: l.ap.cmd.state is State.HOLD), "takeoff never completed"
    return lp


def stream(lp: Loop, sp: Setpoint, seconds: float, every: int = 10, until=None) -> bool:
    """Send ``sp`` every ``every`` steps (25 Hz sim) while flying."""
    for k in range(int(seconds * 250)):
        if k % every == 0:
            assert lp.ap.set_offboard_setpoint(sp) is None
        lp.step()
        if until is not None and until(lp):
            return True
    return until is None


def test_given_armed_when_takeoff_then_holds_altitude_and_when_land_then_auto_disarms():
    lp = airborne(alt=8.0)
    assert lp.ap.landed_state() == 2
    lp.run(4.0)
    assert abs(-lp.quad.pos[2] - 8.0) < 0.4
    assert math.hypot(lp.quad.pos[0], lp.quad.pos[1]) < 0.6
    assert lp.ap.do_land()[0] is Result.ACCEPTED
    assert lp.ap.landed_state() == 4
    assert lp.run(30, lambda l: l.ap.cmd.state is State.DISARMED)
    lp.step()  # the commander's decision acts from the next control step on (Autopilot.supervise)
    assert lp.quad.pos[2] == 0.0 and max(lp.ap.motors) == 0.0
    assert any("after landing" in e[1] for e in lp.ap.cmd.events)


def test_given_hover_when_offboard_position_stream_then_flies_there_and_holds_after_stream_loss():
    lp = airborne()
    sp = Setpoint(pos=(15.0, -5.0, -12.0), yaw=1.0)
    stream(lp, sp, 0.2)
    assert lp.ap.offboard()[0] is Result.ACCEPTED
    stream(lp, sp, 12.0)
    assert math.dist(lp.quad.pos, (15.0, -5.0, -12.0)) < 0.8
    assert abs(lp.ap.est.yaw - 1.0) < 0.05
    # when: the stream stops, then hold after COM_OF_LOSS_T (1.0 s sim) and stay put
    t_stop = lp.t_us
    assert lp.run(2.0, lambda l: l.ap.cmd.state is not State.OFFBOARD)
    assert lp.ap.cmd.state is State.HOLD
    assert 0.95e6 <= lp.t_us - t_stop <= 1.1e6
    p0 = list(lp.quad.pos)
    lp.run(3.0)
    assert math.dist(p0, lp.quad.pos) < 0.5


def test_given_offboard_velocity_stream_when_flown_then_tracks_velocity_and_altitude():
    lp = airborne()
    sp = Setpoint(pos=(NAN, NAN, -10.0), vel=(3.0, 4.0, NAN), yaw=NAN)
    stream(lp, sp, 0.2)
    assert lp.ap.offboard()[0] is Result.ACCEPTED
    stream(lp, sp, 6.0)
    assert math.hypot(lp.quad.vel[0] - 3.0, lp.quad.vel[1] - 4.0) < 0.3
    assert abs(lp.quad.pos[2] + 10.0) < 0.5


def test_given_far_from_home_when_rtl_then_returns_descends_lands_and_disarms():
    lp = airborne(params=Params(RTL_RETURN_ALT=15.0, RTL_DESCEND_ALT=5.0))
    sp = Setpoint(pos=(25.0, 20.0, -10.0), yaw=0.0)
    stream(lp, sp, 0.2)
    lp.ap.offboard()
    stream(lp, sp, 10.0)
    assert lp.ap.rtl()[0] is Result.ACCEPTED
    max_alt = 0.0

    def track(l):
        nonlocal max_alt
        max_alt = max(max_alt, -l.quad.pos[2])
        return l.ap.cmd.state is State.DISARMED

    assert lp.run(60, track), "RTL never finished"
    assert 14.0 < max_alt < 16.5
    assert math.hypot(lp.quad.pos[0], lp.quad.pos[1]) < 1.5 and lp.quad.pos[2] == 0.0


def test_given_flying_towards_the_fence_when_breached_then_hold_inside_the_world_limits():
    # the vehicle starts at world ENU x = 90 (east 90 m); fence at |x| <= 100
    lp = airborne(world_ne=(0.0, 90.0), params=Params(GF_ACTION=2))
    sp = Setpoint(pos=(0.0, 30.0, -10.0), yaw=0.0)  # 30 m east: would reach x = 120
    stream(lp, sp, 0.2)
    lp.ap.offboard()
    assert stream(lp, sp, 20.0, until=lambda l: l.ap.cmd.state is State.HOLD)
    assert "geofence" in lp.ap.cmd.failsafe
    lp.run(5.0)
    x_world = 90.0 + lp.quad.pos[1]
    assert 97.0 < x_world < 103.0  # predictive: stopped at the fence, not a braking distance past it


def test_given_small_battery_when_flying_then_returns_at_low_and_lands_at_critical():
    lp = airborne(params=Params(BAT_CAPACITY_WH=1.5, RTL_RETURN_ALT=12.0))
    assert lp.run(30, lambda l: l.ap.cmd.state is State.RTL)
    assert lp.ap.battery.remaining <= 0.15 and "battery low" in lp.ap.cmd.failsafe
    assert lp.run(30, lambda l: l.ap.cmd.state is State.LAND)
    assert lp.ap.battery.remaining <= 0.07 and "critical" in lp.ap.cmd.failsafe
    assert lp.run(40, lambda l: l.ap.cmd.state is State.DISARMED)


def test_given_gcs_link_when_heartbeats_stop_then_return_after_com_dl_loss_t():
    lp = airborne(params=Params(COM_DL_LOSS_T=3.0))
    lp.ap.gcs_heartbeat()
    t0 = lp.t_us
    assert lp.run(5.0, lambda l: l.ap.cmd.state is State.RTL)
    assert 2.9e6 <= lp.t_us - t0 <= 3.2e6 and "data link" in lp.ap.cmd.failsafe


def test_given_fast_flight_when_estop_hover_then_brakes_and_holds():
    lp = airborne()
    sp = Setpoint(pos=(NAN, NAN, -10.0), vel=(8.0, 0.0, NAN), yaw=0.0)
    stream(lp, sp, 0.2)
    lp.ap.offboard()
    stream(lp, sp, 5.0)
    assert lp.quad.vel[0] > 7.0
    x0 = lp.quad.pos[0]
    assert lp.ap.estop("hover")[0] is Result.ACCEPTED and lp.ap.cmd.state is State.HOLD
    lp.run(5.0)
    assert math.hypot(*lp.quad.vel) < 0.3
    assert lp.quad.pos[0] - x0 < 16.0  # braking distance at ~8 m/s


def test_given_flying_when_estop_land_then_lands_and_disarms():
    lp = airborne(alt=5.0)
    assert lp.ap.estop("land")[0] is Result.ACCEPTED
    assert lp.run(20, lambda l: l.ap.cmd.state is State.DISARMED)


def test_given_disarmed_offboard_selected_when_armed_with_climb_setpoint_then_takes_off_in_offboard():
    lp = Loop(noise=1.0)
    lp.converge()
    sp = Setpoint(pos=(0.0, 0.0, -6.0), yaw=0.0)
    stream(lp, sp, 0.2)
    assert lp.ap.offboard()[0] is Result.ACCEPTED and lp.ap.cmd.state is State.DISARMED
    assert lp.ap.arm()[0] is Result.ACCEPTED and lp.ap.cmd.state is State.OFFBOARD
    stream(lp, sp, 8.0)
    assert abs(-lp.quad.pos[2] - 6.0) < 0.4 and lp.ap.landed_state() == 2


def test_given_setpoints_rejected_when_in_offboard_then_previous_setpoint_kept_and_loss_failsafe_applies():
    lp = airborne()
    good = Setpoint(pos=(0.0, 0.0, -10.0), yaw=0.0)
    stream(lp, good, 0.2)
    lp.ap.offboard()
    bad = Setpoint(pos=(0.0, 0.0, -10.0), vel=(50.0, 0.0, 0.0))
    for _ in range(300):
        assert lp.ap.set_offboard_setpoint(bad) is not None
        lp.step()
    assert lp.ap.cmd.state is State.HOLD  # bad setpoints are not a stream
    assert math.hypot(lp.quad.pos[0], lp.quad.pos[1]) < 1.0


def test_given_vehicle_pinned_on_a_wall_by_an_unreachable_target_when_rtl_then_it_climbs_away_and_lands():
    # given: an offboard target just behind a wall 5 m north; the vehicle presses on it for 20 s
    lp = airborne(wall_north_m=5.0, params=Params(RTL_RETURN_ALT=20.0))
    sp = Setpoint(pos=(5.6, 0.0, -10.0), yaw=0.0)
    stream(lp, sp, 0.2)
    lp.ap.offboard()
    # (pybullet's contact once pinned a vehicle this way until the xy integrator was reset on RTL;
    # this simple Coulomb wall does not reproduce that pinning, it checks the climb-away and return)
    stream(lp, sp, 20.0)
    assert lp.quad.wall_contact
    # when: return to launch
    assert lp.ap.rtl()[0] is Result.ACCEPTED
    # then: it climbs along the wall (friction does not pin it), comes home and lands
    assert lp.run(25, lambda l: -l.quad.pos[2] > 19.0), "stuck on the wall"
    assert lp.run(60, lambda l: l.ap.cmd.state is State.DISARMED)
    assert math.hypot(lp.quad.pos[0], lp.quad.pos[1]) < 1.5


def test_given_high_vehicle_when_landing_then_descends_fast_high_and_slow_near_the_ground():
    lp = airborne(alt=20.0)
    lp.ap.do_land()
    speeds = {}

    def rec(l):
        h = -l.quad.pos[2]
        if 12.0 < h < 14.0:
            speeds.setdefault("high", []).append(l.quad.vel[2])
        if 1.0 < h < 3.0:
            speeds.setdefault("low", []).append(l.quad.vel[2])
        return l.ap.cmd.state is State.DISARMED

    assert lp.run(40, rec)
    p = lp.ap.p
    assert max(speeds["high"]) == pytest.approx(p.MPC_Z_VEL_MAX_DN, abs=0.2)
    assert max(speeds["low"]) == pytest.approx(p.MPC_LAND_SPEED, abs=0.15)


def test_given_flying_when_the_same_hil_sensor_is_resent_then_same_motors_and_no_extra_step():
    lp = airborne(alt=5.0)
    acc, gyro, mag, pres = lp.quad.sensors()
    t = lp.t_us
    u1 = lp.ap.step(t, acc, gyro, mag, pres, 0x1FFF)
    steps = lp.ap.steps
    u2 = lp.ap.step(t, acc, gyro, mag, pres, 0x1FFF)
    assert u2 == u1 and lp.ap.steps == steps and max(u1) > 0.2


def test_given_flying_when_sim_time_jumps_back_then_the_vehicle_resets_disarmed():
    lp = airborne(alt=5.0)
    acc, gyro, mag, pres = lp.quad.sensors()
    lp.ap.step(1000, acc, gyro, mag, pres, 0x1FFF)
    assert lp.ap.cmd.state is State.DISARMED and lp.ap.restarts == 1 and not lp.ap.est.origin_set


def test_given_flying_when_gps_stops_then_lands_on_the_imu_and_baro():
    lp = airborne(alt=6.0)
    lp.gps_on = False
    assert lp.run(3.0, lambda l: l.ap.cmd.state is State.LAND)
    assert lp.run(30, lambda l: l.ap.cmd.state is State.DISARMED)
    assert lp.quad.pos[2] == 0.0 and math.hypot(*lp.quad.vel) < 0.5


def test_supervision_runs_after_the_control_steps_and_covers_every_one_of_them():
    """The commander, its failsafes and the battery run in ``supervise``, after the lockstep reply: a
    failsafe decided there acts from the next control step on, and one ``supervise`` after two control
    steps (a batched sim payload) draws the battery for each with its own motor outputs."""
    lp = airborne()
    sp = Setpoint(pos=(0.0, 0.0, -10.0))
    stream(lp, sp, 0.2)
    assert lp.ap.offboard()[0] is Result.ACCEPTED
    stream(lp, sp, 1.0)
    acc, gyro, mag, pres = lp.quad.sensors()
    t = lp.t_us + int(1.5e6)  # the setpoint stream stopped 1.5 s (COM_OF_LOSS_T 1.0 s) before this step
    ap = lp.ap
    e0 = ap.battery.energy_j
    m1 = ap.control_step(t, acc, gyro, mag, pres, 0x1FFF)
    m2 = ap.control_step(t + 4000, acc, gyro, mag, pres, 0x1FFF)
    assert ap.cmd.state is State.OFFBOARD  # nothing supervised yet: the replies did not wait for it
    assert ap.battery.energy_j == e0
    ap.supervise()
    assert ap.cmd.state is not State.OFFBOARD  # the offboard-loss failsafe, now
    drawn = ap.battery.power(m1) * MAX_STEP_DT_S + ap.battery.power(m2) * 0.004  # the 1.5 s gap is clamped
    assert e0 - ap.battery.energy_j == pytest.approx(drawn, rel=1e-9)  # float rounding of the two draws
    ap.supervise()  # a second call without a control step does nothing
    assert e0 - ap.battery.energy_j == pytest.approx(drawn, rel=1e-9)


@pytest.mark.parametrize("k", [1, 2, 5, 10])
def test_a_geofence_breach_is_caught_however_many_steps_a_sim_payload_carries(k):
    """With --realtime-batch K, supervise runs once per K control steps: the fence is still tested every
    GEOFENCE_EVERY steps (a step-count modulo would never hit for K = 5 or 10)."""
    lp = airborne()
    ap, q = lp.ap, lp.quad
    ap.p.set("GF_ACTION", 5.0)  # land
    ap.p.set("GF_MAX_ALT_M", 5.0)  # hovering at 10 m: outside
    for _ in range(int(1.0 * 250) // k):
        for _ in range(k):
            if lp.k % GPS_EVERY == 0:
                lat, lon, alt, vn, ve, vd = q.gps(lp.world_ne)
                ap.on_gps(lp.t_us, 3, lat, lon, alt, 80, vn, ve, vd, 12)
            acc, gyro, mag, pres = q.sensors()
            q.step(ap.control_step(lp.t_us, acc, gyro, mag, pres, 0x1FFF), STEP_US * 1e-6)
            lp.t_us += STEP_US
            lp.k += 1
        ap.supervise()  # one sim_after per payload of k frames
    assert ap.cmd.state is State.LAND
    assert any("geofence" in e[1] for e in ap.cmd.events)


def test_given_flying_above_the_takeoff_altitude_when_takeoff_commanded_then_it_does_not_descend():
    lp = airborne(alt=20.0)
    lp.run(2.0)
    z0 = lp.ap.est.pos[2]
    assert lp.ap.takeoff(None)[0] is Result.ACCEPTED  # MIS_TAKEOFF_ALT (2.5 m) below the vehicle
    assert any("Already higher than takeoff altitude" in text for _, text in lp.ap.cmd.events)
    lp.run(10.0)
    assert lp.ap.est.pos[2] == pytest.approx(z0, abs=0.5)  # PX4: stays, never down to 2.5 m


@pytest.mark.parametrize("after_s", [1.6, 1.95])
def test_given_landed_after_a_flight_when_takeoff_commanded_before_the_auto_disarm_then_it_takes_off(after_s):
    """The landing auto-disarm (COM_DISARM_LAND 2 s) counted from the touchdown, also through a takeoff
    accepted after it: one commanded 1.95 s after touchdown was disarmed 50 ms later, still spooling up."""
    lp = airborne(alt=5.0)
    assert lp.ap.do_land()[0] is Result.ACCEPTED
    assert lp.run(30, lambda l: l.ap.land.landed)
    lp.run(after_s)
    assert lp.ap.cmd.state is State.LAND
    assert lp.ap.takeoff(5.0)[0] is Result.ACCEPTED
    assert lp.run(10, lambda l: l.ap.cmd.state is State.HOLD), lp.ap.cmd.state
    assert abs(-lp.quad.pos[2] - 5.0) < 0.6
    # and it still auto-disarms after the next landing
    assert lp.ap.do_land()[0] is Result.ACCEPTED
    assert lp.run(30, lambda l: l.ap.cmd.state is State.DISARMED)
