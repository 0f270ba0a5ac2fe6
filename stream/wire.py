"""Messages between actor and learner hosts: arrays in a fixed schema, never pickle.

Every payload is an ``.npz`` (numpy's zip of ``.npy`` arrays) written and read with
``allow_pickle=False``: only bool, integer and float arrays cross the wire, and a receiver
checks each message against the schema of its kind before it touches anything:

- **episode upload** (actor -> learner): one committed episode's columns (``stream.buffers``
  ``EPISODE_COLUMNS``), its contexts as raw record bytes (``__records__``, uint8, U records of
  the learner store's record size), ``ctx_id``/``next_ctx_id`` indexing those U records, and
  ``__upload__`` = (actor id, the actor's episode index): the key that makes a retried upload
  commit once.
- **policy** (learner -> actor): ``__version__`` = (epoch, step), ``__ready__`` (the learner
  finished its warm-up) and the published LoRA arrays (``stream.policy.flatten``'s names); a
  version of (-1, -1) carries no arrays and is a heartbeat.
- **ack** (learner -> actor): ``episode`` (the learner's index of the committed episode) and
  ``duplicate`` (it had been committed before).

A message that breaks its schema raises ``BadMessage`` naming what is wrong.
"""

from __future__ import annotations

import dataclasses
import io
import zipfile

import numpy as np

from stream.buffers import EPISODE_COLUMNS, PROVENANCE_KEYS

__all__ = [
    "BadMessage",
    "pack",
    "unpack",
    "HEARTBEAT",
    "Upload",
    "episode_message",
    "read_upload",
    "ack_message",
    "read_ack",
    "policy_message",
    "read_policy",
    "file_chunk_message",
    "read_file_chunk",
]

_KINDS = "biuf"  # bool, signed, unsigned, float: no objects, strings, void or complex
HEARTBEAT = (-1, -1)


class BadMessage(ValueError):
    """A received message that is not what its schema says (the sender's bug or a foreign peer)."""


