"""Stacked Q networks and the per-learner batched L-BFGS fit."""
import numpy as np
import pytest
import torch

from morl_control.learning.qfunction import (
    LbfgsSettings,
    MaskedMseEvaluator,
    NetworkSpec,
    fit_lbfgs_batched,
    forward,
    init_parameters,
    masked_mse,
)

SPEC = NetworkSpec(5, (20, 20), 2)


def regression_problem(k: int, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = torch.tensor(rng.uniform(size=(k, n, 5)), dtype=torch.float32)
    y = torch.stack([torch.sin(3 * x[..., 0]) + x[..., 4] ** 2, x[..., 1] * x[..., 4]], -1)
    return x, y


@pytest.fixture(autouse=True)
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)  # the learner fits under one thread (LearnerConfig.torch_threads)
    yield
    torch.set_num_threads(previous)


def test_forward_shape_and_learners_do_not_mix():
    theta = init_parameters(SPEC, [np.random.default_rng(i) for i in range(3)])
    assert theta.shape == (3, SPEC.n_params)
    x, _ = regression_problem(3, 7)
    out = forward(SPEC, theta, x)
    assert out.shape == (3, 7, 2)
    for k in range(3):
        torch.testing.assert_close(forward(SPEC, theta[k:k + 1], x[k:k + 1])[0], out[k], rtol=0, atol=1e-6)


def test_init_depends_only_on_each_learners_generator():
    batch = init_parameters(SPEC, [np.random.default_rng(s) for s in (4, 5)])
    alone = init_parameters(SPEC, [np.random.default_rng(5)])
    assert torch.equal(batch[1], alone[0])
    assert not torch.equal(batch[0], batch[1])


def test_batched_fit_equals_each_learner_fitted_alone():
    k, n = 4, 300
    x, y = regression_problem(k, n)
    mask = torch.ones(k, n)
    mask[2, 200:] = 0.0  # learner 2 has a smaller sample set (padding)
    theta0 = init_parameters(SPEC, [np.random.default_rng(i) for i in range(k)])
    settings = LbfgsSettings(max_iter=60)
    batch = fit_lbfgs_batched(SPEC, theta0, x, y, mask, settings)
    for j in range(k):
        alone = fit_lbfgs_batched(SPEC, theta0[j:j + 1], x[j:j + 1], y[j:j + 1], mask[j:j + 1], settings)
        assert int(alone.iterations[0]) == int(batch.iterations[j])
        assert torch.equal(alone.theta[0], batch.theta[j])  # bitwise on one thread (decisions L5)


