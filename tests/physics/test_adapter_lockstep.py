"""The lockstep claim/step logic of the physics adapter, driven directly (an in-process Zenoh session
with no endpoints: puts go nowhere, which is all these tests need)."""

import threading

import pytest

from services.common.zenoh_settings import ZenohSettings
from services.physics import adapter, hil, runspec, world as w


@pytest.fixture
def phys():
    session = ZenohSettings(mode="peer", connect=[], listen=[]).open()
    a = adapter.PhysicsAdapter(session, adapter.PhysicsSettings(drones=2), w.generate())
    run = a._begin_run(runspec.default_spec("t", w.generate(), 2, "lockstep", 0))
    with a._cv:
        a._run = run
        run.started = True
        for lk in run.links:
            lk.alive = True
    a._prepare_step(run, run.core.time_usec)
    yield a, run
    a.close()
    session.close()


def _answer_all(a, run):
    cmd = hil.ActuatorCommand(run.awaiting_usec, (0.6, 0.6, 0.6, 0.6), True, True)
    with a._cv:
        for lk in run.links:
            lk.answered, lk.step_cmd = True, cmd


def test_one_claim_per_step_and_none_while_paused_or_a_command_waits(phys):
    a, run = phys
    _answer_all(a, run)
    with a._cv:
        a.paused = True
        assert not a._claim(run)
        a.paused = False
        a._commands.append(("stop", None, threading.Event(), {}))
        assert not a._claim(run)
        a._commands.clear()
        assert a._claim(run)
        assert not a._claim(run)  # the same step is never claimed twice
    t0 = run.awaiting_usec
    a._advance(run)
    assert run.core.step_count == 1 and run.awaiting_usec == t0 + 4000
    with a._cv:
        assert not a._claim(run)  # nobody answered the new step yet


def test_stale_frames_are_not_sent_after_a_newer_step(phys):
    a, run = phys
    sent = []

    class Pub:
        def put(self, data):
            sent.append(data)

    t_old = run.awaiting_usec
    _answer_all(a, run)
    with a._cv:
        assert a._claim(run)
    a._advance(run)  # a callback stepped: t_old is no longer pending
    a._put_pending(run, t_old, [(Pub(), b"old")])
    assert sent == []
    a._put_pending(run, run.awaiting_usec, [(Pub(), b"new")])
    assert sent == [b"new"]


def test_a_step_that_fails_in_a_callback_stops_the_main_loop_loudly(phys, monkeypatch):
    a, run = phys
    _answer_all(a, run)

    def boom():
        raise ValueError("pybullet went away")

    monkeypatch.setattr(run.core, "step", boom)
    with a._cv:
        assert a._claim(run)
    a._advance(run)  # as a Zenoh callback thread would: it must not raise there, nor stall silently
    assert isinstance(a._fault, ValueError)
    with pytest.raises(RuntimeError, match="failed in a Zenoh callback"):
        a._lockstep_once(run, threading.Event())
