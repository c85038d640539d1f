"""Several networks of one shape -- the seeds of a grid cell, the twin critics -- as one.

A :class:`StackedMLP` holds ``rows`` MLPs of one shape (ReLU for SAC, tanh for PPO), layer
by layer in one flat fp32 buffer, so each layer of every row is one batched matrix product. Rows belong to
*members* (``rows_per_member`` each: 1 for an actor, 2 for twin critics); a member is one
seed's learner. Members never mix: each is initialised from its own generator, the batched
products compute each row on its own, and each member has its own Adam state and step count
(:class:`MemberAdam`), so a member's numbers do not depend on which other members share its
process. A member's slice of everything can be taken out and put back (checkpoints per seed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import numpy as np
import torch
from torch import Tensor

from tdterm.train.policy import numpy_mlp


class StackedMLP:
    """``rows`` MLPs (ReLU or tanh between layers) of the layer sizes ``sizes``; compute in fp32 or
    on bf16 copies."""

    def __init__(
        self,
        members: int,
        rows_per_member: int,
        sizes: Sequence[int],
        *,
        generators: Sequence[torch.Generator],
        precision: str = "fp32",
        trainable: bool = True,
        activation: str = "relu",
    ):
        if activation not in ("relu", "tanh"):
            raise ValueError(f"unknown activation {activation!r}")
        self.activation = activation
        self.members, self.rows_per_member = members, rows_per_member
        self.rows = rows = members * rows_per_member
        self.sizes = list(sizes)
        self.shapes = []
        for a, b in zip(self.sizes[:-1], self.sizes[1:]):
            self.shapes += [(a, b), (1, b)]
        self.numel = sum(rows * a * b for a, b in self.shapes)
        self.flat = torch.empty(self.numel)
        self.master = self._views(self.flat)  # fp32 (rows, a, b) blocks, the optimizer's copy
        with torch.no_grad():
            for m, gen in enumerate(generators):  # nn.Linear's init, member by member
                for j, block in enumerate(self.master):
                    bound = 1.0 / math.sqrt(self.shapes[j - j % 2][0])  # the layer's fan-in
                    block[self.member_rows(m)].uniform_(-bound, bound, generator=gen)
        self.bf16 = precision == "bf16"
        self.trainable = trainable
        # bf16 runs every layer's product on a bf16 copy but the last: the output layer is
        # small (one column for a critic) and stays fp32, weights and product, so that the
        # outputs -- values whose differences TD targets and the handlers read -- keep fp32's
        # resolution instead of bf16's 8-bit significand. ``split`` ends the bf16 part.
        self.split = self.numel - sum(self.rows * a * b for a, b in self.shapes[-2:])
        if self.bf16:
            self.flat_c = self.flat[: self.split].to(torch.bfloat16)
            self.grad_c = torch.empty(self.split, dtype=torch.bfloat16) if trainable else None
        else:
            self.flat_c = self.flat
            self.grad_c = None
        # The tensors the products run on: leaves of autograd that alias flat_c (or flat).
        self.params = [v.detach().requires_grad_(trainable) for v in self._compute_views(self.flat_c, self.flat)]
        # Gradient buffers only where the net trains (an actor's or critic's, not a target's).
        self.grad: Tensor | None = None
        self.grads: list[Tensor] | None = None
        self.grads_c: list[Tensor] | None = None
        if trainable:
            self.grad = torch.zeros(self.numel)
            self.grads = self._views(self.grad)
            if self.bf16:
                self.grads_c = self._compute_views(cast(Tensor, self.grad_c), self.grad)

    def _compute_views(self, low: Tensor, master: Tensor) -> list[Tensor]:
        """The blocks the products use: views of ``low`` (the bf16 copy, or the fp32 buffer
        itself) for every layer but the output layer, whose blocks are views of ``master``."""
        if low is master:
            return self._views(master)
        return self._views(low, self.shapes[:-2]) + self._views(master[self.split :], self.shapes[-2:])

    def _views(self, flat: Tensor, shapes: Sequence[tuple[int, int]] | None = None) -> list[Tensor]:
        out, offset = [], 0
        for a, b in self.shapes if shapes is None else shapes:
            n = self.rows * a * b
            out.append(flat[offset : offset + n].view(self.rows, a, b))
            offset += n
        return out

    def member_rows(self, m: int) -> slice:
        return slice(m * self.rows_per_member, (m + 1) * self.rows_per_member)

    def cast(self, x: Tensor) -> Tensor:
        return x.to(torch.bfloat16) if self.bf16 else x

    def __call__(self, x: Tensor, rows: slice | None = None) -> Tensor:
        """x: (rows, batch, in) -> (rows, batch, out) in fp32; ``rows`` picks a slice of the
        rows (x then has that many)."""
        params = self.params if rows is None else [p[rows] for p in self.params]
        last = len(params) // 2 - 1
        x = self.cast(x)
        act = torch.relu_ if self.activation == "relu" else torch.tanh
        for i in range(last + 1):
            if i == last and self.bf16:
                x = x.float()  # the output layer runs in fp32
            x = torch.baddbmm(params[2 * i + 1], x, params[2 * i])
            if i < last:
                # relu in place: baddbmm's backward does not need its output
                x = act(x) if torch.is_grad_enabled() else self._activate(x)
        return x

    def _activate(self, x: Tensor) -> Tensor:
        """The hidden activation in place. ReLU on bf16 runs on the bits viewed as int16:
        a bf16 number is negative exactly when its int16 is, so clamping the int16 at 0 is
        max(x, 0), bit for bit (-0 becomes +0, which no later sum can tell apart), in an
        integer kernel 4-5x faster than torch's bf16 ReLU here (measured: 48 against 223 us
        on a [16, 256, 256] tensor). The one difference is NaN: a negative NaN becomes 0,
        and a run with a NaN in its networks has diverged already."""
        if self.activation != "relu":
            return torch.tanh_(x)
        if x.dtype == torch.bfloat16:
            x.view(torch.int16).clamp_min_(0)
            return x
        return torch.relu_(x)

    @torch.no_grad()
    def forward_cached(self, x: Tensor) -> tuple[Tensor, list[Tensor]]:
        """The forward pass without autograd, and every layer's input for :meth:`backward`."""
        x = self.cast(x)
        inputs = []
        last = len(self.params) // 2 - 1
        low = None
        for i in range(last + 1):
            if i == last and self.bf16:
                low, x = x, x.float()
            inputs.append(x)
            x = torch.baddbmm(self.params[2 * i + 1], x, self.params[2 * i])
            if i < last:
                x = self._activate(x)
        if low is not None:
            inputs.append(low)  # the output layer's input in bf16 too, for backward's ReLU mask
        return x, inputs

    @torch.no_grad()
    def backward(
        self, inputs: Sequence[Tensor], grad: Tensor, *, weights: bool = True, input_grad: slice | None = None
    ) -> Tensor | None:
        """Backpropagate ``grad`` (d loss / d output) through the layers of a
        :meth:`forward_cached` pass, by hand: the weights' gradient goes straight into the
        flat fp32 gradient (``weights``); the gradient of the input's columns
        ``input_grad`` (a slice) is returned.

        Layer i computes a_i = h_i W_i + b_i on its input h_i (batch, in) per row, and
        h_{i+1} = act(a_i) for every layer but the last. With g = d loss / d a_i (batch, out):

            dW_i = h_i^T g,    db_i = sum over the batch of g,    d loss / d h_i = g W_i^T,

        and the next g down is d loss / d h_i times act'(a_{i-1}), read from the layer's input
        h_i = act(a_{i-1}): relu' = [h_i > 0] (``threshold_backward``), tanh' = 1 - h_i^2
        (``tanh_backward``). A critic's last layer has one output: its products are of
        vectors (``one_out``).

        Fewer, plainer operations than autograd's graph: measured, a SAC update lost about
        a fifth of its time to autograd's bookkeeping and to the strides it hands batched
        products, which make them copy their operands."""
        g = grad.float().contiguous()
        grads = self.grads_c if self.bf16 else self.grads
        assert grads is not None, "backward of a net that does not train"
        layers = len(self.params) // 2
        for i in range(layers - 1, -1, -1):
            h, w = inputs[i], self.params[2 * i]
            if self.bf16:
                g = g.to(w.dtype)  # fp32 through the output layer, then bf16
            one_out = w.shape[2] == 1  # the critics' last layer: products of a vector
            if weights:
                if one_out:
                    grads[2 * i].copy_(torch.bmm(g.transpose(1, 2), h).transpose(1, 2))
                else:
                    torch.bmm(h.transpose(1, 2), g, out=grads[2 * i])
                torch.sum(g, 1, keepdim=True, out=grads[2 * i + 1])
            if i == 0:
                if input_grad is None:
                    break
                w = w[:, input_grad]
            # The output layer of a bf16 ReLU net: its gradient goes on in bf16 from here.
            low = self.bf16 and self.activation == "relu" and i > 0 and g.dtype != torch.bfloat16
            if one_out and low:
                # Written as bf16 by the product itself: the fp32 product rounded to bf16, the
                # same bits as the product then a cast, in one pass instead of two.
                out = torch.empty(g.shape[0], g.shape[1], w.shape[1], dtype=torch.bfloat16)
                g = torch.mul(g, w.transpose(1, 2), out=out)
            elif one_out:
                g = g * w.transpose(1, 2)
            else:
                g = torch.bmm(g, w.transpose(1, 2))
                if low:
                    g = g.to(torch.bfloat16)  # before the mask, which commutes with rounding
            if i > 0:
                if self.activation == "relu" and g.dtype == torch.bfloat16:
                    # [h > 0] on the int16 bits of the bf16 input, as in _activate (h >= 0
                    # there): the same gradient bit for bit, in a faster kernel.
                    h = inputs[layers] if i == layers - 1 else h
                    g = torch.ops.aten.threshold_backward(g.view(torch.int16), h.view(torch.int16), 0)
                    g = g.view(torch.bfloat16)
                elif self.activation == "relu":
                    g = torch.ops.aten.threshold_backward(g, h, 0.0)
                else:
                    g = torch.ops.aten.tanh_backward(g, h)
        if weights and self.bf16:
            assert self.grad is not None and self.grad_c is not None
            self.grad[: self.split].copy_(self.grad_c)
        return g if input_grad is not None else None

    def requires_grad_(self, flag: bool) -> None:
        for p in self.params:
            p.requires_grad_(flag)

    def collect_grads(self) -> None:
        """Move the leaves' gradients into the flat fp32 gradient (one cat, one cast)."""
        grads = [p.grad.view(-1) if p.grad is not None else torch.zeros(p.numel(), dtype=p.dtype) for p in self.params]
        assert self.grad is not None, "gradients of a net that does not train"
        if self.bf16:
            assert self.grad_c is not None
            torch.cat(grads[:-2], out=self.grad_c)
            self.grad[: self.split].copy_(self.grad_c)
            torch.cat(grads[-2:], out=self.grad[self.split :])
        else:
            torch.cat(grads, out=self.grad)
        for p in self.params:
            p.grad = None

    def refresh(self) -> None:
        """After the fp32 master changed: refresh the bf16 copies (one cast)."""
        if self.bf16:
            with torch.no_grad():
                self.flat_c.copy_(self.flat[: self.split])

    def numpy_layers(self, m: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """NumPy views (in, out) / (1, out) of the fp32 master: member ``m``'s first row, or
        every row stacked ((rows, in, out) / (rows, 1, out)) when ``m`` is None."""
        if m is None:
            blocks = [block.numpy() for block in self.master]
        else:
            blocks = [block[m * self.rows_per_member].numpy() for block in self.master]
        return list(zip(blocks[0::2], blocks[1::2]))

    def numpy_forward(
        self, layers: Sequence[tuple[np.ndarray, np.ndarray]], x: np.ndarray, cache: list | None = None
    ) -> np.ndarray:
        """Inference on :meth:`numpy_layers` (a few microseconds a layer, against tens in torch's
        dispatcher); the views share memory with the master, so they never need refreshing.
        With ``cache`` (a list), every layer's input is appended to it, for :meth:`numpy_backward`."""
        return numpy_mlp(layers, x, self.activation, cache)

    def numpy_backward(
        self,
        layers: Sequence[tuple[np.ndarray, np.ndarray]],
        inputs: Sequence[np.ndarray],
        grad: np.ndarray,
        grads: Sequence[tuple[np.ndarray, np.ndarray]],
    ) -> None:
        """:meth:`backward` in NumPy, for every row of :meth:`numpy_layers` at once (any depth):
        ``inputs`` from :meth:`numpy_forward`'s cache, ``grad`` = d loss / d output (rows, batch,
        out), the weights' gradients written into ``grads`` ((weight, bias) pairs of NumPy views
        of the flat gradient). The same equations as :meth:`backward`."""
        g = grad
        for i in range(len(layers) - 1, -1, -1):
            h, (w, _), (gw, gb) = inputs[i], layers[i], grads[i]
            np.matmul(h.T if h.ndim == 2 else h.transpose(0, 2, 1), g, out=gw)  # dW = h^T g
            g.sum(1, keepdims=True, out=gb)  # db = sum over the batch of g
            if i == 0:
                break
            g = g @ w.transpose(0, 2, 1)  # dh = g W^T, then through the activation h = act(a):
            if self.activation == "tanh":
                g *= 1.0 - h * h  # tanh'(a) = 1 - h^2
            else:
                g *= h > 0  # relu'(a) = [h > 0]

    def member_blocks(self, m: int, flat: Tensor | None = None) -> list[Tensor]:
        """Member ``m``'s slice of every block of ``flat`` (default: the fp32 master), as views."""
        rows = self.member_rows(m)
        return [block[rows] for block in (self.master if flat is None else self._views(flat))]

    def member_state(self, m: int) -> list[Tensor]:
        rows = self.member_rows(m)
        return [block[rows].clone() for block in self.master]

    def load_member(self, m: int, state: Sequence[Tensor]) -> None:
        rows = self.member_rows(m)
        with torch.no_grad():
            for block, saved in zip(self.master, state):
                block[rows].copy_(saved)
        self.refresh()


class MemberAdam:
    """Adam (Kingma & Ba; torch's fused kernel) over the members of some :class:`StackedMLP` s
    and per-member scalars, each member with its own moments and step count.

    Moments live in flat buffers laid out like the parameters. With ``per_member`` (stacked
    learners), the kernel is always handed each stepping member's own slices, block by block,
    one call per distinct step count (one, in lockstep): an elementwise kernel's rounding can
    depend on where an element falls in the tensor it is given (its vectorized body or its
    scalar tail -- measured: Adam on a whole stacked buffer moved a member's last bias by an
    ulp against the same member alone), so a member must always be given the same tensors,
    whatever its companions. Without it (a learner of one member) the whole buffers go to one
    call. A member left out (``mask``) keeps its weights, moments and step count unchanged.
    """

    def __init__(
        self,
        nets: Sequence[StackedMLP],
        members: int,
        lr: float,
        eps: float = 1e-8,
        extra: Sequence[tuple[Tensor, Tensor]] | None = None,  # (members, ...) tensors
        betas: tuple[float, float] = (0.9, 0.999),
        per_member: bool = False,
    ):
        self.members, self.lr, self.eps, self.betas = members, lr, eps, betas
        self.per_member_kernels = per_member
        # (parameter, gradient) pairs of whole buffers, and each member's slices of them.
        self.whole: list[tuple[Tensor, Tensor]] = []
        self.per_member: list[list[tuple[Tensor, Tensor]]] = [[] for _ in range(members)]
        for net in nets:
            assert net.grad is not None and net.grads is not None, "an optimizer of a net that does not train"
            self.whole.append((net.flat, net.grad))
            for m in range(members):
                rows = net.member_rows(m)
                self.per_member[m] += [(p[rows], g[rows]) for p, g in zip(net.master, net.grads)]
        for value, grad in extra or ():  # per-member tensors: (members, ...) value and gradient
            self.whole.append((value.detach(), grad))
            for m in range(members):
                self.per_member[m].append((value.detach()[m : m + 1], grad[m : m + 1]))
        self.exp_avg = [torch.zeros_like(p) for p, _ in self.whole]
        self.exp_avg_sq = [torch.zeros_like(p) for p, _ in self.whole]
        self._moments_per_member: list[list[list[Tensor]]] = [[] for _ in range(members)]
        for moments in (self.exp_avg, self.exp_avg_sq):
            views: list[list[Tensor]] = [[] for _ in range(members)]
            for net_or_extra, buffer in zip(list(nets) + [None] * len(extra or ()), moments):
                for m in range(members):
                    if net_or_extra is None:
                        views[m].append(buffer[m : m + 1])
                    else:
                        rows = net_or_extra.member_rows(m)
                        views[m] += [v[rows] for v in net_or_extra._views(buffer)]
            for m in range(members):
                self._moments_per_member[m].append(views[m])
        self.steps = np.zeros(members, np.int64)
        self._step = torch.zeros(())

    def _kernel(self, pairs, exp_avg, exp_avg_sq, step: int) -> None:
        self._step.fill_(step)
        params = [p for p, _ in pairs]
        torch._fused_adam_(
            params,
            [g for _, g in pairs],
            exp_avg,
            exp_avg_sq,
            [],
            [self._step] * len(params),
            lr=self.lr,
            beta1=self.betas[0],
            beta2=self.betas[1],
            weight_decay=0.0,
            eps=self.eps,
            amsgrad=False,
            maximize=False,
        )

    @torch.no_grad()
    def step(self, mask: Sequence[bool] | np.ndarray) -> None:
        mask = np.asarray(mask, bool)
        if not self.per_member_kernels and mask.all() and (self.steps == self.steps[0]).all():
            self.steps += 1
            self._kernel(self.whole, self.exp_avg, self.exp_avg_sq, int(self.steps[0]))
            return
        stepping = np.flatnonzero(mask)
        self.steps[stepping] += 1
        if not self.per_member_kernels:
            for m in stepping:
                exp_avg, exp_avg_sq = self._moments_per_member[m]
                self._kernel(self.per_member[m], exp_avg, exp_avg_sq, int(self.steps[m]))
            return
        for count in np.unique(self.steps[stepping]):
            members = stepping[self.steps[stepping] == count]
            pairs, exp_avg, exp_avg_sq = [], [], []
            for m in members:
                pairs += self.per_member[m]
                exp_avg += self._moments_per_member[m][0]
                exp_avg_sq += self._moments_per_member[m][1]
            self._kernel(pairs, exp_avg, exp_avg_sq, int(count))

    def member_state(self, m: int) -> dict:
        exp_avg, exp_avg_sq = self._moments_per_member[m]
        return {
            "step": int(self.steps[m]),
            "exp_avg": [t.clone() for t in exp_avg],
            "exp_avg_sq": [t.clone() for t in exp_avg_sq],
        }

    def load_member(self, m: int, state: dict) -> None:
        exp_avg, exp_avg_sq = self._moments_per_member[m]
        for dst, src in zip(exp_avg + exp_avg_sq, state["exp_avg"] + state["exp_avg_sq"]):
            dst.copy_(src)
        self.steps[m] = state["step"]
