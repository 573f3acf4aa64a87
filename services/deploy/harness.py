"""A whole local stack on free ports, for benchmarks, the demo and integration tests."""

from __future__ import annotations

import contextlib
import tempfile
import threading
from pathlib import Path
from typing import Iterator

from services.common import procs
from services.deploy.config import LaunchConfig
from services.deploy.launcher import Launcher, ensure_world, plan, write_zenoh_file


def _udp_ports(drones: int) -> tuple[int, int, int]:
    """Free UDP offboard and local bases and a GCS port whose ranges (base + vehicle id) do not overlap."""
    while True:
        offboard, local, gcs = procs.free_udp_port(), procs.free_udp_port(), procs.free_udp_port()
        ranges = (range(offboard, offboard + drones), range(local, local + drones))
        if abs(offboard - local) >= drones and gcs not in ranges[0] and gcs not in ranges[1] \
                and max(offboard, local) + drones <= 65536:
            return offboard, local, gcs


@contextlib.contextmanager
def local_stack(drones: int = 3, clock: str = "realtime", services: tuple[str, ...] = ("physics", "autopilots"),
                work_dir: str | Path | None = None, udp: bool = False, extra: dict | None = None,
                log_level: str = "WARNING", seed: int = 0, world: str | None = None,
                control_port: int | None = None, ready_timeout_s: float = 90.0,
                zenoh: dict | None = None, cancel: threading.Event | None = None) -> Iterator[Launcher]:
    """Start hub + ``services`` on a free port; yields the running Launcher (its ``session`` is a
    connected Zenoh client for the caller). Everything is stopped (SIGINT, then kill) on exit. ``cancel``
    set (a signal) cuts the start short: LaunchCancelled, with what had started stopped."""
    tmp = None
    if work_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="skylane-")
        work_dir = tmp.name
    port = procs.free_port()
    offboard, local, gcs = _udp_ports(drones) if udp else (14540, 14580, 14550)
    cfg = LaunchConfig(
        hub_listen=[f"tcp/127.0.0.1:{port}"], drones=drones, clock=clock, services=list(services), udp=udp,
        udp_offboard_base=offboard, udp_local_base=local, udp_gcs_port=gcs,
        control_port=control_port or procs.free_port(), work_dir=str(work_dir), log_level=log_level, seed=seed,
        world=world, **({} if zenoh is None else {"zenoh": zenoh}))
    world_file = ensure_world(cfg) if "physics" in services else ""
    launcher = Launcher(cfg, plan(cfg, world_file, extra, write_zenoh_file(cfg)), Path(work_dir) / "logs",
                        ready_timeout_s=ready_timeout_s, cancel=cancel)
    launcher.start()
    try:
        yield launcher
    finally:
        launcher.stop()
        if tmp is not None:
            tmp.cleanup()
