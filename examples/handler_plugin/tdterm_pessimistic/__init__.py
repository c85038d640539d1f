"""The 'pessimistic' terminal handler, an example tdterm plug-in.

    y = r + gamma min(V(s'), V(s)) - U~        (at terminal transitions)

The paper's analysis: at an episode's end the learner cannot tell whether the end state is
stationary, so V(s') is a guess, and a guess above what staying alive is worth is what makes
`ignore` over-value ending. Bootstrapping from the smaller of V(s') and V(s) never values the
end state above the state the agent left, and the paper's correction U~ (non-negative,
`tdterm.core.handlers.underest_correction`) then underestimates further, shrinking to 0 where
the end state is stationary (V(s') = V(s), r / (1 - gamma) = V(s)) -- where this handler
then agrees with `ignore` and `underest`.

The rule follows tdterm's contract (see tdterm.core.handlers): tensors in, a tensor out, no
gradient, no torch import at module import (the driver imports this module to check a grid).
"""

from tdterm.core.handlers import register_handler, underest_correction

__version__ = "0.1.0"


def pessimistic(reward, value, next_value, gamma, lam):
    return reward + gamma * next_value.minimum(value) - underest_correction(reward, value, next_value, gamma, lam)


register_handler(
    "pessimistic",
    pessimistic,
    uses_value=True,
    description="y = r + gamma min(V(s'), V(s)) - U~: never values the end above the state left",
)
