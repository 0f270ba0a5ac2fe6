"""Shared tiny-model fixtures: every compiled function here is built once per session.

Compiled XLA executables are also shared across the suite's processes (the xdist workers and
the actor/learner subprocesses the stream tests start) through JAX's persistent compilation
cache: many modules compile the same env step or model update, and on two cores compiling is
most of the suite's time. The cache lives in .pytest_cache/jax unless JAX_COMPILATION_CACHE_DIR
says otherwise; it never changes a result (entries are keyed by the computation, the compile
options and the jax version).
"""

import os

# Cheap compiles for the suite's model functions on CPU (set before JAX starts its backend, and
# inherited by the subprocesses the stream tests start): without LLVM optimisation and with the
# classic fusion emitters, test_conrft.py ran in 55 s instead of 114 s from an empty cache on two
# cores. Env functions (envs.compile.jit) set their own options and keep XLA's default optimisation.
# A subprocess that imports this module again finds the flags already there.
_FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
_flags = os.environ.get("XLA_FLAGS", "").split()
os.environ["XLA_FLAGS"] = " ".join(_flags + [f for f in _FAST_COMPILE if f not in _flags])

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from jax import monitoring  # noqa: E402

from acob.config import ACoBConfig, get_preset
from acob.critic import correction_flags_of
from acob.learner import make_learner
from acob.state import init_acob, init_il, merge_vla
from acob.types import Observation, Transition
from tests import env_cases

# Set in the environment too, so that child processes (stream.launch roles) use the same cache.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".pytest_cache", "jax"),
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"])
)
jax.config.update(
    "jax_persistent_cache_min_entry_size_bytes", int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"])
)


@pytest.fixture(scope="session")
def tiny_cfg():
    return get_preset("tiny")


def make_obs(cfg, batch, seed=0, images=False):
    rng = np.random.default_rng(seed)
    obs = dict(
        tokens=rng.integers(4, 260, (batch, cfg.max_text_tokens)).astype(np.int32),
        token_mask=np.arange(cfg.max_text_tokens)[None].repeat(batch, 0)
        < rng.integers(2, cfg.max_text_tokens, (batch, 1)),
        state=rng.uniform(-1, 1, (batch, cfg.state_dim)).astype(np.float32),
    )
    if images:
        obs["images"] = rng.uniform(-1, 1, (batch, cfg.num_cameras, cfg.image_size, cfg.image_size, 3)).astype(
            np.float32
        )
        obs["image_mask"] = rng.uniform(size=(batch, cfg.num_cameras)) < 0.7
        obs["image_mask"][:, 0] = True
    else:
        obs["privileged"] = rng.normal(size=(batch, cfg.privileged_dim)).astype(np.float32)
    return Observation(**jax.tree.map(jnp.asarray, obs))


@pytest.fixture(scope="session")
def tiny_models(tiny_cfg):
    """(graphs, il_state) for the tiny preset with privileged observations."""
    return init_il(tiny_cfg, ACoBConfig(), jax.random.key(0))


@pytest.fixture(scope="session")
def tiny_vla(tiny_models):
    graphs, il = tiny_models
    return merge_vla(graphs, il.params, il.lora)


def fresh_acob_state(tiny_models, acob=None, seed=1):
    graphs, il = tiny_models
    return init_acob(graphs, il, acob or ACoBConfig(), jax.random.key(seed))


@pytest.fixture(scope="session")
def tiny_learner(tiny_models):
    graphs, _ = tiny_models
    return make_learner(graphs, ACoBConfig())


def make_batch(cfg, vla, batch=8, seed=0, corrections=True):
    """A learner batch with real contexts from the tiny prefix."""
    rng = np.random.default_rng(seed)
    obs = make_obs(cfg, batch, seed)
    obs_next = make_obs(cfg, batch, seed + 1000)
    ctx, feat = vla.encode_prefix(obs)
    ctx_next, feat_next = vla.encode_prefix(obs_next)
    a_prop = rng.normal(size=(batch, cfg.horizon, cfg.action_dim)).astype(np.float32) * 0.5
    shift = np.where(rng.uniform(size=(batch, 1, 1)) < 0.5, 0.3, 0.0) if corrections else 0.0
    a_exec = (a_prop + shift).astype(np.float32)
    intervened = (np.abs(a_exec - a_prop).sum((1, 2)) > 0).astype(np.float32)
    return Transition(
        ctx=ctx,
        ctx_next=ctx_next,
        feat=feat,
        state=obs.state,
        feat_next=feat_next,
        state_next=obs_next.state,
        a_exec=jnp.asarray(a_exec),
        a_prop=jnp.asarray(a_prop),
        intervened=jnp.asarray(intervened),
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
        rewards=jnp.asarray(rng.uniform(size=(batch, 3)).astype(np.float32)),
        done=jnp.asarray((rng.uniform(size=batch) < 0.2).astype(np.float32)),
        rl_mask=jnp.ones((batch,), jnp.float32),
        success=jnp.asarray((rng.uniform(size=batch) < 0.5).astype(np.float32)),
    )


# The modules that take longest on two CPU cores (make test's --durations lists them), handed
# out first: with `-n 2 --dist loadgroup` (one group per module, or per task) a long module
# collected last (test_pipeline*.py sort late) would otherwise run alone at the end while the
# other worker idles.
LONG_FIRST = (
    "test_pipeline.py",
    "test_envs_tasks.py",  # with each task's own file and test_envs_operator.py: one group per task
    "test_pipeline_images.py",
    "test_learner.py",
    "test_envs_render.py",
    "test_vla.py",
    "test_sharding.py",
    "test_multihost.py",
    "test_stream_processes.py",
    "test_stream_soak.py",
)


def _group(item) -> str:
    """The xdist group (``--dist loadgroup``) an item runs in: its module's, except that every test
    of one task (its case in test_envs_tasks.py, its own file, the stopper's operator tests) runs
    in one worker, where tests/env_cases.py computes the task's episodes and compiles once."""
    if item.path.name == "test_envs_tasks.py" and hasattr(item, "callspec"):
        return f"task:{item.callspec.params['task']}"
    name = getattr(item.module, "NAME", None)
    if item.path.name.startswith("test_envs_") and name in env_cases.CASES and item.path.name != "test_envs_render.py":
        return f"task:{name}"
    return item.path.name


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    task_rank = {f"task:{t}": i for i, t in enumerate(env_cases.CASES)}
    # Long modules first, the task groups among them heaviest first; stable: order within a module kept.
    items.sort(key=lambda item: (rank.get(item.path.name, len(LONG_FIRST)), task_rank.get(_group(item), 0)))
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))


_LOWERED = []
monitoring.register_event_duration_secs_listener(
    lambda event, secs, **kw: (
        _LOWERED.append(event) if event == "/jax/core/compile/jaxpr_to_mlir_module_duration" else None
    )
)


def count_compiles(fn) -> int:
    """Programs lowered while fn runs (each then compiles, or loads from the persistent cache)."""
    n = len(_LOWERED)
    fn()
    return len(_LOWERED) - n
