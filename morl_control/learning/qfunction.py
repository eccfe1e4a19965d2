"""Stacked Q networks for K independent learners and a batched, per-learner L-BFGS fit.

Every learner k owns one flat float32 parameter vector ``theta[k]`` (shape ``(K, P)``); the forward
pass unflattens it into per-layer views and runs ``torch.baddbmm`` over the learner axis, so K
networks cost one set of batched matmuls. ``fit_lbfgs_batched`` is L-BFGS with everything kept per
learner (history, step size, Armijo acceptance, convergence): learner k's trajectory depends only on
its own data, so a learner fitted in a batch matches the same learner fitted alone.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

DTYPE = torch.float32


class _RowDot:
    """Row-wise dot products of ``(K, P)`` tensors into a reused product buffer.

    Elementwise product and row sum, not ``bmm``: a batch of one goes to a different BLAS kernel, which
    would make a learner fitted alone differ in the last bit from the same learner in a batch. The
    buffer avoids a fresh ``(K, P)`` temporary (a page-faulting allocation) per product.
    """

    def __init__(self, like: torch.Tensor):
        self._buffer = torch.empty_like(like)

    def __call__(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.mul(a, b, out=self._buffer).sum(1)


@dataclass(frozen=True)
class NetworkSpec:
    """A tanh MLP: ``n_inputs -> hidden... -> n_outputs`` (linear output layer)."""

    n_inputs: int
    hidden: tuple[int, ...]
    n_outputs: int

    def __post_init__(self) -> None:
        if self.n_inputs < 1 or self.n_outputs < 1 or any(int(h) < 1 for h in self.hidden):
            raise ValueError(f"network sizes must be positive, got {self}")

    @property
    def layer_sizes(self) -> list[tuple[int, int]]:
        """(fan_in, fan_out) of every affine layer."""
        sizes = [self.n_inputs, *self.hidden, self.n_outputs]
        return list(zip(sizes[:-1], sizes[1:], strict=True))

    @property
    def n_params(self) -> int:
        return sum(fi * fo + fo for fi, fo in self.layer_sizes)


@dataclass(frozen=True)
class EnsembleSpec:
    """``members`` networks of one shape whose outputs are averaged; parameters ``(K, members * P)``,
    member after member (member m of learner k is row ``k * members + m`` of the ``(K * members, P)`` view)."""

    member: NetworkSpec
    members: int = 1

    def __post_init__(self) -> None:
        if self.members < 1:
            raise ValueError(f"an ensemble needs at least one member, got {self.members}")

    @property
    def n_params(self) -> int:
        return self.members * self.member.n_params

    @property
    def n_inputs(self) -> int:
        return self.member.n_inputs

    @property
    def n_outputs(self) -> int:
        return self.member.n_outputs


def init_parameters(spec: NetworkSpec, rngs: Sequence[np.random.Generator]) -> torch.Tensor:
    """Fresh parameters ``(K, P)``, one row per generator: Glorot-uniform weights, zero biases.

    Drawn with each learner's own numpy generator so that the init of learner k does not depend on
    how many learners share the batch.
    """
    rows = []
    for rng in rngs:
        parts = []
        for fan_in, fan_out in spec.layer_sizes:
            bound = np.sqrt(6.0 / (fan_in + fan_out))
            parts.append(rng.uniform(-bound, bound, size=fan_in * fan_out))
            parts.append(np.zeros(fan_out))
        rows.append(np.concatenate(parts))
    return torch.as_tensor(np.stack(rows), dtype=DTYPE)


def forward(spec: NetworkSpec, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Outputs ``(K, N, n_outputs)`` of the K networks ``theta (K, P)`` on inputs ``x (K, N, n_inputs)``."""
    n_learners = theta.shape[0]
    offset = 0
    h = x
    layers = spec.layer_sizes
    for index, (fan_in, fan_out) in enumerate(layers):
        weight = theta[:, offset:offset + fan_in * fan_out].view(n_learners, fan_in, fan_out)
        offset += fan_in * fan_out
        bias = theta[:, offset:offset + fan_out].view(n_learners, 1, fan_out)
        offset += fan_out
        if fan_out == 1:  # matrix-vector: BLAS gemv results depend on memory alignment, a reduction does not
            h = (h * weight.transpose(1, 2)).sum(-1, keepdim=True).add_(bias)
        else:
            h = torch.baddbmm(bias, h, weight)
        if index < len(layers) - 1:
            h = torch.tanh(h)
    return h


