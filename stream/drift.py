"""How far each ingredient of the Stage-II objective moves the policy from Stage I, offline.

A run's stored experience (its R and C: preloaded demonstrations, then the robot's episodes
with their corrections) is replayed through the learner from the run's own Stage-I state,
once per variant of the objective: the critic's warm-up (N_w cycles of the run), then
``cycles`` CTA cycles at the run's B. After them the policy's drift is the mean absolute
difference between its chunk and the Stage-I (reference) chunk decoded with the same fixed
noise, over the executed steps and active dims (model units), at ``states`` demonstration
states and ``states`` online states; the gripper/hand dims (those outside L_ref's P_b) are
reported apart, because the reference term does not hold them. ``noise_floor`` is the same
difference between two noise draws of Stage I itself.

    python -m experiments.stage2_drift --run=runs/rsi

Nothing of the run is written: its store is opened read-only and no policy is published.
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from acob.learner import make_learner
from acob.state import init_acob
from stream.access import Sampler, retrieve
from stream.buffers import ExperienceLog, ReplayBuffer
from stream.context_store import ContextStore
from stream.launch import load_run
from stream.layout import RunLayout
from stream.learner_loop import to_device_batch
from stream.task_io import preloaded_episodes

__all__ = ["VARIANTS", "Variant", "drift_table", "replayed_policies"]


@dataclasses.dataclass(frozen=True)
class Variant:
    """One row: the learner config's overrides, the data its batches come from, and which rows
    BC imitates (the critic always reads every row)."""

    overrides: dict
    data: str = "all"  # "all": R + C as the learner samples them; "demos": the preloaded episodes only
    # "halves": B/2 from each of R and C (Algorithm 1); "uniform": all B from R, where corrections
    # appear at the rate the operator made them.
    sampling: str = "halves"
    # Rows BC may imitate beyond the learner's own mask: "all"; "own", those without a correction
    # (the policy's own and the demonstrations' executions); "corrections", corrected rows only.
    bc_on: str = "all"


VARIANTS: dict[str, Variant] = {
    "bc_demos": Variant({"actor_weights": (1.0, 0.0, 0.0)}, data="demos"),
    "bc": Variant({"actor_weights": (1.0, 0.0, 0.0)}),
    "bc_ref": Variant({"actor_weights": (0.5, 0.0, 0.5)}),
    "rel_only": Variant({"actor_weights": (0.0, 1.0, 0.0), "rel_scale": "fixed"}),  # Eq. 12 as written
    "rel_only_spread": Variant({"actor_weights": (0.0, 1.0, 0.0), "rel_scale": "advantage_spread"}),
    "full": Variant({}),  # the run's own objective
    "full_fixed": Variant({"rel_scale": "fixed", "rel_ramp_cycles": 0}),  # Eq. 12 as written, no ramp
    # Which rows BC imitates (ACoBConfig.bc_rows and the data behind it).
    "bc_batch": Variant({"actor_weights": (1.0, 0.0, 0.0), "bc_rows": "batch"}),
    "bc_replay": Variant({"actor_weights": (1.0, 0.0, 0.0), "bc_rows": "replay"}),
    "bc_uniform": Variant({"actor_weights": (1.0, 0.0, 0.0), "bc_rows": "batch"}, sampling="uniform"),
    "bc_own": Variant({"actor_weights": (1.0, 0.0, 0.0), "bc_rows": "batch"}, sampling="uniform", bc_on="own"),
    "bc_corrections": Variant({"actor_weights": (1.0, 0.0, 0.0), "bc_rows": "batch"}, bc_on="corrections"),
    "full_batch": Variant({"bc_rows": "batch"}),
    "full_replay": Variant({"bc_rows": "replay"}),
}


class _Uniform(Sampler):
    """All B rows from R (window-free), so corrections come at the rate R holds them."""

    def sample(self) -> np.ndarray:
        with self.replay.lock:
            n = self.replay.size
        with self._lock:
            return self.rng.integers(0, n, self.batch)

    def from_c(self) -> np.ndarray:
        return np.zeros(self.batch, np.float32)


def _bc_only_on(host, bc_on: str):
    """The batch with BC's mask max(success, c) (Eq. 13) cut to ``bc_on``'s rows, via its labels:
    "own" drops corrected rows from BC (and from the ranking: a BC-only variant has no critic
    in its actor loss), "corrections" keeps BC to them."""
    if bc_on == "own":
        return host.replace(success=host.success * (host.c < 0.5), c=host.c * 0.0)
    if bc_on == "corrections":
        return host.replace(success=host.success * 0.0)
    return host


def _stage2_dir(run: str) -> str:
    """The stream directory of an experiments.train run (or a stream run directory itself)."""
    inner = os.path.join(run, "stream")
    return inner if os.path.exists(RunLayout(inner).run_json) else run


def drift_table(
    run: str, *, cycles: int = 600, states: int = 256, variants: list[str] | None = None, seed: int = 0, log=print
) -> dict:
    """{variant: {drift_demo, drift_online, arm_*, gripper_*, arm_step_* (mean |a| over the arm's
    dims: the variant's, and arm_step_ref_* Stage I's with the same noise), seconds}} plus
    ``noise_floor`` (the same figures for two noise draws of Stage I) and ``setup``."""
    names = list(variants or VARIANTS)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown drift variants {unknown}; choose from {sorted(VARIANTS)}")
    sdir = _stage2_dir(run)
    r = load_run(sdir)
    cfg, sc = r.cfg, r.stream
    store = ContextStore.open(RunLayout(sdir).contexts, writable=False)
    demos, everything = _buffers(sdir, r)
    if demos.size == 0 or everything.size == demos.size:
        raise ValueError(
            f"{sdir}: drift needs preloaded demonstrations and online episodes; it has {demos.size} "
            f"demonstration and {everything.size - demos.size} online transitions"
        )
    rng = np.random.default_rng(seed)
    probe = {
        "demo": rng.choice(demos.size, min(states, demos.size), replace=False),
        "online": demos.size
        + rng.choice(everything.size - demos.size, min(states, everything.size - demos.size), replace=False),
    }
    dtype = jnp.dtype(cfg.dtype)
    probes = {
        k: to_device_batch(retrieve(everything, idx, store, r.codec, need_current=True), dtype)
        for k, idx in probe.items()
    }
    steps = cfg.critic_steps()
    active = np.asarray(cfg.critic_dims())
    body = np.asarray(cfg.body_dims_mask())
    grip = np.array([d for d in active if not body[d]], int)
    arm = np.array([d for d in active if body[d]], int)

    def measure(sample, lora, lora_ref, expert, key) -> dict:
        out = {}
        for k, b in probes.items():
            eps = jax.random.normal(jax.random.fold_in(key, len(k)), b.a_exec.shape, jnp.float32)
            eps_ref = eps if lora is not None else jax.random.normal(jax.random.fold_in(key, 99), eps.shape)
            a = np.asarray(sample(lora_ref if lora is None else lora, expert, b.ctx, eps))[:, :steps]
            a_ref = np.asarray(sample(lora_ref, expert, b.ctx, eps_ref))[:, :steps]
            d = np.abs(a - a_ref)
            out[f"drift_{k}"] = float(d[..., active].mean())
            out[f"arm_{k}"] = float(d[..., arm].mean()) if arm.size else None
            out[f"gripper_{k}"] = float(d[..., grip].mean()) if grip.size else None
            # The arm's step size, signless: Stage II was seen to shrink the executed steps
            # (docs/results.md), which |a - a_ref| cannot tell from a change of direction.
            out[f"arm_step_{k}"] = float(np.abs(a[..., arm]).mean()) if arm.size else None
            out[f"arm_step_ref_{k}"] = float(np.abs(a_ref[..., arm]).mean()) if arm.size else None
        return out

    base = init_acob(r.graphs, r.il, r.acob, jax.random.key(r.spec["seed"] + 1))
    key = jax.random.key(seed + 1)
    learner0 = make_learner(r.graphs, r.acob, donate=False)
    table = {
        "noise_floor": measure(learner0.sample, None, base.lora_ref, base.expert, key),
        "setup": {
            "run": run,
            "cycles": cycles,
            "warmup": sc.warmup_steps,
            "batch": sc.batch,
            "states": states,
            "demo_transitions": demos.size,
            "online_transitions": everything.size - demos.size,
            "corrections": int(len(everything.corrections) - len(demos.corrections)),
            "acob": {
                k: getattr(r.acob, k)
                for k in ("actor_weights", "rel_margin", "rel_kappa", "rel_scale", "rel_ramp_cycles")
            },
        },
    }
    for name, state, m, seconds in _replay(r, demos, everything, store, base, names, cycles, seed):
        row = measure(learner0.sample, state.lora, state.lora_ref, state.expert, key)
        row["seconds"] = seconds
        row.update({f"last_{x}": float(m[x]) for x in ("bc_loss", "rel_loss", "ref_loss", "td_loss") if x in m})
        table[name] = row
        log(
            f"drift {name:>16}: demo {row['drift_demo']:.4f} online {row['drift_online']:.4f} "
            f"gripper {row['gripper_demo']} / {row['gripper_online']} ({row['seconds']:.0f} s)"
        )
    return table


def _replay(r, demos, everything, store, base, names, cycles: int, seed: int, actor_lr: float | None = None):
    """Yields (name, final learner state, last metrics, seconds) of each variant, each from the
    same Stage-II start ``base``: the run's critic warm-up, then ``cycles`` CTA cycles (at
    ``actor_lr`` instead of the run's rate where given)."""
    sc, dtype = r.stream, jnp.dtype(r.cfg.dtype)
    for name in names:
        v = VARIANTS[name]
        acob = r.acob.replace(**v.overrides, **({} if actor_lr is None else {"actor_lr": float(actor_lr)}))
        buf = demos if v.data == "demos" else everything
        sampler = (_Uniform if v.sampling == "uniform" else Sampler)(
            buf, sc.batch, None, np.random.default_rng(seed + 7)
        )
        learner = make_learner(r.graphs, acob)
        state = jax.tree.map(jnp.array, base)
        t0 = time.perf_counter()

        def batch(need, buf=buf, sampler=sampler, bc_on=v.bc_on):
            host = retrieve(buf, sampler.sample(), store, r.codec, need_current=need, from_c=sampler.from_c())
            return to_device_batch(_bc_only_on(host, bc_on), dtype)

        k = jax.random.key(seed + 2)
        for i in range(sc.warmup_steps):
            state, _ = learner.critic_warmup(state, batch(False), jax.random.fold_in(k, i))
        m = {}
        for i in range(cycles):
            state, m = learner.cta_cycle(state, batch(True), jax.random.fold_in(k, sc.warmup_steps + i))
        yield name, state, m, time.perf_counter() - t0


