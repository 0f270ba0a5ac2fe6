"""A one-decision precision problem that exercises the whole ACoB learner without a simulator.

Each state has privileged features x; the precise chunk is a*(x). Stage-I
demonstrations carry a systematic offset (an imprecise demonstrator), so the
imitation policy misses the tolerance. In Stage II a simulated operator
intervenes whenever the proposal misses by more than the tolerance and
executes a*(x) instead; the learner runs Algorithm 1 (critic warm-up, then CTA
cycles over B/2 replay + B/2 correction samples) and the policy should come to
hit the tolerance on its own. Contexts are encoded once and reused, as the
stream's context store does.

    python -m experiments.learner_demo --preset=tiny
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from acob import policy
from acob.config import ACoBConfig, get_preset
from acob.critic import correction_flags_of
from acob.learner import make_learner
from acob.state import init_acob, init_il
from acob.tokenizer import ByteTokenizer
from acob.types import ILBatch, Observation, Transition

__all__ = ["SyntheticConfig", "run"]


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    preset: str = "tiny"
    num_states: int = 64
    demo_offset: float = 0.3  # Stage-I demonstrations are off by this on action dim 0
    tolerance: float = 0.15  # max |a - a*| over the chunk for success
    il_steps: int = 400
    warmup_steps: int = 100
    cycles: int = 400
    episodes_per_cycle: int = 1  # online decisions collected per CTA cycle
    batch: int = 32
    seed: int = 0


def _problem(cfg, sc: SyntheticConfig):
    rng = np.random.default_rng(sc.seed)
    n = sc.num_states
    x = rng.normal(size=(n, cfg.privileged_dim)).astype(np.float32)
    w = rng.normal(size=(cfg.privileged_dim, cfg.action_dim)).astype(np.float32) / np.sqrt(cfg.privileged_dim)
    target = np.repeat(np.tanh(x @ w)[:, None, :] * 0.5, cfg.horizon, axis=1).astype(np.float32)
    ids, mask = ByteTokenizer(cfg.max_text_tokens).encode("insert")
    obs = Observation(
        tokens=np.repeat(ids[None], n, 0),
        token_mask=np.repeat(mask[None], n, 0),
        state=rng.uniform(-1, 1, (n, cfg.state_dim)).astype(np.float32),
        privileged=x,
    )
    return jax.tree.map(jnp.asarray, obs), target


def run(sc: SyntheticConfig = SyntheticConfig(), acob: ACoBConfig | None = None, log=print) -> dict:
    cfg = get_preset(sc.preset)
    acob = acob or ACoBConfig(actor_lr=1e-3, critic_lr=1e-3, il_lr=2e-3)
    obs, target = _problem(cfg, sc)
    n = sc.num_states
    key = jax.random.key(sc.seed)
    graphs, il = init_il(cfg, acob, key)
    learner = make_learner(graphs, acob)
    demos = target.copy()
    demos[..., 0] += sc.demo_offset
    t0 = time.time()
    for i in range(sc.il_steps):  # Stage I: full-parameter flow-matching imitation
        il, m = learner.il_step(il, ILBatch(obs=obs, actions=jnp.asarray(demos)), jax.random.fold_in(key, i))
    log(f"stage I: {sc.il_steps} steps, flow-matching loss {float(m['il_loss']):.4f} ({time.time() - t0:.1f}s)")
    ctx, feat = policy.encode(graphs, il.params["prefix"], obs)  # the actor's contexts, computed once
    state = init_acob(graphs, il, acob, jax.random.fold_in(key, 10**6))
    rng = np.random.default_rng(sc.seed + 1)

    def policy_error(lora, seed):
        noise = jax.random.normal(jax.random.key(seed), target.shape)
        a = np.asarray(learner.sample(lora, state.expert, ctx, noise))
        return np.max(np.abs(a - target), axis=(1, 2))

    err1 = policy_error(state.lora, 7)
    replay, corrections = [], []

    def act(idx, step):
        """One online decision per state index: propose, maybe intervene, commit."""
        sub = jax.tree.map(lambda c: c[:, idx] if c.ndim == 5 else c[idx], ctx)
        noise = jax.random.normal(jax.random.fold_in(key, 2 * 10**6 + step), (len(idx),) + target.shape[1:])
        prop = np.asarray(learner.sample(state.lora, state.expert, sub, noise))
        miss = np.max(np.abs(prop - target[idx]), axis=(1, 2)) > sc.tolerance
        exe = np.where(miss[:, None, None], target[idx], prop)
        for j, s in enumerate(idx):
            tr = (s, prop[j], exe[j], float(miss[j]))
            replay.append(tr)
            if miss[j]:
                corrections.append(tr)
        return miss

    def batch_from(trs):
        s = np.array([t[0] for t in trs])
        sub = jax.tree.map(lambda c: c[:, s] if c.ndim == 5 else c[s], ctx)
        b = len(trs)
        a_prop, a_exec = np.stack([t[1] for t in trs]), np.stack([t[2] for t in trs])
        intervened = np.asarray([t[3] for t in trs], np.float32)
        return Transition(
            ctx=sub,
            ctx_next=sub,
            feat=feat[s],
            state=obs.state[s],
            feat_next=feat[s],
            state_next=obs.state[s],
            a_prop=jnp.asarray(a_prop),
            a_exec=jnp.asarray(a_exec),
            intervened=jnp.asarray(intervened),
            c=jnp.asarray(
                correction_flags_of(
                    a_exec,
                    a_prop,
                    intervened,
                    dims=cfg.critic_dims(),
                    steps=cfg.critic_steps(),
                    eps=acob.correction_eps,
                )
            ),
            # Executed chunks always succeed here (the operator fixes misses); reward on the last step.
            rewards=jnp.zeros((b, 3)).at[:, -1].set(1.0),
            done=jnp.ones(b),
            rl_mask=jnp.ones(b),
            success=jnp.ones(b) - jnp.asarray(intervened),
        )

    def sample_batch():
        half = sc.batch // 2
        r = [replay[i] for i in rng.integers(0, len(replay), half)]
        c = [corrections[i] for i in rng.integers(0, len(corrections), half)] if corrections else r
        return batch_from(r + c)

    interventions, step = 0, 0
    while len(replay) < sc.batch or len(corrections) < sc.batch:  # Algorithm 1: |R| >= B and |C| >= B
        interventions += int(act(rng.integers(0, n, 8), step).sum())
        step += 1
    t0 = time.time()
    for i in range(sc.warmup_steps):
        state, m = learner.critic_warmup(state, sample_batch(), jax.random.fold_in(key, 3 * 10**6 + i))
    hist = []
    for i in range(sc.cycles):
        interventions += int(act(rng.integers(0, n, sc.episodes_per_cycle), step).sum())
        step += 1
        state, m = learner.cta_cycle(state, sample_batch(), jax.random.fold_in(key, 4 * 10**6 + i))
        if (i + 1) % max(sc.cycles // 4, 1) == 0:
            e = policy_error(state.lora, 8)
            hist.append(float(np.mean(e <= sc.tolerance)))
            log(
                f"stage II: cycle {i + 1}/{sc.cycles}  success {hist[-1]:.2f}  rank {float(m['rank_loss']):.4f}  "
                f"bc {float(m['bc_loss']):.3f}  rel {float(m['rel_loss']):.3f}  dA>0 "
                f"{float(m['delta_adv_positive']):.2f}"
            )
    err2 = policy_error(state.lora, 9)
    return {
        "stage1_success": float(np.mean(err1 <= sc.tolerance)),
        "stage2_success": float(np.mean(err2 <= sc.tolerance)),
        "stage1_max_error": float(np.mean(err1)),
        "stage2_max_error": float(np.mean(err2)),
        "interventions": interventions,
        "decisions": len(replay),
        "stage2_seconds": time.time() - t0,
        "success_history": hist,
    }
