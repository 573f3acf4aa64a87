"""Every msgpack wire message of Skylane, in one place. Units and frames are in field names.

Frames: ``enu`` is the world frame (x east, y north, z up, metres, origin at the world centre on
the ground), as in Gazebo/SDF; ``ned`` is PX4's local frame (x north, y east, z down); ``flu`` is
the body frame (x forward, y left, z up); ``frd`` is PX4's body frame. Quaternions are
``quat_wxyz`` rotating body (FLU) into world (ENU) unless the name says otherwise.
Times: ``t_sim_s`` is simulation time in seconds; ``t_wall_s`` is Unix wall time in seconds.

MAVLink traffic (the vehicles' own language) is not defined here: it is raw MAVLink 2 frames,
see ``services.common.mavlink``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from services.common import keys

RUN_STATES = ("starting", "running", "stopped")  # RunAnnounce.state
PHYSICS_STATES = ("idle", "running", "paused")  # PhysicsStatus.state
ESTOP_BEHAVIOURS = ("hover", "land")  # EstopCommand.behaviour
# AutopilotStatus.mode: the autopilot commander's states (services.autopilot.commander.State values)
AUTOPILOT_MODES = ("disarmed", "idle", "takeoff", "hold", "offboard", "mission", "land", "rtl")
# SafetyEvent's enumerations (services.safety.core takes its KINDS and ACTIONS from here; SEVERITY's values are
# warning and critical, and an episode's end is info)
SAFETY_EVENT_KINDS = ("conflict", "loss_of_separation", "geofence", "collision", "stale")
SAFETY_SEVERITIES = ("info", "warning", "critical")
SAFETY_ACTIONS = ("none", "hold", "land", "estop")
SAFETY_PHASES = ("start", "end")

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass
class Message:
    """Base of every msgpack wire message (see ``services.common.codec``)."""

    def check(self) -> str | None:
        """Why this well-typed message is still invalid (``codec.decode`` rejects it), or None."""
        return None

    @classmethod
    def check_plain(cls, obj: dict) -> str | None:
        """The same verdict as ``check`` on the message's plain form (the msgpack map with its fields
        type-checked, NaN as None): the recorder's fast path. Classes with a ``check`` either define this
        too or are decoded in full there."""
        return None


def run_and_uav_problem(run_id: str, uav_id: int) -> str | None:
    """Why ``run_id`` is not a run id or ``uav_id`` not a vehicle id (keys' rules), or None."""
    return run_and_uavs_problem(run_id, (uav_id,))


def run_and_uavs_problem(run_id: str, uav_ids) -> str | None:
    """Why ``run_id`` is not a run id or one of ``uav_ids`` not a vehicle id (keys' rules), or None."""
    try:
        keys.check_chunk(run_id, "run_id")
        for uav_id in uav_ids:
            keys.check_uav_id(uav_id)
    except keys.KeyError_ as exc:
        return str(exc)
    return None


def sim_time_problem(t_s) -> str | None:
    """Why ``t_s`` is not a sim time (a finite number >= 0; None stands for NaN in a plain form)."""
    if t_s is None or not 0.0 <= t_s < math.inf:  # NaN fails the comparison
        return f"t_sim_s {t_s} is not a time >= 0"
    return None


@dataclass
class VehicleState(Message):
    """Ground truth of one vehicle, from the physics server."""

    uav_id: int
    t_sim_s: float
    pos_enu_m: Vec3
    vel_enu_mps: Vec3
    quat_wxyz: Quat
    ang_vel_flu_radps: Vec3
    motor_cmd: tuple[float, float, float, float]  # normalised 0..1, PX4 quad-x order
    airspeed_mps: float
    collided: bool
    alive: bool  # its autopilot is connected (lockstep: answering)


@dataclass
class WorldState(Message):
    """Every vehicle's ground truth at one instant (telemetry rate, e.g. 50 Hz)."""

    run_id: str
    t_sim_s: float
    step: int
    wind_enu_mps: Vec3
    vehicles: list[VehicleState]

    def check(self) -> str | None:
        return _world_state_problem(self.run_id, self.t_sim_s, [v.uav_id for v in self.vehicles])

    @classmethod
    def check_plain(cls, obj: dict) -> str | None:
        return _world_state_problem(obj["run_id"], obj["t_sim_s"], [v["uav_id"] for v in obj["vehicles"]])


def _world_state_problem(run_id: str, t_sim_s, uav_ids: list[int]) -> str | None:
    """WorldState's rules, on the message or its plain form: a run id, a sim time, and each vehicle once, by
    its vehicle id."""
    why = sim_time_problem(t_sim_s) or run_and_uavs_problem(run_id, uav_ids)
    if why is None and len(set(uav_ids)) != len(uav_ids):
        why = f"a vehicle is listed twice (uav ids {sorted(uav_ids)})"
    return why


@dataclass
class Clock(Message):
    """Simulation clock, published by the physics server."""

    run_id: str
    t_sim_s: float
    step: int
    t_wall_s: float
    rtf: float  # sim seconds per wall second over the last window
    mode: str  # "lockstep" | "realtime"
    paused: bool

    def check(self) -> str | None:
        return sim_time_problem(self.t_sim_s) or run_and_uavs_problem(self.run_id, ())

    @classmethod
    def check_plain(cls, obj: dict) -> str | None:
        return sim_time_problem(obj["t_sim_s"]) or run_and_uavs_problem(obj["run_id"], ())


@dataclass
class CollisionEvent(Message):
    """A vehicle touched something: ``other`` is a model name (building_3, tree_2, ground, uav_1)."""

    run_id: str
    t_sim_s: float
    uav_id: int
    other: str
    pos_enu_m: Vec3

    def check(self) -> str | None:
        return sim_time_problem(self.t_sim_s) or run_and_uav_problem(self.run_id, self.uav_id)

    @classmethod
    def check_plain(cls, obj: dict) -> str | None:
        return sim_time_problem(obj["t_sim_s"]) or run_and_uav_problem(obj["run_id"], obj["uav_id"])


@dataclass
class SafetyEvent(Message):
    """What the safety monitor saw. ``kind``: conflict, loss_of_separation, geofence, collision, stale."""

    run_id: str
    t_sim_s: float
    kind: str
    uav_ids: list[int]
    severity: str  # "info" | "warning" | "critical"
    detail: str
    distance_m: float = float("nan")  # separation now (loss_of_separation) or at CPA (conflict)
    t_cpa_s: float = float("nan")  # time to closest point of approach (conflict)
    action: str = "none"  # what the monitor did: none, hold, land, estop
    phase: str = "start"  # "start" | "end" of the episode (hysteresis: one of each per episode)

    def check(self) -> str | None:
        return _safety_event_problem(self.run_id, self.t_sim_s, self.uav_ids, self.kind, self.severity,
                                     self.action, self.phase)

    @classmethod
    def check_plain(cls, obj: dict) -> str | None:
        return _safety_event_problem(obj["run_id"], obj["t_sim_s"], obj["uav_ids"], obj["kind"], obj["severity"],
                                     obj["action"], obj["phase"])


def _safety_event_problem(run_id: str, t_sim_s, uav_ids: list[int], kind: str, severity: str, action: str,
                          phase: str) -> str | None:
    """SafetyEvent's rules, on the message or its plain form: a sim time, a run id, vehicle ids (any number of
    them), and each enumeration one of its values."""
    why = sim_time_problem(t_sim_s) or run_and_uavs_problem(run_id, uav_ids)
    if why is None:
        for name, value, allowed in (("kind", kind, SAFETY_EVENT_KINDS), ("severity", severity, SAFETY_SEVERITIES),
                                     ("action", action, SAFETY_ACTIONS), ("phase", phase, SAFETY_PHASES)):
            if value not in allowed:
                return f"{name} {value!r} is not one of {allowed}"
    return why


@dataclass
class EstopCommand(Message):
    """Emergency stop: ``uav_ids`` empty means every vehicle. ``behaviour``: hover | land."""

    run_id: str
    request_id: str
    t_wall_s: float
    uav_ids: list[int] = field(default_factory=list)
    behaviour: str = "hover"
    pause_physics: bool = True
    reason: str = ""

    def check(self) -> str | None:
        if self.behaviour not in ESTOP_BEHAVIOURS:
            return f"behaviour {self.behaviour!r} is not one of {ESTOP_BEHAVIOURS}"
        return run_and_uavs_problem(self.run_id, self.uav_ids)


ESTOP_PHYSICS_SOURCE = "physics"  # EstopAck.source of the physics server
ESTOP_ACK_NO_UAV = -1  # EstopAck.uav_id of an acknowledgement that is no vehicle's (physics')


def estop_autopilot_source(uav_id: int) -> str:
    """EstopAck.source of vehicle ``uav_id``'s autopilot."""
    return f"autopilot-{uav_id}"


def estop_expected_sources(uav_ids, pause_physics: bool) -> set[str]:
    """Who acknowledges an e-stop of ``uav_ids``: their autopilots, and physics if it pauses."""
    out = {estop_autopilot_source(i) for i in uav_ids}
    if pause_physics:
        out.add(ESTOP_PHYSICS_SOURCE)
    return out


@dataclass
class EstopAck(Message):
    """One service's acknowledgement of an e-stop (``source`` is e.g. autopilot-0 or physics)."""

    run_id: str
    request_id: str
    source: str
    t_wall_s: float
    uav_id: int = ESTOP_ACK_NO_UAV  # the acknowledging vehicle's id, or ESTOP_ACK_NO_UAV (physics)

    def check(self) -> str | None:
        return _estop_ack_problem(self.run_id, self.uav_id)

    @classmethod
    def check_plain(cls, obj: dict) -> str | None:
        return _estop_ack_problem(obj["run_id"], obj["uav_id"])


def _estop_ack_problem(run_id: str, uav_id: int) -> str | None:
    """EstopAck's rules: a run id, and a vehicle id or ESTOP_ACK_NO_UAV."""
    return run_and_uavs_problem(run_id, () if uav_id == ESTOP_ACK_NO_UAV else (uav_id,))


@dataclass
class RunAnnounce(Message):
    """The control plane's current run: services (re)bind their keys to ``run_id``."""

    run_id: str
    state: str  # "starting" | "running" | "stopped"
    scenario_json: str  # the full scenario, JSON text
    t_wall_s: float

    def check(self) -> str | None:
        if self.state not in RUN_STATES:
            return f"state {self.state!r} is not one of {RUN_STATES}"
        try:
            keys.check_chunk(self.run_id, "run_id")
        except keys.KeyError_ as exc:
            return str(exc)
        return None


@dataclass
class MissionProgress(Message):
    """The flying controller's progress for one vehicle (policy service -> all).

    ``phase``: idle, arming, takeoff, enroute, landing, done, failed, aborted.
    """

    run_id: str
    t_sim_s: float
    uav_id: int
    phase: str
    waypoint_index: int  # next waypoint (== count when all reached)
    waypoint_count: int
    success: bool  # every waypoint reached and landed without collision
    detail: str = ""

    def check(self) -> str | None:
        return sim_time_problem(self.t_sim_s) or run_and_uav_problem(self.run_id, self.uav_id)

    @classmethod
    def check_plain(cls, obj: dict) -> str | None:
        return sim_time_problem(obj["t_sim_s"]) or run_and_uav_problem(obj["run_id"], obj["uav_id"])


@dataclass
class SafetyMetrics(Message):
    """The safety monitor's live run metrics (services.safety.metrics.RunSummary as JSON text)."""

    run_id: str
    t_sim_s: float
    summary_json: str

    def check(self) -> str | None:
        return sim_time_problem(self.t_sim_s) or run_and_uavs_problem(self.run_id, ())

    @classmethod
    def check_plain(cls, obj: dict) -> str | None:
        return sim_time_problem(obj["t_sim_s"]) or run_and_uavs_problem(obj["run_id"], ())


FENCE_KINDS = ("inclusion", "exclusion")  # FenceShape.kind
MAX_FENCE_SHAPES = 64  # as the autopilot's fence items (PX4's dataman size)


@dataclass
class FenceShape(Message):
    """One uploaded geofence shape (MAV_MISSION_TYPE_FENCE): a polygon (3 or more vertices, ``radius_m`` 0)
    or a circle (one vertex, its centre, ``radius_m`` > 0). ``inclusion``: the vehicle must stay inside;
    ``exclusion``: outside. ``seq``: its first fence item. Vertices are WGS84 (latitude, longitude) in degrees."""

    kind: str
    seq: int
    vertices_deg: list[tuple[float, float]]
    radius_m: float = 0.0

    def check(self) -> str | None:
        if self.kind not in FENCE_KINDS:
            return f"kind {self.kind!r} is not one of {FENCE_KINDS}"
        for lat, lon in self.vertices_deg:
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):  # NaN fails both
                return f"vertex ({lat}, {lon}) is not a latitude/longitude in degrees"
        if not (self.radius_m >= 0.0):
            return f"radius_m {self.radius_m} is not >= 0"
        if self.radius_m > 0.0 and len(self.vertices_deg) != 1:
            return f"a circle has one vertex (its centre), got {len(self.vertices_deg)}"
        if self.radius_m == 0.0 and not 3 <= len(self.vertices_deg) <= MAX_FENCE_SHAPES:
            return f"a polygon has 3 to {MAX_FENCE_SHAPES} vertices, got {len(self.vertices_deg)}"
        return None


