"""Zenoh session settings as one typed object, validated with the field at fault.

The same services run on one machine or across many by changing these settings only
(``mode``, ``connect``, ``listen``), from a JSON/JSON5 file or the command line.
Embedded default: a ``client`` of the hub on ``tcp/127.0.0.1:7447`` (the launcher runs its services as
gossiping peers of that hub instead: services/deploy/config.PEER_MODE). ``runtime`` picks Zenoh's thread
pools for the process (RUNTIMES).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path

import zenoh

DEFAULT_HUB = "tcp/127.0.0.1:7447"
# whole string only (fullmatch: "$" would let a trailing newline through, which Zenoh refuses at open)
_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|unixsock-stream|ws)/.+")
_HOST_PORT = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[^\[\]:/\s]+):(\d{1,5})")  # HOST:PORT, IPv6 in brackets
MODES = ("client", "peer", "router")
MAX_CONNECT_TIMEOUT_MS = 86_400_000  # a day (-1 waits forever); Zenoh refuses values beyond an i64 with a raw error

#: Zenoh's thread pools (tokio runtimes), chosen per process by the ZENOH_RUNTIME environment variable, which
#: Zenoh reads once, when the process opens its first session. "compact" (the default of clients and peers): the rx, net and accept
#: pools handed over to the app pool's one worker thread, tx kept on its own, so a message costs fewer hand-offs
#: between Zenoh's threads (two in all instead of six). "zenoh": Zenoh's own defaults (rx 2 workers; tx, net, acc,
#: app 1 each). Measured side by side (`skylane bench rtf --drones 3 --zenoh-mode peer peer-zenohrt --repeat 4`,
#: 2026-12-15): lockstep 6.48x mean against 5.20x. Handing tx over too ("single", one thread) measured 7.25x,
#: but a router (the hub) then lost a third of a burst sent with CongestionControl.BLOCK (its receiving task
#: blocks on a full queue that only the tx task, on that same thread, can drain), and any process risks the same
#: wait between its delivering thread and a blocked put: not offered. A router (the hub) keeps Zenoh's pools
#: ("auto" gives it "zenoh"; "compact" is refused there): its receiving tasks forward with CongestionControl.BLOCK,
#: and with one receiving thread a single slow receiver stalled every other link (a review's repro: a 50 ms
#: subscriber of 200 kB BLOCK puts left an unrelated 100 Hz ping at 570/683 received, 2.1 s p50, against 686/686
#: and under 1 ms with Zenoh's pools). The price of "compact" in a client or peer: one receiving thread serves all
#: of the process's links, so a subscriber whose Python callback cannot keep up stalls the process's other
#: links too, not only its own (the same repro between peers: the ping at 388-456/685, 1.8-2.0 s p50, against
#: 684-685 and 0.4 ms). Our services' callbacks decode and hand over; a deployment with slow callbacks
#: chooses "zenoh".
RUNTIMES = {"compact": "(rx: (handover: app), net: (handover: app), acc: (handover: app))",
            "zenoh": None}
RUNTIME_CHOICES = ("auto", *RUNTIMES)
#: How a peer dials the peers it finds by scouting (gossip through the hub, or multicast). Zenoh's default,
#: "always", has both peers of a pair dial each other at once. With ``low_latency`` a transport has one link, so
#: one of the two opens is refused, and sometimes both sides then close and never retry ("Unable to connect to
#: any locator of scouted peer"): in 3 of 4 tries a hub with 4 low-latency peers came up with links missing, and
#: the lockstep ceiling bench got 1 exchange/s. "greater-zid": only the peer with the greater Zenoh id dials
#: (12 of 12 tries with every link up). A router is always dialled; a peer on Zenoh's default still dials ours.
AUTOCONNECT_STRATEGY = '{ peer: { to_router: "always", to_peer: "greater-zid" } }'
RUNTIME_ENV = "ZENOH_RUNTIME"
RUNTIME_MARK_ENV = "SKYLANE_ZENOH_RUNTIME"  # the value choose_runtime set (so children know it is not the user's)
log = logging.getLogger("skylane.zenoh")
_runtime_lock = threading.Lock()
_runtime_in_use: str | None = None  # what this process's first session chose (Zenoh keeps it for the process)


class SettingsError(ValueError):
    """A bad setting; the message names the field."""


class SessionCancelled(RuntimeError):
    """``ZenohSettings.open`` was cancelled (a signal) before the session was open."""


def tcp_host_port(endpoint: str) -> tuple[str, int] | None:
    """(host without IPv6 brackets, port) of a well-formed ``tcp/HOST:PORT`` endpoint (options after ``?``/``#``
    ignored), else None."""
    proto, _, address = endpoint.partition("/")
    m = _HOST_PORT.fullmatch(re.split(r"[?#]", address, maxsplit=1)[0]) if proto == "tcp" else None
    return (m.group(1).strip("[]"), int(m.group(2))) if m else None


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with a Zenoh endpoint (``tcp/HOST:PORT``, ``unixsock-stream/PATH``; a ``?`` or
    ``#`` suffix of options is allowed), or None."""
    if not _ENDPOINT.fullmatch(endpoint):
        return "is not like tcp/HOST:PORT"
    proto, _, address = endpoint.partition("/")
    address = re.split(r"[?#]", address, maxsplit=1)[0]
    if proto == "unixsock-stream":
        return None if address else "has no socket path"
    m = _HOST_PORT.fullmatch(address)
    if m is None:
        return "is not like tcp/HOST:PORT"
    if not 0 <= int(m.group(2)) <= 65535:
        return f"has port {m.group(2)}, not in 0..65535"
    return None


