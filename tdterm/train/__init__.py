"""The training wing: one run from its configuration to its result.

Environments (:mod:`.envs`, :mod:`.tasks`), the learners (:mod:`.learners`, with the terminal
handler as their plug-in point) and their saved policies (:mod:`.policy`), the training loop
(:mod:`.training`), test episodes (:mod:`.evaluation`), checkpoints, TensorBoard and the
Stable-Baselines3 integration.

It imports the core wing only; it knows nothing of databases or grids (``tests/test_layers.py``).
"""
