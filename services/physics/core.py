"""The physics core: PyBullet DIRECT stepping quadrotors in the urban world (pure: no Zenoh, no clock).

``PhysicsCore(world, starts, CoreConfig(...))`` loads the world's SDF, spawns one body per
vehicle and then, per ``step()``: first-order motor lag, rotor thrust and torques through
``vehicle.allocation_matrix()``, drag on airspeed (steady wind + optional seeded gusts),
one ``stepSimulation``, contact detection (events once per contact start, named by model) and
the sensors that are due. Rates (validated to divide the physics rate):

    IMU (accel, gyro)             every step (rate_hz, 250 Hz)
    barometer, magnetometer       baro_mag_hz (50 Hz)
    GPS                           gps_hz (10 Hz)
    proximity (16 rays, 30 m)     ray_hz (10 Hz), vehicle i cast at the end of the steps k with
                                  k % (rate/ray_hz) == i % (rate/ray_hz), in step k+1's readings

Positions are the body centre in world ENU; a vehicle resting on the ground has its centre at
``z = vehicle.COLLISION_RADIUS_M`` (a start position z is the ground under it).
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from dataclasses import dataclass, field

import pybullet as pb

from services.common import vehicle

from . import aero, world as world_mod
from .frames import rot_from_xyzw, rotate, rotate_t
from .sensors import NoiseParams, SensorSuite, specific_force_enu

GROUND_NAME = "ground"
GROUND_CRASH_SPEED_MPS = 2.0  # touching the ground faster than this is a collision (a landing is not)
# Bullet's solver stops a falling body a step before its contact is within CONTACT_DISTANCE_M, so the
# crash speed is the fastest of the last few steps, not the one just before the contact counts
IMPACT_WINDOW_STEPS = 4
_CRASH_SPEED_SQ = GROUND_CRASH_SPEED_MPS ** 2
WAKE_HZ = 50  # how often the downwash between vehicles is recomputed (pairs: O(N^2) in Python)
CONTACT_DEBOUNCE_S = 0.2  # a pair must be apart this long before a new contact start is reported
CONTACT_DISTANCE_M = 1e-3


class CoreError(ValueError):
    """Bad core configuration; the message names the field."""


@dataclass(frozen=True)
class CoreConfig:
    rate_hz: int = 250
    seed: int = 0
    gusts: bool = False
    gust_sigma_mps: float = 1.0
    gust_tau_s: float = 2.0
    noise: NoiseParams = field(default_factory=NoiseParams)
    baro_mag_hz: int = 50
    gps_hz: int = 10
    ray_hz: int = 10
    ray_count: int = 16
    ray_range_m: float = 30.0
    ray_threads: int = 1
    # "primitives": static models built from the world description as fixed rigid bodies (maximal
    # coordinates: stepSimulation ~3x cheaper than loadSDF's 35 fixed multibodies); "sdf": pybullet.loadSDF
    # of the generated SDF. Same geometry and names either way (tests compare them).
    static_world: str = "primitives"

    def validate(self) -> None:
        if not isinstance(self.rate_hz, int) or self.rate_hz <= 0 or 1_000_000 % self.rate_hz:
            raise CoreError(f"rate_hz: {self.rate_hz!r} must be a positive integer dividing 1e6 (exact microseconds)")
        for name in ("baro_mag_hz", "gps_hz", "ray_hz"):
            hz = getattr(self, name)
            if not isinstance(hz, int) or hz <= 0 or self.rate_hz % hz:
                raise CoreError(f"{name}: {hz!r} must be a positive integer dividing rate_hz={self.rate_hz}")
        if self.ray_count < 1:
            raise CoreError(f"ray_count: {self.ray_count!r} must be >= 1")
        if not 1.0 < self.ray_range_m < math.inf:  # NaN fails too
            raise CoreError(f"ray_range_m: {self.ray_range_m!r} must be a finite number > 1")
        if not 0.0 <= self.gust_sigma_mps < math.inf:
            raise CoreError(f"gust_sigma_mps: {self.gust_sigma_mps!r} must be a finite number >= 0")
        if not 0.0 < self.gust_tau_s < math.inf:
            raise CoreError(f"gust_tau_s: {self.gust_tau_s!r} must be a finite number > 0")
        if self.static_world not in ("primitives", "sdf"):
            raise CoreError(f"static_world: {self.static_world!r} is not 'primitives' or 'sdf'")


@dataclass
class Drone:
    """Mutable per-vehicle state; sensors hold the latest reading of each (see ``updated``)."""

    uav_id: int
    body: int
    suite: SensorSuite
    cmd: list = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])  # commanded, 0..1
    motor: list = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])  # lagged state, 0..1
    pos: tuple = (0.0, 0.0, 0.0)
    quat: tuple = (0.0, 0.0, 0.0, 1.0)  # pybullet x y z w, FLU -> ENU
    vel: tuple = (0.0, 0.0, 0.0)
    prev_vel: tuple = (0.0, 0.0, 0.0)
    fast_step: int = -(1 << 30)  # the last step that ended at GROUND_CRASH_SPEED_MPS or faster
    ang_vel_world: tuple = (0.0, 0.0, 0.0)
    rot: tuple = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    grounded: bool = True
    collided: bool = False
    airspeed_mps: float = 0.0
    thrust_n: float = 0.0  # total rotor thrust of the last step (ground effect included)
    # latest sensor readings
    imu: tuple = (0.0,) * 6  # ax ay az (m/s^2) gx gy gz (rad/s), FRD
    mag: tuple = (0.0, 0.0, 0.0)  # gauss, FRD
    baro: tuple = (0.0, 0.0, 0.0)  # hPa, m AMSL, degC
    gps: tuple = (0.0,) * 6  # lat deg, lon deg, alt m AMSL, vn ve vd m/s
    ranges: list = field(default_factory=list)  # m; inf: nothing within range. index 0 ahead, clockwise
    updated: int = 0  # bit 0 imu, 1 baro+mag, 2 gps, 3 ranges (this step)
    ranges_usec: int = 0  # sim time of the positions the rays in ``ranges`` saw: OBSTACLE_DISTANCE's time_usec
    ranges_cast: list = field(default_factory=list)  # rays cast by end_step, reported with the next step

    def ang_vel_frd(self) -> tuple:
        x, y, z = rotate_t(self.rot, self.ang_vel_world)
        return (x, -y, -z)

    def ang_vel_flu(self) -> tuple:
        return rotate_t(self.rot, self.ang_vel_world)


UPD_IMU, UPD_BARO_MAG, UPD_GPS, UPD_RANGES = 1, 2, 4, 8


@dataclass(frozen=True)
class Contact:
    """A contact start: vehicle ``uav_id`` touched ``other`` at ``pos_enu_m``."""

    uav_id: int
    other: str
    pos_enu_m: tuple
    other_uav: int | None = None  # ``other`` is this vehicle (a vehicle-vehicle contact)


@contextlib.contextmanager
def _quiet_stdout():
    """pybullet's C importer prints warnings on fd 1; keep service logs clean."""
    try:
        fd = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)


