"""The actor host's network end: episodes up to the learner host, policies down from it.

The actor keeps committing to its own run directory (``stream.buffers``: durable, deduplicated),
so a lost link or a dead learner never stops it, and nothing it committed is lost:
``EpisodeUploader`` sends the committed episodes in order, one at a time, from disk, and marks
each done (durably, in ``uploads.json``) only after the learner acknowledged its commit. A
restarted actor resumes at the first unacknowledged episode; a retried upload is committed once
(the learner keys it by actor id and episode index). The backlog of a slow or absent learner
waits on disk, never in memory.

``RemotePolicyTransport`` is the ``stream.policy.PolicyTransport`` of a subscribed actor: a
thread holds the learner's policy stream, keeps the newest publication and the learner's
readiness, and reconnects with backoff when the stream breaks or stays silent longer than
``NetConfig.dead_after_s`` (heartbeats keep a live one talking). The actor acts on the last
policy it has throughout.

``clone_run`` makes an actor host's run directory from the learner's (run.json, Stage I, norm
stats, an empty context store of the same layout).
"""

from __future__ import annotations

import json
import os
import random
import shutil
import threading
import time
from collections.abc import Callable

import grpc
import numpy as np

from acob.atomic import atomic_write
from stream.buffers import ExperienceLog
from stream.context_store import ContextStore
from stream.layout import RunLayout
from stream.net import RUN_ID_KEY, SERVICE, NetConfig, chunks, run_id_of
from stream.policy import PolicyVersion
from stream.wire import BadMessage, episode_message, read_ack, read_file_chunk, read_policy

__all__ = ["LearnerClient", "LinkError", "RemotePolicyTransport", "EpisodeUploader", "clone_run", "actor_id"]

RUN_ID_FILE = "learner_run_id"  # in an actor's run directory: the run it was cloned from

# Failures a retry can cure: the learner is down, restarting, busy or slow.
_TRANSIENT = {
    grpc.StatusCode.UNAVAILABLE,
    grpc.StatusCode.DEADLINE_EXCEEDED,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
    grpc.StatusCode.CANCELLED,
    grpc.StatusCode.UNKNOWN,
    grpc.StatusCode.ABORTED,
    grpc.StatusCode.INTERNAL,
}


class LinkError(ConnectionError):
    """A refusal no retry cures: a bad token, or a message the learner will not take."""


