"""Real-arm drivers against fakes of their vendor APIs (no hardware): the calls each makes, in order,
the controller law it sends, and what stops it. The servo loop is paced by the fakes' tick counts."""

import sys

import numpy as np
import pytest

from robots import so3
from robots.control import Gains, joint_torque, ur_force_mode_wrench
from robots.interface import ForceStop, UnsafeCommand
from robots.real.arm import ProtectiveStop, RealArm, run_episode
from robots.real.realsense import RealSenseCamera, observe, square_resize
from tests.fake_vendors import START_P, START_RV, FakeFranka, FakeUR, fake_realsense

STEP = np.array([0.002, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # 2 mm along x, gripper closed


@pytest.fixture
def ur(monkeypatch):
    fake = FakeUR()
    for name in ("rtde_receive", "rtde_control", "rtde_io", "dashboard_client"):
        monkeypatch.setitem(sys.modules, name, fake.module(name))
    return fake


def _ur_arm(dry_run=False, log=print):
    from robots.real.ur import URDriver

    return RealArm(URDriver("192.168.1.10", Gains(), dry_run=dry_run), log=log)


def test_ur_runs_eq19_in_force_mode_one_control_period_per_action(ur):
    arm = _ur_arm()
    q = arm.reset()
    assert q.shape == (19,) and np.allclose(q[:6], 0) and np.allclose(q[12:18], 0)
    assert ur.names()[:3] == ["RTDEReceiveInterface", "RTDEControlInterface", "zeroFtSensor"]
    q = arm.execute(np.stack([STEP] * 3))
    arm.halt()
    sent = [c for c in ur.calls if c[0] == "forceMode"]
    assert arm.ticks_per_period == 33 and len(sent) >= 3 * 33
    moving = [i for i, c in enumerate(sent) if np.abs(c[3]).max() > 0]
    # The loop held the start pose (zero wrench) from reset until the first target came.
    assert moving and len(sent) - moving[0] >= 3 * 33
    _, frame, selection, wrench, type_, limits, p_at = sent[moving[0]]
    assert frame == [0.0] * 6 and selection == [1] * 6 and type_ == 2  # base frame, every axis compliant
    g = Gains()
    want = ur_force_mode_wrench(
        START_P + STEP[:3], so3.exp(START_RV), p_at, so3.exp(START_RV), np.zeros(3), np.zeros(3),
        kp=g.kp, kv=g.kv, kr=g.kr, kw=g.kw, sat_p=g.sat_p, sat_v=g.sat_v, f_c=1.0,
    )  # fmt: skip
    np.testing.assert_allclose(wrench, want, atol=1e-9)
    assert limits == [g.sat_v] * 3 + [1.0] * 3
    assert ("setToolDigitalOut", 0, True) in ur.calls
    assert ur.p[0] > START_P[0] + 1e-3 and q[0] > 1e-3  # moved towards +x, and q_t's x_rel says so
    assert ur.names()[-1] == "forceModeStop"  # halted: back to position control
    arm.close()
    assert ur.names()[-3:] == ["stopScript", "control.disconnect", "receive.disconnect"]


def test_ur_an_unsafe_action_sends_nothing(ur):
    arm = _ur_arm()
    arm.reset()
    arm.halt()
    before = len(ur.names("forceMode"))
    for bad, says in [
        (STEP * [25, 1, 1, 1, 1, 1, 1], "translates"),
        (np.where(np.arange(7) == 1, np.nan, STEP), "non-finite"),
        (STEP * [1, 1, 1, 1, 1, 1, 2], "gripper"),
    ]:
        with pytest.raises(UnsafeCommand, match=says):
            arm.execute(bad[None])
    assert len(ur.names("forceMode")) == before
    arm.close()


def test_ur_a_wrist_force_over_the_limit_stops_holds_and_latches_until_recovered(ur):
    arm = _ur_arm()
    arm.reset()
    ur.force_after = (40, [0.0, 0.0, 60.0, 0.0, 0.0, 0.0])  # contact during the 2nd control period
    with pytest.raises(ForceStop, match="60 N"):
        arm.execute(np.stack([STEP] * 3))
    n = len(ur.names("forceMode"))
    assert ur.moving == 40 and ur.names()[-1] == "forceModeStop"
    with pytest.raises(ForceStop):
        arm.execute(STEP[None])  # latched: nothing moves
    assert len(ur.names("forceMode")) == n
    ur.force_after = None
    arm.recover()
    assert ur.names()[-3:] == ["closeSafetyPopup", "unlockProtectiveStop", "reuploadScript"]
    arm.reset()
    arm.execute(STEP[None])
    assert len(ur.names("forceMode")) > n
    arm.close()


def test_ur_a_protective_stop_ends_the_motion(ur):
    arm = _ur_arm()
    arm.reset()
    ur.refuse_after = 10
    with pytest.raises(ProtectiveStop, match="protective stop"):
        arm.execute(np.stack([STEP] * 2))
    assert ur.moving == 11 and ur.names()[-1] == "forceModeStop"
    arm.close()


def test_ur_dry_run_reads_and_prints_and_never_takes_control(ur):
    lines = []
    arm = _ur_arm(dry_run=True, log=lines.append)
    arm.reset()
    arm.execute(np.stack([STEP] * 2))
    arm.close()
    assert "RTDEControlInterface" not in ur.names() and not ur.names("forceMode", "setToolDigitalOut")
    assert sum("would send forceMode(wrench=" in s for s in lines) == 2


def test_run_episode_sends_the_state_and_images_and_reports_a_stop(ur):
    seen = []

    def infer(obs):
        seen.append(obs)
        return {"actions": np.stack([STEP * [1, 1, 1, 1, 1, 1, 1.05]] * 10)}  # gripper 1.05: clipped to 1

    arm = _ur_arm()
    out = run_episode(arm, infer, lambda: {"images/external": np.zeros((8, 8, 3), np.uint8)}, max_decisions=2)
    assert out["decisions"] == 2 and out["stop"] is None
    assert [sorted(o) for o in seen] == [["images/external", "state"]] * 2 and seen[0]["state"].shape == (19,)
    assert seen[1]["state"][0] > 1e-3  # the second decision sees the first's motion
    ur.force_after = (ur.moving + 5, [0.0, 0.0, 60.0, 0.0, 0.0, 0.0])
    out = run_episode(arm, infer, dict, max_decisions=5)
    assert out["decisions"] == 1 and "force stop" in out["stop"]
    ur.force_after = None
    arm.recover()
    # a policy's step beyond the limit is projected onto it, as the simulator does; a NaN is refused
    sent, execute = [], arm.execute
    arm.execute = lambda a: (sent.append(np.array(a)), execute(a))[1]
    far = run_episode(
        arm, lambda obs: {"actions": np.stack([STEP * [10, 1, 1, 1, 1, 1, 1]] * 10)}, dict, max_decisions=1
    )
    assert far["stop"] is None and sent[0].shape == (3, 7)
    np.testing.assert_allclose(sent[0][:, 0], 0.01)  # 2 cm a step asked, the 1 cm limit sent
    n = len(ur.names("forceMode"))
    with pytest.raises(UnsafeCommand, match="non-finite"):
        run_episode(arm, lambda obs: {"actions": np.full((10, 7), np.nan)}, dict, max_decisions=1)
    assert all(np.isfinite(c[3]).all() for c in ur.calls if c[0] == "forceMode") and ur.moving <= n + 1
    arm.close()


@pytest.fixture
def franka(monkeypatch):
    fake = FakeFranka()
    monkeypatch.setitem(sys.modules, "pylibfranka", fake.module())
    return fake


def test_franka_sends_eq20_torques_in_its_1khz_loop(franka):
    from robots.real.franka import FrankaDriver

    arm = RealArm(FrankaDriver("172.16.0.2", dry_run=False))
    q = arm.reset()
    assert np.allclose(q[12:18], 0)  # the wrench estimate is tared at reset
    arm.execute(STEP[None])
    arm.halt()
    assert arm.ticks_per_period == 67 and len(franka.torques) >= 67
    J = np.arange(42, dtype=float).reshape(6, 7, order="F")
    from robots.interface import TcpState

    tcp = TcpState(START_P, so3.exp(START_RV), (J @ np.full(7, 0.01))[:3], (J @ np.full(7, 0.01))[3:], J)

    def eq20(target):
        return joint_torque(
            "franka_impedance", Gains(), tcp, np.full(7, 0.1), target, so3.exp(START_RV),
            franka.q, np.full(7, 0.01), franka.q,
        )  # fmt: skip

    hold, move = eq20(START_P), eq20(START_P + STEP[:3])
    sent = np.stack([t for t, finished in franka.torques[:-1]])
    is_move = np.isclose(sent, move, atol=1e-9).all(1)
    # Every tick sent Eq. 20: towards the start pose until the action came, then its target.
    assert (is_move | np.isclose(sent, hold, atol=1e-9).all(1)).all() and is_move.sum() >= 67
    assert is_move[np.argmax(is_move) :].all() and not np.allclose(hold, move)
    assert franka.torques[-1][1] is True and not any(f for _, f in franka.torques[:-1])  # halt finishes
    assert [c[0] for c in franka.calls] == ["Robot", "start_torque_control"]
    arm.close()


def test_franka_a_control_exception_is_recovered_and_stops_the_motion(franka):
    from robots.real.franka import FrankaDriver

    arm = RealArm(FrankaDriver("172.16.0.2", dry_run=False))
    arm.reset()
    franka.fail_after = 10
    with pytest.raises(ProtectiveStop, match="cartesian_reflex"):
        arm.execute(np.stack([STEP] * 2))
    assert ("automatic_error_recovery",) in franka.calls
    arm.close()
    assert franka.calls[-1] == ("stop",)


# -- pyrealsense2 -------------------------------------------------------------------------------
def test_realsense_frames_become_the_simulators_image_keys(monkeypatch):
    frame = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    rs, calls = fake_realsense(frame)
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    cam = RealSenseCamera("123456", image_size=96)
    assert calls == [("enable_device", "123456"), ("enable_stream", "color", 640, 480, "rgb8", 30), ("start",)]
    img = observe({"external": cam})["images/external"]
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    sq = frame[:, 80:560]  # the centred 480 x 480 square, averaged over 5 x 5 blocks
    np.testing.assert_array_equal(img, sq.reshape(96, 5, 96, 5, 3).mean(axis=(1, 3)).round().astype(np.uint8))
    assert square_resize(frame, 100).shape == (100, 100, 3)  # nearest pixel where it does not divide
    cam.pipeline.arrive = False
    with pytest.raises(TimeoutError, match="camera 123456"):
        cam.frame()
    cam.close()
    assert calls[-1] == ("stop",)
    with pytest.raises(ValueError, match="uint8"):
        square_resize(frame.astype(np.float32), 96)


def test_a_missing_vendor_package_names_its_extra(monkeypatch):
    from robots.real.ur import URDriver

    monkeypatch.setitem(sys.modules, "rtde_receive", None)
    with pytest.raises(ImportError, match=r"\[ur\]"):
        URDriver("192.168.1.10")
