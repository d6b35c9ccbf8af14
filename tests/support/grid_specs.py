"""Test helper: small sweep specs (TOML text) for the tests that run, interrupt and resume sweeps."""
from __future__ import annotations


def grid_spec(name: str, alpha: list[float], *, episodes: int, threshold: tuple = (0.5,), encoding: str = "one-neuron",
              agent: str = "", population_size: int = 1) -> str:
    """A CartPole-v0 DQN grid over `alpha` (beta tied to it) at one simulation time and seed."""
    return f"""
[sweep]
name = "{name}"
kind = "grid"
algorithm = "dqn"
[agent]
env_id = "CartPole-v0"
episodes = {episodes}
{agent}
[grid]
alpha = {alpha}
beta = "alpha"
threshold = {list(threshold)}
sim_time = [3]
encoding = ["{encoding}"]
seed = [0]
[execution]
population_size = {population_size}
"""


# long enough that the last two trials (which start when the first two finish) cannot also finish
# between the first completion the test sees and its signal: about 2 s a trial here (12 episodes
# took 0.05 s once the step went native, and a run finished all four before the signal arrived)
RESUME_EPISODES = 600
RESUME_SPEC = f"""
[sweep]
name = "resume-test"
kind = "grid"
algorithm = "dqn"
[agent]
episodes = {RESUME_EPISODES}
[grid]
alpha = [0.4, 0.6, 0.8, 1.0]
beta = "alpha"
threshold = [0.5]
sim_time = [3]
encoding = ["one-neuron"]
seed = [0]
[execution]
population_size = 1
"""


def td3_spec(name: str, *, steps: int = 300, snapshot_every: int = 0) -> str:
    """A TD3 sweep on Pendulum-v1 with tiny networks: an ANN and a spiking variant, two seeds each, in
    populations of two (`snapshot_every = 0`: no snapshots)."""
    return f"""
[sweep]
name = "{name}"
kind = "td3"
algorithm = "td3"
[agent]
env = "Pendulum-v1"
steps = {steps}
warmup_steps = 50
hidden = [16, 12]
batch_size = 16
eval_every = 100
eval_episodes = 1
final_eval_episodes = 1
eval_parallel = 1
snapshot_every = {snapshot_every}
[grid]
variant = ["ann", "snn-uniform"]
alpha = [0.5]
beta = [0.5]
threshold = [1.0]
sim_time = [3]
encoding = ["two-neuron"]
timing = ["reference"]
seed = [0, 1]
[variants.ann]
network = "ann"
[variants.snn-uniform]
network = "snn"
sigma = 0.0
[execution]
population_size = 2
emulator_episodes = 0
compile = false
"""
