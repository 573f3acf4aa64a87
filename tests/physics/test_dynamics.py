"""The physics core: hover, motor lag, drag and wind, yaw torque sign, ground rest, collisions, determinism."""

import math

import pytest

from services.common import vehicle
from services.physics import aero, core as core_mod, world as w
from services.physics.core import CoreConfig, PhysicsCore
from services.physics.sensors import NoiseParams

QUIET = CoreConfig(noise=NoiseParams.zero())


@pytest.fixture(scope="module")
def city():
    return w.generate()


def _core(city, starts, cfg=QUIET, wind=(0.0, 0.0, 0.0), **kw):
    return PhysicsCore(city, starts, cfg, wind_enu_mps=wind, **kw)


def _fly(c, cmds, steps):
    for _ in range(steps):
        for i, u in enumerate(cmds):
            c.set_motor_commands(i, u)
        c.step()


def test_allocation_and_hover_balance_gravity():
    t, tx, ty, tz = aero.body_wrench(aero.rotor_thrusts([vehicle.HOVER_THROTTLE] * 4))
    assert t == pytest.approx(vehicle.MASS_KG * vehicle.GRAVITY_MPS2)
    assert (tx, ty, tz) == pytest.approx((0, 0, 0), abs=1e-12)


def test_hover_holds_altitude(city):
    with _core(city, [(-1.0, 5.0, 10.0)]) as c:  # start in the air, motors spun up
        d = c.drones[0]
        d.motor[:] = [vehicle.HOVER_THROTTLE] * 4
        _fly(c, [[vehicle.HOVER_THROTTLE] * 4], 500)
        assert d.pos[2] == pytest.approx(10.0 + vehicle.COLLISION_RADIUS_M, abs=0.01)
        assert math.hypot(*d.vel) < 0.01
        assert d.imu[2] == pytest.approx(-vehicle.GRAVITY_MPS2, abs=1e-3)  # hovering: specific force = +g up


def test_motor_lag_time_constant():
    alpha = aero.motor_lag_alpha(0.004)
    u = [0.0] * 4
    steps = round(vehicle.MOTOR_TAU_S / 0.004)
    for _ in range(steps):
        aero.motor_lag(u, [1.0] * 4, alpha)
    assert u[0] == pytest.approx(1 - math.exp(-1), abs=1e-9)  # 63 % after one time constant


def test_motor_lag_in_the_core(city):
    with _core(city, [(-1.0, 5.0, 0.0)]) as c:
        _fly(c, [[1.0] * 4], 5)  # 5 steps = 20 ms = tau
        assert c.drones[0].motor[0] == pytest.approx(1 - math.exp(-1), abs=1e-6)


def test_wind_drag_pushes_downwind(city):
    with _core(city, [(-1.0, 5.0, 15.0)], wind=(3.0, 0.0, 0.0)) as c:
        d = c.drones[0]
        d.motor[:] = [vehicle.HOVER_THROTTLE] * 4
        _fly(c, [[vehicle.HOVER_THROTTLE] * 4], 1250)  # 5 s
        assert d.vel[0] > 1.5 and d.pos[0] > -1.0 + 3.0
        assert abs(d.pos[1] - 5.0) < 0.05
        assert d.airspeed_mps < 3.0
    assert aero.drag_force((2.0, 0.0, 0.0))[0] < 0 and aero.drag_force((0.0, 0.0, -1.0))[2] > 0


def test_yaw_torque_sign_matches_vehicle(city):
    # speed up the CCW rotors (spin +1: motors 1 and 2): FRD yaw torque > 0, so yaw rate about FRD z (down) > 0,
    # i.e. clockwise seen from above: the ENU yaw decreases
    u = [vehicle.HOVER_THROTTLE] * 4
    for i, (_, _, spin) in enumerate(vehicle.ROTORS):
        u[i] *= 1.1 if spin > 0 else 0.9
    assert aero.body_wrench(aero.rotor_thrusts(u))[3] > 0
    with _core(city, [(-1.0, 5.0, 10.0)]) as c:
        d = c.drones[0]
        d.motor[:] = u
        _fly(c, [u], 50)
        assert d.ang_vel_frd()[2] > 0.1
        assert d.ang_vel_world[2] < -0.1


