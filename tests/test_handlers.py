import pytest
import torch

from tdterm.core.handlers import HANDLERS, kappa_max, register_handler, td_target, underest_correction


def t(*xs):
    return torch.tensor(xs, dtype=torch.float64)


def target(r, v, v_next, handler, gamma, lam=0.5, terminated=True, bounds=None):
    return td_target(
        t(r), t(v), t(v_next), torch.tensor([terminated]), gamma=gamma, handler=handler, lam=lam, bounds=bounds
    ).item()


def test_kappa_max_worked_values():
    # gamma ((1 - sqrt(gamma)) / (1 - gamma))^2, worked out by hand
    assert kappa_max(0.9) == pytest.approx(0.2370064, rel=1e-6)
    assert kappa_max(0.99) == pytest.approx(0.2487453, rel=1e-6)
    assert kappa_max(0.5) == pytest.approx(0.1715729, rel=1e-6)
    with pytest.raises(ValueError):
        kappa_max(1.0)


@pytest.mark.parametrize(
    "r, v, v_next, gamma, lam, expected",
    [
        # dV' = 3 > 0, dVr = 10 - 5 = 5 > 0: bracket 0.9*3 + 5 = 7.7
        (1.0, 5.0, 8.0, 0.9, 0.5, 1 + 0.9 * 8 - 0.5 * 0.2370064 * 7.7),
        # dV' = -30 < 0, dVr = -100 + 50 = -50 < 0: bracket 30 + 0.99*50 = 79.5
        (-1.0, -50.0, -80.0, 0.99, 1.0, -1 - 0.99 * 80 - 0.2487453 * 79.5),
        # dV' = -1 < 0, dVr = 4 - 1 = 3 > 0: bracket 1 + 3 = 4
        (2.0, 1.0, 0.0, 0.5, 0.25, 2 - 0.25 * 0.1715729 * 4),
        # dV' = 3 > 0, dVr = -10 + 5 = -5 < 0: bracket 0.9*3 + 0.9*5 = 7.2
        (-1.0, -5.0, -2.0, 0.9, 0.5, -1 - 0.9 * 2 - 0.5 * 0.2370064 * 7.2),
    ],
)
def test_underest_against_hand_worked_cases(r, v, v_next, gamma, lam, expected):
    assert target(r, v, v_next, "underest", gamma, lam) == pytest.approx(expected, rel=1e-6)


def test_zero_and_ignore_at_terminal():
    assert target(1.5, 3.0, 7.0, "zero", 0.9) == 1.5
    assert target(1.5, 3.0, 7.0, "ignore", 0.9) == pytest.approx(1.5 + 0.9 * 7.0)


@pytest.mark.parametrize("handler", sorted(HANDLERS))
def test_non_terminal_transitions_always_bootstrap(handler):
    assert target(1.5, 3.0, 7.0, handler, 0.9, terminated=False) == pytest.approx(1.5 + 0.9 * 7.0)


@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
def test_lambda_zero_equals_ignore(gamma):
    g = torch.Generator().manual_seed(0)
    r, v, v2 = (torch.randn(64, generator=g) * 10 for _ in range(3))
    term = torch.rand(64, generator=g) < 0.5
    a = td_target(r, v, v2, term, gamma=gamma, handler="underest", lam=0.0)
    b = td_target(r, v, v2, term, gamma=gamma, handler="ignore")
    assert torch.equal(a, b)


@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
@pytest.mark.parametrize("lam", [0.1, 0.5, 1.0])
def test_correction_is_non_negative_and_underestimates(gamma, lam):
    g = torch.Generator().manual_seed(1)
    r, v, v2 = (torch.randn(1000, generator=g) * 50 for _ in range(3))
    u = underest_correction(r, v, v2, gamma, lam)
    assert (u >= 0).all()
    assert (u > 0).any()
    under = td_target(r, v, v2, torch.ones(1000, dtype=torch.bool), gamma=gamma, handler="underest", lam=lam)
    ignore = td_target(r, v, v2, torch.ones(1000, dtype=torch.bool), gamma=gamma, handler="ignore")
    assert (under <= ignore).all()


def test_correction_vanishes_in_a_stationary_state():
    gamma, r = 0.99, -0.7
    v = r / (1 - gamma)  # V = V' = r / (1 - gamma): the absorbing state's own value
    assert underest_correction(t(r), t(v), t(v), gamma, 0.5).item() == pytest.approx(0.0, abs=1e-9)
    assert target(r, v, v, "underest", gamma) == pytest.approx(v)


def test_bounds_clamp_inputs_and_target():
    bounds = (-10.0, 0.0)
    # V' = 50 is clamped to 0 before the rule: ignore gives r + gamma * 0.
    assert target(-1.0, -5.0, 50.0, "ignore", 0.9, bounds=bounds) == pytest.approx(-1.0)
    # A target below lo is lifted to lo, for non-terminal transitions too.
    assert target(-30.0, -5.0, -5.0, "zero", 0.9, terminated=False, bounds=bounds) == -10.0
    assert target(-30.0, -5.0, -5.0, "zero", 0.9, bounds=bounds) == -10.0
    # underest reads the clamped V: V = -100 -> -10, V' = -100 -> -10, r = -1, gamma 0.9:
    # dV' = 0, dVr = -10 + 10 = 0, so U~ = 0 and y = -1 + 0.9 * -10 = -10.
    assert target(-1.0, -100.0, -100.0, "underest", 0.9, bounds=bounds) == pytest.approx(-10.0)
    # Without bounds the formula stands as written and can leave the range.
    assert target(-1.0, -100.0, -100.0, "underest", 0.9) < -10.0 * 5


def test_target_carries_no_gradient():
    v = torch.tensor([1.0, 2.0], requires_grad=True)
    v2 = torch.tensor([3.0, 4.0], requires_grad=True)
    y = td_target(torch.ones(2), v, v2, torch.tensor([True, False]), gamma=0.9, handler="underest")
    assert not y.requires_grad


def test_unknown_handler_lists_known_ones():
    # Other tests may register handlers of their own: the three built-in ones must be listed.
    with pytest.raises(ValueError, match="unknown handler 'bogus'; known handlers: ") as info:
        target(1.0, 1.0, 1.0, "bogus", 0.9)
    known = str(info.value).split("known handlers: ")[1].split(", ")
    assert {"zero", "ignore", "underest"} <= set(known) and known == sorted(known)


def test_registered_handler_is_usable_by_name():
    name = "half-zero-test"
    if name not in HANDLERS:
        register_handler(name, lambda r, v, v2, g, lam: 0.5 * r, uses_value=False)
    assert target(4.0, 1.0, 1.0, name, 0.9) == 2.0
    with pytest.raises(ValueError, match="'half-zero-test' is defined twice: by module test_handlers"):
        register_handler(name, lambda r, v, v2, g, lam: r)
    assert HANDLERS[name].source["module"] == "test_handlers"
    assert HANDLERS["underest"].source["module"] == "tdterm.core.handlers"
