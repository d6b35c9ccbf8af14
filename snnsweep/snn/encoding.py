"""Input encodings: how an observation becomes the first layer's injected current."""
from __future__ import annotations

import torch

from snnsweep.params import ENCODINGS


def encoded_size(obs_dim: int, encoding: str) -> int:
    """Width of the encoded observation (the first weight matrix's fan-in)."""
    check_encoding(encoding)
    return obs_dim * (2 if encoding == "two-neuron" else 1)


def encode(obs: torch.Tensor, encoding: str) -> torch.Tensor:
    """one-neuron: the observation itself; two-neuron: (max(x, 0), max(-x, 0)) per dimension.

    Two-neuron outputs are interleaved [x0+, x0-, x1+, x1-, ...], as the published code builds them.
    """
    if encoding == "one-neuron":
        return obs
    check_encoding(encoding)
    pairs = torch.stack([obs.clamp(min=0), (-obs).clamp(min=0)], dim=-1)
    return pairs.flatten(-2)


def check_encoding(encoding: str) -> None:
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r}; expected one of {', '.join(ENCODINGS)}")