@dataclass
class VehicleFence(Message):
    """The uploaded geofence shapes one vehicle's autopilot applies (on top of the world's box), from the
    autopilot on every change and every second. Shapes that PX4's rules drop (home, or the flying vehicle,
    violating them) are not in ``shapes`` but in ``not_applied_seqs``. No shapes: no uploaded fence."""

    run_id: str
    uav_id: int
    shapes: list[FenceShape]
    not_applied_seqs: list[int] = field(default_factory=list)

    def check(self) -> str | None:
        if (why := run_and_uav_problem(self.run_id, self.uav_id)) is not None:
            return why
        if len(self.shapes) > MAX_FENCE_SHAPES:
            return f"{len(self.shapes)} shapes, more than {MAX_FENCE_SHAPES}"
        return None


@dataclass
class SetpointTrace(Message):
    """When an autopilot applied a client's offboard setpoint (``skylane autopilot --trace-setpoints``, for
    ``skylane bench latency``): ``t_applied_mono_ns`` is this host's CLOCK_MONOTONIC (``time.monotonic_ns``)
    right after the commander took it, so a client on the same host gets the one-way latency send -> applied
    from its own send stamp. ``vel_ned_mps`` is the applied velocity setpoint (NaN where not set), which
    identifies the sample; ``setpoints_applied`` counts them since the autopilot started."""

    run_id: str
    uav_id: int
    t_applied_mono_ns: int
    setpoints_applied: int
    vel_ned_mps: Vec3

    def check(self) -> str | None:
        if (why := run_and_uav_problem(self.run_id, self.uav_id)) is not None:
            return why
        if self.t_applied_mono_ns < 0 or self.setpoints_applied < 0:
            return "t_applied_mono_ns and setpoints_applied must be >= 0"
        return None