def test_roll_torque_sign(city):
    # more thrust on the left rotors (y < 0 in FRD) rolls right: positive FRD roll rate
    u = [vehicle.HOVER_THROTTLE * (1.05 if y < 0 else 0.95) for _, y, _ in vehicle.ROTORS]
    with _core(city, [(-1.0, 5.0, 10.0)]) as c:
        d = c.drones[0]
        d.motor[:] = u
        _fly(c, [u], 25)
        assert d.ang_vel_frd()[0] > 0.1


def test_resting_on_the_ground_is_stable_in_wind(city):
    with _core(city, [(-1.0, 5.0, 0.0)], cfg=CoreConfig(), wind=(4.0, 0.0, 0.0)) as c:
        d = c.drones[0]
        _fly(c, [[0.0] * 4], 2500)  # 10 s
        assert d.pos[0] == pytest.approx(-1.0, abs=0.01) and d.pos[1] == pytest.approx(5.0, abs=0.01)
        assert d.pos[2] == pytest.approx(vehicle.COLLISION_RADIUS_M, abs=0.005)
        assert d.grounded and not d.collided
        assert d.imu[2] == pytest.approx(-vehicle.GRAVITY_MPS2, abs=0.3)


def test_takeoff_and_landing_are_not_collisions(city):
    with _core(city, [(-1.0, 5.0, 0.0)]) as c:
        d = c.drones[0]
        events, top = [], 0.0
        for k in range(3000):  # climb at 1 m/s for 3 s, then descend at 0.5 m/s (a P loop on vertical speed)
            target = 1.0 if k < 750 else -0.5
            u = vehicle.HOVER_THROTTLE * (1.0 + 0.5 * (target - d.vel[2]))
            c.set_motor_commands(0, [u] * 4)
            events += c.step()
            top = max(top, d.pos[2])
        assert top > 2.5 and d.grounded and events == [] and not d.collided


def test_building_collision_named_once(city):
    b = city.buildings[3]
    x, y, _ = b.center_enu_m
    start = (x - 12.0, y, 10.0)
    with _core(city, [start]) as c:
        d = c.drones[0]
        d.motor[:] = [vehicle.HOVER_THROTTLE] * 4
        p = pytest.importorskip("pybullet")
        p.resetBaseVelocity(d.body, (4.0, 0.0, 0.0), (0, 0, 0), physicsClientId=c.cid)
        d.vel = (4.0, 0.0, 0.0)
        events = []
        for _ in range(500):
            c.set_motor_commands(0, [vehicle.HOVER_THROTTLE] * 4)
            events += c.step()
        assert [e.other for e in events][:1] == ["building_3"]
        assert sum(e.other == "building_3" for e in events) <= 2  # once per contact start
        assert d.collided


def test_drone_drone_collision_named_by_model(city):
    with _core(city, [(-1.0, 5.0, 10.0), (-1.0 + 0.65, 5.0, 10.0)]) as c:
        events = []
        for _ in range(20):
            for i in range(2):
                c.set_motor_commands(i, [vehicle.HOVER_THROTTLE] * 4)
            events += c.step()
        assert {(e.uav_id, e.other) for e in events} == {(0, "uav_1"), (1, "uav_0")}


def test_crash_into_ground_is_a_collision(city):
    with _core(city, [(-1.0, 5.0, 6.0)]) as c:
        events = []
        for _ in range(500):
            events += c.step()
        assert [(e.uav_id, e.other) for e in events] == [(0, "ground")]


def test_every_drop_faster_than_the_crash_speed_is_a_ground_collision_wherever_the_impact_falls_in_a_step(city):
    """Bullet stops a falling body a step before its contact counts (within 1 mm): the speed just before
    that contact is already the speed after the impact. 30% of such drops went unreported."""
    missed = []
    for i in range(24):
        h = 0.5 + 0.29 * i  # impact speeds 3.1-12 m/s, at every phase within a 4 ms step
        with _core(city, [(-1.0, 5.0, h)]) as c:
            events = []
            for _ in range(600):
                events += c.step()
            if [(e.uav_id, e.other) for e in events] != [(0, "ground")]:
                missed.append(round(h, 2))
    assert missed == []


