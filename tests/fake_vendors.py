"""Fakes of the vendor APIs the real-arm drivers use (ur-rtde, pylibfranka, pyrealsense2): just
enough of each to run a driver, recording the calls it makes (tests/test_robots_real.py)."""

import types

import numpy as np

from robots import so3

START_P, START_RV = np.array([0.45, 0.1, 0.3]), np.array([np.pi, 0.0, 0.0])


# -- ur-rtde ------------------------------------------------------------------------------------
class FakeUR:
    """One simulated UR: a TCP that yields to the commanded wrench, a scripted wrist wrench."""

    def __init__(self):
        self.p, self.rv = START_P.copy(), START_RV.copy()
        self.calls = []
        self.reads = 0
        self.force = np.zeros(6)
        # Events are counted in forceMode calls that move the arm (a nonzero wrench): holding the
        # start pose before the first action sends zero, however many ticks the loop runs.
        self.moving = 0
        self.force_after = None  # (moving calls, wrench): what the sensor reads from then on
        self.protective = False
        self.refuse_after = None  # moving calls accepted before a protective stop

    def module(self, name):
        ur = self

        class Receive:
            def __init__(self, host):
                ur.calls.append(("RTDEReceiveInterface", host))

            def getActualTCPPose(self):
                ur.reads += 1
                return [*ur.p, *ur.rv]

            def getActualTCPSpeed(self):
                return [0.0] * 6

            def getActualTCPForce(self):
                if ur.force_after is not None and ur.moving >= ur.force_after[0]:
                    return list(ur.force_after[1])
                return list(ur.force)

            def getActualQ(self):
                return [0.0, -1.57, 1.57, -1.57, -1.57, 0.0]

            def getActualQd(self):
                return [0.0] * 6

            def isProtectiveStopped(self):
                return ur.protective

            def disconnect(self):
                ur.calls.append(("receive.disconnect",))

        class Control:
            def __init__(self, host):
                ur.calls.append(("RTDEControlInterface", host))

            def forceMode(self, frame, selection, wrench, type_, limits):
                if np.abs(wrench).max() > 0:
                    ur.moving += 1
                if ur.refuse_after is not None and ur.moving > ur.refuse_after:
                    ur.protective = True
                if ur.protective:
                    return False
                ur.calls.append(("forceMode", frame, selection, list(wrench), type_, limits, ur.p.copy()))
                ur.p = ur.p + 2e-6 * np.asarray(wrench[:3])  # a compliant TCP moves along the force
                return True

            def forceModeStop(self):
                ur.calls.append(("forceModeStop",))
                return True

            def zeroFtSensor(self):
                ur.calls.append(("zeroFtSensor",))
                ur.force = np.zeros(6)
                return True

            def initPeriod(self):
                return "t0"

            def waitPeriod(self, t):
                assert t == "t0"

            def stopScript(self):
                ur.calls.append(("stopScript",))

            def disconnect(self):
                ur.calls.append(("control.disconnect",))

            def reuploadScript(self):
                ur.calls.append(("reuploadScript",))
                return True

        class IO:
            def __init__(self, host):
                pass

            def setToolDigitalOut(self, n, value):
                ur.calls.append(("setToolDigitalOut", n, value))

        class Dashboard:
            def __init__(self, host):
                pass

            def connect(self):
                ur.calls.append(("dashboard.connect",))

            def closeSafetyPopup(self):
                ur.calls.append(("closeSafetyPopup",))

            def unlockProtectiveStop(self):
                ur.calls.append(("unlockProtectiveStop",))
                ur.protective = False

            def disconnect(self):
                pass

        mod = types.ModuleType(name)
        mod.RTDEReceiveInterface, mod.RTDEControlInterface, mod.RTDEIOInterface = Receive, Control, IO
        mod.DashboardClient = Dashboard
        return mod

    def names(self, *kinds):
        return [c[0] for c in self.calls if not kinds or c[0] in kinds]


# -- pylibfranka --------------------------------------------------------------------------------
class FakeFranka:
    def __init__(self):
        self.calls, self.torques = [], []
        self.q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
        self.fail_after = None

    def state(self):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = so3.exp(START_RV), START_P
        return types.SimpleNamespace(
            O_T_EE=T.reshape(-1, order="F").tolist(),
            q=self.q.tolist(),
            dq=[0.01] * 7,
            O_F_ext_hat_K=[0.5, 0.0, 0.0, 0.0, 0.0, 0.0],
            robot_mode="RobotMode.kMove",
        )

    def module(self):
        fr = self

        class Torques:
            def __init__(self, tau):
                self.tau, self.motion_finished = list(tau), False

        class Active:
            def readOnce(self):
                return fr.state(), types.SimpleNamespace(to_sec=lambda: 0.001)

            def writeOnce(self, cmd):
                if fr.fail_after is not None and len(fr.torques) >= fr.fail_after:
                    raise RuntimeError("cartesian_reflex")
                fr.torques.append((np.asarray(cmd.tau), cmd.motion_finished))

        class Model:
            def zero_jacobian(self, s):
                return np.arange(42, dtype=float).reshape(6, 7, order="F").reshape(-1, order="F").tolist()

            def coriolis(self, s):
                return [0.1] * 7

        class Robot:
            def __init__(self, ip, cfg):
                fr.calls.append(("Robot", ip, cfg))

            def load_model(self):
                return Model()

            def read_once(self):
                return fr.state()

            def start_torque_control(self):
                fr.calls.append(("start_torque_control",))
                return Active()

            def automatic_error_recovery(self):
                fr.calls.append(("automatic_error_recovery",))

            def stop(self):
                fr.calls.append(("stop",))

        mod = types.ModuleType("pylibfranka")
        mod.Robot, mod.Torques = Robot, Torques
        mod.RealtimeConfig = types.SimpleNamespace(kEnforce="kEnforce", kIgnore="kIgnore")
        return mod


def fake_realsense(frame):
    """A pyrealsense2 module whose pipeline delivers ``frame``; and the list of calls made."""
    calls = []

    class Config:
        def enable_device(self, serial):
            calls.append(("enable_device", serial))

        def enable_stream(self, *args):
            calls.append(("enable_stream", *args))

    class Pipeline:
        arrive = True

        def start(self, cfg):
            calls.append(("start",))

        def try_wait_for_frames(self, timeout_ms):
            color = types.SimpleNamespace(get_data=lambda: frame)
            return self.arrive, types.SimpleNamespace(get_color_frame=lambda: color)

        def stop(self):
            calls.append(("stop",))

    rs = types.ModuleType("pyrealsense2")
    rs.pipeline, rs.config = Pipeline, Config
    rs.stream, rs.format = types.SimpleNamespace(color="color"), types.SimpleNamespace(rgb8="rgb8")
    return rs, calls
