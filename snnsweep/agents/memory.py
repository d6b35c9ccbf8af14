"""Whether a TD3 population's replay buffers fit in this machine's memory, checked before anything is trained."""
from __future__ import annotations

import numpy as np

from snnsweep.agents.replay import replay_bytes
from snnsweep.agents.settings import TD3Settings
from snnsweep.errors import UserError


def available_memory_bytes() -> int:
    """MemAvailable from /proc/meminfo (Linux); a large number where it cannot be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 1 << 62


def check_replay_memory(settings: TD3Settings, num_members: int, obs_dim: int | None = None, act_dim: int | None = None) -> int:
    """Replay capacity per member; UserError (naming --replay-size) when the buffers would not fit in memory."""
    if obs_dim is None or act_dim is None:
        import gymnasium as gym

        env = gym.make(settings.env)
        obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
        env.close()
    capacity = min(settings.replay_size, settings.steps)
    need = replay_bytes(num_members, capacity, obs_dim, act_dim)
    limit = int(available_memory_bytes() * settings.memory_fraction)
    if need > limit:
        raise UserError(
            f"replay buffers need {need / 2**30:.1f} GiB ({num_members} members x {capacity:,} transitions) but only "
            f"{limit / 2**30:.1f} GiB is available; lower --replay-size (or train fewer members at once)"
        )
    return capacity
