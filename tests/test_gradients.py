"""The hand-written backward passes against autograd on the same computation."""

import copy

import numpy as np
import pytest
import torch

from tdterm.train.learners import make_learner
from tdterm.train.learners.base import Transitions
from tdterm.train.learners.stacked import StackedMLP


@pytest.mark.parametrize("activation,out", [("relu", 1), ("relu", 5), ("tanh", 3)])
def test_stacked_backward_equals_autograd(activation, out):
    net = StackedMLP(
        2, 2, [7, 16, 16, out], generators=[torch.Generator().manual_seed(s) for s in (0, 1)], activation=activation
    )
    x = torch.randn(4, 9, 7, requires_grad=True)
    weight = torch.randn(4, 9, out)
    (net(x) * weight).sum().backward()  # autograd through the same layers
    want = [p.grad.clone() for p in net.params]
    y, cache = net.forward_cached(x.detach())
    torch.testing.assert_close(y, net(x).detach())
    net.grad.zero_()
    got_x = net.backward(cache, weight, input_grad=slice(3, None))
    for got, ref in zip(net.grads, want):
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got_x, x.grad[..., 3:], rtol=1e-5, atol=1e-6)
    # weights=False leaves the gradient buffer alone and still gives the input's.
    net.grad.fill_(7.0)
    got_x = net.backward(cache, weight, weights=False, input_grad=slice(None))
    assert bool((net.grad == 7.0).all())
    torch.testing.assert_close(got_x, x.grad, rtol=1e-5, atol=1e-6)


def test_bf16_outputs_keep_fp32_resolution():
    """A value near 500 has a bf16 spacing of 2 (8-bit significand); the output layer runs
    in fp32, so bf16 outputs stay within the hidden layers' rounding of the fp32 ones."""
    gens = lambda: [torch.Generator().manual_seed(s) for s in (0, 1)]  # noqa: E731
    nets = {p: StackedMLP(2, 2, [7, 64, 64, 1], generators=gens(), precision=p) for p in ("fp32", "bf16")}
    for net in nets.values():
        net.master[-1].fill_(500.0)  # the output bias
        net.refresh()
    x = torch.randn(4, 256, 7)
    want = nets["fp32"](x)
    for got in (nets["bf16"](x), nets["bf16"].forward_cached(x)[0]):
        assert got.dtype == torch.float32
        error = (got - want).abs()
        assert error.max() < 0.05, error.max()
        assert (got != got.to(torch.bfloat16).float()).float().mean() > 0.9  # not on bf16's grid


def _record_gradients(learner):
    """Each optimizer step's gradient, as the learner hands it over."""
    seen = []
    for opt in (learner.critic_opt, learner.actor_opt):
        step = opt.step

        def recording(mask, opt=opt, step=step):
            seen.append([g.clone() for _, g in opt.whole])
            step(mask)

        opt.step = recording
    return seen


@pytest.mark.parametrize("handler,precision", [("zero", "fp32"), ("underest", "fp32"), ("underest", "bf16")])
def test_sac_gradients_equal_autograd(handler, precision):
    learner = make_learner(
        "sac",
        5,
        2,
        handler=handler,
        lam=0.5,
        seed=[0, 1],
        capacity_hint=200,
        overrides={"learning_starts": 10**9, "hidden": 16, "batch_size": 32, "precision": precision, "init_alpha": 0.3},
    )
    rng = np.random.default_rng(0)
    for _ in range(100):
        learner.observe(
            Transitions(
                rng.standard_normal((2, 5)).astype(np.float32),
                rng.uniform(-1, 1, (2, 2)).astype(np.float32),
                rng.standard_normal(2).astype(np.float32),
                rng.standard_normal((2, 5)).astype(np.float32),
                rng.random(2) < 0.2,
                np.zeros(2, bool),
            ),
            np.ones(2, bool),
        )
    reference = copy.deepcopy(learner)
    got, want = _record_gradients(learner), _record_gradients(reference)
    for _ in range(3):
        learner.update(np.ones(2, bool))
        reference.reference_update(np.ones(2, bool))
    assert len(got) == len(want) == 6  # critic, actor (with the temperature) per update
    tol = {"rtol": 1e-4, "atol": 1e-6} if precision == "fp32" else {"rtol": 2e-2, "atol": 1e-3}
    for mine, ref in zip(got, want):
        for g, r in zip(mine, ref):
            assert r.abs().max() > 1e-4  # a gradient that is there
            torch.testing.assert_close(g, r, **tol)


