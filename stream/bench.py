"""Learner-throughput benchmark of the system modes (Section IV-C), on one machine, side by side;
and the actor's latency benchmark (prefix encoding, sampling, policy refresh through the publisher).

A run directory is filled once with synthetic episodes whose contexts are real
prefix encodings (random observations through the preset's prefix), then each
mode runs the same learner for the same wall time from a fresh learner state.

    python -m experiments.bench_stream --preset=small --modes=acob_stream,no_kv_cache --minutes=1
    python -m experiments.bench_actor --preset=pi05
"""

from __future__ import annotations

import dataclasses
import os
import resource
import shutil
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from acob import policy
from acob.bench import random_obs, variant_configs
from acob.config import ACoBConfig, get_preset
from acob.learner import make_learner
from acob.lora import from_pure, to_pure
from acob.profiling import profile_calls
from acob.state import init_acob, init_il, rebuild
from acob.tokenizer import ByteTokenizer
from acob.types import Observation
from stream.buffers import EpisodeSteps, ExperienceLog, commit_episode, open_writer
from stream.launch import init_run, load_run
from stream.layout import RunLayout
from stream.learner_loop import StreamConfig, run_learner
from stream.policy import FileTransport, PolicyPublisher, PolicySubscriber, make_placer

__all__ = ["fill_synthetic", "bench_modes", "bench_actor", "bench_refresh"]


def fill_synthetic(run_dir: str, *, episodes: int, steps: int, correction_rate: float = 0.4, seed: int = 0) -> int:
    """Commits ``episodes`` episodes of ``steps`` decisions with real prefix contexts; returns transitions."""
    r = load_run(run_dir)
    spec, cfg, acob, graphs, il, codec = r.spec, r.cfg, r.acob, r.graphs, r.il, r.codec
    encode, _, _ = policy.jit_policy(graphs)
    log = ExperienceLog(run_dir)
    store = open_writer(RunLayout(run_dir).contexts, log)
    rng = np.random.default_rng(seed)
    ids, mask = ByteTokenizer(cfg.max_text_tokens).encode("insert")
    n = steps + 1
    total = 0
    try:
        for _ in range(episodes):
            obs = Observation(
                tokens=np.repeat(ids[None], n, 0),
                token_mask=np.repeat(mask[None], n, 0),
                state=rng.uniform(-1, 1, (n, cfg.state_dim)).astype(np.float32),
            )
            if spec["use_images"]:
                shape = (n, cfg.num_cameras, cfg.image_size, cfg.image_size, 3)
                obs = obs.replace(
                    images=rng.uniform(-1, 1, shape).astype(np.float32), image_mask=np.ones((n, cfg.num_cameras), bool)
                )
            else:
                obs = obs.replace(privileged=rng.normal(size=(n, cfg.privileged_dim)).astype(np.float32))
            ctx, feat = encode(il.params["prefix"], jax.tree.map(jnp.asarray, obs))
            a_prop = rng.uniform(-1, 1, (steps, cfg.horizon, cfg.action_dim)).astype(np.float32)
            corrected = rng.uniform(size=steps) < correction_rate
            a_exec = a_prop + corrected[:, None, None] * rng.normal(0, 0.3, a_prop.shape).astype(np.float32)
            commit_episode(
                log,
                store,
                codec,
                contexts=(np.asarray(ctx.k), np.asarray(ctx.v), np.asarray(ctx.mask)),
                steps=EpisodeSteps(
                    a_exec=a_exec,
                    a_prop=a_prop,
                    intervened=corrected.astype(np.float32),
                    rewards=np.zeros((steps, 3), np.float32),
                    done=(np.arange(steps) == steps - 1).astype(np.float32),
                ),
                observations={"feat": np.asarray(feat), "state": obs.state},
                success=bool(rng.uniform() < 0.5),
                critic_dims=cfg.critic_dims(),
                critic_steps=cfg.critic_steps(),
                eps=acob.correction_eps,
                extra_obs=obs,
            )
            total += steps
    finally:
        store.close()
    return total


