"""`skylane bench NAME`: the benchmarks. Each prints a table; `--json FILE` writes the numbers."""

from __future__ import annotations

import importlib
import sys

BENCHES = {
    "rtf": ("services.bench.rtf", "lockstep / real-time RTF with each autopilot its own process"),
    "latency": ("services.bench.latency", "MAVLink setpoint sent by a client -> applied by the autopilot"),
    "estop": ("services.bench.estop", "REST e-stop call -> last acknowledgement"),
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in BENCHES:
        print("usage: skylane bench {" + ",".join(BENCHES) + "} [ARGS...]\n")
        for name, (_, help_) in BENCHES.items():
            print(f"  {name:<8} {help_}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    return int(importlib.import_module(BENCHES[argv[0]][0]).main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
