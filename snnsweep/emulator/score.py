"""Closed-loop scoring of trained spiking members on the fixed-point emulator, a population at once.

`score_members` converts every member to integers (convert.py), runs N episodes per member of
the real environment (one gymnasium env per member and episode, fixed seeds seed, seed+1, ...,
all stepped together) with every action computed by the integer engine (engine.py), then runs
the float models on the same seeds, and returns one plain, JSON-able dict per member: emulated
and float returns, retention, action agreement, spikes / synaptic operations / neuron updates per
inference, per-layer firing rates, and energy per inference ESTIMATED from energy.py's table.
`score_checkpoint` does the same for one member.

Batching: members that share an environment, sizes, T, timing, encoding and readout (the members
of a sweep's population; their weights and membranes differ) run as one engine with a member
axis ([P, episodes, N]) and one float module holding every member's network. Each member's
numbers are bit-identical to scoring it alone: the engine is exact integer arithmetic under any
batching, and the float operations that torch rounds differently for different batch shapes
(matmuls, tanh) run per member, on exactly the rows, in the order, that its lone run would use.

Timing: the engine runs in `chip` timing by default (one step of synaptic delay per layer, as the
chip and Lava do); `timing="reference"` runs a delay-free chip, which isolates the loss due to
quantisation from the loss due to the delay. The float model runs in the timing it was trained
with (`float_return_*`, the baseline of `retention`) and, when that differs, also in the engine's
timing (`float_same_timing_return_*`, the baseline of `retention_same_timing`).
"""
from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from snnsweep.agents.settings import readout_of
from snnsweep.emulator.checkpoint import check_shapes, infer_sizes
from snnsweep.emulator.convert import ChipNetwork, bias_saturations, convert, host_current, quantise_bias
from snnsweep.emulator.energy import ann_energy_pj, chip_energy_pj
from snnsweep.emulator.engine import TIMINGS, ChipEngine
from snnsweep.emulator.rollout import episodes_for, make_env, rollout
from snnsweep.envs.ids import CARTPOLE_SPECS, resolve_env_id
from snnsweep.errors import UserError
from snnsweep.params import ENCODINGS, PARAMETERS
from snnsweep.snn import Membrane, SpikingNetwork, encode, encoded_size
from snnsweep.snn.network import READOUTS

OBS_MAX_KEY = "obs_max"  # TD3 checkpoints carry the observation normaliser's max |obs| [1, obs_dim] here
PLACEHOLDER_MEMBRANE = Membrane(0.5, 0.5, 1.0)  # load_state_dict overwrites every alpha/beta/theta buffer


