"""Hidden checks for lab 02: further cases that students don't see in their notebook.

The oracles the visible checks ask for by name are defined here, with the grader. The hidden
cases reuse the visible checks' helpers (autograd scores from torch.distributions, closed-form
gradients of expectations, finite differences of the tail probability, the checks' own
standard errors) on shapes and settings the visible checks leave out: per-sample parameters,
a single sample, extreme spreads, a cosine objective, larger action sets with negative rewards,
thresholds in the tails, other dimensions and larger steps away from theta_old.
"""

from __future__ import annotations

import math

import numpy as np

from rlcourse.checks import call, register
from rlcourse.checks.lab02 import (
    PATHWISE_HINT,
    SURROGATE_HINT,
    Cosine,
    Linear,
    Quadratic,
    RewardTable,
    as_array,
    check_variance_scaling,
    random_gaussian,
    run_categorical_score,
    run_gaussian_score,
    run_is_surrogate,
    run_sf_categorical,
    run_sf_gaussian,
    run_step_gradient,
    run_torch_estimator,
    sf_gaussian_runner,
    through_the_samples,
    torch_runner,
)
from rlcourse.checks.oracles import oracle_def
from rlcourse.checks.toolkit import standard_errors

# ---------------------------------------------------------------------------------------------
# Oracles the visible checks ask for by name (rlcourse.checks.oracles): the per-sample terms of
# a correct estimator, from which a check takes the spread its estimate may have, and the
# importance-sampled surrogate's value and gradient in closed form.
# ---------------------------------------------------------------------------------------------

ORACLE_SAMPLES = 200_000  # samples drawn to estimate an estimator's spread


def score_function_terms(f, mean, log_std, rng, n: int = ORACLE_SAMPLES) -> np.ndarray:
    """``(n, 2d)`` terms ``f(x) [(x - mu) / sigma^2, ((x - mu) / sigma)^2 - 1]``."""
    std = np.exp(log_std)
    eps = rng.standard_normal((n, mean.shape[0]))
    fx = f.value(mean + std * eps)[:, None]
    return np.concatenate([fx * eps / std, fx * (eps**2 - 1)], axis=1)


def pathwise_terms(f, mean, log_std, rng, n: int = ORACLE_SAMPLES) -> np.ndarray:
    """``(n, 2d)`` terms ``[grad f(x), grad f(x) sigma eps]`` with ``x = mu + sigma eps``."""
    std = np.exp(log_std)
    eps = rng.standard_normal((n, mean.shape[0]))
    g = f.grad_x(mean + std * eps)
    return np.concatenate([g, g * std * eps], axis=1)


@oracle_def("lab02.standard_errors")
def standard_errors_oracle(f, mean, log_std, seed: int, n_samples: int, pathwise: bool):
    """The standard errors of a correct ``n_samples``-sample estimate of ``grad E[f]``."""
    terms = (pathwise_terms if pathwise else score_function_terms)(
        f, mean, log_std, np.random.default_rng(seed))
    return standard_errors(terms, n_samples)


