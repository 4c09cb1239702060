"""Lab 02's checks, beyond what tests/test_checks.py tests for every lab: the objectives'
closed-form gradients against autograd and enumeration, and correct variants that pass."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rlcourse.bridge import LoopbackBridge
from rlcourse.checks import run_check
from rlcourse.checks.lab02 import Cosine, Linear, Quadratic, RewardTable, Step, tail_probability


def test_an_unfinished_exercise_is_told_to_replace_the_stub():
    def sf_gradient_gaussian(f, mean, log_std, n_samples, rng):
        raise NotImplementedError()

    verdict = run_check("lab02.sf_gradient_gaussian", sf_gradient_gaussian)
    assert not verdict.passed
    assert "Replace `raise NotImplementedError()` with your code" in verdict.message


def test_a_student_class_returning_floats_is_told_to_return_a_tensor():
    def is_surrogate(mean, log_std, x, f_values, old_mean, old_log_std):
        return float(f_values.mean())

    verdict = run_check("lab02.is_surrogate", is_surrogate)
    assert not verdict.passed
    assert "return a 0-d torch tensor" in verdict.message


# The objectives the checks hand to student code: their closed forms are right.


def monte_carlo_gradient(f, mean, log_std, n=400_000, seed=0):
    """The pathwise gradient by torch autograd on many samples, as an independent check."""
    gen = torch.Generator().manual_seed(seed)
    m = torch.tensor(mean, requires_grad=True)
    s = torch.tensor(log_std, requires_grad=True)
    x = m + s.exp() * torch.randn((n, len(mean)), generator=gen, dtype=torch.float64)
    f(x).mean().backward()
    return np.concatenate([m.grad.numpy(), s.grad.numpy()])


@pytest.mark.parametrize("f", [Linear([1.0, -2.0], bias=0.5),
                               Quadratic([1.0, 0.5], [0.3, -1.0]),
                               Cosine([1.5, 0.7])], ids=["linear", "quadratic", "cosine"])
def test_closed_form_gradients_agree_with_autograd_on_many_samples(f):
    mean, log_std = np.array([0.4, -0.2]), np.array([-0.3, 0.2])
    exact = f.exact_gradient(mean, log_std)
    np.testing.assert_allclose(monte_carlo_gradient(f, mean, log_std), exact, atol=0.02)
    if isinstance(f, Linear):
        # E[w.x + b] = w.mean + b: exactly w for the mean and exactly 0 for log_std, where the
        # Monte-Carlo band alone would let any formula returning 0 pass.
        np.testing.assert_allclose(exact, np.r_[1.0, -2.0, 0.0, 0.0], atol=1e-12)
    else:  # the log-std half is tested by the band above only if it is far from 0
        assert (np.abs(exact[2:]) > 0.1).all(), exact


def test_step_gradient_of_the_tail_probability_is_the_density_at_the_threshold():
    mean, log_std, c = 0.3, np.log(0.7), 1.0
    grad = Step(c).exact_gradient(np.array([mean]), np.array([log_std]))
    z = (c - mean) / 0.7
    phi = np.exp(-0.5 * z**2) / np.sqrt(2 * np.pi)
    np.testing.assert_allclose(grad, [phi / 0.7, phi * z], rtol=1e-6)
    assert tail_probability(mean, mean, log_std) == pytest.approx(0.5)


def test_reward_table_gradient_and_spread_match_enumeration():
    table = RewardTable([1.0, -0.5, 2.0])
    logits = np.array([0.2, -1.0, 0.5])
    probs = np.exp(logits) / np.exp(logits).sum()
    terms = np.array([table.rewards[a] * (np.eye(3)[a] - probs) for a in range(3)])
    np.testing.assert_allclose(table.exact_gradient(logits), probs @ terms)
    np.testing.assert_allclose(table.per_sample_std(logits),
                               np.sqrt(probs @ (terms - probs @ terms) ** 2))


def test_objectives_record_what_they_saw_through_the_bridge():
    def student(f, x):
        return f(x)

    f = Quadratic([1.0], [0.0])
    x = np.array([[1.0], [2.0], [2.0]])
    out = LoopbackBridge({"student": student}).function("student")(f, x)
    np.testing.assert_allclose(out, [1.0, 4.0, 4.0])
    assert (f.n_calls, f.n_points, f.n_distinct) == (1, 3, 2)
    np.testing.assert_allclose(f.point_sum, [5.0])


def test_the_variance_check_passes_averages_and_names_estimates_that_do_not_shrink():
    from rlcourse.checks import CheckFailure
    from rlcourse.checks.lab02 import check_variance_scaling

    def averaged(n_samples, seed):
        return np.random.default_rng(seed).standard_normal((n_samples, 3)).mean(axis=0)

    def one_sample(n_samples, seed):
        return np.random.default_rng(seed).standard_normal(3)

    check_variance_scaling(averaged, "averaged", seed=0)
    with pytest.raises(CheckFailure, match="barely shrinks"):
        check_variance_scaling(one_sample, "one sample", seed=0)


def test_a_correct_float32_pathwise_gradient_passes():
    def pathwise_gradient(f, mean, log_std, n_samples, generator):
        mean = mean.float().requires_grad_(True)
        log_std = log_std.float().requires_grad_(True)
        eps = torch.randn((n_samples, mean.shape[0]), generator=generator)
        f(mean + log_std.exp() * eps).mean().backward()
        return mean.grad, log_std.grad

    verdict = run_check("lab02.pathwise_gradient", pathwise_gradient)
    assert verdict.passed, verdict.message
