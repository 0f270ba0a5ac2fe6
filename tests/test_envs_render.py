"""Camera observations on CPU: obs["images"] from the wrist and external cameras through the jitted
reset/step (host callback), for the rubber stopper (UR5e) and vial transfer (FR3) tasks.

Skipped only when no OpenGL backend can be created (checked in a subprocess, since a failed GL
context can abort the process). 64 px images keep the software renderer fast. Only the stopper
env compiles (reset and step), at the tiny preset's image size: the env the image pipeline test
compiles, so the two share the persistent compilation cache; both scenes render host-side too.
"""

import os
import subprocess
import sys
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from acob.config import get_preset
from envs.render import Renderer, camera_images, select_gl

SIZE = 64
PROBE = """
import mujoco
from envs.render import select_gl
name = select_gl()
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=".1"/></worldbody></mujoco>')
r = mujoco.Renderer(m, 8, 8)
r.update_scene(mujoco.MjData(m))
r.render()
print(name)
"""


@pytest.fixture(scope="module", autouse=True)
def gl_backend():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    p = subprocess.run([sys.executable, "-c", PROBE], cwd=root, capture_output=True, text=True, timeout=120)
    if p.returncode != 0:
        tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]
        pytest.skip(
            f"no OpenGL backend could be created (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}): "
            f"{tail[0]}; install libosmesa6 for CPU rendering or set MUJOCO_GL=egl on a GPU"
        )
    return select_gl()


def _check_images(env, imgs, size=SIZE):
    cams = env.scene.cameras
    assert cams[0].endswith("wrist_cam") and "external" in cams
    assert imgs.shape == (len(cams), size, size, 3) and imgs.dtype == np.uint8
    for i, c in enumerate(cams):
        assert imgs[i].std() > 5.0, f"{c} looks blank"
        assert len(np.unique(imgs[i].reshape(-1, 3), axis=0)) > min(20, size * size // 8), f"{c} has too few colours"
    assert np.abs(imgs[0].astype(int) - imgs[1]).mean() > 10.0  # the two cameras see different things


def _diff(a, b):
    return float(np.abs(a.astype(int) - b).mean())


def test_images_through_jitted_reset_and_step(gl_backend):
    """The stopper env as the image pipeline builds it (tiny preset's image size): its compiled
    reset and step are the ones tests/test_pipeline_images.py uses."""
    tiny = get_preset("tiny").image_size
    env = envs.make("rubber_stopper_insertion", render=True, image_size=tiny, max_decisions=60)
    s = env.jit_reset(jax.random.key(0))
    imgs0 = np.asarray(s.obs["images"])
    _check_images(env, imgs0, tiny)
    # the images are the state's, and the host callback inside a trace renders the same
    host = env.render(s.data)
    np.testing.assert_array_equal(imgs0, np.stack([host[c] for c in env.scene.cameras]))
    np.testing.assert_array_equal(imgs0, np.asarray(jax.jit(lambda d: camera_images(env.renderer, d))(s.data)))
    plain = envs.make("rubber_stopper_insertion", max_decisions=60)  # the physics compiled once
    assert env.jit_step.physics is plain.jit_step and env.jit_reset.physics is plain.jit_reset
    # lift and turn the tool for a few control periods: the wrist camera's view changes
    a = jnp.zeros(env.action_size).at[2].set(0.01).at[5].set(0.05)
    for _ in range(6):
        s = env.jit_step(s, a)
    imgs1 = np.asarray(s.obs["images"])
    _check_images(env, imgs1, tiny)
    np.testing.assert_array_equal(imgs1, np.stack([env.render(s.data)[c] for c in env.scene.cameras]))
    assert _diff(imgs1[0], imgs0[0]) > 2.0
    assert _diff(imgs1[0], imgs0[0]) > _diff(imgs1[1], imgs0[1])  # the wrist view moves most
    # batched envs get one image stack each
    st = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.key(1), 2))
    assert st.obs["images"].shape == (2, 2, tiny, tiny, 3) and st.obs["images"].dtype == jnp.uint8


def _home(env):
    m = env.mj_model
    return SimpleNamespace(
        qpos=env._home_q.copy(), mocap_pos=m.body_pos[m.body_mocapid >= 0], mocap_quat=m.body_quat[m.body_mocapid >= 0]
    )


@pytest.mark.parametrize("task", ["vial_transfer", "rubber_stopper_insertion"])
def test_cameras_host_side(gl_backend, task):
    """Each platform's cameras at 64 px (the FR3 and UR5e scenes; the jitted path is the same
    code as above): turning the arm moves the wrist view, while the external camera stays put
    (its table and floor pixels, where neither frame shows anything else, do not change)."""
    env = envs.make(task, render=True, image_size=SIZE)
    home = _home(env)
    imgs0 = np.stack([v for v in env.render(home).values()])
    _check_images(env, imgs0)
    sl = env.slots[0]
    moved = SimpleNamespace(**vars(home))
    moved.qpos = home.qpos.copy()
    moved.qpos[sl.qadr[0]] += 0.15  # shoulder pan and a wrist joint turned
    moved.qpos[sl.qadr[5]] += 0.3
    imgs1 = np.stack([v for v in env.render(moved).values()])
    assert _diff(imgs1[0], imgs0[0]) > 2.0
    seg = Renderer(env.mj_model, SIZE, env.scene.cameras)
    frames = [seg(st, segmentation=True)["external"] for st in (home, moved)]
    seg.close()
    world = [
        np.isin(f[..., 0], np.flatnonzero(env.mj_model.geom_bodyid == 0)) & (f[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)
        for f in frames
    ]
    still = world[0] & world[1]
    assert still.mean() > 0.3
    assert np.abs(imgs1[1].astype(float) - imgs0[1].astype(float))[still].mean() < 1.0  # edge anti-aliasing only
