"""Isomorphic master arm: servo configuration, scaled geometry, follow mode, joint motion -> u_t."""

import sys
import types

import numpy as np
import pytest

from robots import so3
from robots.teleop import (
    KinematicSlave,
    MasterTeleop,
    MisalignedMaster,
    MjSlave,
    OperatorScript,
    SimMaster,
    SlaveKinematics,
    Tremor,
    graded_servos,
    scaled_spec,
)
from robots.teleop import dynamixel as dxl
from robots.teleop.kinematics import check_scale
from robots.teleop.sim_master import master_mjcf

DT = 1 / 15
HOME = np.array(SlaveKinematics().spec.home)
DQ = np.array([0.06, -0.04, 0.05, 0.03, -0.04, 0.08])


@pytest.fixture(scope="module")
def kin():
    return SlaveKinematics()


def test_graded_servos():
    s = graded_servos()
    assert [x.model for x in s] == ["XM540", "XM540", "XC430-T240BB", "XC330-T288", "XC330-T288", "XC330-T288"]
    assert [x.id for x in s] == [1, 2, 3, 4, 5, 6] and all(x.ticks_per_rev == 4096 for x in s)
    j = s[1]
    for q in (-1.5707963, 0.0, 2.1):
        assert abs(j.to_rad(j.to_tick(q)) - q) <= j.rad_per_tick / 2
    lo, hi = s[2].limits_rad
    assert -np.pi < lo < -2.7 and 2.7 < hi < np.pi  # the elbow stops short of +-180 deg
    with pytest.raises(ValueError, match="id"):
        dxl.Servo("j", "XM540", 300)
    with pytest.raises(ValueError, match="zero_tick"):
        dxl.Servo("j", "XM540", 1, zero_tick=5000)
    with pytest.raises(ValueError, match="not finite"):
        dxl.check_reading([0, np.nan, 0, 0, 0, 0], s)
    with pytest.raises(ValueError, match="outside its range"):
        dxl.check_reading([0, 0, 3.1, 0, 0, 0], s)
    with pytest.raises(ValueError, match="shape"):
        dxl.check_reading([0, 0, 0], s)


@pytest.mark.parametrize("scale", [0.5, 1.3])
def test_scaled_master_has_the_slave_axes_and_scaled_positions(kin, scale):
    """Same angles: same TCP orientation, s times the TCP position (why no IK is needed)."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(master_mjcf(scale))
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = HOME + rng.uniform(-1, 1, 6)
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        p, R = kin.fk(q)
        np.testing.assert_allclose(d.site_xpos[site], scale * p, atol=1e-12)
        np.testing.assert_allclose(d.site_xmat[site].reshape(3, 3), R, atol=1e-12)
    spec = scaled_spec(kin.spec, scale)
    assert [l.joint for l in spec.links] == [l.joint for l in kin.spec.links]
    np.testing.assert_allclose(spec.links[1].mass, kin.spec.links[1].mass * scale**3)
    assert master_mjcf(scale).count('armature="0.01"') == 6
    for bad in (0.0, 0.1, 5.0, float("nan")):
        with pytest.raises(ValueError, match="scale factor"):
            check_scale(bad)
        with pytest.raises(ValueError, match="scale factor"):
            SimMaster(bad)


def follow_errors(feedforward):
    slave = MjSlave()
    master = SimMaster(0.5, operator=OperatorScript([(1.0, DQ, None)]), feedforward=feedforward)
    tele = MasterTeleop(master)
    errs = []
    for k in range(45):
        tele.follow(slave.q())
        slave.step(np.array([0.004, -0.003, 0.006, 0.0, 0.0, 0.01, 0.0]) if k < 30 else np.zeros(7))
        master.advance(DT)
        errs.append(np.abs(master.read() - slave.q()).max())
    assert np.abs(slave.q() - HOME).max() > 0.15  # the slave really moved
    return np.array(errs), tele, slave


def test_follow_mode_tracks_the_slave():
    """The policy drives the force-controlled slave; the master's servos follow its joint angles."""
    tick = graded_servos()[0].rad_per_tick
    errs, tele, slave = follow_errors(feedforward=True)
    assert errs[3:30].max() < 2 * tick  # keeps pace while the slave moves ...
    assert errs[-1] < tick  # ... and is aligned once it stops
    tele.take_over(slave.q())  # so a take-over is accepted
    lag, _, _ = follow_errors(feedforward=False)  # a plain position loop lags behind
    assert lag[3:30].min() > 5 * errs[3:30].max()


