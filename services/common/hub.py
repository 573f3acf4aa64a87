"""The embedded Zenoh hub: a Python session in router mode (no zenohd binary is needed).

Gossip is on so that services configured as peers discover each other through the hub and
then talk directly (one hop instead of two); clients are unaffected.
"""

from __future__ import annotations

import argparse
import logging

from services.common import runtime
from services.common.zenoh_settings import DEFAULT_HUB, ZenohSettings

log = logging.getLogger("skylane.hub")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="skylane hub", description=__doc__)
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_HUB})")
    p.add_argument("--low-latency", action="store_true",
                   help="Zenoh low-latency transport (every session must use it too)")
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    runtime.setup_logging(args.log_level)
    settings = ZenohSettings(mode="router", connect=[], listen=args.listen or [DEFAULT_HUB], gossip=True,
                             low_latency=args.low_latency)  # runtime auto: Zenoh's own pools for a router
    stop = runtime.shutdown_event()
    with runtime.session_scope(settings) as session, runtime.liveliness(session, "hub", "main"):
        log.info("hub up, listening on %s", ", ".join(settings.listen))
        stop.wait()
    log.info("hub stopped")
    return 0
