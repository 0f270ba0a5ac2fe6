"""Atomic file replacement: the one write-temporary, fsync, rename, fsync-directory path.

A reader of ``path`` sees the old file or the complete new one, never a partial file; once a
call returns, the new file survives a crash (its data is fsynced before the rename, the directory
after it). A failure while writing leaves the old file as it was and removes the temporary file.

The temporary file lies in the target's directory (a rename is atomic only within one file
system), named ``<name>.tmp.<pid>`` unless ``tmp_name`` says otherwise (writers whose directory
listings match a pattern pick a name the pattern ignores).
"""

from __future__ import annotations

import contextlib
import os

__all__ = ["atomic_write", "atomic_open", "fsync_dir"]


def fsync_dir(path: str) -> None:
    """Makes the directory's entries (a rename, a new file) durable."""
    fd = os.open(path or ".", os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str, mode: str = "w", *, tmp_name: str | None = None, **open_kwargs):
    """``with atomic_open(path, "wb") as f: np.savez(f, ...)``: ``path`` is replaced when the block ends.

    ``mode`` is "w" or "wb"; ``open_kwargs`` go to ``open`` (``newline=""`` for csv). If the block
    raises, ``path`` is untouched and the temporary file is removed.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes whole files: mode 'w' or 'wb', got {mode!r}")
    directory = os.path.dirname(path)
    tmp = os.path.join(directory, tmp_name or f"{os.path.basename(path)}.tmp.{os.getpid()}")
    try:
        with open(tmp, mode, **open_kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    fsync_dir(directory)


def atomic_write(path: str, data: bytes | str, *, tmp_name: str | None = None) -> None:
    """Replaces ``path`` with ``data`` (bytes as they are, str in the default text encoding)."""
    with atomic_open(path, "wb" if isinstance(data, bytes) else "w", tmp_name=tmp_name) as f:
        f.write(data)
