"""Zenoh session settings as one typed object, validated with the field at fault.

The same services run on one machine or across many by changing these settings only
(``mode``, ``connect``, ``listen``), from a JSON/JSON5 file or the command line.
Embedded default: every service is a ``client`` of the hub on ``tcp/127.0.0.1:7447``.
"""

from __future__ import annotations

import argparse
import json
import re
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path

import zenoh

DEFAULT_HUB = "tcp/127.0.0.1:7447"
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/.+$")
_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[^\[\]:/]+):(\d{1,5})$")  # HOST:PORT, IPv6 in brackets
MODES = ("client", "peer", "router")
MAX_CONNECT_TIMEOUT_MS = 86_400_000  # a day (-1 waits forever); Zenoh refuses values beyond an i64 with a raw error


class SettingsError(ValueError):
    """A bad setting; the message names the field."""


class SessionCancelled(RuntimeError):
    """``ZenohSettings.open`` was cancelled (a signal) before the session was open."""


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with a Zenoh endpoint (``tcp/HOST:PORT``, ``unixsock-stream/PATH``; a ``?`` or
    ``#`` suffix of options is allowed), or None."""
    if not _ENDPOINT.match(endpoint):
        return "is not like tcp/HOST:PORT"
    proto, _, address = endpoint.partition("/")
    address = re.split(r"[?#]", address, maxsplit=1)[0]
    if proto == "unixsock-stream":
        return None if address else "has no socket path"
    m = _HOST_PORT.match(address)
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
        every session of a deployment must agree, the hub included. Experimental: faster in
        bench/zenoh_lockstep_ceiling.py and slightly faster for 3 vehicles, but a stack of 30
        peers with it never came up (one autopilot's liveliness token was never seen), so
        nothing uses it by default.
    """

    mode: str = "client"
    connect: list[str] = field(default_factory=lambda: [DEFAULT_HUB])
    listen: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    gossip: bool = False
    connect_timeout_ms: int = 10_000
    low_latency: bool = False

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
        text = Path(path).read_text()
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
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
        return cls(**data)

    # -- use ----------------------------------------------------------------------------------
    def to_config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip))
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

    def to_dict(self) -> dict:
        return asdict(self)
