"""The actor-learner network link (stream.receiver, stream.remote, stream.wire) on loopback:
exactly-once uploads, tokens, malformed and oversized messages, backpressure, policy push,
reconnection after a cut link and a silently dead one, TLS. No model: synthetic episodes in a
real context store and episode log, as the actor commits them."""

import io
import os
import shutil
import subprocess
import threading
import time
import zipfile

import grpc
import numpy as np
import pytest

from stream.buffers import ExperienceLog
from stream.context_store import ContextStore
from stream.layout import RunLayout
from stream.net import NetConfig, parse_address, read_token
from stream.policy import FileTransport, PolicyVersion
from stream.receiver import LearnerServer
from stream.remote import EpisodeUploader, LearnerClient, LinkError, RemotePolicyTransport
from stream.wire import BadMessage, episode_message, pack, read_upload
from tests.netproxy import Proxy

TOKEN = "a-test-token-of-some-length"
SHAPE = (2, 1, 3, 1, 2)  # record [2, L, Tc, Hkv, Dh]
FAST = NetConfig(deadline_s=5.0, heartbeat_s=0.2, dead_after_s=1.5, backoff_s=0.05, max_backoff_s=0.3)


def _run_dir(path) -> str:
    d = str(path)
    ContextStore.create(RunLayout(d).contexts, SHAPE, "float32", capacity=4096).close()
    ExperienceLog(d)
    return d


def _commit(run_dir, n, *, seed=0, steps=4):
    """Commits ``n`` episodes as the actor does: records durably first, then the episode file."""
    rng = np.random.default_rng(seed)
    log = ExperienceLog(run_dir)
    store = ContextStore.open(RunLayout(run_dir).contexts)
    try:
        for _ in range(n):
            ids = store.put(rng.normal(size=(steps + 1, *SHAPE)).astype(np.float32))
            log.write(
                {
                    "ctx_id": ids[:-1],
                    "next_ctx_id": ids[1:],
                    "ctx_mask": np.ones((steps, SHAPE[2]), bool),
                    "next_ctx_mask": np.ones((steps, SHAPE[2]), bool),
                    "feat": rng.normal(size=(steps, 5)).astype(np.float32),
                    "feat_next": rng.normal(size=(steps, 5)).astype(np.float32),
                    "state": rng.normal(size=(steps, 3)).astype(np.float32),
                    "state_next": rng.normal(size=(steps, 3)).astype(np.float32),
                    "a_exec": rng.uniform(-1, 1, (steps, 2, 3)).astype(np.float32),
                    "a_prop": rng.uniform(-1, 1, (steps, 2, 3)).astype(np.float32),
                    "intervened": np.zeros(steps, np.float32),
                    "rewards": np.zeros((steps, 2), np.float32),
                    "done": (np.arange(steps) == steps - 1).astype(np.float32),
                    "c": np.zeros(steps, np.float32),
                    "success": np.ones(steps, np.float32),
                    "robot": np.zeros(steps, np.int32),
                }
            )
    finally:
        store.close()


def _contents(run_dir):
    """Each episode's columns and the records its ids name, keyed by (source, episode)."""
    log = ExperienceLog(run_dir)
    store = ContextStore.open(RunLayout(run_dir).contexts, writable=False)
    out = {}
    try:
        for i in log.indices():
            ep = log.read(i)
            key = (int(ep["source_actor"][0]), int(ep["source_episode"][0])) if "source_actor" in ep else i
            out[key] = (store.get(ep["ctx_id"]), store.get(ep["next_ctx_id"]), ep["a_exec"])
    finally:
        store.close()
    return out


def _wait(cond, timeout=60.0, what="condition"):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def learner(tmp_path):
    d = _run_dir(tmp_path / "learner")
    server = LearnerServer(d, "127.0.0.1:0", token=TOKEN, cfg=FAST, log=lambda s: None).start()
    yield server
    server.stop(grace=0)


