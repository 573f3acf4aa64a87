"""Stand-in physics and autopilots for the control plane's tests and for ``skylane bench estop``
when the real services are not there: the Zenoh side of them that the control plane talks to,
and nothing more (no simulation).

- physics: queryables ``ctl_key("physics", "start" | "stop" | "status")`` replying PhysicsReply / PhysicsStatus;
  on start it binds to the run and acknowledges e-stops as ``physics``; the verbs in ``hold`` it keeps
  unanswered (until it closes), as a physics too busy to answer before the querier's deadline;
- autopilot i: follows RunAnnounce, acknowledges e-stops as ``autopilot-<i>`` and answers
  ``ctl_vehicle_key("autopilot", i, "status")`` with an AutopilotStatus (the run it is bound to, no flying);
- each holds its liveliness token (physics/standin, autopilot/<i>), like the real ones.

Run as a process: ``python -m services.control.standin --drones 3 --connect tcp/127.0.0.1:PORT``.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import msgpack
import zenoh

from services.common import keys, messages, runtime
from services.common.codec import Rejects, decode, encode
from services.common.messages import AutopilotStatus, EstopAck, EstopCommand, PhysicsReply, PhysicsStatus, RunAnnounce
from services.common.zenoh_settings import ZenohSettings

log = logging.getLogger("skylane.standin")


class _Acker:
    """One e-stop responder (physics or one autopilot), rebinding its keys per run."""

    def __init__(self, session: zenoh.Session, source: str, uav_id: int, rejects: Rejects, record: list):
        self._session = session
        self.source = source
        self.uav_id = uav_id
        self._rejects = rejects
        self._record = record
        self._lock = threading.Lock()
        self.run_id: str | None = None
        self._sub = None
        self._pub = None
        self.enabled = True
        self._closed = False

    def bind(self, run_id: str) -> None:
        with self._lock:
            if run_id == self.run_id or self._closed:
                return
            self._unbind()
            self._pub = self._session.declare_publisher(keys.run_key(run_id, "safety_estop_ack"),
                                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                                        priority=zenoh.Priority.REAL_TIME, express=True)
            self._sub = self._session.declare_subscriber(keys.run_key(run_id, "safety_estop"), self._on_estop)
            self.run_id = run_id

    def _unbind(self) -> None:
        runtime.undeclare_all([d for d in (self._pub, self._sub) if d is not None])  # the subscriber first
        self._sub = self._pub = None

    def _on_estop(self, sample: zenoh.Sample) -> None:
        cmd = self._rejects.decode(EstopCommand, str(sample.key_expr), sample.payload.to_bytes())
        if cmd is None:
            return
        targeted = not cmd.uav_ids or self.uav_id in cmd.uav_ids or self.source == messages.ESTOP_PHYSICS_SOURCE
        if self.source == messages.ESTOP_PHYSICS_SOURCE and not cmd.pause_physics:
            targeted = False
        self._record.append((self.source, cmd))
        if not (self.enabled and targeted):
            return
        with self._lock:
            pub = self._pub
        if pub is not None:
            pub.put(encode(EstopAck(run_id=cmd.run_id, request_id=cmd.request_id, source=self.source,
                                    t_wall_s=time.time(), uav_id=self.uav_id)))

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._unbind()


class StandIn:
    """Stand-in physics (unless ``physics=False``) and autopilots ``0..drones-1`` on one session."""

    def __init__(self, session: zenoh.Session, drones: int = 3, physics: bool = True,
                 start_reply: dict | None = None, silent: set[str] | None = None, current_run: str | None = None,
                 hold: set[str] | None = None):
        self.session = session
        self.hold = set(hold or ())  # "start" / "stop": received, never answered (the querier times out)
        self.held: list[zenoh.Query] = []
        self.rejects = Rejects(log)
        self.estops: list[tuple[str, EstopCommand]] = []
        self.starts: list[dict] = []
        self.stops: list[dict] = []
        self.announces: list[RunAnnounce] = []
        self.start_reply = start_reply or {"ok": True, "error": ""}
        self._bound = threading.Condition()
        self._decl: list = []
        self._tokens: list = []
        self.ackers = [_Acker(session, messages.estop_autopilot_source(i), i, self.rejects, self.estops) for i in range(drones)]
        self.physics = _Acker(session, messages.ESTOP_PHYSICS_SOURCE, -1, self.rejects, self.estops) if physics else None
        for a in self.all_ackers():
            a.enabled = a.source not in (silent or set())
        if physics:
            self._decl.append(session.declare_queryable(keys.ctl_key("physics", "start"), self._on_start))
            self._decl.append(session.declare_queryable(keys.ctl_key("physics", "stop"), self._on_stop))
            self._decl.append(session.declare_queryable(keys.ctl_key("physics", "status"), self._on_status))
            self._tokens.append(session.liveliness().declare_token(keys.liveliness_key("physics", "standin")))
        for a in self.ackers:
            self._decl.append(session.declare_queryable(keys.ctl_vehicle_key("autopilot", a.uav_id, "status"),
                                                        lambda q, a=a: self._on_autopilot_status(a, q)))
        for i in range(drones):
            self._tokens.append(session.liveliness().declare_token(keys.liveliness_key("autopilot", str(i))))
        self._decl.append(session.declare_subscriber(keys.run_announce_key(), self._on_announce))
        if current_run is not None:  # already simulating a run (the control plane restarted, say)
            for a in self.all_ackers():
                a.bind(current_run)

    def all_ackers(self) -> list[_Acker]:
        return [*self.ackers, *([self.physics] if self.physics else [])]

    def _on_start(self, query: zenoh.Query) -> None:
        req = msgpack.unpackb(query.payload.to_bytes(), raw=False) if query.payload else {}
        self.starts.append(req)
        if "start" in self.hold:
            self.held.append(query)  # kept: a dropped query would end with no reply, not time out
            return
        if self.start_reply.get("ok") and isinstance(req, dict) and "run_id" in req:
            self.physics.bind(req["run_id"])
        query.reply(keys.ctl_key("physics", "start"), encode(PhysicsReply(**self.start_reply)))

    def _on_stop(self, query: zenoh.Query) -> None:
        req = msgpack.unpackb(query.payload.to_bytes(), raw=False) if query.payload else {}
        self.stops.append(req)
        if "stop" in self.hold:
            self.held.append(query)
            return
        query.reply(keys.ctl_key("physics", "stop"), encode(PhysicsReply(ok=True)))

    def _on_status(self, query: zenoh.Query) -> None:
        run_id = self.physics.run_id if self.physics else None
        query.reply(keys.ctl_key("physics", "status"),
                    encode(PhysicsStatus(ok=True, state="running" if run_id else "idle", run_id=run_id or "")))

    def _on_autopilot_status(self, acker: _Acker, query: zenoh.Query) -> None:
        total, by_key = self.rejects.snapshot()
        status = AutopilotStatus(uav_id=acker.uav_id, run_id=acker.run_id or keys.DEFAULT_RUN, steps=0, sim_payloads=0,
                                 rejects_total=total, rejects_by_key=by_key, mode="idle", armed=False)
        try:
            query.reply(keys.ctl_vehicle_key("autopilot", acker.uav_id, "status"), encode(status))
        except Exception as exc:  # closing, or the querier gone
            log.warning("could not answer the status query on %s: %s", query.key_expr, exc)

    def _on_announce(self, sample: zenoh.Sample) -> None:
        ann = decode(RunAnnounce, sample.payload.to_bytes())
        self.announces.append(ann)
        if ann.state == "running":
            for a in self.ackers:
                a.bind(ann.run_id)
        with self._bound:
            self._bound.notify_all()

    def wait_bound(self, run_id: str, timeout_s: float = 10.0) -> bool:
        """Until every responder listens on ``run_id``'s e-stop key."""
        with self._bound:
            return self._bound.wait_for(lambda: all(a.run_id == run_id for a in self.all_ackers()), timeout_s)

    def wait_announce(self, state: str, run_id: str, timeout_s: float = 10.0) -> bool:
        with self._bound:
            return self._bound.wait_for(
                lambda: any(a.run_id == run_id and a.state == state for a in self.announces), timeout_s)

    def close(self) -> None:
        # Undeclare what rebinds the ackers first, so none declares a subscriber after it closed
        # (a callback subscriber still referenced at interpreter exit keeps the process from exiting).
        runtime.undeclare_all(self._decl)  # reverse order: the announce subscriber first
        runtime.undeclare_all(self._tokens)
        for q in self.held:
            try:
                q.drop()
            except Exception:
                pass
        self.held.clear()
        for a in self.all_ackers():
            a.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.control.standin", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--drones", type=int, default=3)
    p.add_argument("--no-physics", action="store_true")
    p.add_argument("--log-level", default="INFO")
    ZenohSettings.add_arguments(p)
    args = p.parse_args(argv)
    runtime.setup_logging(args.log_level)
    stop = runtime.shutdown_event()
    with runtime.session_scope(ZenohSettings.from_args(args)) as session:
        standin = StandIn(session, drones=args.drones, physics=not args.no_physics)
        with runtime.liveliness(session, "standin"):
            log.info("stand-in physics=%s autopilots=%d up", not args.no_physics, args.drones)
            stop.wait()
        standin.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
