"""Eqs. 19-20 controllers: hand computations, SO(3) log/exp, null-space projector, closed loop in MuJoCo."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import robots
from robots import control, so3
from robots.sim import site_state


def _random_rotvecs(n, rng, max_angle=np.pi):
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True) * rng.uniform(0, max_angle, (n, 1))


# --- SO(3) ---------------------------------------------------------------


def test_hat_vee():
    rng = np.random.default_rng(1)
    w, x = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(so3.hat(w) @ x, np.cross(w, x))
    np.testing.assert_allclose(so3.vee(so3.hat(w)), w)


def test_log_exp_round_trip_numpy():
    rng = np.random.default_rng(2)
    w = _random_rotvecs(2000, rng)
    R = so3.exp(w)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(so3.log(R), w, atol=1e-12)
    # exp(log(R)) = R for rotations that are not built by exp
    Q, _ = np.linalg.qr(rng.normal(size=(200, 3, 3)))
    Q = Q * np.sign(np.linalg.det(Q))[:, None, None]
    np.testing.assert_allclose(so3.exp(so3.log(Q)), Q, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 2.0, np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9])
def test_log_is_accurate_near_zero_and_pi(angle):
    rng = np.random.default_rng(3)
    for axis in _random_rotvecs(20, rng, 1.0):
        w = axis / np.linalg.norm(axis) * angle
        np.testing.assert_allclose(so3.log(so3.exp(w)), w, atol=1e-12, rtol=0)


def test_log_at_exactly_pi_gives_a_valid_half_turn():
    rng = np.random.default_rng(4)
    for axis in np.eye(3).tolist() + _random_rotvecs(20, rng, 1.0).tolist():
        w = np.asarray(axis) / np.linalg.norm(axis) * np.pi
        r = so3.log(so3.exp(w))
        assert min(np.linalg.norm(r - w), np.linalg.norm(r + w)) < 1e-12  # +-pi a are the same rotation


def test_log_exp_jax_jit_and_finite_gradients():
    rng = np.random.default_rng(5)
    w = _random_rotvecs(500, rng).astype(np.float32)
    out = jax.jit(lambda w: so3.log(so3.exp(w)))(jnp.asarray(w))
    assert isinstance(out, jax.Array)
    np.testing.assert_allclose(np.asarray(out), w, atol=2e-4)  # float32
    for w0 in (np.zeros(3), np.array([0, 0, 1e-4]), np.array([0.3, -0.2, 2.9])):
        Jac = jax.jacobian(lambda w: so3.log(so3.exp(w)))(jnp.asarray(w0, jnp.float32))
        np.testing.assert_allclose(np.asarray(Jac), np.eye(3), atol=1e-3)


# --- Eq. 19 ---------------------------------------------------------------

UR_GAINS = dict(kp=100.0, kv=10.0, kr=50.0, kw=5.0, sat_p=0.01, sat_v=0.2, f_c=500.0)


def test_sat():
    np.testing.assert_allclose(control.sat(np.array([-3.0, 0.5, 2.0]), 1.0), [-1.0, 0.5, 1.0])
    np.testing.assert_allclose(control.sat(np.array([-3.0, 0.5, 2.0]), np.array([0.1, 0.2, 3.0])), [-0.1, 0.2, 2.0])


def test_ur_wrench_matches_hand_computation():
    R = so3.exp(np.array([0.2, -0.1, 0.4]))
    R_des = so3.exp(np.array([0.0, 0.0, 0.1])) @ R  # so e_R = (0, 0, 0.1)
    p = np.array([0.4, 0.1, 0.3])
    p_des = p + np.array([0.03, -0.001, 0.0])  # x saturates at sat_p = 0.01
    v, omega = np.array([0.5, 0.0, -0.1]), np.array([0.1, 0.0, 0.0])  # v_x saturates at 0.2
    w = control.ur_force_mode_wrench(p_des, R_des, p, R, v, omega, **UR_GAINS)
    f = 100 * np.array([0.01, -0.001, 0.0]) - 10 * np.array([0.2, 0.0, -0.1])
    mu = (50 * np.array([0.0, 0.0, 0.1]) - 5 * np.array([0.1, 0.0, 0.0])) / 500
    np.testing.assert_allclose(w, np.concatenate([f, mu]), atol=1e-12)


def test_ur_wrench_per_axis_and_matrix_gains():
    args = (np.array([0.01, 0.02, -0.03]), np.eye(3), np.zeros(3), np.eye(3), np.array([0.1, 0.2, 0.3]), np.zeros(3))
    g = dict(UR_GAINS, sat_p=1.0, sat_v=1.0)
    kp = np.array([100.0, 200.0, 300.0])
    w_vec = control.ur_force_mode_wrench(*args, **dict(g, kp=kp, kv=np.array([1.0, 2.0, 3.0])))
    np.testing.assert_allclose(w_vec[:3], kp * args[0] - np.array([0.1, 0.4, 0.9]))
    w_mat = control.ur_force_mode_wrench(*args, **dict(g, kp=np.diag(kp), kv=np.diag([1.0, 2.0, 3.0])))
    np.testing.assert_allclose(w_mat, w_vec)


def test_ur_wrench_jax_matches_numpy_and_batches():
    rng = np.random.default_rng(6)
    n = 8
    R, R_des = so3.exp(_random_rotvecs(n, rng)), so3.exp(_random_rotvecs(n, rng))
    p, p_des, v, om = (rng.normal(size=(n, 3)) * 0.05 for _ in range(4))
    w_np = control.ur_force_mode_wrench(p_des, R_des, p, R, v, om, **UR_GAINS)
    assert w_np.shape == (n, 6)
    for i in range(n):
        np.testing.assert_allclose(
            control.ur_force_mode_wrench(p_des[i], R_des[i], p[i], R[i], v[i], om[i], **UR_GAINS), w_np[i]
        )
    f = jax.jit(lambda *a: control.ur_force_mode_wrench(*a, **UR_GAINS))
    w_j = f(*(jnp.asarray(x, jnp.float32) for x in (p_des, R_des, p, R, v, om)))
    np.testing.assert_allclose(np.asarray(w_j), w_np, rtol=1e-4, atol=1e-5)


# --- Eq. 20 ---------------------------------------------------------------


def test_nullspace_projector_properties():
    rng = np.random.default_rng(7)
    J = rng.normal(size=(6, 7))
    N = control.nullspace_projector(J)
    np.testing.assert_allclose(N, N.T, atol=1e-12)
    np.testing.assert_allclose(N @ N, N, atol=1e-12)
    np.testing.assert_allclose(N @ J.T, 0, atol=1e-12)  # task torques J^T F pass through untouched
    tau0 = rng.normal(size=7)
    np.testing.assert_allclose(J @ N @ tau0, 0, atol=1e-12)  # N tau lies in the null space of J
    np.testing.assert_allclose(np.linalg.pinv(J.T) @ N @ tau0, 0, atol=1e-12)  # ... and implies no wrench
    np.testing.assert_allclose(np.trace(N), 1.0)  # rank 7 - 6: one redundant dof


FR_GAINS = dict(
    kp=np.array([600.0, 600, 600, 30, 30, 30]),
    kd=np.array([50.0, 50, 50, 2, 2, 2]),
    kn=10.0,
    dn=1.0,
    sat=np.array([0.02, 0.02, 0.02, 0.2, 0.2, 0.2]),
)


def _franka_args(rng):
    J = rng.normal(size=(6, 7))
    R = so3.exp(rng.normal(size=3) * 0.3)
    R_des = so3.exp(rng.normal(size=3) * 0.3) @ R
    p = rng.normal(size=3) * 0.3
    return (
        J,
        p + rng.normal(size=3) * 0.03,
        R_des,
        p,
        R,
        rng.normal(size=3) * 0.1,
        rng.normal(size=3) * 0.1,
        rng.normal(size=7),
        rng.normal(size=7) * 0.1,
        rng.normal(size=7),
        rng.normal(size=7),
    )


def test_franka_torque_matches_hand_computation():
    J, p_des, R_des, p, R, v, om, q, dq, q0, tau_c = args = _franka_args(np.random.default_rng(8))
    tau = control.franka_impedance_torque(*args, **FR_GAINS)
    e = np.clip(np.concatenate([p_des - p, so3.log(R_des @ R.T)]), -FR_GAINS["sat"], FR_GAINS["sat"])
    nu = np.concatenate([v, om])
    N = np.eye(7) - J.T @ np.linalg.pinv(J.T)
    ref = J.T @ (FR_GAINS["kp"] * e - FR_GAINS["kd"] * nu) + N @ (10.0 * (q0 - q) - 1.0 * dq) + tau_c
    np.testing.assert_allclose(tau, ref, atol=1e-10)


def test_franka_nullspace_term_produces_no_task_wrench():
    J, *rest = _franka_args(np.random.default_rng(9))
    zero_task = dict(FR_GAINS, kp=0.0, kd=0.0)
    tau = control.franka_impedance_torque(J, *rest[:-1], np.zeros(7), **zero_task)
    assert np.linalg.norm(tau) > 1e-3
    np.testing.assert_allclose(np.linalg.pinv(J.T) @ tau, 0, atol=1e-10)


def test_franka_torque_jax_jit_matches_numpy():
    args = _franka_args(np.random.default_rng(10))
    ref = control.franka_impedance_torque(*args, **FR_GAINS)
    f = jax.jit(lambda *a: control.franka_impedance_torque(*a, **FR_GAINS))
    out = f(*(jnp.asarray(a, jnp.float32) for a in args))
    np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-3, atol=1e-3)


# --- closed loop in MuJoCo (controller at the 2 ms physics rate) -------------

STEP = np.array([0.02, 0.0, 0.0])  # the commanded 2 cm pose step ...
ROT_STEP = np.array([0.0, 0.0, 0.05])  # ... with a 0.05 rad twist about the base z axis


def _rollout(arm, law, seconds, ee=None, step=STEP, rot_step=ROT_STEP, q0_offset=None):
    spec = robots.get(arm)
    m = mujoco.MjModel.from_xml_string(spec.mjcf(ee=robots.get_end_effector(ee) if ee else None))
    d = mujoco.MjData(m)
    n = spec.dof
    d.qpos[:n] = spec.home
    mujoco.mj_forward(m, d)
    site = "tcp" if ee else spec.flange_site
    p0, R0, *_ = site_state(m, d, site)
    p_des, R_des = p0 + step, so3.exp(rot_step) @ R0
    q0 = np.array(spec.home) + (0 if q0_offset is None else q0_offset)
    pos, rot, qs = [], [], []
    for _ in range(int(seconds / m.opt.timestep)):
        p, R, v, om, J = site_state(m, d, site)
        d.ctrl[:n] = law(J[:, :n], p_des, R_des, p, R, v, om, d.qpos[:n], d.qvel[:n], q0, d.qfrc_bias[:n])
        mujoco.mj_step(m, d)
        p, R, *_ = site_state(m, d, site)
        pos.append(p - p0)
        rot.append(control.rotation_error(R_des, R))
        qs.append(d.qpos[:n].copy())
    return np.array(pos), np.array(rot), np.array(qs)


def ur_law(J, p_des, R_des, p, R, v, om, q, dq, q0, bias):
    """UR force mode: Eq. 19 wrench through J^T plus the controller's own gravity/Coriolis compensation."""
    w = control.ur_force_mode_wrench(
        p_des, R_des, p, R, v, om, kp=2000.0, kv=300.0, kr=100.0 * 500, kw=10.0 * 500, sat_p=0.05, sat_v=0.5, f_c=500.0
    )
    return control.joint_torques_from_wrench(J, w, bias)


