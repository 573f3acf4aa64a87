"""The safety monitor core (pure: no Zenoh, no clock, no environment; the adapter passes times in).

Feed it WorldState samples, CollisionEvents, HEARTBEAT arrival times and the Clock's pause flag;
it returns ``Output``: the SafetyEvents to publish and the Actions to take. Every event kind is an
*episode* with hysteresis (``hysteresis.EpisodeTracker``): one ``phase="start"`` event when it
begins, one ``phase="end"`` event when it has been clear for ``clear_hold_s``.

Kinds, keys and rules:

* ``conflict`` (pair): loss of separation predicted within ``lookahead_s`` (``cpa.py``); ends when
  the pair is clear of ``separation_m + clear_margin_m`` over the look-ahead.
* ``loss_of_separation`` (pair): closer than ``separation_m`` now; ends at ``separation_m +
  clear_margin_m``. Pairs are only checked when BOTH vehicles are airborne (z > ``airborne_alt_m``):
  drones parked next to each other on their pads are not a loss of separation.
* ``geofence`` (vehicle): outside +-``geofence_xy_m`` X/Y or above ``ceiling_m``, or breaking one of the
  shapes its autopilot applies from an uploaded fence (``vehicle_fence``: outside an inclusion polygon or
  circle, inside an exclusion one, on ground truth); ends when ``clear_margin_m`` back inside every limit
  and at least that far from every shape's edge.
* ``collision`` (vehicle, or the pair for drone-drone): from CollisionEvent; a ground touch below
  ``ground_crash_speed_mps`` is a landing and ignored (default 0: the physics server already drops
  landings). Ends ``collision_quiet_s`` (sim) after the last contact report.
* ``stale`` (vehicle): ``stale.py``; no action (SafetySpec has none), clock = monotonic seconds;
  frozen while paused and once the run is stopped (``run_stopped``, RunAnnounce state "stopped"): no
  episode starts or ends then, and the time paused does not count.

Geometry hysteresis runs on simulation time (``WorldState.t_sim_s``); a sim clock that jumps back
(physics restarted) starts a new epoch: geometry episodes are dropped silently.

Actions (``SafetySpec.on_<kind>``): ``hold``/``land`` command each vehicle of the event (both of a
pair), once per vehicle while any episode that caused it is active, never downgraded (land beats
hold); ``estop`` stops every vehicle once, latched until the simulation is resumed after a pause
(Clock.paused true -> false) or the run changes; with ``estop_pause_physics`` off (nothing to resume),
until every episode that asked for it has ended. While e-stopped, hold/land are not sent; when the latch
clears, those of the episodes still open are sent then (once each).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from services.common import fence_geometry as geometry
from services.common import mavlink as mav
from services.common.messages import (SAFETY_ACTIONS, SAFETY_EVENT_KINDS, CollisionEvent, SafetyEvent, VehicleFence,
                                      WorldState)
from services.common.scenario import SafetySpec
from services.safety import rules
from services.safety.cpa import MODES, pairwise
from services.safety.geofence import Geofence
from services.safety.hysteresis import Edge, EpisodeTracker
from services.safety.stale import StaleTracker

ACTIONS = SAFETY_ACTIONS  # the wire contract defines them (SafetyEvent checks against them)
KINDS = SAFETY_EVENT_KINDS
SEVERITY = {"conflict": "warning", "loss_of_separation": "critical", "geofence": "warning",
            "collision": "critical", "stale": "warning"}
_LEVEL = {"hold": 1, "land": 2}
SIM_RESTART_S = 1.0  # a WorldState this much older than the last one starts a new epoch


@dataclass(frozen=True)
class MonitorConfig:
    """Every tunable of the monitor, with units; ``validate`` names the field at fault."""

    separation_m: float = 5.0  # minimum 3D (sphere) or horizontal (cylinder) separation
    lookahead_s: float = 10.0  # conflict-prediction horizon
    stale_timeout_s: float = 2.0  # no WorldState entry / HEARTBEAT for this long -> stale
    on_conflict: str = "none"
    on_loss_of_separation: str = "none"
    on_geofence: str = "hold"
    on_collision: str = "estop"
    estop_behaviour: str = "hover"  # hover | land
    estop_pause_physics: bool = True
    geofence_xy_m: float = 100.0
    ceiling_m: float = 120.0
    cpa_mode: str = "sphere"  # sphere | cylinder
    vertical_separation_m: float = 3.0  # cylinder mode only
    airborne_alt_m: float = rules.AIRBORNE_ALT_M
    clear_margin_m: float = 0.5  # hysteresis distance band for separation and geofence
    clear_hold_s: float = 1.0  # an episode ends after being clear this long (sim s)
    collision_quiet_s: float = 1.0  # a collision episode ends this long after the last contact
    ground_crash_speed_mps: float = rules.GROUND_CRASH_SPEED_MPS
    require_heartbeat: bool = True  # a vehicle never heard on mavlink_out goes stale

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for name in ("separation_m", "stale_timeout_s", "geofence_xy_m", "ceiling_m", "vertical_separation_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a number > 0, got {v!r}")
        for name in ("lookahead_s", "clear_margin_m", "clear_hold_s", "collision_quiet_s", "ground_crash_speed_mps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be a number >= 0, got {v!r}")
        if not (isinstance(self.airborne_alt_m, (int, float)) and math.isfinite(self.airborne_alt_m)):
            raise ValueError(f"airborne_alt_m: must be a finite number, got {self.airborne_alt_m!r}")
        for kind in ("conflict", "loss_of_separation", "geofence", "collision"):
            if getattr(self, f"on_{kind}") not in ACTIONS:
                raise ValueError(f"on_{kind}: {getattr(self, f'on_{kind}')!r} is not one of {ACTIONS}")
        if self.estop_behaviour not in ("hover", "land"):
            raise ValueError(f"estop_behaviour: {self.estop_behaviour!r} is not hover or land")
        if self.cpa_mode not in MODES:
            raise ValueError(f"cpa_mode: {self.cpa_mode!r} is not one of {MODES}")

    @classmethod
    def from_spec(cls, spec: SafetySpec, geofence_xy_m: float = 100.0, ceiling_m: float = 120.0,
                  **extra) -> "MonitorConfig":
        """From a scenario's SafetySpec (+ its geofence) and the monitor-only tunables in ``extra``."""
        return cls(**spec.model_dump(), geofence_xy_m=geofence_xy_m, ceiling_m=ceiling_m, **extra)

    def action_for(self, kind: str) -> str:
        return getattr(self, f"on_{kind}", "none")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Action:
    """Something the adapter must do: ``hold``/``land`` ``uav_ids``, or ``estop`` every vehicle."""

    kind: str
    uav_ids: list[int]
    reason: str
    behaviour: str = ""  # estop: hover | land
    pause_physics: bool = True  # estop


