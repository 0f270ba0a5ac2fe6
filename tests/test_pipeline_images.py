"""The two-stage pipeline from rendered cameras (--obs=images) on the stopper task, tiny model.

One short run: one demonstration recorded with rendering, a few Stage-I steps on the images,
Stage II through the actor-learner system with the actor rendering every step (evaluation
trials are left out to keep the suite's time; the policy that evaluation runs is called on a
rendered state below, and the trial loop itself is the privileged pipeline's). Rendering is
OSMesa on this CPU machine (the Makefile installs it).
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from acob import policy as acob_policy
from acob.config import ACoBConfig, get_preset
from acob.state import init_il
from experiments.pipeline import TrainConfig, train
from stream.demos import demo_meta, load_demos
from stream.stage1 import demo_dataset, make_policy
from stream.task_io import TaskIO, model_overrides

NAME = "rubber_stopper_insertion"
TC = TrainConfig(
    task=NAME,
    preset="tiny",
    robot_minutes=0.01,
    num_demos=1,
    il_steps=8,
    il_batch=8,
    warmup_steps=1,
    updates_per_robot_s=1.0,
    eval_trials=0,
    max_decisions=60,
    obs="images",
    lockstep=False,
    batch=2,
)
SIZE = get_preset("tiny").image_size


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("img_run"))
    return out, train(out, TC, log=lambda s: None)


@pytest.fixture(scope="module")
def io(run):
    out, _ = run
    env = envs.make(NAME, max_decisions=60, render=True, image_size=SIZE)
    cfg = get_preset("tiny", **model_overrides(env, get_preset("tiny"), use_images=True))
    return TaskIO(env, cfg, demo_meta(os.path.join(out, "demos"))[1], use_images=True)


def test_demonstrations_hold_every_camera_at_every_step(run):
    out, _ = run
    (ep,) = load_demos(os.path.join(out, "demos"))
    cams = envs.make(NAME).scene.cameras
    assert len(cams) == 2
    for c in cams:
        img = ep[f"images/{c}"]
        assert img.dtype == np.uint8 and img.shape == (len(ep["state"]), SIZE, SIZE, 3)
        # the scene moves: the wrist camera's view changes over the episode
        assert np.abs(img[0].astype(int) - img[-1].astype(int)).mean() > 1.0
        assert img.std() > 5.0  # a rendered scene, not a blank frame


def test_run_trains_and_evaluates_from_images(run):
    out, res = run
    assert res["obs"] == "images" and res["train_robot_minutes"] >= TC.robot_minutes and res["training_episodes"] >= 1
    spec = json.load(open(os.path.join(out, "stream", "run.json")))
    assert spec["use_images"] is True
    cfg = get_preset("tiny")
    schema = np.asarray(spec["schema"], bool)
    assert schema[: cfg.num_cameras * cfg.tokens_per_image].all()  # both camera slots carry tokens
    ep = np.load(os.path.join(out, "stream", "episodes", "ep_00000000.npz"))
    assert ep["feat"].shape[-1] == 2 * get_preset("tiny").vision_width  # the critic's pooled camera features


def test_model_input_is_the_images(run, io):
    out, _ = run
    data = demo_dataset(os.path.join(out, "demos"), io, io.cfg.horizon)
    assert data["images"].shape == (len(data["actions"]), 2, SIZE, SIZE, 3)
    obs = io.obs_from(data["state"][:2], data["privileged"][:2], data["images"][:2])
    assert obs.privileged is None and obs.image_mask.tolist() == [[True, True]] * 2
    assert float(obs.images.min()) >= -1.0 and float(obs.images.max()) <= 1.0
    graphs, il = init_il(io.cfg, ACoBConfig(), jax.random.key(0), use_images=True)
    enc = acob_policy.jit_policy(graphs)[0]
    k0 = enc(il.params["prefix"], obs)[0].k
    dark = obs.replace(images=obs.images * 0.0)
    assert float(jnp.abs(enc(il.params["prefix"], dark)[0].k - k0).max()) > 1e-3  # the context sees pixels
    # The evaluation policy (make_policy) on a rendered env state.
    policy = make_policy(None, graphs, io, il.params, il.lora["expert"])
    key = jax.random.key(3)
    chunk = np.asarray(jax.jit(lambda s, k: policy(s, k))(io.env.jit_reset(key), key))
    assert chunk.shape == (io.cfg.horizon, 7) and np.isfinite(chunk).all()


def test_camera_slots_pad_and_mask(run, io):
    env = io.env
    cfg3 = get_preset("tiny", **model_overrides(env), max_text_tokens=io.cfg.max_text_tokens, num_cameras=3)
    io3 = TaskIO(env, cfg3, io_stats(run), use_images=True)
    img = np.full((1, 2, SIZE, SIZE, 3), 255, np.uint8)
    obs = io3.obs_from(np.zeros((1, 19)), np.zeros((1, env.privileged_size)), img)
    assert obs.image_mask.tolist() == [[True, True, False]]
    np.testing.assert_allclose(obs.images[0, :2], 1.0)
    np.testing.assert_allclose(obs.images[0, 2], 0.0)
    with pytest.raises(ValueError, match=r"images must be \[B, 2"):
        io3.obs_from(np.zeros((1, 19)), None, np.zeros((1, 3, SIZE, SIZE, 3), np.uint8))
    with pytest.raises(KeyError, match="image observations"):
        io3.obs_from(np.zeros((1, 19)), np.zeros((1, env.privileged_size)))
    with pytest.raises(ValueError, match="render=True"):
        TaskIO(envs.make(NAME), cfg3, io_stats(run), use_images=True)
    cfg1 = get_preset("tiny", **model_overrides(env), max_text_tokens=io.cfg.max_text_tokens, num_cameras=1)
    with pytest.raises(ValueError, match="2 cameras but the model 1"):
        TaskIO(env, cfg1, io_stats(run), use_images=True)
    assert model_overrides(env, cfg1, use_images=True)["num_cameras"] == 2


def io_stats(run):
    return demo_meta(os.path.join(run[0], "demos"))[1]


def test_config_rejects_an_unknown_observation_kind():
    with pytest.raises(ValueError, match="obs must be one of"):
        TrainConfig(obs="depth")


def test_served_image_policy_reads_openpis_camera_keys(run, io):
    """experiments.serve on an image run: openpi's image keys are our cameras (stream/serve.py)."""
    from experiments.pipeline import run_policy, served_policy

    out, _ = run
    rp, served = run_policy(out, "latest"), served_policy(out, "latest")
    assert io.env.scene.cameras == ("wrist_cam", "external")
    assert set(served.metadata["observation"]) == {"state", "images/wrist_cam", "images/external"}
    key = jax.random.key(4)
    s = io.env.jit_reset(key)
    images = np.asarray(s.obs["images"])
    request = {
        "observation/state": np.asarray(s.obs["state"]),
        "observation/wrist_image": images[0],
        "observation/image": images[1],
        "seed": 9,
    }
    policy = make_policy(None, rp.setup.graphs, rp.setup.io, rp.il.params, rp.lora)
    np.testing.assert_allclose(served.infer(request)["actions"], np.asarray(policy(s, jax.random.key(9))), atol=1e-6)
    swapped = {**request, "observation/image": images[0], "observation/wrist_image": images[1]}
    assert not np.allclose(
        served.infer(swapped)["actions"], served.infer(request)["actions"]
    )  # cameras are not interchangeable
    with pytest.raises(ValueError, match=rf"'images/external': expected uint8 of shape \[{SIZE}, {SIZE}, 3\]"):
        served.infer({**request, "observation/image": images[1].astype(np.uint16)})
    with pytest.raises(ValueError, match="'observation/image' and 'images/external' both give 'images/external'"):
        served.infer({**request, "images/external": images[1]})


