"""A resumable training snapshot as one file: small state plus large float32 row blocks, checked on load.

Layout: a magic line; a JSON header (the fingerprint of what wrote it, the size of the state, the shape
of every block); the state as `torch.save` bytes (tensors, numbers, strings, lists, dicts; numpy
arrays and scalars tagged so that they come back with their dtype); the blocks' raw bytes; and a
sha256 of everything before it. The blocks are the replay buffer's filled rows, the bulk of a
snapshot: they are written from and read into the buffer's own memory, piece by piece, so a
snapshot needs no second copy of the replay in memory.

`read_snapshot` raises `SnapshotMismatch` for a snapshot of other settings (the fingerprint
differs) and `SnapshotCorrupt` for one that is truncated, altered or not a snapshot: callers
start from zero, never from a snapshot they cannot trust.
"""
from __future__ import annotations

import hashlib
import io
import json
import struct
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch

from snnsweep.files import write_atomic_stream

MAGIC = b"snnsweep snapshot 1\n"
PIECE_BYTES = 16 * 2**20  # blocks are written and read (and hashed) in pieces of this size
_HEADER_LEN = struct.Struct("<Q")
_NDARRAY, _NPSCALAR, _TUPLE = "__ndarray__", "__npscalar__", "__tuple__"


class SnapshotError(Exception):
    """A snapshot that must not be used; the message says why, in a few words."""


class SnapshotMismatch(SnapshotError):
    """Written by a run of other settings or members."""


class SnapshotCorrupt(SnapshotError):
    """Truncated, altered, or not a snapshot."""


def fingerprint(*parts: Any) -> str:
    """sha256 of `parts` as canonical JSON (dataclasses and other objects by their str)."""
    text = json.dumps(parts, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def to_storable(obj: Any) -> Any:
    """`obj` with numpy arrays and scalars as tagged tensors and tuples tagged, for `torch.load(weights_only=True)`."""
    if isinstance(obj, np.ndarray):
        return {_NDARRAY: torch.from_numpy(obj.copy())}
    if isinstance(obj, np.generic):
        return {_NPSCALAR: torch.from_numpy(np.asarray(obj).reshape(1).copy())}
    if isinstance(obj, dict):
        return {k: to_storable(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return {_TUPLE: [to_storable(v) for v in obj]}
    if isinstance(obj, list):
        return [to_storable(v) for v in obj]
    return obj


def from_storable(obj: Any) -> Any:
    """The inverse of `to_storable`."""
    if isinstance(obj, dict):
        if _NDARRAY in obj:
            return obj[_NDARRAY].numpy()
        if _NPSCALAR in obj:
            return obj[_NPSCALAR].numpy()[0]
        if _TUPLE in obj:
            return tuple(from_storable(v) for v in obj[_TUPLE])
        return {k: from_storable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [from_storable(v) for v in obj]
    return obj


def _bytes_of(block: torch.Tensor) -> memoryview:
    """A CPU contiguous tensor's memory as bytes (no copy)."""
    return memoryview(block.contiguous().view(torch.uint8).reshape(-1).numpy())


def write_snapshot(path: Path, fingerprint: str, state: dict[str, Any], blocks: Sequence[torch.Tensor]) -> int:
    """Write the snapshot atomically (the old one stays until the new one is whole); its size in bytes.

    `blocks` are float32 tensors [rows, columns], on any device.
    """
    buf = io.BytesIO()
    torch.save(to_storable(state), buf)
    blob = buf.getvalue()
    shapes = [[int(b.shape[0]), int(b.shape[1])] for b in blocks]
    header = json.dumps({"fingerprint": fingerprint, "state_bytes": len(blob), "blocks": shapes}).encode()
    written = [0]

    def write(f: BinaryIO) -> None:
        digest = hashlib.sha256()

        def put(data: bytes | memoryview) -> None:
            digest.update(data)
            f.write(data)
            written[0] += len(data)

        put(MAGIC)
        put(_HEADER_LEN.pack(len(header)))
        put(header)
        put(blob)
        for block in blocks:
            rows_per_piece = max(1, PIECE_BYTES // max(1, block.shape[1] * 4))
            for start in range(0, block.shape[0], rows_per_piece):
                put(_bytes_of(block[start : start + rows_per_piece].to("cpu", torch.float32)))
        f.write(digest.digest())
        written[0] += digest.digest_size

    write_atomic_stream(path, write)
    return written[0]


def read_snapshot(
    path: Path, fingerprint: str, into: Callable[[int, int, int], torch.Tensor]
) -> dict[str, Any]:
    """The state of the snapshot at `path`, its blocks read into `into(i, rows, columns)` (a float32 tensor
    of that shape, on any device; it may raise SnapshotError for a shape it cannot take).

    The blocks' destinations hold garbage when this raises: callers start from a fresh object then.
    """
    try:
        with open(path, "rb") as f:
            return _read(f, fingerprint, into)
    except SnapshotError:
        raise
    except (OSError, ValueError, EOFError, RuntimeError, KeyError, TypeError, struct.error) as exc:
        raise SnapshotCorrupt(f"cannot read it ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})") from None


def _read(f: BinaryIO, expected: str, into: Callable[[int, int, int], torch.Tensor]) -> dict[str, Any]:
    digest = hashlib.sha256()

    def take(n: int) -> bytes:
        data = f.read(n)
        if len(data) != n:
            raise SnapshotCorrupt("truncated")
        digest.update(data)
        return data

    if take(len(MAGIC)) != MAGIC:
        raise SnapshotCorrupt("not a snapshot of this format")
    (header_len,) = _HEADER_LEN.unpack(take(_HEADER_LEN.size))
    if header_len > 2**20:
        raise SnapshotCorrupt("implausible header")
    header = json.loads(take(header_len))
    if header.get("fingerprint") != expected:
        raise SnapshotMismatch("it was written with other settings or members")
    blob = take(int(header["state_bytes"]))
    for i, (rows, columns) in enumerate(header["blocks"]):
        dest = into(i, rows, columns)
        rows_per_piece = max(1, PIECE_BYTES // max(1, columns * 4))
        for start in range(0, rows, rows_per_piece):
            part = dest[start : start + rows_per_piece]
            host = part if part.device.type == "cpu" and part.is_contiguous() else torch.empty(part.shape)
            view = _bytes_of(host)
            if f.readinto(view) != len(view):
                raise SnapshotCorrupt("truncated")
            digest.update(view)
            if host is not part:
                part.copy_(host)
    stored = f.read(digest.digest_size)
    if stored != digest.digest() or f.read(1):
        raise SnapshotCorrupt("truncated" if len(stored) < digest.digest_size else "its checksum does not match")
    return from_storable(torch.load(io.BytesIO(blob), weights_only=True))
