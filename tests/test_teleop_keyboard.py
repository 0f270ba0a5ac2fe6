"""Keyboard teleoperation: key -> Eq. 21 u_t, and u_t against the TCP motion it produced."""

import numpy as np
import pytest

from robots import so3
from robots.interface import Representation, SafetyLimits, apply_delta
from robots.teleop import KeyboardTeleop, KinematicSlave, MjSlave, ScriptedKeys, StepSizes, parse_script
from robots.teleop.keyboard import KEYCODES, LAYOUTS


def run(kb, script, slave=None):
    """Feed a script; returns the u_t of every step (and steps the slave with them)."""
    keys, us = ScriptedKeys(kb, script), []
    while not keys.done:
        keys.step()
        us.append(kb.action(None if slave is None else slave.tcp()[1]))
        if slave is not None:
            slave.step(us[-1])
    return np.array(us)


def test_increments_modes_and_gripper():
    kb = KeyboardTeleop()
    u = run(kb, "UP,INSERT,UP,LEFT+PAGE_DOWN,END,UP,KP_8,END,KP_7,HOME,DELETE,UP,HOME")
    assert u.shape == (13, 7)
    np.testing.assert_allclose(u[0], 0.0)  # not engaged: the press is ignored
    np.testing.assert_allclose(u[2, :6], [1e-3, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(u[3, :6], [0, 1e-3, -1e-3, 0, 0, 0])
    np.testing.assert_allclose(u[5, :6], [1e-4, 0, 0, 0, 0, 0])  # fine step
    np.testing.assert_allclose(u[6, :6], [0, 0, 0, np.deg2rad(0.1), 0, 0], atol=1e-15)
    np.testing.assert_allclose(u[8, :6], [0, 0, 0, 0, 0, np.deg2rad(1.0)], atol=1e-15)
    assert u[9, 6] == 1.0 and u[10, 6] == 1.0  # gripper closed, held after hand-back
    assert not kb.engaged and kb.ignored == 3  # UP twice and HOME while not engaged
    assert kb.drain_events() == ["take_over", "hand_back"]


def test_presses_accumulate_and_carry_over_the_step_limit():
    kb = KeyboardTeleop(always_engaged=True)
    u = run(kb, "UP+UP+UP+UP+UP+UP+UP+UP+UP+UP+UP+UP+UP+UP+UP,_,_")
    np.testing.assert_allclose(u[:, 0], [0.010, 0.005, 0.0], atol=1e-15)  # 15 mm at 10 mm per step
    kb.press(*["KP_8"] * 4)
    kb.press(*["KP_4"] * 4)
    for _ in range(3):
        u1 = kb.action()
        assert np.linalg.norm(u1[3:6]) <= SafetyLimits().max_rotation * (1 + 1e-12)
    assert np.allclose(kb.pending, 0.0, atol=1e-12)


def test_task_frame_and_tool_frame():
    Rz = so3.exp([0, 0, np.pi / 2])  # task x along base y
    kb = KeyboardTeleop(task_R=Rz, always_engaged=True)
    np.testing.assert_allclose(run(kb, "UP")[0, :3], [0, 1e-3, 0], atol=1e-15)
    # a tool-frame action must move the TCP where the base-frame one does
    R_tcp = so3.exp([0.3, -0.2, 1.0])
    base, tool = KeyboardTeleop(always_engaged=True), KeyboardTeleop(Representation(frame="tool"), always_engaged=True)
    for k in (base, tool):
        k.press("UP", "PAGE_UP", "KP_4")
    ub, ut = base.action(), tool.action(R_tcp)
    pb, Rb = apply_delta(np.zeros(3), R_tcp, ub[:6], "base")
    pt, Rt = apply_delta(np.zeros(3), R_tcp, ut[:6], "tool")
    np.testing.assert_allclose(pb, pt, atol=1e-15)
    np.testing.assert_allclose(Rb, Rt, atol=1e-12)
    with pytest.raises(ValueError, match="R_tcp"):
        tool.action()


def test_viewer_callback_and_letters_layout():
    kb = KeyboardTeleop(layout="letters")
    for code in (KEYCODES["I"], KEYCODES["W"], 999, KEYCODES["UP"]):  # 999, UP: not ours, ignored
        kb.key_callback(code)
    np.testing.assert_allclose(kb.action()[:3], [1e-3, 0, 0])
    assert kb.engaged


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="unknown key name"):
        KeyboardTeleop(layout={**LAYOUTS["nav"], "NOPE": "+x"})
    with pytest.raises(ValueError, match="unknown command"):
        KeyboardTeleop(layout={**LAYOUTS["nav"], "Q": "+w"})
    with pytest.raises(ValueError, match="binds no key"):
        KeyboardTeleop(layout={"UP": "+x"})
    with pytest.raises(ValueError, match="unknown layout"):
        KeyboardTeleop(layout="dvorak")
    with pytest.raises(ValueError, match="exceed the per-step limits"):
        KeyboardTeleop(steps=StepSizes(coarse_m=0.02))
    with pytest.raises(ValueError, match="positive"):
        KeyboardTeleop(steps=StepSizes(fine_m=-1e-4))
    with pytest.raises(ValueError, match="rotation"):
        KeyboardTeleop(task_R=np.diag([1.0, 1.0, -1.0]))
    kb = KeyboardTeleop()
    with pytest.raises(ValueError, match="not bound"):
        kb.press("Q")
    with pytest.raises(ValueError, match="unknown key name"):
        kb.press("up arrow")
    with pytest.raises(ValueError, match="unknown key name"):
        parse_script("UP,FOO*3")
    with pytest.raises(ValueError, match="repeat"):
        parse_script("UP*x")
    assert parse_script("UP*2, _ ,left+kp_4") == [["UP"], ["UP"], [], ["LEFT", "KP_4"]]


def test_actions_integrate_to_the_tcp_motion_exactly():
    """On a slave that reaches every target, the TCP moves by exactly the recorded u_t."""
    slave = KinematicSlave()
    p0, R0 = slave.tcp()
    kb = KeyboardTeleop(always_engaged=True)
    u = run(kb, "UP*3,LEFT*2,PAGE_DOWN,END,UP*5,RIGHT*7,KP_6*4,END,KP_7*2", slave)
    p, R = slave.tcp()
    np.testing.assert_allclose(p - p0, u[:, :3].sum(0), atol=1e-9)
    np.testing.assert_allclose(p - p0, [3e-3 + 5e-4, 2e-3 - 7e-4, -1e-3], atol=1e-9)
    # base-frame rotations compose on the left: R = Exp(u_N) ... Exp(u_1) R0
    Rexp = R0
    for uk in u:
        Rexp = so3.exp(uk[3:6]) @ Rexp
    np.testing.assert_allclose(R, Rexp, atol=1e-9)
    keyed = so3.exp([0, 0, 2 * np.deg2rad(1.0)]) @ so3.exp([0, -4 * np.deg2rad(0.1), 0])  # 4 fine -ry, 2 coarse +rz
    np.testing.assert_allclose(R @ R0.T, keyed, atol=1e-9)


def test_actions_match_the_motion_of_the_force_controlled_arm():
    """Torque-controlled arm in the ur5e_pgi scene (stepped as envs/ step): motion follows u_t."""
    slave = MjSlave()
    p0, _ = slave.tcp()
    kb = KeyboardTeleop(always_engaged=True)
    u = run(kb, "+".join(["UP"] * 4) + "*10,_*3", slave)  # 4 mm per step for 10 steps
    d = slave.tcp()[0] - p0
    cmd = u[:, :3].sum(0)
    # the arm covers most of each step's delta within the period (envs/arm_env.py: about 80%) ...
    assert 0.75 < d @ cmd / (cmd @ cmd) <= 1.0
    # ... along the commanded axis
    assert np.linalg.norm(d - (d @ cmd) / (cmd @ cmd) * cmd) < 0.05 * np.linalg.norm(cmd)
    np.testing.assert_allclose(slave.state()[:3], d, atol=1e-12)  # Eq. 21 x_rel is that displacement
    # fine steps move a tenth as far
    p1 = slave.tcp()[0]
    run(kb, "END," + "+".join(["UP"] * 4) + "*10,_*3", slave)
    d_fine = slave.tcp()[0] - p1
    assert 0.07 < d_fine[0] / d[0] < 0.13


def test_the_mujoco_slave_goes_through_the_safety_layer():
    from robots.interface import SafetyLimits, UnsafeCommand

    slave = MjSlave(limits=SafetyLimits(max_force=-1.0))  # any reading is "over the limit"
    p0, _ = slave.tcp()
    with pytest.raises(UnsafeCommand, match="non-finite"):
        slave.step(np.array([np.nan, 0, 0, 0, 0, 0, 0.0]))  # refused before anything moves
    np.testing.assert_array_equal(slave.tcp()[0], p0)
    for _ in range(3):
        slave.step(np.array([0.01, 0, 0, 0, 0, 0, 1.0]))
    assert slave.stopped and "force" in slave.stopped
    assert np.linalg.norm(slave.tcp()[0] - p0) < 1e-3 and slave.g.tolist() == [0.0]  # held, gripper as it was
    slave.reset()
    assert slave.stopped is None
    box = MjSlave(limits=SafetyLimits(workspace_lo=tuple(p0 - 0.002), workspace_hi=tuple(p0 + 0.002)))
    for _ in range(5):
        box.step(np.array([0.01, 0, 0, 0, 0, 0, 0.0]))
    assert box.stopped is None and box.tcp()[0][0] - p0[0] < 0.003  # the box clipped the targets