def test_uploads_arrive_once_with_their_contexts_after_lost_acks_and_restarts(tmp_path, learner):
    actor = _run_dir(tmp_path / "actor")
    _commit(actor, 5)
    client = LearnerClient(learner.address, TOKEN, cfg=FAST)
    up = EpisodeUploader(actor, client, log=lambda s: None).start()
    assert up.drain(timeout=60)
    up.close()
    # Every acknowledgement lost: the actor restarts and uploads all five again.
    os.remove(os.path.join(actor, "uploads.json"))
    up = EpisodeUploader(actor, client, log=lambda s: None).start()
    assert up.drain(timeout=60) and up.duplicates == 5
    up.close()
    # The learner restarts too: it rebuilds which uploads it holds from its episode files.
    learner.stop(grace=0)
    again = LearnerServer(learner.run_dir, "127.0.0.1:0", token=TOKEN, cfg=FAST, log=lambda s: None).start()
    try:
        os.remove(os.path.join(actor, "uploads.json"))
        client2 = LearnerClient(again.address, TOKEN, cfg=FAST)
        up = EpisodeUploader(actor, client2, log=lambda s: None).start()
        assert up.drain(timeout=60) and up.duplicates == 5
        up.close()
        client2.close()
    finally:
        again.stop(grace=0)
    got = _contents(learner.run_dir)
    assert len(ExperienceLog(learner.run_dir).indices()) == 5
    log = ExperienceLog(actor)
    store = ContextStore.open(RunLayout(actor).contexts, writable=False)
    for i in log.indices():
        ep = log.read(i)
        k, kn, a = got[(up.actor, i)]
        np.testing.assert_array_equal(k, store.get(ep["ctx_id"]))
        np.testing.assert_array_equal(kn, store.get(ep["next_ctx_id"]))
        np.testing.assert_array_equal(a, ep["a_exec"])
    store.close()
    client.close()


def test_a_bad_token_is_refused_with_a_clear_error_and_stops_the_uploader(tmp_path, learner):
    actor = _run_dir(tmp_path / "actor")
    _commit(actor, 1)
    bad = LearnerClient(learner.address, "not-the-token-at-all-no", cfg=FAST)
    up = EpisodeUploader(actor, bad, log=lambda s: None).start()
    with pytest.raises(LinkError, match="UNAUTHENTICATED.*token"):
        up.drain(timeout=30)
    up.close()
    assert learner.refused >= 1 and learner.uploads == 0
    good = LearnerClient(learner.address, TOKEN, cfg=FAST)
    up = EpisodeUploader(actor, good, log=lambda s: None).start()
    assert up.drain(timeout=30) and learner.uploads == 1
    up.close()
    bad.close()
    good.close()


def _good_message(actor_dir, index=0):
    store = ContextStore.open(RunLayout(actor_dir).contexts, writable=False)
    try:
        return episode_message(ExperienceLog(actor_dir).read(index), store, actor=7, index=index)
    finally:
        store.close()


def _edited(message, **changes):
    with np.load(io.BytesIO(message), allow_pickle=False) as z:
        cols = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            cols.pop(k)
        else:
            cols[k] = v
    buf = io.BytesIO()
    np.savez(buf, **cols)
    return buf.getvalue()


