"""Plotly dashboards of sweeps: the paper's figures and tables, Optuna's plots, emulator scores, a static site.

Public entry points: `render_sweep(db_url, sweep, out_dir)` and `render_index(db_url, out_dir)`
(site.py), `render_study(db_url, name, sweeps, out_dir)` (study.py: several sweeps against the
paper's published values, paper_values.py), `serve(out_dir, host, port)` (serve.py),
`write_figure(fig, path)` (images.py: PNG/SVG through headless Chromium). Figure builders are pure
functions of the trials frame of `snnsweep.results.load_trials`: grid.py (Section 3), td3.py
(Section 4), study.py, optuna_figs.py, emulator.py; the numbers behind the tables live in stats.py;
text.py prints `snnsweep results`.
"""
from snnsweep.dashboards.images import write_figure
from snnsweep.dashboards.serve import serve
from snnsweep.dashboards.site import render_index, render_sweep
from snnsweep.dashboards.study import render_study

__all__ = ["render_index", "render_study", "render_sweep", "serve", "write_figure"]
