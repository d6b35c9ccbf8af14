"""Writing files so that nothing is ever half-written: checkpoints, artifacts, dashboard pages, snapshots."""
from __future__ import annotations

import contextlib
import glob
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write via a temporary file in the same folder, fsync and os.replace: readers see the old file or the
    whole new one, and a failure (full disk, Ctrl-C) leaves no temporary file behind."""
    payload = data.encode("utf-8") if isinstance(data, str) else data
    write_atomic_stream(path, lambda f: f.write(payload))


def write_atomic_stream(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """`write_atomic` for content too large to hold in memory at once: `write(f)` writes it to the binary
    temporary file, piece by piece."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; these files are for the user's other tools too
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def remove_partial_writes(path: Path) -> None:
    """Remove the temporary files a writer of `path` killed mid-write (SIGKILL runs no clean-up) left behind."""
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        tmp.unlink(missing_ok=True)


def remove_snapshot(path: Path) -> None:
    """A snapshot whose results are safe, with what killed writers of it left; one left behind costs disk,
    never a result."""
    with contextlib.suppress(OSError):
        path.unlink(missing_ok=True)
        remove_partial_writes(path)
