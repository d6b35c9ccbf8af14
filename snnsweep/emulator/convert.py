"""Float spiking network -> the integers a Loihi-style chip holds, and what that quantisation lost.

Mapping (docs/EMULATOR.md, "Conversion"), per layer l with its own
power-of-two weight scale S_l (largest S with S * max|W_l| <= 254):

    w_int = 2 * round(W * S / 2), clipped to [-256, 254]   (8-bit mixed-sign mantissas are even)
    u = 64 * S_v * syn,  v = 64 * S_v * mem                (S_v = S * 2**weight_exp, normally S)
    du = round(4096 (1 - alpha)) - 1,  dv = round(4096 (1 - beta)),  vth = int(theta * S_v)

The weight exponent is 0 unless the layer's threshold mantissa would not fit 17 bits, or its
current could wrap in the worst case (every input spiking every step); then it is lowered until it
fits (a coarser u/v grid, reported). The first layer's weights never go to the chip: the host
computes the weighted observation x W_0 (float) and writes it as the first layer's bias, a 13-bit
mantissa with a 3-bit exponent (`quantise_bias`), in that layer's u/v units. The readout layer
never spikes (no threshold); its voltage / (64 S_v) is the network's output.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from snnsweep.emulator.engine import (
    BIAS_EXP_MAX,
    BIAS_MANT_MAX,
    BIAS_MANT_MIN,
    DU_RANGE,
    DV_RANGE,
    UV_HALF,
    VTH_MAX,
    ChipLayer,
)
from snnsweep.errors import UserError


@dataclass(frozen=True)
class ConversionSettings:
    weight_limit: int = 254  # largest |mantissa| of an even 8-bit mixed-sign weight (Lava floors 255 to 254)
    weight_exp_min: int = -8  # Loihi's weight exponent range
    weight_exp_max: int = 7
    act_shift: int = 6  # u/v are 64x the Dense units (Loihi's 6-bit MSB alignment)


@dataclass
class QuantisationReport:
    """What converting one float network to integers lost (all per layer, layer 0 first)."""

    weight_scale: list[float]  # S_l: float weight x S = mantissa (layer 0: its threshold scale only)
    uv_scale: list[float]  # 64 * S_v: integer u/v units per float syn/mem unit
    weight_exp: list[int]
    max_weight_error: list[float | None]  # max |W - w_int / S| (None for layer 0: stays float on the host)
    mean_weight_error: list[float | None]
    relative_weight_error: list[float | None]  # mean error / mean |W|
    weights_zeroed: list[int]  # non-zero float weights that became 0
    max_threshold_error: list[float | None]  # max |theta - vth / S_v| (None for the readout)
    max_alpha_error: list[float]  # |alpha - (4095 - du) / 4096|
    max_beta_error: list[float]
    saturated: dict[str, int] = field(default_factory=dict)  # parameter -> values clipped to their range
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ChipNetwork:
    """A converted network: chip layers plus what the host needs (first-layer weights, scales)."""

    layers: list[ChipLayer]
    input_weights: torch.Tensor  # [in, N0] float64: the host's x W_0
    uv_scale: list[float]  # per layer, 64 * S_v
    sizes: list[int]
    report: QuantisationReport

    @property
    def readout_scale(self) -> float:
        return self.uv_scale[-1]


def power_of_two_scale(max_abs: float, limit: int) -> float:
    """Largest power of two S with S * max_abs <= limit (1 for an all-zero matrix)."""
    if max_abs <= 0 or not math.isfinite(max_abs):
        return 1.0
    return 2.0 ** math.floor(math.log2(limit / max_abs))


def quantise_weights(w: np.ndarray, scale: float, limit: int) -> tuple[np.ndarray, int]:
    """Even mantissas 2 * round(W S / 2) clipped to [-(limit + 2), limit]; returns (w_int, clipped count)."""
    q = 2.0 * np.round(w * scale / 2.0)
    clipped = int(((q < -(limit + 2)) | (q > limit)).sum())
    return np.clip(q, -(limit + 2), limit).astype(np.int64), clipped


def current_growth(alpha: float, updates: int | None) -> float:
    """Largest |syn| per unit of constant input: sum of alpha**k over the updates (infinite horizon if None)."""
    if updates is None:
        return math.inf if alpha >= 1 else 1.0 / (1.0 - alpha)
    return float(updates) if alpha >= 1 else (1.0 - alpha**updates) / (1.0 - alpha)


def decays(alpha: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    """du = round(4096 (1 - alpha)) - 1, dv = round(4096 (1 - beta)), clipped; returns clip counts too."""
    du = np.round(4096.0 * (1.0 - alpha)).astype(np.int64) - 1
    dv = np.round(4096.0 * (1.0 - beta)).astype(np.int64)
    du_c, dv_c = np.clip(du, *DU_RANGE), np.clip(dv, *DV_RANGE)
    return du_c, dv_c, int((du_c != du).sum()), int((dv_c != dv).sum())


def quantise_bias(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Integer-unit bias values -> (mantissa, exponent, effective = mant << exp), elementwise.

    The exponent is the smallest in 0..7 whose rounded mantissa fits 13 signed bits; beyond
    4095 << 7 the mantissa saturates (count them with `effective != round(values)`).
    """
    exp = torch.zeros_like(values, dtype=torch.int64)
    for k in range(BIAS_EXP_MAX):
        m = torch.round(values / 2.0**k)
        exp = exp + ((m > BIAS_MANT_MAX) | (m < BIAS_MANT_MIN)).to(torch.int64)
    # exact powers of two from a table (a vectorised pow may round them differently from a scalar one)
    powers = torch.tensor([2.0**k for k in range(BIAS_EXP_MAX + 1)], dtype=values.dtype, device=values.device)
    mant = torch.round(values / powers[exp]).clamp(BIAS_MANT_MIN, BIAS_MANT_MAX).to(torch.int64)
    return mant, exp, mant << exp


