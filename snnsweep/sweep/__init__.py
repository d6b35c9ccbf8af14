"""Running sweeps: grid expansion, populations, executors (Ray, inline), the driver loop, progress; core.py is
what the grid driver and the Optuna search (snnsweep.optuna) share."""