def _load_sdf(world: world_mod.WorldDescription, cid: int) -> dict[int, str]:
    with tempfile.TemporaryDirectory(prefix="skylane-world-") as tmp:
        path = os.path.join(tmp, "world.sdf")
        world_mod.write(world, path)
        with _quiet_stdout():
            bodies = pb.loadSDF(path, physicsClientId=cid)
    return {b: pb.getBodyInfo(b, physicsClientId=cid)[1].decode() for b in bodies}


def _build_static(world: world_mod.WorldDescription, cid: int) -> dict[int, str]:
    """The SDF's collision geometry as fixed rigid bodies (roads have none: they are visual only)."""
    names = {}

    def add(name, shape, pos):
        body = pb.createMultiBody(0.0, shape, -1, pos, useMaximalCoordinates=True, physicsClientId=cid)
        names[body] = name

    g = world_mod.GROUND_HALF_M
    add(GROUND_NAME, pb.createCollisionShape(pb.GEOM_BOX, halfExtents=(g, g, 0.5), physicsClientId=cid), (0, 0, -0.5))
    for m in (*world.buildings, *world.pedestrians):
        half = (m.size_m[0] / 2, m.size_m[1] / 2, m.size_m[2] / 2)
        add(m.name, pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=cid), m.center_enu_m)
    for t in world.trees:
        add(t.name, pb.createCollisionShape(pb.GEOM_CYLINDER, radius=t.radius_m, height=t.height_m,
                                            physicsClientId=cid), t.center_enu_m)
    return names


