"""stream/: compaction, episode commit and recovery, sampling, retrieval, prefetch, policy sync."""

import dataclasses
import os
import threading
import time

import jax
import numpy as np
import pytest

from acob.config import get_preset
from acob.types import Observation
from stream.access import AccessStats, Prefetcher, Sampler, observation_batch, retrieve, window_transitions
from stream.buffers import EpisodeSteps, ExperienceLog, ReplayBuffer, commit_episode, open_writer
from stream.codec import ContextCodec, schema_mask
from stream.context_store import ContextStore
from stream.policy import (
    CorruptPolicy,
    FileTransport,
    PolicyPublisher,
    PolicySubscriber,
    PolicyVersion,
    checksum,
    flatten,
    unflatten,
)

CFG = get_preset("tiny")


def _contexts(n, seed, cfg=CFG, images=True, active=(0,), text=5):
    rng = np.random.default_rng(seed)
    t = cfg.prefix_len(images)
    k = rng.normal(size=(cfg.depth, n, t, cfg.num_kv_heads, cfg.head_dim)).astype(np.float32)
    v = rng.normal(size=k.shape).astype(np.float32)
    mask = np.broadcast_to(schema_mask(cfg, use_images=images, active_cameras=active, text_tokens=text), (n, t))
    return k, v, mask.copy()


def test_codec_drops_inactive_positions_and_restores_them():
    schema = schema_mask(CFG, use_images=True, active_cameras=(0,), text_tokens=5)
    codec = ContextCodec(CFG, schema, np.float32)
    k, v, mask = _contexts(3, 0)
    mask[1, np.flatnonzero(schema)[2]] = False  # a position inside the schema may still be invalid
    rec, cmask = codec.encode(k, v, mask)
    assert rec.shape == (3, 2, CFG.depth, schema.sum(), CFG.num_kv_heads, CFG.head_dim)
    assert rec.shape[3] < mask.shape[1]  # the absent camera and the padding are gone
    k2, v2, m2 = codec.decode(rec, cmask)
    np.testing.assert_array_equal(m2, mask)
    np.testing.assert_array_equal(k2[:, :, schema], k[:, :, schema])
    np.testing.assert_array_equal(v2[:, :, schema], v[:, :, schema])
    assert not k2[:, :, ~schema].any()
    bad = mask.copy()
    bad[0, np.flatnonzero(~schema)[0]] = True
    with pytest.raises(ValueError, match="outside the observation schema"):
        codec.encode(k, v, bad)


def _episode(t, seed, corrected=()):
    rng = np.random.default_rng(seed)
    a_prop = rng.normal(size=(t, CFG.horizon, CFG.action_dim)).astype(np.float32)
    a_exec = a_prop.copy()
    intervened = np.zeros(t, np.float32)
    for i in corrected:
        a_exec[i] += 0.5
        intervened[i] = 1
    steps = EpisodeSteps(
        a_exec=a_exec,
        a_prop=a_prop,
        intervened=intervened,
        rewards=rng.uniform(size=(t, 3)).astype(np.float32),
        done=(np.arange(t) == t - 1).astype(np.float32),
    )
    obs = {
        "feat": rng.normal(size=(t + 1, 32)).astype(np.float32),
        "state": rng.normal(size=(t + 1, CFG.state_dim)).astype(np.float32),
    }
    return steps, obs


@pytest.fixture
def run(tmp_path):
    schema = schema_mask(CFG, use_images=True, active_cameras=(0,), text_tokens=5)
    codec = ContextCodec(CFG, schema, np.float32)
    store = ContextStore.create(str(tmp_path / "contexts"), codec.record_shape, np.float32, capacity=4096)
    return tmp_path, codec, store, ExperienceLog(str(tmp_path))


def _commit(run, t, seed, corrected=(), success=True):
    _, codec, store, log = run
    steps, obs = _episode(t, seed, corrected)
    ctx = _contexts(t + 1, seed)
    idx = commit_episode(
        log,
        store,
        codec,
        contexts=ctx,
        steps=steps,
        observations=obs,
        success=success,
        critic_dims=range(CFG.action_dim),
        eps=1e-3,
    )
    return idx, steps, obs, ctx


