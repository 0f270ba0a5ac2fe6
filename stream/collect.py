"""Recording scripted-expert demonstrations (the Stage-I data) in the stream/demos.py format.

Attempts run side by side in one batched env call; failed attempts are discarded, as a human
demonstrator's would be; the robot may execute DART-noised commands while the clean expert
action is the label, so imitation sees the states its own small errors reach.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.compile import batch_map, tree_where
from envs.compile import jit as core_jit
from stream.demos import DemoWriter, load_demos

__all__ = ["DEFAULT_DART_NOISE", "dart_noise", "record_demos"]

# DART noise of recorded demonstrations (see dart_noise): 30% of each step's own motion.
DEFAULT_DART_NOISE = 0.3


def dart_noise(chunk: np.ndarray, env, scale: float, rng: np.random.Generator) -> np.ndarray:
    """The commands a noisy demonstrator executes for the expert's clean ``chunk`` [k, A] (DART,
    Laskey et al. 2017): each arm's translation and rotation get zero-mean Gaussian noise with a
    standard deviation of ``scale`` times that step's own magnitude (signal-dependent, as a
    person's motor noise is: fast moves wander, fine alignment stays fine); end-effector
    commands are executed as given."""
    if scale <= 0:
        return chunk
    out = np.array(chunk, np.float32, copy=True)
    for sl in env.action_slices():
        for part in (slice(sl.start, sl.start + 3), slice(sl.start + 3, sl.start + 6)):
            x = out[:, part]
            mag = np.linalg.norm(x, axis=-1, keepdims=True) / np.sqrt(3.0)
            out[:, part] = x + scale * mag * rng.standard_normal(x.shape).astype(np.float32)
    return out


def _demo_batch_fns(env, policy, num_envs: int):
    """(reset(keys), act(state, keys) -> chunks [N, H, A] numpy, step(state, actions [N, A])) over a
    batch of ``num_envs`` episodes. One env uses the env's own compiled reset/step (shared with
    every other user in the process); more step as one batched call (lax.map on CPU, vmap on an
    accelerator), an env that is done staying as it is."""
    if num_envs == 1:

        def one(s):
            return jax.tree.map(lambda x: x[None], s)

        def first(s):
            return jax.tree.map(lambda x: x[0], s)

        return (
            lambda keys: one(env.jit_reset(keys[0])),
            lambda s, keys: np.asarray(envs.call_policy(policy, first(s), keys[0]))[None],
            lambda s, a: one(env.jit_step(first(s), jnp.asarray(a[0]))),
        )
    reset = core_jit(lambda keys: batch_map(env.reset, keys))
    act = core_jit(lambda p, s, keys: batch_map(lambda s_, k: p(s_, k), s, keys))
    step = core_jit(
        lambda s, a: batch_map(
            lambda s_, a_: tree_where(s_.done > 0, s_, env.step(s_, a_)), s, jnp.asarray(a, jnp.float32)
        )
    )
    return reset, lambda s, keys: np.asarray(act(policy, s, keys)), step


def record_demos(
    task: str,
    out: str,
    episodes: int,
    *,
    seed: int = 0,
    lateral_error_m: float = 0.0,
    max_attempts: int | None = None,
    env_overrides: dict | None = None,
    render: bool = False,
    image_size: int = 224,
    noise: float = DEFAULT_DART_NOISE,
    num_envs: int = 1,
    on_progress: Callable[[int, int], None] | None = None,
    log=print,
) -> dict:
    """Records scripted-expert demonstrations until ``out`` holds ``episodes`` successful ones.

    Failed attempts are discarded,
    as a human demonstrator's would be. Resumable: existing episodes count. ``render``: also
    store every camera's image (``image_size`` square) at every step, for image-based training.
    ``noise`` (DART, see ``dart_noise``): the robot executes noisy commands while the episode
    stores the expert's clean ones as its ``actions`` (the labels) and the noisy ones as
    ``executed``, so imitation sees the states a policy's own small errors lead to, and the
    expert's recovery from them. 0 records the clean expert. ``num_envs``: attempts recorded
    side by side in one batched env call (use many on an accelerator); attempt ``i`` draws the
    same reset and the same noise whatever the batch size. ``on_progress(successes, attempts)``
    is called after every batch. Returns ``meta.json``.
    """
    episodes = int(episodes)
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes and num_envs must be positive, got {episodes} and {num_envs}")
    kw = dict(env_overrides or {})
    if render:
        kw.update(render=True, image_size=int(image_size))
    env = envs.make(task, **kw)
    writer = DemoWriter(out, task=task, instruction=env.instruction, action_size=env.action_size)
    have = sum(float(e["success"]) > 0 for e in load_demos(out, check_meta=False))
    policy = envs.scripted_expert(task, lateral_error_m, env=env)
    reset, act, step = _demo_batch_fns(env, policy, num_envs)
    he = env.executed_steps
    max_attempts = max_attempts or 2 * episodes + 10
    first = attempt = writer.next_index
    while have < episodes and attempt < max_attempts + first:
        keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(jax.random.key(seed), i)))(
            jnp.arange(attempt, attempt + num_envs)
        )
        k_reset, k_pol = keys[:, 0], keys[:, 1]
        np_rngs = [np.random.default_rng([seed, attempt + i]) for i in range(num_envs)]
        s = reset(k_reset)

        def obs(s):
            out = {"state": np.asarray(s.obs["state"]), "privileged": np.asarray(s.obs["privileged"])}
            return {**out, "images": np.asarray(s.obs["images"])} if render else out

        rec = {k: [v] for k, v in obs(s).items()}
        rec["actions"], rec["executed"] = [], []
        alive = np.ones(num_envs, bool)
        length = np.zeros(num_envs, int)  # actions each episode took before it ended
        for t in range(env.max_decisions):
            chunk = act(s, jax.vmap(jax.random.fold_in, in_axes=(0, None))(k_pol, t))[:, :he]
            noisy = np.stack([dart_noise(c, env, noise, r) for c, r in zip(chunk, np_rngs)])
            for h in range(he):
                s = step(s, noisy[:, h])
                rec["actions"].append(chunk[:, h])
                rec["executed"].append(noisy[:, h])
                for k, v in obs(s).items():
                    rec[k].append(v)
                length += alive
                alive &= np.asarray(s.done).reshape(-1) <= 0
                if not alive.any():
                    break
            if not alive.any():
                break
        success = np.asarray(s.success).reshape(-1) > 0
        cols = {k: np.stack(v, axis=1) for k, v in rec.items()}  # [N, T(+1), ...]
        for i in range(num_envs):
            attempt += 1
            if not success[i] or have >= episodes:
                continue
            n = int(length[i])
            images = {c: cols["images"][i, : n + 1, j] for j, c in enumerate(env.scene.cameras)} if render else None
            writer.add_episode(
                state=cols["state"][i, : n + 1],
                privileged=cols["privileged"][i, : n + 1],
                actions=cols["actions"][i, :n],
                executed=cols["executed"][i, :n],
                success=True,
                images=images,
            )
            have += 1
        if on_progress is not None:
            on_progress(have, attempt - first)
    if have < episodes:
        log(f"record_demos: only {have} of {episodes} successful demonstrations after {max_attempts} attempts")
    writer.finalize()
    with open(os.path.join(out, "meta.json")) as f:
        meta = json.load(f)
    log(f"record_demos: {meta['episodes']} demonstrations of {task} in {out}")
    return meta