@dataclass
class ZenohSettings:
    """How a process joins the Zenoh network.

    mode: client (through a router: the default), peer (direct), or router (the hub).
    connect: endpoints to connect to, e.g. ``tcp/10.0.0.1:7447``.
    listen: endpoints to listen on (a router or a peer that others connect to).
    multicast_scouting: off by default (tests and shared machines must not find strangers).
    gossip: peer gossip scouting (peers that connect to one router then find each other).
    connect_timeout_ms: -1 waits and retries for the router forever; >=0 fails after that long.
    low_latency: Zenoh's low-latency unicast transport (no batching pipeline, no QoS priorities);
        every session of a deployment must agree, the hub included. Experimental, and nothing uses it
        by default: faster in bench/zenoh_lockstep_ceiling.py (3,844-4,232 exchanges/s against
        2,835-3,115 on the default transport) and slightly faster for 3 vehicles. Peers on it used to
        lose links at start-up (a stack of 30 never came up); AUTOCONNECT_STRATEGY fixed that, but in
        2 of 5 runs of 4 meshes each a Zenoh call (a put, an undeclare, a session open) still blocked
        for good on it (bench/zenoh_peer_mesh.py counts such hangs).
    runtime: Zenoh's thread pools in this process (see RUNTIMES): "auto" (the default: "compact" for a client
        or a peer, "zenoh" for a router), "compact" or "zenoh". The first session a process opens decides; a
        ZENOH_RUNTIME set in the environment wins over all of them.
    """

    mode: str = "client"
    connect: list[str] = field(default_factory=lambda: [DEFAULT_HUB])
    listen: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    gossip: bool = False
    connect_timeout_ms: int = 10_000
    low_latency: bool = False
    runtime: str = "auto"

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if self.mode not in MODES:
            raise SettingsError(f"zenoh.mode: {self.mode!r} is not one of {MODES}")
        for name in ("connect", "listen"):
            eps = getattr(self, name)
            if not isinstance(eps, list) or not all(isinstance(e, str) for e in eps):
                raise SettingsError(f"zenoh.{name}: must be a list of endpoint strings")
            for e in eps:
                why = endpoint_problem(e)
                if why is not None:
                    raise SettingsError(f"zenoh.{name}: endpoint {e!r} {why}")
            dup = next((e for i, e in enumerate(eps) if e in eps[:i]), None)
            if dup is not None:  # a second listener on it fails at open ("Address already in use")
                raise SettingsError(f"zenoh.{name}: endpoint {dup!r} is listed twice")
        if self.mode == "client" and not self.connect:
            raise SettingsError("zenoh.connect: a client needs at least one endpoint to connect to")
        if self.mode == "router" and not self.listen:
            raise SettingsError("zenoh.listen: a router needs at least one endpoint to listen on")
        t = self.connect_timeout_ms
        if isinstance(t, bool) or not isinstance(t, int) or not -1 <= t <= MAX_CONNECT_TIMEOUT_MS:  # bool is an int
            raise SettingsError(f"zenoh.connect_timeout_ms: {t!r} must be an integer in [-1, {MAX_CONNECT_TIMEOUT_MS}]")
        for name in ("multicast_scouting", "gossip", "low_latency"):
            if not isinstance(getattr(self, name), bool):
                raise SettingsError(f"zenoh.{name}: must be true or false")
        if not isinstance(self.runtime, str) or self.runtime not in RUNTIME_CHOICES:
            raise SettingsError(f"zenoh.runtime: {self.runtime!r} is not one of {RUNTIME_CHOICES}")
        if self.mode == "router" and self.runtime == "compact":
            raise SettingsError("zenoh.runtime: 'compact' is not for a router (one receiving thread: a slow "
                                "receiver stalls every link); use 'zenoh' or 'auto'")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict) -> "ZenohSettings":
        if not isinstance(data, dict):
            raise SettingsError("zenoh: must be an object")
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise SettingsError(f"zenoh.{sorted(unknown)[0]}: unknown setting (known: {sorted(known)})")
        return cls(**data)

    @classmethod
    def from_file(cls, path: str | Path) -> "ZenohSettings":
        try:
            text = Path(path).read_text()
        except (OSError, UnicodeDecodeError) as exc:  # missing, a directory, unreadable, not text
            raise SettingsError(f"zenoh config {path}: cannot read: {exc}") from None
        try:
            data = json.loads(text)
        except (ValueError, RecursionError) as exc:  # JSONDecodeError, an integer of > 4300 digits, deep nesting
            raise SettingsError(f"{path}: not JSON: {exc}") from None
        return cls.from_dict(data.get("zenoh", data) if isinstance(data, dict) else data)

    @classmethod
    def router(cls, listen: str = DEFAULT_HUB) -> "ZenohSettings":
        return cls(mode="router", connect=[], listen=[listen])

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        g = parser.add_argument_group("zenoh")
        g.add_argument("--zenoh-config", metavar="FILE", help="JSON file of Zenoh settings")
        g.add_argument("--mode", choices=MODES, help="Zenoh mode (default client)")
        g.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"endpoint to connect to (repeatable; default {DEFAULT_HUB})")
        g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on")
        g.add_argument("--zenoh-runtime", choices=RUNTIME_CHOICES,
                       help="Zenoh's thread pools in this process (default auto: compact, i.e. rx, net and accept on "
                            "one thread and tx on another, for a client or peer; Zenoh's own for a router)")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "ZenohSettings":
        base = cls.from_file(args.zenoh_config) if getattr(args, "zenoh_config", None) else cls()
        data = asdict(base)
        if getattr(args, "mode", None):
            data["mode"] = args.mode
        if getattr(args, "connect", None):
            data["connect"] = list(args.connect)
        if getattr(args, "listen", None):
            data["listen"] = list(args.listen)
        if getattr(args, "zenoh_runtime", None):
            data["runtime"] = args.zenoh_runtime
        return cls(**data)

    # -- use ----------------------------------------------------------------------------------
    def to_config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip))
        for how in ("gossip", "multicast"):  # peers found by scouting: only one side of each pair dials
            conf.insert_json5(f"scouting/{how}/autoconnect_strategy", AUTOCONNECT_STRATEGY)
        if self.low_latency:
            conf.insert_json5("transport/unicast/lowlatency", "true")
            conf.insert_json5("transport/unicast/qos/enabled", "false")
        if self.mode != "router":
            conf.insert_json5("connect/timeout_ms", json.dumps(self.connect_timeout_ms))
            conf.insert_json5("connect/exit_on_failure", json.dumps(self.connect_timeout_ms >= 0))
        return conf

    def open(self, cancel: threading.Event | None = None) -> zenoh.Session:
        """Open a session; the caller closes it (``with settings.open() as s``). Zenoh's open blocks
        while it waits for the router (forever with ``connect_timeout_ms`` -1): it runs on a helper
        thread, so this thread still handles signals, and ``cancel`` set (a SIGINT/SIGTERM handler's
        event) ends the wait with ``SessionCancelled`` (a session opened later is closed at once)."""
        config = self.to_config()
        choose_runtime(self.effective_runtime)
        box: dict = {}
        lock = threading.Lock()

        def work() -> None:
            try:
                session = zenoh.open(config)
            except BaseException as exc:  # handed to the caller
                box["error"] = exc
                return
            with lock:
                if box.get("abandoned"):
                    session.close()
                else:
                    box["session"] = session

        opener = threading.Thread(target=work, name="zenoh-open", daemon=True)
        opener.start()
        while opener.is_alive():
            opener.join(0.1)
            if cancel is not None and cancel.is_set():
                with lock:
                    if "session" not in box and "error" not in box:
                        box["abandoned"] = True
                        raise SessionCancelled(f"cancelled while connecting to {', '.join(self.connect) or 'peers'}")
        if "error" in box:
            raise box["error"]
        return box["session"]

    @property
    def effective_runtime(self) -> str:
        """``runtime`` with "auto" resolved: "zenoh" for a router, "compact" otherwise."""
        if self.runtime != "auto":
            return self.runtime
        return "zenoh" if self.mode == "router" else "compact"

    def to_dict(self) -> dict:
        return asdict(self)


