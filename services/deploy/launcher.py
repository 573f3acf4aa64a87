"""Starts the stack as separate processes, waits until each is live, supervises, stops cleanly.

``plan(config)`` is pure: it says which processes to start, with which arguments, and which
liveliness token means each one is ready. ``Launcher`` runs a plan.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.common import keys, procs, runtime
from services.common.zenoh_settings import SessionCancelled, ZenohSettings
from services.deploy.config import LaunchConfig

log = logging.getLogger("skylane.launcher")


@dataclass
class ProcessSpec:
    name: str
    argv: list[str]
    ready_key: str | None  # liveliness key that means "up"; None: no token to wait for
    env: dict = field(default_factory=dict)
    ready_tcp: str | None = None  # also wait until this tcp/HOST:PORT accepts connections (an HTTP server)
    essential: bool = True  # its death ends the stack (an autopilot's does not: the others fly on)


def zenoh_args(settings: ZenohSettings) -> list[str]:
    out = ["--mode", settings.mode]
    for e in settings.connect:
        out += ["--connect", e]
    for e in settings.listen:
        out += ["--listen", e]
    if settings.runtime != ZenohSettings.runtime:
        out += ["--zenoh-runtime", settings.runtime]
    return out


def write_zenoh_file(cfg: LaunchConfig) -> str:
    """The services' Zenoh settings as a JSON file in work_dir (passed as --zenoh-config)."""
    path = Path(cfg.work_dir) / "zenoh.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"zenoh": cfg.zenoh_settings().to_dict()}, indent=2) + "\n")
    return str(path)


def plan(cfg: LaunchConfig, world_file: str, extra: dict[str, list[str]] | None = None,
         zenoh_file: str | None = None) -> list[ProcessSpec]:
    """The processes of this host, in start order. ``extra`` appends arguments per service name;
    ``zenoh_file`` (see ``write_zenoh_file``) carries every Zenoh setting, else mode/endpoints go as flags."""
    extra = extra or {}
    z = ["--zenoh-config", zenoh_file] if zenoh_file else zenoh_args(cfg.zenoh_settings())
    common = ["--log-level", cfg.log_level]
    specs: list[ProcessSpec] = []
    if cfg.hub_listen:
        hub_argv = ["hub", *sum((["--listen", e] for e in cfg.hub_listen), []), *common,
                    *(["--low-latency"] if cfg.zenoh_settings().low_latency else [])]
        specs.append(ProcessSpec("hub", hub_argv, keys.liveliness_key("hub", "main")))
    run = ["--run", cfg.run]
    if "physics" in cfg.services:
        # lockstep: the first step waits for every vehicle's autopilot (the launcher starts them one by
        # one, here or on other hosts), so that a run is the same for a seed whenever each one came up
        wait = ["--wait-for", str(cfg.drones)] if cfg.clock == "lockstep" else []
        specs.append(ProcessSpec("physics", [
            "physics", "--drones", str(cfg.drones), "--world", world_file, "--clock", cfg.clock,
            "--seed", str(cfg.seed), "--realtime-batch", str(cfg.realtime_batch), *wait, *run, *z, *common,
            *extra.get("physics", [])],
            keys.liveliness_key("physics", "main")))
    if "autopilots" in cfg.services:
        for i in cfg.ids_here():
            udp = (["--udp", "--udp-offboard-port", str(cfg.udp_offboard_base + i),
                    "--udp-local-port", str(cfg.udp_local_base + i), "--udp-gcs-port", str(cfg.udp_gcs_port)]
                   if cfg.udp else ["--no-udp"])
            keep = ["--params-file", str(Path(cfg.work_dir) / "params" / f"autopilot-{i}.json"),
                    "--storage-file", str(Path(cfg.work_dir) / "storage" / f"autopilot-{i}.json")] \
                if cfg.persist_params else []
            specs.append(ProcessSpec(f"autopilot-{i}", [
                "autopilot", "--id", str(i), *run, *udp, *keep, *z, *common, *extra.get("autopilot", [])],
                keys.liveliness_key("autopilot", str(i)), essential=False))
    work = Path(cfg.work_dir)
    if "safety" in cfg.services:
        specs.append(ProcessSpec("safety", ["safety", *run, *z, *common, *extra.get("safety", [])],
                                 keys.liveliness_key("safety", "main")))
    if "recorder" in cfg.services:
        specs.append(ProcessSpec("recorder", [
            "recorder", *run, "--out-dir", str(work / "recordings"), *z, *common, *extra.get("recorder", [])],
            keys.liveliness_key("recorder", "main")))
    if "policy" in cfg.services:
        specs.append(ProcessSpec("policy", ["policy", *run, *z, *common, *extra.get("policy", [])],
                                 keys.liveliness_key("policy", "main")))
    if "control" in cfg.services:
        specs.append(ProcessSpec("control", [
            "control", "--host", cfg.control_host, "--port", str(cfg.control_port),
            "--recordings-dir", str(work / "recordings"), *z, *common, *extra.get("control", [])],
            keys.liveliness_wildcard("control"), ready_tcp=_http_endpoint(cfg.control_host, cfg.control_port)))
    return specs


