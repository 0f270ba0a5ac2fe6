"""Compute benchmarks of the learner at a given preset (device-resident data, no I/O).

FLOPs are XLA's own cost analysis of the compiled update (``compiled.cost_analysis()``),
so MFU = flops * calls/s / the card's dense bf16 peak (``PEAK_BF16_TFLOPS``).

    python -m experiments.bench_learner --preset=pi05 --batch=32 --horizon=10 --modes=acob_stream,no_kv_cache

The actor's benchmark (``bench_actor``, which times policy publication too) is in stream/bench.py.
"""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp

from acob.config import ACoBConfig, get_preset
from acob.critic import correction_flags_of
from acob.learner import make_learner
from acob.profiling import profile_calls
from acob.state import critic_feature_dim, init_acob, init_il, rebuild
from acob.types import Observation, Transition
from acob.vla import Context

__all__ = ["PEAK_BF16_TFLOPS", "peak_tflops", "random_obs", "bench_learner", "VARIANT_TOKENS", "variant_configs"]

# How a cycle is built, as "+"-joined tokens over the plain build ("base": every switch off, the
# build before issue 15); "default" is the configs' defaults. E.g. "fused+shared+cudnn".
VARIANT_TOKENS = {
    "fused": ({"fuse_projections": True}, {}),
    "shared": ({}, {"share_bootstrap_decode": True}),
    "paired": ({}, {"pair_reference_decode": True}),
    "xla_attention": ({"attention_impl": "xla"}, {}),
    "cudnn": ({"attention_impl": "cudnn"}, {}),
    "unroll_layers": ({"layer_unroll": "depth"}, {}),
    "unroll_steps": ({"decode_unroll": "steps"}, {}),
}
_BASE = (
    {"fuse_projections": False, "attention_impl": "einsum", "decode_unroll": 1, "layer_unroll": 1},
    {"share_bootstrap_decode": False, "pair_reference_decode": False},
)


def variant_configs(name: str, cfg, acob):
    """(ModelConfig, ACoBConfig) of a variant name (see ``VARIANT_TOKENS``)."""
    if name == "default":
        return cfg, acob
    m, a = dict(_BASE[0]), dict(_BASE[1])
    for tok in name.split("+"):
        if tok == "base":
            continue
        if tok not in VARIANT_TOKENS:
            raise ValueError(
                f"unknown variant token {tok!r} in {name!r}; use 'default', 'base' or {'+'.join(VARIANT_TOKENS)}"
            )
        m.update(VARIANT_TOKENS[tok][0])
        a.update(VARIANT_TOKENS[tok][1])
    m = {
        k: {"depth": cfg.depth, "steps": cfg.num_sample_steps}.get(v, v)
        if isinstance(v, str) and k.endswith("unroll")
        else v
        for k, v in m.items()
    }
    return cfg.replace(**m), acob.replace(**a)


# Dense bf16 tensor-core peaks (no sparsity), TFLOP/s.
PEAK_BF16_TFLOPS = {"H100": 989.4, "H200": 989.4, "A100": 312.0, "A800": 312.0, "L40S": 362.0}


def peak_tflops(device_kind: str) -> float | None:
    for name, peak in PEAK_BF16_TFLOPS.items():
        if name in device_kind:
            return peak
    return None


def _compile(jitted, *args):
    """-> (compiled executable, XLA-counted FLOPs per call); one compile serves both."""
    compiled = jitted.lower(*args).compile()
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        flops = float(cost.get("flops", float("nan")))
    except Exception:  # some backends do not report costs
        flops = float("nan")
    return compiled, flops


def expert_forward_flops(cfg, batch: int, prefix_tokens: int) -> float:
    """Matmul FLOPs of one action-expert forward (all H tokens, every layer, LoRA and adaRMS included)."""
    w, m, h = cfg.expert_width, cfg.expert_mlp_dim, cfg.horizon
    q, kv = cfg.num_heads * cfg.head_dim, cfg.num_kv_heads * cfg.head_dim
    dense = w * q + 2 * w * kv + q * w + 3 * w * m
    lora = cfg.lora_rank * ((w + q) + 2 * (w + kv) + (q + w) + 2 * (w + m) + (m + w))
    attn = 2 * h * (prefix_tokens + h) * q  # scores and the weighted sum
    per_layer = 2 * h * (dense + lora) + 2 * attn + 2 * 2 * w * 3 * w  # + two adaRMS modulations
    io = 2 * h * 2 * w * cfg.action_dim + 2 * 2 * w * w + 2 * w * 2 * w
    return float(batch * (cfg.depth * per_layer + io))


