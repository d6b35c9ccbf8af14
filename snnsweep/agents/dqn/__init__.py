"""DQN on CartPole with spiking or ReLU Q-networks: `algorithm` (the networks and the arithmetic, in
torch: the reference), `population` (a population of members trained in lockstep, `train_population`),
`run` (`snnsweep train cartpole`)."""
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
from snnsweep.agents.dqn.population import (
    AUTO_COMPILE_MEMBER_EPISODES,
    DQNPopulation,
    WorkingSet,
    member_chunks,
    train_population,
)
from snnsweep.agents.settings import MEMBER_CHUNK, NETWORKS, DQNSettings

__all__ = [
    "AUTO_COMPILE_MEMBER_EPISODES", "EXPLORE_STREAM", "MATMUL_DTYPES", "MEMBER_CHUNK", "NETWORKS", "REPLAY_STREAM",
    "DQNMember", "DQNPopulation", "DQNSettings", "ExplorationStreams", "FusedAdam", "WorkingSet", "adam",
    "build_q_network", "env_step", "greedy_actions", "losses_and_gradients", "member_chunks", "q_forward",
    "td_losses", "td_target", "train_population",
]