class LearnerClient:
    """One channel to the learner's ``vla_precision.Stream``, carrying the token on every call."""

    def __init__(self, address: str, token: str, *, tls_ca: bytes | None = None, cfg: NetConfig | None = None):
        self.address, self.cfg = address, cfg or NetConfig()
        cfg = self.cfg
        self._meta = (("authorization", f"Bearer {token}"),)
        self._token = token
        opts = cfg.channel_options()
        if tls_ca is not None:
            self.channel = grpc.secure_channel(address, grpc.ssl_channel_credentials(root_certificates=tls_ca), opts)
        else:
            self.channel = grpc.insecure_channel(address, opts)
        self._upload = self.channel.stream_unary(f"/{SERVICE}/Upload")
        self._subscribe = self.channel.unary_stream(f"/{SERVICE}/Subscribe")
        self._files = self.channel.unary_stream(f"/{SERVICE}/RunFiles")

    def for_run(self, run_dir: str) -> None:
        """Every later call names the run ``run_dir`` was cloned from; the learner refuses the calls
        of a copy of another run."""
        try:
            with open(os.path.join(run_dir, RUN_ID_FILE)) as f:
                self._meta = (("authorization", f"Bearer {self._token}"), (RUN_ID_KEY, f.read().strip()))
        except FileNotFoundError:  # a directory made by hand: nothing to check against
            pass

    def upload(self, message: bytes) -> tuple[int, bool]:
        """Sends one episode message; -> (the learner's episode index, whether it was a retry).
        Its deadline grows with its size (``NetConfig.upload_deadline``)."""
        if len(message) > self.cfg.max_upload_bytes:
            raise LinkError(
                f"an episode of {len(message)} bytes exceeds NetConfig.max_upload_bytes = "
                f"{self.cfg.max_upload_bytes}; raise it on both hosts"
            )
        deadline = self.cfg.upload_deadline(len(message))
        call = self._upload(chunks(message, self.cfg.chunk_bytes), timeout=deadline, metadata=self._meta)
        return read_ack(call)

    def subscribe(self):
        """The policy stream (an iterator of messages; ``cancel()`` ends it)."""
        return self._subscribe(b"", metadata=self._meta)

    def run_files(self, dest: str) -> dict[str, bytes]:
        """Copies the learner's run files: the Stage-I checkpoint into ``dest/stage1`` as it
        arrives (any size, bounded memory), the small files returned. The call has no total
        deadline (a checkpoint may take long on a slow link); it is cancelled once no chunk has
        arrived for ``dead_after_s``."""
        call = self._files(b"", metadata=self._meta)
        heard = [time.monotonic()]
        done = threading.Event()

        def watchdog():
            while not done.wait(0.2):
                if time.monotonic() - heard[0] > self.cfg.dead_after_s:
                    call.cancel()
                    return

        threading.Thread(target=watchdog, daemon=True).start()
        small: dict[str, list[bytes]] = {}
        handles: dict[str, object] = {}
        sizes: dict[str, list[int]] = {}  # name -> [bytes announced, bytes received]
        try:
            for msg in call:
                heard[0] = time.monotonic()
                name, offset, size, body = read_file_chunk(msg)
                _check_name(name)
                got = sizes.setdefault(name, [size, 0])
                if offset != got[1] or size != got[0]:
                    raise BadMessage(f"{name}: chunk at {offset} of {size} bytes, expected {got[1]} of {got[0]}")
                got[1] += len(body)
                if name.startswith("stage1/"):
                    path = os.path.join(dest, *name.split("/"))
                    if name not in handles:
                        os.makedirs(os.path.dirname(path), exist_ok=True)
                        handles[name] = open(path, "wb")
                    handles[name].write(body)
                elif size > self.cfg.max_message_bytes:
                    raise BadMessage(f"{name} is {size} bytes (at most {self.cfg.max_message_bytes})")
                else:
                    small.setdefault(name, []).append(body)
        finally:
            done.set()
            for f in handles.values():
                f.flush()
                os.fsync(f.fileno())
                f.close()
        short = [n for n, (size, have) in sizes.items() if have != size]
        if short:
            raise BadMessage(f"the learner's run files ended short: {short[:4]}")
        return {name: b"".join(parts) for name, parts in small.items()}

    def close(self) -> None:
        self.channel.close()


def _fatal(e: grpc.RpcError) -> LinkError | None:
    code = e.code() if hasattr(e, "code") else None
    if code in _TRANSIENT:
        return None
    return LinkError(f"the learner refused: {code.name if code else 'error'}: {e.details() if code else e}")


class _Backoff:
    def __init__(self, cfg: NetConfig):
        self.cfg, self.delay = cfg, cfg.backoff_s

    def next(self) -> float:
        d = self.delay * random.uniform(0.5, 1.0)
        self.delay = min(self.delay * 2, self.cfg.max_backoff_s)
        return d

    def reset(self) -> None:
        self.delay = self.cfg.backoff_s


