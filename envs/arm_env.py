"""Arms under Cartesian control in MJX: the base every task subclasses.

``step`` advances one 15 Hz control period: the action u_t (Eq. 21: per arm [delta pose 6,
end-effector command n_g], the delta in the arm's base axes) moves each arm's Cartesian target,
then the physics runs ``substeps`` steps of ``timestep`` seconds (33 x 2 ms by default), the
controller computing joint torques in every substep: UR5e arms use the force-mode wrench of
Eq. 19 (tau = J^T w + gravity/Coriolis), the FR3 the impedance law of Eq. 20.

Targets (Eq. 22, step mode, base frame): each delta is applied to the TCP pose measured at the
start of the control period ("relative to the preceding-step TCP pose", Section III-D), after
clipping to the safety limits of robots.interface.SafetyLimits (1 cm, 0.05 rad per step) and the
target to its workspace box. A blocked arm therefore presses with about K_p |delta| and never
winds up; in free space it covers about 80% of each delta within the period (tau = K_v/K_p).
Every command passes that safety layer (robots.mjx_arm.guarded_target) before anything moves: a
non-finite command is refused and a wrist wrench over the force/torque limit (averaged over the
last control period, as a robot's force monitor filters its F/T signal: one contact-solver
substep is no collision) is a protective stop; either holds the arms and ends the episode, and
``info["fault"]`` (``metrics["fault"]``, ``envs.stop_reason``) says why.

Each arm's episode state is an ``ArmInfo`` in ``info["arms"]`` (slot order). The arms' ids,
readings (TCP state, wrist wrench, gripper), controllers and IK are robots/mjx_arm.py's; camera
images envs/render.py's; compiled functions envs/compile.py's. A task is a small subclass (see
rubber_stopper_insertion.py) supplying the hooks of envs/base.py.
"""

from __future__ import annotations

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
from robots.scene import MountedArm, Scene, Table, end_effector_contacts_only, platform

from . import compile as envc
from .base import CONTROL_HZ, Env, EnvConfig, State
from .experts import ROT_STEP, expert_path
from .geometry import BIT_A, BIT_B, BIT_C, BIT_PAD, BIT_ROBOT
from .render import Renderer, rendered, with_host_images, with_images

# Length scales (m) of the squashed copies of a task's offsets in the privileged vector: the
# approach (centimetres) and the alignment (millimetres) a precise task's behaviour turns on.
OFFSET_SCALES = (0.01, 0.001)


@struct.dataclass
class ArmInfo:
    """One arm's episode state (base frame): the episode's start TCP pose (Eq. 21's reference), the
    Cartesian target and end-effector command of the last control period, and the wrist force and
    torque averaged over it (what the safety layer monitors)."""

    p0: jax.Array
    R0: jax.Array
    pt: jax.Array
    Rt: jax.Array
    g: jax.Array
    fmon: jax.Array
    tmon: jax.Array


