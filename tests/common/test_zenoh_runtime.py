"""zenoh.runtime: which Zenoh thread pools a process gets, seen from the threads it really runs.

Zenoh reads ZENOH_RUNTIME once per process, at its first open, so every case runs in a fresh Python
process: it opens two real sessions (one listening on a free loopback port, one connected to it), sees a
put arrive, and prints its threads' names (Zenoh names its workers app-0, rx-0, tx-0, ...).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from services.common.zenoh_settings import RUNTIME_ENV, RUNTIME_MARK_ENV, RUNTIMES, SettingsError, ZenohSettings

PROBE = r"""
import json, os, socket, sys, threading
from services.common.zenoh_settings import ZenohSettings
s = socket.socket(); s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]; s.close()
ep = f"tcp/127.0.0.1:{port}"
mode = sys.argv[2] if len(sys.argv) > 2 else "peer"
a = ZenohSettings(mode=mode, connect=[], listen=[ep], runtime=sys.argv[1]).open()
b = ZenohSettings(mode="peer", connect=[ep], runtime=sys.argv[1]).open()
got = threading.Event()
sub = a.declare_subscriber("probe/x", lambda smp: got.set())
for _ in range(200):
    b.put("probe/x", b"1")
    if got.wait(0.02):
        break
pools = sorted({open(f"/proc/self/task/{t}/comm").read().strip().rsplit("-", 1)[0]
                for t in os.listdir("/proc/self/task")} - {"python", "python3"})
print(json.dumps({"delivered": got.is_set(), "pools": pools, "env": os.environ.get("ZENOH_RUNTIME")}))
sub.undeclare(); b.close(); a.close()
"""


def probe(runtime: str, env: dict[str, str | None], mode: str = "peer") -> dict:
    """The first session opened is ``mode`` (it decides the process's runtime), the second a peer."""
    e = {k: v for k, v in os.environ.items() if k not in (RUNTIME_ENV, RUNTIME_MARK_ENV)}
    e.update({k: v for k, v in env.items() if v is not None})
    out = subprocess.run([sys.executable, "-c", PROBE, runtime, mode], env=e, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="thread names come from /proc")


@pytest.mark.parametrize("runtime", ["compact", "auto"])
def test_compact_runtime_is_two_zenoh_threads(runtime):
    r = probe(runtime, {})
    assert r["delivered"]
    assert r["pools"] == ["app", "tx"], r  # rx, net, acc handed over to app; tx on its own


def test_zenoh_runtime_keeps_zenohs_own_pools():
    r = probe("zenoh", {})
    assert r["delivered"]
    assert {"app", "rx", "tx"} <= set(r["pools"]), r


def test_a_router_on_auto_keeps_zenohs_own_pools():
    """A router forwards with blocking congestion control: one receiving thread would let a slow receiver
    stall every link of the hub."""
    r = probe("auto", {}, mode="router")
    assert r["delivered"]
    assert {"app", "rx", "tx"} <= set(r["pools"]), r


def test_a_zenoh_runtime_set_by_the_user_wins():
    r = probe("compact", {RUNTIME_ENV: "(rx: (worker_threads: 1))"})
    assert r["delivered"]
    assert "rx" in r["pools"] and r["env"] == "(rx: (worker_threads: 1))", r


def test_an_empty_zenoh_runtime_counts_as_unset():
    """Zenoh panics (PanicException at open) on ZENOH_RUNTIME=''."""
    r = probe("compact", {RUNTIME_ENV: ""})
    assert r["delivered"] and r["pools"] == ["app", "tx"], r


def test_a_runtime_inherited_from_a_skylane_parent_is_not_the_users():
    """The launcher's own session sets ZENOH_RUNTIME; its children inherit it with the mark, and a child
    configured with runtime 'zenoh' still gets Zenoh's pools."""
    compact = RUNTIMES["compact"]
    r = probe("zenoh", {RUNTIME_ENV: compact, RUNTIME_MARK_ENV: compact})
    assert r["delivered"] and "rx" in r["pools"], r
    assert r["env"] is None


def test_bad_runtime_fails_naming_the_field():
    with pytest.raises(SettingsError, match=r"zenoh\.runtime"):
        ZenohSettings.from_dict({"runtime": "fast"})
    with pytest.raises(SettingsError, match=r"zenoh\.runtime: 'compact' is not for a router"):
        ZenohSettings(mode="router", connect=[], listen=["tcp/127.0.0.1:7447"], runtime="compact")
    with pytest.raises(SettingsError, match=r"zenoh\.runtime"):
        ZenohSettings.from_dict({"runtime": 1})