class RemotePolicyTransport:
    """PolicyTransport over the learner's policy stream (stream.policy.PolicySubscriber polls it)."""

    def __init__(self, client: LearnerClient, *, log: Callable[[str], None] = print):
        self.client, self.log = client, log
        self._lock = threading.Lock()
        self._latest: tuple[PolicyVersion, dict] | None = None
        self._ready = False
        self._stop = threading.Event()
        self.error: LinkError | None = None
        self.reconnects = 0
        self._heard = time.monotonic()
        self._call = None
        self._thread = threading.Thread(target=self._loop, daemon=True, name="policy-stream")
        self._thread.start()
        self._watch = threading.Thread(target=self._watchdog, daemon=True, name="policy-stream-watchdog")
        self._watch.start()

    def latest_version(self) -> PolicyVersion | None:
        with self._lock:
            return None if self._latest is None else self._latest[0]

    def fetch(self, version: PolicyVersion) -> dict[str, np.ndarray]:
        with self._lock:
            if self._latest is None or self._latest[0] != tuple(version):
                raise FileNotFoundError(f"policy {version} superseded")  # PolicySubscriber polls again
            return dict(self._latest[1])

    def learner_ready(self) -> bool:
        """Whether the learner said it finished its warm-up (stream.learner_loop's ready marker)."""
        return self._ready

    def _loop(self) -> None:
        backoff = _Backoff(self.client.cfg)
        while not self._stop.is_set():
            try:
                self._call = call = self.client.subscribe()
                self._heard = time.monotonic()
                for msg in call:
                    self._heard = time.monotonic()
                    version, flat, ready = read_policy(msg)
                    self._ready = ready
                    if version is not None:
                        with self._lock:
                            self._latest = (PolicyVersion(*version), flat)
                    if backoff.delay != self.client.cfg.backoff_s:
                        self.log(f"actor: policy stream from {self.client.address} back")
                        backoff.reset()
                why = "the stream ended"
            except grpc.RpcError as e:
                if (err := _fatal(e)) is not None:
                    self.error = err
                    self.log(f"actor: {err}")
                    return
                why = f"{e.code().name}" if hasattr(e, "code") else str(e)
            except BadMessage as e:
                why = f"a bad policy message ({e})"
            if self._stop.is_set():
                return
            self.reconnects += 1
            wait = backoff.next()
            self.log(f"actor: lost the policy stream from {self.client.address} ({why}); reconnecting in {wait:.1f} s")
            self._stop.wait(wait)

    def _watchdog(self) -> None:
        """A stream that stays silent past dead_after_s is cancelled: the loop reconnects."""
        dead = self.client.cfg.dead_after_s
        while not self._stop.wait(min(dead / 4, 0.5)) and self._thread.is_alive():
            call = self._call
            if call is not None and time.monotonic() - self._heard > dead:
                self.log(f"actor: no word from the learner at {self.client.address} for {dead:g} s; reconnecting")
                self._heard = time.monotonic()
                call.cancel()

    def close(self) -> None:
        self._stop.set()
        if self._call is not None:
            self._call.cancel()
        self._thread.join(timeout=5)
        self._watch.join(timeout=5)


def actor_id(run_dir: str) -> int:
    """This actor's id (random, 62 bits, made once per actor run directory and kept there)."""
    path = os.path.join(run_dir, "actor_id")
    try:
        with open(path) as f:
            return int(f.read())
    except FileNotFoundError:
        atomic_write(path, str(random.SystemRandom().getrandbits(62)))
        with open(path) as f:
            return int(f.read())


class EpisodeUploader:
    """Uploads ``run_dir``'s committed episodes to the learner in order, each until acknowledged."""

    def __init__(self, run_dir: str, client: LearnerClient, *, log: Callable[[str], None] = print, poll_s=0.05):
        self.run_dir, self.client, self.log, self.poll_s = run_dir, client, log, poll_s
        self.actor = actor_id(run_dir)
        self._path = os.path.join(run_dir, "uploads.json")
        self._log = ExperienceLog(run_dir)
        try:
            with open(self._path) as f:
                self.next = int(json.load(f)["next"])
        except FileNotFoundError:
            self.next = 0
        self._store: ContextStore | None = None
        self._stop = threading.Event()
        self.error: Exception | None = None
        self.retries = self.duplicates = 0
        self.in_flight = 0  # episodes held in memory for sending: 0 or 1
        self._thread = threading.Thread(target=self._loop, daemon=True, name="episode-uploader")

    def start(self) -> EpisodeUploader:
        self._thread.start()
        return self

    def pending(self) -> int:
        """Committed episodes not yet acknowledged by the learner."""
        return max(self._log.next_index() - self.next, 0)

    def _message(self, index: int) -> bytes:
        if self._store is None:
            self._store = ContextStore.open(RunLayout(self.run_dir).contexts, writable=False)
        return episode_message(self._log.read(index), self._store, actor=self.actor, index=index)

    def _loop(self) -> None:
        backoff = _Backoff(self.client.cfg)
        try:
            while not self._stop.is_set():
                if self.next >= self._log.next_index():
                    self._stop.wait(self.poll_s)
                    continue
                self.in_flight = 1
                message = self._message(self.next)
                while not self._stop.is_set():
                    try:
                        learner_index, duplicate = self.client.upload(message)
                        break
                    except grpc.RpcError as e:
                        if (err := _fatal(e)) is not None:
                            raise err from None
                        self.retries += 1
                        wait = backoff.next()
                        why = e.code().name if hasattr(e, "code") else e
                        self.log(f"actor: upload of episode {self.next} failed ({why}); retry in {wait:.1f} s")
                        self._stop.wait(wait)
                else:
                    return
                self.in_flight = 0
                del message
                backoff.reset()
                self.duplicates += int(duplicate)
                self.next += 1
                atomic_write(self._path, json.dumps({"next": self.next, "learner": self.client.address}))
                self.log(f"actor: episode {self.next - 1} on the learner as {learner_index}{' (retry)' * duplicate}")
        except Exception as e:  # surfaced to whoever waits on the uploader
            self.error = e
            self.log(f"actor: uploads stopped: {e}")
        finally:
            if self._store is not None:
                self._store.close()

    def drain(self, timeout: float | None = None) -> bool:
        """Waits until every committed episode is acknowledged (True), or False once ``timeout``
        seconds pass without one being acknowledged."""
        t0, left = time.monotonic(), self.pending()
        while left and self.error is None:
            if self.pending() < left:
                t0, left = time.monotonic(), self.pending()
            if timeout is not None and time.monotonic() - t0 > timeout:
                return False
            time.sleep(0.05)
        if self.error is not None:
            raise self.error
        return True

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self.client.cfg.deadline_s + 5)


