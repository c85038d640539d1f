"""The results wing: what was stored and what it says.

The results database (:mod:`.store`), Tables I and II with their underline test
(:mod:`.report`), the paper's claims (:mod:`.claims`, :mod:`.robot_claims`), why a verdict
differs (:mod:`.disagreements`), figures (:mod:`.plot`), which runs a report reads
(:mod:`.selection`) and export.

It imports the core wing only: reading results never needs a learner or a simulator
(``tests/test_layers.py``).
"""
