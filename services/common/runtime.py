"""Process scaffolding shared by every entry point: logging, graceful shutdown, liveliness."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
from typing import Iterator

import zenoh

from services.common import codec, keys

_LOG_FORMAT = "%(asctime)s %(levelname).1s %(name)s: %(message)s"


def setup_logging(level: str | None = None) -> None:
    """Configure logging once per process (level from the argument, else INFO)."""
    logging.basicConfig(level=(level or "INFO").upper(), format=_LOG_FORMAT)


def shutdown_event() -> threading.Event:
    """An event set on SIGINT, SIGTERM or SIGHUP (the terminal or ssh session closed; call from the main
    thread); its ``signum`` is the first signal's number (0 before one), ``count`` the signals so far.
    The handlers raise nothing: code checks the event at safe points."""
    stop = threading.Event()
    stop.signum = 0
    stop.count = 0  # signals so far: a second one asks a launcher to stop its children at once

    def _handler(signum, _frame):
        stop.count += 1
        logging.getLogger("skylane").info("signal %s: %s", signal.Signals(signum).name,
                                          "shutting down" if stop.count == 1 else "again: stopping at once")
        stop.signum = stop.signum or signum
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    if signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:  # under nohup it stays ignored
        signal.signal(signal.SIGHUP, _handler)
    global _SHUTDOWN
    _SHUTDOWN = stop
    return stop


_SHUTDOWN: threading.Event | None = None  # the process's shutdown_event(), once made


@contextlib.contextmanager
def liveliness(session: zenoh.Session, service: str, instance: str | None = None) -> Iterator[str]:
    """Hold a liveliness token for this service instance while the block runs."""
    key = keys.liveliness_key(service, instance or str(os.getpid()))
    token = session.liveliness().declare_token(key)
    try:
        yield key
    finally:
        with contextlib.suppress(Exception):
            token.undeclare()


@contextlib.contextmanager
def session_scope(settings, cancel: threading.Event | None = None) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and always close it (a declared callback subscriber otherwise hangs exit).
    A signal while it waits for the router (``cancel``, default the process's ``shutdown_event``) raises
    ``SessionCancelled``."""
    if cancel is None and _SHUTDOWN is not None and not _SHUTDOWN.is_set():
        cancel = _SHUTDOWN  # (one already set is stale here, e.g. in a process that runs several mains)
    session = settings.open(cancel)
    try:
        yield session
    finally:
        with contextlib.suppress(Exception):
            session.close()


def reply(query: zenoh.Query, msg, key=None) -> bool:
    """Answer ``query`` with the wire message ``msg`` on ``key`` (default: the query's own key expression, which
    must then be a plain key); a failure (the session closing, the querier gone) is logged, never raised."""
    try:
        query.reply(query.key_expr if key is None else key, codec.encode(msg))
        return True
    except Exception as exc:  # noqa: BLE001
        logging.getLogger("skylane.runtime").warning("could not answer the query on %s: %s", query.key_expr, exc)
        return False


def undeclare_all(entities: list) -> None:
    """Undeclare Zenoh entities (subscribers, publishers, queryables, tokens) in reverse order of
    declaration, ignoring failures (the session may already be closing), and empty the list."""
    for ent in reversed(entities):
        try:
            ent.undeclare()
        except Exception:
            pass
    entities.clear()
