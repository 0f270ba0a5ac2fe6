"""What each camera sees: pixel shares of a task's object, its target and the robot's own gripper.

``camera_report(env, state)`` renders every camera of one (unbatched) state in colour and in
MuJoCo's segmentation mode and returns, per camera, the image and the shares of the frame that
the task's ``view_object`` bodies, its ``view_target`` bodies and the end effectors cover.
``critical_phase`` runs the task's scripted expert and returns the reset state and the state a
few decisions before the episode ends (the object at its target). tests/test_cameras.py and
``experiments.camera_sheet`` (docs/figures/cameras.png) use both.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.tree_util import Partial

from robots.scene import is_end_effector_body

from .core import Env, State
from .render import Renderer, body_shares

__all__ = ["camera_report", "critical_phase", "gripper_bodies"]

def gripper_bodies(env: Env) -> set[str]:
    """The end effectors' bodies (housing, jaws, fingers, mount) of every arm."""
    import mujoco

    m = env.mj_model
    names = (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(m.nbody))
    return {n for n in names for a in env.scene.arms if is_end_effector_body(a, n)}


def camera_report(env: Env, state: State, size: int | None = None) -> dict:
    """{camera: {"rgb": uint8 image, "shares": {"object", "target", "gripper"}, "bodies": {...}}}."""
    r = Renderer(env.mj_model, size or env.config.image_size, env.scene.cameras)
    try:
        rgb = r(state.data)
        seg = r(state.data, segmentation=True)
    finally:
        r.close()
    tool = gripper_bodies(env)
    out = {}
    for cam in env.scene.cameras:
        b = body_shares(env.mj_model, seg[cam])
        share = lambda names: float(sum(v for k, v in b.items() if k in names))  # noqa: E731
        out[cam] = {"rgb": rgb[cam], "bodies": b,
                    "shares": {"object": share(env.view_object), "target": share(env.view_target),
                               "gripper": share(tool)}}
    return out


def critical_phase(env: Env, seed: int = 0, before_end: int = 4) -> tuple[State, State]:
    """(reset state, the scripted expert's state ``before_end`` decisions before its episode ends)."""
    import envs

    policy = Partial(envs.scripted_expert(env.name, env=env))
    k_reset, k_pol = jax.random.split(jax.random.key(seed))
    s = env.jit_reset(k_reset)
    states = [s]
    for _ in range(env.max_decisions):
        k_pol, sub = jax.random.split(k_pol)
        for a in envs.call_policy(policy, s, sub)[: env.executed_steps]:
            s = env.jit_step(s, a)
            if float(s.done) > 0:
                break
        states.append(s)
        if float(s.done) > 0:
            break
    return states[0], states[max(0, len(states) - 1 - before_end)]