class ArmEnv(Env):
    """Arms of a robots.scene platform under Cartesian control; tasks set the class constants below."""

    platform = "ur5e_pgi"
    # objects that must not touch the robot's arm links: arm-link and housing collisions are off
    keep_robot_geoms = ("pad",)
    operator_interface = "keyboard"  # how the simulated operator corrects (envs/operator.py)
    view_object: tuple[str, ...] = ()  # bodies of the manipulated object, and of its target
    view_target: tuple[str, ...] = ()  # (envs/cameras.py: what the cameras must show)
    work_area = (-0.06, 0.09, 0.14)  # where the external camera looks: m from the table top's centre

    def __init__(self, config: EnvConfig | None = None, **overrides):
        super().__init__(config, **overrides)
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
        self.privileged_size = envc.shared(self).privileged_size

    # -- arm hooks (a task may override them) ------------------------------------
    def default_gains(self, arm: MountedArm) -> Gains:
        return Gains()

    def _ids(self, m: mujoco.MjModel) -> None:
        """Look up task ids after compiling (robots.sim.Names)."""

    def initial_ee_command(self, s: ArmSlot) -> jax.Array:
        """The end-effector command an arm starts each episode with (a hand already holding a tool)."""
        return jnp.zeros(s.n_g)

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
        s = self.physics_reset(rng)
        return with_images(self.renderer, s) if self.render_images else s

    def step(self, state: State, action) -> State:
        s = self.physics_step(state, action)
        return with_images(self.renderer, s) if self.render_images else s

    def with_host_images(self, s: State) -> State:
        """``s`` with obs["images"] rendered here on the host (what the callback in ``step`` renders)."""
        return with_host_images(self.renderer, s)

    def physics_reset(self, rng) -> State:
        """``reset`` without the cameras."""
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
        g0 = [self.initial_ee_command(s) for s in self.slots]
        for s, g in zip(self.slots, g0):
            ctrl = ctrl.at[s.ee_act].set(mjx_arm.ee_ctrl(s, g))
        d = mjx.forward(
            self.mx, self.place_mocap(self._data0.replace(qpos=qpos, qvel=jnp.zeros(self.mx.nv), ctrl=ctrl), info)
        )
        arms = []
        for s, g in zip(self.slots, g0):
            m = self.arm_state(d, s)
            f, t = self.wrench(d, s)
            arms.append(ArmInfo(p0=m.p, R0=m.R, pt=m.p, Rt=m.R, g=g, fmon=f, tmon=t))
        info["arms"] = tuple(arms)
        info = self.task_update(d, info)
        return self._finish(d, info, first=True)

    def physics_step(self, state: State, action) -> State:
        """``step`` without the cameras."""
        d, info = state.data, dict(state.info)
        action = jnp.asarray(action, jnp.float32)
        targets, ctrl, fault = [], d.ctrl, state.info["fault"]
        # Every command passes the safety layer before anything moves (mjx_arm.guarded_target);
        # a fault on any arm holds every arm, ends the episode and stays in info["fault"].
        checked = []
        for s, sl, a in zip(self.slots, self.action_slices(), info["arms"]):
            m = self.arm_state(d, s)
            p, R = m.p, m.R
            p_des, R_des, why = mjx_arm.guarded_target(p, R, action[sl], a.fmon, a.tmon, self.limits)
            fault = jnp.maximum(fault, why)
            checked.append((p, R, p_des, R_des))
        hold = fault != mjx_arm.FAULT_NONE
        arms = []
        for s, sl, a, (p, R, p_des, R_des) in zip(self.slots, self.action_slices(), info["arms"], checked):
            p_des, R_des = jnp.where(hold, p, p_des), jnp.where(hold, R, R_des)
            g = jnp.where(hold, a.g, jnp.clip(jnp.nan_to_num(action[sl][6:]), 0.0, 1.0))
            ctrl = ctrl.at[s.ee_act].set(mjx_arm.ee_ctrl(s, g))
            arms.append(a.replace(pt=p_des, Rt=R_des, g=g))
            targets.append((p_des, R_des))
        d_new, monitored = self._physics(d.replace(ctrl=ctrl), targets)
        # A step whose physics came out non-finite is undone and ends the episode: no NaN ever
        # reaches an observation, a context or a stored transition.
        finite = jnp.all(jnp.isfinite(d_new.qpos)) & jnp.all(jnp.isfinite(d_new.qvel))
        finite &= jnp.all(jnp.stack([jnp.all(jnp.isfinite(jnp.stack(w))) for w in monitored]))
        d = envc.tree_where(finite, d_new, d)
        info["fault"] = jnp.where(finite | (fault != mjx_arm.FAULT_NONE), fault, mjx_arm.FAULT_DIVERGED)
        monitored = [
            (jnp.where(finite, f, a.fmon), jnp.where(finite, t, a.tmon)) for a, (f, t) in zip(info["arms"], monitored)
        ]
        info["arms"] = tuple(a.replace(fmon=f, tmon=t) for a, (f, t) in zip(arms, monitored))
        info["steps"] = state.info["steps"] + 1
        info = self.task_update(d, info)
        return self._finish(d, info)

    def execute(self, state: State, actions) -> State:
        """Steps through actions [k, action_size]; once done, the state stays as it is."""

        def one(s, a):
            return envc.tree_where(s.done > 0, s, self.step(s, a)), None

        return jax.lax.scan(one, state, actions)[0]

    # One compiled reset and control period per physics config, shared by demo recording, the
    # actor, evaluation and tests (they nest in a user's jit/vmap too: see envs.compile.jit).
    @property
    def jit_reset(self):
        sh = envc.shared(self)
        return rendered(self.renderer, sh.reset, self.reset) if self.render_images else sh.reset

    @property
    def jit_step(self):
        sh = envc.shared(self)
        return rendered(self.renderer, sh.step, self.step) if self.render_images else sh.step

    @property
    def jit_execute(self):
        return envc.cached((type(self), self.config, "execute"), lambda: envc.jit(self.execute))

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
        for s, a in zip(self.slots, info["arms"]):
            f, t = self.wrench(d, s)
            out.append(state_vector(a.p0, a.R0, self.arm_state(d, s), f, t, self.ee_state(d, s)))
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
        cmd = [jnp.asarray(a.g, jnp.float32) for a in info["arms"]]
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