def split_state(state: dict[str, torch.Tensor]) -> tuple[list[np.ndarray], list[tuple[np.ndarray, ...]], tuple[float, float]]:
    """(weights [in, out] per layer, (alpha, beta, theta) per hidden layer, readout (alpha, beta)) of a P=1 state."""
    n_layers = sum(1 for k in state if k.startswith("weights."))
    if n_layers < 2:
        raise UserError("not a spiking network checkpoint: expected weights.0, weights.1, ... entries")
    for k in [f"weights.{i}" for i in range(n_layers)] + ["readout_alpha", "readout_beta"]:
        if k not in state:
            raise UserError(f"checkpoint lacks {k!r}")
    if state["weights.0"].shape[0] != 1:
        raise UserError(f"convert one member at a time: checkpoint holds {state['weights.0'].shape[0]} members")

    def arr(key):
        return state[key].detach().to("cpu", torch.float64).numpy()

    weights = [arr(f"weights.{i}")[0] for i in range(n_layers)]
    membranes = []
    for li in range(n_layers - 1):
        try:
            membranes.append(tuple(arr(f"{name}_{li}").reshape(-1) for name in ("alpha", "beta", "theta")))
        except KeyError as exc:
            raise UserError(f"checkpoint lacks the membrane buffer {exc.args[0]!r}") from None
    return weights, membranes, (float(arr("readout_alpha").reshape(-1)[0]), float(arr("readout_beta").reshape(-1)[0]))


