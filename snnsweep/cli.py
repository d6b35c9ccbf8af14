"""The `snnsweep` command line: parses arguments and delegates; no logic of its own lives here."""
from __future__ import annotations

import logging
import os
import signal
import sys

import typer

from snnsweep.errors import UserError
from snnsweep.params import check_option, option_help  # light: the range table, no torch

app = typer.Typer(
    name="snnsweep",
    help="Hyperparameter sweeps for deep spiking reinforcement learning (DQN, TD3) with a neuromorphic emulator.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Commands are added below, one block per area; each block only parses and calls into its package.
# Each command imports its package when it runs (function-local imports): `snnsweep --help`, `serve` and the
# database commands never load torch, Ray or plotly.

train_app = typer.Typer(
    help="Train one configuration, its seeds as one population; writes a run folder (checkpoints, results.json).",
    no_args_is_help=True,
)
app.add_typer(train_app, name="train")  # one command per environment: cartpole (DQN), pendulum/hopper/... (TD3)


# --- train cartpole (DQN; snnsweep.agents.dqn, snnsweep.agents.dqn.run) ---
@train_app.command("cartpole")
def train_cartpole(
    alpha: float = typer.Option(0.5, help=option_help("alpha", "published notebook: 0.5")),
    beta: float = typer.Option(0.5, help=option_help("beta", "published notebook: 0.5")),
    threshold: float = typer.Option(0.2, help=option_help("threshold", "published notebook: 0.2")),
    sim_time: int = typer.Option(3, "--sim-time", help=option_help("sim_time", "published notebook: 3")),
    encoding: str = typer.Option("one-neuron", help=option_help("encoding")),
    sigma: float = typer.Option(0.0, help=option_help("sigma")),
    randomised: bool = typer.Option(False, "--randomised", help="Shorthand for --sigma 0.1 (the paper's)."),
    timing: str = typer.Option("reference", help=option_help("timing")),
    seeds: int = typer.Option(None, "--seeds", help="Train seeds 0..N-1 (default 5)."),
    seed_list: str = typer.Option(None, "--seed-list", help="Comma-separated seeds, e.g. 3,17,42."),
    episodes: int = typer.Option(1000, help="Episode budget per seed (paper: 1000)."),
    network: str = typer.Option("snn", help="snn | ann (ReLU MLP baseline)."),
    env_id: str = typer.Option("CartPole-v0", "--env-id", help="CartPole-v0 (200 steps) | CartPole-v1 (500)."),
    bf16: bool = typer.Option(False, "--bf16", help="bfloat16 matmuls (fp32 state and master weights)."),
    compile_: bool = typer.Option(None, "--compile/--no-compile",
                                  help="torch.compile the update (default: when the training outlasts compiling)."),
    native: bool = typer.Option(True, "--native/--no-native",
                                help="The spiking update in native code on a CPU (fp32; default); --no-native: torch's."),
    out: str = typer.Option(None, "--out", help="Run folder (default runs/<timestamp>)."),
) -> None:
    """DQN on CartPole: one membrane configuration, its seeds trained together as one population."""
    from pathlib import Path

    from snnsweep.agents.dqn.run import run_training

    run_training(alpha=alpha, beta=beta, threshold=threshold, sim_time=sim_time, encoding=encoding, sigma=sigma,
                 randomised=randomised, timing=timing, seeds=seeds, seed_list=seed_list, episodes=episodes,
                 network=network, env_id=env_id, bf16=bf16, compile_=compile_, native=native,
                 out=Path(out) if out else None)


# --- train pendulum | hopper | halfcheetah | ant (TD3; snnsweep.agents.td3, snnsweep.agents.td3_run) ---
TD3_ENVS = ("pendulum", "hopper", "halfcheetah", "ant")  # = snnsweep.envs.gym_population.GYM_ENVS (a test checks)


def _train_td3_command(env: str):
    """One implementation, registered once per environment below."""

    def command(
        variants: str = typer.Option("ann,snn-uniform,snn-random", help="Comma-separated: ann, snn-uniform, snn-random."),
        seeds: int = typer.Option(5, help="Train seeds 0..N-1 of every variant (paper: 5)."),
        steps: int = typer.Option(1_000_000, help="Environment steps per member (paper: 1e6)."),
        timing: str = typer.Option("reference", help=option_help("timing")),
        sim_time: int = typer.Option(5, "--sim-time", help=option_help("sim_time", "paper: 5")),
        alpha: float = typer.Option(None, help=option_help("alpha", "default: the paper's Table 2")),
        beta: float = typer.Option(None, help=option_help("beta", "default: the paper's Table 2")),
        threshold: float = typer.Option(None, help=option_help("threshold", "default: the paper's Table 2")),
        replay_size: int = typer.Option(1_000_000, "--replay-size", help="Replay capacity per member (paper: 1e6)."),
        eval_every: int = typer.Option(5000, "--eval-every", help="Env steps between deterministic evaluations (0: none)."),
        final_eval_episodes: int = typer.Option(100, "--final-eval-episodes", help="Final evaluation episodes (paper: 100)."),
        bf16: bool = typer.Option(None, "--bf16/--fp32",
                                  help="bfloat16 or float32 matmuls (fp32 state and master weights; default: bf16 "
                                       "where the CPU has bf16 matrix units, AVX512-BF16 or AMX)."),
        snapshot_every: int = typer.Option(10_000, "--snapshot-every",
                                           help="Env steps between resumable snapshots, kept beside --out (0: none)."),
        out: str = typer.Option(None, "--out", help="Run folder (default runs/<timestamp>); the same --out again "
                                                    "continues an interrupted run from its snapshot."),
    ) -> None:
        from pathlib import Path

        from snnsweep.agents.td3.run import run_training

        run_training(env, variants, seeds, steps, timing, sim_time, alpha, beta, threshold, replay_size,
                     eval_every, bf16, Path(out) if out else None, command=f"train {env}",
                     final_eval_episodes=final_eval_episodes, snapshot_every=snapshot_every)

    command.__doc__ = f"TD3 on {env}: ANN and spiking actors (Table 2 membranes), variants x seeds as one population."
    return command


for _env in TD3_ENVS:
    train_app.command(_env)(_train_td3_command(_env))


# --- sweeps: grid, td3, resume, sweeps, results, query (snnsweep.sweep.commands, snnsweep.results) ---
_DB_HELP = "Results database: a SQLAlchemy URL or a SQLite file path (default storage/snnsweep.db, or $SNNSWEEP_DB)."
_RUN_OPTIONS = dict(
    name=typer.Option(None, "--name", help="Sweep name (default: the spec's, with -<preset> for non-default presets)."),
    db=typer.Option(None, "--db", help=_DB_HELP),
    storage=typer.Option("storage", "--storage", help="Folder for checkpoints (checkpoints/<sweep>/<trial>.pt)."),
    address=typer.Option(None, "--address", envvar="RAY_ADDRESS",
                         help="Join an existing Ray cluster: the head's GCS address, e.g. 10.0.0.5:6379 (ray:// addresses need the Ray Client extra, not installed); default: an embedded local Ray."),
    executor=typer.Option("ray", "--executor", help="ray (default) | inline (in-process, for debugging)."),
    workers=typer.Option(None, "--workers", help="Populations trained at once (default: all CPUs)."),
    device=typer.Option(None, "--device", help="Torch device for training (default cpu; e.g. cuda)."),
    dashboards=typer.Option("dashboards", "--dashboards", help="Where the sweep's dashboards are rendered."),
    population_size=typer.Option(None, "--population-size",
                                 help="Members trained together per Ray task (default: the spec's execution.population_size). "
                                      "How it runs, not what it computes: a sweep can be resumed with another size; smaller "
                                      "populations record their results sooner, larger ones train faster per member."),
    compile_mode=typer.Option(None, "--compile/--no-compile",
                              help="torch.compile training (default: the spec's execution.compile, \"auto\": "
                                   "where a population trains longer than it compiles)."),
)


def _run_exit(code: int) -> None:
    if code:
        raise typer.Exit(code)


def _study_command(kind: str, target_help: str, metavar: str, preset_help: str, doc: str):
    """`grid` and `td3`: one implementation (a spec run through snnsweep.sweep.commands.run_study)."""

    def command(
        study: str = typer.Argument(..., help=target_help, metavar=metavar),
        preset: str = typer.Option(None, "--preset", help=preset_help),
        name: str = _RUN_OPTIONS["name"], db: str = _RUN_OPTIONS["db"], storage: str = _RUN_OPTIONS["storage"],
        address: str = _RUN_OPTIONS["address"], executor: str = _RUN_OPTIONS["executor"],
        workers: int = _RUN_OPTIONS["workers"], device: str = _RUN_OPTIONS["device"],
        dashboards: str = _RUN_OPTIONS["dashboards"], compile_mode: bool = _RUN_OPTIONS["compile_mode"],
        population_size: int = _RUN_OPTIONS["population_size"],
    ) -> None:
        from pathlib import Path

        from snnsweep.sweep import commands

        _run_exit(commands.run_study(kind, study, preset=preset, name=name, db=db, storage=Path(storage),
                                     address=address, executor=executor, workers=workers, device=device,
                                     dashboards=Path(dashboards), compile_mode=compile_mode,
                                     population_size=population_size))

    command.__doc__ = doc
    return command


app.command("grid")(_study_command(
    "grid", "Study name (cartpole -> sweeps/cartpole-grid.toml) or a .toml path.", "study",
    "paper (default) | quick (minutes) | smoke (seconds).",
    "Run a membrane-parameter grid (the paper's Section 3); re-running the same command resumes it, Ctrl-C stops "
    "cleanly (exit 130) and prints the resume command."))
app.command("td3")(_study_command(
    "td3", "pendulum | hopper | halfcheetah | ant (sweeps/td3-<env>.toml) or a .toml path.", "env",
    "paper (default: 1e6 steps, 5 seeds) | quick | smoke.",
    "Run the paper's Section 4 comparison on one environment (ANN vs SNN-uniform vs SNN-random, 5 seeds); "
    "re-running the same command resumes it."))


@app.command("resume")
def resume_command(
    sweep: str = typer.Argument(..., help="Name of a recorded sweep (see `snnsweep sweeps`)."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Also train again the trials that failed."),
    db: str = _RUN_OPTIONS["db"], storage: str = _RUN_OPTIONS["storage"], address: str = _RUN_OPTIONS["address"],
    executor: str = _RUN_OPTIONS["executor"], workers: int = _RUN_OPTIONS["workers"],
    device: str = _RUN_OPTIONS["device"], dashboards: str = _RUN_OPTIONS["dashboards"],
    compile_mode: bool = _RUN_OPTIONS["compile_mode"], population_size: int = _RUN_OPTIONS["population_size"],
) -> None:
    """Finish an interrupted sweep from its stored spec: trains only the trials without a result."""
    from pathlib import Path

    from snnsweep.optuna.commands import is_optuna_sweep, resume_optuna
    from snnsweep.sweep import commands

    if is_optuna_sweep(sweep, db):  # an Optuna search continues its study (snnsweep.optuna.search)
        _run_exit(resume_optuna(sweep, trials=None, db=db, storage=Path(storage), address=address, device=device,
                                dashboards=Path(dashboards)))
        return
    _run_exit(commands.resume(sweep, db=db, storage=Path(storage), address=address, executor=executor,
                              workers=workers, device=device, dashboards=Path(dashboards), retry_failed=retry_failed,
                              compile_mode=compile_mode, population_size=population_size))


@app.command("sweeps")
def sweeps_command(
    fmt: str = typer.Option("table", "--format", help="table (plain full-width columns when not a terminal) | csv | json."),
    db: str = _RUN_OPTIONS["db"],
) -> None:
    """List the recorded sweeps with their status and trial counts."""
    from snnsweep.dashboards.text import show_sweeps

    _run_exit(show_sweeps(db, fmt))


@app.command("results")
def results_command(
    sweep: str = typer.Argument(..., help="Name of a recorded sweep."),
    top: int = typer.Option(10, "--top", help="How many best configurations to show."),
    fmt: str = typer.Option("table", "--format", help="table (plain full-width columns when not a terminal) | csv (one table) | json."),
    table: str = typer.Option(None, "--table", help="Only this table: crossings (Table 1), variants, emulator, best (the csv default); Optuna: best, trials, pareto."),
    db: str = _RUN_OPTIONS["db"],
) -> None:
    """For grids the reward-threshold crossings per simulation time and encoding (the paper's Table 1), the emulator, then the best configurations of a sweep."""
    from snnsweep.dashboards.text import show_results

    check_option("--top", top)  # --top 0 or -5 printed "no completed trials yet"
    _run_exit(show_results(sweep, db, top, fmt, table=table))


@app.command("export")
def export_command(
    sweep: str = typer.Argument(..., help="Name of a recorded sweep (see `snnsweep sweeps`)."),
    out: str = typer.Option(..., "--out", help="File to write: <name>.csv.gz (every trial's parameters and outcomes, no checkpoints)."),
    leave_out: list[str] = typer.Option([], "--leave-out", metavar="ARTIFACT",
                                        help="An artifact to leave out of the file, e.g. best.pt (a grid point's "
                                             "best-window weights, about 23 KB each); repeatable."),
    db: str = _RUN_OPTIONS["db"],
) -> None:
    """Write a sweep's results to one compact file that snnsweep reads back like the database (results.load_export)."""
    from snnsweep.results.export import export_sweep

    path = export_sweep(db, sweep, out, leave_out=leave_out)
    print(f"exported {sweep} to {path}")


@app.command("import")
def import_command(
    export: str = typer.Argument(..., help="A file `snnsweep export` wrote (<name>.csv.gz) of a grid or td3 sweep."),
    db: str = _RUN_OPTIONS["db"],
    storage: str = typer.Option("storage", "--storage", help="Folder for the spike rasters the export carries "
                                                             "(checkpoints/<sweep>/<trial>.raster.npz)."),
) -> None:
    """Recreate an exported sweep in a database (results kept, checkpoints not): `snnsweep resume` trains the rest."""
    from snnsweep.sweep.core import resume_hint
    from snnsweep.sweep.restore import import_sweep

    done = import_sweep(export, db, storage)
    counts = ", ".join(f"{n} {status}" for status, n in sorted(done.statuses.items()))
    print(f"imported {done.sweep}: {done.total} trials ({counts})")
    if done.statuses["pending"]:
        print(f"train the rest with `{resume_hint(done.sweep, db, storage)}`")


@app.command("query")
def query_command(
    sql: str = typer.Argument(..., help="One SQL statement, e.g. \"SELECT alpha, metric FROM snn_trials\"."),
    fmt: str = typer.Option("table", "--format", help="table | csv | json (csv and json stream every row)."),
    limit: int = typer.Option(None, "--limit", help="Rows the table shows (default 1000); it says how many it left out."),
    timeout: float = typer.Option(None, "--timeout", help="Seconds the statement may run (default 60; 0: no limit)."),
    db: str = _RUN_OPTIONS["db"],
) -> None:
    """Run one SQL statement on the results database, opened read-only (writes are refused); tables: snn_sweeps, snn_trials, snn_emulator_scores, snn_artifacts, snn_meta."""
    from snnsweep.sweep import commands

    _run_exit(commands.query(sql, db, fmt, limit, timeout))


# --- optuna (snnsweep.optuna.commands, snnsweep.optuna.search) ---
@app.command("optuna")
def optuna_command(
    env: str = typer.Argument(..., help="pendulum | hopper | halfcheetah | ant (sweeps/optuna-<env>.toml) or a .toml path."),
    trials: int = typer.Option(None, "--trials", help="The study's trial budget (default: the preset's); raising it continues the same study."),
    preset: str = typer.Option(None, "--preset", help="paper (default: 1e6 steps, 3 seeds) | quick (minutes) | smoke (seconds)."),
    concurrency: int = typer.Option(None, "--concurrency", help="Trials at once (default: one per CPU of the Ray cluster)."),
    name: str = _RUN_OPTIONS["name"], db: str = _RUN_OPTIONS["db"], storage: str = _RUN_OPTIONS["storage"],
    address: str = _RUN_OPTIONS["address"], device: str = _RUN_OPTIONS["device"],
    dashboards: str = _RUN_OPTIONS["dashboards"],
) -> None:
    """Optuna search (TPE, ASHA pruning; Ray Tune) of membrane parameters for a spiking TD3 actor; the study lives in the results database (optuna-dashboard <db url>); re-running resumes it, Ctrl-C stops cleanly (exit 130)."""
    from pathlib import Path

    from snnsweep.optuna.commands import run_optuna

    _run_exit(run_optuna(env, trials=trials, preset=preset, name=name, db=db, storage=Path(storage), address=address,
                         concurrency=concurrency, device=device, dashboards=Path(dashboards)))


# --- emulate, emulate-checkpoint (snnsweep.emulator) ---
def _print_emulator_score(title: str, result: dict, as_json: bool) -> None:
    import json

    from rich.console import Console
    from rich.table import Table

    from snnsweep.emulator.trials import summary_rows

    if as_json:
        print(json.dumps(result, indent=2))
        return
    table = Table(title=title, show_header=False)
    table.add_column(no_wrap=True)
    table.add_column(no_wrap=True)
    for label, value in summary_rows(result):
        table.add_row(label, value)
    console = Console()
    console.print(table)
    for note in result.get("notes", []):
        console.print(f"note: {note}")


@app.command("emulate")
def emulate_command(
    trial_id: int = typer.Argument(..., help="Trial id (see `snnsweep results` / snn_trials.id)."),
    episodes: int = typer.Option(10, "--episodes", help="Closed-loop episodes, run at once (seeds seed..seed+N-1)."),
    timing: str = typer.Option("chip", "--timing", help="Engine timing: chip (Lava's one-step delay per layer) | reference (no delay)."),
    seed: int = typer.Option(0, "--seed", help="First environment seed."),
    save: bool = typer.Option(False, "--save", help="Replace the trial's stored emulator score with this one."),
    as_json: bool = typer.Option(False, "--json", help="Print the full score as JSON."),
    db: str = _RUN_OPTIONS["db"],
) -> None:
    """Score one stored spiking model on the fixed-point neuromorphic emulator (energy figures are estimates)."""
    from snnsweep.emulator.trials import score_trial

    for option, value in (("trial id", trial_id), ("--episodes", episodes), ("--seed", seed)):
        check_option(option, value)
    result = score_trial(trial_id, episodes=episodes, timing=timing, db=db, save=save, seed=seed)
    _print_emulator_score(f"trial {trial_id} on the emulator", result, as_json)


@app.command("emulate-checkpoint")
def emulate_checkpoint_command(
    path: str = typer.Argument(..., help="A member checkpoint (.pt state dict), e.g. from a run folder."),
    config: str = typer.Option(..., "--config", help='JSON (or a JSON file): {"env_id", "sim_time", "timing", "readout", "encoding"}.'),
    sha256: str = typer.Option(None, "--sha256", help="Expected sha256 of the file."),
    episodes: int = typer.Option(10, "--episodes", help="Closed-loop episodes, run at once."),
    timing: str = typer.Option("chip", "--timing", help="Engine timing: chip | reference."),
    seed: int = typer.Option(0, "--seed", help="First environment seed."),
    as_json: bool = typer.Option(False, "--json", help="Print the full score as JSON."),
) -> None:
    """Score a checkpoint file on the emulator without a results database."""
    from snnsweep.emulator import load_checkpoint, score_checkpoint
    from snnsweep.emulator.trials import parse_config

    check_option("--episodes", episodes)
    check_option("--seed", seed)
    result = score_checkpoint(load_checkpoint(path, sha256), parse_config(config), episodes=episodes,
                              timing=timing, seed=seed)
    _print_emulator_score(path, result, as_json)


# --- report, serve (snnsweep.dashboards) ---
@app.command("report")
def report_command(
    sweeps: list[str] = typer.Argument(..., help="Recorded sweeps (see `snnsweep sweeps`); with --study, shell patterns such as 'td3-*' too.", metavar="SWEEP"),
    study: str = typer.Option(None, "--study", help="Gather the sweeps into one study page read against the paper: <out>/studies/<NAME>/index.html."),
    images: bool = typer.Option(False, "--images", help="Also write every figure as PNG and SVG (<page folder>/images/; needs Chromium)."),
    browser: str = typer.Option(None, "--browser", help="Chromium/Chrome for --images (default: $SNNSWEEP_BROWSER, else chromium on PATH)."),
    db: str = typer.Option(None, "--db", help=_DB_HELP),
    out: str = typer.Option("dashboards", "--out", help="Dashboards folder (<out>/<sweep>/index.html, <out>/index.html)."),
) -> None:
    """(Re)render sweeps' static Plotly dashboards (or one study of several sweeps) and the index; open offline."""
    from snnsweep.dashboards import render_study, render_sweep
    from snnsweep.sweep.interrupts import sigterm_as_interrupt

    sigterm_as_interrupt()  # `kill` ends a render as Ctrl-C does: the images' browser and temp folder go with it

    pages = [render_study(db, study, sweeps, out, images=images, browser=browser)] if study else [
        render_sweep(db, s, out, images=images, browser=browser) for s in sweeps]
    for page in pages:
        print(f"dashboard: {page}" + (f"  (images: {page.parent / 'images'})" if images else ""))


@app.command("serve")
def serve_command(
    out: str = typer.Option("dashboards", "--out", help="Dashboards folder to serve."),
    port: int = typer.Option(8000, "--port", help="TCP port (0: any free port)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to bind (default loopback only)."),
) -> None:
    """Serve the rendered dashboards over HTTP (default http://127.0.0.1:8000/) until Ctrl-C."""
    from snnsweep.dashboards import serve

    check_option("--port", port)
    serve(out, host, port)


def main() -> None:
    """Console entry point: user errors become one line on stderr and exit code 2; Ctrl-C is exit 130."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    # SQLAlchemy's pool logs a connection it could not close with a traceback, through logging's
    # last-resort handler when nothing is configured; a Ctrl-C while a command closes the database
    # printed that traceback before exit 130. The commands report their own errors: no last resort.
    logging.getLogger("sqlalchemy.pool").addHandler(logging.NullHandler())
    try:
        try:
            app()  # typer turns a Ctrl-C inside a command into exit 130
        finally:
            # The command has ended. Python's exit resets SIGINT to its default action before it finishes,
            # so a Ctrl-C in that window killed the process (exit -2, nothing said): ignore it from here on.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:  # arrived after the command, before the line above
        sys.exit(130)


if __name__ == "__main__":
    main()