def bench_modes(
    preset: str,
    modes,
    *,
    minutes: float,
    batch: int = 32,
    episodes: int = 32,
    steps: int = 32,
    use_images: bool = False,
    run_dir: str | None = None,
    log=print,
    seed: int = 0,
) -> list[dict]:
    own = run_dir is None
    run_dir = run_dir or tempfile.mkdtemp(prefix="bench_stream_")
    try:
        init_run(
            run_dir,
            preset=preset,
            env_factory="none",
            use_images=use_images,
            seed=seed,
            stream=StreamConfig(batch=batch, warmup_steps=1, n_pub=10, checkpoint_every=10**9),
        )
        if not ExperienceLog(run_dir).indices():
            n = fill_synthetic(run_dir, episodes=episodes, steps=steps, seed=seed)
            log(f"bench: filled {n} transitions")
        r = load_run(run_dir)
        acob, sc, graphs, il, codec = r.acob, r.stream, r.graphs, r.il, r.codec
        learner = make_learner(graphs, acob)  # one compile cache shared by every mode
        results = []
        for mode in modes:
            for sub in (RunLayout(run_dir).checkpoints, RunLayout(run_dir).policy):  # the same fresh start each
                shutil.rmtree(sub, ignore_errors=True)
            msc = dataclasses.replace(sc, mode=mode)
            out = run_learner(
                run_dir,
                graphs,
                acob,
                msc,
                codec,
                lambda mode=mode: init_acob(
                    graphs, il, acob, jax.random.key(seed + 1), keep_prefix=mode == "no_kv_cache"
                ),
                max_seconds=minutes * 60.0,
                log=log,
                learner=learner,
            )
            out.pop("state", None)
            out["device"] = str(jax.devices()[0].device_kind)
            out["bytes_read_per_cycle"] = out["bytes_read"] / max(out["cta_cycles"], 1)
            # Peak resident host memory of this process so far (Linux reports KiB).
            out["host_peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
            out["preset"], out["batch"] = preset, batch
            results.append(out)
            log(f"bench: {mode} done")
        return results
    finally:
        if own:
            shutil.rmtree(run_dir, ignore_errors=True)


def _percentiles(xs):
    xs = np.asarray(xs)
    return {"p50_ms": float(np.percentile(xs, 50) * 1e3), "p99_ms": float(np.percentile(xs, 99) * 1e3)}


def bench_actor(
    preset: str, *, cameras=(2, 3), iters: int = 50, seed: int = 0, variants=("default",), profile: bool = False
) -> dict:
    """Latency of prefix encoding and of N-step sampling for one observation (per decode build in
    ``variants``, see ``acob.bench.variant_configs``), and of a policy refresh."""
    out = {"preset": preset, "device": jax.devices()[0].device_kind}
    key = jax.random.key(seed)
    for variant in variants:  # a bad name fails before anything is allocated
        variant_configs(variant, get_preset(preset), ACoBConfig())
    for n_cams in cameras:
        cfg0 = get_preset(preset, num_cameras=n_cams)
        graphs0, il = init_il(cfg0, ACoBConfig(), key, use_images=True, with_optimizer=False)
        for variant in variants:
            name = f"cams{n_cams}" if variants == ("default",) else f"cams{n_cams}/{variant}"
            try:
                out[name] = _time_inference(graphs0, il, cfg0, variant, key, iters, profile)
            except Exception as e:  # noqa: BLE001 - a kernel this device lacks: reported, the rest still run
                out[name] = {"variant": variant, "error": f"{type(e).__name__}: {str(e)[:2000]}"}
    out.update(bench_refresh(il, cfg0))
    return out


def _time_inference(graphs0, il, cfg0, variant, key, iters, profile) -> dict:
    prefix, expert, lora = il.params["prefix"], il.params["expert"], il.lora["expert"]
    cfg, _ = variant_configs(variant, cfg0, ACoBConfig())
    graphs = rebuild(graphs0, cfg)
    encode_both, sample_expert, _ = policy.jit_policy(graphs)

    def encode(p, o):
        return encode_both(p, o)[0]

    obs = random_obs(cfg, 1, key, True)
    noise = policy.noise(graphs, key, 1)
    ctx = jax.block_until_ready(encode(prefix, obs))
    jax.block_until_ready(sample_expert(expert, lora, ctx, noise))
    t_enc, t_smp, t_all = [], [], []
    for _ in range(iters):
        t0 = time.perf_counter()
        ctx = jax.block_until_ready(encode(prefix, obs))
        t1 = time.perf_counter()
        jax.block_until_ready(sample_expert(expert, lora, ctx, noise))
        t2 = time.perf_counter()
        t_enc.append(t1 - t0)
        t_smp.append(t2 - t1)
        t_all.append(t2 - t0)
    row = {
        "variant": variant,
        "prefix_tokens": cfg.prefix_len(True),
        "encode": _percentiles(t_enc),
        f"sample_{cfg.num_sample_steps}_steps": _percentiles(t_smp),
        "encode_plus_sample": _percentiles(t_all),
    }
    if profile:
        row["profile"] = profile_calls(lambda: sample_expert(expert, lora, encode(prefix, obs), noise), iters=5)
    return row


def bench_refresh(il, cfg, versions: int = 6) -> dict:
    """Policy refresh, publish -> active on device, side by side: the LoRA as the system sends it
    (in the model's activation dtype, one flat host-to-device copy: ``make_placer``), the LoRA in
    float32 placed leaf by leaf (the build before issue 15), and the whole model (the baseline)."""
    lora = il.lora["expert"]
    out = {}
    cases = (
        ("lora", to_pure(lora), cfg.dtype, make_placer(lora)),
        ("lora_f32_per_leaf", to_pure(lora), None, lambda pure: jax.device_put(from_pure(lora, pure))),
        ("full_model", to_pure(il.params), None, lambda pure: jax.device_put(from_pure(il.params, pure))),
    )
    with tempfile.TemporaryDirectory(dir="/dev/shm" if _has_shm() else None) as d:
        for name, tree, dtype, place in cases:
            transport = FileTransport(f"{d}/{name}")
            pub = PolicyPublisher(transport, dtype=dtype)
            sub = PolicySubscriber(
                transport, lambda pure, place=place: jax.block_until_ready(place(pure)), poll_s=0.001
            )
            lat = []
            for v in range(1, versions + 1):
                t0 = time.perf_counter()
                pub.publish(v, tree)
                deadline = time.perf_counter() + 120
                while sub.active() is None or sub.active()[0].step != v:
                    if time.perf_counter() > deadline:
                        raise TimeoutError(f"policy version {v} never became active")
                    time.sleep(0.0005)
                lat.append(time.perf_counter() - t0)
            sub.close()
            pub.close()
            lat = lat[1:]  # the first version pays the unpack's compile
            nbytes = int(sum(np.asarray(x).nbytes for x in jax.tree.leaves(transport.fetch(pub.last_published))))
            out[f"refresh_{name}"] = {"bytes": nbytes, **_percentiles(lat), "mean_ms": float(np.mean(lat) * 1e3)}
    return out


def _has_shm() -> bool:
    return os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK)
