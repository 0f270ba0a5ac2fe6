"""Eq. 21 state/action vectors, Eq. 22 delta decoding, and the safety checks on every command."""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import robots
from robots import control, scene, so3
from robots.interface import (
    ForceStop,
    Representation,
    SafeCommander,
    SafetyLimits,
    TcpState,
    UnsafeCommand,
    apply_delta,
    decode_targets,
    pose_delta,
    state_vector,
)
from robots.sim import ArmReader


def _pose(rng):
    return rng.normal(size=3) * 0.3, so3.exp(rng.normal(size=3))


def test_dimensions():
    assert (Representation().state_dim, Representation().action_dim) == (19, 7)
    hand = robots.get_end_effector("linker_l20")
    rep = Representation(n_gripper=len(hand.cmd_names))
    assert (rep.state_dim, rep.action_dim) == (24, 12)
    assert Representation().horizon_exec == 3 and Representation().mode == "step"
    with pytest.raises(ValueError, match="frame"):
        Representation(frame="world")


@pytest.mark.parametrize("frame", ["base", "tool"])
def test_pose_delta_inverts_apply_delta(frame):
    rng = np.random.default_rng(0)
    for _ in range(20):
        (p0, R0), z = _pose(rng), np.concatenate([rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.3])
        p, R = apply_delta(p0, R0, z, frame)
        np.testing.assert_allclose(pose_delta(p0, R0, p, R, frame), z, atol=1e-12)
        pj, Rj = apply_delta(jnp.asarray(p0), jnp.asarray(R0), jnp.asarray(z), frame)  # same code on jnp
        np.testing.assert_allclose(np.asarray(pj), p, atol=1e-5)
    # tool-frame deltas move along the tool's own axes
    R0 = so3.exp(np.array([0.0, 0.0, np.pi / 2]))
    p, _ = apply_delta(np.zeros(3), R0, np.array([0.01, 0, 0, 0, 0, 0]), "tool")
    np.testing.assert_allclose(p, [0.0, 0.01, 0.0], atol=1e-12)


def test_state_vector_layout():
    rng = np.random.default_rng(1)
    p0, R0 = _pose(rng)
    p, R = p0 + np.array([0.01, -0.02, 0.03]), so3.exp(np.array([0.0, 0.1, 0.0])) @ R0
    v, om, f, mu = (rng.normal(size=3) for _ in range(4))
    tcp = TcpState(p, R, v, om)
    q = state_vector(p0, R0, tcp, f, mu, 0.25)
    assert q.shape == (19,)
    np.testing.assert_allclose(q, np.concatenate([[0.01, -0.02, 0.03, 0, 0.1, 0], v, om, f, mu, [0.25]]), atol=1e-12)
    qt = state_vector(p0, R0, tcp, f, mu, 0.25, frame="tool")
    np.testing.assert_allclose(qt[6:9], R.T @ v, atol=1e-12)
    np.testing.assert_allclose(qt[12:15], R.T @ f, atol=1e-12)
    hand = state_vector(p0, R0, tcp, f, mu, np.linspace(0, 1, 6))
    assert hand.shape == (24,)
    bimanual = np.concatenate([q, q])  # dual-arm platforms concatenate the arms
    assert bimanual.shape == (38,)


@pytest.mark.parametrize("frame", ["base", "tool"])
def test_step_and_chunk_deltas_decode_to_the_same_targets(frame):
    """Eq. 22: cumulative step-wise deltas and horizon-relative chunk-wise deltas reach the same poses."""
    rng = np.random.default_rng(2)
    p_ref, R_ref = _pose(rng)
    steps = np.concatenate([rng.normal(size=(3, 3)) * 0.004, rng.normal(size=(3, 3)) * 0.02], 1)
    ps, Rs = decode_targets(p_ref, R_ref, steps, frame, "step")
    chunk = np.stack([pose_delta(p_ref, R_ref, ps[k], Rs[k], frame) for k in range(3)])
    pc, Rc = decode_targets(p_ref, R_ref, chunk, frame, "chunk")
    np.testing.assert_allclose(pc, ps, atol=1e-12)
    np.testing.assert_allclose(Rc, Rs, atol=1e-12)
    if frame == "base":  # base-frame translations simply add up
        np.testing.assert_allclose(ps[-1] - p_ref, steps[:, :3].sum(0), atol=1e-12)


# --- safety -----------------------------------------------------------------

