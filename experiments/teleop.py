"""Record teleoperated demonstrations or live corrections in simulation (Section III-D), stream/demos.py format.

    python -m experiments.teleop --task=rubber_stopper_insertion --interface=keyboard --out=/tmp/kb_demos
    python -m experiments.teleop --interface=master_sim --mode=correct --out=/tmp/master_corrections

--mode=demo: the operator drives every step (intervened = 0, proposal = action,
as for any demonstration). --mode=correct: a policy (the task's scripted
expert with --policy_error_m of lateral error; in the plain scene a slow
reach) proposes chunks of which H_e = 3 steps execute; the operator takes
over and hands back, and every step records the policy's proposal, the
executed action and whether the operator produced it.

--sim=mjx runs the envs/ task (compiling it takes a minute or two on CPU);
--sim=mujoco a plain robots.scene platform with the same controller in C
MuJoCo (no task objects, success always 0); auto tries mjx, falls back to
mujoco if the task cannot be built.

With a display the MuJoCo viewer shows the slave and, for the keyboard,
passes its keys to the interface (INSERT take over, DELETE hand back, END
coarse/fine, HOME gripper, arrows / page keys / keypad move; see
robots/teleop/keyboard.py). Without one (the default when DISPLAY is unset,
or --headless) a scripted key sequence (--keys) or the scripted master
trajectory replaces the operator. The keyboard's task frame is the world
frame of the scene, as an operator looking at the table sees it.
--interface=master_sim always follows its scripted operator (take-over at
--takeover_step, waiting until the master has caught up with the slave);
with a display the viewer only shows it. --interface=master_hw (needs a
display and dynamixel-sdk) takes INSERT / DELETE from the viewer as take-over
and hand-back.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import numpy as np
from absl import flags, logging

from experiments import cli
from robots import so3
from robots.interface import Representation, SafeCommander
from robots.teleop import (
    KeyboardTeleop,
    MasterTeleop,
    MisalignedMaster,
    MjSlave,
    OperatorScript,
    ScriptedKeys,
    SimMaster,
    SlaveKinematics,
    Tremor,
)
from stream.demos import DemoWriter

DT = 1.0 / 15.0
H_E = 3
DEFAULT_KEYS = {
    "demo": "UP*10,LEFT*6,PAGE_DOWN*10,END,PAGE_DOWN*5,KP_7*5,END,HOME,_*5,PAGE_UP*8,_*3",
    "correct": "_*12,INSERT,DOWN*4,END,RIGHT*6,PAGE_DOWN*4,_*2,DELETE,_*12",
}
# Operator intent for the simulated master: joint offsets (rad) from where the operator grabs it.
DEFAULT_MASTER = {
    "demo": [
        (1.5, [0.10, -0.06, 0.08, 0.02, 0.0, 0.10], None),
        (0.5, [0.10, -0.06, 0.08, 0.02, 0.0, 0.10], 1.0),
        (1.0, [0.10, -0.10, 0.12, 0.04, 0.0, 0.10], None),
    ],
    "correct": [(1.0, [0.04, -0.03, 0.03, 0.0, 0.02, 0.05], None), (0.4, [0.04, -0.03, 0.03, 0.0, 0.02, 0.05], None)],
}


@dataclasses.dataclass
class Config:
    task: str = "rubber_stopper_insertion"
    interface: str = "keyboard"  # keyboard | master_sim | master_hw
    out: str = "/tmp/teleop_demos"
    mode: str = "demo"  # demo | correct
    sim: str = "auto"  # auto | mjx | mujoco
    headless: bool = True
    keys: str = ""  # scripted key sequence; "" = the default for the mode
    layout: str = "nav"
    episodes: int = 1
    steps: int = 0  # control steps per episode; 0 = the script's length (600 live)
    seed: int = 0
    master_scale: float = 0.5
    tremor_rad: float = 0.001
    tremor_hz: float = 9.0
    takeover_step: int = 12  # scripted master take-over (mode=correct)
    policy_error_m: float = 0.002
    port: str = "/dev/ttyUSB0"  # master_hw
    realtime: bool = False  # pace headless runs at 15 Hz too

    def check(self):
        for name, allowed in (
            ("interface", ("keyboard", "master_sim", "master_hw")),
            ("mode", ("demo", "correct")),
            ("sim", ("auto", "mjx", "mujoco")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"--{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.interface == "master_hw" and self.headless:
            raise ValueError("--interface=master_hw needs a display (its take-over keys come from the viewer)")
        if self.episodes < 1 or self.steps < 0:
            raise ValueError("--episodes must be >= 1 and --steps >= 0")


@dataclasses.dataclass
class Obs:
    state: np.ndarray
    privileged: np.ndarray
    p: np.ndarray  # TCP in the arm base frame
    R: np.ndarray
    q: np.ndarray  # arm joint angles
    done: bool
    success: bool
    stop_reason: str | None = None  # why the safety layer stopped the arm (the episode ends)


class PlainSim:
    """robots.scene platform in C MuJoCo (robots/teleop/mjslave.MjSlave); the policy reaches a fixed offset."""

    name = "plain_ur5e_pgi"
    instruction = "move the tool (no task objects)"

    def __init__(self):
        self.slave = MjSlave()
        self.mounted = self.slave.scene.arms[0]
        self.m, self.d = self.slave.m, self.slave.d
        self.action_size = self.slave.action_size
        self.base_R = self.d.xmat[self.slave.arm.base].reshape(3, 3).copy()  # base axes in world

    def reset(self, seed: int) -> Obs:
        self.slave.reset()
        self.goal = self.slave.p0 + np.random.default_rng(seed).uniform(-0.04, 0.04, 3)
        return self.observe()

    def observe(self) -> Obs:
        p, R = self.slave.tcp()
        why = self.slave.stopped
        return Obs(self.slave.state(), self.slave.privileged(), p, R, self.slave.q(), why is not None, False, why)

    def policy_chunk(self, obs: Obs, t: int) -> np.ndarray:
        step = np.clip(self.goal - obs.p, -0.002, 0.002)
        return np.tile(np.concatenate([step, np.zeros(3), [0.0]]), (10, 1))

    def step(self, u) -> Obs:
        self.slave.step(u)
        return self.observe()

    def sync_viewer(self):
        pass  # the viewer shows self.d itself


class MjxSim:
    """The envs/ task under jit; host-side copies for the recorder and the viewer."""

    def __init__(self, task: str, policy_error_m: float):
        import jax
        import mujoco

        import envs

        self.jax, self.mujoco, self.envs = jax, mujoco, envs
        self.env = envs.make(task)
        self.name, self.instruction = task, self.env.instruction
        self.action_size = self.env.action_size
        if len(self.env.slots) != 1:
            raise ValueError(f"teleoperation of {task} needs one arm; it has {len(self.env.slots)}")
        self.slot = self.env.slots[0]
        self.mounted = self.slot.arm
        self.m = self.env.mj_model
        self.d = mujoco.MjData(self.m)
        self._reset, self._step = jax.jit(self.env.reset), jax.jit(self.env.step)
        policy = envs.scripted_expert(task, policy_error_m, env=self.env)
        self._policy = jax.jit(lambda s, k: policy(s, k))
        mujoco.mj_forward(self.m, self.d)  # the base is fixed: any pose gives its axes
        self.base_R = self.d.xmat[self.slot.base].reshape(3, 3).copy()

    def reset(self, seed: int) -> Obs:
        self.key = self.jax.random.key(seed)
        logging.info("compiling %s reset/step (first episode only)", self.name)
        self.s = self._reset(self.key)
        return self.observe()

    def observe(self) -> Obs:
        s = self.s
        x = np.asarray(s.obs["state"], float)
        arm = s.info["arms"][0]
        p0, R0 = np.asarray(arm.p0, float), np.asarray(arm.R0, float)
        # Eq. 21 x_rel is the base-frame delta from the episode start: undo it for the absolute pose
        p, R = p0 + x[:3], so3.exp(x[3:6]) @ R0
        q = np.asarray(s.data.qpos)[self.slot.qadr].astype(float)
        return Obs(
            x,
            np.asarray(s.obs["privileged"], float),
            p,
            R,
            q,
            bool(s.done > 0),
            bool(s.success > 0),
            self.envs.stop_reason(s),
        )

    def policy_chunk(self, obs: Obs, t: int) -> np.ndarray:
        return np.asarray(self._policy(self.s, self.jax.random.fold_in(self.key, t)), float)

    def step(self, u) -> Obs:
        self.s = self._step(self.s, np.asarray(u, np.float32))
        return self.observe()

    def sync_viewer(self):
        self.d.qpos[:] = np.asarray(self.s.data.qpos)
        self.mujoco.mj_forward(self.m, self.d)


def make_sim(cfg: Config):
    if cfg.sim in ("auto", "mjx"):
        try:
            return MjxSim(cfg.task, cfg.policy_error_m)
        except Exception as e:  # envs/ may lack the task; the plain scene still exercises the interfaces
            if cfg.sim == "mjx":
                raise
            logging.warning(
                "task %s unavailable in envs/ (%s: %s); recording in the plain ur5e_pgi scene",
                cfg.task,
                type(e).__name__,
                e,
            )
    return PlainSim()


class Live:
    """The viewer session: forwards its keys to this episode's keyboard, or collects take-over / hand-back
    (INSERT / DELETE) for a master, and paces the loop at 15 Hz."""

    def __init__(self, sim):
        import mujoco.viewer

        from robots.teleop.keyboard import KEYCODES

        self.codes = {KEYCODES["INSERT"]: "take_over", KEYCODES["DELETE"]: "hand_back"}
        self.keyboard = None
        self.pending: list[str] = []
        self.viewer = mujoco.viewer.launch_passive(sim.m, sim.d, key_callback=self.key_callback)
        self.clock = time.perf_counter()

    def key_callback(self, keycode: int) -> None:
        if self.keyboard is not None:
            self.keyboard.key_callback(keycode)
        elif keycode in self.codes:
            self.pending.append(self.codes[keycode])

    def events(self) -> list[str]:
        ev, self.pending = self.pending, []
        return ev

    def show(self, sim) -> bool:
        """Draw the new state and wait for the next control tick; False once the window is closed."""
        if not self.viewer.is_running():
            return False
        sim.sync_viewer()
        self.viewer.sync()
        pace(self)
        return True

    def close(self):
        self.viewer.close()


def pace(holder) -> None:
    holder.clock = getattr(holder, "clock", time.perf_counter())
    time.sleep(max(0.0, DT - (time.perf_counter() - holder.clock)))
    holder.clock = time.perf_counter()


def align(tele: MasterTeleop, device, q_slave, tol: float, max_s: float = 3.0) -> None:
    """Let the master follow the standing slave until aligned (a hardware master starts anywhere)."""
    for _ in range(int(max_s / DT)):
        if np.abs(tele.slave_angles() - q_slave).max() < tol:
            return
        tele.follow(q_slave)
        device.advance(DT)
        if isinstance(device, SimMaster):
            continue
        time.sleep(DT)


def record_episode(cfg: Config, sim, ep: int, live: Live | None = None, hw=None) -> dict:
    obs = sim.reset(cfg.seed + ep)
    commander = SafeCommander(Representation(n_gripper=sim.action_size - 6))
    demo = cfg.mode == "demo"
    kb = script = tele = device = None
    if cfg.interface == "keyboard":
        # the task frame is the world: columns = world axes in the arm base frame
        kb = KeyboardTeleop(
            Representation(n_gripper=sim.action_size - 6), layout=cfg.layout, task_R=sim.base_R.T, always_engaged=demo
        )
        if live is not None:
            live.keyboard = kb
        if cfg.headless or cfg.keys:
            script = ScriptedKeys(kb, cfg.keys or DEFAULT_KEYS[cfg.mode])
        steps = cfg.steps or (len(script.steps) if script else 600)
    else:
        if sim.mounted.arm != "ur5e":
            raise ValueError(f"the master arm is UR5e-isomorphic; {sim.name} uses {sim.mounted.arm}")
        kin = SlaveKinematics(sim.mounted.arm, sim.mounted.ee)
        if cfg.interface == "master_sim":
            op = OperatorScript(DEFAULT_MASTER[cfg.mode], Tremor(cfg.tremor_rad, cfg.tremor_hz, seed=cfg.seed + ep))
            device = SimMaster(cfg.master_scale, operator=op, q0=obs.q)
        else:
            device = hw
        tele = MasterTeleop(device, kin)
        align(tele, device, obs.q, 0.5 * tele.align_tol)
        start = 0 if demo else cfg.takeover_step
        hold = math.ceil((device.operator.duration + 0.2) / DT) if cfg.interface == "master_sim" else 0
        steps = cfg.steps or (start + hold + (0 if demo else 20) if cfg.interface == "master_sim" else 600)

    rec = {k: [] for k in ("actions", "proposal", "intervened")}
    states, privs = [obs.state], [obs.privileged]
    chunk, k, taken = None, H_E, None
    for t in range(steps):
        # -- the policy's proposal (corrections mode) ------------------------------------
        proposal = None
        if not demo:
            if k >= H_E:
                chunk, k = sim.policy_chunk(obs, t), 0
            proposal = commander.clip_action(chunk[k])
            k += 1
        # -- the operator ------------------------------------------------------------------
        if kb is not None:
            if script is not None:
                script.step()
            kb.poll()
            engaged = kb.engaged
            u_op = kb.action(obs.R) if engaged else None
        else:
            if cfg.interface == "master_sim":
                # the simulated operator reaches for the master at ``start`` and lets go ``hold`` steps later
                events = (["take_over"] if t >= start and taken is None else []) + (
                    ["hand_back"] if not demo and taken is not None and t == taken + hold else []
                )
            else:
                events = live.events()
            if demo and t == 0 and "take_over" not in events:
                events.append("take_over")
            for e in events:
                if e == "take_over" and not tele.engaged:
                    try:
                        tele.take_over(obs.q, gripper=rec["actions"][-1][6] if rec["actions"] else 0.0)
                        taken = t
                    except MisalignedMaster as err:
                        # a fast policy can outrun the servos; the operator waits for the master to catch up
                        if demo and t > 0 or not demo and t > start + 45:
                            raise
                        logging.info("step %d: %s; waiting", t, err)
                elif e == "hand_back":
                    tele.hand_back()
            engaged = tele.engaged
            if not engaged:
                tele.follow(obs.q)
            u_op = tele.action(obs.p, obs.R) if engaged else None
        u = u_op if engaged else proposal
        if u is None:
            raise RuntimeError("demo mode without an engaged operator")  # cannot happen: demos engage at t = 0
        u = commander.clip_action(u)
        if kb is not None:
            kb.sync(u)
        rec["actions"].append(u)
        rec["proposal"].append(u if proposal is None else proposal)
        rec["intervened"].append(float(engaged and not demo))
        obs = sim.step(u)
        if device is not None:
            device.advance(DT)
        states.append(obs.state)
        privs.append(obs.privileged)
        if live is not None:
            if not live.show(sim):
                break
        elif cfg.realtime:
            pace(sim)
        if obs.done:
            break
    return {
        "state": np.array(states),
        "privileged": np.array(privs),
        "actions": np.array(rec["actions"]),
        "proposal": np.array(rec["proposal"]),
        "intervened": np.array(rec["intervened"]),
        "success": obs.success,
        "stop_reason": obs.stop_reason,
    }


def record(cfg: Config) -> dict:
    cfg.check()
    sim = make_sim(cfg)
    writer = DemoWriter(cfg.out, task=sim.name, instruction=sim.instruction, action_size=sim.action_size)
    live = None if cfg.headless else Live(sim)
    hw = None
    if cfg.interface == "master_hw":
        from robots.teleop import DynamixelMaster

        hw = DynamixelMaster(cfg.port)  # opened once: its port outlives the episodes
    summary = {"out": cfg.out, "task": sim.name, "interface": cfg.interface, "mode": cfg.mode, "episodes": []}
    try:
        for ep in range(cfg.episodes):
            e = record_episode(cfg, sim, ep, live, hw)
            why = e.pop("stop_reason")
            idx = writer.add_episode(**e)
            summary["episodes"].append(
                {
                    "index": idx,
                    "steps": len(e["actions"]),
                    "intervened_steps": int(e["intervened"].sum()),
                    "success": bool(e["success"]),
                    "stop_reason": why,
                }
            )
            if why is not None:
                logging.warning("episode %d: the safety layer stopped the arm: %s", idx, why)
    finally:
        if live is not None:
            live.close()
        if hw is not None:
            hw.close()
    writer.finalize()
    return summary


_F = {f.name: f for f in dataclasses.fields(Config)}
for _name, _f in _F.items():
    _d = _f.default
    if _name == "headless":
        flags.DEFINE_bool(_name, None, "Run without the viewer (default: when DISPLAY is unset).")
    elif isinstance(_d, bool):
        flags.DEFINE_bool(_name, _d, f"Config.{_name}")
    elif isinstance(_d, int):
        flags.DEFINE_integer(_name, _d, f"Config.{_name}")
    elif isinstance(_d, float):
        flags.DEFINE_float(_name, _d, f"Config.{_name}")
    else:
        flags.DEFINE_string(_name, _d, f"Config.{_name}")
FLAGS = flags.FLAGS


def main(argv):
    del argv
    kw = {n: getattr(FLAGS, n) for n in _F}
    if kw["headless"] is None:
        kw["headless"] = not os.environ.get("DISPLAY")
    print(json.dumps(record(Config(**kw))))


if __name__ == "__main__":
    cli.run(main)
