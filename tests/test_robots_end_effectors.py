"""PGI-140-80 gripper and simplified LinkerHand L20: load, actuate, mount on both arms, fit MJX."""

import mujoco
import numpy as np
import pytest
from mujoco import mjx

import robots
from robots._xml import WORLD_CONTACT

EES = ("pgi_140_80", "linker_l20")


def _id(m, kind, name):
    i = mujoco.mj_name2id(m, kind, name)
    assert i >= 0, name
    return i


def _settle(m, d, seconds):
    for _ in range(int(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)


def test_pgi_stroke_and_command_convention():
    g = robots.get_end_effector("pgi_140_80")
    m = mujoco.MjModel.from_xml_string(g.mjcf())
    d = mujoco.MjData(m)
    assert (m.nq, m.nu, m.ntendon) == (2, 1, 1)
    np.testing.assert_allclose(m.actuator_ctrlrange[0], [0.0, 0.08])
    for closure in (0.0, 0.5, 1.0):
        d.ctrl[0] = g.width_ctrl(closure)
        _settle(m, d, 1.0)
        np.testing.assert_allclose(d.ten_length[0], 0.08 * (1 - closure), atol=2e-4)
        np.testing.assert_allclose(d.qpos[0], d.qpos[1], atol=1e-5)  # jaws stay symmetric
        np.testing.assert_allclose(g.closure(d.ten_length[0]), closure, atol=3e-3)


def test_pgi_closing_time_is_finite_and_not_instant():
    g = robots.get_end_effector("pgi_140_80", force=140.0)
    m = mujoco.MjModel.from_xml_string(g.mjcf())
    d = mujoco.MjData(m)
    d.qpos[:] = 0.04
    d.ctrl[0] = 0.0
    mujoco.mj_forward(m, d)
    steps = 0
    while d.ten_length[0] > 0.005 and steps < 2000:
        mujoco.mj_step(m, d)
        steps += 1
    assert 0.1 < steps * m.opt.timestep < 1.5


@pytest.mark.parametrize("force", [40.0, 140.0])
def test_pgi_grip_force_is_the_configured_per_jaw_force(force):
    g = robots.get_end_effector("pgi_140_80", force=force)
    z = 0.5 - g.tcp.xyz[2]  # the standalone mount hangs the gripper jaws-down from z = 0.5
    part = f'    <geom name="part" type="box" size="0.01 0.02 0.01" pos="0 0 {z}" {WORLD_CONTACT}/>\n'
    m = mujoco.MjModel.from_xml_string(g.mjcf(extra_world=part))
    d = mujoco.MjData(m)
    d.ctrl[0] = 0.0
    _settle(m, d, 1.0)
    np.testing.assert_allclose(d.ten_length[0], 0.04, atol=2e-3)  # stopped by the 40 mm part
    pad, part_id = _id(m, mujoco.mjtObj.mjOBJ_GEOM, "pgi_left_pad"), _id(m, mujoco.mjtObj.mjOBJ_GEOM, "part")
    normal = 0.0
    for i in range(d.ncon):
        c = d.contact[i]
        if {c.geom1, c.geom2} == {pad, part_id}:
            f = np.zeros(6)
            mujoco.mj_contactForce(m, d, i, f)
            normal += f[0]
    np.testing.assert_allclose(normal, force, rtol=0.05)


def test_pgi_force_outside_published_range_is_rejected():
    with pytest.raises(ValueError, match="40"):
        robots.get_end_effector("pgi_140_80", force=200.0)


def test_l20_servos_couplings_and_pinch():
    h = robots.get_end_effector("linker_l20")
    m = mujoco.MjModel.from_xml_string(h.mjcf())
    d = mujoco.MjData(m)
    assert m.nu == len(h.cmd_names) == 6
    cmd = np.array([1.0, 0.6, 1.0, 0.3, 0.3, 0.3])  # thumb opposed and flexed, index flexed: a pinch
    d.ctrl[:] = h.joint_ctrl(cmd)
    _settle(m, d, 1.0)

    def q(j):
        return d.qpos[m.jnt_qposadr[_id(m, mujoco.mjtObj.mjOBJ_JOINT, "l20_" + j)]]

    for name, c in zip(h.cmd_names, h.joint_ctrl(cmd)):
        np.testing.assert_allclose(q(name), c, atol=0.03)
    for digit in ("thumb", "index", "middle", "ring", "little"):
        src = "thumb_flex" if digit == "thumb" else f"{digit}_flex"
        np.testing.assert_allclose(q(f"{digit}_dist"), q(src), atol=1e-3)

    def tip(g):
        g = _id(m, mujoco.mjtObj.mjOBJ_GEOM, "l20_" + g)
        return d.geom_xpos[g] + d.geom_xmat[g].reshape(3, 3)[:, 2] * m.geom_size[g, 1]

    gap = np.linalg.norm(tip("thumb_dist") - tip("index_dist")) - 0.008 - 0.007
    assert gap < 0.01, gap


@pytest.mark.parametrize("arm", ["ur5e", "fr3"])
@pytest.mark.parametrize("ee", EES)
def test_mount_on_flange_and_fit_mjx(arm, ee):
    spec, hand = robots.get(arm), robots.get_end_effector(ee)
    m = mujoco.MjModel.from_xml_string(spec.mjcf(ee=hand))
    d = mujoco.MjData(m)
    assert m.nu == spec.dof + len(hand.cmd_names)
    d.qpos[: spec.dof] = spec.home
    mujoco.mj_kinematics(m, d)
    flange, tcp = _id(m, mujoco.mjtObj.mjOBJ_SITE, spec.flange_site), _id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    _id(m, mujoco.mjtObj.mjOBJ_SITE, "ft")
    R = d.site_xmat[flange].reshape(3, 3)
    np.testing.assert_allclose(R.T @ (d.site_xpos[tcp] - d.site_xpos[flange]), hand.tcp.xyz, atol=1e-9)
    mjx.put_model(m)  # raises on collision pairs or features the JAX backend lacks