def fr3_law(J, p_des, R_des, p, R, v, om, q, dq, q0, bias, kn=5.0, dn=2.0):
    kp = np.array([1000.0, 1000, 1000, 50, 50, 50])
    kd = 1.5 * 2 * np.sqrt(kp * np.array([4.0, 4, 4, 0.1, 0.1, 0.1]))  # over-damped for ~4 kg, 0.1 kg m^2 at the TCP
    return control.franka_impedance_torque(
        J,
        p_des,
        R_des,
        p,
        R,
        v,
        om,
        q,
        dq,
        q0,
        bias,
        kp=kp,
        kd=kd,
        kn=kn,
        dn=dn,
        sat=np.array([0.05, 0.05, 0.05, 0.3, 0.3, 0.3]),
    )


@pytest.mark.parametrize("arm,law", [("ur5e", ur_law), ("fr3", fr3_law)])
@pytest.mark.parametrize("ee", [None, "pgi_140_80"])
def test_pose_step_converges_without_overshoot(arm, law, ee):
    pos, rot, _ = _rollout(arm, law, 1.5, ee=ee)
    L = np.linalg.norm(STEP)
    err = np.linalg.norm(pos - STEP, axis=1)
    along = pos @ STEP / L
    assert err[-1] < 5e-4, err[-1]  # within 0.5 mm after 1.5 s
    assert np.linalg.norm(rot[-1]) < 2e-3
    assert along.max() - L < 0.05 * L, along.max() - L  # overshoot below 5 % (1 mm)
    settled = np.nonzero(err > 0.05 * L)[0].max() + 1  # last step outside the 5 % band
    assert settled * 0.002 < 1.0
    off_axis = np.linalg.norm(pos - np.outer(along, STEP / L), axis=1)
    assert off_axis.max() < 2e-3  # a near-straight approach


