"""Deadlines and supervision: a role that waits says so and gives up; --role=both notices a dead role;
the CLI refuses bad counts with one line."""

import subprocess
import sys
import threading

import pytest

from stream.launch import init_run, main, supervise, wait_for_first_policy
from stream.learner_loop import StreamConfig
from stream.policy import FileTransport, PolicySubscriber


def _child(code: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code])


def test_both_roles_stop_when_one_dies_and_say_which():
    said = []
    sleeper, dying = _child("import time; time.sleep(600)"), _child("import sys; sys.exit(3)")
    assert supervise({"learner": sleeper, "actor": dying}, log=said.append, poll_s=0.01) == 3
    assert sleeper.poll() is not None  # the learner was stopped, not left behind
    assert said == ["stream.launch: the actor exited with code 3; stopping the learner"]
    # A learner that ends (its own limits reached) ends the actor too, with the learner's code.
    actor, learner = _child("import time; time.sleep(600)"), _child("pass")
    said.clear()
    assert supervise({"learner": learner, "actor": actor}, log=said.append, poll_s=0.01) == 0
    assert actor.poll() is not None and said == []
    # An actor that finishes its episodes leaves the learner to finish.
    actor, learner = _child("pass"), _child("import time; time.sleep(0.5); raise SystemExit(0)")
    assert supervise({"learner": learner, "actor": actor}, log=said.append, poll_s=0.01) == 0
    assert learner.returncode == 0 and said == []


def test_actor_waiting_for_a_first_policy_says_so_and_gives_up(tmp_path):
    sub = PolicySubscriber(FileTransport(str(tmp_path)), place=lambda p: p, poll_s=0.01)
    said = []
    with pytest.raises(TimeoutError, match="no policy was published .* within 0.3 s; is the learner running"):
        wait_for_first_policy(sub, threading.Event(), wait_s=0.3, where=str(tmp_path), log=said.append, say_every_s=0.1)
    sub.close()
    assert said and all("waiting for the learner's first policy" in s for s in said)


def test_learner_waiting_for_experience_says_so_and_gives_up(tmp_path):
    from stream.launch import learner_main

    run_dir = str(tmp_path / "run")
    init_run(run_dir, preset="tiny", env_factory="reach", stream=StreamConfig(batch=8, warmup_steps=1))
    said = []
    with pytest.raises(TimeoutError, match=r"not enough experience .*\|R\| = 0, \|C\| = 0, B = 8"):
        learner_main(run_dir, wait_s=0.3, log=said.append)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--episodes=-5"], "--episodes must be >= 0, got -5"),
        (["--max_cycles=-1"], "--max_cycles must be >= 0, got -1"),
        (["--num_robots=0"], "--num_robots must be >= 1, got 0"),
        (["--max_seconds=0"], "--max_seconds must be > 0"),
        (["--wait_s=soon"], "--wait_s must be a number of seconds"),
        ([], "no run.json"),
    ],
)
def test_cli_refuses_bad_input_in_one_line(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as e:
        main([f"--run_dir={tmp_path}", *args])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and "Traceback" not in "\n".join(err)


def test_a_hand_edited_run_file_is_named_in_the_error(tmp_path):
    import json

    from stream.launch import load_run

    run_dir = str(tmp_path / "run")
    init_run(run_dir, preset="tiny", env_factory="reach")
    path = tmp_path / "run" / "run.json"
    spec = json.loads(path.read_text())
    for edit, msg in (
        (lambda s: s["stream"].update(batchsize=8), "batchsize"),
        (lambda s: s.update(env_factory="tests.evil:make"), "not registered"),
        (lambda s: s.update(preset="huge"), "huge"),
    ):
        bad = json.loads(json.dumps(spec))
        edit(bad)
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=f"{path}: .*{msg}"):
            load_run(run_dir)
