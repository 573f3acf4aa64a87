"""MAVSDK, PX4's own SDK (its C++ core, bundled in the wheel), flies a Skylane autopilot as it would a PX4.

Not in the default run: it needs the ``interop`` extra (``make test-interop``).
"""

import asyncio
import contextlib
import math
import time

import pytest

from services.deploy.harness import local_stack

pytestmark = [pytest.mark.integration, pytest.mark.interop]

M_PER_DEG_LAT = 111_320.0


@contextlib.asynccontextmanager
async def _autopilot(port: int):
    """MAVSDK as a ground station on the vehicle's offboard port: its first autopilot."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=30.0)
        assert system is not None, "MAVSDK found no autopilot"
        yield system


async def _ready_at(tel) -> tuple[float, float]:
    """Once the vehicle has a global position and home and is armable: its latitude, longitude."""
    async for h in tel.subscribe_health():
        if h.is_global_position_ok and h.is_home_position_ok and h.is_armable:
            break
    async for p in tel.subscribe_position():
        return p.latitude_deg, p.longitude_deg


async def _fly(port: int) -> dict:
    from mavsdk.asyncio.plugins.action.action import ActionAsync
    from mavsdk.asyncio.plugins.mission.mission import MissionAsync
    from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync
    from mavsdk.plugins.mission.mission import MissionItem, MissionPlan

    out: dict = {}
    async with _autopilot(port) as system:
        out["system_id"] = await system.get_system_id()
        tel, act, mis = TelemetryAsync(system), ActionAsync(system), MissionAsync(system)
        lat0, lon0 = await _ready_at(tel)
        north = lat0 + 3.0 / M_PER_DEG_LAT  # 3 m north: the start street
        plan = MissionPlan([
            MissionItem(latitude_deg=lat0, longitude_deg=lon0, relative_altitude_m=6.0, speed_m_s=3.0,
                        is_fly_through=False, acceptance_radius_m=1.0, vehicle_action=MissionItem.VehicleAction.TAKEOFF),
            MissionItem(latitude_deg=north, longitude_deg=lon0, relative_altitude_m=6.0, speed_m_s=3.0,
                        is_fly_through=False, acceptance_radius_m=1.0, loiter_time_s=1.0),
            MissionItem(latitude_deg=north, longitude_deg=lon0, relative_altitude_m=0.0, is_fly_through=False,
                        vehicle_action=MissionItem.VehicleAction.LAND)])
        await mis.set_return_to_launch_after_mission(False)
        await mis.upload_mission(plan)
        out["downloaded"] = len((await mis.download_mission()).mission_items)
        await act.arm()
        await mis.start_mission()
        progress, t0 = [], time.monotonic()
        async for pr in mis.subscribe_mission_progress():
            progress.append((pr.current, pr.total))
            if pr.current == pr.total or time.monotonic() - t0 > 90:
                break
        out["progress"] = progress
        async for armed in tel.subscribe_armed():
            if not armed or time.monotonic() - t0 > 120:
                out["disarmed"] = not armed
                break
        async for p in tel.subscribe_position():
            out["end_north_m"] = (p.latitude_deg - lat0) * M_PER_DEG_LAT
            out["end_east_m"] = (p.longitude_deg - lon0) * M_PER_DEG_LAT * math.cos(math.radians(lat0))
            out["end_rel_alt_m"] = p.relative_altitude_m
            break
    return out


def _run_against_a_stack(world_watch, flight, timeout_s: float):
    """Run the MAVSDK coroutine ``flight(port)`` against a one-vehicle real-time stack; (its result, the
    stack's last WorldState)."""
    pytest.importorskip("mavsdk")
    with local_stack(drones=1, clock="realtime", udp=True) as stack:
        ww = world_watch(stack.session, stack.cfg.run)
        assert ww.wait(lambda ws: ws.vehicles and ws.vehicles[0].alive, 30)
        out = asyncio.run(asyncio.wait_for(flight(stack.cfg.udp_offboard_base), timeout_s))
        return out, ww.last


def test_mavsdk_uploads_a_mission_arms_starts_it_and_the_vehicle_lands_at_the_last_item(world_watch):
    out, last = _run_against_a_stack(world_watch, _fly, 180)
    assert out["system_id"] == 1
    assert out["downloaded"] == 3  # MAVSDK reassembles its own items from the downloaded MAVLink items
    assert out["progress"][-1] == (3, 3) and [c for c, _ in out["progress"]] == sorted(c for c, _ in out["progress"])
    assert out["disarmed"], "not disarmed after the landing"
    assert abs(out["end_north_m"] - 3.0) < 1.0 and abs(out["end_east_m"]) < 1.0
    assert abs(out["end_rel_alt_m"]) < 0.5
    assert not last.vehicles[0].collided


async def _action_param_offboard(port: int) -> dict:
    from mavsdk.asyncio.plugins.action.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.param.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard.offboard import PositionGlobalYaw, PositionNedYaw, VelocityNedYaw

    async def ned(tel):
        async for pv in tel.subscribe_position_velocity_ned():
            return pv.position

    async def mode(tel):
        async for fm in tel.subscribe_flight_mode():
            return int(fm)

    out: dict = {}
    async with _autopilot(port) as s:
        tel, act, off, par = TelemetryAsync(s), ActionAsync(s), OffboardAsync(s), ParamAsync(s)
        async for h in tel.subscribe_health():
            if h.is_armable:
                break
        out["cruise"] = await par.get_param_float("MPC_XY_CRUISE")
        await act.set_takeoff_altitude(4.0)  # MIS_TAKEOFF_ALT over the parameter protocol
        out["takeoff_alt"] = await act.get_takeoff_altitude()
        await act.arm()
        await act.takeoff()
        await asyncio.sleep(7.0)
        p = await ned(tel)
        out["after_takeoff"] = (p.north_m, p.east_m, p.down_m)
        out["mode_after_takeoff"] = await mode(tel)
        await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await off.start()  # MAVSDK's pattern: one setpoint, then start (it streams at 20 Hz)
        out["mode_offboard"] = await mode(tel)
        await off.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(2.0)
        await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(1.0)
        p = await ned(tel)
        out["after_velocity"] = (p.north_m, p.east_m, p.down_m)
        await off.set_position_ned(PositionNedYaw(p.north_m, p.east_m + 2.0, p.down_m, 90.0))
        await asyncio.sleep(5.0)
        q = await ned(tel)
        out["after_position"] = (q.north_m - p.north_m, q.east_m - p.east_m, q.down_m - p.down_m)
        # a global position setpoint (SET_POSITION_TARGET_GLOBAL_INT): here, 1.5 m higher above home
        async for pos in tel.subscribe_position():
            here = pos
            break
        await off.set_position_global(PositionGlobalYaw(here.latitude_deg, here.longitude_deg,
                                                        here.relative_altitude_m + 1.5, 90.0,
                                                        PositionGlobalYaw.AltitudeType.REL_HOME))
        await asyncio.sleep(4.0)
        g = await ned(tel)
        out["after_global"] = (g.north_m - q.north_m, g.east_m - q.east_m, g.down_m - q.down_m)
        q = g
        await off.stop()
        # goto_location (MAV_CMD_DO_REPOSITION): 3 m south (back over the start street: north is a
        # building) and 1 m up from here, AMSL altitude
        async for pos in tel.subscribe_position():
            here = pos
            break
        await act.goto_location(here.latitude_deg - 3.0 / M_PER_DEG_LAT, here.longitude_deg,
                                here.absolute_altitude_m + 1.0, 0.0)
        await asyncio.sleep(6.0)
        r = await ned(tel)
        out["after_goto"] = (r.north_m - q.north_m, r.east_m - q.east_m, r.down_m - q.down_m)
        out["mode_goto"] = await mode(tel)
        await act.return_to_launch()
        t0 = time.monotonic()
        async for armed in tel.subscribe_armed():
            if not armed or time.monotonic() - t0 > 120:
                out["disarmed"] = not armed
                break
        p = await ned(tel)
        out["end"] = (p.north_m, p.east_m, p.down_m)
    return out


def test_mavsdk_params_action_offboard_velocity_and_position_goto_then_return_to_launch(world_watch):
    out, last = _run_against_a_stack(world_watch, _action_param_offboard, 240)
    assert out["cruise"] == pytest.approx(5.0)
    assert out["takeoff_alt"] == pytest.approx(4.0)
    assert -out["after_takeoff"][2] == pytest.approx(4.0, abs=0.5)
    assert out["mode_after_takeoff"] == 3 and out["mode_offboard"] == 7  # MAVSDK FlightMode HOLD, OFFBOARD
    assert 2.5 < out["after_velocity"][0] - out["after_takeoff"][0] < 6.0  # 2 m/s north for 2 s
    dn, de, dd = out["after_position"]
    assert abs(dn) < 0.5 and de == pytest.approx(2.0, abs=0.5) and abs(dd) < 0.5
    on, oe, od = out["after_global"]
    assert abs(on) < 0.5 and abs(oe) < 0.5 and od == pytest.approx(-1.5, abs=0.5)
    gn, ge, gd = out["after_goto"]
    assert gn == pytest.approx(-3.0, abs=0.6) and abs(ge) < 0.6 and gd == pytest.approx(-1.0, abs=0.6)
    assert out["mode_goto"] == 3  # HOLD (AUTO.LOITER), as PX4 after a reposition
    assert out["disarmed"] and math.hypot(out["end"][0], out["end"][1]) < 1.5  # home again
    assert not last.vehicles[0].collided


async def _geofence(port: int) -> dict:
    from mavsdk.asyncio.plugins.geofence.geofence import GeofenceAsync
    from mavsdk.asyncio.plugins.mission.mission import MissionAsync
    from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync
    from mavsdk.plugins.geofence.geofence import Circle, FenceType, GeofenceData, Point, Polygon
    from mavsdk.plugins.mission.mission import MissionItem, MissionPlan

    out: dict = {}
    async with _autopilot(port) as system:
        tel, geo, mis = TelemetryAsync(system), GeofenceAsync(system), MissionAsync(system)
        lat0, lon0 = await _ready_at(tel)
        dlat, dlon = 1.0 / M_PER_DEG_LAT, 1.0 / (M_PER_DEG_LAT * math.cos(math.radians(lat0)))
        square = [Point(lat0 + n * dlat, lon0 + e * dlon) for n, e in ((-40, -40), (-40, 40), (40, 40), (40, -40))]
        no_fly = Circle(Point(lat0 + 20 * dlat, lon0), 6.0, FenceType.EXCLUSION)
        await geo.upload_geofence(GeofenceData([Polygon(square, FenceType.INCLUSION)], [no_fly]))
        got = await geo.download_geofence()
        out["polygons"] = [(len(pg.points), pg.fence_type) for pg in got.polygons]
        out["circles"] = [(c.radius, c.fence_type) for c in got.circles]
        out["inclusion"], out["exclusion"] = FenceType.INCLUSION, FenceType.EXCLUSION

        async def mission_to(north_m: float) -> str:
            plan = MissionPlan([MissionItem(latitude_deg=lat0 + north_m * dlat, longitude_deg=lon0,
                                            relative_altitude_m=6.0, speed_m_s=3.0, is_fly_through=False,
                                            acceptance_radius_m=1.0)])
            await mis.upload_mission(plan)
            try:
                await mis.start_mission()  # AUTO.MISSION and arming
            except Exception as exc:  # MAVSDK's MissionError: the vehicle refused it
                return f"refused: {exc}"
            return "started"

        out["into_no_fly"] = await mission_to(20.0)
        out["beside_it"] = await mission_to(5.0)  # the same mission, 5 m north: outside the circle
        await geo.clear_geofence()
        out["after_clear"] = len((await geo.download_geofence()).circles)
    return out


def test_mavsdk_uploads_and_downloads_a_geofence_and_a_mission_into_its_no_fly_circle_is_refused(world_watch):
    out, last = _run_against_a_stack(world_watch, _geofence, 120)
    assert out["polygons"] == [(4, out["inclusion"])]
    assert out["circles"] == [(pytest.approx(6.0), out["exclusion"])]
    assert out["into_no_fly"].startswith("refused"), out["into_no_fly"]
    assert out["beside_it"] == "started"
    assert out["after_clear"] == 0
