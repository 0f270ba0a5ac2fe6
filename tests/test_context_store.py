"""ContextStore: round trips, dedup, ordering, errors, and durability under kill -9."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import ml_dtypes
import numpy as np
import pytest

from stream.context_store import ContextStore, UnknownIdError


def test_put_get_round_trip_with_dedup_and_order(tmp_path):
    store = ContextStore.create(str(tmp_path / "k"), (2, 3, 4), "bfloat16", capacity=64)
    rng = np.random.default_rng(0)
    recs = rng.normal(size=(5, 2, 3, 4)).astype(ml_dtypes.bfloat16)
    ids = store.put(recs)
    assert ids.tolist() == [0, 1, 2, 3, 4]
    # Identical content returns the existing id, also inside one batch.
    again = store.put(np.stack([recs[3], recs[1], recs[1]]))
    assert again.tolist() == [3, 1, 1] and len(store) == 5
    got = store.get([4, 0, 4, 2])
    np.testing.assert_array_equal(got.astype(np.float32), recs[[4, 0, 4, 2]].astype(np.float32))
    assert store.bytes_read == 3 * store.record_nbytes  # one read of the unique ids
    store.close()
    reopened = ContextStore.open(str(tmp_path / "k"))
    np.testing.assert_array_equal(reopened.get(ids).astype(np.float32), recs.astype(np.float32))
    assert reopened.put(recs[:1]).tolist() == [0]  # the dedup index survives a reopen
    assert reopened.put(recs[:1] + 1).tolist() == [5]


def test_errors_name_the_problem(tmp_path):
    store = ContextStore.create(str(tmp_path / "k"), (4,), np.float32, capacity=3)
    store.put(np.zeros((1, 4), np.float32))
    with pytest.raises(UnknownIdError, match="never written"):
        store.get([0, 2])
    with pytest.raises(UnknownIdError):
        store.get([-1])
    with pytest.raises(ValueError, match="must be"):
        store.put(np.zeros((1, 5), np.float32))
    with pytest.raises(ValueError, match="dtype"):
        store.put(np.zeros((1, 4), np.float64))
    with pytest.raises(ValueError, match="NaN"):
        store.put(np.full((1, 4), np.nan, np.float32))
    store.put(np.arange(8, dtype=np.float32).reshape(2, 4) + 1)
    with pytest.raises(Exception, match="full"):
        store.put(np.full((1, 4), 2.0, np.float32))
    with pytest.raises(FileExistsError):
        ContextStore.create(str(tmp_path / "k"), (4,), np.float32)
    with pytest.raises(FileNotFoundError):
        ContextStore.open(str(tmp_path / "nothing"))


def test_reader_process_sees_new_ids_after_refresh(tmp_path):
    w = ContextStore.create(str(tmp_path / "k"), (8,), np.float32, capacity=16)
    r = ContextStore.open(str(tmp_path / "k"), writable=False)
    ids = w.put(np.arange(16, dtype=np.float32).reshape(2, 8))
    np.testing.assert_array_equal(r.get(ids), np.arange(16, dtype=np.float32).reshape(2, 8))  # refresh on miss


_WRITER = textwrap.dedent("""
    import sys, numpy as np
    from stream.context_store import ContextStore
    store = ContextStore.open(sys.argv[1])
    rng = np.random.default_rng(int(sys.argv[2]))
    i = 0
    while True:
        n = int(rng.integers(1, 4))
        recs = rng.normal(size=(n, 64, 32)).astype(np.float32)
        recs[:, 0, 0] = i + np.arange(n)  # unique content, recoverable from the record itself
        ids = store.put(recs)
        print(" ".join(f"{a}:{int(b)}" for a, b in zip(ids, recs[:, 0, 0])), flush=True)
        i += n
