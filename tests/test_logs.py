"""TensorBoard event files written by hand: framing, CRCs and values read back; CSV views."""

import csv
import os

import pytest

from experiments.logs import EventWriter, ScalarLog, crc32c, read_events, write_csv


def test_crc32c_known_vectors():
    assert crc32c(b"") == 0
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
    assert crc32c(b"a" * 32) != crc32c(b"a" * 31 + b"b")


def test_scalars_round_trip_and_corruption_is_detected(tmp_path):
    w = EventWriter(str(tmp_path))
    for step in range(5):
        w.scalar("train/loss", 1.0 / (step + 1), step)
        w.scalar("train/success", float(step % 2), step)
    w.close()
    events = read_events(w.path)
    assert [e for e in events if e[1] == "train/loss"] == [
        (s, "train/loss", pytest.approx(1.0 / (s + 1))) for s in range(5)
    ]
    assert sum(e[1] == "train/success" for e in events) == 5
    data = bytearray(open(w.path, "rb").read())
    data[-6] ^= 0xFF  # flip a byte in the last record's payload
    open(w.path, "wb").write(bytes(data))
    with pytest.raises(ValueError, match="bad or truncated"):
        read_events(w.path)


def test_scalar_log_writes_tb_and_long_csv(tmp_path):
    log = ScalarLog(str(tmp_path))
    log.write(3, {"a": 1.5, "b": -2.0})
    log.close()
    rows = list(csv.DictReader(open(tmp_path / "scalars.csv")))
    assert [(r["step"], r["tag"], float(r["value"])) for r in rows] == [("3", "a", 1.5), ("3", "b", -2.0)]
    (tb,) = os.listdir(tmp_path / "tb")
    assert sorted(read_events(str(tmp_path / "tb" / tb))) == [(3, "a", 1.5), (3, "b", -2.0)]


def test_write_csv_replaces_atomically(tmp_path):
    path = str(tmp_path / "x.csv")
    write_csv(path, [{"k": 1}, {"k": 2}])
    write_csv(path, [{"k": 3}])
    assert list(csv.DictReader(open(path))) == [{"k": "3"}]
    assert os.listdir(tmp_path) == ["x.csv"]
