"""Commander: every request from every state, arming checks, failsafes and auto-disarm (sim time)."""

from __future__ import annotations

import pytest

from services.autopilot.commander import Commander, Health, Result, State
from services.autopilot.params import Params

S = 1_000_000  # one second in microseconds
OK = dict(converged=True, gps_ok=True, battery=1.0, inside_geofence=True, landed=True)


def health(**kw) -> Health:
    return Health(**{**OK, **kw})


def in_state(state: State, params: Params | None = None) -> tuple[Commander, int]:
    """A commander driven into ``state`` through legal requests; returns it and the current time."""
    c = Commander(params or Params())
    t = 10 * S
    if state is State.DISARMED:
        return c, t
    assert c.arm(t, health())[0] is Result.ACCEPTED
    if state is State.IDLE:
        return c, t
    assert c.takeoff(t, health(), 5.0)[0] is Result.ACCEPTED
    t += S
    c.update(t, health(landed=False))  # airborne
    if state is State.TAKEOFF:
        return c, t
    c.takeoff_done()
    if state is State.HOLD:
        return c, t
    if state is State.OFFBOARD:
        c.offboard_setpoint(t - 100_000)
        c.offboard_setpoint(t)
        assert c.offboard(t, health(landed=False))[0] is Result.ACCEPTED
        return c, t
    if state is State.LAND:
        assert c.land(t, health(landed=False))[0] is Result.ACCEPTED
        return c, t
    if state is State.RTL:
        assert c.rtl(t, health(landed=False))[0] is Result.ACCEPTED
        return c, t
    raise AssertionError(state)


# (start state, request) -> (result, resulting state); in-air states are asked with landed=False
TEMP = Result.TEMPORARILY_REJECTED  # as PX4's commander: refused by the vehicle's state now (MAVSDK retries it)
TABLE = {
    (State.DISARMED, "arm"): (Result.ACCEPTED, State.IDLE),
    (State.DISARMED, "disarm"): (Result.ACCEPTED, State.DISARMED),
    (State.DISARMED, "takeoff"): (TEMP, State.DISARMED),
    (State.DISARMED, "land"): (TEMP, State.DISARMED),
    (State.DISARMED, "rtl"): (TEMP, State.DISARMED),
    (State.DISARMED, "hold"): (Result.ACCEPTED, State.DISARMED),
    (State.DISARMED, "offboard"): (Result.ACCEPTED, State.DISARMED),  # selected; arming enters it
    (State.IDLE, "arm"): (Result.ACCEPTED, State.IDLE),
    (State.IDLE, "disarm"): (Result.ACCEPTED, State.DISARMED),
    (State.IDLE, "takeoff"): (Result.ACCEPTED, State.TAKEOFF),
    (State.IDLE, "land"): (Result.ACCEPTED, State.LAND),
    (State.IDLE, "rtl"): (TEMP, State.IDLE),
    (State.IDLE, "hold"): (Result.ACCEPTED, State.IDLE),
    (State.IDLE, "offboard"): (Result.ACCEPTED, State.OFFBOARD),
}
for s in (State.TAKEOFF, State.HOLD, State.OFFBOARD, State.LAND, State.RTL):
    TABLE.update({
        (s, "arm"): (Result.ACCEPTED, s),
        (s, "disarm"): (TEMP, s),  # in air: only forced
        (s, "takeoff"): (Result.ACCEPTED, State.TAKEOFF),
        (s, "land"): (Result.ACCEPTED, State.LAND),
        (s, "rtl"): (Result.ACCEPTED, State.RTL),
        (s, "hold"): (Result.ACCEPTED, State.HOLD),
        (s, "offboard"): (Result.ACCEPTED, State.OFFBOARD),
    })


@pytest.mark.parametrize("start, request_", sorted(TABLE, key=lambda k: (k[0].value, k[1])))
def test_given_state_when_request_then_legal_transitions_accepted_and_illegal_refused(start, request_):
    c, t = in_state(start)
    in_air = start not in (State.DISARMED, State.IDLE)
    h = health(landed=not in_air)
    c.offboard_setpoint(t - 100_000)
    c.offboard_setpoint(t)
    fn = {"arm": lambda: c.arm(t, h), "disarm": lambda: c.disarm(t, h), "takeoff": lambda: c.takeoff(t, h, 5.0),
          "land": lambda: c.land(t, h), "rtl": lambda: c.rtl(t, h), "hold": lambda: c.hold(t, h),
          "offboard": lambda: c.offboard(t, h)}[request_]
    res, reason = fn()
    want_res, want_state = TABLE[(start, request_)]
    assert res is want_res, reason
    assert c.state is want_state
    if res is not Result.ACCEPTED:
        assert reason


