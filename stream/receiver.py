"""The learner host's network end: uploaded episodes into the run's store, policies out to actors.

``LearnerServer`` is the one writer of the run directory's context store and episode log (the
learner reads them as it reads a local actor's), so the learner host's files stay the single
source of truth. An upload is committed as a local actor's episode is (records durably in the
store, then the episode file by write-then-rename) and acknowledged only after that, with the
episode's key (actor id, the actor's episode index) stored in the file: an upload retried after
a lost acknowledgement, or after a learner restart, finds its key and is acknowledged again
without a second commit. A learner killed mid-commit leaves at most orphan records, which
``stream.buffers.open_writer`` reclaims when it restarts.

Bounded: gRPC reads at most ``NetConfig.max_upload_bytes`` of one upload and at most
``max_inflight`` uploads are committed at once (the rest are refused with RESOURCE_EXHAUSTED and
retried by the actor); the thread pool and the number of calls served at once are fixed. Every
call must carry the shared token (``authorization: Bearer <token>``); a malformed or oversized
message is refused with INVALID_ARGUMENT naming the fault, and the server keeps serving. It
binds to loopback unless given another address; TLS when given a certificate and key.
"""

from __future__ import annotations

import hmac
import json
import os
import threading
import time
from collections.abc import Callable
from concurrent import futures

import grpc
import numpy as np

from stream.buffers import ExperienceLog, open_writer
from stream.layout import RunLayout
from stream.net import RUN_ID_KEY, SERVICE, NetConfig, join_chunks, run_id_of
from stream.policy import CorruptPolicy, FileTransport
from stream.wire import (
    HEARTBEAT,
    SOURCE_COLUMNS,
    BadMessage,
    ack_message,
    file_chunk_message,
    policy_message,
    read_upload,
)

__all__ = ["LearnerServer", "run_files"]


def run_files(run_dir: str) -> dict[str, str]:
    """What an actor host needs to act for a run, as {name in the copy: path here}: run.json,
    the Stage-I checkpoint, the norm stats the task env reads (``norm_stats.json`` in the copy)
    and the store's layout."""
    layout = RunLayout(run_dir)
    files = {"run.json": layout.run_json}
    for root, _, names in os.walk(layout.stage1):
        for n in names:
            path = os.path.join(root, n)
            files["stage1/" + os.path.relpath(path, layout.stage1)] = path
    with open(layout.run_json) as f:
        stats = json.load(f).get("extra", {}).get("norm_stats")
    if stats:
        files["norm_stats.json"] = stats if os.path.isabs(stats) else os.path.join(os.getcwd(), stats)
    files["contexts/store.json"] = os.path.join(layout.contexts, "store.json")
    return files


