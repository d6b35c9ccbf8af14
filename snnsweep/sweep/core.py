"""What a grid sweep (snnsweep.sweep.driver) and an Optuna search (snnsweep.optuna) share.

- the claim: `claimed()` makes this process the sweep's one driver, keeps its `Heartbeat` beating
  while it holds it, and hands the sweep back with the status its run ended with
  (store.claim_sweep / store.release_sweep);
- the names and the record: `default_sweep_name()`, `trial_row()` (a trial's row before it trains), `trial_records()` (a population's
  worker outcomes, or the exception it died of, as store.TrialRecord);
- after an interrupt (snnsweep.sweep.interrupts: the rules both drivers follow): `report_interrupted()`
  (what was kept, and the resume command);
- the commands' plumbing: `preflight()` (checks before the database is opened), `resume_hint()`,
  `show_dashboards()`.

The grid driver's StorageError stays in snnsweep.sweep.driver: the search writes its trial ends
through Optuna's storage and Tune's callbacks, not through a loop of its own.
"""
from __future__ import annotations

import contextlib
import os
import shlex
import sys
import tempfile
import threading
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from snnsweep.agents.compiling import CACHE_FOLDER
from snnsweep.errors import UserError, echo
from snnsweep.results import store
from snnsweep.results.store import TrialRecord
from snnsweep.spec import check_sweep_name
from snnsweep.sweep.algorithms import get_algorithm
from snnsweep.sweep.executors import check_address, check_device
from snnsweep.sweep.interrupts import EXIT_INTERRUPTED
from snnsweep.sweep.populations import budget_of, settings_json

if TYPE_CHECKING:
    from rich.console import Console
    from sqlalchemy import Engine

    from snnsweep.sweep.grid import TrialPlan
    from snnsweep.sweep.populations import Population
    from snnsweep.sweep.worker import WorkerOutcome


@contextlib.contextmanager
def claimed(
    engine: Engine, sweep_id: int, *, resumable: tuple[type[BaseException], ...],
    release_errors: tuple[type[BaseException], ...] = (), on_claimed: Callable[[], None] | None = None,
) -> Iterator[None]:
    """Claim the sweep (refused while another live driver holds it), run `on_claimed`, then the body, with the
    claim's heartbeat beating; release the sweep as completed, as interrupted (the body raised one of
    `resumable`) or as failed (anything else). A `release_errors` exception from the release itself is
    dropped unless the body completed: the claim is left (a dead driver's claim is taken over by the next
    one) and the error that ended the body speaks."""
    store.claim_sweep(engine, sweep_id)
    status = "interrupted"
    beat = Heartbeat(engine, sweep_id)
    try:
        if on_claimed is not None:
            on_claimed()
        yield
        status = "completed"
    except resumable:
        status = "interrupted"
        raise
    except BaseException:
        status = "failed"
        raise
    finally:
        beat.stop()
        try:
            store.release_sweep(engine, sweep_id, status)
        except release_errors:
            if status == "completed":
                raise


def default_sweep_name(spec: Any) -> str:
    """A grid or search spec's name for its default preset, `<name>-<preset>` for the others."""
    return spec.name if spec.preset in ("", spec.default_preset) else f"{spec.name}-{spec.preset}"


DASHBOARDS_FOLDER = "dashboards"  # where dashboards go unless --dashboards says otherwise (the CLI's default)
HEARTBEAT_S = 30.0  # the claim's heartbeat: a driver on another host presumes a silent one dead after 120 s


class Heartbeat:
    """Writes the sweep's heartbeat every HEARTBEAT_S from a thread, so that a driver that is busy for
    minutes (one long Optuna trial, a long population) is never presumed dead by another host. A beat
    that cannot be written is tried again at the next one: the driver's own writes report a broken database."""

    def __init__(self, engine: Engine, sweep_id: int, every_s: float = HEARTBEAT_S) -> None:
        self._stop = threading.Event()
        self.beats = 0
        self._thread = threading.Thread(target=self._run, args=(engine, sweep_id, every_s), daemon=True,
                                        name=f"snnsweep-heartbeat-{sweep_id}")
        self._thread.start()

    def _run(self, engine: Engine, sweep_id: int, every_s: float) -> None:
        while not self._stop.wait(every_s):
            try:
                store.heartbeat(engine, sweep_id)
                self.beats += 1
            except Exception:  # tried again at the next beat (see the class doc)
                continue

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


def trial_row(algorithm: str, settings: Any, plan: TrialPlan, *, index: int, key: str, population: str) -> dict[str, Any]:
    """The columns of a trial's row that say what it trains: its parameters, settings and budget."""
    algo = get_algorithm(algorithm)
    p = plan
    return dict(
        index=index, key=key, population=population, algorithm=algorithm,
        env_id=str(getattr(settings, algo.env_field)), variant=p.variant, network=p.network,
        alpha=p.alpha, beta=p.beta, threshold=p.threshold, sigma=p.sigma, sim_time=p.sim_time,
        encoding=p.encoding, timing=p.timing, seed=p.seed, budget=budget_of(algo, settings),
        budget_unit=algo.budget_unit, settings=settings_json(settings),
    )