def test_malformed_and_oversized_uploads_are_refused_and_the_server_keeps_serving(tmp_path):
    d = _run_dir(tmp_path / "learner")
    server = LearnerServer(d, "127.0.0.1:0", token=TOKEN, cfg=FAST, log=lambda s: None).start()
    actor = _run_dir(tmp_path / "actor")
    _commit(actor, 1)
    good = _good_message(actor)
    pickled = io.BytesIO()
    np.savez(pickled, ctx_id=np.array([{"x": 1}], dtype=object))
    cases = {
        "not an npz": b"\x00garbage" * 10,
        "Object arrays": pickled.getvalue(),
        "missing episode columns": _edited(good, a_exec=None),
        "leading dim": _edited(good, done=np.zeros(9, np.float32)),
        "kept positions": _edited(good, ctx_mask=np.ones((4, SHAPE[2] + 1), bool)),
        "NaN or inf": _edited(good, a_prop=np.full((4, 2, 3), np.nan, np.float32)),
        "not a whole number": _edited(good, __records__=np.zeros(7, np.uint8)),
        "integer indices": _edited(good, ctx_id=np.array([0, 1, 2, 99])),
        "not in the episode schema": _edited(good, source_actor=np.zeros(4, np.int64)),
        "exceeds": good + b"\x00" * (2 << 20),
    }
    compressed = io.BytesIO()
    with np.load(io.BytesIO(good), allow_pickle=False) as z:
        np.savez_compressed(compressed, **{k: z[k] for k in z.files})
    foreign = io.BytesIO()
    with zipfile.ZipFile(foreign, "w") as zf, zipfile.ZipFile(io.BytesIO(good)) as src:
        for info in src.infolist():
            zf.writestr(info, src.read(info))
        zf.writestr("notes.txt", b"not an array")
    cases.update(
        {
            "not a stored .npy": compressed.getvalue(),
            "'notes.txt' is not a stored": foreign.getvalue(),
            "truncated must have 1 dims": _edited(good, truncated=np.zeros((4, 5), np.float32)),
            "rewards must have 2 dims": _edited(good, rewards=np.zeros(4, np.float32)),
            "a_prop must have the shape of a_exec": _edited(good, a_prop=np.zeros((4, 2, 4), np.float32)),
        }
    )
    small = NetConfig(**{**FAST.__dict__, "max_upload_bytes": len(good) + 1024})
    server.stop(grace=0)
    server = LearnerServer(d, "127.0.0.1:0", token=TOKEN, cfg=small, log=lambda s: None).start()
    client = LearnerClient(server.address, TOKEN, cfg=FAST)
    try:
        for what, message in cases.items():
            with pytest.raises(grpc.RpcError) as e:
                client.upload(message)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, what
            assert what in e.value.details(), (what, e.value.details())
        assert server.refused == len(cases) and not ExperienceLog(d).indices()
        raw = client.channel.stream_unary("/vla_precision.Stream/Upload")
        with pytest.raises(grpc.RpcError, match="needs a deadline"):  # it could hold a commit slot for ever
            raw(iter([good]), metadata=(("authorization", f"Bearer {TOKEN}"),))
        assert client.upload(good) == (0, False)  # still serving
    finally:
        client.close()
        server.stop(grace=0)


def test_an_upload_that_differs_from_the_learners_episodes_is_refused(tmp_path, learner):
    actor = _run_dir(tmp_path / "actor")
    _commit(actor, 1)
    client = LearnerClient(learner.address, TOKEN, cfg=FAST)
    good = _good_message(actor)
    assert client.upload(good) == (0, False)
    wide = _edited(_good_message(actor), a_exec=np.zeros((4, 2, 4), np.float32))
    with pytest.raises(grpc.RpcError, match="a_exec") as e:
        client.upload(_edited(wide, __upload__=np.array([7, 1])))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    client.close()


def test_an_actors_float64_columns_join_a_learner_whose_episodes_hold_float32(tmp_path, learner):
    """The learner's log starts with preloaded demonstrations (float32 flags); a local actor writes
    its flags as float64: same kind, same layout, so the upload is taken and cast."""
    learner.stop(grace=0)
    _commit(learner.run_dir, 1)  # stands for a preloaded demonstration (float32)
    server = LearnerServer(learner.run_dir, "127.0.0.1:0", token=TOKEN, cfg=FAST, log=lambda s: None).start()
    actor = _run_dir(tmp_path / "actor")
    _commit(actor, 1)
    ep = ExperienceLog(actor).read(0)
    message = _edited(_good_message(actor), done=ep["done"].astype(np.float64), n_exec=np.full(4, 3.0))
    client = LearnerClient(server.address, TOKEN, cfg=FAST)
    try:
        with pytest.raises(grpc.RpcError, match="n_exec"):  # a column the learner's episodes lack
            client.upload(message)
        index, _ = client.upload(_edited(message, n_exec=None))
        assert ExperienceLog(learner.run_dir).read(index)["done"].dtype == np.float32
        with pytest.raises(grpc.RpcError, match="done is bool"):  # another kind is refused
            client.upload(_edited(message, n_exec=None, done=np.zeros(4, bool), __upload__=np.array([7, 5])))
    finally:
        client.close()
        server.stop(grace=0)


