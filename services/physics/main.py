"""``skylane physics``: the physics server (PyBullet + PX4 HIL over Zenoh). Builds settings, runs the adapter."""

from __future__ import annotations

import argparse
import logging

from services.common import keys, runtime
from services.common.zenoh_settings import SettingsError, ZenohSettings

from . import runspec, world as world_mod
from .adapter import PhysicsAdapter, PhysicsSettings

log = logging.getLogger("skylane.physics")


def parser() -> argparse.ArgumentParser:
    d = PhysicsSettings()
    p = argparse.ArgumentParser(prog="skylane physics", description=__doc__)
    p.add_argument("--drones", type=int, default=d.drones, help="vehicles of the default run")
    p.add_argument("--world", metavar="FILE", help="world SDF from `skylane world generate` (default: generated)")
    p.add_argument("--clock", choices=runspec.CLOCKS, default=d.clock)
    p.add_argument("--run", default=d.run_id, help="run id of the default run")
    p.add_argument("--rate-hz", type=int, default=d.rate_hz, help="physics rate (sim time)")
    p.add_argument("--telemetry-hz", type=int, default=d.telemetry_hz, help="state/world_state/clock rate (sim time)")
    p.add_argument("--gps-hz", type=int, default=d.gps_hz)
    p.add_argument("--state-hz", type=int, default=d.state_hz, help="HIL_STATE_QUATERNION rate")
    p.add_argument("--lockstep-timeout-s", type=float, default=d.lockstep_timeout_s,
                   help="wall seconds a live vehicle may take to answer before it is declared lost")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--wait-for", type=int, default=d.wait_for,
                   help="lockstep: the first run does not start stepping before this many autopilots are live")
    p.add_argument("--gusts", action="store_true", help="seeded wind gusts on top of the steady wind")
    p.add_argument("--idle", action="store_true", help="start with no run (wait for @ctl/physics/start)")
    p.add_argument("--express", action="store_true",
                   help="sim_sensor puts express (unbatched), blocking, real-time priority; measured no faster "
                        "on a loaded 2-core machine, so off by default")
    p.add_argument("--step-in-main", action="store_true",
                   help="lockstep: the main thread steps (default: the callback of the last actuator reply "
                        "steps, which saves a thread hand-off per step)")
    p.add_argument("--actuator-sub", choices=["per-vehicle", "wildcard"], default=d.actuator_sub,
                   help="one sim_actuator subscriber per vehicle, or one wildcard subscriber for all")
    p.add_argument("--realtime-batch", type=int, default=d.realtime_batch, metavar="K",
                   help="real time: put each vehicle's sensor frames every K steps, all K steps' frames in one "
                        "payload (fewer messages and wake-ups for many vehicles; commands then change every K "
                        "steps). Lockstep always exchanges per step")
    p.add_argument("--realtime-callbacks", action="store_true",
                   help="real time: handle actuator replies in Zenoh callbacks as they arrive (default: with the "
                        "wildcard subscriber, the main thread drains them from a FIFO right before each step)")
    p.add_argument("--gps-bias-xy-m", type=float, default=d.gps_bias_xy_m, metavar="M",
                   help="GPS position error that wanders (first-order Gauss-Markov): its horizontal spread "
                        "(default 0: off; about 1 in PX4 SITL)")
    p.add_argument("--gps-bias-z-m", type=float, default=d.gps_bias_z_m, metavar="M",
                   help="... its vertical spread (default 0: off; about 2 in PX4 SITL)")
    p.add_argument("--gps-bias-tau-s", type=float, default=d.gps_bias_tau_s, metavar="S",
                   help="... its correlation time (default %(default)s s)")
    p.add_argument("--log-level", default="INFO")
    ZenohSettings.add_arguments(p)
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    runtime.setup_logging(args.log_level)
    try:
        zs = ZenohSettings.from_args(args)
        settings = PhysicsSettings(
            drones=args.drones, world_file=args.world, clock=args.clock, run_id=args.run, rate_hz=args.rate_hz,
            telemetry_hz=args.telemetry_hz, gps_hz=args.gps_hz, state_hz=args.state_hz,
            lockstep_timeout_s=args.lockstep_timeout_s, seed=args.seed, wait_for=args.wait_for, gusts=args.gusts,
            express=args.express, step_in_callback=not args.step_in_main,
            actuator_sub=args.actuator_sub, realtime_drain=not args.realtime_callbacks,
            realtime_batch=args.realtime_batch, gps_bias_xy_m=args.gps_bias_xy_m, gps_bias_z_m=args.gps_bias_z_m,
            gps_bias_tau_s=args.gps_bias_tau_s)
        settings.validate()
        world = world_mod.load(args.world) if args.world else world_mod.generate(world_mod.WorldParams(seed=args.seed))
        initial = None if args.idle else runspec.default_spec(settings.run_id, world, settings.drones, settings.clock,
                                                              settings.seed, settings.gusts)
    except (SettingsError, world_mod.WorldError, keys.KeyError_, ValueError) as exc:
        log.error("%s", exc)
        return 2
    stop = runtime.shutdown_event()
    with runtime.session_scope(zs) as session:
        adapter = PhysicsAdapter(session, settings, world)
        try:
            adapter.declare()
            log.info("physics up: %s clock, %d Hz, run %s, %d drones", settings.clock, settings.rate_hz,
                     settings.run_id if initial else "(none)", settings.drones)
            adapter.run_forever(stop, initial)
        finally:
            adapter.close()
    log.info("physics stopped")
    return 0