def trial_records(pop: Population, out: list[WorkerOutcome] | BaseException) -> list[TrialRecord]:
    """What to record for a finished population: one record per member, or all failed with the exception's reason."""
    if isinstance(out, BaseException):
        reason = _failure_reason(out)
        return [
            TrialRecord(tid, "failed", reason, None, 0.0, 0, [], None, False, None, [], {})
            for tid in pop.trial_ids
        ]
    if len(out) != len(pop.trial_ids):
        raise RuntimeError(f"population {pop.label}: {len(out)} results for {len(pop.trial_ids)} members")
    records = []
    for tid, o in zip(pop.trial_ids, out, strict=True):
        r = o.result
        records.append(TrialRecord(
            trial_id=tid, status=r.status, error=r.error, host=o.host, wall_time_s=float(r.wall_time_s),
            env_steps=int(r.env_steps), returns=list(r.episode_returns), metric=r.metric, solved=bool(r.solved),
            episodes_to_solve=r.episodes_to_solve, firing_rates=list(r.firing_rates), extra=dict(r.extra),
            checkpoint=r.checkpoint, artifacts=dict(r.artifacts), emulator=o.emulator,
            emulator_episodes=pop.emulator_episodes if o.emulator is not None else None,
        ))
    return records


def _failure_reason(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None) or exc  # RayTaskError carries the worker's exception
    text = "".join(traceback.format_exception_only(type(cause), cause)).strip().splitlines()
    return f"population failed: {text[-1] if text else type(cause).__name__}"


def resume_hint(name: str, db: str | None, storage: Path, options: Sequence[str] = ()) -> str:
    """The command that continues the sweep, with the options it was run with (`options`: the others that
    differ from their defaults, as command-line words, e.g. ["--dashboards", "out"])."""
    parts = ["snnsweep", "resume", name]
    if db:
        parts += ["--db", db]
    if str(storage) != "storage":
        parts += ["--storage", str(storage)]
    return " ".join(shlex.quote(p) for p in [*parts, *options])


def resume_options(given: dict[str, Any]) -> list[str]:
    """Command-line words for the options a command was given that resuming it must repeat (None: not given;
    `--dashboards` only where it is not the default folder)."""
    if given.get("--dashboards") in (None, Path(DASHBOARDS_FOLDER)):
        given = {**given, "--dashboards": None}
    return [w for option, v in given.items() if v is not None for w in (option, str(v))]


def report_interrupted(err: Console, kept: str, name: str, db: str | None, storage: Path,
                       options: Sequence[str] = ()) -> int:
    """After Ctrl-C: say what was kept and how to resume; the exit code."""
    err.print(kept)
    err.print(f"resume with: {resume_hint(name, db, storage, options)}", soft_wrap=True)
    return EXIT_INTERRUPTED


def preflight(name: str | None, default_name: str, address: str | None, device: str | None) -> tuple[str, str | None]:
    """What a sweep or search command checks before it opens the database (nothing is written if one fails):
    the sweep name (`--name ""` is refused, not the default), the torch device, and the cluster address
    (--address or $RAY_ADDRESS; bounded by CONNECT_TIMEOUT_S). Returns (sweep name, cluster address or None)."""
    label = check_sweep_name(name if name is not None else default_name)
    check_device(device, local=not address)
    return label, check_address(address) if address else None


def _check_folders(folders: dict[str, Path]) -> None:
    """Each folder a sweep writes into is a folder, or can be created where it would be: one line before the
    database is opened, rather than "is the disk full or read-only?" after a population has trained."""
    for option, path in folders.items():
        probe = Path(path)
        while not probe.exists() and not probe.is_symlink() and probe != probe.parent:
            probe = probe.parent  # the nearest part of the path that exists: the folders below it are created
        shown = echo(str(path))
        if not probe.is_dir():
            what = "a dangling symlink" if probe.is_symlink() and not probe.exists() else "a file"
            where = "" if probe == Path(path) else f" ({echo(str(probe))} is {what})"
            raise UserError(f"{option} {shown} cannot be a folder{where or f': it is {what}'}")
        try:  # a real write (os.access says yes to root on a read-only file system); nothing is left behind
            os.rmdir(tempfile.mkdtemp(prefix=".snnsweep-probe-", dir=probe))
        except OSError as exc:
            raise UserError(f"{option} {shown}: cannot write in {echo(str(probe))} ({exc.strerror or exc})") from None


def check_sweep_folders(storage: Path, dashboards: Path | None) -> None:
    """The folders a sweep or search writes into (storage, its compile cache, dashboards), checked before it
    opens the database."""
    _check_folders({"--storage": storage, "--storage's compile cache": storage / CACHE_FOLDER,
                    "--dashboards": dashboards or Path(DASHBOARDS_FOLDER)})


def show_dashboards(out: Console, url: str, sweep: str, out_dir: Path | None) -> None:
    """Render the sweep's dashboards and say where they are; never fail the sweep."""
    page = _render_dashboards(url, sweep, out_dir)
    if page is not None:
        out.print(f"dashboards:  {page}")


def _render_dashboards(url: str, sweep: str, out_dir: Path | None) -> Path | None:
    """Render the sweep's dashboards when the dashboards package offers render_sweep."""
    try:  # plotly and pandas on first use: a run that renders no dashboards never loads them
        from snnsweep.dashboards import render_sweep
    except ImportError:
        return None
    try:
        return Path(render_sweep(url, sweep, out_dir or Path(DASHBOARDS_FOLDER)))
    except KeyboardInterrupt:
        print("dashboards: rendering interrupted (run `snnsweep report` to render them)", file=sys.stderr)
    except Exception as exc:  # the results are safe in the database; say what went wrong
        print(f"warning: dashboards not rendered: {type(exc).__name__}: {exc}", file=sys.stderr)
    return None