def _self_motion(spec):
    m = mujoco.MjModel.from_xml_string(spec.mjcf())
    d = mujoco.MjData(m)
    d.qpos[:] = spec.home
    mujoco.mj_forward(m, d)
    J = site_state(m, d, spec.flange_site)[4]
    return np.linalg.svd(J)[2][-1]  # unit null vector of J at home


def test_nullspace_posture_term_leaves_the_pose_unchanged():
    """A posture target along the self-motion: the joints reconfigure, the flange pose stays put."""
    n = _self_motion(robots.get("fr3"))
    pos, rot, qs = _rollout("fr3", fr3_law, 3.0, step=np.zeros(3), rot_step=np.zeros(3), q0_offset=0.3 * n)
    assert (qs[-1] - qs[0]) @ n > 0.25  # moved most of the 0.3 rad asked
    assert np.abs(pos).max() < 1e-3 and np.linalg.norm(rot, axis=1).max() < 1e-2


def test_nullspace_projection_is_what_keeps_the_pose():
    """A generic posture target: projected, the flange barely moves; unprojected, it is pushed off."""
    off = np.array([0.3, 0.0, 0.3, 0.0, 0.3, 0.0, 0.0])

    def unprojected(J, *a):
        tau = fr3_law(J, *a)
        q, dq, q0 = a[6], a[7], a[8]
        return tau + (np.eye(7) - control.nullspace_projector(J)) @ (5.0 * (q0 - q) - 2.0 * dq)

    pos, _, qs = _rollout("fr3", fr3_law, 1.5, step=np.zeros(3), rot_step=np.zeros(3), q0_offset=off)
    pos_raw, _, _ = _rollout("fr3", unprojected, 1.5, step=np.zeros(3), rot_step=np.zeros(3), q0_offset=off)
    assert np.abs(qs[-1] - qs[0]).max() > 5e-3
    assert np.linalg.norm(pos, axis=1).max() < 2e-4
    assert np.linalg.norm(pos_raw, axis=1).max() > 5e-3


