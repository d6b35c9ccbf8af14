"""Plotly dashboards of sweeps: the paper's figures and tables, Optuna's plots, emulator scores, a static site.

Public entry points: `render_sweep(db_url, sweep, out_dir)` and `render_index(db_url, out_dir)`
(site.py), `render_study(db_url, name, sweeps, out_dir)` (study.py: several sweeps against the
paper's published values, paper_values.py), `serve(out_dir, host, port)` (serve.py),
`write_figure(fig, path)` (images.py: PNG/SVG through headless Chromium). Figure builders are pure
functions of the trials frame of `snnsweep.results.load_trials`: grid.py (Section 3), td3.py
(Section 4), study.py, optuna_figs.py, emulator.py; the numbers behind the tables live in stats.py;
text.py prints `snnsweep results`.
"""
import importlib

# serve.py needs only the standard library: imported here, so `snnsweep serve` starts without
# pandas, pyarrow, plotly or SQLAlchemy (and without their thread pools in a long-lived server)
from snnsweep.dashboards.serve import serve

_LAZY = {"render_index": "site", "render_sweep": "site", "render_study": "study", "write_figure": "images"}


def __getattr__(name: str):  # noqa: ANN202  (PEP 562: the renderers are imported on first use)
    if name in _LAZY:
        return getattr(importlib.import_module(f"snnsweep.dashboards.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["render_index", "render_study", "render_sweep", "serve", "write_figure"]