def log_density(x, mean, log_std) -> np.ndarray:
    z = (x - mean) / np.exp(log_std)
    return (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


@oracle_def("lab02.is_surrogate")
def is_surrogate_oracle(x, f_values, old_mean, old_log_std, mean, log_std):
    """At ``theta``: the surrogate's value, with the inverted ratio and the log-ratio in its
    place, and its gradient; at ``theta_old``: the score-function estimate it equals there."""
    log_ratio = log_density(x, mean, log_std) - log_density(x, old_mean, old_log_std)
    std_old = np.exp(old_log_std)
    eps = (x - old_mean) / std_old
    weighted = (np.exp(log_ratio) * f_values)[:, None]
    z = (x - mean) / np.exp(log_std)
    return {
        "value": float(np.mean(np.exp(log_ratio) * f_values)),
        "inverted": float(np.mean(np.exp(-log_ratio) * f_values)),
        "log_ratio": float(np.mean(log_ratio * f_values)),
        "sf": np.concatenate([(f_values[:, None] * eps / std_old).mean(0),
                              (f_values[:, None] * (eps**2 - 1)).mean(0)]),
        "grad": np.concatenate([(weighted * z / np.exp(log_std)).mean(0),
                                (weighted * (z**2 - 1)).mean(0)]),
    }


@register("lab02.gaussian_score", hidden=True)
def hidden_gaussian_score(gaussian_score, *, seed: int = 0) -> int:
    rng = np.random.default_rng(2200 + seed)
    # One set of parameters per sample, as a policy's mean network gives.
    mean = rng.uniform(-1, 1, size=(6, 2))
    log_std = rng.uniform(-0.8, 0.8, size=(6, 2))
    x = mean + np.exp(log_std) * rng.standard_normal((6, 2))
    run_gaussian_score(gaussian_score, x, mean, log_std)
    # One sample in five dimensions, with very narrow and very wide coordinates.
    mean = rng.uniform(-1, 1, size=5)
    log_std = np.array([-3.0, -1.0, 0.5, 1.0, 2.0])
    x = mean + np.exp(log_std) * rng.standard_normal((1, 5)) * 3
    run_gaussian_score(gaussian_score, x, mean, log_std)
    return 2


@register("lab02.categorical_score", hidden=True)
def hidden_categorical_score(categorical_score, *, seed: int = 0) -> int:
    rng = np.random.default_rng(2300 + seed)
    # One row of logits per sample, some of them huge.
    logits = 3 * rng.standard_normal((5, 4))
    logits[1] += 800.0
    logits[3, 2] = -900.0
    run_categorical_score(categorical_score, rng.integers(0, 4, size=5), logits)
    # Two actions, one sample.
    run_categorical_score(categorical_score, np.array([1]), rng.standard_normal(2))
    return 2


@register("lab02.sf_gradient_gaussian", hidden=True)
def hidden_sf_gradient_gaussian(sf_gradient_gaussian, *, seed: int = 0) -> int:
    rng = np.random.default_rng(2400 + seed)
    mean, log_std = random_gaussian(rng, 2)
    cosine = Cosine(rng.uniform(0.5, 1.5, size=2))
    run_sf_gaussian(sf_gradient_gaussian, cosine, mean, log_std, 30000, 2400 + seed)
    mean, log_std = random_gaussian(rng, 1)
    run_sf_gaussian(sf_gradient_gaussian, Quadratic([1.5], [0.5]), mean, log_std, 30000,
                    2401 + seed)
    runner = sf_gaussian_runner(sf_gradient_gaussian, cosine, *random_gaussian(rng, 2))
    check_variance_scaling(runner, "sf_gradient_gaussian(cosine f, mean (2,), log_std (2,))",
                           seed + 50, small=2, large=50)
    return 3


@register("lab02.sf_gradient_categorical", hidden=True)
def hidden_sf_gradient_categorical(sf_gradient_categorical, *, seed: int = 0) -> int:
    rng = np.random.default_rng(2500 + seed)
    logits = 1.5 * rng.standard_normal(8)
    rewards = rng.uniform(-3, 1, size=8)
    run_sf_categorical(sf_gradient_categorical, rewards, logits, 30000, 2500 + seed)
    run_sf_categorical(sf_gradient_categorical, np.array([-1.0, 1.0]), np.array([0.3, -0.3]),
                       30000, 2501 + seed)

    def run(n_samples: int, s: int) -> np.ndarray:
        describe = f"sf_gradient_categorical(reward table f, logits (8,), n_samples={n_samples})"
        return as_array(call(sf_gradient_categorical, RewardTable(rewards), logits, n_samples,
                             np.random.default_rng(s), describe=describe), describe, (8,))

    check_variance_scaling(run, "sf_gradient_categorical(reward table f, logits (8,))",
                           seed + 50, small=2, large=50)
    return 3


@register("lab02.pathwise_gradient", hidden=True)
def hidden_pathwise_gradient(pathwise_gradient, *, seed: int = 0) -> int:
    rng = np.random.default_rng(2600 + seed)
    mean, log_std = random_gaussian(rng, 2)
    cosine = Cosine(rng.uniform(0.5, 1.5, size=2))
    run_torch_estimator(pathwise_gradient, "pathwise_gradient", cosine, mean, log_std, 20000,
                        2600 + seed, True, PATHWISE_HINT)
    mean, log_std = random_gaussian(rng, 4)
    run_torch_estimator(pathwise_gradient, "pathwise_gradient", Linear(rng.uniform(-1, 1, 4)),
                        mean, log_std, 5000, 2601 + seed, True, PATHWISE_HINT)
    check_variance_scaling(torch_runner(pathwise_gradient, "pathwise_gradient", cosine,
                                        *random_gaussian(rng, 2)),
                           "pathwise_gradient(cosine f, mean (2,), log_std (2,))", seed + 50,
                           small=2, large=50)
    return 3


@register("lab02.surrogate_gradient", hidden=True)
def hidden_surrogate_gradient(surrogate_gradient, *, seed: int = 0) -> int:
    rng = np.random.default_rng(2700 + seed)
    mean, log_std = random_gaussian(rng, 2)
    cosine = Cosine(rng.uniform(0.5, 1.5, size=2))
    run_torch_estimator(surrogate_gradient, "surrogate_gradient", cosine, mean, log_std, 30000,
                        2700 + seed, False, SURROGATE_HINT)
    mean, log_std = random_gaussian(rng, 1)
    linear = Linear([1.5], bias=-0.5)
    run_torch_estimator(surrogate_gradient, "surrogate_gradient", linear, mean, log_std, 30000,
                        2701 + seed, False, SURROGATE_HINT,
                        through_the_samples(linear, mean, log_std))
    check_variance_scaling(torch_runner(surrogate_gradient, "surrogate_gradient", cosine,
                                        *random_gaussian(rng, 2)),
                           "surrogate_gradient(cosine f, mean (2,), log_std (2,))", seed + 50,
                           small=2, large=50)
    return 3


@register("lab02.step_gradient", hidden=True)
def hidden_step_gradient(step_gradient, *, seed: int = 0) -> int:
    rng = np.random.default_rng(2800 + seed)
    n = 0
    # Thresholds in the tails, where few samples cross the step.
    for offset in (2.0 + rng.uniform(0, 0.5), -2.0 - rng.uniform(0, 0.5), 0.0):
        mean, log_std = random_gaussian(rng, 1)
        threshold = float(mean[0] + offset * math.exp(log_std[0]))
        run_step_gradient(step_gradient, threshold, float(mean[0]), float(log_std[0]), 40000,
                          2800 + seed + n)
        n += 1
    return n


@register("lab02.is_surrogate", hidden=True)
def hidden_is_surrogate(is_surrogate, *, seed: int = 0) -> int:
    rng = np.random.default_rng(2900 + seed)
    for d, size in ((1, 0.6), (3, 0.2)):
        old_mean, old_log_std = random_gaussian(rng, d)
        step = rng.uniform(-size, size, size=2 * d)
        run_is_surrogate(is_surrogate, old_mean, old_log_std, step, 500, 2900 + 10 * seed + d)
    return 8
