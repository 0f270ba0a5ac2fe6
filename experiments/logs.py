"""Run logging without TensorFlow: TensorBoard event files, metrics CSV, a console progress bar.

``EventWriter`` writes the TFRecord-framed ``Event`` protos TensorBoard reads
(``events.out.tfevents.*``): a ``file_version`` event, then one scalar
``Summary`` per value. The protobuf and the masked CRC-32C framing are encoded
here by hand (a few fields suffice), so a run needs neither tensorflow nor
tensorboardX; ``read_events`` parses them back and checks every CRC.
"""

from __future__ import annotations

import csv
import os
import socket
import struct
import sys
import time

from acob.atomic import atomic_open

__all__ = ["EventWriter", "read_events", "ScalarLog", "Progress", "write_csv"]


def _crc32c_table():
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    c = 0xFFFFFFFF
    for b in data:
        c = _TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def _masked(crc: int) -> int:
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(num: int, wire: int, payload: bytes) -> bytes:
    return _varint((num << 3) | wire) + payload


def _len_field(num: int, data: bytes) -> bytes:
    return _field(num, 2, _varint(len(data)) + data)


def _event(
    wall_time: float, step: int, *, file_version: str | None = None, tag: str | None = None, value: float | None = None
) -> bytes:
    # Event: wall_time = 1 (double), step = 2 (int64), file_version = 3, summary = 5.
    msg = _field(1, 1, struct.pack("<d", wall_time)) + _field(2, 0, _varint(step & (2**64 - 1)))
    if file_version is not None:
        msg += _len_field(3, file_version.encode())
    if tag is not None:
        # Summary.value = 1 -> Value { tag = 1, simple_value = 2 (float) }
        val = _len_field(1, tag.encode()) + _field(2, 5, struct.pack("<f", float(value)))
        msg += _len_field(5, _len_field(1, val))
    return msg


def _record(data: bytes) -> bytes:
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", _masked(crc32c(header))) + data + struct.pack("<I", _masked(crc32c(data)))


class EventWriter:
    """Appends scalar events to one TensorBoard event file in ``logdir``."""

    def __init__(self, logdir: str):
        os.makedirs(logdir, exist_ok=True)
        name = f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}"
        self.path = os.path.join(logdir, name)
        self._f = open(self.path, "ab")
        self._f.write(_record(_event(time.time(), 0, file_version="brain.Event:2")))
        self._f.flush()

    def scalar(self, tag: str, value: float, step: int) -> None:
        self._f.write(_record(_event(time.time(), int(step), tag=tag, value=float(value))))

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = n = 0
    while True:
        b = buf[i]
        i += 1
        n |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return n, i


def _parse(buf: bytes) -> dict:
    out, i = {}, 0
    while i < len(buf):
        key, i = _read_varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            val, i = _read_varint(buf, i)
        elif wire == 1:
            val, i = buf[i : i + 8], i + 8
        elif wire == 5:
            val, i = buf[i : i + 4], i + 4
        elif wire == 2:
            n, i = _read_varint(buf, i)
            val, i = buf[i : i + n], i + n
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        out.setdefault(num, []).append(val)
    return out


def read_events(path: str) -> list[tuple[int, str, float]]:
    """(step, tag, value) of every scalar in an event file; raises on a corrupt record."""
    data, i, out = open(path, "rb").read(), 0, []
    while i < len(data):
        if len(data) - i < 12:
            raise ValueError(f"{path}: truncated record header at byte {i}")
        header = data[i : i + 8]
        (n,) = struct.unpack("<Q", header)
        if struct.unpack("<I", data[i + 8 : i + 12])[0] != _masked(crc32c(header)):
            raise ValueError(f"{path}: bad length CRC at byte {i}")
        body = data[i + 12 : i + 12 + n]
        if len(body) < n or struct.unpack("<I", data[i + 12 + n : i + 16 + n])[0] != _masked(crc32c(body)):
            raise ValueError(f"{path}: bad or truncated data at byte {i}")
        i += 16 + n
        ev = _parse(body)
        step = ev.get(2, [0])[0]
        for summary in ev.get(5, []):
            for value in _parse(summary).get(1, []):
                v = _parse(value)
                out.append((step, v[1][0].decode(), struct.unpack("<f", v[2][0])[0]))
    return out


def write_csv(path: str, rows: list[dict]) -> None:
    """Whole-file CSV by write-then-rename (the file is a view that is rebuilt, never appended)."""
    with atomic_open(path, "w", newline="") as f:
        if rows:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)


class ScalarLog:
    """Scalars to TensorBoard (``<dir>/tb``) and to a long-format CSV (step, tag, value, wall_time)."""

    def __init__(self, directory: str, csv_name: str = "scalars.csv"):
        os.makedirs(directory, exist_ok=True)
        self.tb = EventWriter(os.path.join(directory, "tb"))
        self.csv_path = os.path.join(directory, csv_name)
        new = not os.path.exists(self.csv_path)
        self._csv = open(self.csv_path, "a", newline="")
        self._w = csv.writer(self._csv)
        if new:
            self._w.writerow(["step", "tag", "value", "wall_time"])

    def write(self, step: int, scalars: dict) -> None:
        now = time.time()
        for tag, value in scalars.items():
            self.tb.scalar(tag, float(value), step)
            self._w.writerow([int(step), tag, float(value), f"{now:.3f}"])

    def flush(self) -> None:
        self.tb.flush()
        self._csv.flush()

    def close(self) -> None:
        self.flush()
        self.tb.close()
        self._csv.close()


class Progress:
    """One-line progress bar on stderr (plain lines when stderr is not a terminal)."""

    def __init__(self, label: str, total: float, unit: str = "", stream=None, every_s: float = 2.0):
        self.label, self.total, self.unit = label, float(total), unit
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.every_s, self._last, self.t0 = every_s, 0.0, time.perf_counter()
        self.done = 0.0

    def update(self, done: float, note: str = "", force: bool = False) -> None:
        self.done = done
        now = time.perf_counter()
        if not force and now - self._last < (0.2 if self.tty else self.every_s):
            return
        self._last = now
        frac = min(done / self.total, 1.0) if self.total > 0 else 1.0
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        line = f"{self.label} [{bar}] {done:.4g}/{self.total:.4g}{self.unit} {now - self.t0:.0f}s {note}"
        self.stream.write(("\r" + line + "\033[K") if self.tty else line + "\n")
        self.stream.flush()

    def close(self, note: str = "") -> None:
        self.update(self.done, note, force=True)
        if self.tty:
            self.stream.write("\n")


def quiet_library_logs() -> None:
    """absl INFO lines (orbax writes one per checkpoint step) hide the progress bars: show warnings
    and errors only, unless the command line set --verbosity."""
    from absl import flags, logging

    if "verbosity" not in flags.FLAGS or not flags.FLAGS["verbosity"].present:
        logging.set_verbosity(logging.WARNING)
