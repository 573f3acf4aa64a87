"""Peers that find each other by gossip through the hub link every pair (zenoh_settings.AUTOCONNECT_STRATEGY:
only the peer with the greater Zenoh id dials a scouted peer). Real processes on free loopback ports
(services/bench/mesh.py). Zenoh's low-latency transport is not tested here: there, even with the strategy, a
put, an undeclare or a session open sometimes blocked for good (bench/zenoh_peer_mesh.py measures it)."""

from __future__ import annotations

import json

from services.bench.mesh import one_mesh
from services.common.zenoh_settings import AUTOCONNECT_STRATEGY, ZenohSettings


def test_gossiping_peers_link_every_pair():
    for _ in range(3):  # fresh meshes: the dials race differently each time
        r = one_mesh(peers=5)
        assert r == {"unlinked": [], "silent": []}, r


def test_every_session_dials_a_scouted_peer_only_when_its_zenoh_id_is_greater():
    conf = ZenohSettings(mode="peer", gossip=True).to_config()
    want = {"peer": {"to_router": "always", "to_peer": "greater-zid"}}
    assert '"greater-zid"' in AUTOCONNECT_STRATEGY
    for how in ("gossip", "multicast"):
        assert json.loads(conf.get_json(f"scouting/{how}/autoconnect_strategy")) == want
