"""Prometheus metrics of the control plane, on a registry of its own (never the global one)."""

from __future__ import annotations

from typing import Callable, Iterable

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

ESTOP_BUCKETS_S = (0.001, 0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0)


class _LiveCollector(Collector):
    """Values read at scrape time: live services per name, and the active run's clock."""

    def __init__(self, services: Callable[[], dict[str, list[str]]], run: Callable[[], dict | None]):
        self._services = services
        self._run = run

    def collect(self) -> Iterable:
        alive = GaugeMetricFamily("skylane_control_services_alive", "live service instances (liveliness tokens)",
                                  labels=["service"])
        for name, instances in sorted(self._services().items()):
            alive.add_metric([name], len(instances))
        yield alive
        active = GaugeMetricFamily("skylane_control_run_active", "1 while a run is active")
        sim = GaugeMetricFamily("skylane_control_run_sim_time_seconds", "sim time of the active run")
        rtf = GaugeMetricFamily("skylane_control_run_rtf", "real-time factor of the active run")
        run = self._run()
        active.add_metric([], 1.0 if run else 0.0)
        yield active
        if run:
            sim.add_metric([], float(run.get("t_sim_s") or 0.0))
            rtf.add_metric([], float(run["rtf"]) if run.get("rtf") is not None else float("nan"))
            yield sim
            yield rtf


class ControlMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.runs_started = Counter("skylane_control_runs_started", "runs started", registry=r)
        self.runs_failed = Counter("skylane_control_runs_failed", "runs physics refused or did not start",
                                   registry=r)
        self.runs_finished = Counter("skylane_control_runs_finished", "runs ended, by reason", ["reason"],
                                     registry=r)
        self.estops = Counter("skylane_control_estops", "e-stops requested, by outcome", ["outcome"], registry=r)
        self.estop_latency = Histogram("skylane_control_estop_latency_seconds",
                                       "REST e-stop request to the last expected acknowledgement",
                                       buckets=ESTOP_BUCKETS_S, registry=r)
        self.rejected = Counter("skylane_control_rejected_payloads", "malformed Zenoh payloads, by channel",
                                ["channel"], registry=r)

    def watch(self, services: Callable[[], dict[str, list[str]]], run: Callable[[], dict | None]) -> None:
        self.registry.register(_LiveCollector(services, run))
