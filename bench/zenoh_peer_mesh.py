"""How often a Zenoh peer mesh forms with every pair linked, per transport and autoconnect strategy.

Each round (its own process, killed after --timeout s) starts a hub, --peers peer processes that find each
other by gossip, and one more peer that pings each of them (services/bench/mesh.py). Outcomes: "full" (every
pair linked), "unlinked" (some pair never linked: the pings of one pair have no direct way), "hung" (a Zenoh
call blocked past the timeout: open, put or undeclare). Strategies: Skylane's "greater-zid" (only the peer
with the greater Zenoh id dials; zenoh_settings.AUTOCONNECT_STRATEGY) and Zenoh's default "always" (both dial).

    python bench/zenoh_peer_mesh.py [--rounds 6] [--peers 5] [--timeout 40] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys

from services.bench.mesh import STRATEGY_ENV

STRATEGIES = {"greater-zid": "", "always": '{ peer: { to_router: "always", to_peer: "always" } }'}
ROUND = r"""
import json, sys
from services.bench.mesh import one_mesh, use_strategy_from_env
use_strategy_from_env()
print(json.dumps(one_mesh(peers=int(sys.argv[1]), low_latency=sys.argv[2] == "1")))
"""


def one_round(peers: int, low_latency: bool, strategy: str, timeout_s: float) -> str:
    env = {**os.environ, STRATEGY_ENV: STRATEGIES[strategy]}
    p = subprocess.Popen([sys.executable, "-c", ROUND, str(peers), "1" if low_latency else "0"], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    try:
        out, _ = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)  # the round and its peer processes (the hub dies with its parent)
        p.wait()
        return "hung"
    if p.returncode != 0:
        return "failed"
    r = json.loads(out.strip().splitlines()[-1])
    return "full" if not r["unlinked"] and not r["silent"] else "unlinked"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--peers", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=40.0)
    ap.add_argument("--json")
    a = ap.parse_args()
    cases = [(low, strat) for low in (False, True) for strat in STRATEGIES]
    outcomes = {case: [] for case in cases}
    for _ in range(a.rounds):  # the cases alternate: the machine's load hits them alike
        for case in cases:
            outcomes[case].append(one_round(a.peers, case[0], case[1], a.timeout))
    print(f"{'transport':<12}  {'strategy':<11}  {'rounds':>6}  {'full':>4}  {'unlinked':>8}  {'hung':>4}  {'failed':>6}")
    for (low, strat), outs in outcomes.items():
        print(f"{'low-latency' if low else 'default':<12}  {strat:<11}  {len(outs):>6}  {outs.count('full'):>4}  "
              f"{outs.count('unlinked'):>8}  {outs.count('hung'):>4}  {outs.count('failed'):>6}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"peers": a.peers, "rounds": a.rounds,
                       "outcomes": {f"{'low-latency' if low else 'default'}/{strat}": outs
                                    for (low, strat), outs in outcomes.items()}}, f, indent=2)


if __name__ == "__main__":
    main()
