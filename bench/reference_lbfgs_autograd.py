"""The autograd reference of the learner's L-BFGS fit: the same algorithm with autograd gradients, every
line-search trial evaluating all K learners. The benchmarks measure it beside the learner's fit in one run
(bench_study.py, bench_learner.py); the learner uses morl_control.learning.qfunction.
"""
from __future__ import annotations

import torch

from morl_control.learning.qfunction import DTYPE, FitResult, LbfgsSettings, NetworkSpec, masked_mse


def _loss_and_grad(spec, theta, x, y, mask):
    theta = theta.detach().requires_grad_(True)
    loss = masked_mse(spec, theta, x, y, mask)
    (grad,) = torch.autograd.grad(loss.sum(), theta)  # learners share no parameter: grad of the sum is per-learner
    return loss.detach(), grad


def fit_lbfgs_batched_autograd(spec: NetworkSpec, theta0: torch.Tensor, x: torch.Tensor, y: torch.Tensor,
                      mask: torch.Tensor, settings: LbfgsSettings = LbfgsSettings()) -> FitResult:
    """Fit K networks at once by L-BFGS with backtracking (Armijo) line search, all state per learner.

    ``x (K, N, n_inputs)``, ``y (K, N, n_outputs)``, ``mask (K, N)`` (1 = sample belongs to learner k's
    set, 0 = padding). Learner k stops on its own when its gradient, loss change or step becomes
    negligible, or its line search fails; the others go on. Full batch, float32.
    """
    with torch.no_grad():
        theta = theta0.detach().clone().to(DTYPE)
        n_learners, n_params = theta.shape
        m = settings.history_size
        s_hist = theta.new_zeros(n_learners, m, n_params)
        y_hist = theta.new_zeros(n_learners, m, n_params)
        rho_hist = theta.new_zeros(n_learners, m)
        iterations = torch.zeros(n_learners, dtype=torch.long)
    loss, grad = _loss_and_grad(spec, theta, x, y, mask)
    evaluations = 1
    with torch.no_grad():
        active = grad.abs().amax(1) > settings.tolerance_grad
        first_step = torch.ones(n_learners, dtype=torch.bool)
        for _ in range(settings.max_iter):
            if not bool(active.any()):
                break
            # two-loop recursion, vectorized over learners; empty history slots have rho = 0 (no-ops)
            q = grad.clone()
            alphas = []
            for j in range(m - 1, -1, -1):
                a_j = rho_hist[:, j] * (s_hist[:, j] * q).sum(1)
                q -= a_j[:, None] * y_hist[:, j]
                alphas.append(a_j)
            alphas.reverse()
            ys_new = (s_hist[:, -1] * y_hist[:, -1]).sum(1)
            yy_new = (y_hist[:, -1] * y_hist[:, -1]).sum(1)
            scale = torch.where(rho_hist[:, -1] > 0, ys_new / yy_new.clamp_min(1e-30), torch.ones_like(ys_new))
            r = q * scale[:, None]
            for j in range(m):
                b_j = rho_hist[:, j] * (y_hist[:, j] * r).sum(1)
                r += s_hist[:, j] * (alphas[j] - b_j)[:, None]
            direction = -r
            slope = (grad * direction).sum(1)
            # not a descent direction (numerical breakdown): this learner is done
            active &= slope < -settings.tolerance_change
            if not bool(active.any()):
                break
            step = torch.where(first_step, (1.0 / grad.abs().sum(1)).clamp(max=1.0), torch.ones_like(slope))
            pending = active.clone()
            new_theta, new_loss, new_grad = theta.clone(), loss.clone(), grad.clone()
            for _ls in range(settings.max_line_search):
                trial = theta + torch.where(pending, step, torch.zeros_like(step))[:, None] * direction
                with torch.enable_grad():
                    trial_loss, trial_grad = _loss_and_grad(spec, trial, x, y, mask)
                evaluations += 1
                ok = pending & torch.isfinite(trial_loss) & (trial_loss <= loss + settings.armijo_c1 * step * slope)
                new_theta[ok], new_loss[ok], new_grad[ok] = trial[ok], trial_loss[ok], trial_grad[ok]
                pending &= ~ok
                if not bool(pending.any()):
                    break
                step = torch.where(pending, step * 0.5, step)
            moved = active & ~pending
            s_new = new_theta - theta
            y_new = new_grad - grad
            ys = (s_new * y_new).sum(1)
            store = moved & (ys > 1e-10)
            s_hist = torch.where(store[:, None, None], torch.cat([s_hist[:, 1:], s_new[:, None]], 1), s_hist)
            y_hist = torch.where(store[:, None, None], torch.cat([y_hist[:, 1:], y_new[:, None]], 1), y_hist)
            rho_new = (1.0 / ys.clamp_min(1e-10))[:, None]
            rho_hist = torch.where(store[:, None], torch.cat([rho_hist[:, 1:], rho_new], 1), rho_hist)
            loss_change = (loss - new_loss).abs()
            step_size = (s_new.abs().amax(1))
            theta, loss, grad = new_theta, new_loss, new_grad
            iterations += moved.long()
            first_step &= ~moved
            active = (moved & (grad.abs().amax(1) > settings.tolerance_grad)
                      & (loss_change > settings.tolerance_change) & (step_size > settings.tolerance_change))
    return FitResult(theta=theta, loss=loss, iterations=iterations, evaluations=evaluations)
