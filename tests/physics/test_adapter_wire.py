"""The adapter's hand-built telemetry maps are exactly codec.encode of the messages."""

from services.common import codec, messages
from services.physics import adapter, hil, runspec, world as w
from services.physics.core import PhysicsCore


def test_vehicle_and_world_wire_match_codec():
    spec = runspec.default_spec("r", w.generate(), 2, "lockstep", 0)
    core = PhysicsCore(spec.world, spec.starts)
    try:
        for _ in range(30):
            core.set_motor_commands(0, [0.6] * 4)
            core.step()
        run = adapter.Run(spec, core, [adapter.Link(alive=True), adapter.Link()], [], [hil.ActuatorParser()])
        wire = adapter.vehicle_wire(run, 0)
        msg = messages.VehicleState(**wire)
        assert adapter._pack(wire) == codec.encode(msg)
        assert codec.decode(messages.VehicleState, adapter._pack(wire)) == codec.decode(
            messages.VehicleState, codec.encode(msg))
        assert msg.alive and not adapter.vehicle_wire(run, 1)["alive"] and msg.pos_enu_m[2] > 0.35
        ws = {"run_id": "r", "t_sim_s": core.t_sim_s, "step": core.step_count, "wind_enu_mps": tuple(core.wind),
              "vehicles": [wire, adapter.vehicle_wire(run, 1)]}
        ref = messages.WorldState(**{**ws, "vehicles": [messages.VehicleState(**v) for v in ws["vehicles"]]})
        assert adapter._pack(ws) == codec.encode(ref)
    finally:
        core.close()