#: Every msgpack wire message, by name (recorder schemas, replay, docs).


# -- control RPC replies (Zenoh queries on @ctl/<service>/<verb>) ------------------------------------

@dataclass
class PhysicsReply(Message):
    """Physics' answer to ``@ctl/physics/start|stop|pause|resume``; a verb leaves the fields it does not
    use at their defaults. ``ok`` false: ``error`` says why (a scenario error names the field)."""

    ok: bool
    error: str = ""
    run_id: str = ""  # start: the run now simulated; stop: the run that ended ("" if none)
    detail: str = ""
    paused: bool = False  # pause/resume: the state after the request
    drones: int = 0  # start
    clock: str = ""  # start: "lockstep" | "realtime"
    starts_enu_m: list[Vec3] = field(default_factory=list)  # start: where the vehicles stand
    t_sim_s: float = 0.0  # stop: sim time the run ended at
    invalid: bool = False  # start refused because of the scenario itself (``error`` names the field,
    # "scenario.<field>: why"): the caller's fault, not physics' (a REST client gets a 422, not a 502)


@dataclass
class VehicleLinkStatus(Message):
    """One vehicle's autopilot link, as physics sees it."""

    uav_id: int
    alive: bool  # its autopilot is connected (lockstep: answering)
    replies: int  # HIL_ACTUATOR_CONTROLS received in this run


