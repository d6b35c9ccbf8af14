"""The environments by name: CartPole versions (DQN) and gymnasium ids (TD3); no torch, no gymnasium,
so that settings and specs are validated without loading either."""
from __future__ import annotations

from snnsweep.errors import UserError

# CartPole version -> (max steps per episode, reward threshold), as gymnasium registers them
CARTPOLE_SPECS: dict[str, tuple[int, float]] = {"CartPole-v0": (200, 195.0), "CartPole-v1": (500, 475.0)}

# command name -> gymnasium id (the paper's v3 ids cannot be installed with gymnasium 1.x + mujoco)
GYM_ENVS = {
    "pendulum": "Pendulum-v1",
    "hopper": "Hopper-v5",
    "halfcheetah": "HalfCheetah-v5",
    "ant": "Ant-v5",
}


def resolve_env_id(name: str) -> str:
    """Accept a short name (`hopper`) or a gymnasium id (`Hopper-v5`)."""
    if name in GYM_ENVS:
        return GYM_ENVS[name]
    if name in GYM_ENVS.values():
        return name
    raise UserError(f"unknown environment {name!r}; expected one of {', '.join(GYM_ENVS)}")