class PhysicsCore:
    def __init__(self, world: world_mod.WorldDescription, starts: list, config: CoreConfig = CoreConfig(),
                 wind_enu_mps: tuple | None = None, start_yaw_enu_rad: float = math.pi / 2):
        config.validate()
        self.config = config
        self.world = world
        self.dt = 1.0 / config.rate_hz
        self.dt_us = 1_000_000 // config.rate_hz
        self.step_count = 0
        self.wind_steady = tuple(wind_enu_mps if wind_enu_mps is not None else world.wind_enu_mps)
        self.wind = self.wind_steady
        self._gust = aero.GustModel(config.seed * 7919 + 17, config.gust_sigma_mps, config.gust_tau_s) \
            if config.gusts else None
        self._alpha = aero.motor_lag_alpha(self.dt)
        self._every_bm = config.rate_hz // config.baro_mag_hz
        self._every_gps = config.rate_hz // config.gps_hz
        self._every_ray = config.rate_hz // config.ray_hz
        self._weight = vehicle.MASS_KG * vehicle.GRAVITY_MPS2
        self._every_wake = max(1, config.rate_hz // WAKE_HZ)
        self._wake: list[float] | None = None  # downward wake speed at each vehicle (m/s), WAKE_HZ
        self._debounce_steps = max(1, round(CONTACT_DEBOUNCE_S * config.rate_hz))

        cid = pb.connect(pb.DIRECT)
        self.cid = cid
        pb.setGravity(0, 0, -vehicle.GRAVITY_MPS2, physicsClientId=cid)
        pb.setTimeStep(self.dt, physicsClientId=cid)
        self.names: dict[int, str] = (_load_sdf if config.static_world == "sdf" else _build_static)(world, cid)
        self.ground_body = next((b for b, n in self.names.items() if n == GROUND_NAME), -1)

        r = vehicle.COLLISION_RADIUS_M
        shape = pb.createCollisionShape(pb.GEOM_SPHERE, radius=r, physicsClientId=cid)
        qz = (0.0, 0.0, math.sin(start_yaw_enu_rad / 2), math.cos(start_yaw_enu_rad / 2))
        self.drones: list[Drone] = []
        self._by_body: dict[int, Drone] = {}
        for i, s in enumerate(starts):
            pos = (float(s[0]), float(s[1]), float(s[2]) + r)
            body = pb.createMultiBody(vehicle.MASS_KG, shape, -1, pos, qz, physicsClientId=cid)
            pb.changeDynamics(body, -1, lateralFriction=1.0, rollingFriction=0.1, spinningFriction=0.05,
                              linearDamping=0.0, angularDamping=0.0, restitution=0.0,
                              localInertiaDiagonal=vehicle.INERTIA_KGM2, physicsClientId=cid)
            suite = SensorSuite(config.seed, i, config.noise, world.origin_alt_m, world.origin_lat_deg,
                                world.origin_lon_deg, gps_period_s=1.0 / config.gps_hz)
            d = Drone(uav_id=i, body=body, suite=suite)
            d.pos, d.quat = pos, qz
            d.rot = rot_from_xyzw(qz)
            d.ranges = [math.inf] * config.ray_count
            d.ranges_cast = [math.inf] * config.ray_count
            self.names[body] = f"uav_{i}"
            self.drones.append(d)
            self._by_body[body] = d
        self._active: dict[tuple[int, int], int] = {}  # (drone body, other body) -> last step seen in contact
        n = config.ray_count
        self._ray_dirs = [(math.cos(2 * math.pi * k / n), math.sin(2 * math.pi * k / n)) for k in range(n)]
        self._ray_r0 = r + 0.15
        # rays are staggered: vehicle i casts after the steps k with k % every == i % every
        self._ray_groups = [[d for d in self.drones if d.uav_id % self._every_ray == ph]
                            for ph in range(self._every_ray)]
        pb.performCollisionDetection(physicsClientId=cid)  # build the broadphase: the first rays hit
        self._cast_rays(self.drones)
        for d in self.drones:
            self._sense_drone(d, 0, first=True)

    # -- inputs ------------------------------------------------------------------------------
    def set_motor_commands(self, uav_id: int, cmd) -> None:
        """Normalised motor commands 0..1 in PX4 motor order (clamped; NaN -> 0)."""
        c = self.drones[uav_id].cmd
        for k in range(4):
            v = cmd[k]
            c[k] = 0.0 if not v > 0.0 else (1.0 if v > 1.0 else float(v))

    # -- time ----------------------------------------------------------------------------------
    @property
    def t_sim_s(self) -> float:
        return self.step_count * self.dt

    @property
    def time_usec(self) -> int:
        return self.step_count * self.dt_us

    # -- stepping ------------------------------------------------------------------------------
    def step(self) -> list[Contact]:
        """Advance one physics step; returns the contact starts of this step.

        The same as the phases in order: ``advance``, ``finish_drone`` for each vehicle (any order),
        ``end_step``. Lockstep runs the phases itself, so that each vehicle's sensor frame goes out before
        the next vehicle's is computed; the results are the same to the bit."""
        self.advance()
        for i in range(len(self.drones)):
            self.finish_drone(i)
        return self.end_step()

    def advance(self) -> None:
        """Apply every vehicle's rotor, drag and wind forces from its motor command, and step the world."""
        if self._gust is not None:
            self.wind = aero.wind_at(self.wind_steady, self._gust.sample(self.dt))
        drones = self.drones
        if len(drones) > 1 and self.step_count % self._every_wake == 0:
            # the wakes between vehicles, from the positions and thrusts of the step before
            w = aero.wakes([d.pos for d in drones], [d.thrust_n for d in drones])
            self._wake = w if any(w) else None
        wake = self._wake
        wx, wy, wz = self.wind
        alpha, weight, cid = self._alpha, self._weight, self.cid
        apply_f, apply_t, wf = pb.applyExternalForce, pb.applyExternalTorque, pb.WORLD_FRAME
        for k, d in enumerate(drones):
            aero.motor_lag(d.motor, d.cmd, alpha)
            t_tot, tx, ty, tz = aero.body_wrench(aero.rotor_thrusts(d.motor))
            ge = aero.ground_effect(d.pos[2])  # the rotors' height above the ground plane (roofs not modelled)
            t_tot, tx, ty = t_tot * ge, tx * ge, ty * ge
            d.thrust_n = t_tot
            r = d.rot
            vx, vy, vz = d.vel
            # airspeed: ground velocity - wind, the wind including the downwash of vehicles above
            fx, fy, fz = aero.drag_force((vx - wx, vy - wy, vz - wz + (wake[k] if wake else 0.0)))
            if d.grounded and t_tot < weight:
                fx = fy = 0.0  # a landed vehicle's friction holds it against the wind
            # thrust along body +z (FLU) = third column of r; torque FRD -> FLU (x, -y, -z) -> world
            apply_f(d.body, -1, (r[2] * t_tot + fx, r[5] * t_tot + fy, r[8] * t_tot + fz), d.pos, wf,
                    physicsClientId=cid)
            if tx or ty or tz:
                apply_t(d.body, -1, rotate(r, (tx, -ty, -tz)), wf, physicsClientId=cid)
        pb.stepSimulation(physicsClientId=cid)
        self.step_count += 1

    def finish_drone(self, uav_id: int) -> None:
        """After ``advance``: vehicle ``uav_id``'s new state and its sensor readings of this step."""
        d = self.drones[uav_id]
        cid = self.cid
        d.prev_vel = v = d.vel
        if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] >= _CRASH_SPEED_SQ:
            d.fast_step = self.step_count
        d.pos, d.quat = pb.getBasePositionAndOrientation(d.body, physicsClientId=cid)
        d.vel, d.ang_vel_world = pb.getBaseVelocity(d.body, physicsClientId=cid)
        d.rot = rot_from_xyzw(d.quat)
        self._sense_drone(d, self.step_count)

    def end_step(self) -> list[Contact]:
        """After every ``finish_drone`` of the step: contacts (ground, collisions), and the proximity rays
        of the vehicles due at this step; returns the contact starts. The rays see this step's positions
        and are reported with the next step's readings (``ranges_usec``: 4 ms older), so that lockstep
        casts them after the sensor frames are out, not before."""
        events = self._contacts()
        due = self._ray_groups[self.step_count % self._every_ray]
        if due:
            self._cast_rays(due)
        return events

    def _contacts(self) -> list[Contact]:
        k = self.step_count
        by_body, ground = self._by_body, self.ground_body
        for d in self.drones:
            d.grounded = False
        touching: set[tuple[int, int]] = set()
        for c in pb.getContactPoints(physicsClientId=self.cid):
            if c[8] > CONTACT_DISTANCE_M:
                continue
            a, b = c[1], c[2]
            if a in by_body:
                touching.add((a, b))
            if b in by_body:
                touching.add((b, a))
        events = []
        active = self._active
        for pair in touching:
            d = by_body[pair[0]]
            if pair[1] == ground:
                d.grounded = True
            last = active.get(pair)
            active[pair] = k
            if last is not None and k - last <= self._debounce_steps:
                continue  # an ongoing contact
            if pair[1] == ground and k - d.fast_step >= IMPACT_WINDOW_STEPS:
                continue  # a landing or resting, not a crash
            d.collided = True
            o = by_body.get(pair[1])
            events.append(Contact(d.uav_id, self.names.get(pair[1], f"body_{pair[1]}"), d.pos,
                                  o.uav_id if o is not None else None))
        if len(active) > 64 * (len(self.drones) + 1):
            for pair in [p for p, last in active.items() if k - last > self._debounce_steps]:
                del active[pair]
        events.sort(key=lambda e: (e.uav_id, e.other))
        return events

    def _sense_drone(self, d: Drone, k: int, first: bool = False) -> None:
        """Vehicle ``d``'s sensor readings at step ``k`` (IMU every step, the others at their rates)."""
        bm = first or k % self._every_bm == 0
        gps = first or k % self._every_gps == 0
        s = d.suite
        d.imu = s.imu(specific_force_enu(d.vel, d.prev_vel, self.dt), d.rot, d.ang_vel_frd())
        wx, wy, wz = self.wind
        vx, vy, vz = d.vel
        d.airspeed_mps = math.sqrt((vx - wx) ** 2 + (vy - wy) ** 2 + (vz - wz) ** 2)
        flags = UPD_IMU
        if bm:
            d.mag = s.mag(d.rot)
            d.baro = s.baro(d.pos[2])
            flags |= UPD_BARO_MAG
        if gps:
            d.gps = s.gps(d.pos, d.vel)
            flags |= UPD_GPS
        # rays are staggered: vehicle i casts at the end of the steps k with k % every == i % every, so
        # the cost is spread over the steps (each vehicle still at ray_hz); reported one step later
        if first or (k > 1 and (k - 1 - d.uav_id) % self._every_ray == 0):  # cast by end_step(k - 1): read now
            d.ranges, d.ranges_cast = d.ranges_cast, d.ranges
            d.ranges_usec = 0 if first else (k - 1) * self.dt_us
            flags |= UPD_RANGES
        d.updated = flags

    def _cast_rays(self, drones: list[Drone]) -> None:
        n = self.config.ray_count
        rng, r0 = self.config.ray_range_m, self._ray_r0
        froms, tos = [], []
        for d in drones:
            r = d.rot
            h = math.hypot(r[0], r[3])
            ca, sa = (r[0] / h, r[3] / h) if h > 1e-6 else (1.0, 0.0)  # heading in the horizontal plane
            x, y, z = d.pos
            for co, so in self._ray_dirs:  # clockwise from the heading, seen from above
                ux, uy = ca * co + sa * so, sa * co - ca * so
                froms.append((x + r0 * ux, y + r0 * uy, z))
                tos.append((x + rng * ux, y + rng * uy, z))
        hits = pb.rayTestBatch(froms, tos, numThreads=self.config.ray_threads, physicsClientId=self.cid)
        sigma = self.config.noise.range_m
        span = rng - r0
        for i, d in enumerate(drones):
            out = d.ranges_cast
            z = d.suite.ranges.take(n)
            for k in range(n):
                h = hits[i * n + k]
                out[k] = math.inf if h[0] < 0 else max(0.0, r0 + h[2] * span + sigma * z[k])

    # -- outputs -------------------------------------------------------------------------------
    def close(self) -> None:
        with contextlib.suppress(Exception):
            pb.disconnect(physicsClientId=self.cid)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
