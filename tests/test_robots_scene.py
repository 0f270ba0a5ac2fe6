"""Scene builder: the paper's four platforms load, are named as documented, and fit MJX."""

import mujoco
import numpy as np
import pytest
from mujoco import mjx

from robots import scene
from robots._xml import WORLD_CONTACT, Fragment
from robots.sim import ArmReader, Names

VIAL = (
    f'<body name="vial" pos="0 0.1 0.8"><freejoint/>'
    f'<geom name="vial" type="capsule" size="0.006 0.02" mass="0.01" {WORLD_CONTACT}/></body>'
)


def _load(name, **kw):
    s = scene.platform(name, **kw)
    m = mujoco.MjModel.from_xml_string(s.xml)
    return s, m, mujoco.MjData(m)


def _id(m, kind, name):
    i = mujoco.mj_name2id(m, kind, name)
    assert i >= 0, name
    return i


@pytest.mark.parametrize(
    "name,n_arms,n_cams,n_cmd",
    [("ur5e_pgi", 1, 2, 1), ("ur5e_l20", 1, 2, 6), ("fr3_pgi", 1, 2, 1), ("dual_ur5e_pgi", 2, 3, 1)],
)
def test_platform_contents(name, n_arms, n_cams, n_cmd):
    s, m, d = _load(name, objects=VIAL)
    assert len(s.arms) == n_arms and m.ncam == n_cams == len(s.cameras)
    assert m.nsensor == 2 * n_arms
    assert m.nu == sum(a.spec.dof + n_cmd for a in s.arms)
    for c in s.cameras:
        _id(m, mujoco.mjtObj.mjOBJ_CAMERA, c)
    for a in s.arms:
        for n in a.spec.joint_names:
            _id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        for n in (a.tcp_site, a.ft_site, a.spec.flange_site):
            _id(m, mujoco.mjtObj.mjOBJ_SITE, n)
        _id(m, mujoco.mjtObj.mjOBJ_CAMERA, a.wrist_camera_name)
    _id(m, mujoco.mjtObj.mjOBJ_BODY, "vial")
    mjx.put_model(m)  # every collision pair and sensor is one the JAX backend supports


@pytest.mark.parametrize("name", sorted(scene.PLATFORMS))
def test_home_pose_is_clear_and_over_the_table(name):
    s, m, d = _load(name)
    readers = [ArmReader(m, a) for a in s.arms]
    for r in readers:
        r.set_home(d)
    mujoco.mj_forward(m, d)
    assert d.ncon == 0
    for a in s.arms:
        tcp = d.site_xpos[_id(m, mujoco.mjtObj.mjOBJ_SITE, a.tcp_site)]
        assert np.all(np.abs(tcp[:2]) < np.array(s.table.size) / 2)
        assert s.table.height + 0.1 < tcp[2] < s.table.height + 0.6
        Rt = d.site_xmat[_id(m, mujoco.mjtObj.mjOBJ_SITE, a.tcp_site)].reshape(3, 3)
        assert Rt[2, 2] < -0.99  # tool pointing down at the table


@pytest.mark.parametrize("name", ["ur5e_pgi", "dual_ur5e_pgi"])
def test_cameras_look_at_the_work(name):
    s, m, d = _load(name)
    for r in (ArmReader(m, a) for a in s.arms):
        r.set_home(d)
    mujoco.mj_forward(m, d)

    def image_xy(cam, point):
        """Where ``point`` lands in a 640 x 480 image, as fractions of the half-width/height."""
        c = _id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam)
        x, y, z = d.cam_xmat[c].reshape(3, 3).T @ (point - d.cam_xpos[c])
        assert z < 0  # in front of the camera
        half_h = np.tan(np.radians(m.cam_fovy[c]) / 2)
        return np.array([x / (-z) / (half_h * 640 / 480), y / (-z) / half_h])

    for a in s.arms:
        tcp = d.site_xpos[_id(m, mujoco.mjtObj.mjOBJ_SITE, a.tcp_site)]
        # The wrist camera looks past the fingertips (robots.scene.WRIST_MOUNTS): the TCP sits
        # centred left-right in the lower part of the wrist image, inside the frame.
        wx, wy = image_xy(a.wrist_camera_name, tcp)
        assert abs(wx) < 0.2 and -0.95 < wy < -0.2, (wx, wy)
        assert np.all(np.abs(image_xy("external", tcp)) < 0.8)  # well inside the external view


def test_wrist_wrench_reads_an_external_push():
    """Hold the arm still, push the gripper with a known force: the reading is that force, base frame."""
    s, m, d = _load("ur5e_pgi")
    r = ArmReader(m, s.arms[0])
    r.set_home(d)
    housing = _id(m, mujoco.mjtObj.mjOBJ_BODY, "pgi_housing")
    F = np.array([6.0, -3.0, 10.0])
    d.xfrc_applied[housing, :3] = F
    mujoco.mj_forward(m, d)
    for _ in range(3):  # joint torques that cancel gravity and the push: the hand is static
        jp = np.zeros((3, m.nv))
        mujoco.mj_jacBodyCom(m, d, jp, None, housing)
        d.qfrc_applied[:] = d.qfrc_bias - jp.T @ F
        mujoco.mj_forward(m, d)
    assert np.abs(d.qacc).max() < 1e-6
    f, t = r.wrench(d)
    Rb = d.xmat[_id(m, mujoco.mjtObj.mjOBJ_BODY, "base")].reshape(3, 3)
    np.testing.assert_allclose(Rb @ f, F, atol=1e-6)
    lever = d.xipos[housing] - d.site_xpos[_id(m, mujoco.mjtObj.mjOBJ_SITE, "ft")]
    np.testing.assert_allclose(Rb @ t, np.cross(lever, F), atol=1e-6)
    d.xfrc_applied[:] = 0
    d.qfrc_applied[:] = d.qfrc_bias
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(np.concatenate(r.wrench(d)), 0, atol=1e-6)  # tared: no push, no reading


def test_objects_as_fragment_and_prefix_clash():
    frag = Fragment(VIAL, sensor=['<framepos name="vial_pos" objtype="body" objname="vial"/>'])
    s, m, _ = _load("ur5e_pgi", objects=frag)
    _id(m, mujoco.mjtObj.mjOBJ_SENSOR, "vial_pos")
    with pytest.raises(ValueError, match="distinct prefixes"):
        scene.build_scene([scene.MountedArm(), scene.MountedArm()])
    with pytest.raises(KeyError, match="unknown platform"):
        scene.platform("ur10_robotiq")


def test_names_give_ids_and_refuse_unknown_names():
    s, m, _ = _load("ur5e_pgi", objects=VIAL)
    n = Names(m)
    assert n.site("tcp") == _id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    assert n.body("vial") == _id(m, mujoco.mjtObj.mjOBJ_BODY, "vial")
    j = s.arms[0].spec.joint_names[1]
    assert n.qpos(j) == m.jnt_qposadr[_id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]
    with pytest.raises(KeyError, match="no site named 'no_such_site'"):  # not mj_name2id's -1
        n.site("no_such_site")
