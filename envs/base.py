"""The abstract env (as mujoco_playground's MjxEnv): its State, its options (EnvConfig), pure
``reset``/``step``, and the hooks a task implements.

An env is a Python object built from its task's ``default_config()`` with overrides
(``envs.make(name, **overrides)``, checked against the config's fields); ``reset(rng) -> State``
and ``step(State, action) -> State`` are pure, jittable and vmappable. An env is a value of its
type and config: envs built alike compare equal, so compiled functions can be shared by config
(envs/compile.py) and nothing mutable is shared between users.

The arms' machinery (the model, physics substeps, the safety layer, IK at reset, observation
vectors) is envs/arm_env.py's ``ArmEnv``, which every task subclasses; a task file supplies the
hooks below, its ``Config`` and an expert.
"""

from __future__ import annotations

import dataclasses

import jax
from flax import struct
from mujoco import mjx

from robots.control import Gains

CONTROL_HZ = 15.0  # the policy's control rate (Section III-D)


@struct.dataclass
class State:
    data: mjx.Data
    obs: dict
    reward: jax.Array
    done: jax.Array
    success: jax.Array
    metrics: dict
    info: dict


def _hashable(v):
    # options may come from JSON (run.json's env_overrides): lists become tuples
    return tuple(_hashable(x) for x in v) if isinstance(v, (list, tuple)) else v


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """An env's options. A task subclasses it as ``Config`` with its own defaults and fields;
    ``envs.make(name, **overrides)`` builds ``ENV(default_config().replace(**overrides))``.
    Frozen and hashable: it is the key under which envs share compiled functions."""

    max_decisions: int = 100  # decisions per episode (the task's Table II horizon)
    tolerance_m: float = 1e-3  # the task's precision (success, the operator's threshold)
    tolerance_rad: float | None = None  # its angular precision about z, where Table II gives one
    variation_m: tuple = (0.4, 0.4)  # extent of the objects' random placement, m
    render: bool = False  # obs["images"] from every camera (host callback)
    image_size: int = 224
    executed_steps: int = 3  # H_e: control periods a decision executes
    timestep: float = 0.002  # physics step, s
    substeps: int | None = None  # physics steps per control period; None: 1 / (CONTROL_HZ timestep)
    arm_reset_m: float = 0.03  # each arm starts within +- this of its nominal start TCP, m
    solver_iterations: int = 6
    # MJX allocates solver rows for every candidate contact of every colliding geom pair; a task
    # built from many small primitives sets this to keep only the nearest candidates (MJX's
    # max_contact_points numeric, per contact dimension). C MuJoCo ignores it.
    max_contact_points: int | None = None
    gains: Gains | None = None  # None: the task's default_gains(arm)

    def __post_init__(self):
        object.__setattr__(self, "max_decisions", int(self.max_decisions))

    def replace(self, **overrides) -> EnvConfig:
        """This config with ``overrides``; an unknown key raises a one-line TypeError naming it."""
        names = [f.name for f in dataclasses.fields(self)]
        for k in overrides:
            if k not in names:
                raise TypeError(f"{type(self).__qualname__} has no option {k!r} (options: {', '.join(names)})")
        return dataclasses.replace(self, **{k: _hashable(v) for k, v in overrides.items()})


class Env:
    """Abstract env: options, pure reset/step, sizes, and the task hooks (override them)."""

    name = "base"
    instruction = ""
    Config = EnvConfig  # the task's options, with its defaults

    @classmethod
    def default_config(cls) -> EnvConfig:
        return cls.Config()

    def __init__(self, config: EnvConfig | None = None, **overrides):
        self.config = (self.default_config() if config is None else config).replace(**overrides)

    # -- options: read as attributes, fixed at construction ---------------------------
    def __getattr__(self, name):
        # env.max_decisions, env.tolerance_m, a task's env.grip_force: the config's fields
        config = self.__dict__.get("config")
        if config is not None and name in config.__dataclass_fields__:
            return getattr(config, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __setattr__(self, name, value):
        # Compiled functions are shared by config: an option changed on one env would not reach them.
        if name in self.Config.__dataclass_fields__:
            raise AttributeError(f"{name!r} is an option of {type(self).__name__}: pass it to envs.make")
        object.__setattr__(self, name, value)

    def __eq__(self, other):
        return type(other) is type(self) and other.config == self.config

    def __hash__(self):
        return hash((type(self), self.config))

    # -- the interface --------------------------------------------------------
    def reset(self, rng) -> State:
        raise NotImplementedError

    def step(self, state: State, action) -> State:
        """One control period (1 / CONTROL_HZ) under ``action`` [action_size]."""
        raise NotImplementedError

    @property
    def action_size(self) -> int:
        raise NotImplementedError

    @property
    def state_size(self) -> int:
        raise NotImplementedError

    @property
    def max_control_steps(self) -> int:
        return self.max_decisions * self.executed_steps

    # -- task hooks (a task overrides them) -------------------------------------
    def objects(self):
        """MJCF (str or robots._xml.Fragment) of the task objects."""
        return ""

    def reset_task(self, rng, qpos: jax.Array, info: dict) -> tuple[jax.Array, dict]:
        """This episode's placement of the task's objects in ``qpos`` and its task state in ``info``."""
        return qpos, info

    def place_mocap(self, d: mjx.Data, info: dict) -> mjx.Data:
        """Set this episode's poses of the task's mocap bodies (fixed fixtures) before the first
        forward pass, from what ``reset_task`` put in ``info``."""
        return d

    def task_update(self, d: mjx.Data, info: dict) -> dict:
        """The task's state after each control period (phases, abstract quantities, failure flags)."""
        return info

    def privileged(self, d: mjx.Data, info: dict) -> jax.Array:
        """The task's own part of the privileged vector."""
        return jax.numpy.zeros(0)

    def offsets(self, d: mjx.Data, info: dict) -> list:
        """World 3-vectors the task's behaviour is a function of: TCP to part, part to target."""
        return []

    def success(self, d: mjx.Data, info: dict) -> jax.Array:
        """The geometric success predicate (1.0 or 0.0)."""
        return jax.numpy.zeros(())

    def failed(self, d: mjx.Data, info: dict) -> jax.Array:
        """Whether the episode has failed for good (a jam, a breakage, a drop)."""
        return jax.numpy.zeros((), bool)

    def task_metrics(self, d: mjx.Data, info: dict) -> dict:
        """Scalars that say how far a trial got and what went wrong."""
        return {}

    def operator_view(self, d: mjx.Data, info: dict) -> dict:
        """What the simulated operator watches: critical (bool), error (3, world: held part to its
        alignment target) and progress (a scalar that grows as the task advances)."""
        return {"critical": jax.numpy.zeros((), bool), "error": jax.numpy.zeros(3), "progress": info["steps"] * 0.0}
