"""One router per resource: runs (and their telemetry), estop, services, health/metrics."""
