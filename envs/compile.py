"""Compiling env functions: XLA options for MJX on this backend, committed arguments, one compiled
reset and control period per physics config shared by every user, and batching over envs.

CPU note: XLA on CPU runs ``vmap`` over MJX data far slower per env than a sequential ``lax.map``
(about 10x here); ``batch_map`` picks ``lax.map`` on CPU and ``vmap`` elsewhere.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable

import jax
import jax.numpy as jnp

__all__ = ["batch_map", "cached", "jit", "shared", "tree_where"]


def _compiler_options():
    # XLA:CPU's MLIR fusion emitters turn MJX forward kinematics of some arms (the FR3's chain) into
    # code about 100x slower than the classic emitters produce, and compile slower everywhere; on
    # CPU every compiled env function uses the classic ones (same operations, a code-gen choice).
    # The optimisation level is XLA's default (3), given explicitly so that a process-wide
    # XLA_FLAGS asking for cheap compiles (the test suite's, tests/conftest.py) does not also make
    # the physics slower to run (a stopper step about 5x at level 0, measured on two CPU cores).
    return (
        {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 3}
        if jax.default_backend() == "cpu"
        else None
    )


def _commit(tree):
    """``tree`` with every array not yet committed to a device put on the default device (a
    ``jax.default_device`` context wins); a tree already committed is returned as it is. The learner
    has the same rule for its state (acob.sharding.committed); the sim imports nothing of the learner."""
    if all(getattr(x, "committed", False) for x in jax.tree.leaves(tree)):
        return tree
    dev = jax.config.jax_default_device or jax.devices()[0]
    if isinstance(dev, str):
        dev = jax.devices(dev)[0]
    return jax.tree.map(lambda x: x if getattr(x, "committed", False) else jax.device_put(x, dev), tree)


def jit(fn, **kwargs):
    """jax.jit with the env compiler options of this backend (use it for anything that steps MJX).

    XLA takes compiler options only for a top-level computation, so inside another trace (a
    user's jit, vmap or eval_shape of ``env.jit_step``) the function is jitted without them.

    Top-level calls commit their arguments to the default device first (``_commit``):
    else a state fresh from a reset and one returned by a step would each compile the whole MJX
    step, about 35 s on two CPU cores. ``call.eval_shape`` traces through the same cache as the call.
    """
    opts = _compiler_options()
    top = jax.jit(fn, compiler_options=opts, **kwargs) if opts else jax.jit(fn, **kwargs)
    nested = jax.jit(fn, **kwargs) if opts else top

    @functools.wraps(fn)
    def call(*args, **kw):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kw))):
            return nested(*args, **kw)
        args, kw = _commit((args, kw))
        try:
            return top(*args, **kw)
        except ValueError as e:  # inside a trace with concrete arguments only
            if "compiler_options" not in str(e):
                raise
            return nested(*args, **kw)

    call.eval_shape = top.eval_shape
    return call


def tree_where(c, a, b):
    """Leafwise where(c, a, b) for a scalar condition c."""
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def batch_map(fn: Callable, *args, mode: str = "auto"):
    """Apply ``fn`` over the leading axis: lax.map on CPU (faster for MJX there), vmap otherwise."""
    if mode == "auto":
        mode = "map" if jax.default_backend() == "cpu" else "vmap"
    if mode == "vmap":
        return jax.vmap(fn)(*args)
    return jax.lax.map(lambda a: fn(*a), args)


class _Shared:
    """What every env of one type and physics config has in common, made once per process: the
    compiled reset and control period without cameras, and the privileged vector's size (learnt
    by tracing reset, which takes far longer than building the env). An env that renders adds
    its images on the host after them (``ArmEnv.jit_step``): rendering and non-rendering envs then
    share one compile, and that compile, free of host callbacks, can enter JAX's persistent
    cache. They close over the first env built with that config; any other such env would trace
    to the same program."""

    def __init__(self, env):
        self.reset, self.step = jit(env.physics_reset), jit(env.physics_step)
        self.privileged_size = int(self.reset.eval_shape(jax.random.key(0)).obs["privileged"].shape[0])


_SHARED: dict = {}
_SHARED_LOCK = threading.Lock()


def cached(key, make):
    """``make()``, made once per process under ``key`` (hashable: an env's type and config)."""
    with _SHARED_LOCK:
        if key not in _SHARED:
            _SHARED[key] = make()
        return _SHARED[key]


def shared(env) -> _Shared:
    """The compiled camera-free reset and step of ``env``'s type and physics config."""
    cfg = env.config.replace(render=False, image_size=type(env.config)().image_size)
    return cached((type(env), cfg), lambda: _Shared(env))
