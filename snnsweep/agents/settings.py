"""The agents' settings dataclasses, without torch: a spec's [agent] section is validated against them
(snnsweep.spec) before anything is trained, and the agents (snnsweep.agents.dqn, snnsweep.agents.td3)
import them from here. Every number is checked against snnsweep.params.AGENT, the one range table.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from snnsweep import params
from snnsweep.agents import compiling
from snnsweep.envs.ids import CARTPOLE_SPECS, resolve_env_id
from snnsweep.errors import UserError

NETWORKS = ("snn", "ann")
MATMUL_DTYPE_NAMES = ("float32", "bfloat16")  # the agents map them to torch dtypes (MATMUL_DTYPES)
# members per compiled update call: a chunk's LIF state stays near the 2 MB L2 (at T = 10 on a 2-core
# Xeon: 1.55x the update, 1.35x the training loop, against the whole population in one call), and every call has the same shape,
# so members leaving never recompile
MEMBER_CHUNK = 16


@dataclass
class DQNSettings:
    """Everything shared by the members of one population; defaults are the paper's CartPole setup."""

    readout: ClassVar[str] = "leaky"  # the Q-values are the output layer's membrane (snnsweep.snn.READOUTS)
    env_id: str = "CartPole-v0"  # the paper's grid environment (200 steps, threshold 195)
    episodes: int = 1000  # paper: every grid point trains for 1,000 episodes
    network: str = "snn"  # "snn" (spiking Q-network) or "ann" (ReLU MLP baseline)
    hidden: tuple[int, ...] = (64, 64)  # paper: layers [obs', 64, 64, 2]
    sim_time: int = 3  # published notebook's simulation time (the grid varies it)
    encoding: str = "one-neuron"  # current injection of the raw observation; "two-neuron" splits signs
    timing: str = "reference"  # the published arithmetic; "chip" adds the per-layer synaptic delay
    weight_scale: float = 1.0  # paper: W ~ N(0, (1/sqrt(fan_in))^2)
    batch_size: int = 128  # paper
    gamma: float = 0.999  # paper's discount factor
    eps_start: float = 1.0  # paper
    eps_end: float = 0.05  # paper
    eps_decay: float = 0.999  # paper: multiplied in after every environment step
    learn_every: int = 4  # paper: one update every 4 environment steps
    target_every: int = 100  # paper: hard copy of the online network every 100 steps
    lr: float = 1e-3  # paper: Adam, learning rate 1e-3
    replay_size: int = 40_000  # paper: replay memory of 4 * 10^4 transitions
    truncation_as_terminal: bool = False  # published code: True (no bootstrap through the time limit)
    fixed_start: bool = False  # published code: True (env.reset(seed) before every episode: one start state)
    matmul_dtype: str = "float32"  # "bfloat16": bf16 matmuls, fp32 state and master weights
    compile: bool | str = "auto"  # torch.compile the update: true, false, or "auto" (where training outlasts compiling)
    member_chunk: int = MEMBER_CHUNK  # members per update call (0: the whole population at once)
    # the native kernels wherever they apply (snnsweep.agents.dqn.backends.choose_backends): the update
    # and action selection of CPU float32 spiking networks (nothing to compile), CartPole's step of
    # every CPU population; false, or where they cannot build: the torch backend (compiled per `compile`)
    native_update: bool = True

    def validate(self) -> None:
        """Raise ValueError naming the first bad field; every number against snnsweep.params.AGENT["dqn"]."""
        checks = [
            (self.env_id in CARTPOLE_SPECS, f"env_id must be one of {', '.join(CARTPOLE_SPECS)}, got {self.env_id!r}"),
            (self.network in NETWORKS, f"network must be one of {', '.join(NETWORKS)}, got {self.network!r}"),
            (self.matmul_dtype in MATMUL_DTYPE_NAMES, f"matmul_dtype must be one of {', '.join(MATMUL_DTYPE_NAMES)}, got {self.matmul_dtype!r}"),
            (compiling.is_mode(self.compile), f"compile must be true, false or \"auto\", got {self.compile!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        for name in ("encoding", "timing"):
            params.PARAMETERS[name].require(getattr(self, name))
        params.check_settings("dqn", self)
        if not self.replay_size > self.batch_size:
            raise ValueError("replay_size must exceed batch_size")


@dataclass
class TD3Settings:
    """TD3 hyperparameters; defaults are Fujimoto et al. (2018) and the paper's Section 4."""

    readout: ClassVar[str] = "integrate"  # the actor's output integrates its input (alpha 0, beta 1), then tanh
    env: str = "pendulum"  # short name or gymnasium id (see snnsweep.envs.gym_population.GYM_ENVS)
    steps: int = 1_000_000  # budget in ENVIRONMENT steps per member (the paper's 1e6)
    warmup_steps: int = 1_000  # uniform random actions before learning starts
    batch_size: int = 100  # Fujimoto et al.
    gamma: float = 0.99
    tau: float = 0.005  # target networks: target <- tau * online + (1 - tau) * target
    policy_delay: int = 2  # actor and target updates every 2 critic updates
    policy_noise: float = 0.2  # target policy smoothing std (x max_action), per action dimension
    noise_clip: float = 0.5  # smoothing noise clipped to +-0.5 (x max_action)
    exploration_noise: float = 0.1  # Gaussian exploration std (x max_action), per action dimension
    actor_lr: float = 1e-3  # Adam, both networks (Fujimoto et al.)
    critic_lr: float = 1e-3
    hidden: tuple[int, ...] = (400, 300)  # the paper's actor and critic hidden layers
    replay_size: int = 1_000_000  # per member; capped at `steps` (a bigger buffer is never filled)
    eval_every: int = 5_000  # env steps between deterministic evaluations (0: none)
    eval_episodes: int = 10
    final_eval_episodes: int = 100  # the paper's final evaluation
    eval_seed: int = 10_000  # evaluation episode k resets with seed eval_seed + k (same for every member)
    eval_parallel: int = 10  # evaluation episodes run side by side per member
    sim_time: int = 5  # the paper's T for TD3
    encoding: str = "two-neuron"  # the paper's TD3 actor input
    timing: str = "reference"  # or "chip" (one-step synaptic delay per layer)
    weight_scale: float = 1.0
    # "auto": bf16 matmuls on a CPU with bf16 matrix units, float32 elsewhere (hardware.fast_matmul_dtype);
    # "float32" or "bfloat16" as asked (elementwise work and master weights stay float32 either way)
    matmul_dtype: str = "auto"
    compile: bool | str = "auto"  # torch.compile the losses: true, false, or "auto" (where training outlasts compiling)
    # CPU float32 spiking actors: forward and backward in native code (snnsweep.agents.td3.native);
    # false, or where it cannot build: the torch path
    native_actor: bool = True
    memory_fraction: float = 0.8  # refuse a replay that needs more than this share of MemAvailable
    progress_every: int = 100  # env steps between progress callbacks
    # env steps between resumable snapshots of a trial (0: none); one file per population, replaced each
    # time, holding the replay's filled rows (docs/TD3.md, "Snapshots"); needs a place to write them
    snapshot_every: int = 10_000

    def __post_init__(self) -> None:
        """Every number against snnsweep.params.AGENT["td3"], named as the command line spells it (`sim-time`)."""
        self.env = resolve_env_id(self.env)
        if self.matmul_dtype not in (*MATMUL_DTYPE_NAMES, "auto"):
            raise UserError(f"matmul dtype must be one of {', '.join(MATMUL_DTYPE_NAMES)} or auto, got {self.matmul_dtype!r}")
        if not compiling.is_mode(self.compile):
            raise UserError(f"compile must be true, false or \"auto\", got {self.compile!r}")
        params.check_settings("td3", self, error=UserError, dashes=True)


# which settings class each algorithm trains with (snnsweep.sweep.algorithms adds how it is trained)
SETTINGS_BY_ALGORITHM: dict[str, type] = {"dqn": DQNSettings, "td3": TD3Settings}


def readout_of(algorithm: str) -> str:
    """How `algorithm`'s spiking network is read: the one answer the agents train with and the emulator runs."""
    try:
        return SETTINGS_BY_ALGORITHM[algorithm].readout
    except KeyError:
        raise UserError(f"unknown algorithm {algorithm!r}; expected one of {', '.join(SETTINGS_BY_ALGORITHM)}") from None