def choose_runtime(runtime: str) -> str:
    """Set ZENOH_RUNTIME for ``runtime`` before this process's first ``zenoh.open`` (Zenoh reads it then, once);
    returns what the process uses. A ZENOH_RUNTIME the user set (not empty: Zenoh panics on an empty one) wins.
    One this module set in a parent process (marked by RUNTIME_MARK_ENV, inherited with it) does not count as
    the user's, so each process of a stack chooses by its own settings."""
    global _runtime_in_use
    with _runtime_lock:
        if _runtime_in_use is not None:
            if _runtime_in_use not in (runtime, "environment"):
                log.warning("zenoh.runtime %r ignored: this process's Zenoh runtime is already %r",
                            runtime, _runtime_in_use)
            return _runtime_in_use
        current = os.environ.get(RUNTIME_ENV, "")
        if current.strip() and current != os.environ.get(RUNTIME_MARK_ENV):
            log.info("zenoh.runtime: %s=%r from the environment wins over %r", RUNTIME_ENV, current, runtime)
            _runtime_in_use = "environment"
            return _runtime_in_use
        want = RUNTIMES[runtime]
        if want is None:
            os.environ.pop(RUNTIME_ENV, None)
            os.environ.pop(RUNTIME_MARK_ENV, None)
        else:
            os.environ[RUNTIME_ENV] = os.environ[RUNTIME_MARK_ENV] = want
        _runtime_in_use = runtime
        return runtime
