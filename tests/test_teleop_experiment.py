"""experiments/teleop.py records demonstrations and corrections in the stream/demos.py format (plain scene)."""

import os
import subprocess
import sys

import numpy as np
import pytest

from experiments import teleop
from stream.demos import demo_meta, load_demos


def record(tmp_path, **kw):
    cfg = teleop.Config(out=str(tmp_path / "demos"), sim="mujoco", headless=True, **kw)
    summary = teleop.record(cfg)
    return summary, load_demos(cfg.out)


def test_keyboard_corrections(tmp_path):
    summary, (ep,) = record(tmp_path, interface="keyboard", mode="correct", keys="_*4,INSERT,UP*3,END,UP*2,DELETE,_*3")
    n = len(ep["actions"])
    assert n == 15 and ep["state"].shape == (16, 19) and ep["privileged"].shape == (16, 3)
    iv = ep["intervened"].astype(bool)
    np.testing.assert_array_equal(np.flatnonzero(iv), np.arange(4, 11))  # INSERT .. the step before DELETE
    # away from the operator the policy's proposal is what ran; under it, the keys ran instead
    np.testing.assert_array_equal(ep["actions"][~iv], ep["proposal"][~iv])
    moving = iv & (np.abs(ep["actions"][:, :3]).max(1) > 0)
    assert moving.sum() == 5 and np.all(np.abs(ep["actions"][moving] - ep["proposal"][moving]).max(1) > 1e-4)
    # task frame = world axes: UP is +x in the world, i.e. base -y for the scene's yawed UR5e
    sim = teleop.PlainSim()
    up = sim.base_R.T @ np.array([1e-3, 0, 0])
    np.testing.assert_allclose(ep["actions"][5, :3], up, atol=1e-7)
    np.testing.assert_allclose(ep["actions"][9, :3], up / 10, atol=1e-7)  # after the fine toggle
    np.testing.assert_allclose(ep["actions"][4, :6], 0.0, atol=1e-7)  # the take-over step itself holds
    assert summary["episodes"][0]["intervened_steps"] == 7


@pytest.mark.parametrize("interface", ["keyboard", "master_sim"])
def test_demonstrations(tmp_path, interface):
    summary, (ep,) = record(tmp_path, interface=interface, mode="demo", episodes=1)
    assert not ep["intervened"].any()  # a demonstration is no correction
    np.testing.assert_array_equal(ep["proposal"], ep["actions"])
    meta, stats = demo_meta(str(tmp_path / "demos"))
    assert meta["action_size"] == 7 and meta["episodes"] == 1 and set(stats) == {"actions", "state", "privileged"}
    # the recorded actions moved the TCP: Eq. 21 x_rel at the end against the summed increments
    cmd, moved = ep["actions"][:, :3].sum(0), ep["state"][-1, :3]
    assert np.linalg.norm(cmd) > 0.01
    assert np.linalg.norm(moved - cmd) < 0.3 * np.linalg.norm(cmd)
    assert ep["actions"][:, 6].max() == 1.0  # the gripper was closed on the way


def test_master_corrections(tmp_path):
    _, (ep,) = record(tmp_path, interface="master_sim", mode="correct", takeover_step=6, tremor_rad=0.0)
    iv = ep["intervened"].astype(bool)
    first = np.flatnonzero(iv)[0]
    assert first == 6 and iv.sum() == 24 and not iv[-1]
    np.testing.assert_array_equal(ep["actions"][~iv], ep["proposal"][~iv])
    assert np.abs(ep["actions"][first, :3]).max() < 5e-3  # the aligned master takes over smoothly


def test_bad_config_and_cli(tmp_path):
    with pytest.raises(ValueError, match="interface"):
        teleop.Config(interface="joystick").check()
    with pytest.raises(ValueError, match="display"):
        teleop.Config(interface="master_hw", headless=True).check()
    out = tmp_path / "cli"
    env = dict(os.environ)
    env.pop("DISPLAY", None)  # no display: headless by default
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.teleop",
            "--interface=keyboard",
            "--sim=mujoco",
            f"--out={out}",
            "--keys=UP*3,_",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert '"steps": 4' in r.stdout and (out / "meta.json").exists()


class _FakeViewer:
    """Stands in for mujoco.viewer's passive viewer: each sync() delivers the next scripted key codes."""

    def __init__(self, key_callback, presses):
        self.cb, self.presses, self.syncs = key_callback, list(presses), 0

    def is_running(self):
        return True

    def sync(self):
        for code in self.presses.pop(0) if self.presses else ():
            self.cb(code)
        self.syncs += 1

    def close(self):
        pass


def test_live_keyboard_through_the_viewer_callback(tmp_path, monkeypatch):
    import mujoco.viewer

    from robots.teleop.keyboard import KEYCODES

    K = KEYCODES
    presses = [[], [K["INSERT"]], [K["UP"], K["UP"]], [K["A"]], [K["HOME"]], [K["DELETE"]]]  # "A": the viewer's
    made = []

    def launch(m, d, key_callback=None):
        made.append(_FakeViewer(key_callback, presses))
        return made[-1]

    monkeypatch.setattr(mujoco.viewer, "launch_passive", launch)
    cfg = teleop.Config(out=str(tmp_path / "live"), sim="mujoco", headless=False, mode="correct", steps=8)
    teleop.record(cfg)
    (ep,) = load_demos(cfg.out)
    # keys pressed during step t's display act at step t + 1
    np.testing.assert_array_equal(np.flatnonzero(ep["intervened"]), [2, 3, 4, 5])
    up = teleop.PlainSim().base_R.T @ np.array([2e-3, 0, 0])
    np.testing.assert_allclose(ep["actions"][3, :3], up, atol=1e-7)
    assert ep["actions"][5, 6] == 1.0 and made[0].syncs == 8
