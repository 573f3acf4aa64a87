"""The recorder's fast msgpack -> JSON transcoder gives codec.decode's verdict on every payload."""

from __future__ import annotations

import copy
import json
import math
import random

import msgpack
import pytest

from services.common import codec
from services.common.messages import (ALL_MESSAGES, Clock, CollisionEvent, EstopCommand, FenceShape, MissionProgress,
                                      RunAnnounce, SafetyEvent, VehicleFence, WorldState)
from services.recorder import channels, synthetic
from services.recorder.transcode import TranscodeError, compile_transcoder

from recorder_testlib import same_message

BAD_VALUES = [None, True, 1, 1.5, math.inf, -math.inf, math.nan, "s", b"b", [], [1.0], [1.0, 2.0, 3.0], {}, {"a": 1}]


def _mutations(obj, rng: random.Random, n: int):
    """Payload variants: each replaces, deletes or adds one value somewhere in the map tree."""
    paths = []

    def walk(node, path):
        if isinstance(node, dict):
            for k, v in node.items():
                paths.append(path + [k])
                walk(v, path + [k])
        elif isinstance(node, list):
            for i, v in enumerate(node):
                paths.append(path + [i])
                walk(v, path + [i])
    walk(obj, [])
    for _ in range(n):
        mutated = copy.deepcopy(obj)
        path = rng.choice(paths)
        parent = mutated
        for p in path[:-1]:
            parent = parent[p]
        op = rng.random()
        if op < 0.15 and isinstance(parent, dict):
            del parent[path[-1]]
        elif op < 0.2 and isinstance(parent, dict):
            parent["extra_field"] = 1
        else:
            parent[path[-1]] = rng.choice(BAD_VALUES)
        yield mutated


SAMPLES = {
    "WorldState": lambda: synthetic.world_state("r", 3),
    "Clock": lambda: synthetic.clock("r", 7),
    "SafetyEvent": lambda: synthetic.safety_event_nan("r"),
    # classes with value rules of their own (Message.check), nested ones too
    "VehicleFence": lambda: VehicleFence("r", 2, [
        FenceShape("inclusion", 0, [(47.39, 8.54), (47.40, 8.54), (47.40, 8.55), (47.39, 8.55)]),
        FenceShape("exclusion", 4, [(47.395, 8.545)], 12.5)], [7]),
    "RunAnnounce": lambda: RunAnnounce("r", "running", '{"drones": 3}', 1.7e9),
    "CollisionEvent": lambda: CollisionEvent("r", 1.5, 0, "building_3", (1.0, 2.0, 3.0)),
    "MissionProgress": lambda: MissionProgress("r", 1.5, 2, "enroute", 1, 3, False, "to waypoint 1"),
    "EstopCommand": lambda: EstopCommand("r", "req-1", 1.7e9, [0, 2], "land", True, "collision"),
}


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_same_verdict_and_same_content_as_codec_decode(name):
    cls = ALL_MESSAGES[name]
    transcode = compile_transcoder(cls)
    wire = msgpack.unpackb(codec.encode(SAMPLES[name]()))
    rng = random.Random(1234)
    accepted = rejected = 0
    for variant in _mutations(wire, rng, 600):
        payload = msgpack.packb(variant, use_bin_type=True)
        try:
            want = codec.decode(cls, payload)
        except codec.DecodeError:
            want = None
        try:
            data, _ = transcode(payload)
        except TranscodeError as exc:
            assert want is None, f"fast path rejected a valid payload: {exc}"
            rejected += 1
            continue
        assert want is not None, f"fast path accepted what codec rejects: {variant}"
        got = codec.decode(cls, msgpack.packb(channels.from_json_obj(json.loads(data))))
        assert same_message(got, want)
        accepted += 1
    assert accepted > 30 and rejected > 300  # both branches really exercised


def test_garbage_and_reasons():
    transcode = compile_transcoder(WorldState)
    for payload in (b"", b"\xc1", b"\x93\x01\x02\x03", msgpack.packb({1: 2}), msgpack.packb([1, 2])):
        with pytest.raises(TranscodeError):
            transcode(payload)
    bad = msgpack.unpackb(codec.encode(synthetic.world_state("r", 1)))
    bad["vehicles"][1]["pos_enu_m"][2] = "x"
    with pytest.raises(TranscodeError, match=r"WorldState\.vehicles\[1\]\.pos_enu_m\[2\]: expected a number"):
        transcode(msgpack.packb(bad))


def test_defaults_and_sim_time():
    data, t = compile_transcoder(Clock)(codec.encode(synthetic.clock("r", 250)))
    assert t == 1.0 and json.loads(data)["step"] == 250
    minimal = {"run_id": "r", "t_sim_s": 2.0, "kind": "stale", "uav_ids": [], "severity": "info", "detail": ""}
    data, _ = compile_transcoder(SafetyEvent)(msgpack.packb(minimal))
    obj = json.loads(data)
    assert obj["distance_m"] is None and obj["action"] == "none"  # dataclass defaults filled in


def test_a_world_state_with_a_nan_time_or_a_vehicle_listed_twice_is_rejected_as_codec_does():
    transcode = compile_transcoder(WorldState)
    for mutate, reason in ((lambda w: w.update(t_sim_s=math.nan), "t_sim_s"),
                           (lambda w: w["vehicles"][2].update(uav_id=0), "listed twice")):
        wire = msgpack.unpackb(codec.encode(synthetic.world_state("r", 3)))
        mutate(wire)
        payload = msgpack.packb(wire)
        with pytest.raises(codec.DecodeError, match=reason):
            codec.decode(WorldState, payload)
        with pytest.raises(TranscodeError, match=reason):
            transcode(payload)