def test_an_image_run_drives_a_ur_arm_with_realsense_cameras_through_fakes(run, monkeypatch):
    """experiments.robot's chain on this run: RealSense frames and the arm's q_t in, the served
    policy's chunk out, its first H_e actions through the safety layer into UR force mode
    (vendor APIs faked: tests/fake_vendors.py)."""
    import sys

    from experiments.pipeline import served_policy
    from robots.interface import Representation
    from robots.real.arm import RealArm, run_episode
    from robots.real.realsense import RealSenseCamera, observe
    from robots.real.ur import URDriver
    from tests.fake_vendors import FakeUR, fake_realsense

    out, _ = run
    ur = FakeUR()
    for name in ("rtde_receive", "rtde_control", "rtde_io", "dashboard_client"):
        monkeypatch.setitem(sys.modules, name, ur.module(name))
    frame = np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    rs, _ = fake_realsense(frame)
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    policy = served_policy(out, "latest")
    cams = {c: RealSenseCamera(f"serial-{c}", SIZE) for c in policy.io.env.scene.cameras}
    seen = []

    def infer(obs):
        seen.append(obs)
        return policy.infer(obs)

    arm = RealArm(URDriver("192.168.1.10", dry_run=False), rep=Representation(horizon_exec=3))
    res = run_episode(arm, infer, lambda: observe(cams), max_decisions=2, executed_steps=3)
    arm.close()
    assert res["decisions"] == 2 and res["stop"] is None
    assert sorted(seen[0]) == ["images/external", "images/wrist_cam", "state"]
    assert seen[0]["images/external"].shape == (SIZE, SIZE, 3) and seen[0]["state"].shape == (19,)
    assert len([c for c in ur.calls if c[0] == "forceMode"]) >= 2 * 3 * 33  # every control period ran
    assert ur.calls[-3:] == [("stopScript",), ("control.disconnect",), ("receive.disconnect",)]
