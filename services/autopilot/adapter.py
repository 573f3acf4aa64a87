"""Autopilot adapter: Zenoh keys and UDP sockets around the pure MAVLink core (one vehicle per process).

Zenoh (declared at bind time, re-declared when the control plane announces a new run):
    sub  uav/<id>/sim/sensor      HIL_SENSOR [+ HIL_GPS ...] -> one control step per HIL_SENSOR
    pub  uav/<id>/sim/actuator    HIL_ACTUATOR_CONTROLS, same time_usec (lockstep: always answered)
    sub  uav/<id>/mavlink/in      client commands
    pub  uav/<id>/mavlink/out     telemetry, ACKs, setpoint echoes
    sub  safety/estop  -> pub safety/estop_ack
    sub  @ctl/run (RunAnnounce)   not run scoped
    queryable @ctl/autopilot/<id>/status -> AutopilotStatus (not run scoped; the query's payload is ignored;
              a query of @ctl/autopilot/*/status reaches every autopilot)
    liveliness @live/autopilot/<id>
UDP, as PX4 SITL: bind 127.0.0.1:(14580+id), telemetry to 127.0.0.1:(14540+id) and to whoever sent
commands; a second socket sends to the GCS port 14550. Every link feeds the same core under one lock,
so a setpoint is applied and echoed on receipt.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from dataclasses import dataclass

import zenoh

from services.autopilot.core import Autopilot
from services.autopilot.mavlink_iface import MavlinkInterface
from services.autopilot.params import Params
from services.autopilot.params import save_file as save_params_file
from services.common import codec, keys, messages, runtime
from services.autopilot import fence, storage
from services.common.messages import (AutopilotStatus, EstopAck, EstopCommand, FenceShape, RunAnnounce, SetpointTrace,
                                      VehicleFence)

log = logging.getLogger("skylane.autopilot")

UDP_RECV_TIMEOUT_S = 0.2  # socket threads poll the stop flag this often
HEARTBEAT_FALLBACK_S = 1.0  # wall-clock HEARTBEAT when no sim payload arrived for this long (paused sim)
CONTROL_RUN_QUERY_TIMEOUT_S = 1.0
UDP_MAX_BYTES = 65535


WORLD_PARAMS = ("GF_MAX_XY_M", "GF_MAX_ALT_M")  # from the world (settings) at every start: not in the parameters file


@dataclass
class AutopilotSettings:
    """One autopilot process."""

    vehicle_id: int
    run: str = keys.DEFAULT_RUN
    udp: bool = True
    udp_host: str = "127.0.0.1"
    udp_offboard_port: int | None = None  # default 14540 + id (the offboard API listens there)
    udp_local_port: int | None = None  # default 14580 + id (we bind it)
    udp_gcs_port: int | None = 14550  # None: no GCS link
    geofence_xy_m: float = 100.0
    ceiling_m: float = 120.0
    params_file: str | None = None  # parameters set over MAVLink are saved here (main.py loads it at start)
    storage_file: str | None = None  # mission, geofence and rally points are saved here (storage.py; PX4's dataman)
    trace_setpoints: bool = False  # put a SetpointTrace (monotonic apply time) for every applied offboard setpoint

    def __post_init__(self) -> None:
        keys.check_uav_id(self.vehicle_id)
        keys.check_chunk(self.run, "run")
        if self.udp_offboard_port is None:
            self.udp_offboard_port = 14540 + self.vehicle_id
        if self.udp_local_port is None:
            self.udp_local_port = 14580 + self.vehicle_id
        for name in ("udp_offboard_port", "udp_local_port", "udp_gcs_port"):
            v = getattr(self, name)
            if v is not None and not 0 <= v <= 65535:
                raise ValueError(f"{name}: {v} is not a port number")


def fence_shape_wire(shape: fence.Shape) -> FenceShape:
    return FenceShape(kind="inclusion" if shape.command in fence.INCLUSIONS else "exclusion", seq=shape.seq,
                      vertices_deg=list(shape.vertices), radius_m=shape.radius_m if shape.command in fence.CIRCLES else 0.0)


class _UdpLink:
    """One UDP socket: receives client frames, sends telemetry to a fixed peer and to the last sender."""

    def __init__(self, name: str, host: str, bind_port: int, peer_port: int | None):
        self.name = name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, bind_port))
        self.sock.settimeout(UDP_RECV_TIMEOUT_S)
        self.peer = (host, peer_port) if peer_port is not None else None
        self.client = None  # address commands last came from
        self.errors = 0

    def send(self, data: bytes) -> None:
        for addr in (self.peer, self.client if self.client != self.peer else None):
            if addr is None:
                continue
            try:
                self.sock.sendto(data, addr)
            except OSError:  # nobody listening (ICMP port unreachable) or buffer full
                self.errors += 1

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class AutopilotAdapter:
    def __init__(self, session: zenoh.Session, settings: AutopilotSettings, params: Params | None = None,
                 kept_params: dict[str, float] | None = None):
        """``kept_params``: the values loaded from settings.params_file (kept in it when others change)."""
        self.session = session
        self.s = settings
        p = params or Params()
        for name, value in zip(WORLD_PARAMS, (settings.geofence_xy_m, settings.ceiling_m)):
            p.set(name, value)
        self.params = p
        self.ap = Autopilot(p)
        self.iface = MavlinkInterface(self.ap, settings.vehicle_id)
        self.rejects = codec.Rejects(log)
        self.lock = threading.Lock()  # the core: every link and the sim step
        self._params_file_lock = threading.Lock()  # one writer of the parameters file at a time
        self._storage_lock = threading.Lock()  # one writer of the storage file at a time
        self._stored = self._stored_lists()  # the lists as last saved (compared by identity: each change is new)
        self._stored_version = self._stored_written = 0
        # what the parameters file keeps: its values at start, then every PARAM_SET (not --param overrides)
        self._kept: dict[str, float] = {k: v for k, v in (kept_params or {}).items() if k not in WORLD_PARAMS}
        self._kept_version = self._kept_written = 0
        self._bind_lock = threading.Lock()  # run (re)binding
        self._stop = threading.Event()
        self._run_decl: list = []
        self._decl: list = []
        self._threads: list[threading.Thread] = []
        self.links: list[_UdpLink] = []
        self.run = None
        self._act_pub = self._out_pub = self._ack_pub = self._fence_pub = self._trace_pub = None
        self._fence_sent = None  # the last VehicleFence put (housekeeping puts it again every period)
        self._fence_lock = threading.Lock()
        self._fence_seen = -1  # Autopilot.fence_changes when VehicleFence was last built
        self._sim_payloads = 0  # sim payloads received (housekeeping: is the simulation paused?)
        self._sim_payloads_seen = 0
        self.steps = 0

    @property
    def status_key(self) -> str:
        return keys.ctl_vehicle_key("autopilot", self.s.vehicle_id, "status")

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        s = self.session
        vid = self.s.vehicle_id
        self._decl.append(s.declare_subscriber(keys.run_announce_key(), self._on_announce))
        self.bind_run(self.s.run)
        self._decl.append(s.declare_queryable(self.status_key, self._on_status))
        # the token last: physics and the launcher take it to mean "ready to answer"
        self._decl.append(s.liveliness().declare_token(keys.liveliness_key("autopilot", str(vid))))
        if self.s.udp:
            self.links.append(_UdpLink("offboard", self.s.udp_host, self.s.udp_local_port, self.s.udp_offboard_port))
            if self.s.udp_gcs_port is not None:
                self.links.append(_UdpLink("gcs", self.s.udp_host, 0, self.s.udp_gcs_port))
            for link in self.links:
                t = threading.Thread(target=self._udp_loop, args=(link,), name=f"udp-{link.name}", daemon=True)
                t.start()
                self._threads.append(t)
        t = threading.Thread(target=self._query_current_run, name="run-query", daemon=True)
        t.start()
        log.info("autopilot %d up: run %s, system id %d, udp %s", vid, self.run, self.iface.system_id,
                 f"{self.s.udp_local_port}->{self.s.udp_offboard_port}, gcs {self.s.udp_gcs_port}"
                 if self.s.udp else "off")

    def bind_run(self, run: str) -> None:
        """(Re)declare every run-scoped key under ``run``."""
        s, vid = self.session, self.s.vehicle_id
        runtime.undeclare_all(self._run_decl)
        self.run = run
        self._act_pub = s.declare_publisher(keys.uav_key(run, vid, "sim_actuator"))
        self._out_pub = s.declare_publisher(keys.uav_key(run, vid, "mavlink_out"))
        self._ack_pub = s.declare_publisher(keys.run_key(run, "safety_estop_ack"))
        self._fence_pub = s.declare_publisher(keys.uav_key(run, vid, "fence"))
        self._fence_sent = None
        self._fence_seen = -1  # the next client frame or sim payload puts the fence on the new keys
        self._trace_pub = s.declare_publisher(keys.uav_key(run, vid, "setpoint_trace")) if self.s.trace_setpoints else None
        self._run_decl = [
            self._act_pub, self._out_pub, self._ack_pub, self._fence_pub, *([self._trace_pub] if self._trace_pub else []),
            s.declare_subscriber(keys.uav_key(run, vid, "sim_sensor"), self._on_sensor),
            s.declare_subscriber(keys.uav_key(run, vid, "mavlink_in"), self._on_mavlink_in),
            s.declare_subscriber(keys.run_key(run, "safety_estop"), self._on_estop),
        ]

    def housekeeping(self) -> None:
        """Called every HEARTBEAT_FALLBACK_S (main.py) from the main thread: HEARTBEAT while the simulation is
        paused, i.e. no sim payload arrived since the last call (so the sim path reads no clock)."""
        n = self._sim_payloads
        if n == self._sim_payloads_seen:
            with self.lock:
                hb = self.iface.heartbeat()
            self._broadcast([hb])
        self._sim_payloads_seen = n
        self._publish_fence(again=True)

    def _publish_fence(self, again: bool = False) -> None:
        """Put the shapes the vehicle applies (VehicleFence) when they changed, or ``again`` in any case (a
        late subscriber, e.g. a restarted safety monitor, has them within a housekeeping period). Never
        called under the core lock (it takes it, after _fence_lock: what is read last is put last)."""
        with self._fence_lock:
            with self.lock:
                applied, dropped = self.ap.applied_fence()
                self._fence_seen = self.ap.fence_changes
                run = self.run
            msg = VehicleFence(run_id=run, uav_id=self.s.vehicle_id, shapes=[fence_shape_wire(sh) for sh in applied],
                               not_applied_seqs=[sh.seq for sh in dropped])
            if msg == self._fence_sent and not again:
                return
            self._fence_sent = msg
            try:
                self._fence_pub.put(codec.encode(msg))
            except Exception as exc:  # rebinding or closing
                log.debug("fence put failed: %s", exc)

    def close(self) -> None:
        self._stop.set()
        runtime.undeclare_all(self._run_decl)
        runtime.undeclare_all(self._decl)
        for t in self._threads:
            t.join(timeout=2.0)
        for link in self.links:
            link.close()
        log.info("autopilot %d stopped: %d steps, counts %s, rejects %d", self.s.vehicle_id, self.steps,
                 self.iface.counts, self.rejects.total)
        log.info("autopilot %d estimator vs ground truth (HIL_STATE_QUATERNION): %s", self.s.vehicle_id,
                 self.iface.truth.summary())

    def status(self) -> AutopilotStatus:
        """What ``@ctl/autopilot/<id>/status`` answers (never called under the core lock: it takes it)."""
        total, by_key = self.rejects.snapshot()
        with self.lock:
            cmd = self.ap.cmd
            mode, armed, failsafe = cmd.state.value, cmd.armed, cmd.failsafe
            t_sim_s = self.ap.now_us / 1e6
            link_counts = dict(self.iface.counts)
            run = self.run
        return AutopilotStatus(uav_id=self.s.vehicle_id, run_id=run, steps=self.steps, sim_payloads=self._sim_payloads,
                               rejects_total=total, rejects_by_key=by_key, mode=mode, armed=armed, failsafe=failsafe,
                               t_sim_s=t_sim_s, link_counts=link_counts,
                               udp_send_errors=sum(link.errors for link in self.links))

    # -- Zenoh callbacks -------------------------------------------------------------------
    def _on_status(self, query: zenoh.Query) -> None:
        """A status query (its payload, if any, is not read: garbage there changes nothing). Answered on this
        autopilot's own key, also for a wildcard query."""
        runtime.reply(query, self.status(), self.status_key)

    def _on_sensor(self, sample: zenoh.Sample) -> None:
        # the lockstep critical path: the physics server waits for this reply before stepping, so it
        # goes on the wire first; telemetry, diagnostics and counters follow (sim_after)
        data = sample.payload.to_bytes()
        self._sim_payloads += 1
        with self.lock:
            iface = self.iface
            replies, err = iface.sim_reply(data)
        if err is not None:
            self.rejects.reject(str(sample.key_expr), err)
            return
        if replies:
            try:  # one put, also when physics batches sensor frames (the join of one reply is that reply)
                self._act_pub.put(b"".join(replies))
            except Exception as exc:  # rebinding or closing
                log.debug("sim_actuator put failed: %s", exc)
                return
            self.steps += len(replies)
        with self.lock:
            if iface is not self.iface:  # reset in between (a run announcement): its telemetry is stale
                return
            tele = iface.sim_after()
            fence_changed = self.ap.fence_changes != self._fence_seen  # e.g. decided on the first GPS fix
        if tele:
            self._broadcast(tele)
        if fence_changed:
            self._publish_fence()

    def _on_mavlink_in(self, sample: zenoh.Sample) -> None:
        self._client_frames(sample.payload.to_bytes(), str(sample.key_expr), None)

    def _client_frames(self, data: bytes, where: str, origin: "_UdpLink | None") -> None:
        trace = None
        with self.lock:
            iface = self.iface
            bad0 = iface.counts["bad_frames"]
            sp0 = iface.counts["setpoints"]
            out = iface.handle_mavlink(data)
            if self._trace_pub is not None and iface.counts["setpoints"] != sp0:  # applied: stamp it now
                trace = SetpointTrace(run_id=self.run, uav_id=self.s.vehicle_id, t_applied_mono_ns=time.monotonic_ns(),
                                      setpoints_applied=iface.counts["setpoints"],
                                      vel_ned_mps=tuple(self.ap.offboard_sp.vel))
            bad = iface.counts["bad_frames"] - bad0
            save = None
            if iface.params_set:
                if self.s.params_file:  # the world's geofence is set from the world at each start instead
                    self._kept.update((k, v) for k, v in iface.params_set.items() if k not in WORLD_PARAMS)
                    self._kept_version += 1
                    save = (self._kept_version, dict(self._kept))
                iface.params_set.clear()
            lists = self._stored_lists()
            store = None
            if self.s.storage_file and any(a is not b for a, b in zip(lists, self._stored)):
                self._stored = lists
                self._stored_version += 1
                store = (self._stored_version, storage.lists_of(self.ap))
            fence_changed = self.ap.fence_changes != self._fence_seen  # an upload, a clear, a GF_ACTION change
        if bad:
            self.rejects.reject(where, f"{bad} bad MAVLink frame(s)")
        if save is not None:
            self._save_params(*save)
        if store is not None:
            self._save_storage(*store)
        if out:
            self._broadcast(out, origin)
        if trace is not None:  # after the echo: the trace costs the client's round trip nothing
            try:
                self._trace_pub.put(codec.encode(trace))
            except Exception as exc:  # rebinding or closing
                log.debug("setpoint trace put failed: %s", exc)
        if fence_changed:
            self._publish_fence()

    def stored_loaded(self) -> None:
        """Lists were loaded from the storage file (before start): they are what the file holds."""
        with self.lock:
            self._stored = self._stored_lists()

    def _stored_lists(self) -> tuple:
        """Under the core lock: the stored lists' objects (a change replaces the object)."""
        return (self.ap.mission.items, self.ap.fence_items, self.ap.rally_items)

    def _save_storage(self, version: int, lists: dict) -> None:
        """The storage file after a change of a stored list, outside the core lock; an older copy than the one
        written is not written. A failure is logged (the lists stay in memory)."""
        with self._storage_lock:
            if version <= self._stored_written:
                return
            try:
                storage.save(self.s.storage_file, lists)
                self._stored_written = version
            except OSError as exc:
                log.error("could not save mission, geofence and rally points to %s: %s", self.s.storage_file, exc)

    def _save_params(self, version: int, values: dict[str, float]) -> None:
        """The parameters file (settings.params_file) after a PARAM_SET, outside the core lock; links write
        one after the other, and a copy older than the one written is not written. A failure is logged."""
        with self._params_file_lock:
            if version <= self._kept_written:
                return
            try:
                save_params_file(self.s.params_file, values)
                self._kept_written = version
            except OSError as exc:
                log.error("could not save the parameters to %s: %s", self.s.params_file, exc)

    def _on_estop(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        cmd = self.rejects.decode(EstopCommand, key, sample.payload.to_bytes())
        if cmd is None:
            return
        if cmd.run_id != self.run:  # on this run's key, about another run
            self.rejects.reject(key, f"e-stop {cmd.request_id} is for run {cmd.run_id!r}, not {self.run!r}")
            return
        vid = self.s.vehicle_id
        if cmd.uav_ids and vid not in cmd.uav_ids:
            return
        with self.lock:
            res, reason = self.ap.estop(cmd.behaviour)
            out = self.iface.drain_events()
        log.warning("e-stop %s (%s): %s %s", cmd.request_id, cmd.reason, cmd.behaviour, res.name)
        ack = EstopAck(run_id=self.run, request_id=cmd.request_id, source=messages.estop_autopilot_source(vid),
                       t_wall_s=time.time(), uav_id=vid)
        try:
            self._ack_pub.put(codec.encode(ack))
        except Exception as exc:  # rebinding or closing
            log.debug("estop ack put failed: %s", exc)
        if out:
            self._broadcast(out)

    def _on_announce(self, sample: zenoh.Sample) -> None:
        ann = self.rejects.decode(RunAnnounce, keys.run_announce_key(), sample.payload.to_bytes())
        if ann is not None:
            self.apply_announce(ann)

    def apply_announce(self, ann: RunAnnounce) -> None:
        if ann.state == "running":
            # check and rebind under the bind lock (the announce callback and the start-up query
            # thread both get here); not under self.lock: undeclaring a subscriber may wait for
            # its running callback, which takes self.lock
            with self._bind_lock:
                if ann.run_id == self.run:
                    return
                log.info("run %s running: rebinding from %s and resetting the vehicle", ann.run_id, self.run)
                with self.lock:  # reset before the new run's frames can arrive
                    self.ap.reset()
                    self.iface = MavlinkInterface(self.ap, self.s.vehicle_id)
                self.bind_run(ann.run_id)
        elif ann.state == "stopped" and ann.run_id == self.run:
            log.info("run %s stopped: vehicle idle (disarmed, reset)", ann.run_id)
            with self.lock:
                self.ap.reset()
                self.iface = MavlinkInterface(self.ap, self.s.vehicle_id)

    def _query_current_run(self) -> None:
        try:
            for reply in self.session.get(keys.ctl_key("control", "run"), timeout=CONTROL_RUN_QUERY_TIMEOUT_S):
                if reply.ok is not None:
                    ann = self.rejects.decode(RunAnnounce, keys.ctl_key("control", "run"), reply.ok.payload.to_bytes())
                    if ann is not None and not self._stop.is_set():
                        self.apply_announce(ann)
        except Exception as exc:  # no control plane, or closing
            log.debug("no current run from the control plane: %s", exc)

    # -- UDP -------------------------------------------------------------------------------
    def _udp_loop(self, link: _UdpLink) -> None:
        while not self._stop.is_set():
            try:
                data, addr = link.sock.recvfrom(UDP_MAX_BYTES)
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                time.sleep(0.01)  # ICMP error of an earlier send: retry
                continue
            link.client = addr
            try:
                self._client_frames(data, f"udp:{link.name}", link)
            except Exception:  # never lose the link to one datagram
                log.exception("udp:%s: a datagram from %s could not be handled", link.name, addr)

    def _broadcast(self, frames: list[bytes], origin: "_UdpLink | None" = None) -> None:
        """Every link gets the frames; the link a command came from first (ACK / echo latency)."""
        data = b"".join(frames)
        if origin is not None:
            origin.send(data)
        try:
            self._out_pub.put(data)
        except Exception as exc:  # session closing
            log.debug("mavlink_out put failed: %s", exc)
        for link in self.links:
            if link is not origin:
                link.send(data)
