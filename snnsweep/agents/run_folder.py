"""A training run started from the command line: its folder, its progress bar and its summary table.

Shared by every `snnsweep train ...` command (DQN and TD3). The folder holds one checkpoint per
member (the bytes of `torch.save` of a plain state dict; load with `torch.load(..., weights_only=True)`),
any artifacts, and results.json (settings, per-member parameters, metrics and learning curves).
It is written to a temporary sibling first and renamed into place, so a failed or interrupted
run leaves nothing half-written.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from snnsweep.agents.common import MemberResult
from snnsweep.errors import UserError
from snnsweep.params import PARAMETERS

if TYPE_CHECKING:
    from snnsweep.snn import Membrane


def default_run_dir(root: str | Path = "runs") -> Path:
    """runs/<UTC timestamp>, e.g. runs/20261214-190312."""
    return Path(root) / datetime.now(UTC).strftime("%Y%m%d-%H%M%S")


def check_run_dir(out: Path) -> Path:
    """Refuse an output folder that already holds something (before any training starts)."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"output folder {out} already exists and is not empty; choose another --out")
    return out


@contextlib.contextmanager
def training_progress(description: str, console: Console | None = None) -> Iterator[Callable[[int, int], None]]:
    """A rich progress bar; yields the `progress(done, total)` callback the agents call."""
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("ETA"), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=False) as bar:
        task = bar.add_task(description, total=None)

        def update(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        yield update


def summary_table(title: str, labels: Sequence[str], results: Sequence[MemberResult]) -> Table:
    """One row per member: metric, solved, episodes to solve, firing rates, wall time (and the error if failed)."""
    table = Table(title=title)
    for name, justify in (("member", "left"), ("status", "left"), ("metric", "right"), ("solved", "center"),
                          ("episodes to solve", "right"), ("firing rates", "right"), ("wall time", "right")):
        table.add_column(name, justify=justify)  # type: ignore[arg-type]
    for label, r in zip(labels, results, strict=True):
        table.add_row(
            label,
            r.status if r.error is None else f"{r.status}: {r.error}",
            "-" if r.metric is None else f"{r.metric:.1f}",
            "yes" if r.solved else "no",
            "-" if r.episodes_to_solve is None else str(r.episodes_to_solve),
            " / ".join(f"{x:.3f}" for x in r.firing_rates) or "-",
            f"{r.wall_time_s:.1f} s",
        )
    return table


def write_run(
    out: Path,
    command: str,
    settings: Any,
    members: Sequence[dict[str, Any]],
    results: Sequence[MemberResult],
) -> Path:
    """Write checkpoints, artifacts and results.json for `results` (one per entry of `members`) into `out`."""
    check_run_dir(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        entries = []
        for i, (info, r) in enumerate(zip(members, results, strict=True)):
            stem = f"member-{i:03d}-seed-{info.get('seed', i)}"
            entry: dict[str, Any] = {**info, **{k: v for k, v in dataclasses.asdict(r).items()
                                                 if k not in ("checkpoint", "artifacts")}}
            entry["checkpoint"] = entry["checkpoint_sha256"] = None
            if r.checkpoint is not None:
                entry["checkpoint"] = f"{stem}.pt"
                entry["checkpoint_sha256"] = hashlib.sha256(r.checkpoint).hexdigest()
                (staging / entry["checkpoint"]).write_bytes(r.checkpoint)
            entry["artifacts"] = {}
            for name, data in r.artifacts.items():
                entry["artifacts"][name] = f"{stem}-{name}"
                (staging / entry["artifacts"][name]).write_bytes(data)
            entries.append(entry)
        document = {
            "command": command,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "settings": dataclasses.asdict(settings) if dataclasses.is_dataclass(settings) else settings,
            "members": entries,
        }
        (staging / "results.json").write_text(json.dumps(document, indent=2, default=str) + "\n")
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def parse_seeds(count: int | None, seed_list: str | None) -> list[int]:
    """--seeds N (seeds 0..N-1) or --seed-list 3,17,42 (not both); at least one, no repeats."""
    if count is not None and seed_list is not None:
        raise UserError("give either --seeds or --seed-list, not both")
    if seed_list is not None:
        try:
            seeds = [int(s) for s in seed_list.split(",") if s.strip()]
        except ValueError:
            raise UserError(f"--seed-list must be comma-separated integers, got {seed_list!r}") from None
    else:
        n = 5 if count is None else count
        if n < 1:
            raise UserError(f"--seeds must be >= 1, got {n}")
        seeds = list(range(n))
    if not seeds or any(PARAMETERS["seed"].violation(s) for s in seeds):
        raise UserError("seeds must be non-negative integers, at least one")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seed-list repeats a seed: {seed_list}")
    return seeds


RANDOMISED_SIGMA = 0.1  # the paper's randomised membranes: sigma = 0.1 mu


def resolve_sigma(sigma: float, randomised: bool) -> float:
    """--sigma S (0: uniform membranes) or --randomised (the paper's 0.1)."""
    if randomised and sigma not in (0.0, RANDOMISED_SIGMA):
        raise UserError(f"--randomised means --sigma {RANDOMISED_SIGMA}; got --sigma {sigma} as well")
    PARAMETERS["sigma"].require(sigma, "--sigma", UserError)  # --sigma must be >= 0
    return RANDOMISED_SIGMA if randomised else sigma


def matmul_dtype(bf16: bool | None) -> str:
    """--bf16 (True), --fp32 (False) or neither (None: "auto", TD3's default) as the settings' matmul_dtype."""
    return "auto" if bf16 is None else "bfloat16" if bf16 else "float32"


def membrane_info(membrane: Membrane | None) -> dict[str, float] | None:
    """A member's membrane as results.json records it (None for an ANN member)."""
    return None if membrane is None else dataclasses.asdict(membrane)