class LearnerServer:
    """Serves ``vla_precision.Stream`` for the run in ``run_dir`` (see stream.net)."""

    def __init__(
        self,
        run_dir: str,
        address: str = "127.0.0.1:0",
        *,
        token: str,
        tls: tuple[bytes, bytes] | None = None,
        cfg: NetConfig | None = None,
        log: Callable[[str], None] = print,
        before_commit: Callable[[int, int], None] | None = None,
        on_commit: Callable[[int, int, int, dict], None] | None = None,
    ):
        """``tls``: (PEM private key, PEM certificate chain). ``before_commit(actor, index)`` runs
        before each new episode is committed (a hook for tests; it may block);
        ``on_commit(actor, index, learner_index, columns)`` after it is."""
        if not token:
            raise ValueError("LearnerServer needs a token")
        cfg = cfg or NetConfig()
        self.run_dir, self.cfg, self.log, self._before, self._after = run_dir, cfg, log, before_commit, on_commit
        self._auth = f"Bearer {token}".encode()
        self._lock = threading.Lock()  # one commit at a time: the store has one writer
        self._slots = threading.BoundedSemaphore(cfg.max_inflight)
        self._clones = threading.BoundedSemaphore(cfg.max_inflight)
        self._stop = threading.Event()
        self.episodes = ExperienceLog(run_dir)
        self.store = open_writer(RunLayout(run_dir).contexts, self.episodes, say=log)
        self._committed: dict[tuple[int, int], int] = {}
        self._template = None
        for i in self.episodes.indices():  # which uploads this run already holds
            cols = self.episodes.read(i, keys=set(SOURCE_COLUMNS))
            if all(k in cols for k in SOURCE_COLUMNS):
                self._committed[(int(cols["source_actor"][0]), int(cols["source_episode"][0]))] = i
        if self.episodes.indices():
            self._template = self.episodes.read(self.episodes.indices()[-1])
        self._actions = None  # the run's chunk (H, D), when its run.json says
        self.run_id = None  # what an actor's copy of this run says it was cloned from
        if os.path.exists(RunLayout(run_dir).run_json):
            with open(RunLayout(run_dir).run_json, "rb") as f:
                self.run_id = run_id_of(f.read())
            from acob.config import get_preset

            with open(RunLayout(run_dir).run_json) as f:
                spec = json.load(f)
            model, over = get_preset(spec["preset"]), spec["model_overrides"]
            self._actions = (int(over.get("horizon", model.horizon)), int(over.get("action_dim", model.action_dim)))
        self.uploads = self.duplicates = self.refused = 0
        workers = cfg.max_inflight + cfg.max_streams + 2
        self._pool = futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="learner-server")
        self._server = grpc.server(
            self._pool,
            options=cfg.server_options(),
            maximum_concurrent_rpcs=workers,  # more are refused at once, never queued without bound
        )
        handlers = {
            "Upload": grpc.stream_unary_rpc_method_handler(self._upload),
            "Subscribe": grpc.unary_stream_rpc_method_handler(self._subscribe),
            "RunFiles": grpc.unary_stream_rpc_method_handler(self._run_files),
        }
        self._server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))
        try:
            if tls is not None:
                self.port = self._server.add_secure_port(address, grpc.ssl_server_credentials([tls]))
            else:
                self.port = self._server.add_insecure_port(address)
        except RuntimeError as e:  # grpc raises when it cannot bind
            self.store.close()
            raise OSError(f"cannot listen on {address}: {e}") from None
        self.address = f"{address.rpartition(':')[0]}:{self.port}"

    def start(self) -> LearnerServer:
        self._server.start()
        self.log(f"learner: listening on {self.address} ({len(self._committed)} uploaded episodes held)")
        return self

    def stop(self, grace: float = 1.0) -> None:
        self._stop.set()
        self._server.stop(grace).wait()
        self._pool.shutdown(wait=False, cancel_futures=True)
        with self._lock:
            self.store.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -- handlers ------------------------------------------------------------------------------
    def _check(self, context, *, same_run: bool = True) -> None:
        meta = dict(context.invocation_metadata())
        if not hmac.compare_digest(meta.get("authorization", "").encode(), self._auth):
            self.refused += 1
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "bad or missing token (the learner's VLA_STREAM_TOKEN)")
        theirs = meta.get(RUN_ID_KEY)
        if same_run and theirs and self.run_id and theirs != self.run_id:
            self.refused += 1
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"the actor's run directory is a copy of another run ({theirs}, this learner's is {self.run_id}): "
                f"give the actor a new --run_dir",
            )

    def _upload(self, request_iterator, context):
        self._check(context)
        left = context.time_remaining()
        # Any finite deadline a client of another configuration may set, but not an endless one.
        if left is None or left > 4 * self.cfg.upload_deadline(self.cfg.max_upload_bytes):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "an upload needs a deadline (its size at the link's rate)")
        if not self._slots.acquire(timeout=0.5):
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, f"learner busy ({self.cfg.max_inflight} uploads)")
        try:
            try:
                data = join_chunks(request_iterator, self.cfg.max_upload_bytes, "upload")
                return ack_message(*self._commit(data))
            except (BadMessage, ValueError) as e:
                self.refused += 1
                self.log(f"learner: refused an upload: {e}")
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"upload refused: {e}")
            except (grpc.RpcError, OSError, RuntimeError) as e:  # the store refused or the disk failed
                self.log(f"learner: could not commit an upload: {type(e).__name__}: {e}")
                context.abort(grpc.StatusCode.FAILED_PRECONDITION, f"the learner could not commit it: {e}")
        finally:
            self._slots.release()

    def _commit(self, data: bytes) -> tuple[int, bool]:
        """Validates (against the template of this moment) and commits one upload, under the lock."""
        with self._lock:
            up = read_upload(
                data,
                record_shape=self.store.record_shape,
                record_dtype=self.store.dtype,
                template=self._template,
                actions=self._actions,
            )
            key = (up.actor, up.index)
            if key in self._committed:
                self.duplicates += 1
                return self._committed[key], True
            if self._before is not None:
                self._before(*key)
            ids = self.store.put(up.records)  # durable before the episode that refers to it
            cols = dict(up.columns)
            t = len(cols["ctx_id"])
            cols["ctx_id"], cols["next_ctx_id"] = ids[cols["ctx_id"]], ids[cols["next_ctx_id"]]
            cols["source_actor"] = np.full((t,), up.actor, np.int64)
            cols["source_episode"] = np.full((t,), up.index, np.int64)
            index = self.episodes.write(cols)
            self._committed[key] = index
            self._template = self._template or cols
            self.uploads += 1
        if self._after is not None:
            try:
                self._after(key[0], key[1], index, cols)
            except Exception as e:  # committed and acknowledged regardless: the hook is the caller's
                self.log(f"learner: on_commit failed for upload {key}: {type(e).__name__}: {e}")
        return index, False

    def _subscribe(self, request, context):
        self._check(context)
        policies = FileTransport(RunLayout(self.run_dir).policy)
        ready_path = RunLayout(self.run_dir).learner_ready
        try:
            yield from self._stream(context, policies, ready_path)
        finally:  # the actor went away, its link died (keepalive) or the server stops
            self.log(f"learner: policy stream to {context.peer()} ended")

    def _stream(self, context, policies, ready_path):
        sent, said_ready, last = None, None, 0.0
        while context.is_active() and not self._stop.is_set():
            version, ready = policies.latest_version(), os.path.exists(ready_path)
            if version is not None and (sent is None or version > sent):
                try:
                    flat = policies.fetch(version)
                except (FileNotFoundError, CorruptPolicy):  # superseded or torn: the next look finds a good one
                    flat = None
                if flat is not None:
                    yield policy_message(tuple(version), flat, ready)
                    sent, said_ready, last = version, ready, time.monotonic()
                    continue
            if ready != said_ready or time.monotonic() - last >= self.cfg.heartbeat_s:
                yield policy_message(HEARTBEAT, {}, ready)
                said_ready, last = ready, time.monotonic()
            self._stop.wait(0.02)

    def _run_files(self, request, context):
        """Each file in chunks read from disk as they are sent (a checkpoint of any size, in
        bounded memory), at most ``max_inflight`` copies at once."""
        self._check(context, same_run=False)
        if not self._clones.acquire(timeout=0.5):
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, "learner busy (copies of the run in progress)")
        try:
            for name, path in run_files(self.run_dir).items():
                size = os.path.getsize(path)
                with open(path, "rb") as f:
                    for offset in range(0, max(size, 1), self.cfg.chunk_bytes):
                        data = np.frombuffer(f.read(self.cfg.chunk_bytes), np.uint8)
                        yield file_chunk_message(name, offset, size, data)
        finally:
            self._clones.release()
