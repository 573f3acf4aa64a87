"""ZenohMavClient's exchanges over real Zenoh sessions: answers meant for another ground station are not ours."""

import contextlib
import threading

from services.common import keys, procs
from services.common.mavclient import ZenohMavClient
from services.common.mavlink import MavEndpoint, mavlink
from services.common.zenoh_settings import ZenohSettings

RUN = "mavclient-test"


@contextlib.contextmanager
def vehicle_and_client(answer):
    """A stand-in vehicle on its own Zenoh session that answers each COMMAND_LONG with ``answer(ap, m)``
    (MAVLink bytes), and a ZenohMavClient (255, 191) on another session; yields (client, answered)."""
    ep = f"tcp/127.0.0.1:{procs.free_port()}"
    vehicle = ZenohSettings(mode="peer", listen=[ep], connect=[]).open()
    gcs = ZenohSettings(mode="peer", connect=[ep], connect_timeout_ms=-1).open()
    try:
        out = vehicle.declare_publisher(keys.uav_key(RUN, 0, "mavlink_out"))
        ap = MavEndpoint(1, 1)
        answered = threading.Event()

        def on_in(sample):
            for m in ap.parse(sample.payload.to_bytes()):
                if m.get_type() == "COMMAND_LONG":
                    out.put(answer(ap, m))
                    answered.set()
        sub = vehicle.declare_subscriber(keys.uav_key(RUN, 0, "mavlink_in"), on_in)
        client = ZenohMavClient(gcs, RUN, 0, system_id=255, component_id=191)
        try:
            yield client, answered
        finally:
            client.close()
            sub.undeclare()
            out.undeclare()
    finally:
        gcs.close()
        vehicle.close()


def test_given_acks_for_another_station_first_then_the_client_takes_only_its_own_with_the_reason():
    def answer(ap, m):  # a vehicle that answers a UDP client (245, 190) first, then the Zenoh one
        return (ap.pack(mavlink.MAVLink_command_ack_message(m.command, 4, 0, 0, 245, 190))
                + ap.pack(mavlink.MAVLink_statustext_message(4, b"not ready"))
                + ap.pack(mavlink.MAVLink_command_ack_message(m.command, 1, 0, 0, 255, 191)))
    with vehicle_and_client(answer) as (client, answered):
        ack, why = client.command(mavlink.MAV_CMD_MISSION_START, 0.0)
        assert answered.is_set()
        assert ack is not None and ack.result == 1 and (ack.target_system, ack.target_component) == (255, 191)
        assert why == "not ready"


def test_a_statustext_longer_than_50_bytes_goes_in_chunks_and_is_put_back_together():
    from services.common.mavlink import MavEndpoint, TextAssembler
    vehicle, gcs = MavEndpoint(1), MavEndpoint(255, 190)
    short = gcs.parse(vehicle.statustext("ok"))
    assert [(m.text, m.id) for m in short] == [("ok", 0)]
    text = "Geofence invalid, doesn't contain current vehicle position: exclusion circle (fence item 4) not applied"
    frames = gcs.parse(vehicle.statustext(text))
    assert len(text) > 100 and [m.chunk_seq for m in frames] == [0, 1, 2] and len({m.id for m in frames}) == 1
    assert frames[0].id != 0 and all(len(m.text) <= 50 for m in frames)
    asm = TextAssembler()
    assert [asm.feed(m) for m in frames] == [None, None, text]
    exact = "x" * 100  # a multiple of 50: an empty chunk ends it
    frames = gcs.parse(vehicle.statustext(exact))
    assert [len(m.text) for m in frames] == [50, 50, 0] and frames[0].id != 0
    assert [asm.feed(m) for m in frames][-1] == exact
    # a lost middle chunk is marked, and a text never finished does not pile up
    lossy = gcs.parse(vehicle.statustext("y" * 120))
    assert asm.feed(lossy[0]) is None and asm.feed(lossy[2]) == "y" * 50 + "[...]" + "y" * 20


def test_wait_message_sees_an_answer_that_came_before_the_wait_and_one_that_is_not_the_last_of_its_type():
    def answer(ap, m):  # its ACK, then an ACK of another command in the same sample
        return (ap.pack(mavlink.MAVLink_command_ack_message(m.command, 0, 0, 0, 255, 191))
                + ap.pack(mavlink.MAVLink_command_ack_message(m.command + 1, 0, 0, 0, 255, 191)))
    with vehicle_and_client(answer) as (client, answered):
        seen = None
        for _ in range(50):  # until the subscriber is matched: the first sends may go nowhere
            mark = client.mark()
            client.command_long(mavlink.MAV_CMD_NAV_LAND)
            if answered.wait(0.2):
                # the answer may already be here: waiting from the mark still finds it, and the ACK
                # of MAV_CMD_NAV_LAND although a later ACK of another command came in the same sample
                seen = client.wait_message("COMMAND_ACK", 5.0, lambda m: m.command == mavlink.MAV_CMD_NAV_LAND,
                                           since=mark)
                break
        assert seen is not None and seen.command == mavlink.MAV_CMD_NAV_LAND
        client.wait_for(lambda c: c.counts.get("COMMAND_ACK", 0) >= 2, 5.0)
        # without the mark, a wait started after the answer does not see it
        assert client.wait_message("COMMAND_ACK", 0.3, lambda m: m.command == mavlink.MAV_CMD_NAV_LAND) is None
