"""The spike-raster file (`raster.npz`): the one encoder and the one decoder.

A TD3 run stores, per spiking member, the spikes of every hidden layer in the first episode of
its final evaluation; the dashboards draw them as the paper's Fig. 6. Both sides use this module.

Format: a compressed `.npz` holding `sim_time` (T) and, per hidden layer i, `layer{i}` (bool
[env steps, T-1 updates, N], bit-packed along N with `np.packbits`) and `layer{i}_shape` (the
unpacked shape). A network simulates T steps per observation but step 0 is all zero by
construction (see docs/ARCHITECTURE.md), so only the T-1 updates are stored.

Numpy only: the dashboards import it without torch.
"""
from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def encode(layers: Sequence[np.ndarray], sim_time: int) -> bytes:
    """The bytes of a raster.npz: per hidden layer a bool array [env steps, T-1, N]."""
    arrays = {"sim_time": np.asarray(sim_time)}
    for i, layer in enumerate(layers):
        layer = np.asarray(layer, dtype=bool)
        if layer.ndim != 3:
            raise ValueError(f"raster layer {i} has shape {layer.shape}, expected [env steps, updates, neurons]")
        arrays[f"layer{i}"] = np.packbits(layer, axis=-1)
        arrays[f"layer{i}_shape"] = np.asarray(layer.shape)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def decode(data: bytes | str | Path) -> tuple[list[np.ndarray], int | None]:
    """Inverse of `encode` (bytes, or the path of a raster.npz): per layer bool [env steps, T-1, N], and T.

    T is None for a file without `sim_time`.
    """
    source = io.BytesIO(data) if isinstance(data, (bytes, bytearray)) else data
    with np.load(source) as z:
        sim_time = int(z["sim_time"]) if "sim_time" in z.files else None
        layers = []
        while f"layer{len(layers)}" in z.files:
            i = len(layers)
            shape = tuple(int(v) for v in z[f"layer{i}_shape"])
            bits = np.unpackbits(z[f"layer{i}"], axis=-1, count=shape[-1])
            layers.append(bits.astype(bool).reshape(shape))
    return layers, sim_time


def per_simulation_step(layers: Sequence[np.ndarray], sim_time: int | None) -> list[np.ndarray]:
    """Each decoded layer as bool [env steps * T, N], with the all-zero step 0 of every inference put back.

    The trainer's firing rates divide by T, so the mean of a returned layer is that episode's
    firing rate, and the x axis counts T steps per observation as in the paper's Fig. 6. A layer
    whose update count is not T-1 (or T unknown) is only flattened.
    """
    out = []
    for r in layers:
        steps, updates, width = r.shape
        if sim_time is not None and updates == sim_time - 1:
            r = np.concatenate([np.zeros((steps, 1, width), bool), r], axis=1)
        out.append(r.reshape(-1, width))
    return out