def test_given_in_air_when_force_disarm_then_disarmed():
    c, t = in_state(State.HOLD)
    assert c.disarm(t, health(landed=False), force=True)[0] is Result.ACCEPTED
    assert c.state is State.DISARMED


@pytest.mark.parametrize("bad, why", [
    (dict(converged=False), "estimator"), (dict(gps_ok=False), "GPS"), (dict(battery=0.1), "battery"),
    (dict(inside_geofence=False), "geofence"), (dict(landed=False), "landed")])
def test_given_failed_preflight_check_when_arm_then_rejected_unless_forced(bad, why):
    c = Commander()
    res, reason = c.arm(0, health(**bad))
    assert res is Result.TEMPORARILY_REJECTED and why in reason and c.state is State.DISARMED
    assert c.arm(0, health(**bad), force=True)[0] is Result.ACCEPTED


def test_given_offboard_selected_and_stream_when_armed_then_enters_offboard():
    c = Commander()
    c.offboard_setpoint(0)
    c.offboard_setpoint(100_000)
    assert c.offboard(100_000, health())[0] is Result.ACCEPTED
    assert c.arm(150_000, health())[0] is Result.ACCEPTED
    assert c.state is State.OFFBOARD


def test_given_offboard_selected_when_the_stream_stopped_before_arming_then_arming_denied_as_px4():
    """PX4's mode checks refuse arming in OFFBOARD without an offboard signal; it used to arm (ACCEPTED)
    into a hold on the ground instead of the mode the client selected."""
    c = Commander()
    c.offboard_setpoint(0)
    assert c.offboard(100_000, health())[0] is Result.ACCEPTED  # selected
    res, why = c.arm(1_200_000, health())  # the last setpoint is 1.2 s old
    assert res is Result.TEMPORARILY_REJECTED and "offboard" in why and c.state is State.DISARMED
    assert "offboard" in c.prearm_failure(health(), 1_200_000)  # SYS_STATUS: not armable
    c.offboard_setpoint(1_300_000)  # the stream is back: arming enters offboard
    assert c.prearm_failure(health(), 1_300_000) is None
    assert c.arm(1_300_000, health())[0] is Result.ACCEPTED and c.state is State.OFFBOARD


def test_given_no_setpoint_stream_when_offboard_requested_then_denied():
    c, t = in_state(State.HOLD)
    assert c.offboard(t, health(landed=False))[0] is Result.TEMPORARILY_REJECTED
    c.offboard_setpoint(t - 1_100_000)  # older than COM_OF_LOSS_T (1.0 s): the stream is not on
    assert c.offboard(t, health(landed=False))[0] is Result.TEMPORARILY_REJECTED
    c.offboard_setpoint(t - 900_000)  # as PX4's commander: one setpoint within COM_OF_LOSS_T starts it
    assert c.offboard(t, health(landed=False))[0] is Result.ACCEPTED


def test_given_offboard_when_setpoints_stop_then_hold_after_exactly_com_of_loss_t():
    c, t = in_state(State.OFFBOARD)
    h = health(landed=False)
    c.update(t + 999_000, h)
    assert c.state is State.OFFBOARD
    c.update(t + 1_001_000, h)
    assert c.state is State.HOLD and "offboard" in c.failsafe


@pytest.mark.parametrize("action, want", [(1, State.HOLD), (0, State.LAND), (2, State.RTL)])  # PX4's COM_OBL_ACT
def test_given_offboard_loss_action_param_when_lost_then_that_action(action, want):
    c, t = in_state(State.OFFBOARD, Params(COM_OBL_ACT=action))
    c.update(t + 2 * S, health(landed=False))
    assert c.state is want


