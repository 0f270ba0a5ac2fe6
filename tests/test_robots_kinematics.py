"""MuJoCo and pinocchio models from one spec agree, and match the manufacturers' DH formulas."""

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

import robots

ARMS = ("ur5e", "fr3")
PI = math.pi


def _models(name, prefix=""):
    spec = robots.get(name, prefix=prefix)
    m = mujoco.MjModel.from_xml_string(spec.mjcf())
    pm = pin.buildModelFromXML(spec.urdf())
    return spec, m, mujoco.MjData(m), pm, pm.createData()


def _random_q(spec, rng, n):
    lo, hi = np.maximum(spec.lower, -PI), np.minimum(spec.upper, PI)
    return rng.uniform(lo, hi, size=(n, spec.dof))


def _mj_flange(m, d, spec, q):
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)  # mj_jacSite needs the com-based quantities
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, spec.flange_site)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, sid)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = d.site_xmat[sid].reshape(3, 3), d.site_xpos[sid]
    return T, np.vstack([jp, jr])


def _pin_flange(pm, pd, spec, q):
    fid = pm.getFrameId(spec.flange_site)
    pin.forwardKinematics(pm, pd, q)
    pin.updateFramePlacements(pm, pd)
    # LOCAL_WORLD_ALIGNED: velocity of the frame origin, expressed in world axes, as mj_jacSite gives.
    J = pin.computeFrameJacobian(pm, pd, q, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return pd.oMf[fid].homogeneous, J


@pytest.mark.parametrize("name", ARMS)
def test_names_and_structure(name):
    spec, m, _, pm, _ = _models(name)
    mj_joints = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(m.njnt))
    assert mj_joints == spec.joint_names
    assert tuple(pm.names)[1:] == spec.joint_names
    assert m.nu == spec.dof and pm.nq == spec.dof
    assert pm.existFrame(spec.flange_site)
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, spec.flange_site) >= 0
    np.testing.assert_allclose(pm.lowerPositionLimit, spec.lower)
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], spec.effort)


@pytest.mark.parametrize("name", ARMS)
def test_prefix_namespaces_everything(name):
    spec, m, d, pm, pd = _models(name, prefix="left_")
    assert all(n.startswith("left_") for n in spec.joint_names) and spec.flange_site.startswith("left_")
    T_mj, _ = _mj_flange(m, d, spec, np.array(spec.home))
    T_pin, _ = _pin_flange(pm, pd, spec, np.array(spec.home))
    np.testing.assert_allclose(T_mj, T_pin, atol=1e-9)


@pytest.mark.parametrize("name", ARMS)
def test_mujoco_and_pinocchio_fk_and_jacobian_agree(name):
    spec, m, d, pm, pd = _models(name)
    for q in _random_q(spec, np.random.default_rng(0), 50):
        T_mj, J_mj = _mj_flange(m, d, spec, q)
        T_pin, J_pin = _pin_flange(pm, pd, spec, q)
        np.testing.assert_allclose(T_mj, T_pin, atol=1e-6)
        assert J_mj.shape == J_pin.shape == (6, spec.dof)
        np.testing.assert_allclose(J_mj, J_pin, atol=1e-6)


@pytest.mark.parametrize("name", ARMS)
def test_mujoco_and_pinocchio_dynamics_agree(name):
    """Same inertias in both files: mass matrix (less MJCF-only armature) and bias forces match."""
    spec, m, d, pm, pd = _models(name)
    rng = np.random.default_rng(1)
    for q, dq in zip(_random_q(spec, rng, 10), rng.normal(size=(10, spec.dof))):
        d.qpos[:], d.qvel[:] = q, dq
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        M_pin = pin.crba(pm, pd, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        np.testing.assert_allclose(M - np.diag(spec.armature), M_pin, atol=1e-6)
        np.testing.assert_allclose(d.qfrc_bias, pin.rnea(pm, pd, q, dq, np.zeros(spec.dof)), atol=1e-6)


# --- manufacturers' formulas, restated from the published tables (not from robots/) ---


def _rz(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _rx(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _tr(x=0.0, z=0.0):
    T = np.eye(4)
    T[0, 3], T[2, 3] = x, z
    return T


def ur5e_dh(q):
    """Universal Robots' standard DH: T = prod Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)."""
    d = [0.1625, 0, 0, 0.1333, 0.0997, 0.0996]
    a = [0, -0.425, -0.3922, 0, 0, 0]
    alpha = [PI / 2, 0, 0, PI / 2, -PI / 2, 0]
    T = np.eye(4)
    for i in range(6):
        T = T @ _rz(q[i]) @ _tr(z=d[i]) @ _tr(x=a[i]) @ _rx(alpha[i])
    return T


def fr3_dh(q):
    """Franka's Craig convention: T = prod Rx(alpha_i) Tx(a_i) Rz(q_i) Tz(d_i), then flange Tz(0.107)."""
    a = [0, 0, 0, 0.0825, -0.0825, 0, 0.088]
    d = [0.333, 0, 0.316, 0, 0.384, 0, 0]
    alpha = [0, -PI / 2, PI / 2, PI / 2, -PI / 2, PI / 2, PI / 2]
    T = np.eye(4)
    for i in range(7):
        T = T @ _rx(alpha[i]) @ _tr(x=a[i]) @ _rz(q[i]) @ _tr(z=d[i])
    return T @ _tr(z=0.107)


DH = {"ur5e": ur5e_dh, "fr3": fr3_dh}


@pytest.mark.parametrize("name", ARMS)
def test_flange_matches_manufacturer_dh(name):
    spec, m, d, _, _ = _models(name)
    for q in _random_q(spec, np.random.default_rng(2), 50):
        T_mj, _ = _mj_flange(m, d, spec, q)
        T_dh = DH[name](q)
        np.testing.assert_allclose(T_mj[:3, 3], T_dh[:3, 3], atol=1e-6)
        np.testing.assert_allclose(T_mj[:3, :3], T_dh[:3, :3], atol=1e-6)  # the flange frame is DH frame n
        np.testing.assert_allclose(spec.flange_pose(q), T_dh, atol=1e-9)


def test_known_zero_poses():
    """Textbook values: UR5e (a2+a3, -(d4+d6), d1-d5); FR3 (a4+a5+a7, 0, d1+d3+d5-d_F)."""
    np.testing.assert_allclose(ur5e_dh(np.zeros(6))[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-12)
    np.testing.assert_allclose(fr3_dh(np.zeros(7))[:3, 3], [0.088, 0.0, 0.926], atol=1e-12)


@pytest.mark.parametrize("name", ARMS)
def test_home_is_well_conditioned_and_in_limits(name):
    spec, m, d, _, _ = _models(name)
    q = np.array(spec.home)
    assert np.all(q > spec.lower) and np.all(q < spec.upper)
    _, J = _mj_flange(m, d, spec, q)
    assert np.linalg.cond(J) < 20


def test_unknown_arm_is_a_clear_error():
    with pytest.raises(KeyError, match="unknown arm"):
        robots.get("ur10")