def test_read_upload_round_trip_and_schema():
    rng = np.random.default_rng(1)

    class Store:
        def get(self, ids):
            return np.stack([np.full(SHAPE, float(i), np.float32) for i in ids])

    ep = {
        "ctx_id": np.array([5, 9, 5]),
        "next_ctx_id": np.array([9, 5, 11]),
        "ctx_mask": np.ones((3, SHAPE[2]), bool),
        "next_ctx_mask": np.ones((3, SHAPE[2]), bool),
        **{k: rng.normal(size=(3, 2)).astype(np.float32) for k in ("feat", "feat_next", "state", "state_next")},
        **{k: rng.normal(size=(3, 2, 2)).astype(np.float32) for k in ("a_exec", "a_prop")},
        **{k: np.zeros(3, np.float32) for k in ("intervened", "done", "c", "success")},
        "rewards": np.zeros((3, 2), np.float32),
    }
    up = read_upload(episode_message(ep, Store(), actor=3, index=4), record_shape=SHAPE, record_dtype=np.float32)
    assert (up.actor, up.index) == (3, 4) and len(up.records) == 3  # contexts 5, 9, 11 sent once each
    np.testing.assert_array_equal(up.records[up.columns["ctx_id"], 0, 0, 0, 0, 0], [5, 9, 5])
    np.testing.assert_array_equal(up.records[up.columns["next_ctx_id"], 0, 0, 0, 0, 0], [9, 5, 11])
    with pytest.raises(BadMessage, match="bytes"):
        read_upload("text", record_shape=SHAPE, record_dtype=np.float32)
    with pytest.raises(TypeError):
        pack({"x": np.array(["a"])})


def test_backpressure_one_upload_in_flight_and_the_backlog_waits_on_disk(tmp_path):
    d = _run_dir(tmp_path / "learner")
    gate, entered = threading.Event(), threading.Event()

    def before_commit(actor, index):
        entered.set()
        gate.wait(60)

    cfg = NetConfig(**{**FAST.__dict__, "max_inflight": 1})
    server = LearnerServer(d, "127.0.0.1:0", token=TOKEN, cfg=cfg, log=lambda s: None, before_commit=before_commit)
    server.start()
    actors = [_run_dir(tmp_path / f"actor{i}") for i in range(3)]
    clients = [LearnerClient(server.address, TOKEN, cfg=FAST) for _ in actors]
    said = []
    try:
        _commit(actors[0], 1, seed=0)
        ups = [EpisodeUploader(actors[0], clients[0], log=lambda s: None).start()]
        assert entered.wait(60)  # the learner is stuck committing the first upload
        for i, a in enumerate(actors):
            _commit(a, 4, seed=10 + i)  # the actors go on committing locally
        ups += [EpisodeUploader(a, c, log=said.append).start() for a, c in zip(actors[1:], clients[1:])]
        _wait(lambda: all(u.retries > 0 for u in ups[1:]), what="busy refusals")  # max_inflight = 1
        assert any("RESOURCE_EXHAUSTED" in s for s in said)  # refused at once, not queued
        assert all(u.in_flight <= 1 for u in ups) and server.uploads == 0
        assert [u.pending() for u in ups] == [5, 4, 4]
        gate.set()
        for u in ups:
            assert u.drain(timeout=120)
        assert server.uploads == 13 and len(ExperienceLog(d).indices()) == 13
        keys = set(_contents(d))
        assert len(keys) == 13 and {k[0] for k in keys} == {u.actor for u in ups}
    finally:
        gate.set()
        for u in ups:
            u.close()
        for c in clients:
            c.close()
        server.stop(grace=0)