def _check_name(name: str) -> None:
    """A run file's name must stay inside the run directory."""
    parts = name.split("/")
    ok = name in ("run.json", "norm_stats.json", "contexts/store.json") or (
        parts[0] == "stage1" and len(parts) > 1 and all(p not in ("", ".", "..") for p in parts)
    )
    if not ok or os.path.isabs(name):
        raise BadMessage(f"the learner sent a file outside a run directory: {name!r}")


def clone_run(client: LearnerClient, run_dir: str, *, wait_s: float | None = None, log=print) -> None:
    """Makes ``run_dir`` an actor host's copy of the learner's run (nothing if it has a run.json);
    retries with backoff while the learner is unreachable, for at most ``wait_s`` (None: as long
    as it takes). A half-made copy (a clone killed before its run.json) is made again."""
    layout = RunLayout(run_dir)
    if os.path.exists(layout.run_json):
        return
    backoff, t0 = _Backoff(client.cfg), time.monotonic()
    for part in (layout.contexts, layout.stage1):  # what a clone killed before its run.json left
        if os.path.exists(part):
            shutil.rmtree(part)
    os.makedirs(run_dir, exist_ok=True)
    while True:
        try:
            files = client.run_files(run_dir)
            break
        except grpc.RpcError as e:
            if (err := _fatal(e)) is not None:
                raise err from None
            if wait_s is not None and time.monotonic() - t0 > wait_s:
                raise TimeoutError(f"actor: no answer from the learner at {client.address} in {wait_s:g} s") from None
            wait = backoff.next()
            log(f"actor: the learner at {client.address} is unreachable ({e.code().name}); retrying in {wait:.1f} s")
            time.sleep(wait)
    missing = [n for n in ("run.json", "contexts/store.json") if n not in files]
    if missing:
        raise BadMessage(f"the learner's run files lack {missing}")
    meta = json.loads(files["contexts/store.json"])
    ContextStore.create(
        layout.contexts, tuple(meta["record_shape"]), meta["dtype"], capacity=int(meta["capacity"])
    ).close()
    spec = json.loads(files["run.json"])
    # The learner's first episodes are its preloaded demonstrations; this copy's log holds only
    # this actor's, so its lockstep gate counts every one of them as robot time.
    spec["stream"]["unpaced_episodes"] = 0
    if "norm_stats.json" in files:
        atomic_write(os.path.join(run_dir, "norm_stats.json"), files["norm_stats.json"])
        spec["extra"]["norm_stats"] = os.path.join(os.path.abspath(run_dir), "norm_stats.json")
    atomic_write(os.path.join(run_dir, RUN_ID_FILE), run_id_of(files["run.json"]))
    atomic_write(layout.run_json, json.dumps(spec, indent=1))  # last: a run.json means a complete run directory
