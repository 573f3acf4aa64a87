"""The physics server's Zenoh adapter: declares every key at start, decode -> core -> encode.

Per step k and vehicle i: ONE put on ``uav/<i>/sim/sensor`` of concatenated MAVLink 2 frames
(HIL_SENSOR every step; HIL_GPS at ``gps_hz``; HIL_STATE_QUATERNION at ``state_hz``;
OBSTACLE_DISTANCE at the core's ``ray_hz``). The autopilot answers on ``uav/<i>/sim/actuator``
with HIL_ACTUATOR_CONTROLS whose ``time_usec`` equals the HIL_SENSOR it answers.

Lockstep: step k+1 happens once every live vehicle answered step k. A vehicle becomes live when
its token ``@live/autopilot/<i>`` appears or a reply arrives; it is lost (alive=False, motors
off) when its token goes (then only a new token revives it) or it does not answer within
``lockstep_timeout_s`` wall seconds (then its next reply revives it). While no vehicle is live
nothing steps, but the pending step's frames are offered at ``IDLE_CLOCK_S`` to every vehicle whose
token has not gone, so a timed-out (or just rebound) autopilot can answer and come back. A
vehicle that becomes live while a step is pending gets that step's sensor frames (again), and
the same bytes are re-sent once to a live vehicle that has not answered after half the timeout,
so an autopilot should answer a repeated ``time_usec`` again with the same reply (without
integrating it twice). Only the first reply carrying the pending ``time_usec`` counts.
Real time: steps on absolute wall deadlines, holding each vehicle's latest command; the replies
wait in a ring buffer that the main thread drains before each step. With ``realtime_batch`` K > 1 the
sensor put of a vehicle comes every K steps and carries the frames of all K (the autopilot answers
them in one put; the last reply counts).

Threads: Zenoh callbacks record replies, tokens and requests under one Condition. In lockstep
the callback that delivers the last reply of a step "claims" it (under the Condition) and steps
PyBullet itself, under ``_sim_lock``, then puts the next step's sensor frames before it publishes
telemetry: no thread hand-off on the critical path. The main thread runs the timeouts, re-sends,
commands and pauses, and steps when a claim was declined (paused, a command queued) or after a
vehicle was declared lost. Real time: the main thread does all stepping and publishing.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import threading
import time
from dataclasses import dataclass, field

import msgpack
import zenoh

from services.common import codec, keys, messages, runtime

from . import hil, runspec, sensors
from .core import CoreConfig, PhysicsCore

log = logging.getLogger("skylane.physics")

RESEND_FRACTION = 0.5  # re-send a pending step's frames once, after this fraction of the lockstep timeout
IDLE_CLOCK_S = 0.5  # Clock heartbeat (wall) while paused or waiting for autopilots
RTF_WINDOW_S = 1.0
REALTIME_MAX_LAG_S = 0.25  # further behind than this, real time re-bases its deadlines
CTL_REPLY_TIMEOUT_S = 20.0
SUMMARY_EVERY_S = 10.0  # an INFO line with step, sim time, RTF and live vehicles
ACT_FIFO_PER_VEHICLE = 256  # real-time actuator ring capacity per vehicle (~1 s of replies at 250 Hz)
MAX_LOCKSTEP_TIMEOUT_S = 3600.0
VERBS = ("pause", "resume", "status", "start", "stop")
_packer = msgpack.Packer(use_bin_type=True)


def _pack(wire: dict) -> bytes:
    """A message's wire map as msgpack, as ``codec.encode`` would (tests check the bytes)."""
    return _packer.pack(wire)