LIMITS = SafetyLimits(
    max_translation=0.01,
    max_rotation=0.05,
    workspace_lo=(-0.5, -0.5, 0.05),
    workspace_hi=(0.5, 0.5, 0.6),
    max_force=20.0,
    max_torque=2.0,
)
P_REF, R_REF = np.array([0.0, 0.3, 0.3]), so3.exp(np.array([np.pi, 0.0, 0.0]))


def _u(dp=(0, 0, 0), dr=(0, 0, 0), g=0.0):
    return np.array([*dp, *dr, g], float)


@pytest.mark.parametrize(
    "bad,match",
    [
        (_u(dp=(np.nan, 0, 0)), "non-finite"),
        (_u(dr=(0, np.inf, 0)), "non-finite"),
        (np.zeros(6), "shape"),
        (_u(dp=(0.008, 0.008, 0)), "translates"),
        (_u(dr=(0.0, 0.04, 0.04)), "rotates"),
        (_u(g=1.5), "gripper"),
        (_u(g=-0.1), "gripper"),
    ],
)
def test_bad_commands_are_rejected_with_a_clear_error(bad, match):
    cmd = SafeCommander(Representation(), LIMITS)
    with pytest.raises(UnsafeCommand, match=match):
        cmd.targets([_u(), bad, _u()], P_REF, R_REF)  # the whole chunk is refused, including action[0]
    assert issubclass(UnsafeCommand, ValueError)


def test_workspace_box():
    cmd = SafeCommander(Representation(), LIMITS)
    near_top = np.array([0.0, 0.3, 0.595])
    with pytest.raises(UnsafeCommand, match="workspace"):
        cmd.targets([_u(dp=(0, 0, 0.008))], near_top, R_REF)
    ps, Rs, g = cmd.targets([_u(dp=(0, 0, 0.004), g=1.0)], near_top, R_REF)
    np.testing.assert_allclose(ps[0], near_top + [0, 0, 0.004])
    assert g.shape == (1, 1) and g[0, 0] == 1.0


def test_chunk_mode_limits_the_per_step_motion():
    cmd = SafeCommander(Representation(mode="chunk"), LIMITS)
    ok = [_u(dp=(0.008, 0, 0)), _u(dp=(0.016, 0, 0)), _u(dp=(0.024, 0, 0))]  # 8 mm per step
    ps, _, _ = cmd.targets(ok, P_REF, R_REF)
    np.testing.assert_allclose(ps[-1], P_REF + [0.024, 0, 0], atol=1e-12)
    with pytest.raises(UnsafeCommand, match=r"action\[2\] translates"):
        cmd.targets([_u(dp=(0.008, 0, 0)), _u(dp=(0.016, 0, 0)), _u(dp=(0.03, 0, 0))], P_REF, R_REF)


def test_force_limit_and_clip():
    cmd = SafeCommander(Representation(), LIMITS)
    assert not cmd.force_exceeded([5.0, 0, 0], [0.1, 0, 0])
    assert "force" in cmd.force_exceeded([0, 0, 25.0], [0, 0, 0])
    assert "torque" in cmd.force_exceeded([0, 0, 0], [0, 3.0, 0])
    assert "non-finite" in cmd.force_exceeded([np.nan, 0, 0], [0, 0, 0])
    assert not cmd.monitor([5.0, 0, 0], [0, 0, 0])
    assert cmd.monitor([0, 0, 25.0], [0, 0, 0]) and cmd.monitor([0, 0, 0], [0, 0, 0])  # latched
    with pytest.raises(ForceStop, match="25"):
        cmd.targets([_u()], P_REF, R_REF)
    cmd.reset()
    u = cmd.clip_action(_u(dp=(0.03, 0.04, 0), dr=(0.1, 0, 0), g=2.0))
    np.testing.assert_allclose(np.linalg.norm(u[:3]), 0.01)
    np.testing.assert_allclose(u[3:], [0.05, 0, 0, 1.0])
    cmd.targets([u], P_REF, R_REF)


# --- closed loop: actions at 15 Hz, force mode at the 2 ms physics rate --------


def _setup():
    s = scene.platform("ur5e_pgi")
    m = mujoco.MjModel.from_xml_string(s.xml)
    d = mujoco.MjData(m)
    r = ArmReader(m, s.arms[0])
    r.set_home(d)
    mujoco.mj_forward(m, d)
    return m, d, r


