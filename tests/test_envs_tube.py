"""Tube brushing: what is special to it (tests/test_envs_tasks.py checks what every task must do, on
the same env and episodes, tests/env_cases.py): its two arms, contact penetration at the rim and
in the bore, how 0.5x and 2x the tolerance end (2x hits the rim), the master operator's take-over.

One compiled env serves every episode here (expert parameters are array
leaves, so policies share the compiled policy call too); episodes are capped
at 90 decisions (the expert needs about 65).
"""

import mujoco
import numpy as np
import pytest

import envs
from envs import tube_brushing as tb
from envs.cameras import ExpertEpisode
from tests import env_cases
from tests.mj_settle import settle

NAME = "tube_brushing"


@pytest.fixture(scope="module")
def env():
    return env_cases.env(NAME)


def test_constants_of_two_arms(env):
    assert NAME in envs.TASKS and tb.ENV.default_config().max_decisions == 250 and env.max_decisions == 90
    assert env.tolerance_m == 3.25e-3 and env.platform == "dual_ur5e_pgi" and env.instruction
    assert env.variation_m == ((0.10, 0.10), (0.15, 0.10))  # left (tube), right (brush)
    assert len(env.slots) == 2 and env.state_size == 38 and env.action_size == 14
    assert env.action_slices() == [slice(0, 7), slice(7, 14)]  # u_t of Eq. 21 per arm, left first


def _settle(env, seconds):
    """C MuJoCo on the env's model, arms held by gravity compensation, tube and brush lying on the
    table; max penetration after 0.2 s."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home_q
    z = env.table_z
    d.qpos[env.tube_q : env.tube_q + 7] = [-0.3, 0.15, z + tb.R_OUT, 1, 0, 0, 0]
    d.qpos[env.brush_q : env.brush_q + 7] = [0.1, 0.15, z + tb.HANDLE_R, 1, 0, 0, 0]
    return _run(env, m, d, seconds)


def _run(env, m, d, seconds, push=None):
    def ramp(i, d):
        if push is not None:
            d.qfrc_applied[push[0]] = push[1] * min(1.0, i * m.opt.timestep / 0.1)  # ramped over 0.1 s

    return settle(env, m, d, seconds, ramp), d


def _pressed(env, offset, axis, force, seconds=0.4):
    """The tube fixed, the brush on a slide joint along ``axis`` (world) with the arm's apparent mass
    (about 2 kg at a UR5e's TCP, as armature), its tip at ``offset`` from the mouth, pushed with
    ``force`` N; no gravity. Returns (max penetration after 0.2 s, tip - mouth in world)."""
    mouth = np.array([-0.1, 0.15, env.table_z + 0.2])
    xml = env.scene.xml.replace('<freejoint name="tube"/>', "").replace(
        '<freejoint name="brush"/>',
        f'<joint name="brush" type="slide" axis="{" ".join(map(str, axis))}" armature="2"/>',
    )
    xml = xml.replace(
        '<body name="tube" pos="-0.3 0.15 0.758">', f'<body name="tube" pos="{" ".join(map(str, mouth))}">'
    )
    xml = xml.replace(
        '<body name="brush" pos="0.1 0.15 0.758">',
        f'<body name="brush" pos="{" ".join(map(str, mouth + np.asarray(offset)))}">',
    )
    m = mujoco.MjModel.from_xml_string(xml)
    m.opt.gravity[:] = 0
    env._configure_collisions(m)
    d = mujoco.MjData(m)
    for s in env.slots:
        d.qpos[s.qadr] = s.home
    jb = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "brush")
    pen, d = _run(env, m, d, seconds, push=(m.jnt_dofadr[jb], force))
    tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "brush_tip")
    mouth_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tube_mouth")
    return pen, d.site_xpos[tip] - d.site_xpos[mouth_site]


def test_resting_penetration_well_below_tolerance(env):
    tol = env.tolerance_m
    pen, d = _settle(env, 0.6)  # both lying on the table
    assert d.ncon > 0 and pen < 0.02 * tol
    assert abs(d.qpos[env.tube_q + 2] - env.table_z - tb.R_OUT) < 1e-4
    # the tip on the rim face, 2x the tolerance off the axis, pressed on with 10 N: held there
    pen_rim, rel = _pressed(env, (0.0, 2 * tol, 0.0), (-1.0, 0.0, 0.0), 10.0)
    assert 0 < pen_rim < 0.05 * tol and -rel[0] < 0.05 * tol
    # half the tolerance off: it slides in freely
    _, rel = _pressed(env, (0.0, 0.5 * tol, 0.0), (-1.0, 0.0, 0.0), 5.0)
    assert -rel[0] > 0.03
    # inside the bore, pressed sideways onto the wall with 5 N
    pen_wall, rel = _pressed(env, (-0.05, 0.0, 0.0), (0.0, 1.0, 0.0), 5.0)
    assert 0 < pen_wall < 0.05 * tol and abs(np.linalg.norm(rel[1:]) - tb.CLEARANCE) < 0.05 * tol


def test_half_the_tolerance_brushes(env):
    out = ExpertEpisode.as_rollout(list(env_cases.half(NAME)))  # succeeds: test_envs_tasks.py
    m = out["metrics"]
    assert np.all(m["strokes"] >= tb.N_STROKES) and np.all(m["depth"] >= tb.DEEP) and not m["rim_hit"].any()
    assert np.all(m["lateral"] <= env.tolerance_m) and np.all(m["slip"] < tb.SLIP_FAIL)


def test_twice_the_tolerance_hits_the_rim(env):
    for s, _ in env_cases.twice(NAME):  # the tip reaches the mouth after about 30 decisions of 45
        m = {k: float(v) for k, v in s.metrics.items()}
        assert m["strokes"] == 0 and m["rim_hit"] == 1, m
        assert m["max_depth"] < 0.1 * env.tolerance_m  # never past the rim face


def test_master_operator_takes_over_before_the_rim(env):
    s, T, rec, op = env_cases.rescue(NAME, 0, 0)  # succeeds: test_envs_tasks.py
    assert op.interface == "master"
    assert float(s.metrics["rim_hit"]) == 0.0  # taken over before the tip reached the rim
    iv = np.array([r["intervened"] for r in rec])
    assert int(np.argmax(iv)) > 15  # nothing to correct while picking and carrying
    assert any(not np.allclose(r["executed"], r["proposal"][:3]) for r in rec if r["intervened"])