def test_commit_links_contexts_and_rebuilds_r_and_c(run):
    tmp_path, codec, store, log = run
    _, steps, obs, ctx = _commit(run, 6, 1, corrected=(1, 4), success=False)
    _commit(run, 4, 2, corrected=(0,), success=True)
    replay = ReplayBuffer()
    for _, ep in ExperienceLog(str(tmp_path)).new_episodes():
        replay.add(ep)
    assert replay.size == 10 and replay.episodes == 2
    np.testing.assert_array_equal(replay.corrections, [1, 4, 6])
    first = replay.take(np.arange(6))
    np.testing.assert_array_equal(first["next_ctx_id"][:-1], first["ctx_id"][1:])  # successor = next current
    np.testing.assert_array_equal(first["success"], 0.0)
    np.testing.assert_array_equal(first["feat_next"], obs["feat"][1:])
    part = ExperienceLog(str(tmp_path)).read(0, keys=("success", "ctx_id", "no_such_key"))
    assert set(part) == {"success", "ctx_id"}  # only the asked-for arrays the episode holds
    np.testing.assert_array_equal(part["ctx_id"], first["ctx_id"])
    batch = retrieve(replay, np.array([2]), store, codec, need_current=True)
    k = batch.ctx_next.k
    np.testing.assert_array_equal(k[:, 0][:, codec.schema], ctx[0][:, 3][:, codec.schema])
    np.testing.assert_array_equal(batch.ctx.k[:, 0][:, codec.schema], ctx[0][:, 2][:, codec.schema])
    with pytest.raises(ValueError, match="NaN"):
        steps_bad = dataclasses.replace(steps, a_exec=np.full_like(steps.a_exec, np.nan))
        commit_episode(
            log,
            store,
            codec,
            contexts=ctx,
            steps=steps_bad,
            observations=obs,
            success=True,
            critic_dims=range(CFG.action_dim),
            eps=1e-3,
        )
    assert len(log.indices()) == 2  # the rejected episode left nothing behind


def test_raw_observations_round_trip_for_the_no_kv_cache_mode(run):
    tmp_path, codec, store, log = run
    steps, obs = _episode(5, 3)
    rng = np.random.default_rng(3)
    raw = Observation(
        tokens=rng.integers(0, 9, (6, CFG.max_text_tokens)).astype(np.int32),
        token_mask=rng.uniform(size=(6, CFG.max_text_tokens)) < 0.5,
        state=obs["state"],
        privileged=rng.normal(size=(6, CFG.privileged_dim)).astype(np.float32),
    )

    def commit(o):
        return commit_episode(
            log,
            store,
            codec,
            contexts=_contexts(6, 3),
            steps=steps,
            observations=obs,
            success=True,
            critic_dims=range(CFG.action_dim),
            eps=1e-3,
            extra_obs=o,
        )

    with pytest.raises(TypeError, match="Observation"):
        commit(raw.arrays())
    with pytest.raises(ValueError, match="extra_obs.state"):
        commit(raw.replace(state=obs["state"][:5]))
    commit(raw)
    replay = ReplayBuffer()
    for _, ep in ExperienceLog(str(tmp_path)).new_episodes():
        replay.add(ep)
    idx = np.array([4, 0, 2])
    cur, nxt = replay.observations(idx)
    assert cur.images is None and nxt.images is None
    for name, val in raw.arrays().items():
        np.testing.assert_array_equal(getattr(cur, name), val[idx])
        np.testing.assert_array_equal(getattr(nxt, name), val[idx + 1])
    batch = observation_batch(replay, idx)
    assert isinstance(batch.obs, Observation) and batch.ctx is None
    np.testing.assert_array_equal(batch.obs_next.privileged, raw.privileged[idx + 1])