@dataclass
class Output:
    events: list[SafetyEvent] = field(default_factory=list)
    actions: list[Action] = field(default_factory=list)

    def extend(self, other: "Output") -> "Output":
        self.events += other.events
        self.actions += other.actions
        return self


def _ids(key: tuple) -> list[int]:
    return list(key[1:])


def _pair_text(key: tuple) -> str:
    return f"uav {key[1]} and uav {key[2]}"


@dataclass(frozen=True)
class _EnuFence:
    """A vehicle's uploaded fence shapes on the world's ENU plane (x east, y north, metres): their names, and
    their ``fence_geometry`` shapes (points, radius_m, inclusion)."""

    names: tuple[str, ...]
    shapes: tuple[tuple, ...]

    @classmethod
    def of(cls, msg: VehicleFence) -> "_EnuFence":
        names, shapes = [], []
        for sh in msg.shapes:
            pts = []
            for lat, lon in sh.vertices_deg:
                n, e = mav.ned_from_gps(lat, lon, mav.WORLD_ORIGIN_LAT_DEG, mav.WORLD_ORIGIN_LON_DEG)
                pts.append((e, n))
            names.append(f"{sh.kind} {'circle' if sh.radius_m > 0.0 else 'polygon'} (fence item {sh.seq})")
            shapes.append((tuple(pts), sh.radius_m, sh.kind == "inclusion"))
        return cls(tuple(names), tuple(shapes))


_NO_FENCE = _EnuFence((), ())