@pytest.mark.parametrize("action, want", [(2, State.HOLD), (3, State.RTL), (5, State.LAND), (0, State.OFFBOARD)])
def test_given_flying_when_geofence_breached_then_configured_action_once(action, want):  # PX4's GF_ACTION
    c, t = in_state(State.OFFBOARD, Params(GF_ACTION=action))
    c.update(t + 1000, health(landed=False, inside_geofence=False, geofence_reason="xy"))
    assert c.state is want
    if action:
        # latched: the operator may take over again while outside, no re-trigger
        c.offboard_setpoint(t + 2000)
        c.offboard_setpoint(t + 3000)
        assert c.offboard(t + 3000, health(landed=False, inside_geofence=False))[0] is Result.ACCEPTED
        c.update(t + 4000, health(landed=False, inside_geofence=False))
        assert c.state is State.OFFBOARD
        # back inside then out again: triggers again
        c.update(t + 5000, health(landed=False))
        c.update(t + 6000, health(landed=False, inside_geofence=False))
        assert c.state is want


def test_given_flying_when_battery_low_then_return_and_when_critical_then_land():
    c, t = in_state(State.HOLD)
    c.update(t + 1000, health(landed=False, battery=0.14))
    assert c.state is State.RTL and "battery low" in c.failsafe
    c.update(t + 2000, health(landed=False, battery=0.13))
    assert c.state is State.RTL
    c.update(t + 3000, health(landed=False, battery=0.06))
    assert c.state is State.LAND and "critical" in c.failsafe


def test_given_gcs_heartbeats_when_they_stop_then_return_after_timeout():
    c, t = in_state(State.OFFBOARD, Params(COM_OF_LOSS_T=60))
    h = health(landed=False)
    c.gcs_heartbeat(t)
    c.update(t + 9 * S, h)
    assert c.state is State.OFFBOARD
    c.update(t + 10 * S + 1000, h)
    assert c.state is State.RTL and "data link" in c.failsafe


def test_given_no_gcs_ever_when_time_passes_then_no_data_link_failsafe():
    c, t = in_state(State.HOLD)
    c.update(t + 100 * S, health(landed=False))
    assert c.state is State.HOLD


def test_given_data_link_action_hold_when_lost_then_hold_and_regain_clears():
    c, t = in_state(State.RTL, Params(NAV_DLL_ACT=1))
    c.gcs_heartbeat(t)
    c.update(t + 11 * S, health(landed=False))
    assert c.state is State.HOLD
    c.gcs_heartbeat(t + 12 * S)
    assert any("regained" in e[1] for e in c.events)


def test_given_landing_when_landed_then_auto_disarm_after_com_disarm_land():
    c, t = in_state(State.LAND)
    c.update(t + S, health(landed=True))  # touchdown
    c.update(t + 2_900_000, health(landed=True))
    assert c.state is State.LAND
    c.update(t + 3 * S + 1000, health(landed=True))
    assert c.state is State.DISARMED


def test_given_armed_on_ground_when_no_takeoff_then_auto_disarm_after_preflight_timeout():
    c, t = in_state(State.IDLE)
    c.update(t + 9 * S, health())
    assert c.state is State.IDLE
    c.update(t + 10 * S + 1000, health())
    assert c.state is State.DISARMED


def test_given_on_ground_when_failsafes_fire_then_nothing_happens():
    c, t = in_state(State.IDLE)
    c.update(t + 1000, health(battery=0.1, inside_geofence=False))
    assert c.state is State.IDLE


def test_given_a_failsafe_on_the_ground_after_arming_then_it_applies_once_the_vehicle_is_in_the_air():
    c, t = in_state(State.IDLE)
    c.update(t + 1000, health(battery=0.14))  # on the ground: nothing yet, and not used up
    assert c.state is State.IDLE
    assert c.takeoff(t + 2000, health(battery=0.14), 5.0)[0] is Result.ACCEPTED
    c.update(t + 3000, health(battery=0.14, landed=False))
    assert c.state is State.RTL and "battery low" in c.failsafe


def test_given_landed_after_a_flight_when_told_to_return_or_a_return_failsafe_then_it_stays_down():
    c, t = in_state(State.LAND)
    c.update(t + S, health(landed=True))  # touchdown; still armed until COM_DISARM_LAND
    res, why = c.rtl(t + S + 1000, health(landed=True))
    assert res is Result.TEMPORARILY_REJECTED and "landed" in why and c.state is State.LAND
    c.gcs_heartbeat(t)
    c.update(t + S + 2000, health(landed=True, battery=0.14))  # battery low and data link lost on the ground
    c.update(t + 11 * S, health(landed=True, battery=0.14))
    assert c.state in (State.LAND, State.DISARMED) and c.failsafe == ""


