"""The ``skylane`` command: dispatches to each subcommand's module, imported lazily.

Every module named here has ``main(argv: list[str]) -> int``.
"""

from __future__ import annotations

import importlib
import os
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "hub": ("services.common.hub", "run the embedded Zenoh hub (a router-mode session)"),
    "world": ("services.physics.world_cli", "generate or inspect the urban SDF world"),
    "physics": ("services.physics.main", "run the physics server"),
    "autopilot": ("services.autopilot.main", "run one vehicle's autopilot"),
    "policy": ("services.policy.main", "run policy inference"),
    "safety": ("services.safety.main", "run the safety monitor"),
    "recorder": ("services.recorder.main", "run the MCAP recorder"),
    "replay": ("services.recorder.replay", "publish an MCAP recording back onto Zenoh"),
    "control": ("services.control.main", "run the FastAPI control plane"),
    "up": ("services.deploy.up", "start and supervise the whole stack"),
    "demo": ("services.deploy.demo", "the end-to-end demo: three drones fly crossing routes"),
    "status": ("services.deploy.status_cli", "what every service of a running stack reports (state, rejects)"),
    "mission": ("services.deploy.mission_cli", "upload, download, start or clear a vehicle's mission over Zenoh"),
    "bench": ("services.bench.main", "benchmarks: rtf, latency, estop"),
    "grid": ("services.grid.cli", "phase 1: grid world and attention DQN (train, eval, view)"),
}


def _usage() -> str:
    lines = ["usage: skylane COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def _die_with_parent() -> None:
    """A service started by a Skylane launcher (services.common.procs.ServiceProcess sets SKYLANE_PARENT_PID)
    gets SIGTERM, a clean stop, when that launcher dies, however it died: a SIGKILLed launcher or test run
    left its hub and services running. Linux only (PR_SET_PDEATHSIG); the variable is not passed on."""
    parent = os.environ.pop("SKYLANE_PARENT_PID", None)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal
    try:
        refused = ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError) as exc:
        print(f"skylane: cannot ask to stop with the launcher ({exc}); a killed launcher leaves this process",
              file=sys.stderr)
        return
    if refused:
        print(f"skylane: prctl(PR_SET_PDEATHSIG) refused ({os.strerror(ctypes.get_errno())}); a killed launcher "
              "leaves this process", file=sys.stderr)
        return
    if str(os.getppid()) != parent:  # it died before the prctl: nobody would signal us
        sys.exit(f"skylane: the launcher (pid {parent}) is gone")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    _die_with_parent()
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"skylane: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    from services.common.zenoh_settings import SessionCancelled
    try:
        return int(module.main(rest) or 0)
    except SessionCancelled as exc:  # a signal while waiting for the Zenoh router: a clean stop
        print(f"skylane {name}: {exc}; stopped", file=sys.stderr)
        return 0


if __name__ == "__main__":
    sys.exit(main())