class SafetyMonitor:
    """See the module docstring. Not thread-safe: the adapter calls it from one thread."""

    def __init__(self, config: MonitorConfig, run_id: str):
        self.config = config
        self.run_id = run_id
        self.geofence = Geofence(config.geofence_xy_m, config.ceiling_m)
        hold = config.clear_hold_s
        self._conflict = EpisodeTracker(hold)
        self._los = EpisodeTracker(hold)
        self._fence = EpisodeTracker(hold)
        self._collision = EpisodeTracker(0.0)
        self._stale_ep = EpisodeTracker(0.0)
        self.stale = StaleTracker(config.stale_timeout_s, config.require_heartbeat)
        self._last_contact: dict[tuple, float] = {}
        self._fences: dict[int, _EnuFence] = {}  # uav -> the uploaded shapes its autopilot applies
        self._speed: dict[int, float] = {}
        self._commanded: dict[int, tuple[int, set]] = {}  # uav -> (level, episode keys that caused it)
        self.estop_latched = False
        self._estop_causes: set[tuple] = set()  # the episodes that asked for an e-stop while latched
        self._paused = False
        self.stopped = False
        self.t_sim_s = 0.0
        self.last_step = -1
        self.samples = 0
        self.epochs = 0
        self.counts: dict[str, int] = {k: 0 for k in KINDS}
        self.nonfinite_velocity = 0  # vehicle entries with a finite position but a NaN/inf velocity
        self.actions_taken: dict[str, int] = {k: 0 for k in ACTIONS if k != "none"}

    # -- inputs ---------------------------------------------------------------------------------
    def world_state(self, ws: WorldState, now_s: float) -> Output:
        """One WorldState sample (``now_s``: monotonic receive time, for staleness)."""
        out = Output()
        if self.samples and ws.t_sim_s + SIM_RESTART_S < self.t_sim_s:
            self._new_epoch()
        elif self.samples and ws.step == self.last_step and ws.t_sim_s == self.t_sim_s:
            return out  # duplicate
        self.samples += 1
        self.t_sim_s, self.last_step = ws.t_sim_s, ws.step
        t = ws.t_sim_s
        cfg = self.config
        if not ws.vehicles:
            pos = vel = np.zeros((0, 3))
        else:
            pos = np.array([v.pos_enu_m for v in ws.vehicles], dtype=float)
            vel = np.array([v.vel_enu_mps for v in ws.vehicles], dtype=float)
        # a vehicle without a finite position cannot be checked and is left out; one with a finite position
        # but a non-finite velocity is still checked for distance and geofence, and predicted as standing still
        ok = np.isfinite(pos).all(axis=1)
        if not ok.all():
            pos, vel = pos[ok], vel[ok]
        ids = [v.uav_id for v, good in zip(ws.vehicles, ok.tolist()) if good]
        self.stale.saw_world(ids, now_s, t)
        self._speed.update(zip(ids, np.sqrt((vel * vel).sum(axis=1)).tolist()))  # NaN speed: unknown
        bad_vel = ~np.isfinite(vel).all(axis=1)
        if bad_vel.any():
            self.nonfinite_velocity += int(bad_vel.sum())
            vel = np.where(bad_vel[:, None], 0.0, vel)
        present = set(ids)

        # geofence: every vehicle, but only those near/over a limit or with an open episode in Python
        look = set(np.flatnonzero(self.geofence.outside(pos, cfg.clear_margin_m)).tolist())
        index = {u: k for k, u in enumerate(ids)}
        look.update(index[key[1]] for key in self._fence.active if key[1] in index)
        look.update(index[u] for u in self._fences if u in index)
        for k in sorted(look):
            p, key = tuple(pos[k].tolist()), ("geofence", ids[k])
            why = self.fence_breach(ids[k], p)
            # the margin test only matters for an open episode that is not breached now (hysteresis)
            clear = bool(why) or key not in self._fence.active or not self.fence_breach(ids[k], p, cfg.clear_margin_m)
            self._edge(out, self._fence.update(key, bool(why), clear, t, why), t)
        for e in self._fence.clear_missing({k for k in self._fence.active if k[1] in present}, t):
            self._edge(out, e, t)

        # pairs of airborne vehicles
        air = np.flatnonzero(pos[:, 2] > cfg.airborne_alt_m)
        seen_pairs: set = set()
        if len(air) >= 2:
            self._pairs(out, [ids[k] for k in air.tolist()], pos[air], vel[air], t, seen_pairs)
        for tracker, kind in ((self._conflict, "conflict"), (self._los, "loss_of_separation")):
            for e in tracker.clear_missing({(kind, *p) for p in seen_pairs}, t):
                self._edge(out, e, t)
        out.extend(self._collision_ends(t))
        return out

    def vehicle_fence(self, msg: VehicleFence) -> bool:
        """The uploaded shapes vehicle ``msg.uav_id`` applies (replacing those it had); checked from the next
        WorldState on. Vertices are projected on the world's ENU plane around the world origin. True if they
        changed (the autopilot also repeats them every second)."""
        fence = _EnuFence.of(msg)
        if fence == self._fences.get(msg.uav_id, _NO_FENCE):
            return False
        if fence.shapes:
            self._fences[msg.uav_id] = fence
        else:
            self._fences.pop(msg.uav_id)
        return True

    def fence_breach(self, uav_id: int, pos_enu_m, margin_m: float = 0.0) -> str:
        """'' when ``pos_enu_m`` is inside the box and the vehicle's uploaded fence (PX4's rule: outside every
        exclusion shape, inside one inclusion shape if there are any), and (``margin_m`` > 0) at least that
        far inside every limit and from the shapes' edges; else the first limit or shape at fault."""
        why = self.geofence.breach(tuple(pos_enu_m), margin_m)
        if why:
            return why
        fence = self._fences.get(uav_id)
        if fence is None:
            return ""
        k = geometry.violation(fence.shapes, float(pos_enu_m[0]), float(pos_enu_m[1]), margin_m)
        if k is None:
            return ""
        why = ("outside the " if fence.shapes[k][2] else "inside the ") + fence.names[k]
        return why if margin_m == 0.0 else f"within {margin_m:g} m of the edge of, or {why}"

    def _pairs(self, out: Output, ids: list[int], pos: np.ndarray, vel: np.ndarray, t: float,
               seen_pairs: set) -> None:
        """Only pairs in conflict now or with an open episode are visited in Python (N=100: 4950 pairs)."""
        cfg = self.config
        n = len(ids)
        now = pairwise(pos, vel, cfg.separation_m, cfg.lookahead_s, cfg.cpa_mode, cfg.vertical_separation_m)
        cand = set(np.flatnonzero(now.conflict).tolist())
        index = {u: k for k, u in enumerate(ids)}
        for key in [*self._conflict.active, *self._los.active]:
            ia, ib = index.get(key[1]), index.get(key[2])
            if ia is None or ib is None:
                continue  # not both airborne in this sample: clear_missing ends it
            i, j = min(ia, ib), max(ia, ib)
            cand.add(i * n - i * (i + 1) // 2 + (j - i - 1))  # position of (i, j) in triu order
        if not cand:
            return
        wide = pairwise(pos, vel, cfg.separation_m + cfg.clear_margin_m, cfg.lookahead_s, cfg.cpa_mode,
                        cfg.vertical_separation_m + cfg.clear_margin_m)
        for k in sorted(cand):
            a, b = sorted((ids[now.i[k]], ids[now.j[k]]))
            seen_pairs.add((a, b))
            ckey, lkey = ("conflict", a, b), ("loss_of_separation", a, b)
            dist, d_cpa, t_cpa = float(now.distance_m[k]), float(now.d_cpa_m[k]), float(now.t_cpa_s[k])
            info = {"distance_m": dist, "d_cpa_m": d_cpa, "t_cpa_s": t_cpa, "t_in_s": float(now.t_in_s[k])}
            for tr, key, on, clear in ((self._conflict, ckey, now.conflict[k], not wide.conflict[k]),
                                       (self._los, lkey, now.los[k], not wide.los[k])):
                ep = tr.active.get(key)
                low = min(ep.info["min_distance_m"], dist) if ep is not None else dist
                edge = tr.update(key, bool(on), bool(clear), t, {**info, "min_distance_m": low})
                if ep is not None and key in tr.active:
                    ep.info["min_distance_m"] = low
                self._edge(out, edge, t)

    def collision(self, ev: CollisionEvent) -> Output:
        """One CollisionEvent from the physics server (sim-timed)."""
        out = Output()
        kind = rules.collision_kind(ev.other, self._speed.get(ev.uav_id, math.nan), self.config.ground_crash_speed_mps)
        if kind is None:
            return out
        other = rules.other_uav(ev.other)
        key = ("collision", *sorted((ev.uav_id, other))) if other is not None else ("collision", ev.uav_id)
        t = max(ev.t_sim_s, self.t_sim_s) if math.isfinite(ev.t_sim_s) else self.t_sim_s
        self._last_contact[key] = t
        info = {"other": ev.other, "kind": kind, "pos_enu_m": ev.pos_enu_m}
        self._edge(out, self._collision.update(key, True, False, t, info), t)
        return out

    def heartbeat(self, uav_id: int, now_s: float) -> None:
        self.stale.saw_heartbeat(uav_id, now_s, self.t_sim_s if self.samples else math.nan)

    def clock(self, paused: bool, now_s: float) -> Output:
        """The Clock's pause flag. On a resume that ends an e-stop, the hold/land actions its latch held back."""
        out = Output()
        if self._paused and not paused:
            was_latched = self.estop_latched
            self.estop_latched = False  # resumed after the e-stop pause: the monitor may stop again
            self._estop_causes.clear()
            if was_latched:
                out.actions += self._held_back_actions()
        self._paused = paused
        if not self.stopped:
            self.stale.set_paused(paused, now_s)
        return out

    def run_stopped(self) -> None:
        """The control plane stopped the run: its vehicles falling silent is expected, not stale."""
        self.stopped = True
        self.stale.paused = True

    def tick(self, now_s: float) -> Output:
        """Periodic (e.g. 10 Hz, monotonic ``now_s``): staleness and collision ends."""
        out = Output()
        # paused, or the run stopped: stale episodes stay as they are (a silent vehicle is not fresh again,
        # and is not counted a second time after the resume)
        if not self.stale.paused:
            t_sim = self.t_sim_s if self.samples else math.nan
            for uav in sorted(self.stale.known()):
                why = self.stale.reasons(uav, now_s, t_sim_s=t_sim)
                clear = not self.stale.reasons(uav, now_s, self.config.stale_timeout_s / 2, t_sim)
                edge = self._stale_ep.update(("stale", uav), bool(why), clear, now_s, "; ".join(why))
                self._edge(out, edge, self.t_sim_s)
        out.extend(self._collision_ends(self.t_sim_s))
        return out

    # -- internals ------------------------------------------------------------------------------
    def _collision_ends(self, t: float) -> Output:
        out = Output()
        for key in list(self._collision.active):
            if t - self._last_contact.get(key, t) > self.config.collision_quiet_s:
                self._edge(out, self._collision.update(key, False, True, t), t)
                self._last_contact.pop(key, None)
        return out

    def _new_epoch(self) -> None:
        self.epochs += 1
        for tr in (self._conflict, self._los, self._fence, self._collision):
            tr.reset()
        self._last_contact.clear()
        self._commanded.clear()
        self._estop_causes.clear()
        if not self.config.estop_pause_physics:
            self.estop_latched = False

    def _edge(self, out: Output, edge: Edge | None, t_sim: float) -> None:
        if edge is None:
            return
        key, kind = edge.key, edge.key[0]
        info = edge.episode.info
        uav_ids = _ids(key)
        if not edge.started:
            unlatched = self._release(key)
            out.events.append(SafetyEvent(
                run_id=self.run_id, t_sim_s=t_sim, kind=kind, uav_ids=uav_ids, severity="info", phase="end",
                detail=f"{self._subject(key)}: {kind} cleared after {t_sim - edge.episode.started_s:.1f} s"
                       if kind != "stale" else f"{self._subject(key)}: fresh again",
                distance_m=info.get("min_distance_m", math.nan) if isinstance(info, dict) else math.nan))
            if unlatched:
                out.actions += self._held_back_actions()
            return
        self.counts[kind] += 1
        detail, dist, t_cpa = self._describe(kind, key, info)
        action, actions = self._act(kind, key, detail)
        out.actions += actions
        out.events.append(SafetyEvent(run_id=self.run_id, t_sim_s=t_sim, kind=kind, uav_ids=uav_ids,
                                      severity=SEVERITY[kind], detail=detail, distance_m=dist, t_cpa_s=t_cpa,
                                      action=action, phase="start"))

    @staticmethod
    def _subject(key: tuple) -> str:
        return _pair_text(key) if len(key) == 3 else f"uav {key[1]}"

    def _describe(self, kind: str, key: tuple, info) -> tuple[str, float, float]:
        cfg = self.config
        if kind == "conflict":
            return (f"{_pair_text(key)}: closest approach {info['d_cpa_m']:.1f} m in {info['t_cpa_s']:.1f} s, "
                    f"inside {cfg.separation_m:g} m in {max(info['t_in_s'], 0.0):.1f} s "
                    f"(look-ahead {cfg.lookahead_s:g} s, {cfg.cpa_mode})", info["d_cpa_m"], info["t_cpa_s"])
        if kind == "loss_of_separation":
            return (f"{_pair_text(key)}: {info['distance_m']:.2f} m apart (< {cfg.separation_m:g} m)",
                    info["distance_m"], info["t_cpa_s"])
        if kind == "geofence":
            return f"uav {key[1]} outside the geofence: {info}", math.nan, math.nan
        if kind == "collision":
            return f"{self._subject(key)}: {info['kind']} collision with {info['other']}", math.nan, math.nan
        return f"uav {key[1]} stale: {info}", math.nan, math.nan

    def _act(self, kind: str, key: tuple, detail: str) -> tuple[str, list[Action]]:
        want = self.config.action_for(kind) if kind != "stale" else "none"
        if want == "none":
            return "none", []
        if want == "estop":
            self._estop_causes.add(key)
            if self.estop_latched:
                return "none", []
            self.estop_latched = True
            self.actions_taken["estop"] += 1
            return "estop", [Action("estop", [], f"{kind}: {detail}", self.config.estop_behaviour,
                                    self.config.estop_pause_physics)]
        if self.estop_latched:
            return "none", []
        level, targets = _LEVEL[want], []
        for uav in _ids(key):
            have, causes = self._commanded.get(uav, (0, set()))
            causes.add(key)
            self._commanded[uav] = (max(have, level), causes)
            if have < level:
                targets.append(uav)
        if not targets:
            return "none", []
        self.actions_taken[want] += len(targets)
        return want, [Action(want, targets, f"{kind}: {detail}")]

    def _held_back_actions(self) -> list[Action]:
        """The e-stop latch has just cleared: the hold/land actions of the episodes still open, which the latch
        held back (their start edges have passed, so nothing else would send them). Sent once each, as a start
        edge would. Open episodes that ask for an e-stop do not stop again: the e-stop they asked for is what
        was just ended."""
        actions = []
        for tracker in (self._conflict, self._los, self._fence, self._collision):
            for key, ep in list(tracker.active.items()):
                kind = key[0]
                if self.config.action_for(kind) not in _LEVEL:
                    continue
                detail = self._describe(kind, key, ep.info)[0]
                actions += self._act(kind, key, f"{detail} (held back while e-stopped)")[1]
        return actions

    def _release(self, key: tuple) -> bool:
        """Forget what the ended episode ``key`` caused; True if that ended the e-stop latch."""
        unlatched = False
        if key in self._estop_causes:
            self._estop_causes.discard(key)
            if not self._estop_causes and self.estop_latched and not self.config.estop_pause_physics:
                # no pause (and so no resume) to wait for: the e-stop is over with what caused it
                self.estop_latched = False
                unlatched = True
        for uav in _ids(key):
            entry = self._commanded.get(uav)
            if entry is None:
                continue
            entry[1].discard(key)
            if not entry[1]:
                del self._commanded[uav]
        return unlatched

    def snapshot(self) -> dict:
        """Status for the control plane: active episodes, counts, actions, e-stop latch."""
        active = []
        for tr in (self._conflict, self._los, self._fence, self._collision, self._stale_ep):
            for key, ep in tr.active.items():
                active.append({"kind": key[0], "uav_ids": _ids(key), "since": ep.started_s})
        return {"run_id": self.run_id, "t_sim_s": self.t_sim_s, "samples": self.samples, "epochs": self.epochs,
                "active": active, "fence_shapes": {str(u): len(f.shapes) for u, f in sorted(self._fences.items())},
                "event_counts": dict(self.counts), "actions": dict(self.actions_taken),
                "nonfinite_velocity": self.nonfinite_velocity,
                "estop_latched": self.estop_latched, "paused": self._paused, "stopped": self.stopped}
