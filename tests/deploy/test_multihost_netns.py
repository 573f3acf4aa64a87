"""The multi-host example (deploy/multihost) on four hosts: network namespaces joined by a virtual switch, each
host running `skylane up --config` with its config as it is, at the addresses the configs name. Needs root for
the namespaces; skipped (with the reason) where they cannot be made."""

import pytest

from services.bench import netns

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("peers", [False, True], ids=["clients-of-the-router", "gossiping-peers"])
def test_the_multihost_configs_fly_a_lockstep_run_across_four_hosts(tmp_path, peers):
    """Router, control plane, safety and recorder on A; physics and policy on B; autopilots 0-1 on C and 2 on D.
    From A: every service of every host is live, the lockstep run steps (it waits for the three autopilots of
    C and D), vehicle 2 on D arms and climbs 5 m on MAVLink over Zenoh, every service answers its status
    through the control plane, and every host's `skylane up` stops cleanly on SIGINT."""
    why = netns.available()
    if why:
        pytest.skip(why)
    with netns.multihost_stack(tmp_path, peers=peers) as vh:
        r = netns.run_probe(vh, seconds=3.0)
    assert r["all_live"], r
    assert r["rtf"] > 0.5, r  # lockstep across hosts steps (about 2-3x on this 2-core machine)
    assert r["armed"] and r["vehicle2_climb_m"] >= 4.5, r
    assert r["status_not_answered"] == [] and {"physics", "safety", "recorder", "policy", "autopilot/0",
                                               "autopilot/2"} <= set(r["status_answered"]), r
    assert vh.returncodes == {"d": 0, "c": 0, "b": 0, "a": 0}, vh.returncodes
