"""TD3 with spiking or ANN actors: `algorithm` (networks and arithmetic, the reference), `native` (the
spiking actor's native backend), `population` (a population of members trained in lockstep,
`train_population`), `snapshot` (its resumable snapshots), `run` (`snnsweep train <env>`)."""
from snnsweep.agents.raster import encode as raster_npz  # noqa: F401  (the rasters TD3 results carry)
from snnsweep.agents.settings import TD3Settings
from snnsweep.agents.td3.algorithm import (
    AUTO_COMPILE_MEMBER_STEPS,
    MATMUL_DTYPES,
    RANDOM_SIGMA,
    TABLE2_MEMBRANES,
    VARIANTS,
    PopulationActor,
    TD3Member,
    default_membrane,
    load_actor,
    smoothed_target_actions,
    stream_seed,
    td3_targets,
    twin_critics,
)
from snnsweep.agents.td3.population import TD3Population, train_population

__all__ = [
    "AUTO_COMPILE_MEMBER_STEPS", "MATMUL_DTYPES", "RANDOM_SIGMA", "TABLE2_MEMBRANES", "VARIANTS", "PopulationActor",
    "TD3Member", "TD3Population", "TD3Settings", "default_membrane", "load_actor", "smoothed_target_actions",
    "stream_seed", "td3_targets", "train_population", "twin_critics",
]