def test_proximity_rays_see_a_building(city):
    b = city.buildings[3]
    x, y, _ = b.center_enu_m
    with _core(city, [(x - 12.5, y, 10.0)], start_yaw_enu_rad=0.0) as c:  # facing east, wall 5 m ahead
        d = c.drones[0]
        assert d.ranges[0] == pytest.approx(5.0, abs=0.05)
        assert d.ranges[8] == math.inf or d.ranges[8] > 5.0  # behind: open street
    with _core(city, [(x - 12.5, y, 10.0)], start_yaw_enu_rad=math.pi / 2) as c:  # facing north: wall on the right
        assert c.drones[0].ranges[4] == pytest.approx(5.0, abs=0.05)  # 90 deg clockwise


def test_rates_validated():
    with pytest.raises(core_mod.CoreError, match="gps_hz"):
        CoreConfig(gps_hz=7).validate()
    with pytest.raises(core_mod.CoreError, match="rate_hz"):
        CoreConfig(rate_hz=300).validate()


def _trajectory(city, seed, n=2, phases=None):
    """``phases``: the vehicle order of ``finish_drone`` to step through the phases instead of ``step()``."""
    cfg = CoreConfig(seed=seed, gusts=True)
    with PhysicsCore(city, w.start_positions(city, n), cfg) as c:
        out = []
        for k in range(600):
            for i in range(n):
                c.set_motor_commands(i, [0.5 + 0.1 * math.sin(k / 50 + i) + 0.01 * j for j in range(4)])
            if phases is None:
                events = c.step()
            else:
                c.advance()
                for i in phases:
                    c.finish_drone(i)
                events = c.end_step()
            out.append((c.drones[0].pos, c.drones[1].imu, c.drones[0].gps, tuple(c.drones[1].ranges), c.wind,
                        [(d.vel, d.quat, d.motor, d.mag, d.baro, d.updated, d.grounded) for d in c.drones], events))
        return out


def test_core_is_deterministic_per_seed(city):
    a, b, c = _trajectory(city, 4), _trajectory(city, 4), _trajectory(city, 5)
    assert a == b and a != c


def test_the_step_phases_in_any_vehicle_order_give_step_to_the_bit(city):
    """Lockstep puts each vehicle's sensor frame as soon as it is computed: whatever the order, the run is
    the one ``step()`` gives."""
    ref = _trajectory(city, 4, n=3)
    assert _trajectory(city, 4, n=3, phases=(1, 2, 0)) == ref
    assert _trajectory(city, 4, n=3, phases=(2, 0, 1)) == ref


def test_primitive_static_world_matches_the_sdf(city):
    """The fast static world (fixed rigid bodies from the description) has the SDF's geometry and names."""
    starts = [(x, y, z) for x in (-60.0, -17.5, 20.0, 52.5) for y in (-35.0, 0.0, 30.0) for z in (0.0, 5.0)]
    fast = PhysicsCore(city, starts, CoreConfig(static_world="primitives"))
    sdf = PhysicsCore(city, starts, CoreConfig(static_world="sdf"))
    try:
        assert sorted(n for n in fast.names.values() if not n.startswith("uav_")) == sorted(
            n for n in city.model_names() if not n.startswith("road"))
        assert sorted(fast.names.values()) == sorted(n for n in sdf.names.values() if not n.startswith("road"))
        hits = 0
        for a, b in zip(fast.drones, sdf.drones):
            for ra, rb in zip(a.ranges, b.ranges):
                assert (ra == math.inf) == (rb == math.inf)
                if ra != math.inf:
                    hits += 1
                    assert ra == pytest.approx(rb, abs=0.1)  # cylinders are hulls in the SDF path
        assert hits > 50
    finally:
        fast.close()
        sdf.close()


# -- ground effect and downwash ----------------------------------------------------------------------
def test_ground_effect_is_cheeseman_bennett_and_fades_with_height():
    r = vehicle.ROTOR_RADIUS_M
    assert aero.ground_effect(r) == pytest.approx(1.0 / (1.0 - 1.0 / 16.0))
    assert aero.ground_effect(0.0) == aero.ground_effect(r / 2) == pytest.approx(1.0 / (1.0 - 0.25))  # clamped
    assert aero.ground_effect(10.0) == pytest.approx(1.0, abs=1e-4)
    hs = [0.1, 0.2, 0.35, 0.5, 1.0, 2.0]
    assert all(aero.ground_effect(a) > aero.ground_effect(b) for a, b in zip(hs, hs[1:]))


