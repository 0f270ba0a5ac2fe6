"""K: the disk-backed, content-deduplicated context store (Section III-C, persistence).

Records (compacted prefix contexts, one per decision step) live in a
tensorstore zarr3 array, one record per chunk, raw ``bytes`` codec (KV bytes do
not compress), with the first dimension preallocated to ``capacity`` (resizing
while another process reads is unsafe). Any tensorstore kvstore spec may be
given, so object stores work; the default is the local file kvstore.

Durability: a record's chunk is written (and synced) *before* its id is
appended to an index log of fixed-size, checksummed entries, and ``put``
returns only after the log is flushed and fsynced. An id is valid iff it is in
the log, so after kill -9 a reopened store holds every id a ``put`` returned,
with exactly the bytes that were put, and a torn last entry is ignored. The
log also carries each record's content hash, which rebuilds the dedup index.

One writer (the actor) and any number of readers (the learner) may share a
store; readers see new ids after ``refresh()`` (``get`` refreshes on a miss).
The writer holds an exclusive lock (``writer.lock``, released by the kernel if
it dies), so a second writer gets a clear error instead of reusing ids.

The store checks itself: ``get`` verifies each record against the hash in the
log the first time a reader reads it (a deleted or altered chunk raises, naming
the id, rather than returning zeros; later reads of a verified id are not
hashed again, which at pi0.5's context size would cost a core-second a batch);
a complete index entry that fails its CRC, or names an id out of
sequence, is an error rather than a silent truncation (only a short torn tail,
what a killed append leaves, is cut). The default records location is stored
relative to the store directory, so a copied or moved run reads and writes its
own records. ``reclaim(keep_below)`` drops the tail ids no episode refers to
(the orphans a killed commit leaves), before the writer puts anything new.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import struct
import threading
import zlib

import numpy as np
import tensorstore as ts

from acob.atomic import atomic_write

__all__ = ["ContextStore", "ContextStoreError", "UnknownIdError"]

_ENTRY = struct.Struct("<Q16sI")  # id, blake2b-128 of the record bytes, crc32 of the two
_LOG = "index.log"
_META = "store.json"
_LOCK = "writer.lock"
_RECORDS = "records"  # the default records directory, relative to the store's


class ContextStoreError(RuntimeError):
    pass


class UnknownIdError(KeyError):
    pass


def _np_dtype(dtype) -> np.dtype:
    if isinstance(dtype, str) and dtype == "bfloat16":
        import ml_dtypes

        return np.dtype(ml_dtypes.bfloat16)
    return np.dtype(dtype)


class ContextStore:
    """Fixed-shape records ``[N, *record_shape]`` addressed by integer ids."""

    def __init__(self, path: str, meta: dict, array: ts.TensorStore, writable: bool, lock_fd: int | None = None):
        self.path = path
        self._lock_fd = lock_fd
        self.record_shape = tuple(meta["record_shape"])
        self.dtype = _np_dtype(meta["dtype"])
        self.capacity = int(meta["capacity"])
        self.record_nbytes = int(np.prod(self.record_shape)) * self.dtype.itemsize
        self._array = array
        self._writable = writable
        self._lock = threading.RLock()  # put, refresh and reclaim: prefetch threads share a reader
        self._hash_to_id: dict[bytes, int] = {}
        self._digest = np.zeros((self.capacity, 16), np.uint8)  # each valid id's blake2b-128
        self._valid = np.zeros((self.capacity,), bool)
        # Ids whose record this reader has checked against its hash. Each id is verified on its
        # first read only: a learner reads the same contexts many times, and hashing every read
        # would cost a core-second per batch at pi0.5's context size.
        self._verified = np.zeros((self.capacity,), bool)
        self._count = 0  # next id to allocate
        self._log_offset = 0
        self._log_file: tuple[int, int] | None = None  # (device, inode) of the log last read
        self.bytes_read = 0
        self._log_path = os.path.join(path, _LOG)
        self._log = open(self._log_path, "ab") if writable else None
        self.refresh()
        if writable:
            # A torn tail from a killed writer is cut, so new entries stay aligned.
            os.truncate(self._log_path, self._log_offset)

    # ---- lifecycle ------------------------------------------------------------
    @classmethod
    def create(
        cls,
        path: str,
        record_shape,
        dtype,
        *,
        capacity: int = 1 << 16,
        kvstore: dict | None = None,
        exist_ok: bool = False,
    ) -> ContextStore:
        """Creates an empty store at directory ``path`` (its index and metadata live there).

        ``kvstore`` (a tensorstore kvstore spec) places the records elsewhere, e.g. an object store;
        by default they live in ``path/records`` on the local file system.
        """
        record_shape = tuple(int(d) for d in record_shape)
        if not record_shape or any(d <= 0 for d in record_shape):
            raise ValueError(f"record_shape must be positive dims, got {record_shape}")
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        np_dtype = _np_dtype(dtype)
        dtype_name = "bfloat16" if np_dtype.name == "bfloat16" else np_dtype.name
        if os.path.exists(os.path.join(path, _META)):
            if exist_ok:
                return cls.open(path)
            raise FileExistsError(f"a context store already exists at {path}")
        os.makedirs(path, exist_ok=True)
        kv = kvstore or {"driver": "file", "path": os.path.join(os.path.abspath(path), _RECORDS)}
        spec = {
            "driver": "zarr3",
            "kvstore": kv,
            "metadata": {
                "shape": [capacity, *record_shape],
                "data_type": dtype_name,
                "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [1, *record_shape]}},
                "codecs": [{"name": "bytes", "configuration": {"endian": "little"}}],
            },
        }
        ts.open(spec, create=True, delete_existing=True).result()
        meta = {"record_shape": list(record_shape), "dtype": dtype_name, "capacity": capacity, "format": 1}
        if kvstore is None:
            meta["records"] = _RECORDS  # relative: the store directory may be copied or moved
        else:
            meta["kvstore"] = kv
        open(os.path.join(path, _LOG), "ab").close()
        atomic_write(os.path.join(path, _META), json.dumps(meta))  # last: marks the store complete
        return cls.open(path)

    @classmethod
    def open(cls, path: str, *, writable: bool = True) -> ContextStore:
        meta_path = os.path.join(path, _META)
        if not os.path.exists(meta_path):
            raise FileNotFoundError(f"no context store at {path} (missing {_META})")
        try:
            with open(meta_path) as f:
                meta = json.load(f)
            kv = (
                meta["kvstore"]
                if "records" not in meta
                else {"driver": "file", "path": os.path.join(os.path.abspath(path), meta["records"])}
            )
            for key in ("record_shape", "dtype", "capacity"):
                meta[key]
        except (ValueError, KeyError, TypeError) as e:
            raise ContextStoreError(f"{meta_path}: not a valid store description ({type(e).__name__}: {e})") from None
        lock_fd = cls._lock_writer(path) if writable else None
        try:
            array = ts.open({"driver": "zarr3", "kvstore": kv}, open=True).result()
            return cls(path, meta, array, writable, lock_fd)
        except BaseException:
            if lock_fd is not None:
                os.close(lock_fd)
            raise

    @staticmethod
    def _lock_writer(path: str) -> int:
        fd = os.open(os.path.join(path, _LOCK), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            if e.errno in (errno.EAGAIN, errno.EACCES):
                raise ContextStoreError(
                    f"context store at {path} already has a writer (pid {holder}); open it "
                    f"with writable=False to read, or stop the other writer"
                ) from None
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        return fd

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the writer lock
            self._lock_fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __len__(self) -> int:
        return self._count

    # ---- index ------------------------------------------------------------------
    def _reset_index(self) -> None:
        self._hash_to_id.clear()
        self._valid[:] = False
        self._verified[:] = False
        self._count = self._log_offset = 0

    def refresh(self) -> None:
        """Reads index entries appended since the last refresh (by this or another process).

        A short tail (a killed writer's torn append) is left for the writer to cut; a complete
        entry that fails its CRC, or names an id other than the next one, raises."""
        with self._lock:
            self._refresh()

    def _refresh(self) -> None:
        with open(self._log_path, "rb") as f:
            st = os.fstat(f.fileno())
            if (st.st_dev, st.st_ino) != self._log_file or st.st_size < self._log_offset:
                self._reset_index()  # a new log (the writer reclaimed orphans): read it from the start
                self._log_file = (st.st_dev, st.st_ino)
            f.seek(self._log_offset)
            data = f.read()
        n = len(data) // _ENTRY.size
        for i in range(n):
            rid, digest, crc = _ENTRY.unpack_from(data, i * _ENTRY.size)
            at = self._log_offset
            if zlib.crc32(data[i * _ENTRY.size : i * _ENTRY.size + 24]) != crc:
                raise ContextStoreError(
                    f"{self._log_path}: index entry {at // _ENTRY.size} (byte {at}) is corrupt "
                    f"(CRC mismatch); the store cannot be trusted past it"
                )
            if rid != self._count or rid >= self.capacity:
                raise ContextStoreError(
                    f"{self._log_path}: index entry {at // _ENTRY.size} names id {rid}, "
                    f"expected {self._count} (capacity {self.capacity})"
                )
            self._digest[rid] = np.frombuffer(digest, np.uint8)  # before valid: get() reads both unlocked
            self._valid[rid] = True
            self._hash_to_id.setdefault(digest, rid)
            self._count = rid + 1
            self._log_offset += _ENTRY.size

    def reclaim(self, keep_below: int) -> int:
        """Writer only, before any put: forgets ids >= ``keep_below`` (orphans of a killed commit:
        records no committed episode refers to), so their capacity is used again. Returns how many."""
        if not self._writable or self._log is None:
            raise ContextStoreError("reclaim needs the store's writer")
        keep_below = max(0, int(keep_below))
        with self._lock:
            dropped = self._count - keep_below
            if dropped <= 0:
                return 0
            self._log.close()
            with open(self._log_path, "rb") as f:
                kept = f.read(keep_below * _ENTRY.size)
            atomic_write(self._log_path, kept)
            self._log = open(self._log_path, "ab")
            self._reset_index()
            self.refresh()
            return dropped

    # ---- put / get --------------------------------------------------------------
    def put(self, records) -> np.ndarray:
        """Stores records ``[N, *record_shape]``; returns their ids (existing ids for known content)."""
        if not self._writable or self._log is None:
            raise ContextStoreError("store is closed or opened read-only")
        records = np.asarray(records)
        if records.shape[1:] != self.record_shape:
            raise ValueError(f"records must be [N, {', '.join(map(str, self.record_shape))}], got {records.shape}")
        if records.dtype != self.dtype:
            raise ValueError(f"records must have dtype {self.dtype}, got {records.dtype}")
        if records.dtype.kind == "f" or records.dtype.name == "bfloat16":
            if not np.all(np.isfinite(records.astype(np.float32))):
                raise ValueError("records contain NaN or inf; refusing to store them")
        records = np.ascontiguousarray(records)
        with self._lock:
            ids = np.empty((len(records),), np.int64)
            new_rows, new_ids, new_digests, batch_seen = [], [], [], {}
            for i, rec in enumerate(records):
                digest = hashlib.blake2b(rec.tobytes(), digest_size=16).digest()
                rid = self._hash_to_id.get(digest, batch_seen.get(digest))
                if rid is None:
                    rid = self._count + len(new_ids)
                    if rid >= self.capacity:
                        raise ContextStoreError(f"context store at {self.path} is full (capacity {self.capacity})")
                    batch_seen[digest] = rid
                    new_rows.append(i)
                    new_ids.append(rid)
                    new_digests.append(digest)
                ids[i] = rid
            if new_ids:
                # Data first, durably; only then the index entries that make the ids valid.
                self._array[new_ids].write(records[new_rows]).result()
                buf = b"".join(
                    _ENTRY.pack(r, d, zlib.crc32(struct.pack("<Q16s", r, d))) for r, d in zip(new_ids, new_digests)
                )
                self._log.write(buf)
                self._log.flush()
                os.fsync(self._log.fileno())
                self._log_offset += len(buf)
                for r, d in zip(new_ids, new_digests):
                    self._digest[r] = np.frombuffer(d, np.uint8)
                    self._valid[r] = True
                    self._hash_to_id[d] = r
                self._count += len(new_ids)
            return ids

    def get(self, ids) -> np.ndarray:
        """Records for ``ids`` in the order asked, via one batched read of the sorted unique ids."""
        ids = np.asarray(ids, np.int64).reshape(-1)
        if ids.size == 0:
            return np.zeros((0, *self.record_shape), self.dtype)
        bad = (ids < 0) | (ids >= self.capacity)
        if np.any(bad) or not np.all(self._valid[np.clip(ids, 0, self.capacity - 1)]):
            self.refresh()
            unknown = ids[bad | ~self._valid[np.clip(ids, 0, self.capacity - 1)]]
            if unknown.size:
                raise UnknownIdError(f"context ids never written to {self.path}: {unknown[:8].tolist()}")
        uniq, inverse = np.unique(ids, return_inverse=True)
        data = self._array[uniq.tolist()].read().result()
        self.bytes_read += int(data.nbytes)
        self._verify(uniq, data)
        return data[inverse]

    def _matches(self, rid: int, rec: np.ndarray) -> bool:
        digest = hashlib.blake2b(np.ascontiguousarray(rec).tobytes(), digest_size=16).digest()
        return digest == self._digest[rid].tobytes()

    def _verify(self, ids: np.ndarray, data: np.ndarray) -> None:
        """Each record read for the first time against the hash its index entry holds (``data``
        rows are replaced if reread). A mismatch first rereads the index (the writer may have
        reclaimed and reused an orphan id since this reader last looked); a record that still
        does not match is corrupt."""
        todo = np.flatnonzero(~self._verified[ids])
        if todo.size == 0:
            return
        bad = [i for i in todo.tolist() if not self._matches(int(ids[i]), data[i])]
        if bad:
            self.refresh()
            data[bad] = self._array[ids[bad].tolist()].read().result()
            still = [i for i in bad if not self._matches(int(ids[i]), data[i])]
            if still:
                raise ContextStoreError(
                    f"context id {int(ids[still[0]])} in {self.path} is corrupt: its record "
                    f"does not match the hash in {_LOG} (a deleted or altered chunk)"
                )
        self._verified[ids[todo]] = True