def _publish(d, step, value):
    FileTransport(RunLayout(d).policy).publish(PolicyVersion(0, step), {"w": np.full((3,), value, np.float32)})


def test_policies_are_pushed_and_the_actor_reconnects_after_a_cut_and_a_dead_link(tmp_path, learner):
    heard = []
    learner.log = heard.append
    _publish(learner.run_dir, 1, 1.0)
    proxy = Proxy(learner.port)
    said = []
    client = LearnerClient(f"127.0.0.1:{proxy.port}", TOKEN, cfg=FAST)
    t = RemotePolicyTransport(client, log=said.append)
    try:
        _wait(lambda: t.latest_version() == (0, 1), what="the first policy")
        np.testing.assert_array_equal(t.fetch(PolicyVersion(0, 1))["w"], [1, 1, 1])
        _publish(learner.run_dir, 2, 2.0)
        _wait(lambda: t.latest_version() == (0, 2), what="the pushed policy")
        assert not t.learner_ready()
        open(RunLayout(learner.run_dir).learner_ready, "w").close()
        _wait(t.learner_ready, what="readiness")
        # A cut link: the stream breaks, the actor keeps its policy and reconnects with backoff.
        proxy.cut()
        _publish(learner.run_dir, 3, 3.0)
        _wait(lambda: t.latest_version() == (0, 3), what="the policy after a cut")
        assert t.reconnects >= 1
        _wait(lambda: any("policy stream to" in s and "ended" in s for s in heard), what="the learner's log of it")
        # A silently dead link (no byte moves, nothing closes): the heartbeat's absence finds it.
        proxy.frozen.set()
        _wait(lambda: any("no word from the learner" in s for s in said), timeout=30, what="dead-link detection")
        assert t.latest_version() == (0, 3)  # acting on the last policy throughout
        proxy.frozen.clear()
        _publish(learner.run_dir, 4, 4.0)
        _wait(lambda: t.latest_version() == (0, 4), what="the policy after the dead link")
        with pytest.raises(FileNotFoundError):
            t.fetch(PolicyVersion(0, 3))  # superseded: the subscriber asks again
    finally:
        t.close()
        client.close()
        proxy.close()


def test_an_upload_over_a_dead_link_fails_at_its_deadline_and_then_arrives(tmp_path, learner):
    actor = _run_dir(tmp_path / "actor")
    _commit(actor, 2)
    proxy = Proxy(learner.port)
    cfg = NetConfig(**{**FAST.__dict__, "deadline_s": 1.0})
    said = []
    client = LearnerClient(f"127.0.0.1:{proxy.port}", TOKEN, cfg=cfg)
    proxy.frozen.set()
    up = EpisodeUploader(actor, client, log=said.append).start()
    try:
        _wait(lambda: any("DEADLINE_EXCEEDED" in s or "UNAVAILABLE" in s for s in said), what="a failed attempt")
        assert learner.uploads == 0 and up.pending() == 2
        proxy.frozen.clear()
        proxy.cut()
        assert up.drain(timeout=60) and learner.uploads == 2
    finally:
        up.close()
        client.close()
        proxy.close()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make a certificate")
def test_tls(tmp_path):
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", cert, "-days", "1"]
        + ["-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True,
        capture_output=True,
    )
    d = _run_dir(tmp_path / "learner")
    tls = (key.read_bytes(), cert.read_bytes())
    server = LearnerServer(d, "127.0.0.1:0", token=TOKEN, tls=tls, cfg=FAST, log=lambda s: None).start()
    actor = _run_dir(tmp_path / "actor")
    _commit(actor, 1)
    client = LearnerClient(f"localhost:{server.port}", TOKEN, tls_ca=cert.read_bytes(), cfg=FAST)
    try:
        assert client.upload(_good_message(actor)) == (0, False)
    finally:
        client.close()
        server.stop(grace=0)


