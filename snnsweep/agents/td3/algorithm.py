"""TD3 (Fujimoto et al., 2018) with spiking or ANN actors and ANN critics: the networks and the arithmetic.

Read top to bottom like CleanRL's td3_continuous_action.py: the members and their membranes, the
networks (`PopulationActor`, `twin_critics`), the per-transition arithmetic
(`smoothed_target_actions`, `td3_targets`) and `load_actor`. `population.py` trains a population
of members with them (act, step, learn, evaluate; `train_population`).

Population layout: member i is (variant, membrane, seed). All critics are ONE PopulationMLP of
2P members (rows 0..P-1 are the members' first critics, rows P..2P-1 their second), so the
critic update is one batched product per layer whatever the variants. The actors are two
modules, because their shapes differ: a PopulationMLP over the `ann` members and one
SpikingNetwork over all `snn-*` members (uniform and randomised membranes share shapes).
Every member has its own environment, replay buffer, exploration/smoothing noise streams and
weights drawn from its own seed, and the loss is the sum of the members' losses, so a member's
trajectory does not depend on which other members share its population (a test checks it).

Differences from the published code (github mahmoudakl/dsrl) are listed in docs/TD3.md; we
follow Fujimoto et al. wherever they differ.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from snnsweep.agents import hardware
from snnsweep.agents.ann import PopulationMLP
from snnsweep.agents.settings import TD3Settings  # noqa: F401  (re-exported)
from snnsweep.envs.gym_population import resolve_env_id
from snnsweep.errors import UserError
from snnsweep.snn import Membrane, SpikingNetwork, encode, encoded_size

VARIANTS = ("ann", "snn-uniform", "snn-random")
MATMUL_DTYPES = {"float32": None, "bfloat16": torch.bfloat16}  # keys: settings.MATMUL_DTYPE_NAMES
RANDOM_SIGMA = 0.1  # the paper's randomised membranes: sigma = 0.1 mu
# "auto" compiles the losses when members x env steps reaches this. Measured on Hopper, population of 10
# (docs/BENCHMARKS.md): compiling took 10-11 s on an empty cache and saves 30-60 ms per population step
# (1.6x fp32, 2.4x bf16 over eager fp32), so it pays back within ~500 population steps; 10x margin here
AUTO_COMPILE_MEMBER_STEPS = 50_000

# The paper's Table 2: membrane parameters (alpha, beta, threshold) of the spiking actor per environment.
TABLE2_MEMBRANES = {
    "Ant-v5": (0.5, 0.5, 2.5),
    "HalfCheetah-v5": (0.3, 0.3, 0.8),
    "Hopper-v5": (0.5, 0.5, 2.0),
    "Pendulum-v1": (0.5, 0.5, 1.0),
}

# Independent random streams of one member, derived from its seed (never from its position).
STREAM_ACTOR, STREAM_CRITIC_1, STREAM_CRITIC_2, STREAM_REPLAY, STREAM_EXPLORE, STREAM_SMOOTH = range(6)


@dataclass(frozen=True)
class TD3Member:
    """One member: the actor variant, its membrane (None: the env's Table 2 default), its seed."""

    variant: str
    membrane: Membrane | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise UserError(f"unknown variant {self.variant!r}; expected one of {', '.join(VARIANTS)}")


def default_membrane(env_id: str, variant: str) -> Membrane | None:
    """Table 2's membrane for `env_id`; randomised (sigma 0.1) for snn-random; None for the ANN."""
    if variant == "ann":
        return None
    alpha, beta, threshold = TABLE2_MEMBRANES[resolve_env_id(env_id)]
    return Membrane(alpha, beta, threshold, RANDOM_SIGMA if variant == "snn-random" else 0.0)


def stream_seed(seed: int, stream: int) -> int:
    """A seed for one of a member's independent streams (weights, replay, noise, ...)."""
    return int(np.random.SeedSequence([int(seed), stream]).generate_state(1)[0])


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------


def resolved(settings: TD3Settings, device_type: str) -> TD3Settings:
    """The settings with `matmul_dtype = "auto"` replaced by what it trains with on `device_type`
    (hardware.fast_matmul_dtype): what a population records, and what its snapshots' fingerprint covers."""
    if settings.matmul_dtype != "auto":
        return settings
    return dataclasses.replace(settings, matmul_dtype=hardware.fast_matmul_dtype(device_type))


def matmul_dtype_of(settings: TD3Settings, device_type: str) -> torch.dtype | None:
    """The settings' matmul dtype on `device_type` ("auto" resolved: hardware.fast_matmul_dtype); None: float32."""
    return MATMUL_DTYPES[resolved(settings, device_type).matmul_dtype]


def spiking_actor_dtype(settings: TD3Settings, device_type: str) -> torch.dtype | None:
    """The spiking actors' matmul dtype: None (float32) where the native actor is asked for on a CPU, whose
    products with binary spikes are sums of weight rows, with no dense product for bf16 to speed up; so
    `matmul_dtype = "bfloat16"` there makes the critics' (and ANN actors') products bf16 and leaves the
    spiking actor exact. Elsewhere (the torch actor, a GPU) the settings' dtype."""
    if settings.native_actor and device_type == "cpu":
        return None
    return matmul_dtype_of(settings, device_type)


class PopulationActor(nn.Module):
    """The actors of all members: ANN members in one PopulationMLP, spiking members in one SpikingNetwork.

    forward(obs [P, B, obs_dim] raw, obs_max [P, obs_dim]) -> actions [P, B, act_dim] in
    [-max_action, max_action]. The spiking actor sees obs / obs_max (the paper's normalisation),
    two-neuron encoded, injected as current; its readout integrates (alpha 0, beta 1) and the
    action is tanh(mem) * max_action. The ANN actor sees raw observations (as Fujimoto's does).
    """

    def __init__(
        self,
        members: Sequence[TD3Member],
        membranes: Sequence[Membrane | None],
        obs_dim: int,
        act_dim: int,
        max_action: float,
        settings: TD3Settings,
        device_type: str = "cpu",
    ) -> None:
        super().__init__()
        dtype = matmul_dtype_of(settings, device_type)
        self.max_action = max_action
        self.encoding = settings.encoding
        self.ann_rows = [i for i, m in enumerate(members) if m.variant == "ann"]
        self.snn_rows = [i for i, m in enumerate(members) if m.variant != "ann"]
        seeds = [stream_seed(m.seed, STREAM_ACTOR) for m in members]
        hidden = list(settings.hidden)
        self.ann = (
            PopulationMLP([obs_dim, *hidden, act_dim], [seeds[i] for i in self.ann_rows], "tanh", dtype)
            if self.ann_rows else None
        )
        self.snn = (
            SpikingNetwork(
                [encoded_size(obs_dim, settings.encoding), *hidden, act_dim],
                [membranes[i] for i in self.snn_rows],
                [seeds[i] for i in self.snn_rows],
                settings.sim_time,
                timing=settings.timing,
                readout=settings.readout,
                weight_scale=settings.weight_scale,
                matmul_dtype=spiking_actor_dtype(settings, device_type),
            )
            if self.snn_rows else None
        )
        # rows of cat([ann out, snn out]) back in member order
        order = self.ann_rows + self.snn_rows
        self.register_buffer("inverse", torch.as_tensor(np.argsort(order), dtype=torch.long), persistent=False)
        self.register_buffer("ann_index", torch.as_tensor(self.ann_rows, dtype=torch.long), persistent=False)
        self.register_buffer("snn_index", torch.as_tensor(self.snn_rows, dtype=torch.long), persistent=False)

    def forward(self, obs: torch.Tensor, obs_max: torch.Tensor, record: str | None = None,
                snn_readout: Callable[[torch.Tensor], torch.Tensor] | None = None):
        """`snn_readout(x)`, if given, computes the spiking members' readout membranes from their encoded
        input x [P_snn, B, in] instead of `self.snn` (the native backend: `snnsweep.agents.td3.native`)."""
        outs = []
        spikes = None
        if self.ann is not None:
            outs.append(self.ann(obs[self.ann_index]) * self.max_action)
        if self.snn is not None:
            rows = self.snn_index
            x = encode(obs[rows] / obs_max[rows].unsqueeze(1), self.encoding)
            if snn_readout is None:
                mem, spikes = self.snn(x, record=record)
            else:
                mem = snn_readout(x)
            outs.append(torch.tanh(mem) * self.max_action)
        action = outs[0] if len(outs) == 1 else torch.cat(outs)[self.inverse]
        return action, spikes


def twin_critics(members: Sequence[TD3Member], obs_dim: int, act_dim: int, settings: TD3Settings,
                 device_type: str = "cpu") -> PopulationMLP:
    """2P critics in one PopulationMLP: row i is member i's Q1, row P + i its Q2."""
    seeds = [stream_seed(m.seed, STREAM_CRITIC_1) for m in members] + [
        stream_seed(m.seed, STREAM_CRITIC_2) for m in members
    ]
    return PopulationMLP([obs_dim + act_dim, *settings.hidden, 1], seeds, None, matmul_dtype_of(settings, device_type))


# ---------------------------------------------------------------------------------------------
# TD3 arithmetic on transitions
# ---------------------------------------------------------------------------------------------


def smoothed_target_actions(
    target_actions: torch.Tensor, noise: torch.Tensor, settings: TD3Settings, max_action: float
) -> torch.Tensor:
    """Target policy smoothing: a' = clip(mu'(s') + clip(0.2 N(0,1), -0.5, 0.5) x max_action, bounds).

    `noise` is standard normal with the actions' shape: one draw per action dimension per sample.
    """
    eps = (noise * settings.policy_noise).clamp(-settings.noise_clip, settings.noise_clip) * max_action
    return (target_actions + eps).clamp(-max_action, max_action)


def td3_targets(
    reward: torch.Tensor, terminated: torch.Tensor, q1_next: torch.Tensor, q2_next: torch.Tensor, gamma: float
) -> torch.Tensor:
    """y = r + gamma (1 - terminated) min(Q1', Q2'). Truncated transitions have terminated = 0: they bootstrap."""
    return reward + gamma * (1.0 - terminated) * torch.minimum(q1_next, q2_next)


def load_actor(
    state: dict[str, torch.Tensor], settings: TD3Settings, variant: str, membrane: Membrane | None = None
) -> tuple[nn.Module, torch.Tensor]:
    """A checkpoint (see `TD3Population.actor_checkpoint`) as a P = 1 network plus its obs_max [1, obs_dim].

    The network's output is the raw actor output: tanh-ed for the ANN, the readout membrane
    (action = tanh(mem) * max_action) for the spiking actor, whose input is encode(obs / obs_max).
    """
    state = dict(state)
    obs_max = state.pop("obs_max")
    obs_dim = obs_max.shape[-1]
    act_dim = state[f"weights.{len(settings.hidden)}"].shape[-1]
    dtype = matmul_dtype_of(settings, "cpu")
    if variant == "ann":
        net: nn.Module = PopulationMLP([obs_dim, *settings.hidden, act_dim], [0], "tanh", dtype)
    else:
        membrane = membrane or default_membrane(settings.env, variant)
        net = SpikingNetwork([encoded_size(obs_dim, settings.encoding), *settings.hidden, act_dim], [membrane], [0],
                             settings.sim_time, timing=settings.timing, readout=settings.readout,
                             weight_scale=settings.weight_scale, matmul_dtype=spiking_actor_dtype(settings, "cpu"))
    net.load_state_dict(state)
    return net, obs_max