@dataclass
class PhysicsStatus(Message):
    """Physics' answer to ``@ctl/physics/status``; the run fields are defaults while ``state`` is idle."""

    ok: bool
    state: str  # one of PHYSICS_STATES
    run_id: str = ""
    paused: bool = False
    rejects: int = 0  # malformed payloads rejected since start
    clock: str = ""
    t_sim_s: float = 0.0
    step: int = 0
    rtf: float = 0.0
    vehicles: list[VehicleLinkStatus] = field(default_factory=list)
    collisions: int = 0  # contacts of the run (a vehicle-vehicle contact once, though each vehicle gets an event)
    rejects_by_key: dict[str, int] = field(default_factory=dict)
    error: str = ""

    def check(self) -> str | None:
        if self.state not in PHYSICS_STATES:
            return f"state: {self.state!r} is not one of {PHYSICS_STATES}"
        return None


@dataclass
class RecordedFile(Message):
    """One MCAP file the recorder has closed."""

    run_id: str
    path: str


RECORDER_STATES = ("recording", "idle", "failed")  # RecorderStatus.state


@dataclass
class RecorderStatus(Message):
    """The recorder's answer to ``@ctl/recorder/status``. ``channels``: per key, the counts ``received``,
    ``written``, ``rejected``, ``dropped`` (received = written + rejected + dropped) and, for MAVLink
    keys, ``seq_gaps`` (frames missing before the recorder); ``totals``: the same summed over keys."""

    state: str  # "recording" | "idle" | "failed" (the run's file could not be written: see errors)
    queue_depth: int
    queue_max: int
    run_id: str = ""  # the run being recorded ("" when idle)
    file: str = ""  # the file being written ("" when idle)
    totals: dict[str, int] = field(default_factory=dict)
    channels: dict[str, dict[str, int]] = field(default_factory=dict)
    dropped_total: int = 0
    late_total: int = 0
    errors: list[str] = field(default_factory=list)  # the last 5 writer errors
    lost_total: int = 0  # messages of a run whose file had failed: received, not written
    closed_files: list[RecordedFile] = field(default_factory=list)  # the last 20
    subscribed_run: str = ""  # the run whose keys the recorder subscribes to
    rejected_announces: int = 0

    def check(self) -> str:
        return "" if self.state in RECORDER_STATES else f"state {self.state!r} is not one of {RECORDER_STATES}"