@dataclass(frozen=True)
class ScoreConfig:
    """What is needed to rebuild and run a member; built from the trial's stored parameters."""

    env_id: str
    sim_time: int
    timing: str = "reference"  # the timing the member was trained with
    readout: str = "leaky"  # leaky: DQN, action = argmax; integrate: TD3, action = tanh(mem) * max_action
    encoding: str = "one-neuron"
    sizes: tuple[int, ...] | None = None  # [in, H1, ..., out]; read off the checkpoint when absent

    @classmethod
    def for_trial(cls, algorithm: str, env_id: str, sim_time: int, timing: str, encoding: str) -> ScoreConfig:
        """A trial's config, from its parameters: the sweep worker passes its TrialPlan's, `snnsweep emulate`
        its stored row's (one copy of each, the row's columns); the readout is its algorithm's."""
        return cls.from_dict({"env_id": env_id, "sim_time": sim_time, "timing": timing, "encoding": encoding,
                              "readout": readout_of(algorithm)})

    @classmethod
    def from_dict(cls, config: dict[str, Any]) -> ScoreConfig:
        """From JSON (`snnsweep emulate --config`): env_id (or env), sim_time; timing, readout, encoding, sizes optional."""

        def pick(key: str, default: Any = None) -> Any:
            value = config.get(key)
            return default if value is None else value

        env = pick("env_id") or pick("env")
        if not env:
            raise UserError("emulator config needs 'env_id'")
        if pick("sim_time") is None:
            raise UserError("emulator config needs 'sim_time'")
        sizes = config.get("sizes")
        cfg = cls(
            env_id=_env_id(str(env)),
            sim_time=int(pick("sim_time")),
            timing=str(pick("timing", "reference")),
            readout=str(pick("readout", "leaky")),
            encoding=str(pick("encoding", "one-neuron")),
            sizes=tuple(int(s) for s in sizes) if sizes else None,
        )
        problem = PARAMETERS["sim_time"].violation(cfg.sim_time)  # sim_time must be >= 2 (T steps give T-1 updates)
        checks = [
            (problem is None, problem),
            (cfg.timing in TIMINGS, f"timing must be one of {', '.join(TIMINGS)}, got {cfg.timing!r}"),
            (cfg.readout in READOUTS, f"readout must be one of {', '.join(READOUTS)}, got {cfg.readout!r}"),
            (cfg.encoding in ENCODINGS, f"encoding must be one of {', '.join(ENCODINGS)}, got {cfg.encoding!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise UserError(f"emulator config: {message}")
        return cfg


def _env_id(name: str) -> str:
    """The gymnasium id of an environment an snnsweep agent trains on: a CartPole version (DQN), or a TD3
    environment by short name or id (snnsweep.envs.ids, the one table of them)."""
    if name in CARTPOLE_SPECS:
        return name
    try:
        return resolve_env_id(name)
    except UserError as exc:
        raise UserError(f"emulator config: {exc} (or {', '.join(CARTPOLE_SPECS)})") from None


@dataclass
class Member:
    """One validated member, converted to integers: everything a batch needs besides the others."""

    cfg: ScoreConfig
    sizes: list[int]
    state: dict[str, torch.Tensor]  # the network's entries ([1, ...] each), obs_max removed
    obs_scale: torch.Tensor | None  # [obs_dim] float32: TD3's max |obs|; None: raw observations
    chip: ChipNetwork
    max_action: torch.Tensor | None  # [act_dim] float64 (integrating readout); None: argmax actions

    @property
    def batch_key(self) -> tuple[Any, ...]:
        """Members with equal keys have equal tensor shapes and rollout rules: they share one batch."""
        return (self.cfg, tuple(self.sizes), self.obs_scale is None)


def prepare_member(state: dict[str, torch.Tensor], config: ScoreConfig | dict[str, Any]) -> Member:
    """Validate one member's checkpoint against its config and environment, and convert it (UserError if unfit)."""
    cfg = config if isinstance(config, ScoreConfig) else ScoreConfig.from_dict(config)
    net_state = {k: v for k, v in state.items() if k != OBS_MAX_KEY}
    obs_max = state.get(OBS_MAX_KEY)
    sizes = list(cfg.sizes) if cfg.sizes else infer_sizes(net_state)
    check_shapes(net_state, sizes)
    probe = make_env(cfg.env_id)
    obs_dim = int(np.prod(probe.observation_space.shape))
    action_space = probe.action_space
    probe.close()
    if encoded_size(obs_dim, cfg.encoding) != sizes[0]:
        raise UserError(f"{cfg.env_id} observations ({obs_dim}, {cfg.encoding}) do not fit the network input {sizes[0]}")
    max_action = None
    if cfg.readout == "leaky":
        if not isinstance(action_space, gym.spaces.Discrete) or action_space.n != sizes[-1]:
            raise UserError(f"a leaky (DQN) readout of {sizes[-1]} needs {sizes[-1]} discrete actions in {cfg.env_id}")
    else:
        if not isinstance(action_space, gym.spaces.Box) or action_space.shape[0] != sizes[-1]:
            raise UserError(f"an integrating (TD3) readout of {sizes[-1]} needs a {sizes[-1]}-d box action space")
        max_action = torch.as_tensor(action_space.high, dtype=torch.float64)
    scale = None
    if obs_max is not None:
        if obs_max.numel() != obs_dim:
            raise UserError(f"checkpoint {OBS_MAX_KEY} has {obs_max.numel()} entries, {cfg.env_id} observations {obs_dim}")
        scale = obs_max.reshape(-1).to(torch.float32).cpu()
    build_float_network(net_state, cfg, sizes)  # refuses entries a network of these sizes does not have
    return Member(cfg, sizes, net_state, scale, convert(net_state, sim_time=cfg.sim_time), max_action)


def build_float_network(state: dict[str, torch.Tensor], cfg: ScoreConfig, sizes: list[int]) -> SpikingNetwork:
    net = SpikingNetwork(sizes, [PLACEHOLDER_MEMBRANE], [0], cfg.sim_time, cfg.timing, cfg.readout)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise UserError(f"checkpoint does not fit the configured network: {str(exc).splitlines()[0]}") from None
    return net.eval()


class MemberNetworks(SpikingNetwork):
    """The float networks of P members in one module (SpikingNetwork's own forward).

    Its matmuls run member by member as batch-1 bmms over the member's live rows only (`rows`):
    bit for bit what the member's own P = 1 network computes on those rows. A [P, B] bmm would not
    be: torch rounds a matmul differently for different batch sizes and row counts.
    """

    def __init__(self, members: Sequence[Member], device: torch.device) -> None:
        first = members[0]
        super().__init__(first.sizes, [PLACEHOLDER_MEMBRANE] * len(members), [0] * len(members),
                         first.cfg.sim_time, first.cfg.timing, first.cfg.readout)
        self.load_state_dict({k: torch.cat([m.state[k] for m in members]) for k in first.state}, strict=True)
        self.to(device).eval()
        self.rows: list[int] = [0] * len(members)
        self._members, self._device = list(members), device
        self._subset: tuple[tuple[int, ...], MemberNetworks] | None = None

    def subset(self, index: Sequence[int]) -> MemberNetworks:
        """The networks of some members; the last one asked is kept (a rollout's live set only shrinks)."""
        key = tuple(index)
        if len(key) == self.num_members:
            return self
        if self._subset is None or self._subset[0] != key:
            self._subset = (key, MemberNetworks([self._members[i] for i in key], self._device))
        return self._subset[1]

    def _matmul(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        out = x.new_zeros(*x.shape[:-1], w.shape[-1])
        width = x.shape[1]
        for xm, wm, om, n in zip(x.split(1), w.split(1), out.split(1), self.rows):  # split: views in one call
            if n == width:
                torch.bmm(xm, wm, out=om)
            elif n:
                torch.bmm(xm[:, :n], wm, out=om[:, :n])
        return out


class LiveMembers:
    """The members with a live episode this step: policies compute on them only (finished members
    would be rows of zeros), then put their readouts back in place."""

    def __init__(self, rows: Sequence[int]) -> None:
        self.members = len(rows)
        self.index = [m for m, n in enumerate(rows) if n]
        self.rows = [rows[m] for m in self.index]
        self.every = len(self.index) == self.members

    def take(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.every else x[self.index]

    def put(self, sub: torch.Tensor) -> torch.Tensor:
        if self.every:
            return sub
        out = sub.new_zeros(self.members, *sub.shape[1:])
        out[self.index] = sub
        return out


def live_mask(rows: Sequence[int], width: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """[P, width] bool: row j of member m is one of its live episodes."""
    return torch.arange(width, device=device) < torch.as_tensor(list(rows), device=device).unsqueeze(1)


def per_member(values: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    """[P, W, ...] per-row counts -> [P] sums over the live rows (exact: integers)."""
    return (values.reshape(*mask.shape, -1).sum(-1) * mask).sum(-1).cpu().numpy()


class EmulatedPolicy:
    """Encoded observations [P, W, in] -> readouts [P, W, out] in float units, computed by the integer
    engine; counts spikes, synaptic operations and range overflows per member."""

    def __init__(self, members: Sequence[Member], timing: str, device: torch.device) -> None:
        P = len(members)
        self.chips = [m.chip for m in members]
        self.steps = members[0].cfg.sim_time - 1  # T simulation steps give T-1 updates, as in the float model
        self.timing = timing
        self.engine = ChipEngine.stacked([c.layers for c in self.chips], device=device)
        self._subset: tuple[tuple[int, ...], ChipEngine] | None = None  # the last live set's engine
        self.device = device
        self.readout_scale = torch.tensor([c.readout_scale for c in self.chips], dtype=torch.float64).view(P, 1, 1)
        self.neuron_updates = self.steps * sum(self.engine.widths)
        self.inferences = np.zeros(P, dtype=np.int64)
        self.layer_spikes = np.zeros((P, len(self.engine.widths) - 1))
        self.synaptic_ops = np.zeros(P)
        self.saturations = np.zeros((P, len(self.engine.widths)), dtype=np.int64)
        self.wraps = np.zeros((P, len(self.engine.widths)), dtype=np.int64)
        self.bias_saturations = np.zeros(P, dtype=np.int64)

    def _engine_of(self, index: list[int]) -> ChipEngine:
        if len(index) == len(self.chips):
            return self.engine
        if self._subset is None or self._subset[0] != tuple(index):
            self._subset = (tuple(index), self.engine.select(index))
        return self._subset[1]

    def __call__(self, x: torch.Tensor, rows: Sequence[int]) -> torch.Tensor:
        live = LiveMembers(rows)
        x = live.take(x).to(self.device)
        values = torch.zeros(*x.shape[:-1], self.engine.widths[0], dtype=torch.float64, device=self.device)
        for j, (m, n) in enumerate(zip(live.index, live.rows)):
            values[j, :n] = host_current(self.chips[m], x[j, :n])  # per member: the rows a lone run has
        _, _, bias = quantise_bias(values)
        v, rec = self._engine_of(live.index).run(self.steps, bias=bias, timing=self.timing)
        mask = live_mask(live.rows, x.shape[1], self.device)
        at = live.index
        self.inferences[at] += live.rows
        for li, counts in enumerate(rec.spike_counts):
            self.layer_spikes[at, li] += per_member(counts, mask)
        self.synaptic_ops[at] += per_member(rec.synaptic_ops, mask)
        for li in range(len(rec.saturations)):
            self.saturations[at, li] += per_member(rec.saturations[li], mask)
            self.wraps[at, li] += per_member(rec.wraps[li], mask)
        self.bias_saturations[at] += per_member(bias_saturations(values, bias), mask)
        return live.put(v.to(torch.float64).cpu() / self.readout_scale[at])


class FloatPolicy:
    """The members' float models as one policy in a given timing; counts hidden-layer spikes per member."""

    def __init__(self, net: MemberNetworks, timing: str) -> None:
        self.net, self.timing = net, timing
        P = net.num_members
        self.inferences = np.zeros(P, dtype=np.int64)
        self.layer_spikes = np.zeros((P, len(net.hidden_widths)))

    @torch.no_grad()
    def __call__(self, x: torch.Tensor, rows: Sequence[int]) -> torch.Tensor:
        live = LiveMembers(rows)
        net = self.net.subset(live.index)
        device = net.readout_alpha.device
        saved, net.timing, net.rows = net.timing, self.timing, live.rows
        try:
            mem, rec = net(live.take(x).to(device, torch.float32), record="counts")
        finally:
            net.timing = saved
        mask = live_mask(live.rows, x.shape[1], device)
        self.inferences[live.index] += live.rows
        for li, counts in enumerate(rec.counts):
            self.layer_spikes[live.index, li] += per_member(counts, mask)
        return live.put(mem.to(torch.float64).cpu())


class Actions:
    """Readouts [P, W, out] -> each member's actions for its live rows: argmax (DQN) or tanh(out) * max_action (TD3)."""

    def __init__(self, members: Sequence[Member]) -> None:
        self.max_action = [m.max_action for m in members]
        self.discrete = members[0].max_action is None

    def __call__(self, out: torch.Tensor, rows: Sequence[int]) -> list[np.ndarray]:
        if self.discrete:
            best = out.argmax(dim=-1).numpy()  # exact comparisons: batching cannot change them
            return [best[m, :n] for m, n in enumerate(rows)]
        # tanh per member on a tensor shaped as its lone run's: vectorised and scalar tanh can differ
        return [(torch.tanh(out[m, :n]) * self.max_action[m]).numpy().astype(np.float32) for m, n in enumerate(rows)]


def retention(emulated: float, reference: float) -> float | None:
    """emulated / float for positive returns; float / emulated when both are negative (costs, e.g.
    Pendulum), so 1 is always "as good" and smaller is worse; None when the signs differ or float is 0."""
    if reference > 0:
        return emulated / reference
    if reference < 0 and emulated < 0:
        return reference / emulated
    return None


def _stats(values: np.ndarray) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values))


def score_checkpoint(
    state: dict[str, torch.Tensor],
    config: ScoreConfig | dict[str, Any],
    episodes: int = 10,
    timing: str | None = None,
    seed: int = 0,
    device: torch.device | str | None = None,
) -> dict[str, Any]:
    """Score one trained spiking member closed-loop on the emulator; returns a plain dict (see module doc)."""
    return score_members([state], [config], episodes, timing, seed, device)[0]


def score_members(
    states: Sequence[dict[str, torch.Tensor]],
    configs: Sequence[ScoreConfig | dict[str, Any]],
    episodes: int = 10,
    timing: str | None = None,
    seed: int = 0,
    device: torch.device | str | None = None,
) -> list[dict[str, Any]]:
    """Score several members (one dict each, in order); members of one shape run as one batch."""
    if len(states) != len(configs):
        raise ValueError("one config per state")
    return score_prepared([prepare_member(s, c) for s, c in zip(states, configs)], episodes, timing, seed, device)


def score_prepared(
    members: Sequence[Member],
    episodes: int = 10,
    timing: str | None = None,
    seed: int = 0,
    device: torch.device | str | None = None,
) -> list[dict[str, Any]]:
    """Score prepared members (see `prepare_member`), batching those with equal `batch_key`.

    Runs with one torch thread: its tensors are small, and on a shared CPU extra threads made it
    about 50x slower (measured on the 2-core dev box under load).
    """
    engine_timing = timing or "chip"
    if engine_timing not in TIMINGS:
        raise UserError(f"timing must be one of {', '.join(TIMINGS)}, got {engine_timing!r}")
    if episodes < 1:
        raise UserError(f"episodes must be >= 1, got {episodes}")
    dev = torch.device(device) if device is not None else torch.device("cpu")
    groups: dict[tuple[Any, ...], list[int]] = {}
    for i, m in enumerate(members):
        groups.setdefault(m.batch_key, []).append(i)
    out: list[dict[str, Any] | None] = [None] * len(members)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for indices in groups.values():
            scores = _score_batch([members[i] for i in indices], episodes, engine_timing, seed, dev)
            for i, score in zip(indices, scores, strict=True):
                out[i] = score
    finally:
        torch.set_num_threads(threads)
    return out  # type: ignore[return-value]


def _score_batch(members: list[Member], episodes: int, engine_timing: str, seed: int, dev: torch.device) -> list[dict[str, Any]]:
    started = time.perf_counter()
    cfg = members[0].cfg
    scale = None if members[0].obs_scale is None else torch.stack([m.obs_scale for m in members]).unsqueeze(1)

    def preprocess(obs: torch.Tensor) -> torch.Tensor:  # obs [P, W, obs_dim]; scale [P, 1, obs_dim]
        return encode(obs / scale if scale is not None else obs, cfg.encoding)

    float_net = MemberNetworks(members, dev)
    emulated = EmulatedPolicy(members, engine_timing, dev)
    float_along = FloatPolicy(float_net, cfg.timing)  # asked along the emulated trajectory (not counted)
    actions = Actions(members)
    agreement: list[list[float]] = [[] for _ in members]  # per member, one value per inference, in step order

    def compare(x: torch.Tensor, out: torch.Tensor, rows: Sequence[int]) -> None:
        ref = float_along(x, rows)
        if actions.discrete:
            same = (out.argmax(-1) == ref.argmax(-1)).double()
            for m, n in enumerate(rows):
                agreement[m].extend(same[m, :n].tolist())
        else:
            for m, (a, b) in enumerate(zip(actions(out, rows), actions(ref, rows))):
                agreement[m].extend(np.abs(a - b).mean(axis=-1).tolist())

    P = len(members)
    envs = episodes_for(cfg.env_id, P, [seed + i for i in range(episodes)])
    try:
        emu_returns = rollout(envs, P, emulated, preprocess, actions, observe=compare)
        float_trained = FloatPolicy(float_net, cfg.timing)  # its counts: the float model's own rollout
        float_returns = rollout(envs, P, float_trained, preprocess, actions)
        same_returns = float_returns
        if engine_timing != cfg.timing:
            same_returns = rollout(envs, P, FloatPolicy(float_net, engine_timing), preprocess, actions)
    finally:
        envs.close()
    wall = time.perf_counter() - started
    common = {"episodes": episodes, "seed": seed, "timing": engine_timing, "wall_time_s": wall,
              "scored_together": len(members)}
    return [
        _summary(m, i, emulated, float_trained, agreement[i], emu_returns[i], float_returns[i], same_returns[i], common)
        for i, m in enumerate(members)
    ]


def _summary(member: Member, i: int, emulated: EmulatedPolicy, float_trained: FloatPolicy, agreement: list[float],
             emu_returns: np.ndarray, float_returns: np.ndarray, same_returns: np.ndarray,
             common: dict[str, Any]) -> dict[str, Any]:
    """Member i's dict, from its row of the batch's counters."""
    cfg, sizes, chip = member.cfg, member.sizes, member.chip
    engine_timing = common["timing"]
    n_inf = max(int(emulated.inferences[i]), 1)
    widths = sizes[1:-1]
    spikes_per_inf = float(emulated.layer_spikes[i].sum() / n_inf)
    synops_per_inf = float(emulated.synaptic_ops[i]) / n_inf
    updates_per_inf = float(emulated.neuron_updates)
    energy = chip_energy_pj(synops_per_inf, spikes_per_inf, updates_per_inf, host_macs=sizes[0] * sizes[1])
    ann_pj = ann_energy_pj(sizes)
    emu_mean, emu_std = _stats(emu_returns)
    flt_mean, flt_std = _stats(float_returns)
    same_mean, same_std = _stats(same_returns)
    notes = []
    if engine_timing == "chip" and cfg.sim_time - 1 < len(sizes) - 1:
        notes.append(f"chip timing: the readout is {len(sizes) - 1} updates from the input but T={cfg.sim_time} "
                     f"gives {cfg.sim_time - 1}, so it never receives a spike (output 0)")
    if emulated.wraps[i].any() or emulated.saturations[i].any() or emulated.bias_saturations[i]:
        notes.append("integer range exceeded: see current_wraps, voltage_saturations, bias_saturations")
    float_inferences = max(int(float_trained.inferences[i]), 1)
    result: dict[str, Any] = {
        "env_id": cfg.env_id,
        "episodes": common["episodes"],
        "seed": common["seed"],
        "timing": engine_timing,
        "trained_timing": cfg.timing,
        "sim_time": cfg.sim_time,
        "emulated_return_mean": emu_mean,
        "emulated_return_std": emu_std,
        "emulated_returns": emu_returns.tolist(),
        "float_return_mean": flt_mean,
        "float_return_std": flt_std,
        "float_returns": float_returns.tolist(),
        "float_same_timing_return_mean": same_mean,
        "float_same_timing_return_std": same_std,
        "retention": retention(emu_mean, flt_mean),
        "retention_same_timing": retention(emu_mean, same_mean),
        "action_agreement": float(np.mean(agreement)) if cfg.readout == "leaky" else None,
        "action_error": float(np.mean(agreement)) if cfg.readout == "integrate" else None,
        "inferences": int(emulated.inferences[i]),
        "spikes_per_inference": spikes_per_inf,
        "synaptic_ops_per_inference": synops_per_inf,
        "neuron_updates_per_inference": updates_per_inf,
        "firing_rates": [float(s / n_inf / (w * cfg.sim_time)) for s, w in zip(emulated.layer_spikes[i], widths)],
        "float_firing_rates": [
            float(s / float_inferences / (w * cfg.sim_time)) for s, w in zip(float_trained.layer_spikes[i], widths)
        ],
        "voltage_saturations": emulated.saturations[i].tolist(),
        "current_wraps": emulated.wraps[i].tolist(),
        "bias_saturations": int(emulated.bias_saturations[i]),
        "energy_estimate": True,
        "energy_chip_nj": energy["chip_pj"] / 1e3,
        "energy_host_input_nj": energy["host_input_pj"] / 1e3,
        "energy_total_nj": energy["total_pj"] / 1e3,
        "energy_synaptic_nj": energy["synaptic_pj"] / 1e3,
        "energy_neuron_nj": energy["neuron_pj"] / 1e3,
        "energy_ann_nj": ann_pj / 1e3,
        "energy_ratio_vs_ann": energy["total_pj"] / ann_pj if ann_pj else None,
        "quantisation": chip.report.as_dict(),
        "notes": notes,
        "wall_time_s": common["wall_time_s"],
        "scored_together": common["scored_together"],
    }
    return _finite(result)


def _finite(value: Any) -> Any:
    """NaN/inf -> None, so the dict is valid JSON (and SQL)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value