def test_take_over_needs_alignment_and_mode_errors():
    master = SimMaster(0.5, operator=OperatorScript([(1.0, DQ, None)]))
    tele = MasterTeleop(master)
    with pytest.raises(MisalignedMaster, match="joint 0"):
        tele.take_over(HOME + np.array([0.2, 0, 0, 0, 0, 0]))
    with pytest.raises(MisalignedMaster, match="mm off"):
        tele.take_over(HOME + np.array([0.03, 0, 0, 0, 0, 0]))  # within the joint tolerance, 1.5 cm at the TCP
    with pytest.raises(RuntimeError, match="take_over"):
        tele.action(*SlaveKinematics().fk(HOME))
    with pytest.raises(ValueError, match="finite"):
        tele.follow(HOME * np.nan)
    with pytest.raises(ValueError, match="limits"):
        tele.follow(HOME + np.array([0, 0, 4.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="finite"):
        tele.slave_angles([0, 0, np.inf, 0, 0, 0])
    tele.take_over(HOME)
    with pytest.raises(RuntimeError, match="follow"):
        tele.follow(HOME)
    with pytest.raises(RuntimeError, match="operator"):
        MasterTeleop(SimMaster(0.5)).take_over(HOME) or None


def operate(master, slave, tele, steps):
    us = []
    for _ in range(steps):
        us.append(tele.action(*slave.tcp()))
        slave.step(us[-1])
        master.advance(DT)
    return np.array(us)


@pytest.mark.parametrize("scale", [0.5, 1.3])
def test_master_motion_maps_to_the_slave_tcp_increment(kin, scale):
    """Operator moves the master by DQ; the recorded u_t sum to FK(q + DQ) - FK(q) on the slave, and the
    master's own TCP moved s times as far."""
    op = OperatorScript([(1.0, DQ, None), (0.3, DQ, 1.0)])
    master = SimMaster(scale, operator=op, quantize=False)
    slave = KinematicSlave(kin)
    tele = MasterTeleop(master, kin)
    pm0, Rm0 = master.tcp()
    p0, R0 = slave.tcp()
    tele.take_over(slave.q())
    u = operate(master, slave, tele, 30)
    qm = master.read()
    np.testing.assert_allclose(qm - HOME, DQ, atol=2e-3)  # the hand got there
    pe, Re = kin.fk(qm)
    p, R = slave.tcp()
    np.testing.assert_allclose(p, pe, atol=1e-9)  # the slave is where the master is
    np.testing.assert_allclose(p - p0, u[:, :3].sum(0), atol=1e-9)  # u_t integrate to the TCP motion
    pm, Rm = master.tcp()
    np.testing.assert_allclose((pm - pm0) / scale, pe - p0, atol=1e-6)  # scaled master displacement
    np.testing.assert_allclose(Rm @ Rm0.T, Re @ R0.T, atol=1e-6)  # same rotation
    assert u[0, 6] == 0.0 and u[-1, 6] == 1.0  # the operator's gripper command
    assert np.abs(u[0, :6]).max() < 1e-3  # an aligned take-over does not jump
    assert tele.clipped == 0


def test_quantised_readings_and_tremor_reach_the_actions(kin):
    def record(tremor, quantize=True):
        master = SimMaster(0.5, operator=OperatorScript([(2.0, 0 * DQ, None)], tremor), quantize=quantize)
        slave = KinematicSlave(kin)
        tele = MasterTeleop(master, kin)
        tele.take_over(slave.q())
        return operate(master, slave, tele, 30)

    still = record(Tremor(0.0))
    np.testing.assert_allclose(still[:, :6], 0.0, atol=1e-12)  # a still hand commands nothing
    shaky = record(Tremor(0.004, 9.0, seed=1), quantize=False)
    # the tremor (9 Hz, sampled at 15 Hz) shows up in the increments: mm-scale jitter at the TCP
    jitter = np.linalg.norm(shaky[:, :3], axis=1)
    assert 2e-4 < jitter.mean() < 5e-3
    with pytest.raises(ValueError, match="amplitude"):
        Tremor(-1.0)
    with pytest.raises(ValueError, match="frequency"):
        Tremor(0.001, 0.0)
    with pytest.raises(ValueError, match="waypoint 0"):
        OperatorScript([(1.0, [0, 0, np.nan, 0, 0, 0], None)])


def test_dynamic_slave_follows_the_master(kin):
    op = OperatorScript([(1.2, DQ, None)])
    master, slave = SimMaster(0.5, operator=op), MjSlave()
    tele = MasterTeleop(master, kin)
    tele.take_over(slave.q())
    operate(master, slave, tele, 40)
    p, R = slave.tcp()
    pe, Re = kin.fk(master.read())
    assert np.linalg.norm(p - pe) < 2e-3  # force-mode slave reaches the master's pose
    assert np.linalg.norm(so3.log(Re @ R.T)) < 0.01
    assert np.linalg.norm(pe - kin.fk(HOME)[0]) > 0.03  # and that was a real move
    tele.hand_back()
    assert not tele.engaged and master.mode == "follow"


class _FakeSdk(types.ModuleType):
    """Just enough of dynamixel_sdk to run DynamixelMaster against a register map."""

    COMM_SUCCESS = 0

    def __init__(self):
        super().__init__("dynamixel_sdk")
        self.regs = {}
        sdk = self

        class Port:
            def __init__(self, name):
                pass

            def openPort(self):
                return True

            def setBaudRate(self, b):
                return True

            def closePort(self):
                sdk.closed = True

        class Packet:
            def __init__(self, v):
                pass

            def write1ByteTxRx(self, port, i, addr, v):
                sdk.regs[(i, addr)] = v
                return 0, 0

            write4ByteTxRx = write1ByteTxRx

            def getTxRxResult(self, r):
                return "err"

            def getRxPacketError(self, e):
                return "err"

        class Read:
            def __init__(self, *a):
                pass

            def addParam(self, i):
                return True

            def txRxPacket(self):
                return 0

            def isAvailable(self, i, a, n):
                return True

            def getData(self, i, a, n):
                return sdk.regs.get((i, dxl.ADDR_PRESENT_POSITION), 2048)

        class Write:
            def __init__(self, *a):
                self.p = {}

            def clearParam(self):
                self.p = {}

            def addParam(self, i, data):
                self.p[i] = int.from_bytes(bytes(data), "little")
                return True

            def txPacket(self):
                for i, v in self.p.items():
                    sdk.regs[(i, dxl.ADDR_GOAL_POSITION)] = v
                return 0

        self.PortHandler, self.PacketHandler, self.GroupSyncRead, self.GroupSyncWrite = Port, Packet, Read, Write


def test_dynamixel_driver_against_a_fake_bus(monkeypatch):
    monkeypatch.setitem(sys.modules, "dynamixel_sdk", None)
    with pytest.raises(ImportError, match="dynamixel-sdk"):
        dxl.DynamixelMaster()
    fake = _FakeSdk()
    monkeypatch.setitem(sys.modules, "dynamixel_sdk", fake)
    servos = graded_servos()
    for s, q in zip(servos, HOME):
        fake.regs[(s.id, dxl.ADDR_PRESENT_POSITION)] = s.to_tick(q)
    hw = dxl.DynamixelMaster(servos=servos)
    assert all(fake.regs[(s.id, dxl.ADDR_TORQUE_ENABLE)] == 0 for s in servos)
    assert fake.regs[(3, dxl.ADDR_MIN_POSITION_LIMIT)] == servos[2].min_tick
    np.testing.assert_allclose(hw.read(), HOME, atol=servos[0].rad_per_tick)
    tele = MasterTeleop(hw)  # goes to follow mode: goal = present, then torque on
    assert all(fake.regs[(s.id, dxl.ADDR_TORQUE_ENABLE)] == 1 for s in servos)
    assert fake.regs[(1, dxl.ADDR_GOAL_POSITION)] == servos[0].to_tick(HOME[0])
    tele.follow(HOME + 0.1)
    assert fake.regs[(6, dxl.ADDR_GOAL_POSITION)] == servos[5].to_tick(HOME[5] + 0.1)
    tele.take_over(HOME)
    assert all(fake.regs[(s.id, dxl.ADDR_TORQUE_ENABLE)] == 0 for s in servos)
    fake.regs[(2, dxl.ADDR_PRESENT_POSITION)] = (-5) & 0xFFFFFFFF  # negative ticks: signed register
    with pytest.raises(ValueError, match="outside its range"):
        hw.read()
    hw.close()
    assert fake.closed
