"""Many simulated robots per actor (issue 28), end to end on the reach env: actor and learner
threads, lockstep pacing, four robots side by side."""

import threading

from stream.actor_loop import ActorConfig
from stream.buffers import ExperienceLog
from stream.launch import actor_main, init_run, learner_main
from stream.learner_loop import StreamConfig, paced_updates, robot_steps_of


def test_four_robots_on_the_reach_env_with_a_learner_in_lockstep(tmp_path):
    run_dir = str(tmp_path / "run")
    sc = StreamConfig(batch=8, warmup_steps=2, n_pub=2, updates_per_robot_s=2.0, lockstep=True, poll_s=0.05)
    init_run(run_dir, preset="tiny", env_factory="reach", stream=sc, actor=ActorConfig(max_decisions=12))
    stop, box = threading.Event(), {}
    th = threading.Thread(
        target=lambda: box.update(s=learner_main(run_dir, stop=stop, log=lambda s: None)), daemon=True
    )
    th.start()
    try:
        summaries = actor_main(run_dir, episodes=12, num_robots=4, log=lambda s: None, wait_s=600)
    finally:
        stop.set()
        th.join(600)
    log = ExperienceLog(run_dir)
    assert sorted(s["episode"] for s in summaries) == log.indices() == list(range(12))
    assert {s["robot"] for s in summaries} == {0, 1, 2, 3}
    # Robot time is summed over robots, and lockstep pacing counts all of it: the last episode to
    # start began with at least 8 episodes committed (4 in flight at most), so it ran a version the
    # learner made for all their robot time.
    steps = [robot_steps_of(i, log.read(i), sc) for i in log.indices()]
    assert sum(steps) == sum(s["low_level_steps"] for s in summaries)
    eps = [log.read(i) for i in range(8)]
    assert sum(len(e["ctx_id"]) for e in eps) >= 8 and sum(float(e["c"].sum()) for e in eps) >= 8  # learner can run
    versions = [v.step for s in summaries for v in s["policy_versions"]]
    assert max(versions) >= paced_updates(sc, sum(steps[:8])) > 0
    # A new version reaches every robot between two batched inferences, also mid-episode; each
    # decision's version is stored with it, only ever moving forward within an episode.
    assert any(len(s["policy_versions"]) > 1 for s in summaries)
    for s in summaries:
        ep = log.read(s["episode"])
        assert len(ep["policy_step"]) == s["decisions"] and (ep["robot"] == s["robot"]).all()
        pairs = list(zip(ep["policy_epoch"].tolist(), ep["policy_step"].tolist()))
        assert pairs == sorted(pairs) and sorted(set(pairs)) == [tuple(v) for v in s["policy_versions"]]


def _publish_stage1(run_dir):
    """The Stage-I policy as version 0 (what the learner publishes at its start), no learner after it."""
    from acob.lora import to_pure
    from stream.launch import load_run
    from stream.layout import RunLayout
    from stream.policy import FileTransport, PolicyPublisher

    r = load_run(run_dir)
    pub = PolicyPublisher(FileTransport(RunLayout(run_dir).policy), dtype=r.graphs.model.dtype)
    pub.publish(0, to_pure(r.il.lora["expert"]), block=True)
    pub.close()


def test_robots_stepped_as_one_batched_program_run_the_same_episodes(tmp_path):
    """ActorConfig.robots_step "vmap" (one program for all robots' control periods, the default on
    an accelerator) commits exactly the episodes "host" does (each robot stepped in turn)."""
    import numpy as np

    got = {}
    for mode in ("host", "vmap"):
        run_dir = str(tmp_path / mode)
        init_run(
            run_dir,
            preset="tiny",
            env_factory="reach",
            stream=StreamConfig(batch=8),
            actor=ActorConfig(max_decisions=12, num_robots=3, robots_step=mode),
        )
        _publish_stage1(run_dir)
        summaries = actor_main(run_dir, episodes=7, log=lambda s: None, wait_s=60)
        log = ExperienceLog(run_dir)
        got[mode] = (
            [(s["episode"], s["robot"], s["success"]) for s in summaries],
            [log.read(i) for i in log.indices()],
        )
    # A second actor in this process (the benchmark's timed pass, a restarted actor thread) runs
    # the first one's programs: the env maps, the operator and the policy compile nothing again.
    import time

    from stream.actor_loop import PHASES
    from tests.conftest import count_compiles

    phase_s, t0 = {}, time.perf_counter()
    assert count_compiles(lambda: actor_main(run_dir, episodes=3, log=lambda s: None, wait_s=60, phase_s=phase_s)) == 0
    wall = time.perf_counter() - t0
    # Where the actor's time went: every phase counted, disjoint, within the call's wall time.
    assert list(phase_s) == list(PHASES) and all(v >= 0 for v in phase_s.values())
    assert phase_s["policy"] > 0 and phase_s["physics"] > 0 and phase_s["commit"] > 0
    assert sum(phase_s.values()) <= wall
    assert got["host"][0] == got["vmap"][0] and len(got["host"][1]) == 7
    assert len({r for _, r, _ in got["host"][0]}) == 3
    for a, b in zip(got["host"][1], got["vmap"][1]):
        for k in ("a_exec", "a_prop", "rewards", "n_exec", "done", "truncated", "intervened"):
            np.testing.assert_allclose(a[k], b[k], atol=1e-6, err_msg=k)