def _http_endpoint(host: str, port: int) -> str:
    """Where to probe a server bound to ``host``: a wildcard address is probed on loopback."""
    probe = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(host, host)
    return f"tcp/[{probe}]:{port}" if ":" in probe else f"tcp/{probe}:{port}"


LOG_TAIL_LINES = 15  # of a service's log, in a LaunchError


class LaunchError(RuntimeError):
    pass


class LaunchCancelled(LaunchError):
    """The start was cancelled (a signal): what had started is stopped."""


class Launcher:
    """Runs a plan: start in order, wait for each token, supervise, stop in reverse order.
    ``cancel`` (e.g. set on SIGTERM) cuts a start short: ``start`` stops what it started and raises
    LaunchCancelled."""

    def __init__(self, cfg: LaunchConfig, specs: list[ProcessSpec], log_dir: Path, ready_timeout_s: float = 60.0,
                 cancel: threading.Event | None = None):
        self.cfg = cfg
        self.specs = specs
        self.log_dir = log_dir
        self.ready_timeout_s = ready_timeout_s
        self.cancel = cancel
        self.children: dict[str, procs.ServiceProcess] = {}
        self.session = None
        self.watch: procs.LivelinessWatch | None = None
        self.failed: dict[str, int] = {}
        self.ended_by: str | None = None  # the essential service whose death ended supervise()
        self._essential = {s.name for s in specs if s.essential}

    def start(self) -> None:
        try:
            for spec in self.specs:
                self._start_one(spec)
        except BaseException:
            self.stop()
            raise

    def _check_cancel(self, name: str) -> None:
        if self.cancel is not None and self.cancel.is_set():
            raise LaunchCancelled(f"start cancelled while starting {name}")

    def _start_one(self, spec: ProcessSpec) -> None:
        if spec.name in self.children:  # a second one would replace the first, never to be stopped
            raise LaunchError(f"the plan starts two processes named {spec.name}")
        self._check_cancel(spec.name)
        log.info("starting %s", spec.name)
        child = procs.ServiceProcess(spec.name, spec.argv, log_dir=self.log_dir, env=spec.env)
        self.children[spec.name] = child
        if spec.name == "hub":
            for ep in self.cfg.hub_listen:
                if not self._wait_until(spec, child, lambda ep=ep: procs.wait_tcp(ep, 0.25)):
                    raise LaunchError(f"hub did not listen on {ep}; see {self.log_dir / 'hub.log'}"
                                      + self._log_tail("hub"))
        if self.session is None:
            try:
                self.session = self.cfg.zenoh_settings().open(cancel=self.cancel)
            except SessionCancelled:
                raise LaunchCancelled(f"start cancelled while connecting to Zenoh ({spec.name})") from None
            self.watch = procs.LivelinessWatch(self.session)
        waits = []
        if spec.ready_key:
            waits.append((lambda: self.watch.wait_for({spec.ready_key}, timeout_s=0.25),
                          f"not live after {self.ready_timeout_s:.0f} s"))
        if spec.ready_tcp:
            waits.append((lambda: procs.wait_tcp(spec.ready_tcp, 0.25), f"does not accept connections on {spec.ready_tcp}"))
        for ready, failure in waits:
            if not self._wait_until(spec, child, ready):
                raise LaunchError(f"{spec.name} {failure} (exit code {child.proc.poll()}); "
                                  f"see {self.log_dir / (spec.name + '.log')}" + self._log_tail(spec.name))

    def _log_tail(self, name: str, lines: int = LOG_TAIL_LINES) -> str:
        """The last lines of a service's log, for an error that outlives a temporary work directory."""
        try:
            text = (self.log_dir / f"{name}.log").read_text(errors="replace")
        except OSError as exc:
            return f" (log unreadable: {exc})"
        tail = text.splitlines()[-lines:]
        return "; its log ends:\n" + "\n".join("  | " + ln for ln in tail) if tail else "; its log is empty"

    def _wait_until(self, spec: ProcessSpec, child: procs.ServiceProcess, ready) -> bool:
        """Poll ``ready()`` (it waits up to 0.25 s) until true, the child dies, the start is cancelled, or
        the ready timeout; true only with the child still alive (not another process that answered)."""
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if ready():
                return child.alive()
            if not child.alive():
                return False
            self._check_cancel(spec.name)
        return False

    def check_children(self) -> str | None:
        """Log every child that died since the last look; the first essential one that did (else None)."""
        essential = self._essential
        dead = None
        for name, child in self.children.items():
            if name not in self.failed and not child.alive():
                self.failed[name] = child.proc.returncode
                log.error("%s exited with code %s; see %s%s", name, child.proc.returncode,
                          self.log_dir / f"{name}.log", self._log_tail(name, 5))
                if name in essential and dead is None:
                    dead = name
        return dead

    def supervise(self, stop: threading.Event, until=None, poll_s: float = 0.2) -> None:
        """Block until ``stop`` is set, ``until()`` returns true, or an essential service died
        (``ended_by`` names it; an autopilot that dies is logged and the others go on)."""
        while not stop.is_set():
            dead = self.check_children()
            if dead is not None:
                self.ended_by = dead
                log.error("%s is gone: stopping the stack", dead)
                return
            if until is not None and until():
                return
            stop.wait(poll_s)

    def stop_tiers(self) -> list[list[str]]:
        """The children in reverse start order, each consecutive run of autopilots one tier: the autopilots
        depend on nothing that stops after them and nothing on each other, so they stop together (30 of
        them one after another took 30 waits); every other service keeps its turn (the control plane ends
        its run through physics before physics goes, the hub goes last)."""
        tiers: list[list[str]] = []
        for name in reversed(list(self.children)):
            if name.startswith("autopilot-") and tiers and tiers[-1][0].startswith("autopilot-"):
                tiers[-1].append(name)
            else:
                tiers.append([name])
        return tiers

    def stop(self) -> dict[str, int]:
        """SIGINT the children tier by tier (``stop_tiers``; all of a tier at once, then kill what is
        left after the grace period); returns exit codes."""
        codes = {}
        if self.watch is not None:
            self.watch.close()
            self.watch = None
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None
        force = lambda: getattr(self.cancel, "count", 0) >= 2  # noqa: E731  (a second Ctrl-C: kill, do not wait)
        for tier in self.stop_tiers():
            try:
                for name in tier:
                    self.children[name].interrupt()
                for name in tier:
                    codes[name] = self.children[name].stop(force=force)
                    log.info("%s stopped (exit %s)", name, codes[name])
            except BaseException:  # interrupted (a signal handler raised): leave no child behind
                for child in self.children.values():
                    child.kill()
                raise
        return codes


def ensure_world(cfg: LaunchConfig) -> str:
    """The world file to load: the configured one, or the default world generated into work_dir."""
    if cfg.world:
        if not Path(cfg.world).exists():
            raise LaunchError(f"world: file {cfg.world!r} does not exist")
        return cfg.world
    from services.physics import world as world_mod

    out = Path(cfg.work_dir) / "world" / f"default-{cfg.seed}.sdf"
    world_mod.write(world_mod.generate(world_mod.WorldParams(seed=cfg.seed)), out)
    return str(out)


__all__ = ["LaunchConfig", "Launcher", "ProcessSpec", "plan", "ensure_world", "runtime"]