@dataclass
class PhysicsSettings:
    """One typed settings object for the process (built by main.py)."""

    drones: int = 3
    world_file: str | None = None
    clock: str = "lockstep"
    run_id: str = keys.DEFAULT_RUN
    rate_hz: int = 250
    telemetry_hz: int = 50
    gps_hz: int = 10
    state_hz: int = 50
    lockstep_timeout_s: float = 0.5
    seed: int = 0
    wait_for: int = 0
    gusts: bool = False
    service: str = "physics"
    express: bool = False  # sim_sensor puts: no batching, blocking congestion control, real-time priority
    step_in_callback: bool = True  # lockstep: the last reply's callback steps (False: the main thread steps)
    realtime_batch: int = 1  # real time: one sim_sensor put per vehicle every this many steps, carrying each step's
    # frames (fewer messages and wake-ups; the commands then change every k steps). Lockstep: always per step
    realtime_drain: bool = True  # real time: the main thread drains actuator replies from a FIFO (False: callbacks)
    actuator_sub: str = "wildcard"  # "wildcard": one subscriber for every vehicle (one callback thread, ~10%
    # less physics CPU at 30 vehicles); "per-vehicle": one subscriber (and Zenoh callback thread) each
    # the wandering GPS position error (sensors.NoiseParams): stationary spread horizontal and vertical (0: off),
    # and correlation time; for runs whose scenario sets none
    gps_bias_xy_m: float = sensors.NoiseParams.gps_bias_xy_m
    gps_bias_z_m: float = sensors.NoiseParams.gps_bias_z_m
    gps_bias_tau_s: float = sensors.NoiseParams.gps_bias_tau_s

    def noise(self) -> sensors.NoiseParams:
        """The sensors' noise: the defaults, with this process's GPS bias (ValueError naming a bad field)."""
        return sensors.NoiseParams(gps_bias_xy_m=self.gps_bias_xy_m, gps_bias_z_m=self.gps_bias_z_m,
                                   gps_bias_tau_s=self.gps_bias_tau_s)

    def validate(self) -> None:
        for name in ("drones", "rate_hz", "telemetry_hz", "gps_hz", "state_hz", "seed", "wait_for", "realtime_batch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{name}: {v!r} is not an integer")
        for name in ("gusts", "express", "step_in_callback", "realtime_drain"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: {getattr(self, name)!r} is not true or false")
        if self.actuator_sub not in ("per-vehicle", "wildcard"):
            raise ValueError(f"actuator_sub: {self.actuator_sub!r} is not 'per-vehicle' or 'wildcard'")
        if self.clock not in runspec.CLOCKS:
            raise ValueError(f"clock: {self.clock!r} is not one of {runspec.CLOCKS}")
        CoreConfig(rate_hz=self.rate_hz, gps_hz=self.gps_hz).validate()
        self.noise()
        for name in ("telemetry_hz", "state_hz", "gps_hz"):
            hz = getattr(self, name)
            if hz <= 0 or self.rate_hz % hz:
                raise ValueError(f"{name}: {hz} must divide rate_hz={self.rate_hz}")
        if not 0 <= self.seed <= keys.MAX_SEED:
            raise ValueError(f"seed: {self.seed} is not in [0, {keys.MAX_SEED}]")
        if not 1 <= self.drones <= keys.MAX_DRONES:
            raise ValueError(f"drones: {self.drones} must be in [1, {keys.MAX_DRONES}]")
        if not 1 <= self.realtime_batch <= 10:
            raise ValueError(f"realtime_batch: {self.realtime_batch} must be in [1, 10]")
        t = self.lockstep_timeout_s  # NaN never times out (a busy spin), inf overflows Condition.wait
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 < t <= MAX_LOCKSTEP_TIMEOUT_S:
            raise ValueError(f"lockstep_timeout_s: {t!r} must be a number in (0, {MAX_LOCKSTEP_TIMEOUT_S:g}] s")
        keys.check_chunk(self.run_id, "run_id")


@dataclass
class Link:
    """The physics side of one vehicle's autopilot connection."""

    alive: bool = False
    latest: hil.ActuatorCommand | None = None
    answered: bool = False  # for the pending lockstep step
    step_cmd: hil.ActuatorCommand | None = None  # the first reply to the pending step
    resent: bool = False  # the one timed re-send of the pending step is done
    sent_wall: float = 0.0  # last (re)send of the pending step
    since_wall: float = 0.0  # when it became responsible for the pending step
    resend: bool = False  # became live while a step was pending
    replies: int = 0
    last_wall: float = 0.0  # last reply (real time: lost when older than the timeout)
    token_gone: bool = False  # lost because its token went: only a new token makes it live again


@dataclass
class Run:
    spec: runspec.RunSpec
    core: PhysicsCore
    links: list[Link]
    packers: list[hil.HilPacker]
    parsers: list[hil.ActuatorParser]
    decl: list = field(default_factory=list)  # everything to undeclare at the end
    sensor_pubs: list = field(default_factory=list)
    state_pubs: list = field(default_factory=list)
    world_pub: object = None
    collision_pub: object = None
    clock_pub: object = None
    ack_pub: object = None
    awaiting_usec: int = -1  # the pending lockstep step's time_usec (-1: none)
    pending: dict = field(default_factory=dict)  # uav id -> cached sensor payload of the pending step
    started: bool = False  # the --wait-for condition has been met once
    rtf_hist: collections.deque = field(default_factory=lambda: collections.deque(maxlen=512))
    last_step_wall: float = 0.0  # lockstep: monotonic time the pending step was opened (a slow run steps between telemetry steps)
    rt_base_wall: float = 0.0
    rt_base_step: int = 0
    nudge_wall: float = 0.0  # last offer of the pending step while no vehicle is live
    collisions: int = 0
    claimed_usec: int = -1  # the pending step someone has claimed to step (under the Condition)
    closed: bool = False  # the core is closed (under _sim_lock): nobody steps it again
    act_ids: dict = field(default_factory=dict)  # sim_actuator key -> uav id (wildcard subscriber)
    act_fifo: object = None  # real time: the wildcard sim_actuator subscriber's FIFO (drained per step)
    rt_batch: list = field(default_factory=list)  # real time: per vehicle, the sensor frames not yet put
    nonfinite: set = field(default_factory=set)  # vehicles whose state went NaN or infinite (logged once)


def vehicle_wire(run: Run, i: int) -> dict:
    """messages.VehicleState of vehicle ``i`` as its wire map (what codec.encode produces; built directly
    because it is on the hot path)."""
    core = run.core
    d = core.drones[i]
    q = d.quat
    return {"uav_id": i, "t_sim_s": core.t_sim_s, "pos_enu_m": d.pos, "vel_enu_mps": d.vel,
            "quat_wxyz": (q[3], q[0], q[1], q[2]), "ang_vel_flu_radps": d.ang_vel_flu(),
            "motor_cmd": tuple(d.cmd), "airspeed_mps": d.airspeed_mps, "collided": d.collided,
            "alive": run.links[i].alive}


class PhysicsAdapter:
    def __init__(self, session: zenoh.Session, settings: PhysicsSettings, world):
        settings.validate()
        self.s = settings
        self.session = session
        self.default_world = world
        self.rejects = codec.Rejects(log)
        self._cv = threading.Condition()
        self._sim_lock = threading.Lock()  # PyBullet and the stepping of a run: one stepper at a time
        self._fault: BaseException | None = None  # a step that failed in a callback: the main thread re-raises it
        self._commands: collections.deque = collections.deque()
        self._tokens: set[int] = set()
        self._run: Run | None = None
        self.paused = False
        self._decl = []
        self._steps = 0
        self._every_tel = settings.rate_hz // settings.telemetry_hz
        self._every_state = settings.rate_hz // settings.state_hz
        self._every_gps = settings.rate_hz // settings.gps_hz
        self._last_idle_clock = 0.0
        self._last_summary = time.monotonic()
        # lockstep --wait-for holds the first run only (the vehicles coming up one by one at launch): a run
        # started later steps with the vehicles that are live, or an autopilot that died would stall it for ever
        self._wait_for_left = settings.wait_for
        self._summary_mark = (0, time.process_time())  # steps, process CPU

    # -- declarations ----------------------------------------------------------------------------
    def declare(self) -> None:
        """Queryables and subscriptions first, the liveliness token last: once it is seen, we answer."""
        s = self.session
        self._decl.append(s.liveliness().declare_subscriber(keys.liveliness_wildcard("autopilot"),
                                                            self._on_token, history=True))
        for verb in VERBS:
            self._decl.append(s.declare_queryable(keys.ctl_key(self.s.service, verb),
                                                  lambda q, v=verb: self._on_query(v, q)))

    def declare_token(self) -> None:
        self._decl.append(self.session.liveliness().declare_token(keys.liveliness_key(self.s.service, "main")))

    def close(self) -> None:
        with self._cv:
            run, self._run = self._run, None
            while self._commands:  # answer requests still queued, so their callbacks return at once
                _verb, _payload, done, box = self._commands.popleft()
                box.append(messages.PhysicsReply(ok=False, error="physics is shutting down"))
                done.set()
        if run:
            self._end_run(run)
        runtime.undeclare_all(self._decl)

    def _begin_run(self, spec: runspec.RunSpec) -> Run:
        cfg = CoreConfig(rate_hz=self.s.rate_hz, seed=spec.seed, gusts=spec.gusts, gps_hz=self.s.gps_hz,
                         noise=spec.gps_noise or self.s.noise())
        core = PhysicsCore(spec.world, spec.starts, cfg, wind_enu_mps=spec.wind_enu_mps)
        n = len(spec.starts)
        run = Run(spec, core, [Link() for _ in range(n)], [hil.HilPacker(system_id=i + 1, component_id=1)
                                                           for i in range(n)],
                  [hil.ActuatorParser() for _ in range(n)], rt_batch=[[] for _ in range(n)])
        s, rid = self.session, spec.run_id
        qos = dict(express=True, congestion_control=zenoh.CongestionControl.BLOCK,
                   priority=zenoh.Priority.REAL_TIME) if self.s.express else {}
        for i in range(n):
            run.sensor_pubs.append(s.declare_publisher(keys.uav_key(rid, i, "sim_sensor"), **qos))
            run.state_pubs.append(s.declare_publisher(keys.uav_key(rid, i, "state")))
        run.world_pub = s.declare_publisher(keys.run_key(rid, "world_state"))
        run.collision_pub = s.declare_publisher(keys.run_key(rid, "world_collision"))
        run.clock_pub = s.declare_publisher(keys.run_key(rid, "clock"))
        run.ack_pub = s.declare_publisher(keys.run_key(rid, "safety_estop_ack"))
        run.decl += [*run.sensor_pubs, *run.state_pubs, run.world_pub, run.collision_pub, run.clock_pub, run.ack_pub]
        now = time.monotonic()
        with self._cv:
            for i in range(n):
                if i in self._tokens:
                    run.links[i].alive = True
                    run.links[i].since_wall = now
        if self.s.actuator_sub == "wildcard":
            run.act_ids = {keys.uav_key(rid, i, "sim_actuator"): i for i in range(n)}
            wild = keys.uav_wildcard(rid, "sim_actuator")
            if spec.clock == "realtime" and self.s.realtime_drain:
                # real time reads the commands only when it steps: the main thread drains them from a
                # FIFO right before each step, instead of a Python callback thread waking per reply
                # a ring, not a FIFO: a full FIFO blocks Zenoh's delivering thread (queries too, e.g. the
                # resume of a paused run); a full ring drops its oldest commands, and real time holds the latest
                run.act_fifo = s.declare_subscriber(wild, zenoh.handlers.RingChannel(ACT_FIFO_PER_VEHICLE * n))
                run.decl.append(run.act_fifo)
            else:
                run.decl.append(s.declare_subscriber(wild, lambda smp, r=run: self._on_any_actuator(r, smp)))
        else:
            for i in range(n):
                run.decl.append(s.declare_subscriber(keys.uav_key(rid, i, "sim_actuator"),
                                                     lambda smp, i=i, r=run: self._on_actuator(r, i, smp)))
        run.decl.append(s.declare_subscriber(keys.run_key(rid, "safety_estop"),
                                             lambda smp, r=run: self._on_estop(r, smp)))
        run.rt_base_wall, run.rt_base_step = now, 0
        log.info("run %s: %s clock, %d vehicles at %s, wind %s m/s, seed %d", rid, spec.clock, n,
                 [tuple(round(c, 1) for c in st) for st in spec.starts], spec.wind_enu_mps, spec.seed)
        return run

    def _end_run(self, run: Run) -> None:
        with self._sim_lock:  # waits for a step in progress in a callback; then nobody steps this run again
            run.closed = True
        runtime.undeclare_all(run.decl)
        run.core.close()
        log.info("run %s ended at t=%.3f s (step %d)", run.spec.run_id, run.core.t_sim_s, run.core.step_count)

    # -- callbacks (Zenoh threads) -----------------------------------------------------------------
    def _on_token(self, sample: zenoh.Sample) -> None:
        try:  # only an instance named as the launcher names it (str(uav id)) is a vehicle's autopilot
            pk = keys.parse_key(str(sample.key_expr))
            uav = keys.parse_uav_id(pk.instance)
        except keys.KeyError_ as exc:
            log.debug("liveliness token %s ignored: %s", sample.key_expr, exc)
            return
        put = sample.kind == zenoh.SampleKind.PUT
        with self._cv:
            (self._tokens.add if put else self._tokens.discard)(uav)
            run = self._run
            if run is None or uav >= len(run.links):
                return
            link = run.links[uav]
            link.token_gone = not put
            if put and not link.alive:
                self._set_alive(run, uav, True, "its liveliness token appeared")
            elif not put and link.alive:
                self._set_alive(run, uav, False, "its liveliness token disappeared")
            self._cv.notify_all()

    def _set_alive(self, run: Run, uav: int, alive: bool, why: str) -> None:
        """Under the lock."""
        link = run.links[uav]
        link.alive = alive
        if alive:
            link.since_wall = time.monotonic()
            link.resend = True
            log.info("run %s: vehicle %d live (%s)", run.spec.run_id, uav, why)
        else:
            link.answered = False
            link.latest = None
            log.warning("run %s: vehicle %d lost (%s); its motors stop, the others go on", run.spec.run_id, uav, why)

    def _on_any_actuator(self, run: Run, sample: zenoh.Sample) -> None:
        i = run.act_ids.get(str(sample.key_expr))
        if i is None:
            self.rejects.reject(str(sample.key_expr), "not a vehicle of this run")
            return
        self._on_actuator(run, i, sample)

    def _drain_actuators(self, run: Run) -> int:
        """Real time with a FIFO: handle every actuator sample that arrived since the last step."""
        fifo = run.act_fifo
        n = 0
        if fifo is None:
            return n
        while (smp := fifo.try_recv()) is not None:
            self._on_any_actuator(run, smp)
            n += 1
        return n

    def _on_actuator(self, run: Run, uav: int, sample: zenoh.Sample) -> None:
        cmd, err = run.parsers[uav].parse(sample.payload.to_bytes())
        if err is not None:
            self.rejects.reject(str(sample.key_expr), err)
            return
        with self._cv:
            if run is not self._run:
                return
            link = run.links[uav]
            link.latest = cmd
            link.replies += 1
            link.last_wall = time.monotonic()
            if not link.alive:
                if link.token_gone:
                    return  # its token went away: a stray reply does not bring it back
                self._set_alive(run, uav, True, "it answered")
            claimed = False
            if cmd.time_usec == run.awaiting_usec and not link.answered:
                link.answered = True
                link.step_cmd = cmd
                if all(lk.answered or not lk.alive for lk in run.links):
                    claimed = self.s.step_in_callback and self._claim(run)
                    if not claimed:
                        self._cv.notify_all()
            elif link.resend:
                self._cv.notify_all()
        if claimed:
            self._advance(run)

    def _on_estop(self, run: Run, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        msg = self.rejects.decode(messages.EstopCommand, key, sample.payload.to_bytes())
        if msg is None:
            return
        if msg.run_id != run.spec.run_id:  # on this run's key, about another run
            self.rejects.reject(key, f"e-stop {msg.request_id} is for run {msg.run_id!r}, not {run.spec.run_id!r}")
            return
        if not msg.pause_physics:
            return
        with self._cv:
            if run is not self._run:
                return
            self.paused = True
            self._cv.notify_all()
        log.warning("run %s: e-stop %s (%s): physics paused", run.spec.run_id, msg.request_id, msg.reason)
        with contextlib.suppress(Exception):  # the run may be ending concurrently
            run.ack_pub.put(codec.encode(messages.EstopAck(run_id=run.spec.run_id, request_id=msg.request_id,
                                                       source=messages.ESTOP_PHYSICS_SOURCE, t_wall_s=time.time())))

    def _on_query(self, verb: str, query: zenoh.Query) -> None:
        try:
            payload = None
            if query.payload is not None:
                raw = query.payload.to_bytes()
                if raw:
                    try:
                        payload = msgpack.unpackb(raw, raw=False)
                    except Exception as exc:
                        self._refuse(query, f"payload is not msgpack: {exc}")
                        return
                    if not isinstance(payload, dict):  # a nil or a list is no request: it must not stop or pause the run
                        self._refuse(query, f"payload must be a map, got {type(payload).__name__}")
                        return
            if verb in ("pause", "resume"):
                named = payload.get("run_id") if payload is not None else None
                with self._cv:
                    current = self._run.spec.run_id if self._run is not None else None
                    refused = named not in (None, current)  # as stop: another run's request changes nothing
                    if not refused:
                        self._set_paused(verb == "pause")
                if refused:
                    self._refuse(query, f"run_id {named!r} is not the current run {current!r}")
                    return
                log.info("%s requested", verb)
                self._reply(query, messages.PhysicsReply(ok=True, paused=self.paused))
            elif verb == "status":
                self._reply(query, self.status())
            else:
                done = threading.Event()
                box: list = []  # the main thread appends its PhysicsReply
                with self._cv:
                    self._commands.append((verb, payload, done, box))
                    self._cv.notify_all()
                if not done.wait(CTL_REPLY_TIMEOUT_S) or not box:
                    box = [messages.PhysicsReply(ok=False, error=f"{verb} not handled within {CTL_REPLY_TIMEOUT_S} s")]
                self._reply(query, box[0])
        except Exception as exc:  # a control request must never take the server down
            log.exception("control %s failed", verb)
            self._reply(query, messages.PhysicsReply(ok=False, error=f"{type(exc).__name__}: {exc}"))

    def _set_paused(self, paused: bool) -> None:
        """Under the lock. On a resume nobody answered the paused physics: the timeouts start now."""
        self.paused = paused
        run = self._run
        if run is not None and not paused:
            now = time.monotonic()
            run.rt_base_wall, run.rt_base_step = now, run.core.step_count
            for lk in run.links:
                lk.since_wall = now
        self._cv.notify_all()

    def _refuse(self, query: zenoh.Query, why: str) -> None:
        """A request whose payload is malformed: counted, and answered with the reason."""
        self.rejects.reject(str(query.key_expr), why)
        self._reply(query, messages.PhysicsReply(ok=False, error=why))

    @staticmethod
    def _reply(query: zenoh.Query, msg: messages.Message) -> None:
        runtime.reply(query, msg)

    def status(self) -> messages.PhysicsStatus:
        rejects, rejects_by_key = self.rejects.snapshot()  # under the Rejects lock: a callback may count one now
        with self._cv:
            run = self._run
            if run is None:
                return messages.PhysicsStatus(ok=True, state="idle", paused=self.paused, rejects=rejects)
            return messages.PhysicsStatus(
                ok=True, state="paused" if self.paused else "running", run_id=run.spec.run_id,
                clock=run.spec.clock, paused=self.paused, t_sim_s=run.core.t_sim_s, step=run.core.step_count,
                rtf=self._rtf(run), vehicles=[messages.VehicleLinkStatus(i, lk.alive, lk.replies)
                                              for i, lk in enumerate(run.links)],
                collisions=run.collisions, rejects=rejects, rejects_by_key=rejects_by_key)

    # -- main loop (main thread) -----------------------------------------------------------------
    def run_forever(self, stop: threading.Event, initial: runspec.RunSpec | None) -> None:
        if initial is not None:
            run = self._begin_run(initial)
            with self._cv:
                self._run = run
        self.declare_token()
        # wake the loop on a signal
        threading.Thread(target=self._wake_on, args=(stop,), daemon=True).start()
        while not stop.is_set():
            self._handle_commands()
            run = self._run
            if run is None or self.paused:
                self._idle(run, stop)
                continue
            if run.spec.clock == "lockstep":
                self._lockstep_once(run, stop)
            else:
                self._realtime_once(run, stop)

    def _wake_on(self, stop: threading.Event) -> None:
        stop.wait()
        with self._cv:
            self._cv.notify_all()

    def _idle(self, run: Run | None, stop: threading.Event) -> None:
        with self._cv:
            if not self._commands and not stop.is_set():
                self._cv.wait(IDLE_CLOCK_S)
        if run is not None:
            self._idle_clock(run)

    def _idle_clock(self, run: Run) -> None:
        now = time.monotonic()
        if now - self._last_idle_clock >= IDLE_CLOCK_S:
            self._last_idle_clock = now
            with self._sim_lock:  # never interleaved with a callback's step: the clock does not go back
                if not run.closed:
                    self._publish_clock(run)

    def _handle_commands(self) -> None:
        while True:
            with self._cv:
                if not self._commands:
                    return
                verb, payload, done, box = self._commands.popleft()
            try:
                box.append(self._command(verb, payload))
            except Exception as exc:
                log.exception("%s failed", verb)
                box.append(messages.PhysicsReply(ok=False, error=f"{type(exc).__name__}: {exc}"))
            done.set()

    def _command(self, verb: str, payload) -> messages.PhysicsReply:
        if verb == "stop":
            with self._cv:
                run = self._run
                if run is None:
                    return messages.PhysicsReply(ok=True, detail="no run")
                if isinstance(payload, dict) and payload.get("run_id") not in (None, run.spec.run_id):
                    return messages.PhysicsReply(ok=False, error=f"run_id {payload.get('run_id')!r} is not the "
                                                                 f"current run {run.spec.run_id!r}")
                self._run = None
            self._end_run(run)
            return messages.PhysicsReply(ok=True, run_id=run.spec.run_id, t_sim_s=run.core.t_sim_s)
        # start
        try:
            spec = runspec.spec_from_start(payload, self.s.drones)
        except runspec.SpecError as exc:
            log.warning("start refused: %s", exc)
            return messages.PhysicsReply(ok=False, error=str(exc), invalid=True)
        with self._cv:
            old, self._run = self._run, None
        if old is not None:
            self._end_run(old)
        run = self._begin_run(spec)
        with self._cv:
            self._run = run
            self.paused = False
        return messages.PhysicsReply(ok=True, run_id=spec.run_id, drones=len(spec.starts), clock=spec.clock,
                                     starts_enu_m=[tuple(float(c) for c in st) for st in spec.starts])

    # -- lockstep ----------------------------------------------------------------------------------
    def _claim(self, run: Run) -> bool:
        """Under the lock: take the pending step for stepping, if every live vehicle answered it and
        nothing (a pause, a queued command, the run ending) should run first. One claimer per step."""
        if (run is not self._run or self.paused or self._commands or not run.started or run.awaiting_usec < 0
                or run.claimed_usec == run.awaiting_usec or run.spec.clock != "lockstep"):
            return False
        links = run.links
        if not any(lk.alive for lk in links) or not all(lk.answered or not lk.alive for lk in links):
            return False
        run.claimed_usec = run.awaiting_usec
        return True

    def _advance(self, run: Run) -> None:
        """Step a claimed lockstep step, then make the next one pending and put its sensor frames, each
        vehicle's as soon as it is computed (its autopilot starts while the next one's is built);
        contacts, telemetry and collision events go out after them, off the critical path.
        (Applying each reply's forces as it arrives, from the reply callback, was
        measured too: it costs the callback thread more than it takes off the step; not adopted.)"""
        with self._sim_lock:
            if run.closed:
                return
            try:
                core = run.core
                with self._cv:
                    cmds = [lk.step_cmd.motors if (lk.alive and lk.answered and lk.step_cmd is not None)
                            else (0.0, 0.0, 0.0, 0.0) for lk in run.links]
                for i, m in enumerate(cmds):
                    core.set_motor_commands(i, m)
                core.advance()
                self._steps += 1
                t_usec = core.time_usec
                pending: dict[int, bytes] = {}
                self._open_step(run, t_usec, pending)
                ok = True
                for i, pub in enumerate(run.sensor_pubs):
                    core.finish_drone(i)
                    pending[i] = pl = self._sensor_payload(run, i, t_usec)
                    if ok:
                        try:
                            pub.put(pl)
                        except Exception as exc:  # the run is being undeclared
                            log.debug("sim_sensor put failed: %s", exc)
                            ok = False
                events = core.end_step()
                if ok:
                    self._after_step(run, events)
            except Exception as exc:  # on a Zenoh thread nobody would see it: hand it to the main thread
                log.exception("run %s: stepping failed at t=%.3f s", run.spec.run_id, run.core.t_sim_s)
                with self._cv:
                    self._fault = exc
                    self._cv.notify_all()

    def _put_pending(self, run: Run, t_usec: int, uavs: list[int]) -> None:
        """Put the cached frames of vehicles ``uavs`` for the step at ``t_usec`` unless it is no longer the
        pending one (a callback may have stepped meanwhile: an autopilot must never get an older step after
        a newer one). Under ``_sim_lock`` the pending payloads are complete (``_advance`` holds it while it
        fills them)."""
        with self._sim_lock:
            if run.closed or run.awaiting_usec != t_usec:
                return
            for i in uavs:
                run.sensor_pubs[i].put(run.pending[i])

    def _waiting(self, run: Run) -> bool:
        """Lockstep (caller holds ``_cv``): no step yet, for want of live vehicles (none, or fewer than
        --wait-for in the first run). Marks the run started otherwise."""
        live = sum(lk.alive for lk in run.links)
        if live == 0 or (not run.started and live < min(self._wait_for_left, len(run.links))):
            return True
        run.started = True
        self._wait_for_left = 0
        return False

    def _lockstep_once(self, run: Run, stop: threading.Event) -> None:
        """The main thread's share of lockstep: start (or re-enter) the pending step, then watch it:
        time out silent vehicles, re-send, and step when a claim is left to it."""
        core, links = run.core, run.links
        with self._cv:
            waiting = self._waiting(run)
            if waiting:
                self._cv.wait(IDLE_CLOCK_S)
        if waiting:
            # no step without live vehicles; but offer the pending step's frames at the idle rate, so an
            # autopilot that was lost by a timeout (its token still there) or that has just rebound to
            # this run's keys can answer and become live again
            now = time.monotonic()
            if now - run.nudge_wall >= IDLE_CLOCK_S:
                run.nudge_wall = now
                with self._sim_lock:
                    if run.closed:
                        return
                    if run.awaiting_usec != core.time_usec:
                        self._prepare_step(run, core.time_usec)
                with self._cv:
                    t_offer = run.awaiting_usec
                    offers = [i for i, lk in enumerate(links) if not lk.token_gone and not lk.answered]
                self._put_pending(run, t_offer, offers)
            self._idle_clock(run)
            return
        with self._sim_lock:
            if run.closed:
                return
            fresh = run.awaiting_usec != core.time_usec
            pending_usec = core.time_usec
            if fresh:
                for pub, pl in zip(run.sensor_pubs, self._prepare_step(run, pending_usec)):
                    pub.put(pl)
        if not fresh:  # re-entering a pending step (after a pause or a wait): restart the timeouts, re-send
            now = time.monotonic()
            with self._cv:
                if run.awaiting_usec == pending_usec:  # not stepped by a callback meanwhile
                    for lk in links:
                        if not lk.answered:
                            lk.since_wall = now
                            lk.resend = True
        timeout = self.s.lockstep_timeout_s
        resend_after = timeout * RESEND_FRACTION
        while True:
            resend = []
            lost = []
            claimed = False
            with self._cv:
                if self._fault is not None:
                    raise RuntimeError("a lockstep step failed in a Zenoh callback") from self._fault
                if self._commands or stop.is_set() or self.paused or run is not self._run:
                    return  # the pending step stays pending; its frames are re-sent if needed
                now = time.monotonic()
                t_usec = run.awaiting_usec
                waiting_for = [i for i, lk in enumerate(links) if lk.alive and not lk.answered]
                if not waiting_for:
                    if not any(lk.alive for lk in links):
                        return  # every vehicle was lost: the step stays pending until one is live again
                    claimed = self._claim(run)
                    if not claimed:  # a callback is stepping it: wait for the next pending step
                        self._cv.wait(timeout * RESEND_FRACTION)
                        continue
                else:
                    next_wake = now + timeout
                    for i in waiting_for:
                        lk = links[i]
                        if now - lk.since_wall >= timeout:
                            lost.append(i)
                            continue
                        if lk.resend or (not lk.resent and now - lk.sent_wall >= resend_after):
                            lk.resent = lk.resent or not lk.resend
                            lk.resend = False
                            lk.sent_wall = now
                            resend.append(i)
                        next_wake = min(next_wake, lk.since_wall + timeout,
                                        lk.sent_wall + resend_after if not lk.resent else next_wake)
                    for i in lost:
                        self._set_alive(run, i, False, f"no answer to t={t_usec} us within {timeout} s")
                    if not resend and not lost:
                        self._cv.wait(max(0.0, next_wake - now))
                        continue
            if claimed:
                self._advance(run)
                continue
            self._put_pending(run, t_usec, resend)

    def _prepare_step(self, run: Run, t_usec: int) -> list[bytes]:
        """Build (and cache) the sensor payloads of the step at ``t_usec``; it becomes the pending step.
        Under ``_sim_lock`` (it reads the core)."""
        payloads = [self._sensor_payload(run, i, t_usec) for i in range(len(run.links))]
        self._open_step(run, t_usec, dict(enumerate(payloads)))
        return payloads

    def _open_step(self, run: Run, t_usec: int, pending: dict) -> None:
        """The step at ``t_usec`` becomes the pending one, with ``pending`` its cached payloads by vehicle
        (``_advance`` fills it as it puts them, under ``_sim_lock``, which ``_put_pending`` takes)."""
        now = time.monotonic()
        run.last_step_wall = now
        with self._cv:
            run.pending = pending
            run.awaiting_usec = t_usec
            for lk in run.links:
                lk.answered = False
                lk.resend = False
                lk.resent = False
                lk.sent_wall = now
                lk.since_wall = now

    # -- real time ---------------------------------------------------------------------------------
    def _realtime_once(self, run: Run, stop: threading.Event) -> None:
        core = run.core
        dt = core.dt
        self._drain_actuators(run)
        with self._cv:
            now = time.monotonic()
            deadline = run.rt_base_wall + (core.step_count - run.rt_base_step) * dt
            if now < deadline:
                if not self._commands and not stop.is_set():
                    self._cv.wait(deadline - now)
                return
            if now - deadline > REALTIME_MAX_LAG_S:
                log.warning("run %s: real time fell %.3f s behind; re-basing the clock", run.spec.run_id,
                            now - deadline)
                run.rt_base_wall, run.rt_base_step = now, core.step_count
                # no sensor frame went out while physics stalled, so none was answered: the silence is
                # ours, not the autopilots' (as after a pause, their timeouts start now)
                for lk in run.links:
                    lk.since_wall = max(lk.since_wall, now)
            timeout = self.s.lockstep_timeout_s
            for i, lk in enumerate(run.links):
                if lk.alive and now - max(lk.since_wall, lk.last_wall) > timeout:
                    self._set_alive(run, i, False, f"no actuator message within {timeout} s")
                cmd = lk.latest.motors if (lk.alive and lk.latest is not None) else (0.0, 0.0, 0.0, 0.0)
                core.set_motor_commands(i, cmd)
        with self._sim_lock:
            if run.closed:
                return
            t_usec = core.time_usec
            k = self.s.realtime_batch
            for i, frames in enumerate(run.rt_batch):
                frames.append(self._sensor_payload(run, i, t_usec))
            if core.step_count % k == k - 1:  # every step when k = 1 (a join of one payload is that payload)
                for pub, frames in zip(run.sensor_pubs, run.rt_batch):
                    pub.put(b"".join(frames))
                    frames.clear()
            events = core.step()
            self._steps += 1
            self._after_step(run, events)

    # -- shared ------------------------------------------------------------------------------------
    def _sensor_payload(self, run: Run, i: int, t_usec: int) -> bytes:
        core = run.core
        d = core.drones[i]
        pk = run.packers[i]
        k = core.step_count
        parts = [pk.sensor(t_usec, d)]
        if k % self._every_gps == 0:
            if i not in run.nonfinite and not all(map(math.isfinite, d.pos)):
                run.nonfinite.add(i)  # its frames carry NaN floats and clamped (0) integers from here on
                log.error("run %s: vehicle %d's state is not finite at t=%.3f s (pos %s)", run.spec.run_id, i,
                          core.t_sim_s, d.pos)
            parts.append(pk.gps(t_usec, d))
        if k % self._every_state == 0:
            lat, lon = sensors.geodetic(d.pos[1], d.pos[0], core.world.origin_lat_deg, core.world.origin_lon_deg)
            parts.append(pk.state(t_usec, d, lat, lon, core.world.origin_alt_m + d.pos[2]))
        if d.updated & 8:
            parts.append(pk.obstacles(d.ranges_usec, d.ranges, core.config.ray_range_m))
        return b"".join(parts)

    def _after_step(self, run: Run, events) -> None:
        """Collision events and (at the telemetry rate) telemetry of the step just taken."""
        core = run.core
        for e in events:
            # a vehicle-vehicle contact is two events (one per vehicle, as the safety metrics expect), one collision
            if e.other_uav is None or e.other_uav > e.uav_id:
                run.collisions += 1
            log.warning("run %s: t=%.3f s vehicle %d collided with %s at %s", run.spec.run_id, core.t_sim_s,
                        e.uav_id, e.other, tuple(round(c, 2) for c in e.pos_enu_m))
            run.collision_pub.put(codec.encode(messages.CollisionEvent(
                run_id=run.spec.run_id, t_sim_s=core.t_sim_s, uav_id=e.uav_id, other=e.other,
                pos_enu_m=tuple(e.pos_enu_m))))
        if core.step_count % self._every_tel == 0:
            self._publish_telemetry(run)

    def _publish_telemetry(self, run: Run) -> None:
        core = run.core
        states = [vehicle_wire(run, i) for i in range(len(run.links))]
        for i, st in enumerate(states):
            run.state_pubs[i].put(_pack(st))
        run.world_pub.put(_pack({"run_id": run.spec.run_id, "t_sim_s": core.t_sim_s, "step": core.step_count,
                                 "wind_enu_mps": tuple(core.wind), "vehicles": states}))
        now = time.monotonic()
        run.rtf_hist.append((now, core.t_sim_s))
        while len(run.rtf_hist) > 2 and now - run.rtf_hist[1][0] >= RTF_WINDOW_S:
            run.rtf_hist.popleft()
        self._publish_clock(run)
        if now - self._last_summary >= SUMMARY_EVERY_S:
            self._last_summary = now
            steps0, proc0 = self._summary_mark
            proc = time.process_time()
            n = max(1, self._steps - steps0)
            self._summary_mark = (self._steps, proc)
            log.info("run %s: step %d, t=%.1f s, RTF %.2f, live %s, collisions %d, rejects %d; CPU per step: "
                     "%.0f us process", run.spec.run_id, core.step_count, core.t_sim_s,
                     self._rtf(run), [i for i, lk in enumerate(run.links) if lk.alive], run.collisions,
                     self.rejects.total, 1e6 * (proc - proc0) / n)

    def _rtf(self, run: Run, now: float | None = None) -> float:
        """Sim seconds per wall second over the last RTF_WINDOW_S of telemetry steps. With no telemetry step
        for twice that (or three telemetry periods): 0 if nothing stepped for twice RTF_WINDOW_S either (a
        lockstep run waiting for its vehicles must not show the last rate it had), else the run is only slow
        (telemetry steps seconds apart, e.g. 0.005x): the rate since the oldest sample, up to now."""
        h = run.rtf_hist
        if len(h) < 2 or h[-1][0] <= h[0][0]:
            return 0.0
        now = time.monotonic() if now is None else now
        stale_s = max(2 * RTF_WINDOW_S, 3.0 / self.s.telemetry_hz)
        if now - h[-1][0] <= stale_s:
            return (h[-1][1] - h[0][1]) / (h[-1][0] - h[0][0])
        if now - run.last_step_wall > 2 * RTF_WINDOW_S:  # (real time: never set, a stale rate is 0)
            return 0.0
        return max(0.0, (run.core.t_sim_s - h[0][1]) / (now - h[0][0]))

    def _publish_clock(self, run: Run) -> None:
        core = run.core
        run.clock_pub.put(_pack({"run_id": run.spec.run_id, "t_sim_s": core.t_sim_s, "step": core.step_count,
                                 "t_wall_s": time.time(), "rtf": 0.0 if self.paused else self._rtf(run),
                                 "mode": run.spec.clock, "paused": self.paused}))