def test_addresses_and_tokens(tmp_path, monkeypatch):
    assert parse_address("7000", flag="listen", listen=True) == "127.0.0.1:7000"
    assert parse_address(":7000", flag="listen", listen=True) == "127.0.0.1:7000"
    assert parse_address("0.0.0.0:7000", flag="listen", listen=True) == "0.0.0.0:7000"
    with pytest.raises(ValueError, match="--learner=7000: expected HOST:PORT"):
        parse_address("7000", flag="learner")
    monkeypatch.delenv("VLA_STREAM_TOKEN", raising=False)
    with pytest.raises(ValueError, match="no token"):
        read_token()
    monkeypatch.setenv("VLA_STREAM_TOKEN", "short")
    with pytest.raises(ValueError, match="at least 16"):
        read_token()
    (tmp_path / "tok").write_text(TOKEN + "\n")
    assert read_token(str(tmp_path / "tok")) == TOKEN


def test_network_roles_lose_nothing_through_kill_9_cut_links_and_an_actor_restart(tmp_path):
    """Learner and actor as separate processes on loopback, through a proxy: the learner killed
    (-9) during uploads and restarted on another port, the link cut twice, the actor killed and
    restarted. Every episode the actor committed locally ends on the learner exactly once, with
    its contexts, and the restarted learner's policies reach the actor."""
    from tests.procs import Proc, tiny_reach_run

    learner_dir, actor_dir = str(tmp_path / "learner"), str(tmp_path / "actor")
    tiny_reach_run(learner_dir)
    env = {"VLA_STREAM_TOKEN": TOKEN}
    listen = "--listen=127.0.0.1:0"
    served = r"listening on 127\.0\.0\.1:(\d+) \((\d+) uploaded episodes held\)"
    learner1 = Proc(learner_dir, "learner", listen, env=env)
    proxy = Proxy(int(learner1.read_until(served, 180).group(1)))
    remote = f"--learner=127.0.0.1:{proxy.port}"
    actor1 = Proc(actor_dir, "actor", remote, "--episodes=500", "--wait_s=600", env=env)
    procs = [learner1, actor1]
    acks = r"actor: episode \d+ on the learner as (\d+)"
    try:
        actor1.read_until(acks, 300)
        learner1.kill()  # during the uploads
        learner2 = Proc(learner_dir, "learner", listen, env=env)
        procs.append(learner2)
        m = learner2.read_until(served, 180)
        assert int(m.group(2)) >= 1  # it knows which uploads it holds
        proxy.target = ("127.0.0.1", int(m.group(1)))
        proxy.cut()
        for _ in range(3):  # after the restart, and after each of two cuts under live uploads
            actor1.read_until(acks, 300, start=len(actor1.lines))
            proxy.cut()
        learner2.read_until(r"critic warm-up done", 300)  # the restarted learner trains and publishes
        actor1.read_until(r"actor: episode \d+ \(robot 0\) .* policy v1:", 300, start=len(actor1.lines))
        actor1.kill()
        actor2 = Proc(actor_dir, "actor", remote, "--episodes=3", "--wait_s=600", env=env)
        procs.append(actor2)
        assert actor2.wait(timeout=400) == 0, actor2.tail()
    finally:
        for p in procs:
            if p.p.poll() is None:
                p.kill()
        proxy.close()
    assert any("lost the policy stream" in s for s in actor1.lines), actor1.tail()
    local = ExperienceLog(actor_dir)
    me = int(open(os.path.join(actor_dir, "actor_id")).read())
    held = _contents(learner_dir)
    uploaded = sorted(k for k in held if isinstance(k, tuple))
    assert uploaded == [(me, i) for i in local.indices()]  # every local episode once, nothing else
    store = ContextStore.open(RunLayout(actor_dir).contexts, writable=False)
    try:
        for i in local.indices():
            ep = local.read(i)
            np.testing.assert_array_equal(held[(me, i)][0], store.get(ep["ctx_id"]))
    finally:
        store.close()