def test_objective_aligned_retrieval_reads_less(run):
    tmp_path, codec, store, log = run
    for s in range(4):
        _commit(run, 8, 10 + s, corrected=(2, 5))
    replay = ReplayBuffer()
    for _, ep in log.new_episodes():
        replay.add(ep)
    idx = np.array([0, 1, 2, 3, 2, 5, 13, 21])
    critic, actor, naive = AccessStats(), AccessStats(), AccessStats()
    a = retrieve(replay, idx, store, codec, need_current=False, stats=critic)
    b = retrieve(replay, idx, store, codec, need_current=True, stats=actor)
    c = retrieve(replay, idx, store, codec, need_current=True, dedup=False, stats=naive)
    assert a.ctx is None and b.ctx is not None
    rec = store.record_nbytes
    assert critic.bytes_read == len(np.unique(replay.take(idx)["next_ctx_id"])) * rec
    both = np.concatenate([replay.take(idx)["ctx_id"], replay.take(idx)["next_ctx_id"]])
    assert actor.bytes_read == len(np.unique(both)) * rec < naive.bytes_read == 2 * len(idx) * rec
    for key in ("ctx", "ctx_next"):
        for x, y in zip(jax.tree.leaves(getattr(b, key)), jax.tree.leaves(getattr(c, key))):
            np.testing.assert_array_equal(x, y)