@pytest.mark.parametrize("activation,depth", [("tanh", 3), ("tanh", 5), ("relu", 4)])
def test_numpy_backward_equals_autograd_at_any_depth(activation, depth):
    sizes = [6] + [12] * (depth - 1) + [3]
    net = StackedMLP(1, 2, sizes, generators=[torch.Generator().manual_seed(0)], activation=activation)
    obs = np.random.default_rng(0).standard_normal((9, 6)).astype(np.float32)
    weight = torch.randn(2, 9, 3)
    x = torch.from_numpy(obs).unsqueeze(0).expand(2, -1, -1)
    (net(x) * weight).sum().backward()
    want = [p.grad.clone() for p in net.params]
    cache: list = []
    out = net.numpy_forward(net.numpy_layers(), obs, cache=cache)
    assert len(cache) == depth
    np.testing.assert_allclose(out, net(x).detach().numpy(), rtol=1e-5, atol=1e-6)
    net.grad.fill_(7.0)
    grads = list(zip(*[iter([g.numpy() for g in net.grads])] * 2))
    net.numpy_backward(net.numpy_layers(), cache, weight.numpy(), grads)
    for got, ref in zip(net.grads, want):
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)


def test_bf16_relu_on_int16_bits_is_relu_bit_for_bit():
    """The bf16 ReLU and its mask run on the int16 view of the bits: the same numbers as
    torch's bf16 kernels, denormals, infinities and signed zeros included."""
    net = StackedMLP(1, 1, [3, 8, 1], generators=[torch.Generator().manual_seed(0)], precision="bf16")
    special = torch.tensor([0.0, -0.0, 1e-40, -1e-40, float("inf"), -float("inf"), 3.5, -3.5])
    x = torch.cat([special, torch.randn(4096) * 10]).to(torch.bfloat16)
    got = net._activate(x.clone())
    want = torch.relu(x)
    assert torch.equal(got, want)  # as numbers (+0 == -0)
    g = torch.randn(x.shape).to(torch.bfloat16)
    mask = torch.ops.aten.threshold_backward(g.view(torch.int16), got.view(torch.int16), 0).view(torch.bfloat16)
    assert torch.equal(mask.view(torch.int16), torch.ops.aten.threshold_backward(g, want, 0.0).view(torch.int16))


def test_bf16_backward_equals_bf16_autograd_exactly():
    """A bf16 net's hand-written backward takes the steps autograd takes on its forward
    (the fp32 output layer's gradient cast to bf16, then the ReLU mask) -- the same bits."""
    net = StackedMLP(2, 2, [7, 64, 64, 1], generators=[torch.Generator().manual_seed(s) for s in (0, 1)],
                     precision="bf16")  # fmt: skip
    x = torch.randn(4, 32, 7)
    weight = torch.randn(4, 32, 1)
    (net(x) * weight).sum().backward()
    want = [p.grad.float().clone() for p in net.params]
    _, cache = net.forward_cached(x)
    net.grad.zero_()
    net.backward(cache, weight)
    for got, ref in zip(net.grads, want):
        assert torch.equal(got, ref)


@pytest.mark.parametrize(
    "algorithm, overrides",
    [("sac", {"hidden": 32, "batch_size": 32, "learning_starts": 50, "buffer_size": 2000}),
     ("ppo", {"hidden": 16, "n_steps": 64, "minibatch_size": 32, "epochs": 2})],
)  # fmt: skip
def test_engine_autograd_trains_the_fast_paths_numbers_within_floating_point_tolerance(algorithm, overrides):
    """The losses as written (through autograd) and the fast path (gradients by hand): one
    update, so one run, within rounding; and the fast engine is the run's identity as before."""
    import math

    from tdterm.core.runs import RunConfig, run_key
    from tdterm.train.training import train

    def run(engine):
        config = RunConfig(algorithm, "underest", "pendulum-mujoco", "negative", 2, 12, test_episodes=3,
                           overrides={**overrides, "engine": engine})  # fmt: skip
        return config, train(config, diagnostics=False)

    (fast_config, fast), (slow_config, slow) = run("fast"), run("autograd")
    assert fast.env_steps == slow.env_steps and fast.episodes == slow.episodes
    assert math.isclose(fast.test_median, slow.test_median, rel_tol=1e-6)
    assert all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(fast.learning_curve, slow.learning_curve))
    assert fast.test_median != slow.test_median or fast.learning_curve != slow.learning_curve  # a path of its own
    plain = RunConfig(algorithm, "underest", "pendulum-mujoco", "negative", 2, 12, test_episodes=3, overrides=overrides)
    assert run_key(fast_config) == run_key(plain) != run_key(slow_config)
