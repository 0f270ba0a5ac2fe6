"""Errors a person can act on: one line naming the problem and the file or flag, before anything is written."""

import json
import os
import subprocess
import sys

import jax.numpy as jnp
import orbax.checkpoint as ocp
import pytest

from acob.checkpoint import restore
from experiments import cli
from experiments.pipeline import TrainConfig, train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _script(*args):
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)


def test_a_script_error_is_one_line_naming_the_flag(tmp_path):
    r = _script("experiments.train", "--task=no_such_task", f"--out={tmp_path / 'run'}")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("train: error: ") and "no_such_task" in last and "Table II" in last
    assert not (tmp_path / "run").exists()  # refused before anything was written
    r = _script("experiments.collect_demos", "--episodes=-5", f"--out={tmp_path / 'd'}")
    assert r.returncode == 1 and "Traceback" not in r.stderr and "--episodes=-5" in r.stderr
    assert not (tmp_path / "d").exists()


def test_train_config_refuses_bad_values_before_writing():
    for kw, msg in (
        ({"num_demos": -5}, "num_demos must be >= 1"),
        ({"batch": 0}, "batch must be >= 1"),
        ({"eval_trials": -1}, "eval_trials must be >= 0"),
        ({"il_lr": 0.0}, "il_lr"),
    ):
        with pytest.raises(ValueError, match=msg):
            TrainConfig(**kw)
    with pytest.raises(KeyError, match="not in Table II"):
        TrainConfig(task="no_such_task")


def test_run_files_are_checked_with_their_path(tmp_path):
    bad = tmp_path / "config.json"
    bad.write_text(json.dumps({"task": "rubber_stopper_insertion", "batch": -1}))
    with pytest.raises(ValueError, match=f"{bad}: batch must be >= 1"):
        TrainConfig.load(str(bad))
    bad.write_text(json.dumps({"taks": "rubber_stopper_insertion"}))
    with pytest.raises(ValueError, match=f"{bad}: .*taks"):
        TrainConfig.load(str(bad))
    with pytest.raises(FileNotFoundError, match="no demonstrations there"):
        train(str(tmp_path / "run"), TrainConfig(demos=str(tmp_path / "missing")), log=lambda s: None)
    assert not (tmp_path / "run" / "config.json").exists()


def test_a_checkpoint_of_another_model_is_one_clear_error(tmp_path):
    mgr = ocp.CheckpointManager(str(tmp_path / "ckpt"))
    mgr.save(3, args=ocp.args.StandardSave({"w": jnp.zeros(3), "b": {"c": jnp.ones((2, 2))}}))
    mgr.wait_until_finished()
    for like in ({"w": jnp.zeros(4), "b": {"c": jnp.ones((2, 2))}}, {"w": jnp.zeros(3), "x": jnp.ones(2)}):
        with pytest.raises(
            ValueError, match="ckpt: the checkpoint at step 3 does not fit this model .* another preset"
        ):
            restore(mgr, 3, like, str(tmp_path / "ckpt"))
    got = restore(mgr, 3, {"w": jnp.ones(3), "b": {"c": jnp.zeros((2, 2))}}, "x")
    assert float(got["b"]["c"].sum()) == 4.0
    mgr.close()


def test_messages_are_one_line():
    assert cli.message(KeyError("no such task 'x'")) == "no such task 'x'"
    assert cli.message(ValueError("two\n  lines")) == "two lines"
