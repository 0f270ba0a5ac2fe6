"""What both ends of the actor-learner network link share: settings, the token, gRPC options.

The link is gRPC (grpcio), not ZeroMQ, because gRPC has what this link must have built in and
tested by its maintainers: a deadline on every call, HTTP/2 keepalive pings that find a dead peer
on a connection that is silently gone, TLS, message-size limits enforced before a message is
read, and a bounded server. ZeroMQ would leave deadlines, dead-peer detection and TLS to us. The
service is defined without generated code: every method moves raw bytes (``stream.wire``'s npz
messages), so there is no protobuf schema to keep in step and no pickle anywhere.

Methods of ``vla_precision.Stream`` (``stream.receiver.LearnerServer`` serves them):
    Upload     client stream -> ack: one episode, in chunks (bounded in size)
    Subscribe  -> server stream: the newest policy at once, every later one as it is published,
               and a heartbeat at least every ``heartbeat_s``
    RunFiles   -> server stream: run.json, the Stage-I checkpoint and the norm stats, in chunks
"""

from __future__ import annotations

import dataclasses
import hashlib
import os

__all__ = [
    "NetConfig",
    "SERVICE",
    "TOKEN_ENV",
    "RUN_ID_KEY",
    "run_id_of",
    "read_token",
    "parse_address",
    "chunks",
    "join_chunks",
]

SERVICE = "vla_precision.Stream"
RUN_ID_KEY = "x-run-id"  # call metadata: which run an actor's directory was cloned from
TOKEN_ENV = "VLA_STREAM_TOKEN"  # the shared token; or --token_file: never a flag value, which ps shows


@dataclasses.dataclass(frozen=True)
class NetConfig:
    """deadline_s: every unary call and each upload. heartbeat_s: the learner's stream speaks at
    least this often. dead_after_s: an actor that hears nothing for this long drops the
    connection and reconnects (also what gRPC's keepalive allows a ping's answer). backoff_s,
    max_backoff_s: reconnect and retry delays, doubling up to the cap. max_upload_bytes: the
    largest episode the learner takes. max_message_bytes: any other message. chunk_bytes: upload
    and file chunk size. max_inflight: uploads the learner commits at once (more are refused
    with RESOURCE_EXHAUSTED and retried by the actor after a backoff). max_streams: policy
    subscriptions served at once. min_rate_bytes_s: an upload's deadline allows this slow a
    link (the learner refuses uploads without a deadline, or with a longer one than its largest
    upload needs, so that no client holds a commit slot without end)."""

    deadline_s: float = 60.0
    heartbeat_s: float = 1.0
    dead_after_s: float = 10.0
    backoff_s: float = 0.2
    max_backoff_s: float = 5.0
    max_upload_bytes: int = 1 << 30
    max_message_bytes: int = 256 << 20
    chunk_bytes: int = 1 << 20
    max_inflight: int = 2
    max_streams: int = 64
    min_rate_bytes_s: float = 1 << 20  # the slowest link an upload's deadline allows for

    def upload_deadline(self, nbytes: int) -> float:
        """An upload's deadline: ``deadline_s`` plus its size at ``min_rate_bytes_s``."""
        return self.deadline_s + nbytes / self.min_rate_bytes_s

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if not getattr(self, f.name) > 0:
                raise ValueError(f"NetConfig.{f.name} must be > 0, got {getattr(self, f.name)}")
        if self.dead_after_s <= self.heartbeat_s:
            raise ValueError(
                f"NetConfig.dead_after_s ({self.dead_after_s}) must exceed heartbeat_s ({self.heartbeat_s})"
            )

    def channel_options(self) -> list[tuple[str, int]]:
        ka = max(int(self.dead_after_s * 500), 100)  # ping after half the dead time of silence...
        return [
            ("grpc.max_receive_message_length", self.max_message_bytes),
            ("grpc.max_send_message_length", self.max_message_bytes),
            ("grpc.keepalive_time_ms", ka),
            ("grpc.keepalive_timeout_ms", ka),  # ...and give up on the link half of it later
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.max_pings_without_data", 0),
            ("grpc.initial_reconnect_backoff_ms", int(self.backoff_s * 1000)),
            ("grpc.max_reconnect_backoff_ms", int(self.max_backoff_s * 1000)),
        ]

    def server_options(self) -> list[tuple[str, int]]:
        ka = max(int(self.dead_after_s * 500), 100)
        return [
            ("grpc.max_receive_message_length", self.max_message_bytes),
            ("grpc.max_send_message_length", self.max_message_bytes),
            ("grpc.keepalive_time_ms", ka),
            ("grpc.keepalive_timeout_ms", ka),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_ping_interval_without_data_ms", min(ka, 1000)),
            ("grpc.http2.max_ping_strikes", 0),
            ("grpc.so_reuseport", 0),  # a second learner on the same port fails instead of sharing it
        ]


def run_id_of(run_json: bytes) -> str:
    """A run's identity: the digest of the learner's run.json (an actor's copy keeps it)."""
    return hashlib.blake2b(run_json, digest_size=12).hexdigest()


def read_token(token_file: str | None = None) -> str:
    """The shared token: from ``token_file`` (first line) if given, else ``$VLA_STREAM_TOKEN``."""
    if token_file:
        try:
            with open(token_file) as f:
                token = f.readline().strip()
        except OSError as e:
            raise FileNotFoundError(f"--token_file={token_file}: cannot read it ({e.strerror})") from None
        where = f"--token_file={token_file}"
    else:
        token, where = os.environ.get(TOKEN_ENV, "").strip(), f"${TOKEN_ENV}"
    if not token:
        raise ValueError(f"no token: set {TOKEN_ENV} or pass --token_file (both hosts need the same one)")
    if len(token) < 16:
        raise ValueError(f"{where}: the token must have at least 16 characters")
    return token


def parse_address(text: str, *, flag: str, listen: bool = False) -> str:
    """``HOST:PORT`` -> itself; for ``listen``, ``PORT`` or ``:PORT`` bind to loopback."""
    text = text.strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    if not port.isdigit() or not 0 <= int(port) < 65536 or (not listen and int(port) == 0):
        raise ValueError(f"--{flag}={text}: expected HOST:PORT")
    if not host:
        if not listen:
            raise ValueError(f"--{flag}={text}: expected HOST:PORT")
        host = "127.0.0.1"
    return f"{host}:{int(port)}"


def chunks(data: bytes, size: int):
    """``data`` in pieces of at most ``size`` bytes (one empty piece for empty data)."""
    view = memoryview(data)
    yield from (bytes(view[i : i + size]) for i in range(0, max(len(data), 1), size))


def join_chunks(pieces, limit: int, what: str) -> bytes:
    """The pieces joined; ValueError once more than ``limit`` bytes arrive (the rest is not read)."""
    out, n = [], 0
    for p in pieces:
        n += len(p)
        if n > limit:
            raise ValueError(f"{what} exceeds {limit} bytes")
        out.append(p)
    return b"".join(out)