def masked_mse(spec: NetworkSpec, theta: torch.Tensor, x: torch.Tensor, y: torch.Tensor,
               mask: torch.Tensor) -> torch.Tensor:
    """Per-learner loss ``(K,)``: mean over valid samples of the squared error summed over outputs."""
    err = (forward(spec, theta, x) - y).square().sum(-1) * mask
    return err.sum(-1) / mask.sum(-1).clamp_min(1.0)


@dataclass(frozen=True)
class FitResult:
    theta: torch.Tensor  # (K, P) fitted parameters
    loss: torch.Tensor  # (K,) final training loss
    iterations: torch.Tensor  # (K,) accepted L-BFGS steps per learner
    evaluations: int  # batched loss evaluations (calls, all evaluated learners together)
    learner_losses: int = 0  # loss (forward) evaluations summed over learners
    learner_gradients: int = 0  # gradient (backward) evaluations summed over learners


@dataclass(frozen=True)
class LbfgsSettings:
    """Bounds of the batched L-BFGS fit (per learner)."""

    max_iter: int = 150
    history_size: int = 10
    tolerance_grad: float = 1e-6
    tolerance_change: float = 1e-9
    max_line_search: int = 10
    armijo_c1: float = 1e-4


# Learners are fitted in groups of at most this many samples (K_group * N): a group's 50-wide
# activation buffers (~3 MB) then stay in the core's L2 cache (measured fastest on a 2-core x86_64 VM,
# see docs/decisions/learner.md), and memory stays bounded for large fits. Learners are independent and a learner's
# numbers do not depend on its group, so the grouping does not change results (tested bitwise).
MAX_GROUP_SAMPLES = 16384
# ... and of at most this many L-BFGS history floats (K_group * 2 * history_size * P, 8 MB): with
# small N the two-loop recursion over the history, not the network, is what has to stay in cache.
MAX_GROUP_HISTORY_FLOATS = 1 << 21


