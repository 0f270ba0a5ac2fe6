"""Simulated operator: takes over a policy that would jam, corrects by keyboard, hands back; records."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.operator import MasterArm, SimulatedOperator
from tests import env_cases

NAME = "rubber_stopper_insertion"


@pytest.fixture(scope="module")
def env():
    return env_cases.env(NAME)  # the stopper's test env: its compiled code and episodes are shared


def test_keyboard_operator_rescues_a_jamming_policy_in_keyboard_increments(env):
    """The stopper's rescue episode (tests/test_envs_tasks.py checks it succeeds and hands back)."""
    s, T, rec, op = env_cases.rescue(NAME, 0, 0)
    assert op.interface == "keyboard"
    iv = np.array([r["intervened"] for r in rec])
    first = int(np.argmax(iv))
    assert first > 10  # nothing to correct while carrying
    hand_backs = np.sum(iv[:-1] & ~iv[1:])
    assert hand_backs >= 1  # it hands control back once recovered
    kb = op.keyboard
    for r in (r for r in rec if r["intervened"]):
        assert not np.allclose(r["executed"], r["proposal"][:3])
        Rb = np.asarray(op._bases(s))[0]
        world = r["executed"][:, :3] @ Rb.T  # keyboard increments on fixed task-frame axes
        mag = np.abs(world)
        ok = (
            np.isclose(mag, 0, atol=1e-6)
            | np.isclose(mag, kb.fine_m, atol=1e-6)
            | np.isclose(mag, kb.coarse_m, atol=1e-6)
        )
        assert ok.all(), world


def test_an_operator_is_reset_per_episode(env):
    op = SimulatedOperator(env)
    bad = envs.scripted_expert(NAME, 2.0 * env.tolerance_m, env=env)
    envs.run_episode(env, bad, jax.random.key(0), operator=op, np_rng=np.random.default_rng(0), max_decisions=4)
    assert len(op.records) == 4
    op.reset()
    assert not op.active and op.records == [] and op.intervention_steps == 0


def test_master_arm_tremor_statistics(env):
    op = SimulatedOperator(env, interface="master", master=MasterArm(tremor_m=3e-4, tremor_corr=0.8, scale_error=0.0))
    intent = np.zeros((10, env.action_size))
    intent[:, 0] = 1e-3
    Rb = np.eye(3)[None]
    rng = np.random.default_rng(0)
    cmds = np.stack([op._master(intent, Rb, rng) for _ in range(400)])  # (400, 10, A)
    pos = np.cumsum(cmds[:, :, :3].reshape(-1, 3), 0)  # master hand path
    ideal = np.cumsum(np.tile(intent[:, :3], (400, 1)), 0)
    err = pos - ideal
    assert 2e-4 < err.std() < 4e-4  # tremor amplitude
    assert abs(err.mean()) < 1e-4  # no drift
    with pytest.raises(ValueError):
        SimulatedOperator(env, interface="joystick")


def test_operator_completes_a_weak_policys_episodes(env):
    """A deliberately weak policy (it grasps too high, which crushes the stopper, aims 2x the
    tolerance off the neck, with 30% noise on its arm motion; every fourth episode it stalls from
    the start) succeeds on its own in none of them; with the operator in the loop, at least 18 of
    20 episodes end in success, every command stays within the given limits, and each take-over
    is recorded once with its reason and step."""
    weak = envs.scripted_expert(NAME, 2.0 * env.tolerance_m, env=env, grasp_z=0.050)

    def policy(state, rng):
        c = weak(state, rng)
        noise = 0.3 * jnp.abs(c).mean(0) * jax.random.normal(rng, c.shape)
        return c + noise.at[:, 6].set(0.0)

    def stalling(state, rng):
        hesitates = (state.info["phase"] < 1) & (state.info["steps"] >= 12 * 3)
        return jnp.where(hesitates, 0.0, policy(state, rng))

    lo = np.full(env.action_size, -0.012)
    hi = -lo
    lo[6], hi[6] = 0.0, 1.0
    op = SimulatedOperator(env, limits=(lo, hi))
    done, reasons = 0, set()
    for i in range(20):
        stall = i % 4 == 3
        pol = stalling if stall else policy
        s, T, steps = envs.run_episode(env, pol, jax.random.key(100 + i), operator=op, np_rng=np.random.default_rng(i))
        phases = [float(r["state"].info["phase"]) for r in steps]
        done += float(s.success)
        rec = op.records
        assert [r["step"] for r in rec] == list(range(T))
        for r in rec:
            assert np.all(r["executed"] >= lo - 1e-7) and np.all(r["executed"] <= hi + 1e-7)
            # a take-over is marked at the first decision of each intervened run, with its reason
        iv = np.array([r["intervened"] for r in rec])
        starts = np.flatnonzero(iv & ~np.concatenate([[False], iv[:-1]]))
        assert [r["step"] for r in rec if r["takeover"]] == list(starts)
        assert all(r["reason"] in ("tolerance", "stall") for r in rec if r["intervened"])
        reasons |= {r["reason"] for r in rec if r["takeover"]}
        if stall:  # the stall take-over holds until the grasp it took over for is done
            first = next(r for r in rec if r["takeover"])
            assert first["reason"] == "stall" and first["step"] >= 12
            back = next(r["step"] for r in rec[first["step"] :] if not r["intervened"])
            assert float(phases[back]) >= 1, (first["step"], back)
    assert done >= 18, done
    assert reasons == {"tolerance", "stall"}
    alone, _, _ = envs.run_episode(env, policy, jax.random.key(100))
    assert float(alone.success) == 0.0