@dataclass
class SafetyStatus(Message):
    """The safety monitor's answer to ``@ctl/safety/status``. Parts whose shapes are defined with their
    code are JSON text, as in ``SafetyMetrics``: ``monitor_json`` (``SafetyMonitor.snapshot``: active episodes,
    event counts, actions, estop_latched), ``config_json`` (the rules in force), ``metrics_json`` (the
    run metrics so far, ``RunMetrics.summary``)."""

    run_id: str
    counters: dict[str, int]  # world_states, world_states_dropped, events, estops, heartbeats, commands_...
    rejects_total: int  # malformed payloads rejected since start
    rejects_by_key: dict[str, int]
    estop_acks: dict[str, list[str]]  # e-stop request id -> the sources that acknowledged it
    pending_commands: int  # vehicle commands sent and not acknowledged yet
    monitor_json: str
    config_json: str
    metrics_json: str
    service: str = "safety"


def _rejects_problem(rejects_total: int, rejects_by_key: dict[str, int]) -> str | None:
    """Why a status's reject counters are not counts (codec.Rejects: a total >= 0, each key's count >= 0)."""
    if rejects_total < 0 or any(n < 0 for n in rejects_by_key.values()):
        return "rejects_total and rejects_by_key must be counts >= 0"
    return None


@dataclass
class AutopilotStatus(Message):
    """Vehicle ``uav_id``'s autopilot's answer to ``@ctl/autopilot/<id>/status`` (``keys.ctl_vehicle_key``; a
    query of ``keys.ctl_vehicle_wildcard("autopilot", "status")`` gets one from every autopilot). Counters
    named "since start" count from the process's start; ``link_counts`` from the vehicle's last reset (a
    run announced running, or stopped)."""

    uav_id: int
    run_id: str  # the run whose keys it is bound to
    steps: int  # HIL_SENSOR steps answered (HIL_ACTUATOR_CONTROLS put) since start
    sim_payloads: int  # sim/sensor payloads received since start (rejected ones included)
    rejects_total: int  # malformed payloads rejected since start (sim/sensor, mavlink/in, UDP, e-stop, announce)
    rejects_by_key: dict[str, int]  # per key ("udp:offboard" / "udp:gcs" for the UDP links)
    mode: str  # the commander's state, one of AUTOPILOT_MODES
    armed: bool
    failsafe: str = ""  # the reason of the failsafe (or e-stop) in effect, "" none
    t_sim_s: float = 0.0  # the vehicle's sim time: its last control step's HIL time_usec in seconds (0 before one)
    link_counts: dict[str, int] = field(default_factory=dict)  # MAVLink link counters since the last reset:
    # sim_payloads, hil_sensor, hil_gps, commands, setpoints, setpoints_rejected, wrong_target, bad_frames, param_*
    udp_send_errors: int = 0  # UDP telemetry sends that failed since start (nobody listening, buffer full)

    def check(self) -> str | None:
        if self.mode not in AUTOPILOT_MODES:
            return f"mode {self.mode!r} is not one of {AUTOPILOT_MODES}"
        if min(self.steps, self.sim_payloads, self.udp_send_errors, *self.link_counts.values()) < 0:
            return "steps, sim_payloads, udp_send_errors and link_counts must be counts >= 0"
        return (_rejects_problem(self.rejects_total, self.rejects_by_key) or sim_time_problem(self.t_sim_s)
                or run_and_uav_problem(self.run_id, self.uav_id))