def prefix_forward_flops(cfg, batch: int, use_images: bool) -> float:
    """Matmul FLOPs of one prefix encoding (vision tower on every camera slot + the transformer)."""
    t = cfg.prefix_len(use_images)
    q, kv = cfg.num_heads * cfg.head_dim, cfg.num_kv_heads * cfg.head_dim
    w, m = cfg.width, cfg.mlp_dim
    llm = cfg.depth * (2 * t * (w * q + 2 * w * kv + q * w + 3 * w * m) + 2 * 2 * t * t * q)
    vis = 0.0
    if use_images:
        n, vw, vm = cfg.tokens_per_image, cfg.vision_width, cfg.vision_mlp_dim
        vis = cfg.num_cameras * (
            cfg.vision_depth * (2 * n * (4 * vw * vw + 2 * vw * vm) + 2 * 2 * n * n * vw)
            + 2 * n * (cfg.patch_size**2 * 3 * vw + vw * w)
        )
    return float(batch * (llm + vis))


def analytic_flops(
    cfg, batch: int, *, use_images: bool, recompute_prefix: bool, shared_bootstrap: bool = False, n_critic: int = 2
) -> dict:
    """FLOPs of a CTA cycle and of one actor update, counting the decodes each makes.

    critic update: 1 decode (bootstrap at z_{t+1}); actor update: decode theta with backprop
    (forward + 2x backward, + 1 forward recomputed under remat), decode reference, BC forward
    and backward. CTA cycle = N_c critic updates (one shared bootstrap decode with
    ``shared_bootstrap``) + 1 actor update. Critic MLPs are negligible. A paired theta/reference
    decode does the same useful work and is counted the same.
    With prefix recomputation a cycle encodes its two distinct context sets (z_{t+1} for the
    critic updates, z_t for the actor): identical encodes inside one jitted cycle are shared by
    XLA, so they are counted once (the conservative count).
    """
    t = cfg.prefix_len(use_images)
    f = expert_forward_flops(cfg, batch, t)
    n = cfg.num_sample_steps
    bwd = 2.0 + (1.0 if cfg.remat else 0.0)
    critic = n * f * (1 if shared_bootstrap else n_critic)
    actor = n * f * (1 + bwd) + n * f + f * (1 + 2)
    p = prefix_forward_flops(cfg, batch, use_images) if recompute_prefix else 0.0
    return {"cta": critic + actor + 2 * p, "actor": actor + p}


def _peak_memory() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def random_obs(cfg, b, key, use_images, n_valid_cams=None):
    """A random batch of ``b`` observations shaped for ``cfg`` (images or the privileged vector)."""
    k1, k2 = jax.random.split(key)
    obs = Observation(
        tokens=jnp.full((b, cfg.max_text_tokens), 5, jnp.int32),
        token_mask=jnp.arange(cfg.max_text_tokens)[None].repeat(b, 0) < cfg.max_text_tokens,
        state=jax.random.uniform(k1, (b, cfg.state_dim), minval=-1, maxval=1),
    )
    if use_images:
        n = cfg.num_cameras if n_valid_cams is None else n_valid_cams
        return obs.replace(
            images=jax.random.uniform(
                k2, (b, cfg.num_cameras, cfg.image_size, cfg.image_size, 3), minval=-1, maxval=1
            ).astype(jnp.dtype(cfg.dtype)),
            image_mask=jnp.arange(cfg.num_cameras)[None].repeat(b, 0) < n,
        )
    return obs.replace(privileged=jax.random.normal(k2, (b, cfg.privileged_dim)))


def _batch(cfg, b, key, *, use_images, with_obs):
    ks = jax.random.split(key, 8)
    t = cfg.prefix_len(use_images)
    dt = jnp.dtype(cfg.dtype)
    shape = (cfg.depth, b, t, cfg.num_kv_heads, cfg.head_dim)
    act = (b, cfg.horizon, cfg.action_dim)
    fdim = critic_feature_dim(cfg, use_images)
    a_exec, a_prop = jax.random.normal(ks[6], act) * 0.5, jax.random.normal(ks[7], act) * 0.5
    intervened = (jnp.arange(b) % 2).astype(jnp.float32)
    fields = dict(
        feat=jax.random.normal(ks[2], (b, fdim)),
        state=jax.random.uniform(ks[3], (b, cfg.state_dim)),
        feat_next=jax.random.normal(ks[4], (b, fdim)),
        state_next=jax.random.uniform(ks[5], (b, cfg.state_dim)),
        a_exec=a_exec,
        a_prop=a_prop,
        intervened=intervened,
        rewards=jnp.zeros((b, 3)),
        done=jnp.zeros((b,)),
        rl_mask=jnp.ones((b,)),
        success=(jnp.arange(b) % 3 == 0).astype(jnp.float32),
        c=jnp.asarray(
            correction_flags_of(
                a_exec,
                a_prop,
                intervened,
                dims=cfg.critic_dims(),
                steps=cfg.critic_steps(),
                eps=ACoBConfig().correction_eps,
            )
        ),
    )
    if with_obs:
        return Transition(
            **fields, obs=random_obs(cfg, b, ks[0], use_images), obs_next=random_obs(cfg, b, ks[1], use_images)
        )
    mask = jnp.ones((b, t), bool)
    for name, k in (("ctx", ks[0]), ("ctx_next", ks[1])):
        kk, kv = jax.random.split(k)
        fields[name] = Context(k=jax.random.normal(kk, shape, dt), v=jax.random.normal(kv, shape, dt), mask=mask)
    return Transition(**fields)


