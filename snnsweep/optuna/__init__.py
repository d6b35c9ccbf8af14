"""Optuna searches of membrane parameters, one job a module: spec.py (search specs, `OptunaSpec`),
space.py (the search space and the sampler), trainable.py (the Ray Tune trainable: the worker side),
study.py (the study in the results database, and how our rows follow it), recorder.py (our rows,
written from Tune's callbacks), tune_adapter.py (the searcher and ASHA rung seeding: every use of
Ray's private attributes), search.py (the driver), commands.py (what `snnsweep optuna` and
`resume` / `results` of a search do).

Built on snnsweep.sweep (populations, executors, the worker's emulator scores, sweep.core: the
claim, trial rows and records, and sweep.interrupts: Ctrl-C and SIGTERM); snnsweep.sweep never
imports this package.
"""