MAX_FINISHED_RUNS = 20  # PolicyStatus.runs_finished: the last ones


@dataclass
class PolicyStatus(Message):
    """The policy service's answer to ``@ctl/policy/status``; the run fields are defaults while no run is bound."""

    run_id: str  # the run it flies ("" none)
    rejects_total: int  # malformed payloads rejected since start (mavlink/out, e-stop, collision, announce)
    rejects_by_key: dict[str, int]
    progress: list[MissionProgress] = field(default_factory=list)  # the bound run's drones, by uav id
    counters: dict[str, int] = field(default_factory=dict)  # the bound run's: frames_in, messages_in,
    # setpoints_out, commands_out
    runs_finished: dict[str, bool] = field(default_factory=dict)  # run id -> every drone succeeded; the last
    # MAX_FINISHED_RUNS, oldest first

    def check(self) -> str | None:
        if self.run_id and (why := run_and_uavs_problem(self.run_id, ())):
            return why
        if any(n < 0 for n in self.counters.values()):
            return "counters must be counts >= 0"
        return _rejects_problem(self.rejects_total, self.rejects_by_key)


ALL_MESSAGES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (VehicleState, WorldState, Clock, CollisionEvent, SafetyEvent, EstopCommand, EstopAck, RunAnnounce,
                MissionProgress, SafetyMetrics, FenceShape, VehicleFence, SetpointTrace, PhysicsReply, VehicleLinkStatus, PhysicsStatus, RecordedFile,
                RecorderStatus, SafetyStatus, AutopilotStatus, PolicyStatus)
}
