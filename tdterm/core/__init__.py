"""The core wing: what a run is, before anything trains or is stored.

Run identity (:mod:`.runs`), the terminal-value handlers (:mod:`.handlers`), the task table
(:mod:`.task_table`), plug-in loading (:mod:`.plugins`), the learners' hyperparameter
declarations (:mod:`.hyperparameters`) and the algorithm registry (:mod:`.algorithms`),
interval statistics (:mod:`.stats`), per-episode diagnostics as data (:mod:`.diagnostics`), the
machine's facts (:mod:`.machine`), provenance, process settings and atomic files.

It imports no other wing, and no torch, simulator or database at import time
(``tests/test_layers.py``).
"""