class MaskedMseEvaluator:
    """``masked_mse`` and its gradient for K networks by an explicit forward/backward pass.

    No autograd. Activations are kept feature-major, ``(K, width + 1, N)``, with a constant row of ones
    under the ``width`` unit rows: the bias is then the last row of each layer's ``(fan_in + 1, fan_out)``
    block of ``theta`` (weights, then bias, as stored), so every layer is one batched matmul forward
    (``W_aug^T @ h_aug``), and the weight *and* bias gradient is one matmul (``h_aug @ delta^T``) written
    straight into the flat ``(K, P)`` gradient; tanh and its derivative run on contiguous blocks. The
    buffers are allocated once per fit. ``loss(theta, rows)`` evaluates only learners ``rows`` (all when
    None); ``gradient(select)`` differentiates the last ``loss`` call, optionally only for the positions
    ``select`` of its rows, so a line search pays a backward pass only for accepted trials. Every
    learner's numbers depend only on its own rows (batched matmuls are per learner).
    """

    def __init__(self, spec: NetworkSpec, x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor):
        self.spec = spec
        n_learners, n_samples = x.shape[:2]
        ones = torch.ones(n_learners, n_samples, 1, dtype=DTYPE)
        self.x = torch.cat([x.to(DTYPE), ones], 2).transpose(1, 2).contiguous()  # (K, n_inputs + 1, N)
        self.y = y.to(DTYPE).transpose(1, 2).contiguous()  # (K, n_outputs, N)
        mask = mask.to(DTYPE)
        self.mask = mask[:, None, :].contiguous()  # (K, 1, N)
        self.count = mask.sum(-1).clamp_min(1.0)  # (K,)
        self._blocks = []  # (offset, fan_in, fan_out) of each layer's (fan_in + 1, fan_out) block
        offset = 0
        for fan_in, fan_out in spec.layer_sizes:
            self._blocks.append((offset, fan_in, fan_out))
            offset += (fan_in + 1) * fan_out
        # Every large intermediate lives in a buffer allocated here: fresh multi-MB tensors per call
        # would page-fault on first touch, which costs as much as the matmuls themselves.
        new = lambda *shape: torch.empty(n_learners, *shape, n_samples, dtype=DTYPE)  # noqa: E731
        self._activations = [torch.ones(n_learners, width + 1, n_samples, dtype=DTYPE) for width in spec.hidden]
        self._output = new(spec.n_outputs)
        self._deltas = [new(width) for width in (*spec.hidden, spec.n_outputs)]
        self._picked_inputs = [torch.empty_like(t) for t in (self.x, *self._activations)]
        self._picked_y, self._picked_mask, self._picked_err = new(spec.n_outputs), new(1), new(spec.n_outputs)
        # A scalar output layer is a matrix-vector product, and BLAS gemv results depend on the operands'
        # memory alignment (a learner would differ alone and in a batch). It runs as a matrix-matrix
        # product padded with a zero second output (gemm packs its operands: alignment-independent).
        self._vector_output = spec.n_outputs == 1
        if self._vector_output:
            last_in = spec.layer_sizes[-1][0] + 1
            self._padded_weight = torch.zeros(n_learners, last_in, 2, dtype=DTYPE)
            self._padded_output = new(2)
            self._padded_delta = torch.zeros(n_learners, 2, n_samples, dtype=DTYPE)  # row 1 stays zero
            self._padded_grad = torch.empty(n_learners, last_in, 2, dtype=DTYPE)
        self._last: tuple | None = None
        self.calls = 0
        self.learner_losses = 0
        self.learner_gradients = 0

    def _block(self, theta: torch.Tensor, index: int) -> torch.Tensor:
        offset, fan_in, fan_out = self._blocks[index]
        return theta[:, offset:offset + (fan_in + 1) * fan_out].view(theta.shape[0], fan_in + 1, fan_out)

    @staticmethod
    def _take(source: torch.Tensor, rows: torch.Tensor, buffer: torch.Tensor) -> torch.Tensor:
        return torch.index_select(source, 0, rows, out=buffer[:len(rows)])

    def loss(self, theta: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Loss ``(k,)`` of parameters ``theta (k, P)`` for learners ``rows`` (k indices; None: all K)."""
        if rows is None:
            x, y, mask, count = self.x, self.y, self.mask, self.count
        else:
            x, y = self._take(self.x, rows, self._picked_inputs[0]), self._take(self.y, rows, self._picked_y)
            mask, count = self._take(self.mask, rows, self._picked_mask), self.count.index_select(0, rows)
        k = theta.shape[0]
        h = x
        n_layers = len(self._blocks)
        for index in range(n_layers):
            weight_t = self._block(theta, index).transpose(1, 2)  # (k, fan_out, fan_in + 1)
            if index < n_layers - 1:
                buffer = self._activations[index][:k]
                units = buffer[:, :-1]
                torch.bmm(weight_t, h, out=units)
                units.tanh_()
                h = buffer
            elif self._vector_output:
                padded = self._padded_weight[:k]
                padded[:, :, :1].copy_(self._block(theta, index))
                h = torch.bmm(padded.transpose(1, 2), h, out=self._padded_output[:k])[:, :1]
            else:
                h = torch.bmm(weight_t, h, out=self._output[:k])
        err = h.sub_(y).mul_(mask)  # masked residual (k, n_outputs, N); padding columns are exactly 0
        loss = err.square().sum(1).sum(1) / count
        self._last = (theta, x, err, count)
        self.calls += 1
        self.learner_losses += k
        return loss

    def gradient(self, select: torch.Tensor | None = None) -> torch.Tensor:
        """Gradient ``(k', P)`` of the last ``loss`` call, for its row positions ``select`` (None: all)."""
        if self._last is None:
            raise RuntimeError("gradient() needs a preceding loss() call")
        theta, x, err, count = self._last
        k = theta.shape[0]
        inputs = [x, *(a[:k] for a in self._activations)]
        if select is not None:
            theta, count = theta.index_select(0, select), count.index_select(0, select)
            err = self._take(err, select, self._picked_err)
            # the picked inputs' buffers may hold x itself (a subset loss call): pick x from its source
            inputs = [self._take(t, select, buffer)
                      for t, buffer in zip(inputs[1:], self._picked_inputs[1:], strict=True)]
            inputs.insert(0, x.index_select(0, select))
        k = theta.shape[0]
        grad = theta.new_empty(theta.shape)
        n_layers = len(self._blocks)
        delta = torch.mul(err, (2.0 / count)[:, None, None], out=self._deltas[-1][:k])  # d loss / d output
        for index in range(n_layers - 1, -1, -1):
            fan_in = self._blocks[index][1]
            weights = self._block(theta, index)[:, :fan_in]
            if index == n_layers - 1 and self._vector_output:
                padded = self._padded_delta[:k]
                padded[:, :1].copy_(delta)
                product = torch.bmm(inputs[index], padded.transpose(1, 2), out=self._padded_grad[:k])
                self._block(grad, index).copy_(product[:, :, :1])
                if index > 0:  # an outer product: one multiplication per element, exact
                    back = torch.mul(weights, delta, out=self._deltas[index - 1][:k])
            else:
                torch.bmm(inputs[index], delta.transpose(1, 2), out=self._block(grad, index))
                if index > 0:
                    back = torch.bmm(weights, delta, out=self._deltas[index - 1][:k])
            if index > 0:
                delta = torch.ops.aten.tanh_backward.grad_input(back, inputs[index][:, :fan_in], grad_input=back)
        self.learner_gradients += k
        return grad


def _two_loop_direction(grad: torch.Tensor, s_hist: torch.Tensor, y_hist: torch.Tensor, rho_hist: torch.Tensor,
                        newest: torch.Tensor, dot: _RowDot) -> torch.Tensor:
    """L-BFGS direction ``-H grad`` for every learner; histories are per-learner rings (newest slot given).

    Empty slots have rho = 0 and are no-ops, so learners with different history lengths share the loop.
    """
    n_learners, m, n_params = s_hist.shape
    if bool((newest == newest[0]).all()):  # the usual case: every learner stored in step, no reordering copy
        slots = [(int(newest[0]) - j) % m for j in range(m)]
        return _two_loop(grad, [s_hist[:, i] for i in slots], [y_hist[:, i] for i in slots],
                         [rho_hist[:, i] for i in slots], dot)
    ring = torch.arange(m)
    order = (ring[:, None] - ring[None, :] + m) % m  # order[newest]: slots newest first (tiny table)
    flat = (torch.arange(n_learners) * m)[:, None] + order[newest]  # (K, m) rows of the (K * m, P) views
    flat = flat.reshape(-1)
    s_ord = s_hist.view(-1, n_params).index_select(0, flat).view(n_learners, m, n_params)
    y_ord = y_hist.view(-1, n_params).index_select(0, flat).view(n_learners, m, n_params)
    rho_ord = rho_hist.view(-1).index_select(0, flat).view(n_learners, m)
    return _two_loop(grad, list(s_ord.unbind(1)), list(y_ord.unbind(1)), list(rho_ord.unbind(1)), dot)


def _two_loop(grad: torch.Tensor, s: list[torch.Tensor], y: list[torch.Tensor], rho: list[torch.Tensor],
              dot: _RowDot) -> torch.Tensor:
    """Two-loop recursion over history pairs given newest first, each ``(K, P)`` / rho ``(K,)``."""
    m = len(s)
    q = grad.clone()
    alphas: list[torch.Tensor] = []
    for j in range(m):
        alphas.append(rho[j] * dot(s[j], q))
        q.addcmul_(y[j], alphas[j][:, None], value=-1.0)
    ys_new = dot(s[0], y[0])
    yy_new = dot(y[0], y[0])
    scale = torch.where(rho[0] > 0, ys_new / yy_new.clamp_min(1e-30), torch.ones_like(ys_new))
    r = q.mul_(scale[:, None])
    for j in range(m - 1, -1, -1):
        b_j = rho[j] * dot(y[j], r)
        r.addcmul_(s[j], (alphas[j] - b_j)[:, None])
    return r.neg_()


def fit_lbfgs_batched(spec: NetworkSpec, theta0: torch.Tensor, x: torch.Tensor, y: torch.Tensor,
                      mask: torch.Tensor, settings: LbfgsSettings = LbfgsSettings(),
                      max_group_samples: int | None = None) -> FitResult:
    """Fit K networks at once by L-BFGS with backtracking (Armijo) line search, all state per learner.

    ``x (K, N, n_inputs)``, ``y (K, N, n_outputs)``, ``mask (K, N)`` (1 = sample belongs to learner k's
    set, 0 = padding). Learner k stops on its own when its gradient, loss change or step becomes
    negligible, or its line search fails; the others go on. Full batch, float32. Line-search trials
    evaluate only the learners still searching, and the gradient only where the trial is accepted.
    Learners are fitted in groups of at most ``max_group_samples`` samples (K_group * N) and
    ``MAX_GROUP_HISTORY_FLOATS`` history floats (default ``MAX_GROUP_SAMPLES``); the grouping does not change
    any learner's numbers.
    """
    n_learners, n_samples = x.shape[:2]
    max_group_samples = MAX_GROUP_SAMPLES if max_group_samples is None else max_group_samples
    history_floats = 2 * settings.history_size * theta0.shape[1]
    group = max(1, min(n_learners, max_group_samples // max(n_samples, 1), MAX_GROUP_HISTORY_FLOATS // history_floats))
    if group >= n_learners:
        return _fit_group(spec, theta0, x, y, mask, settings)
    parts = [_fit_group(spec, theta0[i:i + group], x[i:i + group], y[i:i + group], mask[i:i + group], settings)
             for i in range(0, n_learners, group)]
    return FitResult(theta=torch.cat([p.theta for p in parts]), loss=torch.cat([p.loss for p in parts]),
                     iterations=torch.cat([p.iterations for p in parts]),
                     evaluations=sum(p.evaluations for p in parts),
                     learner_losses=sum(p.learner_losses for p in parts),
                     learner_gradients=sum(p.learner_gradients for p in parts))


def _fit_group(spec: NetworkSpec, theta0: torch.Tensor, x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor,
               settings: LbfgsSettings) -> FitResult:
    with torch.no_grad():
        evaluator = MaskedMseEvaluator(spec, x, y, mask)
        theta = theta0.detach().to(DTYPE).clone()
        n_learners, n_params = theta.shape
        m = settings.history_size
        s_hist = theta.new_zeros(n_learners, m, n_params)
        y_hist = theta.new_zeros(n_learners, m, n_params)
        rho_hist = theta.new_zeros(n_learners, m)
        newest = torch.full((n_learners,), m - 1, dtype=torch.long)  # ring slot of the latest pair
        iterations = torch.zeros(n_learners, dtype=torch.long)
        dot = _RowDot(theta)
        loss = evaluator.loss(theta)
        grad = evaluator.gradient()
        active = grad.abs().amax(1) > settings.tolerance_grad
        first_step = torch.ones(n_learners, dtype=torch.bool)
        for _ in range(settings.max_iter):
            if not bool(active.any()):
                break
            direction = _two_loop_direction(grad, s_hist, y_hist, rho_hist, newest, dot)
            slope = dot(grad, direction)
            # not a descent direction (numerical breakdown): this learner is done
            active &= slope < -settings.tolerance_change
            if not bool(active.any()):
                break
            step = torch.where(first_step, (1.0 / grad.abs().sum(1)).clamp(max=1.0), torch.ones_like(slope))
            pending = active.clone()
            new_theta, new_loss, new_grad = theta.clone(), loss.clone(), grad.clone()
            for _ls in range(settings.max_line_search):
                rows = pending.nonzero().squeeze(1)
                everyone = len(rows) == n_learners
                if everyone:
                    trial = theta + step[:, None] * direction
                else:
                    trial = theta[rows] + step[rows, None] * direction[rows]
                trial_loss = evaluator.loss(trial, None if everyone else rows)
                armijo = loss[rows] + settings.armijo_c1 * step[rows] * slope[rows]
                ok = torch.isfinite(trial_loss) & (trial_loss <= armijo)
                if bool(ok.any()):
                    accepted = ok.nonzero().squeeze(1)
                    all_ok = len(accepted) == len(rows)
                    trial_grad = evaluator.gradient(None if all_ok else accepted)
                    target = rows if all_ok else rows[accepted]
                    new_theta[target] = trial if all_ok else trial[accepted]
                    new_loss[target] = trial_loss if all_ok else trial_loss[accepted]
                    new_grad[target] = trial_grad
                    pending[target] = False
                if not bool(pending.any()):
                    break
                step = torch.where(pending, step * 0.5, step)
            moved = active & ~pending
            s_new = new_theta - theta
            y_new = new_grad - grad
            ys = dot(s_new, y_new)
            store = moved & (ys > 1e-10)
            if bool(store.any()):
                stored = store.nonzero().squeeze(1)
                slot = (newest[stored] + 1) % m
                s_hist[stored, slot] = s_new[stored]
                y_hist[stored, slot] = y_new[stored]
                rho_hist[stored, slot] = 1.0 / ys[stored].clamp_min(1e-10)
                newest[stored] = slot
            loss_change = (loss - new_loss).abs()
            step_size = s_new.abs().amax(1)
            theta, loss, grad = new_theta, new_loss, new_grad
            iterations += moved.long()
            first_step &= ~moved
            active = (moved & (grad.abs().amax(1) > settings.tolerance_grad)
                      & (loss_change > settings.tolerance_change) & (step_size > settings.tolerance_change))
    return FitResult(theta=theta, loss=loss, iterations=iterations, evaluations=evaluator.calls,
                     learner_losses=evaluator.learner_losses, learner_gradients=evaluator.learner_gradients)