def convert(
    source: torch.nn.Module | dict[str, torch.Tensor],
    sim_time: int | None = None,
    settings: ConversionSettings = ConversionSettings(),
) -> ChipNetwork:
    """Convert a P=1 SpikingNetwork (or its state dict) to a ChipNetwork with its QuantisationReport.

    sim_time (T, giving T-1 updates) only tightens the worst-case current bound used to pick the
    weight exponents; without it the infinite-horizon bound is used.
    """
    state = source.state_dict() if isinstance(source, torch.nn.Module) else source
    weights, membranes, (ro_alpha, ro_beta) = split_state(state)
    n_layers = len(weights)
    updates = None if sim_time is None else max(int(sim_time) - 1, 1)
    layers: list[ChipLayer] = []
    rep = QuantisationReport([], [], [], [], [], [], [], [], [], [], saturated={"weights": 0, "du": 0, "dv": 0, "vth": 0})
    for li, w in enumerate(weights):
        readout = li == n_layers - 1
        width = w.shape[1]
        if readout:
            alpha, beta, theta = np.full(width, ro_alpha), np.full(width, ro_beta), None
        else:
            alpha, beta, theta = membranes[li]
            if li == 0:
                alpha = np.zeros(width)  # current injection: the first layer has no synaptic current
        s_w = power_of_two_scale(float(np.abs(w).max()), settings.weight_limit)
        exp = 0
        if li > 0:
            # worst case: every input spikes every update with the weights' signs aligned
            col = float(np.abs(w).sum(axis=0).max(initial=0.0))
            growth = current_growth(float(np.max(alpha)), updates)
            unit = 2.0**settings.act_shift
            while exp > settings.weight_exp_min and unit * s_w * 2.0**exp * col * growth >= UV_HALF:
                exp -= 1
        if theta is not None:
            while exp > settings.weight_exp_min and float(np.max(theta)) * s_w * 2.0**exp > VTH_MAX:
                exp -= 1
        s_v = s_w * 2.0**exp
        du, dv, du_clip, dv_clip = decays(alpha, beta)
        rep.saturated["du"] += du_clip
        rep.saturated["dv"] += dv_clip
        vth = None
        if theta is not None:
            raw = np.floor(theta * s_v).astype(np.int64)  # int() of a non-negative value
            vth = np.clip(raw, 0, VTH_MAX)
            rep.saturated["vth"] += int((vth != raw).sum())
        w_int = None
        if li > 0:
            w_int, clipped = quantise_weights(w, s_w, settings.weight_limit)
            rep.saturated["weights"] += clipped
            err = np.abs(w - w_int / s_w)
            mean_abs = float(np.abs(w).mean())
            rep.max_weight_error.append(float(err.max()))
            rep.mean_weight_error.append(float(err.mean()))
            rep.relative_weight_error.append(float(err.mean() / mean_abs) if mean_abs > 0 else 0.0)
            rep.weights_zeroed.append(int(((w_int == 0) & (w != 0)).sum()))
        else:
            for lst in (rep.max_weight_error, rep.mean_weight_error, rep.relative_weight_error):
                lst.append(None)
            rep.weights_zeroed.append(0)
        rep.weight_scale.append(s_w)
        rep.uv_scale.append(64.0 * s_v)
        rep.weight_exp.append(exp)
        rep.max_threshold_error.append(None if theta is None else float(np.abs(theta - vth / s_v).max()))
        rep.max_alpha_error.append(float(np.abs(alpha - (4095 - du) / 4096).max()))
        rep.max_beta_error.append(float(np.abs(beta - (4096 - dv) / 4096).max()))
        if exp != 0:
            rep.notes.append(f"layer {li}: weight exponent {exp} (u/v grid 2**{-exp} coarser) to fit "
                             f"{'the threshold' if theta is not None and float(np.max(theta)) * s_w > VTH_MAX else 'the worst-case current'}")
        layers.append(ChipLayer(du=du, dv=dv, vth=vth, weights=w_int, weight_exp=exp))
    rep.notes.append("layer 0 weights stay on the host (float); the weighted observation is the chip's bias")
    return ChipNetwork(
        layers=layers,
        input_weights=torch.as_tensor(weights[0], dtype=torch.float64),
        uv_scale=rep.uv_scale,
        sizes=[weights[0].shape[0]] + [w.shape[1] for w in weights],
        report=rep,
    )


def host_current(net: ChipNetwork, x: torch.Tensor) -> torch.Tensor:
    """Encoded observations x [B, in] -> the host's x W_0 in layer 0's integer units [B, N0], float64."""
    return (x.to(torch.float64) @ net.input_weights.to(x.device)) * net.uv_scale[0]


def bias_saturations(values: torch.Tensor, effective: torch.Tensor) -> torch.Tensor:
    """Elementwise: the bias value lay beyond what a 13-bit mantissa << 7 holds (so it was clipped)."""
    return (effective != torch.round(values).to(torch.int64)) & (values.abs() > BIAS_MANT_MAX << BIAS_EXP_MAX)


def observation_bias(net: ChipNetwork, x: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Encoded observations x [B, in] -> (effective first-layer bias [B, N0] int64, saturated count)."""
    values = host_current(net, x)
    _, _, eff = quantise_bias(values)
    return eff, int(bias_saturations(values, eff).sum())