def replayed_policies(
    run: str, *, cycles: int = 600, variants: list[str], seed: int = 0, actor_lr: float | None = None
):
    """Yields (name, LoRA, last metrics) of each variant's policy after replaying the run's stored
    experience (as ``drift_table`` does, from the same start), for evaluation in the run's env;
    ``actor_lr``: every variant's LoRA rate (default: the run's)."""
    unknown = [n for n in variants if n not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown replay variants {unknown}; choose from {sorted(VARIANTS)}")
    sdir = _stage2_dir(run)
    r = load_run(sdir)
    store = ContextStore.open(RunLayout(sdir).contexts, writable=False)
    demos, everything = _buffers(sdir, r)
    base = init_acob(r.graphs, r.il, r.acob, jax.random.key(r.spec["seed"] + 1))
    for name, state, m, _ in _replay(r, demos, everything, store, base, variants, cycles, seed, actor_lr):
        yield name, jax.device_get(state.lora), {k: float(v) for k, v in m.items()}


def _buffers(sdir: str, r):
    """(the preloaded demonstrations, everything) of a run as two replay buffers."""
    log_r = ExperienceLog(sdir)
    n_pre = preloaded_episodes(sdir)
    everything, demos = ReplayBuffer(r.acob.gamma), ReplayBuffer(r.acob.gamma)
    for k, i in enumerate(log_r.indices()):
        ep = log_r.read(i)
        everything.add(ep)
        if k < n_pre:
            demos.add(ep)
    return demos, everything