def test_padding_rows_change_a_fit_by_rounding_only():
    k, n = 4, 300
    x, y = regression_problem(k, n)
    mask = torch.ones(k, n)
    mask[2, 200:] = 0.0
    theta0 = init_parameters(SPEC, [np.random.default_rng(i) for i in range(k)])
    # few steps: float32 rounding differences grow chaotically over many L-BFGS steps
    settings = LbfgsSettings(max_iter=10)
    padded = fit_lbfgs_batched(SPEC, theta0, x, y, mask, settings)
    unpadded = fit_lbfgs_batched(SPEC, theta0[2:3], x[2:3, :200], y[2:3, :200], mask[2:3, :200], settings)
    assert int(unpadded.iterations[0]) == int(padded.iterations[2])
    torch.testing.assert_close(unpadded.theta[0], padded.theta[2], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(forward(SPEC, unpadded.theta, x[2:3]), forward(SPEC, padded.theta[2:3], x[2:3]),
                               rtol=1e-4, atol=1e-5)


def test_fit_reaches_low_loss_like_torch_lbfgs_reference():
    x, y = regression_problem(1, 400, seed=3)
    mask = torch.ones(1, 400)
    theta0 = init_parameters(SPEC, [np.random.default_rng(0)])
    initial = float(masked_mse(SPEC, theta0, x, y, mask)[0])
    ours = fit_lbfgs_batched(SPEC, theta0, x, y, mask, LbfgsSettings(max_iter=200))
    reference_theta = theta0.clone().requires_grad_(True)
    optimizer = torch.optim.LBFGS([reference_theta], max_iter=200, history_size=10, line_search_fn="strong_wolfe",
                                  tolerance_grad=1e-6, tolerance_change=1e-9)

    def closure():
        optimizer.zero_grad()
        loss = masked_mse(SPEC, reference_theta, x, y, mask).sum()
        loss.backward()
        return loss

    optimizer.step(closure)
    reference = float(masked_mse(SPEC, reference_theta.detach(), x, y, mask)[0])
    assert float(ours.loss[0]) < 0.01 * initial
    assert float(ours.loss[0]) < 3.0 * reference + 1e-4


def test_learner_without_samples_keeps_its_parameters_and_stops():
    k, n = 2, 100
    x, y = regression_problem(k, n)
    mask = torch.ones(k, n)
    mask[1] = 0.0
    theta0 = init_parameters(SPEC, [np.random.default_rng(i) for i in range(k)])
    result = fit_lbfgs_batched(SPEC, theta0, x, y, mask, LbfgsSettings(max_iter=20))
    assert torch.equal(result.theta[1], theta0[1])
    assert int(result.iterations[1]) == 0 and int(result.iterations[0]) > 0


def test_iteration_bound_and_determinism():
    x, y = regression_problem(2, 200)
    mask = torch.ones(2, 200)
    theta0 = init_parameters(SPEC, [np.random.default_rng(i) for i in range(2)])
    a = fit_lbfgs_batched(SPEC, theta0, x, y, mask, LbfgsSettings(max_iter=7))
    b = fit_lbfgs_batched(SPEC, theta0, x, y, mask, LbfgsSettings(max_iter=7))
    assert torch.equal(a.theta, b.theta)
    assert int(a.iterations.max()) <= 7


def test_network_spec_rejects_bad_sizes():
    with pytest.raises(ValueError):
        NetworkSpec(5, (0,), 2)


SCALAR_SPEC = NetworkSpec(5, (20, 20), 1)  # the scalar-output variants' networks (matrix-vector output layer)


@pytest.mark.parametrize("spec", [SPEC, SCALAR_SPEC], ids=["vector_q", "scalar_q"])
def test_explicit_gradient_matches_autograd(spec):
    k, n = 3, 120
    x, y = regression_problem(k, n, seed=4)
    y = y[..., :spec.n_outputs]
    mask = torch.ones(k, n)
    mask[1, 90:] = 0.0
    theta = init_parameters(spec, [np.random.default_rng(i) for i in range(k)]) + 0.01
    evaluator = MaskedMseEvaluator(spec, x, y, mask)
    loss = evaluator.loss(theta)
    grad = evaluator.gradient()
    reference = theta.clone().requires_grad_(True)
    reference_loss = masked_mse(spec, reference, x, y, mask)
    (reference_grad,) = torch.autograd.grad(reference_loss.sum(), reference)
    torch.testing.assert_close(loss, reference_loss.detach(), rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(grad, reference_grad, rtol=1e-4, atol=1e-6)
    # a subset of learners, and the gradient of only some of them, give the same numbers
    rows = torch.tensor([2, 0])
    sub_loss = evaluator.loss(theta[rows], rows)
    sub_grad = evaluator.gradient(torch.tensor([1]))
    assert torch.equal(sub_loss, loss[rows]) and torch.equal(sub_grad[0], grad[0])


@pytest.mark.parametrize("spec", [SPEC, SCALAR_SPEC], ids=["vector_q", "scalar_q"])
@pytest.mark.parametrize("group_samples", [10 ** 6, 200, 1])
def test_learner_alone_in_a_batch_or_group_is_bitwise_the_same(spec, group_samples):
    k, n = 5, 90  # 90 samples: rows not 64-byte aligned in the batch (alignment-sensitive kernels would show)
    x, y = regression_problem(k, n, seed=5)
    y = y[..., :spec.n_outputs]
    mask = torch.ones(k, n)
    theta0 = init_parameters(spec, [np.random.default_rng(i) for i in range(k)])
    settings = LbfgsSettings(max_iter=15)
    batch = fit_lbfgs_batched(spec, theta0, x, y, mask, settings, max_group_samples=group_samples)
    for j in (0, 3):
        alone = fit_lbfgs_batched(spec, theta0[j:j + 1], x[j:j + 1], y[j:j + 1], mask[j:j + 1], settings)
        assert torch.equal(alone.theta[0], batch.theta[j]) and torch.equal(alone.loss[0], batch.loss[j])
        assert torch.equal(forward(spec, alone.theta, x[j:j + 1]), forward(spec, batch.theta, x)[j:j + 1])
    assert batch.learner_gradients <= batch.learner_losses <= k * batch.evaluations