def pack(arrays: dict[str, np.ndarray]) -> bytes:
    """``{name: array}`` -> npz bytes; refuses any array a receiver would refuse."""
    for name, a in arrays.items():
        a = np.asarray(a)
        if a.dtype.kind not in _KINDS:
            raise TypeError(f"{name}: dtype {a.dtype} cannot be sent (bool, integer or float only)")
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def unpack(data: bytes, *, max_arrays: int = 4096) -> dict[str, np.ndarray]:
    """npz bytes -> ``{name: array}``: no pickle, numeric dtypes only, at most ``max_arrays``.

    Only stored (uncompressed) ``.npy`` members are read, so a message never expands in memory
    beyond its own size (``pack`` writes them so)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise BadMessage(f"payload must be bytes, got {type(data).__name__}")
    data = bytes(data)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
            if len(infos) > max_arrays:
                raise BadMessage(f"{len(infos)} arrays in one message (at most {max_arrays})")
            for info in infos:
                if not info.filename.endswith(".npy") or info.compress_type != zipfile.ZIP_STORED:
                    raise BadMessage(f"member {info.filename!r} is not a stored .npy array")
                if info.flag_bits & 0x1 or info.file_size > len(data):
                    raise BadMessage(f"member {info.filename!r} is encrypted or larger than the message")
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except BadMessage:
        raise
    except Exception as e:  # whatever a foreign or broken message makes numpy or zipfile raise
        raise BadMessage(f"not an npz of plain arrays ({type(e).__name__}: {e})") from None
    for name, a in out.items():
        if not isinstance(a, np.ndarray) or a.dtype.kind not in _KINDS:
            raise BadMessage(f"{name}: not a bool, integer or float array")
    return out


# -- episode uploads --------------------------------------------------------------------------
UPLOAD_KEY, RECORDS_KEY = "__upload__", "__records__"
# Columns without which the learner's buffers cannot take an episode.
REQUIRED_COLUMNS = (
    "ctx_id", "next_ctx_id", "ctx_mask", "next_ctx_mask", "a_exec", "a_prop", "intervened", "rewards", "done", "c",
    "success", "feat", "feat_next", "state", "state_next",
)  # fmt: skip
SOURCE_COLUMNS = ("source_actor", "source_episode")  # set by the learner on commit, never sent
# Columns the replay buffer fills in or drops when an episode lacks them (stream.buffers.ReplayBuffer).
_OPTIONAL = {"a_bc", "truncated", "takeover"} | set(PROVENANCE_KEYS)
# Dims of the columns whose layout the buffers and losses assume (per-step scalars, chunks).
_NDIM = {
    **dict.fromkeys(("ctx_id", "next_ctx_id", "intervened", "done", "c", "success", "truncated", "takeover"), 1),
    **dict.fromkeys(("n_exec", "robot", "policy_epoch", "policy_step"), 1),
    **dict.fromkeys(("ctx_mask", "next_ctx_mask", "rewards", "feat", "feat_next", "state", "state_next"), 2),
    **dict.fromkeys(("a_exec", "a_prop", "a_bc"), 3),
}
# Columns that must have the shape of another (a step's successor, the chunk it was proposed as).
_SAME_SHAPE = {"a_prop": "a_exec", "a_bc": "a_exec", "feat_next": "feat", "state_next": "state"}
_SAME_SHAPE.update({k: "obs_" + k[len("obs_next_") :] for k in EPISODE_COLUMNS if k.startswith("obs_next_")})


def episode_message(episode: dict[str, np.ndarray], store, *, actor: int, index: int) -> bytes:
    """One committed episode (``ExperienceLog.read``) with the records of every context it refers
    to from ``store``: ctx ids become indices into those records, so the learner's store assigns
    its own ids. ``(actor, index)`` identifies the upload."""
    cols = {k: np.asarray(v) for k, v in episode.items() if k not in SOURCE_COLUMNS}
    t = len(cols["ctx_id"])
    uniq, inverse = np.unique(np.concatenate([cols["ctx_id"], cols["next_ctx_id"]]), return_inverse=True)
    records = np.ascontiguousarray(store.get(uniq))
    cols["ctx_id"], cols["next_ctx_id"] = inverse[:t].astype(np.int64), inverse[t:].astype(np.int64)
    raw = records.reshape(len(uniq), -1).view(np.uint8).reshape(-1)
    return pack({**cols, UPLOAD_KEY: np.array([actor, index], np.int64), RECORDS_KEY: raw})


@dataclasses.dataclass(frozen=True)
class Upload:
    """A validated episode upload: its key, its columns (ctx ids index ``records``) and records."""

    actor: int
    index: int
    columns: dict
    records: np.ndarray


def read_upload(
    data: bytes,
    *,
    record_shape: tuple,
    record_dtype,
    template: dict | None = None,
    actions: tuple | None = None,
    max_steps: int = 1 << 20,
) -> Upload:
    """Checks an upload against the schema and the learner store's records; ``template``: an
    episode the learner already holds, whose columns' dtype kinds and trailing shapes (and key
    set, up to the columns the buffers fill in) this one must match (its columns are cast to the
    template's dtypes); ``actions``: the run's chunk shape (H, D). Raises BadMessage naming the
    fault."""
    m = unpack(data)
    key, raw = m.pop(UPLOAD_KEY, None), m.pop(RECORDS_KEY, None)
    if key is None or key.shape != (2,) or key.dtype.kind not in "iu":
        raise BadMessage(f"{UPLOAD_KEY} must be int64[2] (actor id, episode index)")
    if raw is None or raw.dtype != np.uint8 or raw.ndim != 1:
        raise BadMessage(f"{RECORDS_KEY} must be uint8[U * record bytes]")
    unknown = sorted(set(m) - EPISODE_COLUMNS) + [k for k in SOURCE_COLUMNS if k in m]
    if unknown:
        raise BadMessage(f"columns not in the episode schema: {unknown[:8]}")
    missing = [k for k in REQUIRED_COLUMNS if k not in m]
    if missing:
        raise BadMessage(f"missing episode columns {missing}")
    t = len(m["ctx_id"]) if m["ctx_id"].ndim else 0
    if not 1 <= t <= max_steps:
        raise BadMessage(f"an episode must have 1 to {max_steps} steps, got {t}")
    for k, a in m.items():
        if a.ndim == 0 or a.shape[0] != t:
            raise BadMessage(f"column {k} must have leading dim {t} (the episode's steps), got shape {a.shape}")
        if k in _NDIM and a.ndim != _NDIM[k]:
            raise BadMessage(f"column {k} must have {_NDIM[k]} dims, got shape {a.shape}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise BadMessage(f"column {k} contains NaN or inf")
    for k, ref in _SAME_SHAPE.items():
        if k in m and ref in m and m[k].shape != m[ref].shape:
            raise BadMessage(f"column {k} must have the shape of {ref} {m[ref].shape}, got {m[k].shape}")
    if actions is not None and m["a_exec"].shape[1:] != tuple(actions):
        want = ", ".join(map(str, actions))
        raise BadMessage(f"a_exec must be [T, {want}] (the run's chunk), got {m['a_exec'].shape}")
    dtype = np.dtype(record_dtype)
    nbytes = int(np.prod(record_shape)) * dtype.itemsize
    if raw.size == 0 or raw.size % nbytes:
        raise BadMessage(f"{RECORDS_KEY} holds {raw.size} bytes, not a whole number of {nbytes}-byte records")
    u = raw.size // nbytes
    for k in ("ctx_id", "next_ctx_id"):
        a = m[k]
        if a.dtype.kind not in "iu" or a.ndim != 1 or a.min() < 0 or a.max() >= u:
            raise BadMessage(f"{k} must be integer indices into the {u} records sent")
    for k in ("ctx_mask", "next_ctx_mask"):
        if m[k].shape != (t, record_shape[2]):
            raise BadMessage(f"{k} must be [{t}, {record_shape[2]}] (the store's kept positions), got {m[k].shape}")
    if template is not None:
        differ = sorted((set(m) ^ set(template)) - _OPTIONAL)
        if differ:
            raise BadMessage(f"columns {differ[:8]} differ from the episodes the learner holds")
        for k in set(m) & set(template):
            ref = np.asarray(template[k])
            if m[k].dtype.kind != ref.dtype.kind or m[k].shape[1:] != ref.shape[1:]:
                raise BadMessage(
                    f"column {k} is {m[k].dtype}{list(m[k].shape[1:])} per step; the learner's episodes "
                    f"hold {ref.dtype}{list(ref.shape[1:])}"
                )
            m[k] = m[k].astype(ref.dtype, copy=False)  # float64 from one writer, float32 from another
    records = raw.view(dtype).reshape(u, *record_shape)
    return Upload(actor=int(key[0]), index=int(key[1]), columns=m, records=records)


def ack_message(episode: int, duplicate: bool) -> bytes:
    return pack({"episode": np.array([episode], np.int64), "duplicate": np.array([duplicate])})


def read_ack(data: bytes) -> tuple[int, bool]:
    m = unpack(data)
    try:
        return int(m["episode"][0]), bool(m["duplicate"][0])
    except (KeyError, IndexError) as e:
        raise BadMessage(f"not an upload acknowledgement ({e})") from None


# -- policy publications ----------------------------------------------------------------------
_VERSION, _READY = "__version__", "__ready__"


def policy_message(version: tuple[int, int], flat: dict[str, np.ndarray], ready: bool) -> bytes:
    """A publication (or, with ``HEARTBEAT`` and no arrays, a heartbeat) and the learner's readiness."""
    if any(k.startswith("__") for k in flat):
        raise ValueError("policy array names may not start with '__'")
    return pack({**flat, _VERSION: np.array(version, np.int64), _READY: np.array([bool(ready)])})


def read_policy(data: bytes) -> tuple[tuple[int, int] | None, dict[str, np.ndarray], bool]:
    """-> (version, or None for a heartbeat; the arrays; the learner's readiness)."""
    m = unpack(data)
    v, r = m.pop(_VERSION, None), m.pop(_READY, None)
    if v is None or v.shape != (2,) or v.dtype.kind not in "iu" or r is None or r.shape != (1,):
        raise BadMessage(f"a policy message needs {_VERSION} int64[2] and {_READY} bool[1]")
    if any(k.startswith("__") for k in m):
        raise BadMessage("policy array names may not start with '__'")
    version = (int(v[0]), int(v[1]))
    if version == HEARTBEAT:
        if m:
            raise BadMessage("a heartbeat carries no arrays")
        return None, {}, bool(r[0])
    if min(version) < 0:
        raise BadMessage(f"policy version {version} is negative")
    return version, m, bool(r[0])


# -- the run's files (learner -> a new actor host) ----------------------------------------------
def file_chunk_message(name: str, offset: int, size: int, data: np.ndarray) -> bytes:
    """Bytes ``offset``.. of file ``name`` (``size`` bytes in all)."""
    return pack(
        {
            "name": np.frombuffer(name.encode(), np.uint8),
            "at": np.array([offset, size], np.int64),
            "data": np.asarray(data, np.uint8),
        }
    )


def read_file_chunk(data: bytes) -> tuple[str, int, int, bytes]:
    """-> (name, offset, size, bytes); BadMessage unless the chunk lies inside its file."""
    m = unpack(data)
    try:
        name, (offset, size), body = m["name"].tobytes().decode(), m["at"].tolist(), m["data"]
    except (KeyError, ValueError, UnicodeDecodeError) as e:
        raise BadMessage(f"not a file chunk ({e})") from None
    if body.dtype != np.uint8 or body.ndim != 1 or not 0 <= offset <= size or offset + body.size > size:
        raise BadMessage(f"a chunk of {name!r} outside its {size} bytes")
    return name, int(offset), int(size), body.tobytes()
