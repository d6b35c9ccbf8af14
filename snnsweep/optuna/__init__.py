"""Optuna searches of membrane parameters: spec.py (search specs, `OptunaSpec`), search.py (the study,
the Ray Tune trainable, the driver loop), commands.py (what `snnsweep optuna` and `resume` / `results`
of a search do).

Built on snnsweep.sweep (populations, executors, the worker's emulator scores, and sweep.core: the
claim, trial rows and records, interrupts); snnsweep.sweep never imports this package.
"""