def test_wake_is_strongest_right_below_and_fades_with_depth_and_offset():
    hover = vehicle.MASS_KG * vehicle.GRAVITY_MPS2
    w = aero.wake_speed
    assert w(hover, 0.5, 0.0) > w(hover, 3.0, 0.0) > w(hover, 10.0, 0.0) > 0.0
    assert w(hover, 3.0, 0.0) > w(hover, 3.0, 0.5) > w(hover, 3.0, 1.0)
    assert w(hover, -1.0, 0.0) == 0.0 and w(hover, 25.0, 0.0) == 0.0 and w(0.0, 3.0, 0.0) == 0.0
    assert w(hover, 3.0, 5.0) == 0.0  # far beside: nothing
    # momentum theory: the far wake of a hovering 2 kg quad with 4 x 10" rotors is ~12.5 m/s
    assert w(hover, 1e-6, 0.0) == pytest.approx(12.5, abs=0.3)
    # only the vehicle below feels it
    assert aero.wakes([(0.0, 0.0, 10.0), (0.2, 0.0, 7.0), (8.0, 0.0, 7.0)], [hover, hover, hover]) == \
        [0.0, pytest.approx(w(hover, 3.0, 0.2)), 0.0]


def test_a_vehicle_hovering_under_another_is_pushed_down(city):
    """The same hover command, one vehicle 3 m under another vs. the same pair 20 m apart."""
    u = [vehicle.HOVER_THROTTLE] * 4

    def lower_after(starts):
        with _core(city, starts) as c:
            for d in c.drones:
                d.motor[:] = u
            _fly(c, [u, u], 250)  # 1 s
            return c.drones[1].pos[2] - (starts[1][2] + vehicle.COLLISION_RADIUS_M)

    under = lower_after([(-1.0, 5.0, 13.0), (-1.0, 5.0, 10.0)])
    apart = lower_after([(-1.0, 25.0, 13.0), (-1.0, 5.0, 10.0)])
    assert apart == pytest.approx(0.0, abs=0.01)
    assert under < -0.1  # sinking in the wake


def test_ground_effect_lifts_a_hovering_vehicle_near_the_ground(city):
    with _core(city, [(-1.0, 5.0, 0.05)]) as c:  # rotors ~0.4 m up: ~0.6% more thrust than far from the ground
        d = c.drones[0]
        d.motor[:] = [vehicle.HOVER_THROTTLE] * 4
        z0 = d.pos[2]
        _fly(c, [[vehicle.HOVER_THROTTLE] * 4], 250)
        assert d.pos[2] > z0 + 0.005 and d.thrust_n > vehicle.MASS_KG * vehicle.GRAVITY_MPS2


@pytest.mark.parametrize("ray_hz", [10, 250])
def test_every_ray_cast_is_reported_once_with_the_next_step_stamped_with_its_own_time(city, ray_hz):
    """end_step casts the rays of the vehicles due; the next step's readings carry them (UPD_RANGES), with
    ``ranges_usec`` the time of the positions they saw; the first readings carry the start-up cast."""
    with PhysicsCore(city, w.start_positions(city, 3), CoreConfig(ray_hz=ray_hz)) as c:
        assert all(d.updated & core_mod.UPD_RANGES and d.ranges_usec == 0 for d in c.drones)
        casts = {i: [] for i in range(3)}  # vehicle -> (cast time, ranges) in cast order
        reports = {i: [] for i in range(3)}
        late = {i: [] for i in range(3)}
        for k in range(120):
            for i in range(3):
                c.set_motor_commands(i, [0.7 + 0.01 * i] * 4)
            c.advance()
            for i in range(3):
                c.finish_drone(i)
                d = c.drones[i]
                if d.updated & core_mod.UPD_RANGES:
                    reports[i].append((d.ranges_usec, list(d.ranges)))
            c.end_step()
            for i, d in enumerate(c.drones):
                if (c.step_count - i) % (250 // ray_hz) == 0:  # vehicle i's rays, cast by this end_step
                    casts[i].append((c.time_usec, list(d.ranges_cast)))
                if d.updated & core_mod.UPD_RANGES:  # read after end_step too, as real time packs its frames
                    late[i].append((d.ranges_usec, list(d.ranges)))
        every = 250 // ray_hz
        for i in range(3):
            cast_steps = [k for k in range(1, 121) if k % every == i % every]
            assert [t for t, _ in casts[i]] == [k * c.dt_us for k in cast_steps]
            assert reports[i] == [x for x in casts[i] if x[0] < 120 * c.dt_us]  # each once, the next step
            assert late[i] == reports[i]