def test_each_robot_gets_its_own_state_of_a_stateful_operator():
    """ActorEnv.for_robot: an operator with ``spawn`` spawns, one with only ``reset`` is copied,
    a plain function (stateless) is shared; the env and maps are always shared."""
    from stream.actor_loop import ActorEnv

    class Counting:  # a stateful operator without spawn
        def __init__(self):
            self.calls = []

        def reset(self):
            self.calls = []

        def __call__(self, state, proposal, rng):
            self.calls.append(state)
            return False, proposal

    def stateless(state, proposal, rng):
        return False, proposal

    env = object()
    first = ActorEnv(env=env, obs_fn=len, operator=Counting(), to_env=abs, to_model=abs)
    other = first.for_robot()
    other.operator(1, [0.0], None)
    assert other.operator.calls == [1] and first.operator.calls == [] and other.env is env
    plain = ActorEnv(env=env, obs_fn=len, operator=stateless, to_env=abs, to_model=abs)
    assert plain.for_robot() is plain


def _lagged_run(run_dir, *, slow_learner: bool, slow_actor: bool):
    """Three robots on the reach env under pipelined lockstep (lag 3); one role slowed down."""
    import time

    sc = StreamConfig(
        batch=8, warmup_steps=2, n_pub=2, updates_per_robot_s=2.0, lockstep=True, lockstep_lag=3, poll_s=0.02
    )
    init_run(run_dir, preset="tiny", env_factory="reach", stream=sc, actor=ActorConfig(max_decisions=10))
    stop, seen = threading.Event(), []

    def on_metrics(step, m):
        seen.append(step)
        if slow_learner:
            time.sleep(0.05)

    th = threading.Thread(
        target=lambda: learner_main(run_dir, stop=stop, log=lambda s: None, on_metrics=on_metrics), daemon=True
    )
    th.start()
    try:
        summaries = actor_main(
            run_dir,
            episodes=12,
            num_robots=3,
            log=lambda s: None,
            wait_s=600,
            on_episode=(lambda s: time.sleep(0.3)) if slow_actor else None,
        )
    finally:
        stop.set()
        th.join(600)
    log = ExperienceLog(run_dir)
    return sc, summaries, [log.read(i) for i in log.indices()]


def test_pipelined_lockstep_acts_with_the_versions_commit_order_fixes_whichever_role_is_slower(tmp_path, monkeypatch):
    """StreamConfig.lockstep_lag: at an episode start after n committed episodes the actor pins
    the learner's version of the first n - L; every decision's version is one of those, and the same
    versions come out when the learner or the actor is the slow one."""
    from stream import learner_loop
    from stream.learner_loop import lagged_need

    gates = []  # (robot steps of the committed episodes, the step then active) at every episode start
    wait = learner_loop.LockstepGate.wait

    def recording_wait(self):
        wait(self)
        active = self.subscriber.active()
        gates.append((list(self.episode_steps), None if active is None else active[0].step))

    monkeypatch.setattr(learner_loop.LockstepGate, "wait", recording_wait)
    sc, s_a, eps_a = _lagged_run(str(tmp_path / "a"), slow_learner=True, slow_actor=False)

    # Once the learner runs, each start pinned exactly the version of all committed episodes but
    # the last 3 (an off-by-one lag fails here); before, the Stage-I version (step 0) acts.
    def expected(steps):  # written out here, not through lagged_need
        return paced_updates(sc, sum(steps[: max(len(steps) - 3, 0)]))

    pinned = [(steps, step) for steps, step in gates if step is not None and expected(steps) > 0]
    assert len(pinned) >= 5 and all(step == expected(steps) for steps, step in pinned)
    _, s_b, eps_b = _lagged_run(str(tmp_path / "b"), slow_learner=False, slow_actor=True)
    assert len(eps_a) == len(eps_b) == 12
    steps = [robot_steps_of(i, ep, sc) for i, ep in enumerate(eps_a)]
    boundaries = {lagged_need(sc, steps[:k]) for k in range(len(steps) + 1)}
    used = [int(v) for ep in eps_a for v in ep["policy_step"]]
    assert set(used) <= boundaries and max(used) > 0  # the learner made updates, the actor used them
    # The lag is in force: no decision ran a version for the robot time of the last 3 episodes.
    assert max(used) <= lagged_need(sc, steps)
    assert max(used) < paced_updates(sc, sum(steps))
    for a, b in zip(eps_a, eps_b):
        assert a["policy_step"].tolist() == b["policy_step"].tolist()
        assert a["robot"].tolist() == b["robot"].tolist()
