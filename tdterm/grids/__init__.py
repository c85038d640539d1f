"""The grids wing: many runs, where they run and what they cost.

Grid specs and presets (:mod:`.grid`), estimates and this machine's calibration
(:mod:`.estimate`, :mod:`.calibrate`), launching and executing runs (:mod:`.launch`,
:mod:`.execution`), re-running stored results (:mod:`.verify`, :mod:`.replicate`).

It stands on the other three wings; only the command line (``tdterm_cli``) stands on it
(``tests/test_layers.py``).
"""