def test_given_the_data_link_lost_before_arming_then_the_flight_has_no_data_link_failsafe_until_a_gcs_is_heard():
    """The GCS left before this flight (e.g. a run's policy ended, then `skylane mission start`, which sends no
    HEARTBEAT, arms): arming is allowed, and that old link cannot trip a failsafe right after takeoff."""
    c = Commander(Params())
    t = 10 * S
    c.gcs_heartbeat(t)
    assert c.arm(t + 11 * S, health())[0] is Result.ACCEPTED
    assert any("data-link failsafe off" in e[1] for e in c.events)
    assert c.takeoff(t + 11 * S, health(), 5.0)[0] is Result.ACCEPTED
    c.update(t + 12 * S, health(landed=False))
    c.takeoff_done()
    c.update(t + 30 * S, health(landed=False))
    assert c.state is State.HOLD  # no data-link failsafe
    c.gcs_heartbeat(t + 31 * S)  # a ground station again: it supervises the flight from now on
    c.update(t + 42 * S, health(landed=False))
    assert c.state is State.RTL and "data link" in c.failsafe


def test_given_the_link_lost_after_arming_on_the_ground_then_the_failsafe_applies_once_in_the_air():
    c = Commander(Params(COM_DISARM_PRFLT=0.0))  # no auto-disarm for want of a takeoff
    t = 10 * S
    c.gcs_heartbeat(t)
    assert c.arm(t, health())[0] is Result.ACCEPTED
    c.update(t + 11 * S, health())  # on the ground, link lost: nothing yet, and not used up
    assert c.state is State.IDLE
    assert c.takeoff(t + 11 * S, health(), 5.0)[0] is Result.ACCEPTED
    c.update(t + 12 * S, health(landed=False))
    assert c.state is State.RTL and "data link" in c.failsafe


def test_given_landing_when_battery_low_then_never_climbs_back_to_return():
    c, t = in_state(State.LAND)
    c.update(t + 1000, health(landed=False, battery=0.1))
    assert c.state is State.LAND


def _fence_breach(c, t):
    c.update(t, health(landed=False, battery=c._test_battery, inside_geofence=False, geofence_reason="xy"))


def _link_loss(c, t):
    c.update(t + 20 * S, health(landed=False, battery=c._test_battery))


@pytest.mark.parametrize("first, battery, want", [
    ("battery", 0.05, State.LAND),  # battery critical: landing
    ("battery", 0.10, State.RTL),  # battery low: returning
    ("estop", 1.0, State.LAND),  # e-stop land
])
@pytest.mark.parametrize("second", [_fence_breach, _link_loss])
def test_given_a_severe_failsafe_in_effect_when_a_hold_failsafe_fires_then_it_does_not_stop_it(first, battery, want, second):
    """PX4's failsafe framework takes the most severe action in effect: a geofence breach (GF_ACTION 2,
    hold) or a data-link loss (NAV_DLL_ACT 1, hold) never stops a battery landing, a battery return or an
    e-stop landing (it used to hover there, with the battery failsafes latched, until the battery ran out)."""
    c, t = in_state(State.HOLD, Params(NAV_DLL_ACT=1))
    c.gcs_heartbeat(t)
    c._test_battery = battery
    if first == "estop":
        assert c.estop("land", health(landed=False))[0] is Result.ACCEPTED
    else:
        c.update(t, health(landed=False, battery=battery))
    assert c.state is want
    second(c, t + 1000)
    assert c.state is want and c.failsafe in ("battery critical", "battery low", "estop")
    # a hold failsafe still applies over a return the operator chose
    assert c.hold(t + 2000, health(landed=False))[0] is Result.ACCEPTED  # the operator takes over
    assert c.rtl(t + 2000, health(landed=False))[0] is Result.ACCEPTED
    c.update(t + 3000, health(landed=False, battery=battery))
    c.update(t + 4000, health(landed=False, battery=battery, inside_geofence=False, geofence_reason="xy"))
    assert c.state is State.HOLD and "geofence" in c.failsafe


