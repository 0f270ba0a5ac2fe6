"""What each camera sees: pixel shares of a task's object, its target and the robot's own gripper.

``camera_report(env, state)`` renders every camera of one (unbatched) state in colour and in
MuJoCo's segmentation mode and returns, per camera, the image and the shares of the frame that
the task's ``view_object`` bodies, its ``view_target`` bodies and the end effectors cover.
``expert_episode`` runs the task's scripted expert (the episode ``envs.rollout`` runs from the
same seed) and keeps the state of every decision; its ``critical`` state is the one a few
decisions before the episode ends (the object at its target). The camera and env tests and
``experiments.camera_sheet`` (docs/figures/cameras.png) use both.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from robots.scene import is_end_effector_body

from .arm_env import ArmEnv
from .base import State
from .render import Renderer, body_shares

__all__ = ["CRITICAL_BEFORE_END", "ExpertEpisode", "camera_report", "expert_episode", "gripper_bodies"]

# The critical phase: this many decisions before the expert's episode ends (the object at or in
# its target, the last millimetres of the insertion or placement).
CRITICAL_BEFORE_END = 3


def gripper_bodies(env: ArmEnv) -> set[str]:
    """The end effectors' bodies (housing, jaws, fingers, mount) of every arm."""
    import mujoco

    m = env.mj_model
    names = (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(m.nbody))
    return {n for n in names for a in env.scene.arms if is_end_effector_body(a, n)}


def camera_report(env: ArmEnv, state: State, size: int | None = None) -> dict:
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
        groups = {"object": env.view_object, "target": env.view_target, "gripper": tool}
        out[cam] = {
            "rgb": rgb[cam],
            "bodies": b,
            "shares": {g: float(sum(v for k, v in b.items() if k in names)) for g, names in groups.items()},
        }
    return out


@dataclasses.dataclass(frozen=True)
class ExpertEpisode:
    """One scripted-expert episode: the state at each decision, then the final state."""

    states: list
    decisions: int

    @property
    def reset(self) -> State:
        return self.states[0]

    @property
    def final(self) -> State:
        return self.states[-1]

    def critical(self, before_end: int = CRITICAL_BEFORE_END) -> State:
        """The state ``before_end`` decisions before the episode ended."""
        return self.states[max(0, len(self.states) - 1 - before_end)]

    @staticmethod
    def as_rollout(episodes: list[ExpertEpisode]) -> dict:
        """What ``envs.rollout(..., num_envs=len(episodes))`` returns for these episodes (numpy)."""
        fin = [e.final for e in episodes]
        return {
            "success": np.stack([np.asarray(s.success) for s in fin]),
            "decision_steps": np.asarray([e.decisions for e in episodes]),
            "metrics": {k: np.stack([np.asarray(s.metrics[k]) for s in fin]) for k in fin[0].metrics},
        }


def expert_episode(
    env: ArmEnv, seed: int = 0, executed_steps: int = 3, *, num_envs: int = 1, index: int = 0, **expert_kw
) -> ExpertEpisode:
    """The task's scripted expert (``expert_kw``: its error and failure knobs) for one episode:
    episode ``index`` of ``envs.rollout(env, expert, jax.random.key(seed), num_envs)``, so an env
    test checks the same episode's outcome and what its cameras saw."""
    if not 0 <= index < num_envs:
        raise ValueError(f"expert_episode: index {index} is not in [0, num_envs={num_envs})")
    import envs

    policy = envs.scripted_expert(env.name, env=env, **expert_kw)  # a Partial, as envs.rollout takes it
    key = jax.random.split(jax.random.key(seed), num_envs)[index]
    final, t, records = envs.run_episode(env, policy, key, executed_steps, record=True)
    return ExpertEpisode(states=[r["state"] for r in records] + [final], decisions=t)
