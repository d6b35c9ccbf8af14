"""`snnsweep train <pendulum|hopper|halfcheetah|ant>`: one TD3 population run from command-line options.

Builds the members (variants x seeds), checks the options before anything is trained, runs
`train_population` with a progress bar and writes the run folder (checkpoints, rasters,
results.json) through `snnsweep.agents.run_folder`. While it trains, a resumable snapshot sits
beside the run folder (`<out>.snapshot`): the same command with the same --out continues a killed
run from it, and it is removed once the run folder is written.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from rich.console import Console

from snnsweep.agents.memory import check_replay_memory
from snnsweep.agents.run_folder import (
    check_run_dir,
    default_run_dir,
    matmul_dtype,
    membrane_info,
    summary_table,
    training_progress,
    write_run,
)
from snnsweep.agents.td3 import (
    VARIANTS,
    TD3Member,
    TD3Settings,
    default_membrane,
    train_population,
)
from snnsweep.errors import UserError
from snnsweep.files import remove_snapshot
from snnsweep.params import AGENT, PARAMETERS, require
from snnsweep.snn import Membrane


def parse_variants(text: str) -> list[str]:
    variants = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise UserError(f"unknown variant(s) {', '.join(bad) or '(none)'}; choose from {','.join(VARIANTS)}")
    return list(dict.fromkeys(variants))


def build_members(
    env: str, variants: Sequence[str], seeds: int,
    alpha: float | None = None, beta: float | None = None, threshold: float | None = None,
) -> list[TD3Member]:
    """variants x seeds 0..seeds-1; spiking members get Table 2's membrane with the given overrides."""
    if seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {seeds}")
    members = []
    for variant in variants:
        for seed in range(seeds):
            membrane = default_membrane(env, variant)
            if membrane is not None:
                try:
                    membrane = Membrane(
                        membrane.alpha if alpha is None else alpha,
                        membrane.beta if beta is None else beta,
                        membrane.threshold if threshold is None else threshold,
                        membrane.sigma,
                    )
                except ValueError as exc:
                    raise UserError(str(exc)) from None
            members.append(TD3Member(variant, membrane, seed))
    return members


def run_training(
    env: str,
    variants: str,
    seeds: int,
    steps: int,
    timing: str,
    sim_time: int,
    alpha: float | None,
    beta: float | None,
    threshold: float | None,
    replay_size: int,
    eval_every: int,
    bf16: bool | None,
    out: Path | None,
    command: str,
    final_eval_episodes: int = 100,
    device: str | None = None,
    console: Console | None = None,
    snapshot_every: int = TD3Settings.snapshot_every,
) -> Path:
    """Validate, train the population, print the summary table, write and return the run folder."""
    console = console or Console()
    PARAMETERS["timing"].require(timing, "--timing", UserError)
    require("--eval-every", eval_every, AGENT["td3"]["eval_every"], error=UserError)  # >= 0 (0: none)
    settings = TD3Settings(env=env, steps=steps, timing=timing, sim_time=sim_time, replay_size=replay_size,
                           eval_every=eval_every, final_eval_episodes=final_eval_episodes,
                           matmul_dtype=matmul_dtype(bf16), snapshot_every=snapshot_every)
    members = build_members(settings.env, parse_variants(variants), seeds, alpha, beta, threshold)
    check_replay_memory(settings, len(members))
    out = check_run_dir(out or default_run_dir())
    try:
        dev = torch.device(device) if device else torch.device("cpu")
    except RuntimeError as exc:
        raise UserError(f"bad --device: {exc}") from None
    snapshot = out.with_name(f"{out.name}.snapshot")
    if snapshot.exists():
        console.print(f"continuing from the snapshot {snapshot}")
    elif settings.snapshot_every and settings.snapshot_every < settings.steps:
        console.print(f"a snapshot every {settings.snapshot_every:,} steps goes to {snapshot}: if this run is "
                      f"interrupted, the same command with --out {out} continues from it")
    with training_progress(f"TD3 {settings.env}: {len(members)} members", console) as progress:
        results = train_population(settings, members, progress=progress, device=dev, snapshot_path=snapshot)
    labels = [f"{m.variant} seed {m.seed}" for m in members]
    console.print(summary_table(f"TD3 {settings.env} (metric: mean return over {settings.final_eval_episodes} "
                                f"evaluation episodes)", labels, results))
    info = [{"variant": m.variant, "seed": m.seed, "membrane": membrane_info(m.membrane)} for m in members]
    write_run(out, command, settings, info, results)
    remove_snapshot(snapshot)  # the run folder holds the results now
    console.print(f"run written to {out}")
    return out