@pytest.mark.parametrize("behaviour, want", [("hover", State.HOLD), ("land", State.LAND)])
def test_given_flying_when_estop_then_hover_or_land(behaviour, want):
    c, t = in_state(State.OFFBOARD)
    assert c.estop(behaviour, health(landed=False))[0] is Result.ACCEPTED
    assert c.state is want


def test_given_unknown_estop_behaviour_when_requested_then_denied():
    c, t = in_state(State.HOLD)
    assert c.estop("explode", health(landed=False))[0] is Result.DENIED
    assert c.state is State.HOLD


def test_given_flying_when_gps_lost_then_land_and_regained_does_not_retrigger():
    c, t = in_state(State.OFFBOARD, Params(COM_OF_LOSS_T=60))
    c.update(t + 1000, health(landed=False, gps_ok=False))
    assert c.state is State.LAND and "position lost" in c.failsafe
    c.update(t + 2000, health(landed=False, gps_ok=False))
    assert c.state is State.LAND


@pytest.mark.parametrize("request_", ["takeoff", "rtl", "hold", "offboard"])
def test_given_no_position_estimate_in_air_when_position_mode_requested_then_denied(request_):
    c, t = in_state(State.LAND)
    c.offboard_setpoint(t - 100_000)
    c.offboard_setpoint(t)
    h = health(landed=False, gps_ok=False)
    fn = {"takeoff": lambda: c.takeoff(t, h, 5.0), "rtl": lambda: c.rtl(t, h), "hold": lambda: c.hold(t, h),
          "offboard": lambda: c.offboard(t, h)}[request_]
    res, reason = fn()
    assert res is Result.TEMPORARILY_REJECTED and "position" in reason and c.state is State.LAND


def test_given_no_position_when_failsafe_or_estop_hover_then_land_instead():
    c, t = in_state(State.OFFBOARD)
    c._pos_lost = True  # already handled the loss itself
    c.update(t + 1000, health(landed=False, gps_ok=False, battery=0.1))
    assert c.state is State.LAND
    c, t = in_state(State.OFFBOARD)
    assert c.estop("hover", health(landed=False, gps_ok=False))[0] is Result.ACCEPTED
    assert c.state is State.LAND


def test_given_a_failsafe_when_disarmed_then_it_is_over_and_a_takeoff_altitude_is_not_kept():
    c, t = in_state(State.HOLD)
    c.failsafe = "data link lost"  # as a failsafe sets it
    assert c.land(t, health(landed=False))[0] is Result.ACCEPTED
    c._disarm("landed")  # the auto-disarm after landing
    assert c.failsafe == ""  # HEARTBEAT is STANDBY again, not CRITICAL
    # a NAV_TAKEOFF altitude (60 m) is used once: AUTO.TAKEOFF selected later takes MIS_TAKEOFF_ALT
    assert c.arm(t, health())[0] is Result.ACCEPTED
    assert c.takeoff(t, health(), 60.0)[0] is Result.ACCEPTED
    assert c.takeoff_alt_m == 60.0
    assert c.disarm(t, health())[0] is Result.ACCEPTED
    c.select_takeoff()
    assert c.arm(t, health())[0] is Result.ACCEPTED and c.state is State.TAKEOFF
    assert c.takeoff_alt_m == c.p.MIS_TAKEOFF_ALT


def test_given_gf_action_warning_when_breached_then_a_critical_message_and_no_mode_change():
    c, t = in_state(State.OFFBOARD, Params(GF_ACTION=1))
    c.update(t + 1000, health(landed=False, inside_geofence=False, geofence_reason="xy"))
    assert c.state is State.OFFBOARD and c.failsafe == ""
    assert [(sev, text) for sev, text in c.events if "geofence" in text] == \
        [(2, "failsafe: geofence breach xy (warning only)")]


@pytest.mark.parametrize("name, value", [("GF_ACTION", 4.0), ("GF_ACTION", 2.5), ("COM_OBL_ACT", 3.0),
                                         ("NAV_DLL_ACT", 5.0), ("NAV_DLL_ACT", 1.5)])
def test_failsafe_actions_take_px4_values_only(name, value):
    with pytest.raises(ValueError, match=name):
        Params().set(name, value)


def test_data_link_loss_default_is_return_with_px4_value_2():
    assert Params().NAV_DLL_ACT == 2.0 and Params().GF_ACTION == 2.0 and Params().COM_OBL_ACT == 1.0
