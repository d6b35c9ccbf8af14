"""Loading and checking the checkpoint of one trained spiking member (a plain P=1 state dict).

Files are read with `torch.load(weights_only=True)` only, so a checkpoint can never run code.
Every problem (missing file, checksum mismatch, not a checkpoint, shapes that do not fit the
configured network) is a `UserError` naming the file and the problem.
"""
from __future__ import annotations

import hashlib
import io
from pathlib import Path

import torch

from snnsweep.errors import UserError


def sha256_of(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def load_checkpoint(path: str | Path, sha256: str | None = None) -> dict[str, torch.Tensor]:
    """Read a state-dict checkpoint, verifying its sha256 when given."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"checkpoint not found: {p}")
    data = p.read_bytes()
    if sha256 is not None and sha256_of(data) != sha256.lower():
        raise UserError(f"checkpoint {p}: sha256 mismatch (expected {sha256}, file has {sha256_of(data)})")
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for foreign files; all mean the same to a user
        raise UserError(f"{p} is not a checkpoint torch can load safely: {str(exc).splitlines()[0][:200]}") from None
    if not isinstance(state, dict) or not state or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise UserError(f"{p} is not a checkpoint: expected a dict of named tensors")
    return state


def check_shapes(state: dict[str, torch.Tensor], sizes: list[int]) -> None:
    """The network entries of `state` must be those of a P=1 SpikingNetwork with these layer sizes."""
    expected: dict[str, tuple[int, ...]] = {}
    for li, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        expected[f"weights.{li}"] = (1, a, b)
    for li, n in enumerate(sizes[1:-1]):
        for name in ("alpha", "beta", "theta"):
            expected[f"{name}_{li}"] = (1, 1, n)
    expected["readout_alpha"] = expected["readout_beta"] = (1, 1, 1)
    if not any(k.startswith(("alpha_", "beta_", "theta_")) for k in state):
        raise UserError("checkpoint has no membrane parameters (alpha_0, beta_0, theta_0, ...): "
                        "an ANN? only spiking networks run on the emulator")
    for key, shape in expected.items():
        if key not in state:
            raise UserError(f"checkpoint lacks {key!r} (network sizes {sizes})")
        got = tuple(state[key].shape)
        if got != shape:
            raise UserError(f"checkpoint entry {key!r} has shape {got}, expected {shape} for network sizes {sizes}")
    extra = sorted(k for k in state if (k.startswith("weights.") or k.rsplit("_", 1)[0] in ("alpha", "beta", "theta"))
                   and k not in expected)
    if extra:
        raise UserError(f"checkpoint has entries {extra} that a network of sizes {sizes} does not have")


def infer_sizes(state: dict[str, torch.Tensor]) -> list[int]:
    """Layer sizes [in, H1, ..., out] read off the weight matrices."""
    n = sum(1 for k in state if k.startswith("weights."))
    if n < 2:
        raise UserError("not a spiking network checkpoint: expected weights.0, weights.1, ... entries")
    try:
        shapes = [state[f"weights.{i}"].shape for i in range(n)]
    except KeyError as exc:
        raise UserError(f"checkpoint lacks {exc.args[0]!r}") from None
    if any(len(s) != 3 for s in shapes):
        raise UserError("checkpoint weights must be [members, in, out]")
    return [int(shapes[0][1])] + [int(s[2]) for s in shapes]