def test_sampler_window_and_correction_halves():
    replay = ReplayBuffer()
    for e in range(20):
        t = 10
        c = np.zeros(t, np.float32)
        c[e % t] = 1
        replay.add(
            {
                "ctx_id": np.arange(t) + 10 * e,
                "c": c,
                "rewards": np.zeros((t, 3), np.float32),
                "done": np.zeros(t, np.float32),
            }
        )
    s = Sampler(replay, batch=16, window=50, rng=np.random.default_rng(0))
    assert s.ready()
    draws = np.concatenate([s.sample() for _ in range(200)]).reshape(200, 16)
    assert draws[:, :8].min() >= replay.size - 50  # replay half: only the window
    assert set(np.unique(draws[:, 8:])) <= set(replay.corrections.tolist())  # correction half: C only
    assert len(set(np.unique(draws[:, 8:]))) == len(replay.corrections)  # ... all of C, not just the window
    np.testing.assert_array_equal(s.from_c(), [0] * 8 + [1] * 8)  # which rows BC leaves to the critic
    odd = Sampler(replay, batch=5, window=None, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(odd.from_c(), [0, 0, 0, 1, 1])
    assert set(odd.sample()[3:]) <= set(replay.corrections.tolist())
    full = Sampler(replay, batch=16, window=None, rng=np.random.default_rng(0))
    assert np.concatenate([full.sample()[:8] for _ in range(200)]).min() < 50
    assert window_transitions(10 * 1024, 1024, 4) == 10 and window_transitions(1, 1024, 4) == 4


def test_prefetcher_overlaps_and_surfaces_errors():
    made = []

    def make():
        time.sleep(0.01)
        made.append(1)
        return {"x": len(made)}

    pf = Prefetcher(make, lambda b: b, depth=2, workers=2)
    got = [pf.get()["x"] for _ in range(10)]
    assert len(got) == 10 and len(set(got)) == 10
    time.sleep(0.1)  # while the "learner" is busy the queue refills, so the next get is instant
    t0 = time.perf_counter()
    pf.get()
    assert time.perf_counter() - t0 < 0.01
    pf.close()
    boom = Prefetcher(lambda: 1 / 0, lambda b: b)
    with pytest.raises(RuntimeError, match="ZeroDivisionError"):
        boom.get(timeout=5)
    boom.close()


def test_flatten_round_trip():
    tree = {"blocks": {"q_lora_a": np.ones((2, 3)), "q_lora_b": np.zeros((2, 1))}, "x": np.arange(3)}
    back = unflatten(flatten(tree))
    assert back.keys() == tree.keys() and np.array_equal(back["blocks"]["q_lora_a"], tree["blocks"]["q_lora_a"])


def test_no_inference_ever_sees_a_mix_of_two_versions(tmp_path):
    transport = FileTransport(str(tmp_path / "policy"))
    pub = PolicyPublisher(transport)
    shapes = {"a": (64, 64), "b": {"c": (128,), "d": (8, 8, 8)}}

    def params(version):
        return {
            "a": np.full(shapes["a"], version, np.float32),
            "b": {
                "c": np.full(shapes["b"]["c"], version, np.float32),
                "d": np.full(shapes["b"]["d"], version, np.float32),
            },
        }

    pub.publish(0, params(0), block=True)
    sub = PolicySubscriber(transport, place=lambda p: p, poll_s=0.0)
    while sub.active() is None:
        time.sleep(0.001)
    seen, bad, stop = set(), [], threading.Event()

    def infer():
        while not stop.is_set():
            version, p = sub.active()
            vals = (
                {float(np.unique(x)[0]) for x in flatten(p).values()}
                | {float(x.min()) for x in flatten(p).values()}
                | {float(x.max()) for x in flatten(p).values()}
            )
            if vals != {float(version.step)}:
                bad.append((version, vals))
            seen.add(version)

    threads = [threading.Thread(target=infer) for _ in range(3)]
    for th in threads:
        th.start()
    for v in range(1, 120):
        pub.publish(v, params(v))
        time.sleep(0.002)
    pub.close()
    while sub.active()[0].step != 119:  # the last version always arrives (the subscriber polls on)
        time.sleep(0.01)
    stop.set()
    for th in threads:
        th.join()
    sub.close()
    assert not bad
    assert len(seen) > 5  # inference ran across many swaps
    versions = sorted(seen)
    assert versions == sorted(set(versions))


def test_bfloat16_leaves_survive_the_transport(tmp_path):
    import ml_dtypes

    t = FileTransport(str(tmp_path))
    x = np.linspace(-3, 3, 12, dtype=np.float32).astype(ml_dtypes.bfloat16).reshape(3, 4)
    t.publish(PolicyVersion(0, 1), flatten({"w": x, "b": np.ones(2, np.float32)}))
    back = unflatten(t.fetch(PolicyVersion(0, 1)))
    assert back["w"].dtype == x.dtype and np.array_equal(back["w"].astype(np.float32), x.astype(np.float32))


def _lora(value, shape=(4, 3)):
    return {"blocks": {"q_lora_b": np.full(shape, value, np.float32)}}


def test_a_resumed_learner_supersedes_what_it_published_before(tmp_path):
    transport = FileTransport(str(tmp_path), keep=2)
    first = PolicyPublisher(transport)
    for step in (0, 10, 20, 30):
        first.publish(step, _lora(step), block=True)
    sub = PolicySubscriber(transport, place=lambda p: p, poll_s=3600.0, log=lambda s: None)
    while sub.active() is None:  # its thread polls once at start, then (here) not again: we poll by hand
        time.sleep(0.001)
    assert sub.active()[0] == PolicyVersion(0, 30)
    # The learner restarts from a checkpoint at update 10 (older than its last publication, 30).
    again = PolicyPublisher(transport)
    assert again.epoch == 1
    v = again.publish(10, _lora(-10), block=True)
    assert v == PolicyVersion(1, 10) and transport.latest_version() == v
    assert PolicyVersion(1, 10) in transport.versions()  # pruning kept the newest, not the highest step
    assert sub.poll_once() and sub.active()[0] == v and sub.active()[1]["blocks"]["q_lora_b"][0, 0] == -10
    again.publish(20, _lora(-20), block=True)
    assert sub.poll_once() and sub.active()[0] == PolicyVersion(1, 20)
    sub.close()


def test_corrupt_or_non_finite_publications_are_skipped_and_a_later_one_arrives(tmp_path):
    transport = FileTransport(str(tmp_path))
    pub = PolicyPublisher(transport)
    pub.publish(0, _lora(0.0), block=True)
    said = []
    sub = PolicySubscriber(transport, place=lambda p: p, poll_s=3600.0, log=said.append)
    while sub.active() is None:
        time.sleep(0.001)
    assert sub.active()[0] == PolicyVersion(0, 0)
    # The newest file is truncated garbage.
    pub.publish(1, _lora(1.0), block=True)
    with open(transport.path(PolicyVersion(0, 1)), "wb") as f:
        f.write(b"PK\x03\x04 not a zip")
    assert sub.poll_once() is False and sub.active()[0] == PolicyVersion(0, 0)
    assert "skipped policy version 0:1" in said[-1] and "unreadable" in said[-1]
    # A well-formed file whose arrays were changed after its checksum was taken.
    flat = flatten(_lora(2.0))
    pub.publish(2, _lora(2.0), block=True)
    np.savez(transport.path(PolicyVersion(0, 2)), **flatten(_lora(2.5)), __blake2b__=checksum(flat))
    with pytest.raises(CorruptPolicy, match="checksum mismatch"):
        transport.fetch(PolicyVersion(0, 2))
    assert sub.poll_once() is False and sub.active()[0] == PolicyVersion(0, 0)
    # Non-finite parameters: the publisher refuses them; written past it, the subscriber does.
    with pytest.raises(FloatingPointError, match="update 3"):
        pub.publish(3, _lora(np.nan), block=True)
    assert transport.latest_version() == PolicyVersion(0, 2)  # nothing was published
    transport.publish(PolicyVersion(0, 3), flatten(_lora(np.inf)))
    assert sub.poll_once() is False and "non-finite" in said[-1]
    assert [str(v) for v, _ in sub.rejected] == ["0:1", "0:2", "0:3"]
    assert sub.poll_once() is False and len(said) == 3  # each bad version is reported once
    pub.publish(4, _lora(4.0), block=True)  # a later good publication is taken
    assert sub.poll_once() and sub.active()[0] == PolicyVersion(0, 4)
    sub.close()


def test_open_writer_reclaims_what_a_killed_commit_left(run):
    tmp_path, codec, store, log = run
    _commit(run, 4, 1)
    _commit(run, 3, 2)
    top = log.max_context_id()
    assert top == len(store) - 1
    # A commit killed after its contexts were stored and before its episode file was renamed:
    records, _ = codec.encode(*_contexts(5, 9))
    store.put(records)
    open(os.path.join(log.dir, ".tmp_00000002_999.npz"), "wb").close()
    assert len(store) == top + 1 + 5
    store.close()
    said = []
    store = open_writer(str(tmp_path / "contexts"), log, say=said.append)
    assert len(store) == top + 1 and not any(f.startswith(".tmp_") for f in os.listdir(log.dir))
    assert said == ["stream: reclaimed 5 orphan contexts and 1 temporary files of an interrupted commit"]
    idx, _, _, ctx = _commit((tmp_path, codec, store, log), 2, 3)
    ep = log.read(idx)
    assert ep["ctx_id"].min() == top + 1  # the orphans' ids, now referenced
    replay = ReplayBuffer()
    for _, e in ExperienceLog(str(tmp_path)).new_episodes():
        replay.add(e)
    got = retrieve(replay, np.arange(replay.size), store, codec, need_current=True)  # every context verifies
    assert got.ctx.k.shape[1] == replay.size
    store.close()


def test_the_actor_refuses_a_non_finite_proposal_before_anything_moves(run):
    from types import SimpleNamespace

    from acob.types import Context
    from stream.actor_loop import ActorConfig, ActorEnv, run_actor

    tmp_path, codec, store, _ = run
    store.close()
    stepped = []
    state = SimpleNamespace(reward=0.0, done=0.0, success=0.0)
    env = SimpleNamespace(jit_reset=lambda k: state, jit_step=lambda s, u: stepped.append(u) or s)
    k, v, mask = _contexts(1, 0)

    class Core:
        def encode(self, obs):
            return Context(k=k, v=v, mask=mask), np.zeros((1, 32), np.float32)

        def act(self, obs, rng):
            a = np.zeros((1, CFG.horizon, CFG.action_dim), np.float32)
            a[0, 1, 2] = np.nan
            return *self.encode(obs), a, PolicyVersion(0, 7)

    obs = SimpleNamespace(state=np.zeros((1, CFG.state_dim), np.float32))
    ae = ActorEnv(
        env=env,
        obs_fn=lambda s: obs,
        operator=lambda s, prop, rng: (False, prop),
        to_env=lambda a: a,
        to_model=lambda a: a,
    )
    with pytest.raises(
        FloatingPointError, match="policy version 0:7 proposed a non-finite chunk at episode 0, decision 0"
    ):
        run_actor(
            str(tmp_path),
            ae,
            Core(),
            codec,
            ActorConfig(max_decisions=3),
            critic_dims=range(3),
            critic_steps=None,
            correction_eps=1e-3,
            episodes=1,
        )
    assert stepped == [] and ExperienceLog(str(tmp_path)).indices() == []
    ContextStore.open(str(tmp_path / "contexts")).close()  # the actor released the store on the way out


def test_stored_chunks_are_the_executed_commands_and_a_time_limit_is_a_truncation(run):
    """Every stored a_exec is built as a demonstration's chunk is: the commands executed at the
    H control steps from its decision on, whoever issued them (not an operator's open-loop
    intent for steps the next decisions replaced), clipped to the policy's range; an episode cut
    by the time limit stores done = 0 (TD bootstraps) and truncated = 1."""
    from types import SimpleNamespace

    from acob.types import Context
    from stream.actor_loop import ActorConfig, ActorEnv, run_actor

    tmp_path, codec, store, _ = run
    store.close()
    he, h, d = 3, CFG.horizon, CFG.action_dim
    limit = 2 * he + 1  # control steps: decisions of 3, 3, then 1 before the time limit

    def state(n):
        return SimpleNamespace(
            reward=0.0, done=float(n >= limit), success=0.0, n=n, metrics={"truncated": float(n >= limit)}
        )

    env = SimpleNamespace(jit_reset=lambda k: state(0), jit_step=lambda s, u: state(s.n + 1))
    k, v, mask = _contexts(1, 0)

    class Core:
        t = 0

        def encode(self, obs):
            return Context(k=k, v=v, mask=mask), np.zeros((1, 32), np.float32)

        def act(self, obs, rng):
            self.t += 1
            a = np.full((1, h, d), 0.1 * self.t, np.float32)  # proposals 0.1, 0.2, 0.3
            return *self.encode(obs), a, PolicyVersion(0, 1)

    def operator(s, prop, rng):  # takes over the first decision with an open-loop intent
        if s.n == 0:
            cmd = np.full_like(prop, -0.5)
            cmd[he:] = 9.0  # an intent for later steps that never runs
            return True, cmd
        return False, prop

    obs = SimpleNamespace(state=np.zeros((1, CFG.state_dim), np.float32))
    ae = ActorEnv(env=env, obs_fn=lambda s: obs, operator=operator, to_env=lambda a: a, to_model=lambda a: a)
    run_actor(
        str(tmp_path),
        ae,
        Core(),
        codec,
        ActorConfig(executed_steps=he, max_decisions=5),
        critic_dims=range(d),
        critic_steps=he,
        correction_eps=1e-3,
        episodes=1,
    )
    ep = ExperienceLog(str(tmp_path)).read(0)
    executed = np.concatenate([np.full(he, -0.5), np.full(he, 0.2), np.full(1, 0.3)])
    want = executed[np.minimum(np.arange(3)[:, None] * he + np.arange(h), len(executed) - 1)]
    np.testing.assert_allclose(ep["a_exec"][..., 0], want, atol=1e-6)
    assert np.abs(ep["a_exec"]).max() <= 1.0
    replay = ReplayBuffer()
    replay.add(ep)
    np.testing.assert_allclose(replay.take(np.arange(3))["a_bc"], ep["a_exec"])  # BC imitates what ran
    np.testing.assert_array_equal(ep["done"], [0, 0, 0])
    np.testing.assert_array_equal(ep["truncated"], [0, 0, 1])
    np.testing.assert_array_equal(ep["c"], [1, 0, 0])


def test_executed_chunks_clip_to_the_policy_range():
    from stream.actor_loop import executed_chunks

    u = np.array([[0.5], [3.0], [-2.0], [0.1]], np.float32)
    got = executed_chunks(u, np.array([0, 2]), 3, lambda a: a)
    np.testing.assert_allclose(got[..., 0], [[0.5, 1.0, -1.0], [-1.0, 0.1, 0.1]])


def test_an_operators_label_is_what_bc_imitates_and_the_critic_still_scores_what_ran(run):
    """An operator exposing ``last_label`` (the simulated operator's intent, OperatorAdapter's
    label "intent") gives the commands BC imitates at the control steps it corrected: every BC
    chunk holds the per-step labels of the H steps from its decision on, as a demonstration's
    does (the label where the operator was in control, else what ran), clipped to the policy's
    range; a_exec stays the executed commands."""
    from types import SimpleNamespace

    from acob.types import Context
    from stream.actor_loop import ActorConfig, ActorEnv, run_actor

    tmp_path, codec, store, _ = run
    store.close()
    he, h, d = 3, CFG.horizon, CFG.action_dim

    def state(n):
        return SimpleNamespace(reward=0.0, done=float(n >= 3 * he), success=0.0, n=n, metrics={})

    env = SimpleNamespace(jit_reset=lambda k: state(0), jit_step=lambda s, u: state(s.n + 1))
    k, v, mask = _contexts(1, 0)

    class Core:
        def encode(self, obs):
            return Context(k=k, v=v, mask=mask), np.zeros((1, 32), np.float32)

        def act(self, obs, rng):
            return *self.encode(obs), np.full((1, h, d), 0.1, np.float32), PolicyVersion(0, 1)

    class Operator:  # corrects the second decision with keyboard-like steps, meaning a larger move
        last_label = None

        def __call__(self, s, prop, rng):
            self.last_label = None
            if s.n == he:
                self.last_label = np.full_like(prop, 0.6)
                self.last_label[0] = 3.0  # beyond the policy's range: clipped
                return True, np.full_like(prop, 0.02)
            return False, prop

    obs = SimpleNamespace(state=np.zeros((1, CFG.state_dim), np.float32))
    ae = ActorEnv(env=env, obs_fn=lambda s: obs, operator=Operator(), to_env=lambda a: a, to_model=lambda a: a)
    run_actor(
        str(tmp_path),
        ae,
        Core(),
        codec,
        ActorConfig(executed_steps=he, max_decisions=5),
        critic_dims=range(d),
        critic_steps=he,
        correction_eps=1e-3,
        episodes=1,
    )
    ep = ExperienceLog(str(tmp_path)).read(0)
    np.testing.assert_allclose(ep["a_exec"][1, :he, 0], 0.02, atol=1e-6)  # the critic: what ran
    # Control steps 0-8: the policy's 0.1 at 0-2 and 6-8; the operator's label at 3-5 (3.0 clipped).
    per_step = np.full((3 * he, d), 0.1, np.float32)
    per_step[he : 2 * he] = 0.6
    per_step[he] = 1.0
    for t in range(3):  # chunk t: steps 3t .. 3t + H - 1, past the end the last step repeated
        want = per_step[np.minimum(he * t + np.arange(h), 3 * he - 1)]
        np.testing.assert_allclose(ep["a_bc"][t], want, atol=1e-6)
    np.testing.assert_allclose(ep["a_bc"][2], ep["a_exec"][2])  # nothing corrected from there on
    np.testing.assert_array_equal(ep["c"], [0, 1, 0])


def test_four_robots_share_each_inference_and_commit_their_own_episodes(run):
    """num_robots = 4 (issue 28): one batched inference per decision for all robots, each robot
    with its own operator and its episode committed the moment it ends (contexts and critic
    inputs of that robot only); a robot that finishes early starts its next episode while the
    others go on; robot time adds up over robots, and the lockstep gate counts all of it."""
    import threading
    from types import SimpleNamespace

    from flax import struct

    from acob.types import Context
    from stream.actor_loop import ActorConfig, ActorEnv, run_actor
    from stream.layout import RunLayout
    from stream.learner_loop import LockstepGate, StreamConfig

    tmp_path, codec, store, _ = run
    store.close()
    he, h, d, n_rob = 3, CFG.horizon, CFG.action_dim, 4
    _, _, mask1 = _contexts(1, 0)

    @struct.dataclass
    class Obs:
        state: np.ndarray

    def make_env(i):  # robot i's episodes last i + 1 decisions
        def state(n):
            return SimpleNamespace(reward=0.0, done=float(n >= he * (i + 1)), success=1.0, n=n, metrics={})

        return SimpleNamespace(jit_reset=lambda k: state(0), jit_step=lambda s, u: state(s.n + 1))

    class Operator:
        def __init__(self):
            self.resets = 0

        def reset(self):
            self.resets += 1

        def __call__(self, s, prop, rng):
            return False, prop

    calls = []

    class Core:
        def encode(self, obs):  # every row's context and features carry its robot's id
            rows = np.asarray(obs.state)[:, 0]
            k = np.broadcast_to(
                rows[None, :, None, None, None], (CFG.depth, len(rows), mask1.shape[1], CFG.num_kv_heads, CFG.head_dim)
            )
            feat = np.broadcast_to(rows[:, None], (len(rows), 32)).astype(np.float32)
            return Context(k=k.astype(np.float32), v=k.astype(np.float32), mask=np.repeat(mask1, len(rows), 0)), feat

        def act(self, obs, rng):
            calls.append(len(np.asarray(obs.state)))
            return *self.encode(obs), np.full((len(np.asarray(obs.state)), h, d), 0.1, np.float32), PolicyVersion(0, 1)

    ops = [Operator() for _ in range(n_rob)]
    aes = [
        ActorEnv(
            env=make_env(i),
            obs_fn=lambda s, i=i: Obs(state=np.full((1, CFG.state_dim), float(i), np.float32)),
            operator=ops[i],
            to_env=lambda a: a,
            to_model=lambda a: a,
        )
        for i in range(n_rob)
    ]
    sc = StreamConfig(batch=10_000, updates_per_robot_s=1.0, lockstep=True)
    open(RunLayout(str(tmp_path)).learner_ready, "w").close()
    sub = SimpleNamespace(active=lambda: (PolicyVersion(0, 10**9), None))
    gate = LockstepGate(str(tmp_path), sc, sub, threading.Event())
    summaries = run_actor(
        str(tmp_path),
        aes,
        Core(),
        codec,
        ActorConfig(executed_steps=he, max_decisions=10, num_robots=n_rob),
        critic_dims=range(d),
        critic_steps=he,
        correction_eps=1e-3,
        episodes=10,
        before_episode=gate.wait,
    )
    log = ExperienceLog(str(tmp_path))
    ctx_store = ContextStore.open(str(tmp_path / "contexts"), writable=False)
    assert len(summaries) == 10 and sorted(s["episode"] for s in summaries) == log.indices() == list(range(10))
    assert set(calls) == {n_rob}  # one inference for all four, always
    order = [s["robot"] for s in summaries]  # commit order
    assert set(order) == set(range(n_rob))
    assert order.index(3) > [i for i, r in enumerate(order) if r == 0][1]  # robot 0 went on meanwhile
    for s in summaries:
        ep = log.read(s["episode"])
        assert len(ep["ctx_id"]) == s["robot"] + 1  # its own episode's length
        np.testing.assert_array_equal(ep["feat"], float(s["robot"]))  # its own rows of each inference
        np.testing.assert_array_equal(
            ctx_store.get(np.concatenate([ep["ctx_id"], ep["next_ctx_id"][-1:]])), float(s["robot"])
        )  # its own contexts, the final one too
    assert [o.resets for o in ops] == [order.count(i) for i in range(n_rob)]
    total = sum(float(np.sum(log.read(i)["n_exec"])) for i in log.indices())
    assert total == sum(he * (r + 1) for r in order)
    gate.wait()
    assert gate.robot_steps == total  # summed over the robots