def test_mjx_site_state_matches_mujoco():
    """The jit-able MJX reading of (p, R, v, omega, J) that an MJX substep feeds the controllers."""
    from mujoco import mjx

    from robots.sim import mjx_site_state

    spec = robots.get("ur5e")
    m = mujoco.MjModel.from_xml_string(spec.mjcf())
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = spec.home, np.linspace(-0.5, 0.5, m.nv)
    mujoco.mj_forward(m, d)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, spec.flange_site)
    mx = mjx.put_model(m)
    out = jax.jit(lambda dx: mjx_site_state(mx, mjx.forward(mx, dx), sid))(mjx.put_data(m, d))
    for a, b in zip(out, site_state(m, d, sid)):
        np.testing.assert_allclose(np.asarray(a), b, atol=1e-5)


def test_guarded_target_refuses_holds_and_clips():
    from robots.interface import SafetyLimits
    from robots.mjx_arm import FAULT_FORCE, FAULT_NONE, FAULT_NONFINITE, guarded_target, step_target

    lim = SafetyLimits()
    p, R = jnp.array([0.3, 0.1, 0.2]), jnp.asarray(so3.exp(np.array([0.1, -0.2, 0.3])))
    calm = (jnp.array([1.0, -2.0, 0.5]), jnp.array([0.1, 0.0, 0.2]))
    u = jnp.array([0.004, -0.003, 0.002, 0.01, 0.0, -0.02, 0.5])
    p1, R1, why = guarded_target(p, R, u, *calm, lim)
    want = step_target(p, R, u, lim)
    assert int(why) == FAULT_NONE
    np.testing.assert_allclose(p1, want[0], atol=1e-7)
    np.testing.assert_allclose(R1, want[1], atol=1e-7)
    for bad in (jnp.nan, jnp.inf, -jnp.inf):  # refused: the arm holds its pose
        p2, R2, why = guarded_target(p, R, u.at[4].set(bad), *calm, lim)
        assert int(why) == FAULT_NONFINITE and np.array_equal(p2, p) and np.array_equal(R2, R)
    for f, t in (
        (jnp.array([0.0, 0.0, 41.0]), calm[1]),
        (calm[0], jnp.array([0.0, 4.5, 0.0])),
        (jnp.array([jnp.nan, 0.0, 0.0]), calm[1]),
    ):  # protective stop (a broken sensor too)
        p2, R2, why = guarded_target(p, R, u, f, t, lim)
        assert int(why) == FAULT_FORCE and np.array_equal(p2, p) and np.array_equal(R2, R)
    edge = jnp.array([0.795, 0.0, 0.004])  # the workspace box clips the target
    p3, _, why = guarded_target(edge, R, jnp.array([0.008, 0.0, -0.006, 0.0, 0.0, 0.0, 0.0]), *calm, lim)
    assert int(why) == FAULT_NONE and np.allclose(p3, [0.8, 0.0, 0.0])
    big = guarded_target(p, R, u.at[0].set(1.0), *calm, lim)[0]  # and the per-step limit
    assert float(jnp.linalg.norm(big - p)) <= lim.max_translation * (1 + 1e-6)
