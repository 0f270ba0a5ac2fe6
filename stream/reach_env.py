"""A small pure-JAX reaching env with an operator: the actor-learner system without physics.

Registered in ``stream.launch`` as "reach": the stream's process and resume tests run real actor
and learner processes on it in seconds, and a user can check a new transport or store backend
on it before pointing the system at a task.
"""

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from acob.tokenizer import ByteTokenizer
from acob.types import Observation
from stream.actor_loop import ActorEnv

TOL = 0.1
MAX_STEPS = 12


@struct.dataclass
class State:
    x: jax.Array
    goal: jax.Array
    t: jax.Array
    obs: dict
    reward: jax.Array
    done: jax.Array
    success: jax.Array


class ReachEnv:
    def __init__(self, dim):
        self.dim = dim
        self.action_size = dim

    def _obs(self, x, goal):
        return {"x": x, "goal": goal}

    def reset(self, rng):
        k1, k2 = jax.random.split(rng)
        x = jax.random.uniform(k1, (self.dim,), minval=-0.5, maxval=0.5)
        goal = jax.random.uniform(k2, (self.dim,), minval=-0.5, maxval=0.5)
        z = jnp.zeros(())
        return State(x, goal, jnp.zeros((), jnp.int32), self._obs(x, goal), z, z, z)

    def step(self, s, u):
        x = s.x + jnp.clip(u, -0.2, 0.2)
        ok = jnp.max(jnp.abs(x - s.goal)) < TOL
        t = s.t + 1
        done = jnp.logical_or(ok, t >= MAX_STEPS)
        return s.replace(
            x=x,
            t=t,
            obs=self._obs(x, s.goal),
            reward=ok.astype(jnp.float32),
            done=done.astype(jnp.float32),
            success=ok.astype(jnp.float32),
        )


def reach_env(cfg, spec=None) -> ActorEnv:
    env = ReachEnv(cfg.action_dim)
    ids, mask = ByteTokenizer(cfg.max_text_tokens).encode("reach")

    def obs_fn(s):
        priv = jnp.zeros((cfg.privileged_dim,)).at[: 2 * cfg.action_dim].set(jnp.concatenate([s.x, s.goal]))
        state = jnp.zeros((cfg.state_dim,)).at[: cfg.action_dim].set(s.x)
        return Observation(
            tokens=jnp.asarray(ids)[None], token_mask=jnp.asarray(mask)[None], state=state[None], privileged=priv[None]
        )

    def operator(s, proposal, rng):
        # Take over when the first executed step moves away from the goal; then step straight to it.
        err = np.asarray(s.goal - s.x)
        if np.dot(proposal[0], err) > 0:
            return False, proposal
        cmd = np.repeat(np.clip(err / 3.0, -0.2, 0.2)[None], proposal.shape[0], 0)
        return True, cmd + 0.01 * rng.normal(size=cmd.shape)

    # The step limit ends an episode without deciding it: a truncation, not a termination.
    return ActorEnv(
        env=env,
        obs_fn=obs_fn,
        operator=operator,
        to_env=lambda a: a,
        to_model=lambda a: a,
        truncated=lambda s: int(s.t) >= MAX_STEPS and not float(s.success) > 0,
    )