def _track(m, d, r, cmd, p_t, R_t, g, n_sub, stop):
    """Force mode at every physics step towards (p_t, R_t); with ``stop`` a force alarm holds the pose."""
    hold = None
    for _ in range(n_sub):
        p, R, v, om, J = r.tcp_state(d)
        if stop and cmd.monitor(*r.wrench(d)):
            hold = hold or (p, R)  # force limit: stop where we are
            p_t, R_t = hold
        w = control.ur_force_mode_wrench(
            p_t, R_t, p, R, v, om, kp=2000.0, kv=300.0, kr=5e4, kw=5e3, sat_p=0.05, sat_v=0.5, f_c=500.0
        )
        r.set_torque(d, control.joint_torques_from_wrench(J, w, r.bias(d)))
        r.set_ee(d, g)
        mujoco.mj_step(m, d)
    return hold is not None


def _execute(m, d, r, cmd, actions):
    """One decision step: check and decode H_e actions from the measured TCP pose, track each for 1/15 s."""
    p_ref, R_ref, *_ = r.tcp_state(d)
    ps, Rs, gs = cmd.targets(actions, p_ref, R_ref)  # raises before anything is written
    n_sub = round(1 / (cmd.rep.control_hz * m.opt.timestep))
    stopped = False
    for p_t, R_t, g in zip(ps, Rs, gs):
        stopped = _track(m, d, r, cmd, p_t, R_t, g, n_sub, stop=True) or stopped
        if stopped:
            break
    return stopped, (ps[-1], Rs[-1], gs[-1])


def test_actions_move_the_tcp_and_fill_the_state():
    m, d, r = _setup()
    cmd = SafeCommander(Representation(), SafetyLimits(workspace_lo=(-1, -1, 0.0), workspace_hi=(1, 1, 1)))
    p0, R0, *_ = r.tcp_state(d)
    u = _u(dp=(0.006, 0, -0.004), dr=(0, 0, 0.02), g=0.5)
    for _ in range(2):  # two decision steps of H_e = 3 actions
        _, (p_last, R_last, g) = _execute(m, d, r, cmd, [u] * 3)
    tcp = r.tcp_state(d)
    p, R = tcp.p, tcp.R
    q = state_vector(p0, R0, tcp, *r.wrench(d), r.gripper(d))
    assert q.shape == (19,)
    # Deltas are taken from the measured pose, which lags its target: between 3 and 6 actions' worth.
    assert 3 * 0.006 < q[0] < 6 * 0.006 and 3 * 0.02 < q[5] < 6 * 0.02
    assert np.linalg.norm(q[12:15]) < 20  # free motion: a small wrench
    _track(m, d, r, cmd, p_last, R_last, g, 300, stop=False)
    p, R, *_ = r.tcp_state(d)
    assert np.linalg.norm(p - p_last) < 5e-4 and np.linalg.norm(control.rotation_error(R_last, R)) < 2e-3
    np.testing.assert_allclose(r.gripper(d), 0.5, atol=0.01)


def test_rejected_command_is_never_executed():
    m, d, r = _setup()
    cmd = SafeCommander(Representation(), LIMITS)
    ctrl, qpos = d.ctrl.copy(), d.qpos.copy()
    with pytest.raises(UnsafeCommand):
        _execute(m, d, r, cmd, [_u(dp=(0.005, 0, 0)), _u(dp=(np.nan, 0, 0)), _u()])
    np.testing.assert_array_equal(d.ctrl, ctrl)
    np.testing.assert_array_equal(d.qpos, qpos)


def test_force_limit_stops_motion_into_the_table():
    m, d, r = _setup()
    limits = SafetyLimits(workspace_lo=(-1, -1, -0.2), workspace_hi=(1, 1, 1), max_force=30.0, max_torque=10.0)
    cmd = SafeCommander(Representation(), limits)
    down = _u(dp=(0, 0, -0.01), g=1.0)
    stopped, steps = False, 0
    while not stopped and steps < 20:  # up to 60 cm commanded; the table is ~32 cm below
        stopped, _ = _execute(m, d, r, cmd, [down] * 3)
        steps += 1
    assert stopped, "the commanded push never tripped the force limit"
    p_stop, R_stop, *_ = r.tcp_state(d)
    for _ in range(3):  # keep commanding down: refused, the arm holds
        with pytest.raises(ForceStop):
            _execute(m, d, r, cmd, [down] * 3)
        _track(m, d, r, cmd, p_stop, R_stop, 1.0, 33, stop=True)
    assert np.linalg.norm(r.tcp_state(d)[0] - p_stop) < 2e-3
    cmd.reset()  # after a reset, moving away is accepted
    _execute(m, d, r, cmd, [_u(dp=(0, 0, 0.01), g=1.0)] * 3)
    assert r.tcp_state(d)[0][2] > p_stop[2] + 0.01