def _time(fn, state, batch, iters, key):
    """Runs ``fn`` iters times (donating state); returns (state, per-call seconds)."""
    state, m = fn(state, batch, key)  # compile + warm-up
    jax.block_until_ready(m)
    times = []
    for i in range(iters):
        t0 = time.perf_counter()
        state, m = fn(state, batch, jax.random.fold_in(key, i))
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    return state, times


def bench_learner(
    preset: str,
    *,
    batch: int,
    horizon: int,
    modes,
    iters: int = 10,
    use_images: bool = True,
    num_cameras: int = 2,
    seed: int = 0,
    remat: bool | None = None,
    variants=("default",),
    profile=False,
) -> list[dict]:
    """One row per (variant, mode): CTA cycles/s, actor-update time, FLOPs, MFU, memory, and with
    ``profile`` (True, or the variant names to profile) a kernel summary of three traced cycles
    (``acob.profiling``). A variant that fails to build or compile (a kernel this device lacks)
    gives a row with its ``error`` and the others still run."""
    overrides = {"horizon": horizon, "num_cameras": num_cameras}
    if remat is not None:
        overrides["remat"] = remat
    base_cfg = get_preset(preset, **overrides)
    for variant in variants:  # a bad name fails before anything is allocated
        variant_configs(variant, base_cfg, ACoBConfig())
    key = jax.random.key(seed)
    graphs0, il = init_il(base_cfg, ACoBConfig(), key, use_images=use_images, with_optimizer=False)
    kind = jax.devices()[0].device_kind
    peak = peak_tflops(kind)
    results = []
    for variant in variants:
        cfg, acob = variant_configs(variant, base_cfg, ACoBConfig())
        graphs = rebuild(graphs0, cfg)
        learner = make_learner(graphs, acob)
        traced = profile is True or (not isinstance(profile, bool) and variant in profile)
        for mode in modes:
            try:
                row = _bench_one(
                    learner,
                    graphs,
                    il,
                    cfg,
                    acob,
                    mode,
                    batch=batch,
                    use_images=use_images,
                    iters=iters,
                    key=key,
                    traced=traced,
                )
            except Exception as e:  # noqa: BLE001 - reported in the row; the other variants still run
                row = {"variant": variant, "mode": mode, "error": f"{type(e).__name__}: {str(e)[:2000]}"}
            row.update({"variant": variant, "preset": preset, "device": kind})
            if peak and "achieved_tflops" in row:
                row["mfu"] = row["achieved_tflops"] / peak
                row["actor_mfu"] = row["actor_achieved_tflops"] / peak
            results.append(row)
    return results


def _bench_one(learner, graphs, il, cfg, acob, mode, *, batch, use_images, iters, key, traced) -> dict:
    if mode not in ("acob_stream", "no_kv_cache"):
        raise ValueError(f"bench_learner modes are acob_stream and no_kv_cache, got {mode!r}")
    recompute = mode == "no_kv_cache"
    state = init_acob(graphs, il, acob, jax.random.fold_in(key, 1), keep_prefix=recompute)
    data = _batch(cfg, batch, jax.random.fold_in(key, 2), use_images=use_images, with_obs=recompute)
    t0 = time.perf_counter()
    cta, xla_cta = _compile(learner.cta_cycle, state, data, key)
    actor, xla_actor = _compile(learner.actor_update, state, data, key)
    counted = analytic_flops(
        cfg,
        batch,
        use_images=use_images,
        recompute_prefix=recompute,
        shared_bootstrap=acob.share_bootstrap_decode,
        n_critic=acob.critic_updates,
    )
    cta_flops, actor_flops = counted["cta"], counted["actor"]
    compile_s = time.perf_counter() - t0
    state, cta_t = _time(cta, state, data, iters, key)
    state, actor_t = _time(actor, state, data, iters, key)
    row = {
        "mode": mode,
        "batch": batch,
        "horizon": cfg.horizon,
        "prefix_tokens": cfg.prefix_len(use_images),
        "cta_per_s": 1.0 / statistics.fmean(cta_t),
        "latency_mean_s": statistics.fmean(cta_t),
        "latency_median_s": statistics.median(cta_t),
        "cta_tflop": cta_flops / 1e12,
        "achieved_tflops": cta_flops / statistics.median(cta_t) / 1e12,
        "actor_update_s": statistics.median(actor_t),
        "actor_achieved_tflops": actor_flops / statistics.median(actor_t) / 1e12,
        "peak_device_memory_bytes": _peak_memory(),
        "remat": cfg.remat,
        "flops_source": "analytic matmul count (acob.bench.analytic_flops)",
        "xla_cost_analysis_tflop": xla_cta / 1e12,  # XLA counts a scan body once, not per trip
        "compile_s": compile_s,
    }
    if traced:
        cell = [state]

        def one_cycle():
            cell[0], m = cta(cell[0], data, key)
            return m

        row["profile"] = profile_calls(one_cycle, iters=3)
    return row
