"""Integer LIF and Dense arithmetic of a Loihi-style chip, batched over many inferences at once.

This module owns the fixed-point arithmetic of docs/EMULATOR.md ("The arithmetic"), which is what
Lava 0.10.0's bit-accurate models compute (`PyLifModelBitAcc`, `PyDenseModelBitAcc`, tag
"fixed_pt"); tests/emulator/test_emulator_lava.py checks it against vectors recorded with Lava. Two
generalisations of Lava's LIF: du, dv and vth are per-neuron vectors (randomised networks), and a
leading batch axis B runs many independent inferences (episodes) in lockstep.

All state is int64 torch tensors on the device the engine is given. The Dense accumulation runs
as a float matmul of 0/1 spikes with integer weights, which is exact while every partial sum stays
below 2**24 (float32; fan-in < 65536) or 2**53 (float64, used off-CPU so that TF32 cannot touch it).
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from snnsweep.params import TIMINGS  # the float model's modes: the engine runs both

# Bit widths and alignments of the Loihi neuron core (Lava's AbstractPyLifModelFixed).
UV_HALF = 2**23  # u and v are 24-bit: current wraps into (-2**23, 2**23], voltage saturates
V_LIMIT = 2**23 - 1
DECAY_SHIFT = 12  # decays are 12-bit fractions of 4096
DECAY_UNITY = 2**DECAY_SHIFT
ACT_SHIFT = 6  # synaptic input is MSB-aligned by 6 bits
VTH_SHIFT = 6  # threshold mantissa is MSB-aligned by 6 bits
VTH_MAX = 2**17 - 1  # 17-bit unsigned threshold mantissa
BIAS_MANT_MIN, BIAS_MANT_MAX = -(2**12), 2**12 - 1  # 13-bit signed bias mantissa
BIAS_EXP_MAX = 7  # 3-bit unsigned bias exponent
DU_RANGE = (-1, 4095)  # du + 1 (Loihi's 1-bit offset register) spans 0 .. 4096
DV_RANGE = (0, 4096)
INT32_SPAN = 2**32


def lava_weights(weights: np.ndarray, num_weight_bits: int = 8) -> np.ndarray:
    """Lava's Dense weight preparation: truncate to int, clip by sign mode, drop low bits.

    Sign mode: all >= 0 excitatory, all <= 0 inhibitory, else mixed. Mixed weights clip to
    [-256, 255] and lose 1 more low bit (so they are even); inhibitory ones are negated,
    clipped to [0, 255] and negated back.
    """
    w = np.asarray(weights)
    mixed = not (w.min() >= 0 or w.max() <= 0)
    inhibitory = (not mixed) and w.min() < 0
    w = w.astype(np.int64)  # truncation toward zero, as astype(np.int32) in Lava
    if inhibitory:
        w = -w
    w = np.clip(w, -256 if mixed else 0, 255)
    k = 8 - num_weight_bits + int(mixed)
    w = (w >> k) << k
    return -w if inhibitory else w


def effective_bias(mant: np.ndarray | torch.Tensor, exp: np.ndarray | torch.Tensor):
    """bias_mant << bias_exp (exponent >= 0), bias_mant >> -bias_exp otherwise (floor)."""
    if isinstance(mant, torch.Tensor):
        exp = torch.as_tensor(exp, device=mant.device, dtype=torch.int64)
        m = mant.to(torch.int64)
        return torch.where(exp >= 0, m << exp.clamp(min=0), m >> (-exp).clamp(min=0))
    m = np.asarray(mant, dtype=np.int64)
    e = np.asarray(exp, dtype=np.int64)
    return np.where(e >= 0, m << np.maximum(e, 0), m >> np.maximum(-e, 0))


@dataclass
class ChipLayer:
    """One LIF population and the Dense that feeds it.

    weights: [in, out] integer mantissas exactly as the chip holds them (already prepared; see
    `lava_weights`), or None for a population driven by its bias alone (the first layer).
    """

    du: np.ndarray  # [out] int, current decay (factor (4095 - du) / 4096)
    dv: np.ndarray  # [out] int, voltage decay (factor (4096 - dv) / 4096)
    vth: np.ndarray | None  # [out] int threshold mantissa (effective vth << 6); None: never spikes (readout)
    weights: np.ndarray | None = None
    weight_exp: int = 0
    bias: np.ndarray | None = None  # [out] static effective bias (mant << exp); None: zero

    @property
    def width(self) -> int:
        return int(np.asarray(self.du).shape[-1])

    def check(self) -> None:
        du, dv = np.asarray(self.du), np.asarray(self.dv)
        if du.min() < DU_RANGE[0] or du.max() > DU_RANGE[1]:
            raise ValueError(f"du outside {DU_RANGE}: {du.min()}..{du.max()}")
        if dv.min() < DV_RANGE[0] or dv.max() > DV_RANGE[1]:
            raise ValueError(f"dv outside {DV_RANGE}: {dv.min()}..{dv.max()}")
        if self.vth is not None and (np.min(self.vth) < 0 or np.max(self.vth) > VTH_MAX):
            raise ValueError(f"vth outside [0, {VTH_MAX}]")
        if self.weights is not None and self.weights.shape[1] != self.width:
            raise ValueError(f"weights {self.weights.shape} do not feed {self.width} neurons")


@dataclass
class ChipRecord:
    """What one batched run did, per inference (batch row). `lead` is the run's leading shape:
    (B,) for one network, (P, B) for P stacked networks (`ChipEngine.stacked`)."""

    spike_counts: list[torch.Tensor]  # per spiking layer [*lead, N]: spikes of each neuron over all steps
    synaptic_ops: torch.Tensor  # [*lead]: synapse updates (each spike x its non-zero outgoing weights)
    neuron_updates: int  # per inference: neurons x steps (all layers, readout included)
    steps: int
    saturations: list[torch.Tensor]  # per layer [*lead]: voltage updates clipped at +-(2**23 - 1)
    wraps: list[torch.Tensor]  # per layer [*lead]: current updates that wrapped around
    raster: list[torch.Tensor] | None = None  # per spiking layer [steps, *lead, N] bool
    trace: list[dict[str, torch.Tensor]] | None = None  # per layer {"u","v","s"}: [steps, *lead, N]

    def spikes(self) -> torch.Tensor:
        """[*lead]: spikes of all layers over all steps."""
        return sum(c.sum(dim=-1) for c in self.spike_counts)


@dataclass
class _DeviceLayer:
    """One layer position on the device; with a member axis every per-neuron vector is [P, 1, N]."""

    cu: torch.Tensor  # [N] 4096 - (du + 1)
    cv: torch.Tensor  # [N] 4096 - dv
    vth_e: torch.Tensor | None  # [N] vth << 6
    bias: torch.Tensor | None
    weights: torch.Tensor | None  # [in, out] ([P, in, out]) float (exact integers)
    weight_exp: int | torch.Tensor  # an int, or [P, 1, 1] when the stacked members' exponents differ
    wrap32: bool  # activations can leave int32 (Lava holds them in int32): emulate its wrap
    input_bound: int  # largest |a << 6| one step's synaptic input can have (0: no Dense feeds this layer)
    cu_max: int  # largest current / voltage decay factor (of 4096) and |static bias|: with input_bound
    cv_max: int  # they bound |u| and |v|, so a run can skip wrap and saturation checks that cannot fire
    bias_bound: int
    fanout: torch.Tensor | None = None  # [out] int64: non-zero weights leaving each neuron of THIS layer


def _wrap_int32(x: torch.Tensor) -> torch.Tensor:
    return torch.remainder(x + 2**31, INT32_SPAN) - 2**31


class ChipEngine:
    """Runs a chain of LIF populations on integer state; layer 0 may take external spikes or a bias.

    `ChipEngine(layers)` runs one network on a batch [B, N]; `ChipEngine.stacked(networks)` runs P
    networks of the same widths (their own weights, exponents, decays, thresholds) on [P, B, N].
    Every operation is exact integer arithmetic, so a stacked member computes bit for bit what it
    computes alone.
    """

    def __init__(self, layers: list[ChipLayer], device: torch.device | str | None = None, compile: bool = False) -> None:
        """compile=True fuses each LIF update with torch.compile, after ~15 s of compilation per
        process. Whether it pays depends on the processor: on the AVX2 benchmark machine it does not
        (0.6-0.9x at batches 1-256, docs/BENCHMARKS.md), so scoring leaves it off."""
        self._setup([layers], False, device, compile)

    @classmethod
    def stacked(
        cls, networks: list[list[ChipLayer]], device: torch.device | str | None = None, compile: bool = False
    ) -> ChipEngine:
        """One engine for P networks with identical layer widths; `run` takes and returns a member axis first."""
        engine = cls.__new__(cls)
        engine._setup(networks, True, device, compile)
        return engine

    def _setup(self, networks: list[list[ChipLayer]], member_axis: bool, device, compile: bool) -> None:
        if not networks or not networks[0]:
            raise ValueError("a chip network needs at least one layer")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.float_dtype = torch.float32 if self.device.type == "cpu" else torch.float64
        self.members = len(networks) if member_axis else None
        self.widths = [layer.width for layer in networks[0]]
        if any([layer.width for layer in net] != self.widths for net in networks):
            raise ValueError("stacked networks must have the same layer widths")
        self._lif_fn = torch.compile(lif_step, dynamic=True) if compile else lif_step
        self.layers: list[_DeviceLayer] = []
        for li in range(len(self.widths)):
            position = [net[li] for net in networks]
            for layer in position:
                layer.check()
                if li > 0 and layer.weights is None:
                    raise ValueError(f"layer {li} has no incoming weights")
                if li > 0 and layer.weights.shape[0] != self.widths[li - 1]:
                    raise ValueError(f"layer {li} weights {layer.weights.shape} do not match layer {li - 1}")
            self.layers.append(self._to_device(position))
        for li in range(len(self.widths) - 1):
            fanout = [(np.asarray(net[li + 1].weights) != 0).sum(axis=1) for net in networks]
            self.layers[li].fanout = self._per_neuron(fanout)

    def select(self, members: list[int]) -> ChipEngine:
        """The stacked engine of some of its members, in the given order (same integers, fewer rows)."""
        if self.members is None:
            raise ValueError("select needs a stacked engine")
        index = torch.as_tensor(members, dtype=torch.long, device=self.device)

        def pick(value):
            return value.index_select(0, index) if isinstance(value, torch.Tensor) else value

        sub = copy.copy(self)
        sub.members = len(members)
        sub.layers = [dataclasses.replace(layer, **{f.name: pick(getattr(layer, f.name)) for f in dataclasses.fields(layer)})
                      for layer in self.layers]
        return sub

    def _per_neuron(self, values: list) -> torch.Tensor:
        """One [N] vector per member -> [N] (one network) or [P, 1, N] (stacked), int64 on the device."""
        t = torch.as_tensor(np.stack([np.asarray(v, dtype=np.int64) for v in values]), device=self.device)
        return t[0] if self.members is None else t.unsqueeze(1)

    def _to_device(self, position: list[ChipLayer]) -> _DeviceLayer:
        width = position[0].width

        def ints(get):
            return self._per_neuron([np.broadcast_to(np.asarray(get(layer), dtype=np.int64), (width,)) for layer in position])

        if len({layer.vth is None for layer in position}) > 1:
            raise ValueError("stacked networks disagree on which layers spike")
        weights, wrap32, input_bound = None, False, 0
        if position[0].weights is not None:
            limit = 2**24 if self.float_dtype == torch.float32 else 2**53
            mats = []
            for layer in position:
                w = np.asarray(layer.weights, dtype=np.int64)
                col = np.abs(w).sum(axis=0).max(initial=0)
                if col >= limit:
                    raise ValueError("fan-in too large for an exact float accumulation")
                bound = col << layer.weight_exp if layer.weight_exp > 0 else col >> -layer.weight_exp
                wrap32 = wrap32 or (bound << ACT_SHIFT) + UV_HALF >= 2**31  # wrapping is the identity where it cannot happen
                input_bound = max(input_bound, int(bound) << ACT_SHIFT)
                mats.append(w)
            weights = torch.as_tensor(np.stack(mats), dtype=self.float_dtype, device=self.device)
            weights = weights[0] if self.members is None else weights
        exps = {int(layer.weight_exp) for layer in position}
        weight_exp: int | torch.Tensor = exps.pop() if len(exps) == 1 else torch.as_tensor(
            [int(layer.weight_exp) for layer in position], device=self.device).view(-1, 1, 1)
        has_bias = any(layer.bias is not None for layer in position)
        cu = DECAY_UNITY - (ints(lambda layer: layer.du) + 1)
        cv = DECAY_UNITY - ints(lambda layer: layer.dv)
        bias = ints(lambda layer: 0 if layer.bias is None else layer.bias) if has_bias else None
        return _DeviceLayer(
            cu=cu,
            cv=cv,
            vth_e=None if position[0].vth is None else ints(lambda layer: layer.vth) << VTH_SHIFT,
            bias=bias,
            weights=weights,
            weight_exp=weight_exp,
            wrap32=bool(wrap32),
            input_bound=2**31 if wrap32 else input_bound,
            cu_max=int(cu.max()),
            cv_max=int(cv.max()),
            bias_bound=0 if bias is None else int(bias.abs().max()),
        )

    def _dense(self, layer: _DeviceLayer, spikes: torch.Tensor) -> torch.Tensor:
        """Dense output [*lead, out] int64 for 0/1 spikes [*lead, in]: floor shift of the integer sum."""
        acc = torch.matmul(spikes.to(self.float_dtype), layer.weights).to(torch.int64)  # exact integers: no rounding
        e = layer.weight_exp
        if isinstance(e, torch.Tensor):
            out = effective_bias(acc, e)  # the same signed shift, per member
        else:
            out = acc << e if e > 0 else (acc >> -e if e < 0 else acc)
        return _wrap_int32(out) if layer.wrap32 else out

    def _checks(self, steps: int, bias: torch.Tensor | None) -> list[tuple[bool, bool]]:
        """Per layer, over a run of `steps` from zero state: can the current wrap, can the voltage
        saturate? Bounds: |u_t| <= input_bound * sum_k (cu/4096)^k, |v_t| <= (|u| + |bias|) * sum_k (cv/4096)^k
        (the decays truncate toward zero, so they only shrink); a 1e-6 margin covers the float sums."""
        extra = int(bias.abs().max()) if bias is not None and bias.numel() else 0
        checks = []
        for li, layer in enumerate(self.layers):
            u_max = min(layer.input_bound * _growth(layer.cu_max, steps), UV_HALF)
            b_max = layer.bias_bound + (extra if li == 0 else 0)
            v_max = (u_max + b_max) * _growth(layer.cv_max, steps)
            checks.append((layer.input_bound * _growth(layer.cu_max, steps) * (1 + 1e-6) >= UV_HALF,
                           v_max * (1 + 1e-6) >= V_LIMIT))
        return checks

    def _lead(self, bias: torch.Tensor | None, inputs: torch.Tensor | None, batch: int | None) -> tuple[int, ...]:
        if batch is not None:
            lead: tuple[int, ...] = (batch,) if self.members is None else (self.members, batch)
        elif bias is not None:
            lead = tuple(bias.shape[:-1])
        elif inputs is not None:
            lead = tuple(inputs.shape[1:-1])
        else:
            lead = (1,) if self.members is None else (self.members, 1)
        expected = 1 if self.members is None else 2
        if len(lead) != expected or (self.members is not None and lead[0] != self.members):
            want = "[B, N]" if self.members is None else f"[{self.members}, B, N] (a member axis first)"
            raise ValueError(f"inputs of shape {lead + ('N',)} do not fit this engine: expected {want}")
        return lead

    def run(
        self,
        steps: int,
        bias: torch.Tensor | None = None,
        inputs: torch.Tensor | None = None,
        timing: str = "chip",
        record: str | None = None,
        batch: int | None = None,
    ) -> tuple[torch.Tensor, ChipRecord]:
        """Simulate `steps` time steps from zero state; returns (v of the last layer [B, N], record).
        A stacked engine takes and returns every tensor with the member axis first ([P, B, N]).

        bias: [B, N0] effective bias added to layer 0 (the weighted observation), int64.
        inputs: [steps, B, n_in] 0/1 spikes into layer 0's Dense (tests; the emulator uses bias).
        timing: "chip" (a Dense output reaches its LIF one step later, as in Lava) or "reference"
        (it reaches it in the same step: a chip without synaptic delay, matching the float model's
        reference timing). record: None, "raster" (spikes per step) or "trace" (u, v, s per step).
        """
        if timing not in TIMINGS:
            raise ValueError(f"unknown timing {timing!r}; expected one of {', '.join(TIMINGS)}")
        if record not in (None, "raster", "trace"):
            raise ValueError(f"unknown recording {record!r}")
        lead = self._lead(bias, inputs, batch)
        dev = self.device
        first = self.layers[0]
        if inputs is not None and first.weights is None:
            raise ValueError("layer 0 has no input weights")
        if bias is not None:
            bias = bias.to(device=dev, dtype=torch.int64)
        n_layers = len(self.layers)
        zeros = [torch.zeros(*lead, n, dtype=torch.int64, device=dev) for n in self.widths]
        u, v = list(zeros), [z.clone() for z in zeros]
        buffers = [z.clone() for z in zeros]  # Dense outputs waiting for the next step (chip timing)
        spiking = [i for i, layer in enumerate(self.layers) if layer.vth_e is not None]
        counts = {i: torch.zeros(*lead, self.widths[i], dtype=torch.int64, device=dev) for i in spiking}
        sats = [torch.zeros(lead, dtype=torch.int64, device=dev) for _ in self.layers]
        wraps = [torch.zeros(lead, dtype=torch.int64, device=dev) for _ in self.layers]
        raster = {i: [] for i in spiking} if record else None
        trace = [{"u": [], "v": [], "s": []} for _ in self.layers] if record == "trace" else None
        chip = timing == "chip"
        checks = self._checks(steps, bias)
        for t in range(steps):
            prev_spikes: torch.Tensor | None = None
            new_buffers: list[torch.Tensor | None] = [None] * n_layers
            for li, layer in enumerate(self.layers):
                # synaptic input of this step
                if li == 0:
                    if inputs is None:
                        a = None
                    elif chip:
                        a = buffers[0]
                        new_buffers[0] = self._dense(layer, inputs[t].to(dev))
                    else:
                        a = self._dense(layer, inputs[t].to(dev))
                elif chip:
                    a = buffers[li]
                else:
                    a = self._dense(layer, prev_spikes)
                extra_bias = bias if li == 0 else None
                may_wrap, may_saturate = checks[li]
                u[li], v[li], s, sat, wrapped = self._lif_fn(u[li], v[li], a, layer.bias, extra_bias, layer.cu, layer.cv,
                                                             layer.vth_e, layer.wrap32, may_wrap, may_saturate)
                if sat is not None:
                    sats[li] += sat
                if wrapped is not None:
                    wraps[li] += wrapped
                if s is not None:
                    counts[li] += s
                    if raster is not None:
                        raster[li].append(s.bool())
                if trace is not None:
                    trace[li]["u"].append(u[li].clone())
                    trace[li]["v"].append(v[li].clone())
                    trace[li]["s"].append(s if s is not None else torch.zeros_like(u[li]))
                if chip and li + 1 < n_layers:
                    new_buffers[li + 1] = self._dense(self.layers[li + 1], s)
                prev_spikes = s
            if chip:
                buffers = [nb if nb is not None else buffers[i] for i, nb in enumerate(new_buffers)]
        synops = torch.zeros(lead, dtype=torch.int64, device=dev)
        for li in spiking:
            if li + 1 < n_layers:
                synops = synops + (counts[li] * self.layers[li].fanout).sum(dim=-1)
        rec = ChipRecord(
            spike_counts=[counts[i] for i in spiking],
            synaptic_ops=synops,
            neuron_updates=steps * sum(self.widths),
            steps=steps,
            saturations=sats,
            wraps=wraps,
            raster=[torch.stack(raster[i]) if raster[i] else torch.zeros(0, *lead, self.widths[i], dtype=torch.bool, device=dev)
                    for i in spiking] if raster is not None else None,
            trace=[{k: torch.stack(x) for k, x in tr.items()} for tr in trace] if trace is not None else None,
        )
        return v[-1], rec


def _growth(factor: int, steps: int) -> float:
    """sum_{k < steps} (factor / 4096)^k: how far a per-step input can pile up under this decay."""
    r = factor / DECAY_UNITY
    return float(steps) if r >= 1 else (1 - r**steps) / (1 - r)


def lif_step(u, v, a, bias, extra_bias, cu, cv, vth_e, wrap32: bool, may_wrap: bool = True, may_saturate: bool = True):
    """One LIF update in the spec's order -> (u, v, spikes or None, saturations [*lead], wraps [*lead]).

    A pure tensor function, so that `torch.compile` can fuse it (ChipEngine(compile=True)). A wrap
    or saturation check that cannot fire (`may_wrap` / `may_saturate` False, from the run's bounds)
    is skipped and its count is None. The reset multiplies by the negated spike mask: torch.where
    and masked_fill were ~10x slower than a multiply on large random masks.
    """
    u = torch.div(u * cu, DECAY_UNITY, rounding_mode="trunc")  # decay rounds toward zero
    if a is not None:
        u = u + (a << ACT_SHIFT)
        if wrap32:
            u = _wrap_int32(u)
    wrapped = None
    if may_wrap:
        over = u > UV_HALF
        under = u <= -UV_HALF
        u = u + under * (2 * UV_HALF) - over * (2 * UV_HALF)  # 24-bit wrap, once each way
        wrapped = (over | under).sum(dim=-1)
    v = torch.div(v * cv, DECAY_UNITY, rounding_mode="trunc") + u
    if bias is not None:
        v = v + bias
    if extra_bias is not None:
        v = v + extra_bias
    saturated = None
    if may_saturate:
        clipped = v.clamp(-V_LIMIT, V_LIMIT)
        saturated = (clipped != v).sum(dim=-1)
        v = clipped
    if vth_e is None:
        return u, v, None, saturated, wrapped
    s = v > vth_e
    return u, v * ~s, s.to(torch.int64), saturated, wrapped