def test_an_actor_cloned_from_another_run_is_refused_and_the_runs_chunk_shape_is_checked(tmp_path):
    import json

    from stream.net import run_id_of
    from stream.remote import RUN_ID_FILE

    d = _run_dir(tmp_path / "learner")
    run_json = json.dumps({"preset": "tiny", "model_overrides": {"horizon": 2, "action_dim": 3}, "extra": {}})
    with open(RunLayout(d).run_json, "w") as f:
        f.write(run_json)
    server = LearnerServer(d, "127.0.0.1:0", token=TOKEN, cfg=FAST, log=lambda s: None).start()
    actor = _run_dir(tmp_path / "actor")
    _commit(actor, 1)
    client = LearnerClient(server.address, TOKEN, cfg=FAST)
    try:
        with open(os.path.join(actor, RUN_ID_FILE), "w") as f:
            f.write(run_id_of(b"another run"))
        client.for_run(actor)
        with pytest.raises(grpc.RpcError, match="copy of another run") as e:
            client.upload(_good_message(actor))
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        with open(os.path.join(actor, RUN_ID_FILE), "w") as f:
            f.write(run_id_of(run_json.encode()))
        client.for_run(actor)
        wide = _edited(_good_message(actor), **{k: np.zeros((4, 2, 4), np.float32) for k in ("a_exec", "a_prop")})
        with pytest.raises(grpc.RpcError, match="the run's chunk"):
            client.upload(wide)
        assert client.upload(_good_message(actor)) == (0, False)
    finally:
        client.close()
        server.stop(grace=0)


def test_clone_run_copies_the_checkpoint_in_chunks_and_makes_an_empty_store(tmp_path):
    import json

    from stream.remote import RUN_ID_FILE, clone_run

    d = _run_dir(tmp_path / "learner")
    stats = tmp_path / "norm_stats.json"
    stats.write_text('{"mean": [0.0]}')
    spec = {"preset": "tiny", "model_overrides": {}, "extra": {"norm_stats": str(stats)}}
    spec["stream"] = {"unpaced_episodes": 80}  # the learner's 80 preloaded demonstrations
    with open(RunLayout(d).run_json, "w") as f:
        json.dump(spec, f)
    rng = np.random.default_rng(0)
    blobs = {"a": rng.bytes(3500), "sub/b": rng.bytes(10), "empty": b""}
    for name, body in blobs.items():
        os.makedirs(os.path.dirname(os.path.join(RunLayout(d).stage1, name)), exist_ok=True)
        with open(os.path.join(RunLayout(d).stage1, name), "wb") as f:
            f.write(body)
    cfg = NetConfig(**{**FAST.__dict__, "chunk_bytes": 1000})  # four chunks of "a"
    server = LearnerServer(d, "127.0.0.1:0", token=TOKEN, cfg=cfg, log=lambda s: None).start()
    client = LearnerClient(server.address, TOKEN, cfg=cfg)
    actor = str(tmp_path / "actor")
    try:
        os.makedirs(os.path.join(actor, "stage1"))
        open(os.path.join(actor, "stage1", "stale"), "w").close()  # a clone killed before its run.json
        clone_run(client, actor, log=lambda s: None)
    finally:
        client.close()
        server.stop(grace=0)
    for name, body in blobs.items():
        with open(os.path.join(actor, "stage1", name), "rb") as f:
            assert f.read() == body
    assert not os.path.exists(os.path.join(actor, "stage1", "stale"))
    copy = json.load(open(RunLayout(actor).run_json))
    assert copy["preset"] == "tiny" and open(copy["extra"]["norm_stats"]).read() == stats.read_text()
    assert copy["stream"]["unpaced_episodes"] == 0  # the copy's log holds no demonstrations
    assert open(os.path.join(actor, RUN_ID_FILE)).read() == server.run_id
    store = ContextStore.open(RunLayout(actor).contexts, writable=False)
    assert store.record_shape == SHAPE
    store.close()
