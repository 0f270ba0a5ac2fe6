"""The abstract env: State, options (EnvConfig), pure reset/step over arms under Cartesian control.

The mujoco_playground pattern: an env is a Python object holding a compiled
MJX model, built from its task's ``default_config()`` with overrides
(``envs.make(name, **overrides)``, checked against the config's fields);
``reset(rng) -> State`` and ``step(State, action) -> State`` are pure,
jittable and vmappable. ``step`` advances one 15 Hz control period: the
action u_t (Eq. 21: per arm [delta pose 6, end-effector command n_g], the
delta in the arm's base axes) moves each arm's Cartesian target, then the
physics runs ``substeps`` steps of ``timestep`` seconds (33 x 2 ms by
default), the controller computing joint torques in every substep: UR5e arms
use the force-mode wrench of Eq. 19 (tau = J^T w + gravity/Coriolis), the
FR3 the impedance law of Eq. 20.

Targets (Eq. 22, step mode, base frame): each delta is applied to the TCP
pose measured at the start of the control period ("relative to the
preceding-step TCP pose", Section III-D), after clipping to the safety
limits of robots.interface.SafetyLimits (1 cm, 0.05 rad per step) and the
target to its workspace box. A blocked arm therefore presses with about
K_p |delta| and never winds up; in free space it covers about 80% of each
delta within the period (tau = K_v/K_p). Every command passes that safety
layer (robots.mjx_arm.guarded_target) before anything moves: a non-finite
command is refused and a wrist wrench over the force/torque limit (averaged
over the last control period, as a robot's force monitor filters its F/T
signal: one contact-solver substep is no collision) is a protective stop;
either holds the arms and ends the episode, and
``info["fault"]`` (``metrics["fault"]``, ``envs.stop_reason``) says why.

Where the parts live: the arms' ids, readings (TCP state, wrist wrench,
gripper), controllers and IK in robots/mjx_arm.py; camera images in
envs/render.py. A task is a small subclass (see rubber_stopper_insertion.py)
that supplies its options (a ``Config`` with its defaults), MJCF objects,
reset randomisation, a privileged vector, a task update (phases, abstract
quantities), and a geometric success predicate.

An env is a value of its type and config: envs built alike compare equal and
share one set of compiled functions (``jit_reset``/``jit_step``/``jit_execute``),
so building another env is cheap and nothing mutable is shared between users.
The compiled reset and step leave the cameras out: an env that renders adds
obs["images"] on the host after them (inside a user's trace, ``reset``/``step``
render through a host callback), so the physics compiles once whatever the
camera options.

CPU note: XLA on CPU runs ``vmap`` over MJX data far slower per env than a
sequential ``lax.map`` (about 10x here); ``batch_map`` picks ``lax.map`` on
CPU and ``vmap`` elsewhere. reset/step are vmappable either way.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from robots import mjx_arm, so3
from robots.control import Gains
from robots.interface import SafetyLimits, state_vector
from robots.mjx_arm import ArmSlot
from robots.scene import MountedArm, Scene, end_effector_contacts_only, platform

from .render import Renderer, camera_images, stacked_images

CONTROL_HZ = 15.0
# Length scales (m) of the squashed copies of a task's offsets in the privileged vector: the
# approach (centimetres) and the alignment (millimetres) a precise task's behaviour turns on.
OFFSET_SCALES = (0.01, 0.001)
# The scripted experts' largest rotation per control step (rad) when they bring the tool back to
# its home orientation: three executed steps match the 0.04 rad a decision they used to command.
ROT_STEP = 0.013
# The share of the remaining rotation error an expert turns each control step (below ROT_STEP).
# Turning all of it at once put a decision's whole turn in its first step and none in the next
# two, so that a label depended on the step within its decision, which the policy does not see
# (a linear fit of the stopper's per-step turn labels on the observation: R^2 0.44-0.49 before,
# 0.75-0.87 with this law; 80 DART demonstrations). The stopper's expert uses it
# (arm_deltas(rot_share=ROT_SHARE)); the other tasks' experts still turn all at once, as their
# tolerance tests were measured with.
ROT_SHARE = 1.0 / 3.0

# Collision bits used by the task files (robots/_xml.py: robot geoms contype 2,
# conaffinity 1, so they touch every geom whose contype has bit 1).
BIT_PAD = 1  # what the gripper pads / fingers touch
BIT_ROBOT = 2
BIT_A = 4  # task-specific classes
BIT_B = 8
BIT_C = 16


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


def expert_path(p, goal, vmax, horizon, share=1.0):
    """Step-mode deltas (horizon, 3) moving p towards goal: each step ``share`` of what remains,
    at most vmax. With share 1 a step takes all that remains once it is within vmax (and the
    rest of the chunk is still); with share < 1 every step takes the same share of the
    remaining error, so that the step a state is given does not depend on where in its
    decision it falls (the law is the same from every state)."""

    def body(cur, _):
        dp = goal - cur
        dp = dp * jnp.minimum(share, vmax / jnp.maximum(jnp.linalg.norm(dp), 1e-12))
        return cur + dp, dp

    return jax.lax.scan(body, p, None, length=horizon)[1]


def ramp(x, lo, hi):
    """A smooth 0-to-1 step of x between lo and hi (cubic smoothstep): the experts blend their
    goals with it instead of switching at a threshold, so a chunk is a continuous function of
    what the policy observes."""
    t = jnp.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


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


def box_ring(
    n: int, r_in: float, wall_t: float, z0: float, height: float, attrs: str, phase: float = 0.0, center=(0.0, 0.0)
) -> list:
    """MJCF geoms of a polygonal wall: ``n`` boxes (half thickness ``wall_t``) whose inner faces are
    tangent to a circle of radius ``r_in`` about a vertical axis through ``center`` (body frame),
    from ``z0`` up ``height``; box i faces the angle 2 pi (i + phase) / n. Neighbours overlap at
    the corners (5% wider), so no gap opens between them. ``attrs``: contact bits, solver
    parameters and colour. The walls of every socket, neck, bore and skirt of the tasks."""
    half_w = (r_in + 2 * wall_t) * np.tan(np.pi / n) * 1.05
    r = r_in + wall_t
    out = []
    for i in range(n):
        a = 2 * np.pi * (i + phase) / n
        out.append(
            f'<geom type="box" size="{wall_t} {half_w:.6f} {height / 2}" pos="{center[0] + r * np.cos(a):.6f} '
            f'{center[1] + r * np.sin(a):.6f} {z0 + height / 2}" quat="{np.cos(a / 2):.8f} 0 0 {np.sin(a / 2):.8f}" '
            f"{attrs}/>"
        )
    return out


def wrap(x, period=2 * np.pi):
    """Angles x wrapped to [-period / 2, period / 2): the smallest turn for a footprint with that
    rotational period (pi / 2 for a square)."""
    return jnp.mod(x + period / 2, period) - period / 2


def heading(R):
    """Yaw of the x axis of rotation matrices R [..., 3, 3] about world z."""
    return jnp.arctan2(R[..., 1, 0], R[..., 0, 0])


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


def quat_to_mat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_quat(yaw):
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


class _Shared:
    """What every env of one type and physics config has in common, made once per process: the
    compiled reset and control period without cameras, and the privileged vector's size (learnt
    by tracing reset, which takes far longer than building the env). An env that renders adds
    its images on the host after them (``Env.jit_step``): rendering and non-rendering envs then
    share one compile, and that compile, free of host callbacks, can enter JAX's persistent
    cache. They close over the first env built with that config; any other such env would trace
    to the same program."""

    def __init__(self, env: Env):
        self.reset, self.step = jit(env._reset), jit(env._step)
        self.privileged_size = int(self.reset.eval_shape(jax.random.key(0)).obs["privileged"].shape[0])


_SHARED: dict = {}
_SHARED_LOCK = threading.Lock()


def _cached(key, make):
    with _SHARED_LOCK:
        if key not in _SHARED:
            _SHARED[key] = make()
        return _SHARED[key]


def _shared(env: Env) -> _Shared:
    cfg = env.config.replace(render=False, image_size=type(env.config)().image_size)
    return _cached((type(env), cfg), lambda: _Shared(env))


def _strip_images(x):
    if isinstance(x, State) and "images" in x.obs:
        return x.replace(obs={k: v for k, v in x.obs.items() if k != "images"})
    return x


def _rendered(env: Env, plain, traced):
    """``plain`` (a compiled reset or step without cameras) followed by the env's images rendered
    on the host; inside a trace, ``traced`` (the env's own reset or step, a host callback
    rendering in it)."""

    @functools.wraps(traced)
    def call(*args):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args)):
            return traced(*args)
        return env.with_host_images(plain(*map(_strip_images, args)))

    call.physics = plain
    return call


class Env:
    """Base class. Subclasses set the class constants, a ``Config`` and implement the task hooks."""

    # -- task constants (override) ----------------------------------------
    name = "base"
    platform = "ur5e_pgi"
    instruction = ""
    # objects that must not touch the robot's arm links: arm-link and housing collisions are off
    keep_robot_geoms = ("pad",)
    operator_interface = "keyboard"  # how the simulated operator corrects (envs/operator.py)
    view_object: tuple[str, ...] = ()  # bodies of the manipulated object, and of its target
    view_target: tuple[str, ...] = ()  # (envs/cameras.py: what the cameras must show)
    work_area = (-0.06, 0.09, 0.14)  # where the external camera looks: m from the table top's centre
    Config = EnvConfig  # the task's options, with its defaults

    @classmethod
    def default_config(cls) -> EnvConfig:
        return cls.Config()

    def __init__(self, config: EnvConfig | None = None, **overrides):
        self.config = (self.default_config() if config is None else config).replace(**overrides)
        cfg = self.config
        self.render_images = cfg.render
        self.limits = SafetyLimits()
        self.scene: Scene = platform(
            self.platform, objects=self.objects(), timestep=cfg.timestep, work_area=self.work_area
        )
        xml = self.scene.xml
        if cfg.max_contact_points is not None:
            xml = xml.replace(
                "</mujoco>",
                f'  <custom><numeric name="max_contact_points" '
                f'data="{int(cfg.max_contact_points)}"/></custom>\n</mujoco>',
            )
        m = mujoco.MjModel.from_xml_string(xml)
        m.opt.iterations, m.opt.ls_iterations = cfg.solver_iterations, 6
        self._configure_collisions(m)
        self.mj_model = m
        self.slots = tuple(mjx_arm.arm_slot(m, a, cfg.gains or self.default_gains(a)) for a in self.scene.arms)
        self._ids(m)
        self.mx = mjx.put_model(m)
        self._data0 = mjx.make_data(self.mx)
        self._home_q = np.array(m.qpos0)
        for s in self.slots:
            self._home_q[s.qadr] = s.home
        self._home_tcp = self._home_tcp_poses()
        self.renderer = Renderer(m, cfg.image_size, self.scene.cameras)
        self.privileged_size = _shared(self).privileged_size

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

    # -- task hooks (override) --------------------------------------------
    def objects(self):
        """MJCF (str or robots._xml.Fragment) of the task objects."""
        return ""

    def default_gains(self, arm: MountedArm) -> Gains:
        return Gains()

    def _ids(self, m: mujoco.MjModel) -> None:
        """Look up task ids after compiling (robots.sim.Names)."""

    def reset_task(self, rng, qpos: jax.Array, info: dict) -> tuple[jax.Array, dict]:
        return qpos, info

    def place_mocap(self, d: mjx.Data, info: dict) -> mjx.Data:
        """Set this episode's poses of the task's mocap bodies (fixed fixtures) before the first
        forward pass, from what ``reset_task`` put in ``info``."""
        return d

    def task_update(self, d: mjx.Data, info: dict) -> dict:
        return info

    def privileged(self, d: mjx.Data, info: dict) -> jax.Array:
        return jnp.zeros(0)

    def offsets(self, d: mjx.Data, info: dict) -> list:
        """World 3-vectors the task's behaviour is a function of: TCP to part, part to target.
        ``privileged_vector`` gives each at three scales (see OFFSET_SCALES)."""
        return []

    def success(self, d: mjx.Data, info: dict) -> jax.Array:
        return jnp.zeros(())

    def failed(self, d: mjx.Data, info: dict) -> jax.Array:
        return jnp.zeros((), bool)

    def task_metrics(self, d: mjx.Data, info: dict) -> dict:
        return {}

    def operator_view(self, d: mjx.Data, info: dict) -> dict:
        """What the simulated operator watches: critical (bool), error (3, world: held part to its
        alignment target) and progress (a scalar that grows as the task advances)."""
        return {"critical": jnp.zeros((), bool), "error": jnp.zeros(3), "progress": info["steps"] * 0.0}

    def start_tcp_offset(self) -> np.ndarray:
        """World offset of each arm's nominal start TCP from its home TCP (before the +-3 cm reset noise)."""
        return np.zeros((len(self.scene.arms), 3))

    # -- sizes --------------------------------------------------------------
    @property
    def action_size(self) -> int:
        return sum(s.action_size for s in self.slots)

    @property
    def state_size(self) -> int:
        return sum(s.state_size for s in self.slots)

    @property
    def substeps(self) -> int:
        return self.config.substeps or int(round(1.0 / CONTROL_HZ / self.config.timestep))

    @property
    def control_dt(self) -> float:
        return self.substeps * self.timestep

    @property
    def max_control_steps(self) -> int:
        return self.max_decisions * self.executed_steps

    def action_slices(self):
        out, i = [], 0
        for s in self.slots:
            out.append(slice(i, i + s.action_size))
            i += s.action_size
        return out

    # -- model set-up ------------------------------------------------------------
    def _configure_collisions(self, m: mujoco.MjModel) -> None:
        """Only end-effector contact geoms stay on the robot; table box and floor are replaced by a plane."""
        end_effector_contacts_only(m, self.scene.arms, self.keep_robot_geoms)

    def table_plane(self) -> str:
        """A collision plane on the table top (planes collide with every primitive in MJX)."""
        z = self.scene_table_height()
        return (
            f'<geom name="table_plane" type="plane" size="0.6 0.4 0.01" pos="0 0 {z}" rgba="0 0 0 0" '
            f'contype="{BIT_PAD}" conaffinity="{BIT_PAD | BIT_ROBOT | BIT_A | BIT_B | BIT_C}" '
            f'solref="0.004 1" solimp="0.99 0.999 0.0005"/>\n'
        )

    @staticmethod
    def scene_table_height() -> float:
        from robots.scene import Table

        return Table().height

    def _home_tcp_poses(self):
        m = self.mj_model
        d = mujoco.MjData(m)
        d.qpos[:] = self._home_q
        mujoco.mj_forward(m, d)
        return [(d.site_xpos[s.tcp].copy(), d.site_xmat[s.tcp].reshape(3, 3).copy()) for s in self.slots]

    # -- arm measurement (robots/mjx_arm.py), for the tasks, experts and operator ----------
    def base_frame(self, d, s: ArmSlot):
        return mjx_arm.base_frame(d, s)

    def tcp_world(self, d, s: ArmSlot):
        return mjx_arm.tcp_world(d, s)

    def arm_state(self, d, s: ArmSlot):
        """The TCP's state (robots.interface.TcpState) and its 6 x n arm Jacobian, base frame."""
        return mjx_arm.tcp_state(self.mx, d, s)

    def wrench(self, d, s: ArmSlot):
        return mjx_arm.wrench(self.mx, d, s)

    def ee_state(self, d, s: ArmSlot):
        return mjx_arm.ee_state(d, s)

    def _physics(self, d, targets):
        """``substeps`` physics steps towards ``targets``; -> (data, each arm's wrist (force, torque)
        averaged over the substeps: what the safety layer monitors)."""

        def sub(carry, _):
            d, acc = carry
            ctrl = d.ctrl
            for s, (p_des, R_des) in zip(self.slots, targets):
                ctrl = ctrl.at[s.motors].set(mjx_arm.torque(self.mx, d, s, p_des, R_des))
            d = mjx.step(self.mx, d.replace(ctrl=ctrl))
            acc = [(f + w[0], t + w[1]) for (f, t), w in zip(acc, (self.wrench(d, s) for s in self.slots))]
            return (d, acc), None

        zero = [(jnp.zeros(3), jnp.zeros(3)) for _ in self.slots]
        (d, acc), _ = jax.lax.scan(sub, (d, zero), None, length=self.substeps)
        return d, [(f / self.substeps, t / self.substeps) for f, t in acc]

    # -- reset and step: pure functions (the physics, then the cameras) ------------------------
    def reset(self, rng) -> State:
        return self._with_images(self._reset(rng))

    def step(self, state: State, action) -> State:
        return self._with_images(self._step(state, action))

    def _with_images(self, s: State) -> State:
        if not self.render_images:
            return s
        return s.replace(obs={**s.obs, "images": camera_images(self.renderer, s.data)})

    def with_host_images(self, s: State) -> State:
        """``s`` with obs["images"] rendered here on the host (what the callback in ``step`` renders)."""
        return s.replace(obs={**s.obs, "images": jnp.asarray(stacked_images(self.renderer, s.data))})

    def _reset(self, rng) -> State:
        k_arm, k_task, k_ep = jax.random.split(rng, 3)
        qpos = jnp.asarray(self._home_q)
        off0 = self.start_tcp_offset()
        noise = jax.random.uniform(k_arm, (len(self.slots), 3), minval=-self.arm_reset_m, maxval=self.arm_reset_m)
        targets = [(jnp.asarray(p + off0[i]) + noise[i], jnp.asarray(R)) for i, (p, R) in enumerate(self._home_tcp)]
        qpos = mjx_arm.ik(self.mx, self._data0, qpos, self.slots, targets)
        info = {
            "steps": jnp.zeros((), jnp.int32),
            "episode_seed": jax.random.bits(k_ep, (), jnp.uint32),
            "fault": jnp.zeros((), jnp.int32),
        }
        qpos, info = self.reset_task(k_task, qpos, info)
        ctrl = jnp.zeros(self.mx.nu)
        g0 = []
        for s in self.slots:
            g = info.get(f"g0_{s.arm.prefix}", jnp.zeros(s.n_g))
            ctrl = ctrl.at[s.ee_act].set(mjx_arm.ee_ctrl(s, g))
            g0.append(g)
        d = mjx.forward(
            self.mx, self.place_mocap(self._data0.replace(qpos=qpos, qvel=jnp.zeros(self.mx.nv), ctrl=ctrl), info)
        )
        for s, g in zip(self.slots, g0):
            m = self.arm_state(d, s)
            p, R = m.p, m.R
            info[f"p0_{s.arm.prefix}"], info[f"R0_{s.arm.prefix}"] = p, R
            info[f"pt_{s.arm.prefix}"], info[f"Rt_{s.arm.prefix}"] = p, R
            info[f"g_{s.arm.prefix}"] = g
            info[f"fmon_{s.arm.prefix}"], info[f"tmon_{s.arm.prefix}"] = self.wrench(d, s)
        info = self.task_update(d, info)
        return self._finish(d, info, first=True)

    def _step(self, state: State, action) -> State:
        d, info = state.data, dict(state.info)
        action = jnp.asarray(action, jnp.float32)
        targets, ctrl, fault = [], d.ctrl, state.info["fault"]
        # Every command passes the safety layer before anything moves (mjx_arm.guarded_target);
        # a fault on any arm holds every arm, ends the episode and stays in info["fault"].
        checked = []
        for s, sl in zip(self.slots, self.action_slices()):
            m = self.arm_state(d, s)
            p, R = m.p, m.R
            P = s.arm.prefix
            p_des, R_des, why = mjx_arm.guarded_target(
                p, R, action[sl], info[f"fmon_{P}"], info[f"tmon_{P}"], self.limits
            )
            fault = jnp.maximum(fault, why)
            checked.append((p, R, p_des, R_des))
        hold = fault != mjx_arm.FAULT_NONE
        for s, sl, (p, R, p_des, R_des) in zip(self.slots, self.action_slices(), checked):
            P = s.arm.prefix
            p_des, R_des = jnp.where(hold, p, p_des), jnp.where(hold, R, R_des)
            g = jnp.where(hold, info[f"g_{P}"], jnp.clip(jnp.nan_to_num(action[sl][6:]), 0.0, 1.0))
            ctrl = ctrl.at[s.ee_act].set(mjx_arm.ee_ctrl(s, g))
            info[f"pt_{P}"], info[f"Rt_{P}"], info[f"g_{P}"] = p_des, R_des, g
            targets.append((p_des, R_des))
        info["fault"] = fault
        d, monitored = self._physics(d.replace(ctrl=ctrl), targets)
        for s, (f, t) in zip(self.slots, monitored):
            info[f"fmon_{s.arm.prefix}"], info[f"tmon_{s.arm.prefix}"] = f, t
        info["steps"] = state.info["steps"] + 1
        info = self.task_update(d, info)
        return self._finish(d, info)

    def execute(self, state: State, actions) -> State:
        """Steps through actions [k, action_size]; once done, the state stays as it is."""

        def one(s, a):
            return tree_where(s.done > 0, s, self.step(s, a)), None

        return jax.lax.scan(one, state, actions)[0]

    # One compiled reset and control period per physics config, shared by demo recording, the
    # actor, evaluation and tests (they nest in a user's jit/vmap too: see ``jit``).
    @property
    def jit_reset(self):
        sh = _shared(self)
        return _rendered(self, sh.reset, self.reset) if self.render_images else sh.reset

    @property
    def jit_step(self):
        sh = _shared(self)
        return _rendered(self, sh.step, self.step) if self.render_images else sh.step

    @property
    def jit_execute(self):
        return _cached((type(self), self.config, "execute"), lambda: jit(self.execute))

    def _finish(self, d, info, first: bool = False) -> State:
        succ = self.success(d, info).astype(jnp.float32)
        fail = self.failed(d, info)
        timeout = info["steps"] >= self.max_control_steps
        done = ((succ > 0) | fail | timeout | (info["fault"] != mjx_arm.FAULT_NONE)).astype(jnp.float32)
        obs = {"state": self.state_vector(d, info), "privileged": self.privileged_vector(d, info)}
        metrics = {k: jnp.asarray(v, jnp.float32) for k, v in self.task_metrics(d, info).items()}
        metrics["failed"] = fail.astype(jnp.float32)
        metrics["fault"] = info["fault"].astype(jnp.float32)  # robots.mjx_arm.FAULTS: why the arm was stopped
        # Ended by the time limit alone (a truncation: the task neither succeeded nor failed).
        metrics["truncated"] = (timeout & (succ <= 0) & ~fail & (info["fault"] == mjx_arm.FAULT_NONE)).astype(
            jnp.float32
        )
        return State(d, obs, succ, done, succ, metrics, info)

    # -- observations ---------------------------------------------------------
    def state_vector(self, d, info):
        out = []
        for s in self.slots:
            P = s.arm.prefix
            f, t = self.wrench(d, s)
            out.append(state_vector(info[f"p0_{P}"], info[f"R0_{P}"], self.arm_state(d, s), f, t, self.ee_state(d, s)))
        return jnp.concatenate(out).astype(jnp.float32)

    def privileged_vector(self, d, info):
        """Each arm's TCP (world), the tool's rotation from its home orientation (rotation vector,
        world) and commanded end-effector state, the task's offsets at three scales, then the
        task's own vector.

        The tool's rotation is here because the experts turn it back to its home orientation,
        while the state's pose is relative to the episode's start pose (the home one in these
        tasks' resets, not so on an arm that starts where the last episode left it).

        The commanded state is what the scripted experts (and an operator) act on besides the
        geometry: leaving it out would make their behaviour depend on unobserved state. Each
        offset comes raw (metres) and squashed as tanh(x / s) for each s in OFFSET_SCALES: a
        standardised raw offset spans the whole workspace, so the millimetres that decide a grasp
        or an insertion would be a hundredth of its unit; the squashed copies resolve them.
        """
        poses = [self.tcp_world(d, s) for s in self.slots]
        tcp = [p for p, _ in poses]
        turn = [so3.log(jnp.asarray(home[1]) @ R.T) for (_, R), home in zip(poses, self._home_tcp)]
        cmd = [jnp.asarray(info[f"g_{s.arm.prefix}"], jnp.float32) for s in self.slots]
        offs = [jnp.asarray(o, jnp.float32) for o in self.offsets(d, info)]
        fine = [jnp.tanh(o / s) for s in OFFSET_SCALES for o in offs]
        return jnp.concatenate(tcp + turn + cmd + offs + fine + [jnp.ravel(self.privileged(d, info))]).astype(
            jnp.float32
        )

    # -- helpers for experts ------------------------------------------------------
    def world_to_base(self, d, s: ArmSlot, v_world):
        return self.base_frame(d, s)[1].T @ v_world

    def arm_deltas(self, d, s: ArmSlot, p, R, goal, vmax, horizon: int, R_home=None, rot_share: float = 1.0):
        """An expert's arm part of a chunk [horizon, 6] in the arm's base frame: translation moving
        ``p`` towards ``goal`` at most ``vmax`` per step, and a rotation from ``R`` back to
        ``R_home`` (default: the first arm's home tool orientation) spread smoothly over the chunk,
        at most ``ROT_STEP`` rad a step. Every step of the chunk carries its share of the command,
        as a teleoperator's would: a chunk then looks the same whichever control step it starts
        at, which a policy that sees no step counter needs."""
        dp_w = expert_path(p, goal, vmax, horizon)
        R_home = jnp.asarray(self._home_tcp[0][1]) if R_home is None else R_home
        # Small-angle path in the log domain: the remaining error shrinks by each step's share.
        dr_w = expert_path(jnp.zeros(3), so3.log(R_home @ R.T), ROT_STEP, horizon, share=rot_share)
        Rb = self.base_frame(d, s)[1]
        return jnp.concatenate([dp_w @ Rb, dr_w @ Rb], -1)

    # -- rendering (host side, envs/render.py) -------------------------------------------
    def render(self, data, cameras=None) -> dict:
        """Images (uint8 H x W x 3) of one env's mjx.Data (or anything with qpos, mocap_pos and
        mocap_quat) from every scene camera, wrist cameras first; host-side, not jittable."""
        return self.renderer(data, cameras)

    def close_renderer(self) -> None:
        self.renderer.close()
