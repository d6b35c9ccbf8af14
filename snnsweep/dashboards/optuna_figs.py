"""Optuna sweeps: Optuna's own Plotly visualisations of a study, with titles that say what they show.

The figures come from `optuna.visualization` unchanged (history, parameter importance, parallel
coordinates, slice, Pareto front); this module only picks which apply to the study, labels the
objective, lets the page set their width, says how few trials an importance was fitted to, and turns
a figure Optuna cannot draw yet (e.g. importance with one trial) into a note. Optuna numbers trials
0, 1, ...; the tables show that number beside our database ids ("Optuna trial").
"""
from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING

import plotly.graph_objects as go

from snnsweep.dashboards import style
from snnsweep.dashboards.page import Block, Note

if TYPE_CHECKING:  # optuna is imported only when an Optuna sweep is rendered
    import optuna


def load_study(storage_url: str, study_name: str) -> optuna.Study | None:
    """The study in the results database (Optuna's own tables), or None if it does not exist (yet)."""
    import optuna

    try:
        return optuna.load_study(study_name=study_name, storage=storage_url)
    except KeyError:
        return None


def _complete(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    import optuna

    return study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))


def study_figures(study: optuna.Study, objective_names: list[str] | None = None) -> list[Block]:
    """Optuna's history, importance, parallel-coordinate, slice and (multi-objective) Pareto figures."""
    import optuna.visualization as ov

    n_obj = len(study.directions)
    # the sweep names its objectives with study.set_metric_names (e.g. return, spikes); else generic names
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # metric_names is marked experimental
        stored = getattr(study, "metric_names", None)
    names = objective_names or stored or (
        ["objective (return)"] if n_obj == 1 else [f"objective {i}" for i in range(n_obj)])
    done = _complete(study)
    if not done:
        return [Note(f"Study '{study.study_name}' has no completed trials yet.")]
    blocks: list[Block] = []
    per_target: list[tuple[str, Callable]] = [
        ("Optimisation history", ov.plot_optimization_history),
        ("Parameter importance (fANOVA)", ov.plot_param_importances),
        ("Parallel coordinates", ov.plot_parallel_coordinate),
        ("Slice plot", ov.plot_slice),
    ]
    for title, fn in per_target:
        for i in range(n_obj):
            # a multi-objective study needs a target per objective; a single one plots its value
            kw = {"target": (lambda t, i=i: t.values[i])} if n_obj > 1 else {}
            block = _safe(fn, study, f"{title} · {names[i]}", target_name=names[i], **kw)
            if fn is ov.plot_optimization_history and isinstance(block, go.Figure):
                block.update_xaxes(title_text="Optuna trial number (the tables' \"Optuna trial\" column)")
            blocks.append(block)
            if fn is ov.plot_param_importances and len(done) < FEW_FOR_IMPORTANCE:
                blocks.append(Note(importance_caveat(len(done)), "warn"))
    if n_obj > 1:
        blocks.append(_safe(ov.plot_pareto_front, study, "Pareto front", target_names=names))
    return blocks


FEW_FOR_IMPORTANCE = 20


def importance_caveat(n_complete: int) -> str:
    return (f"Parameter importance is fitted (fANOVA: a random forest) to only {n_complete} completed trial"
            f"{'s' if n_complete != 1 else ''}: with fewer than {FEW_FOR_IMPORTANCE} treat the ranking as a rough "
            "hint; another few trials can reorder it.")


def _safe(fn: Callable, study: optuna.Study, title: str, **kw) -> Block:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ExperimentalWarning and friends are not for the page
            fig = fn(study, **kw)
    except (ValueError, RuntimeError, ZeroDivisionError) as exc:
        return Note(f"{title}: not available yet ({exc}).")
    if not isinstance(fig, go.Figure) or not fig.data:
        return Note(f"{title}: not available yet (no data).")
    # Optuna sizes some figures in pixels (the slice plot: 300 px per parameter); the card sets the width
    fig.update_layout(width=None, autosize=True)
    return style.finish(fig, f"{title} — study {study.study_name}", height=int(fig.layout.height or 460))
