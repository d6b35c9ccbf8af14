"""What every agent shares: the per-member result record and the paper's metrics."""
from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

METRIC_WINDOW = 100  # the paper's reward: average over 100 consecutive episodes


@dataclass
class MemberResult:
    """Outcome of training one population member; plain data, picklable, sent from workers to the driver."""

    status: str  # "completed" | "failed"
    error: str | None = None
    episode_returns: list[float] = field(default_factory=list)
    metric: float | None = None  # DQN: best full-window 100-episode training average; TD3: final evaluation mean
    solved: bool = False  # metric >= the environment's reward threshold
    episodes_to_solve: int | None = None  # episodes until the first full window averaged >= threshold
    firing_rates: list[float] = field(default_factory=list)  # per hidden layer (spiking networks)
    wall_time_s: float = 0.0
    env_steps: int = 0
    extra: dict[str, Any] = field(default_factory=dict)  # agent-specific data (evaluation returns, rasters, ...)
    checkpoint: bytes | None = None  # torch.save of a plain state dict (load with weights_only=True)
    artifacts: dict[str, bytes] = field(default_factory=dict)  # extra files (e.g. "raster.npz"); the driver writes them


def moving_average(returns: Sequence[float], window: int = METRIC_WINDOW) -> np.ndarray:
    """Averages over every full window of `window` consecutive episodes (empty if too few episodes)."""
    r = np.asarray(returns, dtype=np.float64)
    if r.size < window:
        return np.empty(0)
    c = np.cumsum(np.concatenate([[0.0], r]))
    return (c[window:] - c[:-window]) / window


def paper_metrics(
    returns: Sequence[float], reward_threshold: float | None, window: int = METRIC_WINDOW
) -> tuple[float | None, bool, int | None]:
    """(max moving average, solved, episodes to solve) of one member's per-episode returns."""
    avg = moving_average(returns, window)
    if avg.size == 0:
        return None, False, None
    best = float(avg.max())
    if reward_threshold is None:
        return best, False, None
    hits = np.flatnonzero(avg >= reward_threshold)
    solved = hits.size > 0
    return best, bool(solved), int(hits[0] + window) if solved else None


def state_dict_bytes(state: dict[str, torch.Tensor]) -> bytes:
    """Serialise a plain tensor state dict (CPU copies) for transport and checkpoint files."""
    buf = io.BytesIO()
    torch.save({k: v.detach().cpu().clone() for k, v in state.items()}, buf)
    return buf.getvalue()


def load_state_dict_bytes(data: bytes) -> dict[str, torch.Tensor]:
    return torch.load(io.BytesIO(data), weights_only=True)


def member_state(state: dict[str, torch.Tensor], member: int) -> dict[str, torch.Tensor]:
    """Slice member `member` out of a population state dict (every tensor has the member axis first)."""
    return {k: v[member : member + 1].clone() for k, v in state.items()}