""")


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_put_survives_kill_9(tmp_path, seed):
    path = str(tmp_path / "k")
    ContextStore.create(path, (64, 32), np.float32, capacity=4096).close()
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, path, str(seed)], stdout=subprocess.PIPE, env=env, text=True
    )
    deadline = time.time() + 60
    lines = []
    rng = np.random.default_rng(seed)
    want = int(rng.integers(5, 40))
    while len(lines) < want and time.time() < deadline:
        lines.append(proc.stdout.readline())
    proc.send_signal(signal.SIGKILL)  # mid-put, most likely
    proc.wait()
    lines += proc.stdout.read().splitlines()  # whatever else it reported before dying
    confirmed = {int(a): int(b) for ln in lines if ln.strip() for a, b in (p.split(":") for p in ln.split())}
    assert len(confirmed) >= want
    store = ContextStore.open(path)
    got = store.get(sorted(confirmed))
    np.testing.assert_array_equal(got[:, 0, 0], [confirmed[k] for k in sorted(confirmed)])
    # The store keeps working after the crash: the next id follows the valid ones.
    nxt = store.put(np.full((1, 64, 32), -5.0, np.float32))
    assert int(nxt[0]) == len(store) - 1 >= max(confirmed) + 1


def _filled(tmp_path, n=5, name="k"):
    store = ContextStore.create(str(tmp_path / name), (8,), np.float32, capacity=32)
    recs = np.arange(n * 8, dtype=np.float32).reshape(n, 8)
    return store, recs, store.put(recs)


def test_a_copied_or_moved_store_uses_its_own_records(tmp_path):
    import json
    import shutil

    store, recs, ids = _filled(tmp_path)
    store.close()
    assert "records" in json.load(open(tmp_path / "k" / "store.json"))  # relative, not an absolute path
    shutil.copytree(tmp_path / "k", tmp_path / "copy")
    copy = ContextStore.open(str(tmp_path / "copy"))
    assert copy.put(np.full((1, 8), -1.0, np.float32)).tolist() == [5]
    copy.close()
    original = ContextStore.open(str(tmp_path / "k"), writable=False)
    assert len(original) == 5  # the copy wrote into its own records
    np.testing.assert_array_equal(original.get(ids), recs)
    original.close()
    shutil.move(str(tmp_path / "k"), str(tmp_path / "moved"))
    moved = ContextStore.open(str(tmp_path / "moved"))
    np.testing.assert_array_equal(moved.get(ids), recs)


def test_one_writer_at_a_time(tmp_path):
    from stream.context_store import ContextStoreError

    store, recs, ids = _filled(tmp_path)
    with pytest.raises(ContextStoreError, match=f"already has a writer \\(pid {os.getpid()}\\)"):
        ContextStore.open(str(tmp_path / "k"))
    reader = ContextStore.open(str(tmp_path / "k"), writable=False)  # readers need no lock
    np.testing.assert_array_equal(reader.get(ids), recs)
    store.close()
    ContextStore.open(str(tmp_path / "k")).close()  # the lock goes with its writer


def test_a_corrupt_index_entry_is_an_error_not_a_truncation(tmp_path):
    from stream.context_store import ContextStoreError

    store, _, _ = _filled(tmp_path, n=10)
    store.close()
    log = tmp_path / "k" / "index.log"
    data = bytearray(log.read_bytes())
    data[5 * 28 + 3] ^= 0x40  # one flipped bit in entry 5
    log.write_bytes(bytes(data))
    for writable in (True, False):
        with pytest.raises(ContextStoreError, match="index entry 5 .* is corrupt"):
            ContextStore.open(str(tmp_path / "k"), writable=writable)
    assert log.stat().st_size == 10 * 28  # nothing was cut


def test_get_verifies_each_record_against_its_hash(tmp_path):
    import glob

    from stream.context_store import ContextStoreError

    store, recs, ids = _filled(tmp_path)
    chunks = sorted(glob.glob(str(tmp_path / "k" / "records" / "c" / "**" / "*"), recursive=True))
    chunk_of_3 = [c for c in chunks if os.path.isfile(c) and c.endswith(os.sep + "3" + os.sep + "0")]
    assert len(chunk_of_3) == 1, chunks
    os.remove(chunk_of_3[0])  # a deleted record chunk
    with pytest.raises(ContextStoreError, match="context id 3 .* is corrupt"):
        store.get([1, 3])
    np.testing.assert_array_equal(store.get([0, 1, 4]), recs[[0, 1, 4]])  # the others still read


def test_reclaim_drops_unreferenced_tail_ids_and_readers_follow(tmp_path):
    store, recs, ids = _filled(tmp_path)
    reader = ContextStore.open(str(tmp_path / "k"), writable=False)
    np.testing.assert_array_equal(reader.get([4]), recs[[4]])
    assert store.reclaim(3) == 2 and len(store) == 3
    new = np.full((2, 8), 7.0, np.float32) + np.arange(2, dtype=np.float32)[:, None]
    assert store.put(new).tolist() == [3, 4]  # the reclaimed capacity is used again
    assert store.put(recs[4:5]).tolist() == [5]  # forgotten content is new content
    # The reader still holds the old entries of ids 3 and 4: the hash mismatch makes it reread the
    # (replaced) log, and it returns the new records rather than calling them corrupt.
    np.testing.assert_array_equal(reader.get([3, 4, 0]), np.concatenate([new, recs[:1]]))
    assert store.reclaim(10) == 0
    with pytest.raises(Exception, match="writer"):
        reader.reclaim(0)


def test_concurrent_readers_of_one_store_object_agree(tmp_path):
    """Prefetch threads share one reader: refreshes must not interleave (each entry read once)."""
    import threading

    w = ContextStore.create(str(tmp_path / "k"), (8,), np.float32, capacity=4096)
    r = ContextStore.open(str(tmp_path / "k"), writable=False)
    errors, stop = [], threading.Event()

    def read():
        while not stop.is_set():
            try:
                n = len(r)
                if n:
                    got = r.get(np.arange(n))
                    assert np.array_equal(got[:, 0], np.arange(n, dtype=np.float32))
                r.refresh()
            except Exception as e:  # noqa: BLE001 - collected and reported below
                errors.append(e)
                return

    threads = [threading.Thread(target=read) for _ in range(4)]
    for th in threads:
        th.start()
    for i in range(0, 600, 3):
        w.put(np.arange(i, i + 3, dtype=np.float32)[:, None] * np.ones((1, 8), np.float32))
    stop.set()
    for th in threads:
        th.join()
    assert not errors, errors[0]
    r.refresh()
    assert len(r) == 600


def test_each_id_is_hashed_on_its_first_read_only(tmp_path, monkeypatch):
    store, recs, ids = _filled(tmp_path)
    calls = []
    real = ContextStore._matches
    monkeypatch.setattr(ContextStore, "_matches", lambda self, rid, rec: calls.append(rid) or real(self, rid, rec))
    store.get([1, 3, 1])
    store.get([3, 4])
    assert sorted(calls) == [1, 3, 4]
