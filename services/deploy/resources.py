"""CPU and resident memory of the stack's processes, sampled with psutil."""

from __future__ import annotations

import time
from dataclasses import dataclass

import psutil


@dataclass
class Usage:
    name: str
    cpu_percent: float  # of one core, averaged over the window
    rss_mb: float  # at the end of the window


class ResourceMeter:
    """Call ``start()`` then ``stop()``; CPU is process time used between the two / wall time."""

    def __init__(self, pids: dict[str, int]):
        self._procs = {}
        for name, pid in pids.items():
            try:
                self._procs[name] = psutil.Process(pid)
            except psutil.NoSuchProcess:
                pass
        self._t0 = 0.0
        self._cpu0: dict[str, float] = {}

    @staticmethod
    def _cpu(p: psutil.Process) -> float:
        t = p.cpu_times()
        return t.user + t.system

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._cpu0 = {}
        for name, p in self._procs.items():
            try:
                self._cpu0[name] = self._cpu(p)
            except psutil.Error:
                pass

    def stop(self) -> list[Usage]:
        wall = max(time.monotonic() - self._t0, 1e-9)
        out = []
        for name, p in self._procs.items():
            try:
                cpu = self._cpu(p) - self._cpu0.get(name, 0.0)
                rss = p.memory_info().rss / 1e6
            except psutil.Error:
                continue
            out.append(Usage(name, 100.0 * cpu / wall, rss))
        return out


def table(rows: list[list], headers: list[str]) -> str:
    """A plain fixed-width text table."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = ["  ".join(c.rjust(w) if j else c.ljust(w) for j, (c, w) in enumerate(zip(r, widths))) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
