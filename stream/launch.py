"""Separate actor and learner OS processes on one shared run directory.

``init_run`` writes ``run.json`` (everything both roles need to rebuild the
same models), the Stage-I parameters (orbax) and an empty context store. Then
``python -m experiments.actor_learner --run_dir=D --role=actor|learner|both``
starts a role; ``both`` starts the two as child processes. The processes share
only files (the store, episode files and policy versions); a restarted role
picks up where the files say it was.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import subprocess
import sys
import threading

import jax
import numpy as np
import orbax.checkpoint as ocp

from acob.atomic import atomic_write
from acob.config import ACoBConfig, get_preset
from acob.lora import from_pure
from acob.state import ILState, init_acob, init_il
from stream.actor_loop import ActorConfig, ActorCore, run_actor
from stream.codec import ContextCodec, schema_mask
from stream.context_store import ContextStore
from stream.learner_loop import LockstepGate, StreamConfig, run_learner, run_paths
from stream.policy import FileTransport, PolicySubscriber

__all__ = ["init_run", "load_run", "actor_main", "learner_main", "spawn"]


def _tuplify(d):
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def init_run(run_dir: str, *, preset: str, env_factory: str, model_overrides: dict | None = None,
             acob: ACoBConfig = ACoBConfig(), stream: StreamConfig = StreamConfig(),
             actor: ActorConfig = ActorConfig(), il_state: ILState | None = None, use_images: bool = False,
             active_cameras=None, text_tokens: int | None = None, seed: int = 0, capacity: int = 1 << 16,
             extra: dict | None = None) -> dict:
    """Creates the run directory once (idempotent: an existing run is left as it is).

    ``env_factory`` is "module:function"; the function gets (model config, run spec) and returns
    (env, obs_fn, operator, to_env, to_model). ``extra`` is free-form JSON for that factory.
    """
    cfg_path = os.path.join(run_dir, "run.json")
    if os.path.exists(cfg_path):
        with open(cfg_path) as f:
            return json.load(f)
    os.makedirs(run_dir, exist_ok=True)
    cfg = get_preset(preset, **(model_overrides or {}))
    graphs, il0 = init_il(cfg, acob, jax.random.key(seed), use_images=use_images)
    il = il_state or il0
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(os.path.abspath(os.path.join(run_dir, "stage1")), {"params": il.params, "lora": il.lora})
    schema = schema_mask(cfg, use_images=use_images, active_cameras=active_cameras, text_tokens=text_tokens)
    store_dtype = "bfloat16" if cfg.dtype == "bfloat16" else "float32"
    codec = ContextCodec(cfg, schema, np.float32)
    ContextStore.create(run_paths(run_dir)["contexts"], codec.record_shape, store_dtype, capacity=capacity).close()
    spec = {"preset": preset, "model_overrides": model_overrides or {}, "env_factory": env_factory,
            "acob": dataclasses.asdict(acob), "stream": dataclasses.asdict(stream),
            "actor": dataclasses.asdict(actor), "use_images": use_images, "schema": schema.tolist(),
            "store_dtype": store_dtype, "seed": seed, "extra": extra or {}}
    atomic_write(cfg_path, json.dumps(spec, indent=1))  # last: a run.json means a complete run directory
    return spec


def load_run(run_dir: str):
    """-> (spec, cfg, acob, stream, actor, graphs, il_state, codec), identical in both roles."""
    with open(os.path.join(run_dir, "run.json")) as f:
        spec = json.load(f)
    cfg = get_preset(spec["preset"], **_tuplify(spec["model_overrides"]))
    acob = ACoBConfig(**_tuplify(spec["acob"]))
    graphs, il = init_il(cfg, acob, jax.random.key(spec["seed"]), use_images=spec["use_images"])
    with ocp.StandardCheckpointer() as ckpt:
        target = {"params": il.params, "lora": il.lora}
        restored = ckpt.restore(os.path.abspath(os.path.join(run_dir, "stage1")),
                                jax.tree.map(ocp.utils.to_shape_dtype_struct, target))
    il = il.replace(params=restored["params"], lora=restored["lora"])
    store_dtype = np.dtype("float32") if spec["store_dtype"] == "float32" else None
    if store_dtype is None:
        import ml_dtypes

        store_dtype = np.dtype(ml_dtypes.bfloat16)
    codec = ContextCodec(cfg, np.asarray(spec["schema"], bool), store_dtype)
    return (spec, cfg, acob, StreamConfig(**spec["stream"]), ActorConfig(**spec["actor"]), graphs, il, codec)


def _env_factory(path: str):
    module, fn = path.split(":")
    return getattr(importlib.import_module(module), fn)


def learner_main(run_dir: str, *, max_cycles=None, max_seconds=None, stop=None, log=print, on_metrics=None) -> dict:
    spec, cfg, acob, sc, _, graphs, il, codec = load_run(run_dir)
    keep_prefix = sc.mode == "no_kv_cache"
    summary = run_learner(run_dir, graphs, acob, sc, codec,
                          lambda: init_acob(graphs, il, acob, jax.random.key(spec["seed"] + 1),
                                            keep_prefix=keep_prefix),
                          max_cycles=max_cycles, max_seconds=max_seconds, stop=stop, log=log,
                          on_metrics=on_metrics)
    summary.pop("state", None)
    return summary


def actor_main(run_dir: str, *, episodes=None, stop=None, log=print, on_episode=None) -> list:
    spec, cfg, acob, sc, ac, graphs, il, codec = load_run(run_dir)
    env, obs_fn, operator, to_env, to_model = _env_factory(spec["env_factory"])(cfg, spec)
    lora_like = il.lora["expert"]
    place = lambda pure: jax.device_put(from_pure(lora_like, pure))  # noqa: E731
    subscriber = PolicySubscriber(FileTransport(run_paths(run_dir)["policy"]), place)
    stop = stop or threading.Event()
    while subscriber.active() is None and not stop.is_set():  # the learner publishes version 0 at start
        stop.wait(0.05)
    core = ActorCore(graphs, il.params["prefix"], il.params["expert"], subscriber)
    gate = LockstepGate(run_dir, sc, subscriber, stop, log) if sc.lockstep else None
    try:
        return run_actor(run_dir, env, obs_fn, core, codec, operator, ac, cfg.critic_dims(),
                         critic_steps=cfg.critic_steps(), before_episode=gate and gate.wait, to_env=to_env,
                         to_model=to_model, episodes=episodes, stop=stop, log=log, on_episode=on_episode)
    finally:
        subscriber.close()


def spawn(run_dir: str, role: str, *extra: str, **popen_kw) -> subprocess.Popen:
    """Starts one role as a child process (``python -m experiments.actor_learner``)."""
    if role not in ("actor", "learner"):
        raise ValueError(f"role must be 'actor' or 'learner', got {role!r}")
    cmd = [sys.executable, "-m", "experiments.actor_learner", f"--run_dir={run_dir}", f"--role={role}", *extra]
    return subprocess.Popen(cmd, **popen_kw)
