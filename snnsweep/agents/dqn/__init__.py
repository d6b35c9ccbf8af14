"""DQN on CartPole with spiking or ReLU Q-networks: `algorithm` (the networks and the arithmetic, in
torch: the reference), `backends` (who computes action selection, the update and the environment
step: torch or the native kernels, and `choose_backends`), `population` (a population of members
trained in lockstep, `train_population`), `run` (`snnsweep train cartpole`)."""
from snnsweep.agents.dqn.algorithm import (
    EXPLORE_STREAM,
    MATMUL_DTYPES,
    REPLAY_STREAM,
    DQNMember,
    ExplorationStreams,
    FusedAdam,
    adam,
    build_q_network,
    env_step,
    greedy_actions,
    losses_and_gradients,
    q_forward,
    td_losses,
    td_target,
)
from snnsweep.agents.dqn.backends import (
    AUTO_COMPILE_MEMBER_EPISODES,
    BACKENDS,
    Backends,
    choose_backends,
    member_chunks,
)
from snnsweep.agents.dqn.population import DQNPopulation, WorkingSet, train_population
from snnsweep.agents.settings import MEMBER_CHUNK, NETWORKS, DQNSettings

__all__ = [
    "AUTO_COMPILE_MEMBER_EPISODES", "BACKENDS", "EXPLORE_STREAM", "MATMUL_DTYPES", "MEMBER_CHUNK", "NETWORKS", "REPLAY_STREAM",
    "Backends", "DQNMember", "DQNPopulation", "DQNSettings", "ExplorationStreams", "FusedAdam", "WorkingSet", "adam",
    "build_q_network", "choose_backends", "env_step", "greedy_actions", "losses_and_gradients", "member_chunks", "q_forward",
    "td_losses", "td_target", "train_population",
]
