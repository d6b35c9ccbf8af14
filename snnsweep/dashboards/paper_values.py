"""The published numbers our reports are compared against, as data.

Source: M. Akl, D. Ergene, F. Walter, A. Knoll, "Toward robust and scalable deep spiking
reinforcement learning", Frontiers in Neurorobotics (2023). Table 1 (reward-threshold crossings of
the CartPole-v0 grid), Table 3 (paired t-test, uniform vs randomised membranes) and Table 4 (firing
rates of the hidden layers over 100 evaluation episodes) are copied digit for digit. Fig. 4 and
Fig. 5 are published as plots only, and the paper reports no emulator or energy figures, so
nothing is listed for them: the reports say "not published" there instead of reading values off a
plot.

The paper used gym's Ant-v3, HalfCheetah-v3, Hopper-v3 and Pendulum-v0; gymnasium 1.x ships -v5
and Pendulum-v1 (see snnsweep.envs), so environments are matched by name without the version.
"""
from __future__ import annotations

CITATION = ("Akl, Ergene, Walter, Knoll: \u201cToward robust and scalable deep spiking reinforcement learning\u201d, "
            "Frontiers in Neurorobotics (2023)")

# Table 1: % of the (alpha = beta) x threshold combinations whose DQN reached the reward threshold
# (CartPole-v0, 195) within 1,000 episodes, per simulation time and input encoding.
TABLE1_ENV = "CartPole-v0"
TABLE1_THRESHOLD = 195.0
TABLE1: dict[int, dict[str, float]] = {
    3: {"one-neuron": 12.46, "two-neuron": 30.74},
    4: {"one-neuron": 15.78, "two-neuron": 31.02},
    5: {"one-neuron": 20.22, "two-neuron": 48.19},
    6: {"one-neuron": 24.93, "two-neuron": 43.49},
    7: {"one-neuron": 26.59, "two-neuron": 42.10},
    8: {"one-neuron": 26.86, "two-neuron": 49.58},
    9: {"one-neuron": 27.70, "two-neuron": 52.07},
    10: {"one-neuron": 43.49, "two-neuron": 48.47},
}

# The paper does not state its grid. Every published share is a whole number of 361 combinations (k / 361
# to the printed digits), a 19 x 19 plane; the reports say "inferred" beside it.
TABLE1_GRID = 361
TABLE1_GRID_TEXT = "361 (19 × 19, inferred)"

# Table 3: dependent t-test for paired samples of the training rewards, uniform vs randomised
# membranes; every p-value is published as "p < 0.001".
TABLE3_T: dict[str, float] = {"Ant": -36.39, "HalfCheetah": -53.95, "Hopper": -50.62, "Pendulum": -39.63}
TABLE3_P_BELOW = 0.001

# Table 4: average firing rate (%) of hidden layers 1 and 2 over 100 evaluation episodes.
TABLE4: dict[str, tuple[float, float]] = {
    "Ant": (6.77, 1.69), "HalfCheetah": (10.99, 6.87), "Hopper": (5.77, 7.88), "Pendulum": (3.12, 12.86),
}

# The paper's environment ids, in the order of its tables.
PAPER_ENV_IDS: dict[str, str] = {"Ant": "Ant-v3", "HalfCheetah": "HalfCheetah-v3", "Hopper": "Hopper-v3",
                                 "Pendulum": "Pendulum-v0"}
TD3_ENVS = tuple(PAPER_ENV_IDS)


def env_name(env_id: str) -> str:
    """'Hopper-v5' -> 'Hopper': the key that matches our environments to the paper's."""
    base, sep, version = str(env_id).rpartition("-v")
    return base if sep and version.isdigit() else str(env_id)


def table1(sim_time: int, encoding: str) -> float | None:
    return TABLE1.get(int(sim_time), {}).get(encoding)


def table3_t(env_id: str) -> float | None:
    return TABLE3_T.get(env_name(env_id))


def table4(env_id: str) -> tuple[float, float] | None:
    return TABLE4.get(env_name(env_id))