class _State(NamedTuple):
    data: object
    info: dict


class _View:
    """A stand-in env for the operator's judgement alone: one 7-D arm whose base frame is the
    world's, and a view read straight from the state (no physics)."""

    name, action_size, tolerance_m, slots, executed_steps = "view", 7, 0.0005, (0,), 3

    @staticmethod
    def action_slices():
        return [slice(0, 7)]

    @staticmethod
    def operator_view(data, info):
        return info

    @staticmethod
    def base_frame(data, slot):
        return None, jnp.eye(3)


def _judge(rule, *, height, lateral, grip, intent_grip=0.0, phase=0.0, step_down=0.002):
    """Whether ``rule``'s operator takes over one proposal: the part ``height`` (m) above its
    target along the insertion axis (down) and ``lateral`` (m) off it, the proposal stepping
    ``step_down`` per step and commanding ``grip``, the intent staying put with ``intent_grip``."""
    intent = np.zeros((10, 7))
    intent[:, 6] = intent_grip
    op = SimulatedOperator(_View(), expert=lambda st, key: jnp.asarray(intent), takeover=rule)
    info = {
        "critical": jnp.asarray(True),
        "error": jnp.asarray([lateral, 0.0, -height]),
        "progress": jnp.asarray(0.0),
        "phase": jnp.asarray(phase),
        "tolerance": jnp.asarray(0.0005),
    }
    proposal = np.zeros((10, 7))
    proposal[:, 2], proposal[:, 6] = -step_down, grip
    return op(_State(None, info), proposal, np.random.default_rng(0))[0], op


def test_an_imminent_operator_leaves_the_policy_alone_until_failure_is_next():
    """takeover="imminent" intervenes only where the next executed steps would fail the trial;
    "deviation" also wherever the path strays from its intent's."""
    far = dict(height=0.020, lateral=0.0012, grip=0.0)  # misaligned, descending, 2 cm above
    near = dict(height=0.005, lateral=0.0012, grip=0.0)  # ... and at contact after three steps
    assert _judge("deviation", **far)[0] and not _judge("imminent", **far)[0]
    assert _judge("deviation", **near)[0] and _judge("imminent", **near)[0]
    aligned = dict(height=0.005, lateral=0.0001, grip=0.0)
    assert not _judge("imminent", **aligned)[0]
    # The gripper: closing on nothing is next to crushing; a late close is no failure yet, but
    # opening while holding drops the part.
    assert _judge("imminent", **aligned | {"grip": 1.0})[0]
    late = aligned | {"grip": 0.0, "intent_grip": 1.0}
    assert _judge("deviation", **late)[0] and not _judge("imminent", **late)[0]
    assert _judge("imminent", **late | {"phase": 1.0})[0]
    with pytest.raises(ValueError, match="takeover"):
        SimulatedOperator(_View(), expert=lambda st, key: jnp.zeros((10, 7)), takeover="eager")


def test_an_imminent_grasp_take_over_holds_until_the_grasp_is_made():
    """Handed back aligned over a grasp it had not made, a policy about to crush the part goes
    back to doing so: the take-over holds until the view's phase advances."""
    took, op = _judge("imminent", height=0.003, lateral=0.0, grip=1.0)
    assert took and op.last_takeover == "tolerance"
    intent = np.zeros((10, 7))

    def call(phase, grip):
        info = {
            "critical": jnp.asarray(True),
            "error": jnp.zeros(3),
            "progress": jnp.asarray(0.0),
            "phase": jnp.asarray(phase),
            "tolerance": jnp.asarray(0.003),
        }
        prop = intent.copy()
        prop[:, 6] = grip
        return op(_State(None, info), prop, np.random.default_rng(0))[0]

    assert all(call(0.0, 0.0) for _ in range(5))  # aligned and a fine proposal: still in control
    assert not call(1.0, 0.0)  # the phase is done (min_hold long past): hands back
