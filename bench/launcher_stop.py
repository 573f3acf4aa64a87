"""How long the launcher takes to stop a stack of physics + N autopilots (one process each).

    python bench/launcher_stop.py [N ...]     (default 20)

Prints a table: vehicles, seconds from Launcher.stop() to every child gone, the exit codes seen.
"""

from __future__ import annotations

import sys
import tempfile
import time

from services.deploy.harness import local_stack


def measure(n: int) -> tuple[float, list[int]]:
    with tempfile.TemporaryDirectory() as d, local_stack(drones=n, services=("physics", "autopilots"),
                                                         work_dir=d) as stack:
        t0 = time.monotonic()
        codes = stack.stop()
        return time.monotonic() - t0, sorted(set(codes.values()))


def main() -> None:
    counts = [int(a) for a in sys.argv[1:]] or [20]
    print(f"{'vehicles':>8}  {'stop s':>7}  exit codes")
    for n in counts:
        dt, codes = measure(n)
        print(f"{n:>8}  {dt:>7.2f}  {codes}")


if __name__ == "__main__":
    main()
