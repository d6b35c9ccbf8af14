"""`snnsweep train cartpole`: one DQN population run from command-line options.

Checks the options before anything is trained (the run folder, the seeds, the settings and the
membrane), trains one membrane configuration's seeds together with `train_population` under a
progress bar, and writes the run folder (checkpoints, best-window weights, results.json) through
`snnsweep.agents.run_folder`.
"""
from __future__ import annotations

from pathlib import Path

from rich.console import Console

from snnsweep.agents.dqn import DQNMember, DQNSettings, train_population
from snnsweep.agents.run_folder import (
    check_run_dir,
    default_run_dir,
    matmul_dtype,
    membrane_info,
    parse_seeds,
    resolve_sigma,
    summary_table,
    training_progress,
    write_run,
)
from snnsweep.errors import UserError
from snnsweep.snn import Membrane


def run_training(
    *,
    alpha: float,
    beta: float,
    threshold: float,
    sim_time: int,
    encoding: str,
    sigma: float,
    randomised: bool,
    timing: str,
    seeds: int | None,
    seed_list: str | None,
    episodes: int,
    network: str,
    env_id: str,
    bf16: bool,
    compile_: bool | None,
    out: Path | None,
    native: bool = True,
    command: str = "train cartpole",
    console: Console | None = None,
) -> Path:
    """Validate, train the seeds as one population, write the run folder, print the summary table; return the folder."""
    folder = check_run_dir(out or default_run_dir())
    seed_values = parse_seeds(seeds, seed_list)
    try:
        settings = DQNSettings(env_id=env_id, episodes=episodes, network=network, sim_time=sim_time,
                               encoding=encoding, timing=timing, matmul_dtype=matmul_dtype(bf16),
                               compile="auto" if compile_ is None else compile_, native_update=native)
        settings.validate()
        membrane = Membrane(alpha, beta, threshold, resolve_sigma(sigma, randomised))
    except ValueError as exc:
        raise UserError(str(exc)) from None
    members = [DQNMember(membrane if network == "snn" else None, s) for s in seed_values]
    console = console or Console()
    label = f"{network} {env_id}" + (f" a={alpha} b={beta} th={threshold} T={sim_time}" if network == "snn" else "")
    with training_progress(f"{label}, {len(members)} seeds (episodes)", console) as progress:
        results = train_population(settings, members, progress=progress)
    info = [{"seed": m.seed, "membrane": membrane_info(m.membrane)} for m in members]
    write_run(folder, command, settings, info, results)
    console.print(summary_table(label, [f"seed {s}" for s in seed_values], results))
    console.print(f"run folder: {folder}")
    return folder
