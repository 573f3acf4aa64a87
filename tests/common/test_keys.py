"""The keyspace: every key built by keys.py parses back to what built it; strangers are rejected."""

import pytest

from services.common import keys


@pytest.mark.parametrize("channel", sorted(keys.UAV_CHANNELS))
def test_uav_keys_round_trip(channel):
    key = keys.uav_key("run-1", 7, channel)
    assert key.startswith("skylane/@v1/run-1/uav/7/")
    parsed = keys.parse_key(key)
    assert (parsed.kind, parsed.channel, parsed.run, parsed.uav_id) == ("uav", channel, "run-1", 7)


@pytest.mark.parametrize("channel", sorted(keys.RUN_CHANNELS))
def test_run_keys_round_trip(channel):
    parsed = keys.parse_key(keys.run_key("r_2", channel))
    assert (parsed.kind, parsed.channel, parsed.run) == ("run", channel, "r_2")


def test_liveliness_ctl_policy_and_announce_keys_round_trip():
    p = keys.parse_key(keys.liveliness_key("autopilot", "3"))
    assert (p.kind, p.service, p.instance) == ("live", "autopilot", "3")
    p = keys.parse_key(keys.ctl_key("physics", "start"))
    assert (p.kind, p.service, p.channel) == ("ctl", "physics", "start")
    p = keys.parse_key(keys.policy_key("r", "ppo", "obs"))
    assert (p.kind, p.service, p.channel, p.run) == ("policy", "ppo", "obs", "r")
    assert keys.parse_key(keys.run_announce_key()).kind == "announce"


@pytest.mark.parametrize("bad", [
    "other/@v1/r/clock",            # foreign root
    "skylane/@v0/r/clock",          # other version
    "skylane/@v1/r/uav/x/state",    # non-integer id
    "skylane/@v1/r/uav/1/nope",     # unknown uav channel
    "skylane/@v1/r/nope",           # unknown run channel
    "skylane/@v1/r r/clock",        # bad run chunk
    "skylane/@v1/@ctl/a/b/c",       # malformed ctl key
])
def test_parse_rejects_keys_outside_the_keyspace(bad):
    with pytest.raises(keys.KeyError_):
        keys.parse_key(bad)


@pytest.mark.parametrize("run", ["", "a/b", "a*", "x" * 65, "@v1"])
def test_builders_reject_bad_chunks(run):
    with pytest.raises(keys.KeyError_):
        keys.run_key(run, "clock")


@pytest.mark.parametrize("uav_id", [-1, 1.5, True, "1", 10_000])
def test_builders_reject_bad_uav_ids(uav_id):
    with pytest.raises(keys.KeyError_):
        keys.uav_key("r", uav_id, "state")


def test_wildcards_cover_their_keys():
    import zenoh

    assert zenoh.KeyExpr(keys.uav_wildcard("r", "state")).intersects(zenoh.KeyExpr(keys.uav_key("r", 4, "state")))
    assert zenoh.KeyExpr(keys.run_wildcard("r")).intersects(zenoh.KeyExpr(keys.run_key("r", "clock")))
    # '@' chunks are never matched by wildcards: liveliness and control traffic stay out of recordings
    assert not zenoh.KeyExpr("skylane/@v1/**").intersects(zenoh.KeyExpr(keys.liveliness_key("hub", "1")))
    assert not zenoh.KeyExpr(keys.run_wildcard("r")).intersects(zenoh.KeyExpr(keys.run_key("q", "clock")))


def test_a_chunk_is_the_whole_string_not_a_line_of_it():
    """``$`` matched before a trailing newline: "r1\\n" was a valid run id."""
    with pytest.raises(keys.KeyError_):
        keys.check_chunk("r1\n", "run_id")
    with pytest.raises(keys.KeyError_):
        keys.parse_key("skylane/@v1/r1\n/clock")


@pytest.mark.parametrize("uav_id", ["01", "00", "+1", " 1", "1 ", "1_0", "-0", "\u0661", "\uff11", "1e3", "10000"])
def test_only_canonical_vehicle_ids_parse(uav_id):
    """A key names vehicle n only as ``uav_key`` writes it (str(n)): "01", "+1", "1_0" or Arabic-Indic digits
    are other keys, not aliases of vehicle 1 (10)."""
    with pytest.raises(keys.KeyError_, match="uav id"):
        keys.parse_key(f"skylane/@v1/r/uav/{uav_id}/sim/actuator")
    with pytest.raises(keys.KeyError_):
        keys.parse_uav_id(uav_id)


def test_canonical_vehicle_ids_parse():
    assert [keys.parse_uav_id(s) for s in ("0", "7", "9999")] == [0, 7, 9999]
    assert keys.parse_key("skylane/@v1/r/uav/0/state").uav_id == 0


def test_a_vehicles_control_key_round_trips_and_its_wildcard_reaches_every_vehicle_but_no_other_key():
    import zenoh

    key = keys.ctl_vehicle_key("autopilot", 3, "status")
    assert key == "skylane/@v1/@ctl/autopilot/3/status"
    p = keys.parse_key(key)
    assert (p.kind, p.service, p.channel, p.uav_id, p.run) == ("ctl", "autopilot", "status", 3, None)
    assert keys.parse_key(keys.ctl_key("policy", "status")).uav_id is None  # a service's own: no vehicle
    every = zenoh.KeyExpr(keys.ctl_vehicle_wildcard("autopilot", "status"))
    assert str(every) == "skylane/@v1/@ctl/autopilot/*/status"
    assert all(every.intersects(zenoh.KeyExpr(keys.ctl_vehicle_key("autopilot", i, "status"))) for i in (0, 7, 9999))
    for other in (keys.ctl_key("autopilot", "status"), keys.ctl_key("policy", "status"),
                  keys.ctl_vehicle_key("autopilot", 1, "start"), keys.ctl_vehicle_key("physics", 1, "status"),
                  keys.liveliness_key("autopilot", "1")):
        assert not every.intersects(zenoh.KeyExpr(other)), other
    # a run's wildcard (what the recorder takes) does not reach them
    assert not zenoh.KeyExpr("skylane/@v1/**").intersects(zenoh.KeyExpr(key))


@pytest.mark.parametrize("bad", [
    "skylane/@v1/@ctl/autopilot/01/status",   # not as str(id) writes it
    "skylane/@v1/@ctl/autopilot/x/status",    # no vehicle id
    "skylane/@v1/@ctl/autopilot/10000/status",
    "skylane/@v1/@ctl/autopilot/1/st atus",   # bad verb chunk
    "skylane/@v1/@ctl/auto pilot/1/status",   # bad service chunk
    "skylane/@v1/@ctl/autopilot/1/status/x",  # too long
])
def test_malformed_vehicle_control_keys_are_rejected(bad):
    with pytest.raises(keys.KeyError_):
        keys.parse_key(bad)


@pytest.mark.parametrize("args", [("autopilot", -1, "status"), ("autopilot", 10_000, "status"), ("autopilot", True, "status"),
                                  ("a/b", 0, "status"), ("autopilot", 0, "*"), ("", 0, "status")])
def test_the_vehicle_control_key_builder_rejects_what_is_no_chunk_or_vehicle(args):
    with pytest.raises(keys.KeyError_):
        keys.ctl_vehicle_key(*args)
    if not isinstance(args[1], int) or isinstance(args[1], bool) or not 0 <= args[1] <= keys.MAX_UAV_ID:
        return
    with pytest.raises(keys.KeyError_):
        keys.ctl_vehicle_wildcard(args[0], args[2])
