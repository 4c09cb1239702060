"""Visible checks for lab 02: score functions, score-function and pathwise gradient estimates,
the gradient of a step, and the importance-sampled surrogate.

The oracles are independent of the reference solution: per-sample scores from
``torch.distributions`` and autograd, closed-form gradients of expectations (linear, quadratic,
cosine, step and reward-table objectives), finite differences of the Gaussian tail probability
written with ``math.erfc``, and standard errors of a correct estimator from 200 000 of its
terms (asked of the hidden checks' oracles by name, or read from the answers recorded for the
notebook's seeds, like the importance-sampled surrogate's closed forms). Estimates
are compared with the closed forms within a stated number of standard errors (5, so a correct
estimator fails about once in two million comparisons). Where an answer is wrong, the checks
compare it with what known mistakes give and name the mistake.

The objectives ``f`` handed to student code are :class:`~rlcourse.bridge.Portable`, so the
grader can rebuild them in the student's kernel; each records the points it was evaluated at
(how many, how many distinct, their mean and spread), which the checks read back. The helpers
here are reused by ``autograder/hidden_checks/lab02.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from rlcourse.checks import call, fail, gradient, register, toolkit
from rlcourse.checks.oracles import oracle
from rlcourse.checks.toolkit import (  # noqa: F401  (hidden checks import them from here)
    Z_TOL,
    check_reproducible,
    close,
    diagnose,
    first_mismatch,
    is_torch,
    mistake_id,
    standard_errors,
    statistically_close,
)
from rlcourse.probes import (  # noqa: F401  (helpers that run in the student's kernel)
    Cosine,
    GaussianObjective,
    Linear,
    Quadratic,
    RewardTable,
    Step,
    _as_float_rows,
    _like,
    softmax,
    tail_probability,
)

# ---------------------------------------------------------------------------------------------
# Objectives f(x): portable, recording, with closed-form gradients of their expectations
# ---------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------
# Reading answers: the toolkit's, with this lab's advice for values that overflow
# ---------------------------------------------------------------------------------------------

LOG_SPACE = "work in log space and don't exponentiate large numbers"


def as_array(value, describe: str, shape: tuple[int, ...], what: str = "") -> np.ndarray:
    """:func:`rlcourse.checks.toolkit.as_array`, advising log space for non-finite values."""
    return toolkit.as_array(value, describe, shape, what, finite_hint=LOG_SPACE)


def as_pair(value, describe: str, shapes, names: tuple[str, str]):
    """:func:`rlcourse.checks.toolkit.as_pair`, advising log space for non-finite values."""
    return toolkit.as_pair(value, describe, shapes, names, finite_hint=LOG_SPACE)


def compare_estimate(got: np.ndarray, exact: np.ndarray, se: np.ndarray, describe: str,
                     names: list[str], n_samples: int, hint: str,
                     candidates: list[tuple[np.ndarray, np.ndarray, str]] = ()) -> None:
    """An estimate must lie within :data:`Z_TOL` standard errors of the exact gradient.

    Args:
        got: ``(m,)`` the student's estimate.
        exact: ``(m,)`` the exact gradient.
        se: ``(m,)`` the standard errors of a correct ``n_samples``-sample estimate.
        describe: the call, for the message.
        names: ``(m,)`` a name for each component, for example ``"grad_mean[1]"``.
        n_samples: how many samples the estimate averages.
        hint: what to do, appended when no known mistake matches.
        candidates: ``(expected answer, its standard errors, message)`` of known mistakes.
    """
    if statistically_close(got, exact, se):
        return
    known = [(-exact, se, "it has the wrong sign: you are estimating the gradient of -E[f]; "
                          "ascend f, and check the sign of each score"),
             (n_samples * exact, n_samples * se,
              f"it is about n_samples = {n_samples} times too large: you summed the "
              "per-sample terms instead of averaging them"),
             *candidates]
    for answer, answer_se, message in known:
        if np.abs(answer).max() > 1e-9 and statistically_close(got, answer, answer_se) \
                and not statistically_close(answer, exact, se):
            fail(f"{describe}: {message}", mistake_id(message))
    z = np.abs(got - exact) / se
    i = int(np.argmax(z))
    fail(f"{describe}: {names[i]} = {got[i]:.4g}, but the exact gradient is {exact[i]:.4g}; a "
         f"correct {n_samples}-sample estimate lies within {Z_TOL:g} standard errors "
         f"(±{Z_TOL * se[i]:.3g}), this one is {z[i]:.0f} away. {hint}")


def component_names(d: int) -> list[str]:
    """Names of the ``2d`` components of a Gaussian gradient, for messages."""
    return [f"grad_mean[{i}]" for i in range(d)] + [f"grad_log_std[{i}]" for i in range(d)]


def check_points(f: GaussianObjective, describe: str, n_samples: int, mean: np.ndarray,
                 log_std: np.ndarray, sampler: str) -> None:
    """The points ``f`` saw: ``n_samples`` distinct draws from ``N(mean, exp(log_std)^2)``."""
    if f.n_points == 0:
        fail(f"{describe} never called f; evaluate f at the samples", mistake="never_calls_f")
    if f.n_distinct == 1 and n_samples > 1:
        fail(f"{describe} evaluated f at one sample only ({f.n_points} evaluations of the same "
             f"point): you are reusing one sample for all {n_samples} terms. Draw n_samples "
             f"independent points, {sampler}", mistake="reuses_one_sample")
    # Samples drawn in float32 repeat by chance (about 6 in 30 000 in one dimension), so a few
    # repeats, up to one in a thousand, are not read as reuse.
    if f.n_distinct < n_samples - n_samples // 1000:
        fail(f"{describe} evaluated f at {f.n_distinct} distinct points; it should draw "
             f"n_samples = {n_samples} independent samples and evaluate f at each ({sampler})",
             mistake="too_few_distinct_samples")
    if f.n_distinct > n_samples:
        fail(f"{describe} evaluated f at {f.n_distinct} distinct points, more than "
             f"n_samples = {n_samples}: use the same samples for f(x) and for the gradient terms",
             mistake="too_many_samples")
    n = f.n_points
    sample_mean = f.point_sum / n
    sample_std = np.sqrt(np.maximum(f.point_sq_sum / n - sample_mean**2, 0.0))
    std = np.exp(log_std)
    # The sample mean is within 6 standard errors of mu; the sample std within 6 of sigma.
    if (np.abs(sample_mean - mean) > 6 * std / math.sqrt(n)).any() or \
            (np.abs(sample_std - std) > 6 * std / math.sqrt(2 * n) + 1e-12).any():
        fail(f"{describe}: the points f was evaluated at have mean {sample_mean.round(3)} and "
             f"std {sample_std.round(3)}, but samples of N(mean, exp(log_std)^2) should have mean "
             f"{mean.round(3)} and std exp(log_std) = {std.round(3)}; draw {sampler}",
             mistake="samples_from_wrong_distribution")


def check_variance_scaling(run: Callable[[int, int], np.ndarray], describe: str, seed: int,
                           small: int = 4, large: int = 100, repeats: int = 60) -> None:
    """The spread of an estimate over independent draws shrinks like 1 / n_samples.

    ``run(n_samples, seed)`` returns one flat estimate. The variance over ``repeats`` seeds is
    compared at ``small`` and ``large`` sample counts; the ratio should be ``large / small``.
    Its sampling spread is wide (heavy-tailed terms, 60 repeats), so a factor of 4 either side
    is allowed: over 2000 seeds the ratio of a correct estimator stayed within 0.3 to 3.4 of
    its expected value. Reusing one sample gives a ratio near 1, summing one near
    ``small / large``.
    """
    base = 1_000_003 * (seed + 1)
    at_small = np.array([run(small, base + r) for r in range(repeats)])
    at_large = np.array([run(large, base + repeats + r) for r in range(repeats)])
    var_small = float(at_small.var(axis=0, ddof=1).sum())
    var_large = float(at_large.var(axis=0, ddof=1).sum())
    if var_small == 0.0 and var_large == 0.0:
        fail(f"{describe} gave the same estimate for {2 * repeats} different seeds; draw the "
             "samples from the generator you are given")
    expected = large / small
    ratio = var_small / var_large if var_large > 0 else math.inf
    if ratio < expected / 4 or ratio > expected * 4:
        if ratio < expected / 4:
            why = (" It barely shrinks: are all n_samples terms built from one sample?"
                   if ratio > 0.3 else " It grows with n: average the terms, don't sum them.")
        else:
            why = ""
        fail(f"{describe}: the variance of the estimate over {repeats} seeds is "
             f"{var_small:.3g} with n_samples={small} and {var_large:.3g} with "
             f"n_samples={large}, a ratio of {ratio:.3g}; an average of n independent terms has "
             f"variance proportional to 1/n, so the ratio should be about {expected:g} (within a "
             f"factor of 4).{why}")


def random_gaussian(rng: np.random.Generator, d: int) -> tuple[np.ndarray, np.ndarray]:
    """A mean in [-1, 1] and a log-std with |log_std| in [0.3, 0.7], so sigma is far from 1."""
    mean = rng.uniform(-1, 1, size=d)
    log_std = rng.uniform(0.3, 0.7, size=d) * rng.choice([-1.0, 1.0], size=d)
    return mean, log_std


# ---------------------------------------------------------------------------------------------
# (a) score functions
# ---------------------------------------------------------------------------------------------


def torch_gaussian_scores(x: np.ndarray, mean: np.ndarray, log_std: np.ndarray):
    """``(n, d)`` scores of ``torch.distributions.Normal`` by autograd, per sample."""
    import torch

    n, d = x.shape
    m = torch.tensor(np.broadcast_to(mean, (n, d)).copy(), requires_grad=True)
    s = torch.tensor(np.broadcast_to(log_std, (n, d)).copy(), requires_grad=True)
    logp = torch.distributions.Normal(m, s.exp()).log_prob(torch.tensor(x)).sum()
    grad_mean, grad_log_std = torch.autograd.grad(logp, [m, s])
    return grad_mean.numpy(), grad_log_std.numpy()


def run_gaussian_score(gaussian_score: Callable, x: np.ndarray, mean: np.ndarray,
                       log_std: np.ndarray) -> None:
    """Compare ``gaussian_score(x, mean, log_std)`` with autograd and name known mistakes."""
    n, d = x.shape
    describe = (f"gaussian_score(x of shape {x.shape}, mean of shape {mean.shape}, "
                f"log_std of shape {log_std.shape})")
    got_mean, got_log_std = as_pair(call(gaussian_score, x, mean, log_std, describe=describe),
                                    describe, ((n, d), (n, d)), ("score_mean", "score_log_std"))
    want_mean, want_log_std = torch_gaussian_scores(x, mean, log_std)
    std = np.exp(log_std)
    density = np.exp(-0.5 * ((x - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi))
    density = density.prod(axis=-1, keepdims=True)  # p(x) of the whole vector, (n, 1)
    forgot_log = ("it equals p(x) times the score: that is grad p(x), not grad log p(x). The "
                  "estimator needs the gradient of the log-density, grad p / p")
    if not close(got_mean, want_mean):
        message = diagnose(got_mean, [
            (-want_mean, "score_mean has the wrong sign: d/dmean of -(x - mean)^2 / (2 sigma^2) "
                         "is +(x - mean) / sigma^2"),
            (want_mean * density, f"score_mean: {forgot_log}"),
            (want_mean * std, "score_mean is (x - mean) / sigma; it is (x - mean) / sigma^2"),
        ])
        message = message or f"score_mean is wrong {first_mismatch(got_mean, want_mean)}"
        fail(f"{describe}: {message}. d log p / d mean = (x - mean) / sigma^2.", "unnamed")
    if not close(got_log_std, want_log_std):
        message = diagnose(got_log_std, [
            (want_log_std / std, "score_log_std is d log p / d sigma, not d log p / d log_std: "
                                 "multiply by d sigma / d log_std = sigma (the chain rule)"),
            (-want_log_std, "score_log_std has the wrong sign"),
            (want_log_std * density, f"score_log_std: {forgot_log}"),
            (want_log_std + 1, "score_log_std is missing the -1 that comes from -log sigma"),
        ])
        fail(f"{describe}: "
             f"{message or 'score_log_std is wrong ' + first_mismatch(got_log_std, want_log_std)}"
             ". d log p / d log_std = ((x - mean) / sigma)^2 - 1.", "unnamed")


@register("lab02.gaussian_score")
def check_gaussian_score(gaussian_score: Callable, *, seed: int = 0) -> int:
    """gaussian_score(x, mean, log_std) -> (score_mean, score_log_std), each (n, d)."""
    rng = np.random.default_rng(200 + seed)
    n = 0
    for n_points, d in ((7, 3), (5, 1), (4, 2)):
        mean, log_std = random_gaussian(rng, d)
        x = mean + 1.5 * np.exp(log_std) * rng.standard_normal((n_points, d))
        run_gaussian_score(gaussian_score, x, mean, log_std)
        n += 1

    # The score has mean zero under p: E[grad log p] = grad of the integral of p = 0.
    mean, log_std = random_gaussian(rng, 2)
    x = mean + np.exp(log_std) * rng.standard_normal((20000, 2))
    describe = "gaussian_score(20000 samples of N(mean, sigma^2), mean (2,), log_std (2,))"
    score_mean, score_log_std = as_pair(call(gaussian_score, x, mean, log_std, describe=describe),
                                        describe, ((20000, 2), (20000, 2)),
                                        ("score_mean", "score_log_std"))
    terms = np.concatenate([score_mean, score_log_std], axis=1)
    if not statistically_close(terms.mean(0), np.zeros(4), standard_errors(terms, 20000)):
        fail(f"{describe}: the average score over samples from p is {terms.mean(0).round(3)}; "
             "E[grad log p(x)] is 0 for every distribution, so it should be near 0")
    return n + 1


def torch_categorical_scores(actions: np.ndarray, logits: np.ndarray) -> np.ndarray:
    """``(n, k)`` scores of ``torch.distributions.Categorical`` by autograd, per sample."""
    import torch

    n, k = actions.shape[0], logits.shape[-1]
    z = torch.tensor(np.broadcast_to(logits, (n, k)).copy(), requires_grad=True)
    logp = torch.distributions.Categorical(logits=z).log_prob(torch.as_tensor(actions)).sum()
    (grad,) = torch.autograd.grad(logp, [z])
    return grad.numpy()


def run_categorical_score(categorical_score: Callable, actions: np.ndarray,
                          logits: np.ndarray) -> None:
    """Compare ``categorical_score(actions, logits)`` with autograd and name known mistakes."""
    n, k = actions.shape[0], logits.shape[-1]
    describe = (f"categorical_score(actions of shape {actions.shape}, logits of shape "
                f"{logits.shape})")
    got = as_array(call(categorical_score, actions, logits, describe=describe), describe, (n, k))
    want = torch_categorical_scores(actions, logits)
    if close(got, want):
        return
    probs = softmax(logits) * np.ones((n, 1))
    onehot = np.eye(k)[actions]
    prob_taken = np.take_along_axis(probs, actions[:, None], axis=1)
    message = diagnose(got, [
        (-want, "it has the wrong sign: it is softmax(logits) - onehot(a)"),
        (onehot, "it is onehot(a) alone: log pi(a) = logits[a] - logsumexp(logits), and the "
                 "log-sum-exp contributes -softmax(logits)"),
        (want * prob_taken, "it equals pi(a) times the score: that is grad pi(a), not "
                            "grad log pi(a). The estimator needs the gradient of the log"),
    ])
    fail(f"{describe}: {message or 'it is wrong ' + first_mismatch(got, want)}. "
         "d log pi(a) / d logits = onehot(a) - softmax(logits).", "unnamed")


@register("lab02.categorical_score")
def check_categorical_score(categorical_score: Callable, *, seed: int = 0) -> int:
    """categorical_score(actions, logits) -> (n, k)."""
    rng = np.random.default_rng(300 + seed)
    n = 0
    for n_points, k in ((9, 4), (5, 6), (3, 2)):
        logits = 1.5 * rng.standard_normal(k)
        actions = rng.integers(0, k, size=n_points)
        run_categorical_score(categorical_score, actions, logits)
        n += 1
    # Large logits: exp(1000) overflows; subtracting the max first does not.
    logits = np.array([1000.0, 0.0, -1000.0, 999.0])
    run_categorical_score(categorical_score, np.array([0, 1, 3, 3, 2]), logits)
    return n + 1


# ---------------------------------------------------------------------------------------------
# (b) score-function estimates
# ---------------------------------------------------------------------------------------------

GAUSSIAN_SAMPLER = "x = mean + exp(log_std) * rng.standard_normal((n_samples, d))"


def run_sf_gaussian(sf_gradient_gaussian: Callable, f: GaussianObjective, mean: np.ndarray,
                    log_std: np.ndarray, n_samples: int, seed: int) -> None:
    """One statistical case of ``sf_gradient_gaussian`` against the closed form."""
    d = mean.shape[0]
    f = f.fresh()
    describe = (f"sf_gradient_gaussian({f.name}, mean={mean.round(3).tolist()}, "
                f"log_std={log_std.round(3).tolist()}, n_samples={n_samples}, "
                f"rng=default_rng({seed}))")
    result = call(sf_gradient_gaussian, f, mean, log_std, n_samples, np.random.default_rng(seed),
                  describe=describe)
    if hasattr(result, "shape") and tuple(result.shape) == (n_samples,):
        fail(f"{describe} returned one array of shape ({n_samples},): you averaged over the "
             "wrong axis. Average the per-sample terms over the samples (axis 0)")
    if isinstance(result, (tuple, list)) and any(
            tuple(np.shape(part)) in ((n_samples,), (n_samples, 1)) for part in result):
        fail(f"{describe} returned parts of shape {[tuple(np.shape(p)) for p in result]}: you "
             f"averaged over the wrong axis. The per-sample terms form ({n_samples}, {d}) "
             "arrays; average them over the samples (axis 0) to get shape (d,)")
    grad_mean, grad_log_std = as_pair(result, describe, ((d,), (d,)),
                                      ("grad_mean", "grad_log_std"))
    check_points(f, describe, n_samples, mean, log_std, GAUSSIAN_SAMPLER)
    got = np.concatenate([grad_mean, grad_log_std])
    exact = f.exact_gradient(mean, log_std)
    se = oracle("lab02.standard_errors", f.fresh(), mean, log_std, seed + 7, n_samples, False)
    compare_estimate(got, exact, se, describe, component_names(d), n_samples,
                     "The estimate is mean_i f(x_i) grad log p(x_i), from your gaussian_score.")


def sf_gaussian_runner(sf_gradient_gaussian: Callable, f: GaussianObjective, mean, log_std):
    """``run(n_samples, seed)``: one flat estimate, for the variance and seed checks."""
    def run(n_samples: int, seed: int) -> np.ndarray:
        describe = f"sf_gradient_gaussian({f.name}, n_samples={n_samples}, rng=default_rng({seed}))"
        out = call(sf_gradient_gaussian, f, mean, log_std, n_samples,
                   np.random.default_rng(seed), describe=describe)
        d = mean.shape[0]
        return np.concatenate(as_pair(out, describe, ((d,), (d,)),
                                      ("grad_mean", "grad_log_std")))
    return run


@register("lab02.sf_gradient_gaussian", uses={"gaussian_score": "lab02.gaussian_score"})
def check_sf_gradient_gaussian(sf_gradient_gaussian: Callable, *, seed: int = 0) -> int:
    """sf_gradient_gaussian(f, mean, log_std, n_samples, rng) -> (grad_mean, grad_log_std)."""
    rng = np.random.default_rng(400 + seed)
    mean, log_std = random_gaussian(rng, 3)
    quadratic = Quadratic(rng.uniform(0.5, 2.0, size=3), rng.uniform(-1, 1, size=3))
    run_sf_gaussian(sf_gradient_gaussian, quadratic, mean, log_std, 20000, seed)

    mean, log_std = random_gaussian(rng, 2)
    linear = Linear(rng.uniform(-2, 2, size=2), bias=1.0)
    run_sf_gaussian(sf_gradient_gaussian, linear, mean, log_std, 20000, seed + 1)

    runner = sf_gaussian_runner(sf_gradient_gaussian, linear, mean, log_std)
    check_reproducible(lambda s: runner(50, s), "sf_gradient_gaussian(linear f, n_samples=50)",
                       seed, "numpy Generator rng")
    check_variance_scaling(runner, "sf_gradient_gaussian(linear f, mean (2,), log_std (2,))",
                           seed)
    return 4


def run_sf_categorical(sf_gradient_categorical: Callable, rewards: np.ndarray,
                       logits: np.ndarray, n_samples: int, seed: int) -> None:
    """One statistical case of ``sf_gradient_categorical`` against the closed form."""
    k = logits.shape[0]
    f = RewardTable(rewards)
    describe = (f"sf_gradient_categorical(reward table f, logits={logits.round(3).tolist()}, "
                f"n_samples={n_samples}, rng=default_rng({seed}))")
    result = call(sf_gradient_categorical, f, logits, n_samples, np.random.default_rng(seed),
                  describe=describe)
    if hasattr(result, "shape") and tuple(result.shape) == (n_samples,):
        fail(f"{describe} returned shape ({n_samples},): you averaged over the wrong axis. "
             "The per-sample terms f(a_i) grad log pi(a_i) form an (n_samples, k) array; "
             "average it over the samples (axis 0)")
    got = as_array(result, describe, (k,))
    seen = int(f.counts.sum())
    if seen != n_samples:
        fail(f"{describe} evaluated f at {seen} actions; draw n_samples = {n_samples} actions "
             "and evaluate f once at each")
    probs = softmax(logits)
    freq = f.counts / seen
    z = np.abs(freq - probs) / (np.sqrt(probs * (1 - probs) / seen) + 1e-12)
    if (z > 6).any():
        a = int(np.argmax(z))
        fail(f"{describe}: f saw action {a} in {freq[a]:.1%} of the draws, but softmax(logits) "
             f"gives it {probs[a]:.1%}; draw actions from pi = softmax(logits), for example "
             "rng.choice(k, size=n_samples, p=probs)")
    # Scores sum to 0 exactly; an average of 20 000 of them in float32 carries rounding of about
    # 1e-5, and a score without its softmax term sums to E[f], which is far larger.
    if abs(got.sum()) > 1e-4 * max(1.0, np.abs(got).max()):
        fail(f"{describe}: the components sum to {got.sum():.3g}, but every score "
             "onehot(a) - softmax(logits) sums to 0 (adding a constant to all logits changes "
             "nothing), so the estimate must too; build it from your categorical_score")
    exact = f.exact_gradient(logits)
    se = f.per_sample_std(logits) / math.sqrt(n_samples) + 1e-12
    compare_estimate(got, exact, se, describe, [f"grad_logits[{a}]" for a in range(k)],
                     n_samples, "The estimate is mean_i f(a_i) grad log pi(a_i).")


@register("lab02.sf_gradient_categorical",
          uses={"categorical_score": "lab02.categorical_score"})
def check_sf_gradient_categorical(sf_gradient_categorical: Callable, *, seed: int = 0) -> int:
    """sf_gradient_categorical(f, logits, n_samples, rng) -> grad_logits (k,)."""
    rng = np.random.default_rng(500 + seed)
    logits = rng.standard_normal(5)
    rewards = rng.uniform(-1, 2, size=5)
    run_sf_categorical(sf_gradient_categorical, rewards, logits, 20000, seed)
    run_sf_categorical(sf_gradient_categorical, np.array([0.0, 1.0, 3.0]),
                       np.array([2.0, 0.0, -1.0]), 20000, seed + 1)

    def run(n_samples: int, s: int) -> np.ndarray:
        describe = f"sf_gradient_categorical(reward table f, n_samples={n_samples})"
        return as_array(call(sf_gradient_categorical, RewardTable(rewards), logits, n_samples,
                             np.random.default_rng(s), describe=describe), describe, (5,))

    check_reproducible(lambda s: run(50, s), "sf_gradient_categorical(reward table f, "
                       "n_samples=50)", seed, "numpy Generator rng")
    check_variance_scaling(run, "sf_gradient_categorical(reward table f, logits (5,))", seed)
    return 4


# ---------------------------------------------------------------------------------------------
# (c) pathwise and autograd surrogate estimates (torch)
# ---------------------------------------------------------------------------------------------

TORCH_SAMPLER = ("x = mean + exp(log_std) * eps with eps = torch.randn((n_samples, d), "
                 "generator=generator, dtype=mean.dtype)")


def _torch_call(fn: Callable, f: GaussianObjective, mean: np.ndarray, log_std: np.ndarray,
                n_samples: int, seed: int, describe: str) -> np.ndarray:
    """Call a torch estimator on float64 tensors; return its pair as one flat array."""
    import torch

    d = mean.shape[0]
    result = call(fn, f, torch.tensor(mean), torch.tensor(log_std), n_samples,
                  torch.Generator().manual_seed(seed), describe=describe)
    if isinstance(result, (tuple, list)) and len(result) == 2:
        for part, name in zip(result, ("grad_mean", "grad_log_std"), strict=True):
            if part is None:
                fail(f"{describe}: {name} is None, so it has no gradient path to f(x): keep it "
                     "in the graph (don't .detach() it, don't go through numpy) and read the "
                     "gradient after backward()")
    return np.concatenate(as_pair(result, describe, ((d,), (d,)), ("grad_mean", "grad_log_std")))


def run_torch_estimator(fn: Callable, fn_name: str, f: GaussianObjective, mean: np.ndarray,
                        log_std: np.ndarray, n_samples: int, seed: int, pathwise: bool,
                        hint: str, candidates=()) -> None:
    """One statistical case of a torch estimator (pathwise or score-function) of the gradient.

    ``candidates`` are ``(expected answer, standard errors, message)`` of known mistakes.
    """
    d = mean.shape[0]
    f = f.fresh()
    describe = (f"{fn_name}({f.name}, mean={mean.round(3).tolist()}, "
                f"log_std={log_std.round(3).tolist()}, n_samples={n_samples}, "
                f"generator=torch.Generator().manual_seed({seed}))")
    got = _torch_call(fn, f, mean, log_std, n_samples, seed, describe)
    check_points(f, describe, n_samples, mean, log_std, TORCH_SAMPLER)
    exact = f.exact_gradient(mean, log_std)
    se = oracle("lab02.standard_errors", f.fresh(), mean, log_std, seed + 11, n_samples, pathwise)
    compare_estimate(got, exact, se, describe, component_names(d), n_samples, hint,
                     list(candidates))


def torch_runner(fn: Callable, fn_name: str, f: GaussianObjective, mean, log_std):
    """``run(n_samples, seed)``: one flat estimate of a torch estimator."""
    def run(n_samples: int, seed: int) -> np.ndarray:
        describe = f"{fn_name}({f.name}, n_samples={n_samples}, generator seed {seed})"
        return _torch_call(fn, f, mean, log_std, n_samples, seed, describe)
    return run


PATHWISE_HINT = ("The pathwise estimate is the gradient of mean_i f(mean + exp(log_std) eps_i) "
                 "with respect to mean and log_std.")
SURROGATE_HINT = ("The surrogate is mean_i f(x_i) log p(x_i) with the samples x_i treated as "
                  "data; its gradient is the score-function estimate.")


def through_the_samples(f: Linear, mean: np.ndarray, log_std: np.ndarray) -> list:
    """What a surrogate that differentiates through ``x = mean + sigma eps`` gives, for linear f.

    With ``x`` in the graph, ``log p(x(theta)) = sum(-eps^2 / 2) - sum(log sigma) - const``, so
    the surrogate ``mean(f(x) log p(x))`` has expected gradient ``(-H w, -E[f])`` (H the
    entropy); detaching only the input of ``log p`` gives ``(w - H w, 0)``. Returned as
    ``compare_estimate`` candidates ``(expected, standard errors, message)``, with a loose
    tolerance of 10% of each answer: they only pick the message once the estimate has failed.
    """
    d = mean.shape[0]
    entropy = float(np.sum(log_std) + 0.5 * d * (1 + math.log(2 * math.pi)))
    expected_f = float(f.weights @ mean + f.bias)
    message = ("it differentiates through the samples: the score-function surrogate treats the "
               "samples as data, so build x = (mean + exp(log_std) * eps).detach() and use "
               "f(x) as a constant weight (not detaching f(x) adds a pathwise term)")
    answers = [np.concatenate([-entropy * f.weights, -expected_f * np.ones(d)]),
               np.concatenate([(1 - entropy) * f.weights, np.zeros(d)])]
    return [(a, (0.1 * np.abs(a) + 0.05) / Z_TOL, message) for a in answers]


@register("lab02.pathwise_gradient")
def check_pathwise_gradient(pathwise_gradient: Callable, *, seed: int = 0) -> int:
    """pathwise_gradient(f, mean, log_std, n_samples, generator) -> (grad_mean, grad_log_std)."""
    rng = np.random.default_rng(600 + seed)
    mean, log_std = random_gaussian(rng, 3)
    quadratic = Quadratic(rng.uniform(0.5, 2.0, size=3), rng.uniform(-1, 1, size=3))
    run_torch_estimator(pathwise_gradient, "pathwise_gradient", quadratic, mean, log_std, 20000,
                        seed, True, PATHWISE_HINT)
    mean, log_std = random_gaussian(rng, 2)
    linear = Linear(rng.uniform(-2, 2, size=2), bias=0.5)
    run_torch_estimator(pathwise_gradient, "pathwise_gradient", linear, mean, log_std, 5000,
                        seed + 1, True, PATHWISE_HINT)
    runner = torch_runner(pathwise_gradient, "pathwise_gradient", quadratic.fresh(),
                          *random_gaussian(rng, 3))
    check_reproducible(lambda s: runner(50, s), "pathwise_gradient(quadratic f, n_samples=50)",
                       seed, "torch.Generator")
    check_variance_scaling(runner, "pathwise_gradient(quadratic f, mean (3,), log_std (3,))",
                           seed)
    return 4


@register("lab02.surrogate_gradient")
def check_surrogate_gradient(surrogate_gradient: Callable, *, seed: int = 0) -> int:
    """surrogate_gradient(f, mean, log_std, n_samples, generator) -> (grad_mean, grad_log_std)."""
    rng = np.random.default_rng(700 + seed)
    mean, log_std = random_gaussian(rng, 2)
    linear = Linear(rng.uniform(1, 2, size=2) * rng.choice([-1, 1], size=2), bias=1.0)
    run_torch_estimator(surrogate_gradient, "surrogate_gradient", linear, mean, log_std, 20000,
                        seed, False, SURROGATE_HINT,
                        through_the_samples(linear, mean, log_std))
    mean, log_std = random_gaussian(rng, 3)
    quadratic = Quadratic(rng.uniform(0.5, 2.0, size=3), rng.uniform(-1, 1, size=3))
    run_torch_estimator(surrogate_gradient, "surrogate_gradient", quadratic, mean, log_std,
                        20000, seed + 1, False, SURROGATE_HINT)
    runner = torch_runner(surrogate_gradient, "surrogate_gradient", linear.fresh(),
                          *random_gaussian(rng, 2))
    check_reproducible(lambda s: runner(50, s), "surrogate_gradient(linear f, n_samples=50)",
                       seed, "torch.Generator")
    check_variance_scaling(runner, "surrogate_gradient(linear f, mean (2,), log_std (2,))", seed)
    return 4


# ---------------------------------------------------------------------------------------------
# (d) the gradient of a step
# ---------------------------------------------------------------------------------------------


def run_step_gradient(step_gradient: Callable, threshold: float, mean: float, log_std: float,
                      n_samples: int, seed: int) -> None:
    """``step_gradient`` against finite differences of the tail probability and its SF spread."""
    describe = (f"step_gradient(threshold={threshold:.3f}, mean={mean:.3f}, log_std={log_std:.3f}, "
                f"n_samples={n_samples}, rng=default_rng({seed}))")
    result = call(step_gradient, threshold, mean, log_std, n_samples, np.random.default_rng(seed),
                  describe=describe)
    estimate, exact = as_pair(result, describe, ((2,), (2,)), ("estimate", "exact"))
    step = Step(threshold)
    truth = step.exact_gradient(np.array([mean]), np.array([log_std]))
    std = math.exp(log_std)
    if not close(exact, truth, atol=1e-6, rtol=1e-5):
        message = diagnose(exact, [
            (-truth, "exact has the wrong sign: that is the gradient of P(x < threshold). Moving "
                     "the mean up moves mass above the threshold, so d/dmean P(x > c) > 0"),
            (np.array([truth[0], truth[1] / std]),
             "exact[1] is d/dsigma P(x > c), not d/dlog_std: multiply by d sigma / d log_std = "
             "sigma (the chain rule)"),
            (np.array([truth[0] * std, truth[1]]),
             "exact[0] is phi(z), the standard normal density; the density of x at the "
             "threshold is phi(z) / sigma"),
        ], atol=1e-6, rtol=1e-5)
        message = message or f"exact is wrong {first_mismatch(exact, truth, 1e-6, 1e-5)}"
        fail(f"{describe}: {message}. With z = (c - mean) / sigma and phi the standard normal "
             "density, d/dmean P(x > c) = phi(z) / sigma and d/dlog_std P(x > c) = phi(z) z.",
             "unnamed")
    if np.abs(estimate).max() == 0.0:
        fail(f"{describe}: estimate is exactly 0. That is what the pathwise gradient of a step "
             "gives: f is flat wherever its derivative exists, so no gradient flows through x. "
             "The probability still changes with mean and log_std; estimate it with the "
             "score-function estimator, mean_i f(x_i) grad log p(x_i)")
    se = oracle("lab02.standard_errors", step, np.array([mean]), np.array([log_std]), seed + 13,
                n_samples, False)
    compare_estimate(estimate, truth, se, describe, ["estimate[0] (d/dmean)",
                                                     "estimate[1] (d/dlog_std)"], n_samples,
                     "Estimate it with your sf_gradient_gaussian and f(x) = 1[x > threshold].")


@register("lab02.step_gradient", uses={"sf_gradient_gaussian": "lab02.sf_gradient_gaussian",
                                      "gaussian_score": "lab02.gaussian_score"})
def check_step_gradient(step_gradient: Callable, *, seed: int = 0) -> int:
    """step_gradient(threshold, mean, log_std, n_samples, rng) -> (estimate (2,), exact (2,))."""
    rng = np.random.default_rng(800 + seed)
    n = 0
    for offset in (rng.uniform(0.3, 1.2), -rng.uniform(0.3, 1.2)):
        mean, log_std = random_gaussian(rng, 1)
        threshold = float(mean[0] + offset * math.exp(log_std[0]))
        run_step_gradient(step_gradient, threshold, float(mean[0]), float(log_std[0]), 20000,
                          seed + n)
        n += 1
    return n


# ---------------------------------------------------------------------------------------------
# (e) the importance-sampled surrogate
# ---------------------------------------------------------------------------------------------


def run_is_surrogate(is_surrogate: Callable, old_mean: np.ndarray, old_log_std: np.ndarray,
                     step: np.ndarray, n_samples: int, seed: int) -> None:
    """Value and gradient of ``is_surrogate`` at theta_old and at theta_old + step."""
    import torch

    d = old_mean.shape[0]
    rng = np.random.default_rng(seed)
    x = old_mean + np.exp(old_log_std) * rng.standard_normal((n_samples, d))
    f = Quadratic(rng.uniform(0.5, 2.0, size=d), rng.uniform(-1, 1, size=d))
    f_values = f.value(x)
    mean, log_std = old_mean + step[:d], old_log_std + step[d:]
    want = oracle("lab02.is_surrogate", x, f_values, old_mean, old_log_std, mean, log_std)
    tensors = [torch.tensor(v) for v in (x, f_values, old_mean, old_log_std)]
    label = (f"is_surrogate(mean, log_std, x ({n_samples}, {d}) drawn from theta_old, "
             f"f_values ({n_samples},), old_mean={old_mean.round(3).tolist()}, "
             f"old_log_std={old_log_std.round(3).tolist()})")

    def value(mean: np.ndarray, log_std: np.ndarray, where: str) -> float:
        describe = f"{label} at {where}"
        out = call(is_surrogate, torch.tensor(mean), torch.tensor(log_std), *tensors,
                   describe=describe)
        if not is_torch(out):
            fail(f"{describe} returned a {type(out).__name__}; return a 0-d torch tensor so "
                 "that autograd can differentiate it")
        if out.numel() != 1:
            fail(f"{describe} returned shape {tuple(out.shape)}; the surrogate is one number, "
                 "the average over the samples")
        return float(out.detach().reshape(()))

    # At theta = theta_old every ratio is 1, so L is the plain average of f.
    got = value(old_mean, old_log_std, "theta = theta_old")
    average = float(f_values.mean())
    if not math.isclose(got, average, rel_tol=1e-9, abs_tol=1e-9):
        message = diagnose(np.array(got), [
            (np.array(0.0), "It is 0: you used the log-ratio log p_theta - log p_theta_old; "
                            "the ratio is exp(log p_theta(x) - log p_theta_old(x))"),
            (np.array(n_samples * average), "It is n times the average: average over the "
                                            "samples, don't sum"),
        ], atol=1e-9, rtol=1e-9)
        fail(f"{label} at theta = theta_old is {got:.6g}; there every ratio "
             f"p_theta(x) / p_theta_old(x) is 1, so it should equal mean(f_values) = "
             f"{average:.6g}. {message or ''}")

    # Away from theta_old: an importance-weighted average.
    got = value(mean, log_std, "theta = theta_old + step")
    if not math.isclose(got, want["value"], rel_tol=1e-7, abs_tol=1e-9):
        message = diagnose(np.array(got), [
            (np.array(average), "It equals mean(f_values), as if every ratio were 1: the "
                                "denominator must be the density of the distribution that drew "
                                "the samples, p_theta_old(x), built from old_mean and "
                                "old_log_std, not from theta"),
            (np.array(want["inverted"]),
             "You inverted the ratio: it is p_theta(x) / p_theta_old(x)"),
            (np.array(want["log_ratio"]),
             "You used the log-ratio; the ratio is exp(log p_theta(x) - log p_theta_old(x))"),
        ], atol=1e-9, rtol=1e-7)
        fail(f"{label} at theta = theta_old + step is {got:.6g}, expected "
             f"mean(p_theta(x) / p_theta_old(x) * f_values) = {want['value']:.6g}. "
             f"{message or ''}")

    # The gradient at theta_old is the score-function estimate from the same samples.
    check_surrogate_autograd(is_surrogate, label, old_mean, old_log_std, tensors, want["sf"],
                             "theta = theta_old", "the score-function estimate from the same "
                             "samples, mean_i f(x_i) grad log p_theta_old(x_i)")
    # Away from theta_old: the gradient of the weighted average, from the closed form.
    check_surrogate_autograd(is_surrogate, label, mean, log_std, tensors, want["grad"],
                             "theta = theta_old + step",
                             "mean_i ratio_i f(x_i) grad log p_theta(x_i)")


def check_surrogate_autograd(is_surrogate: Callable, label: str, mean: np.ndarray,
                             log_std: np.ndarray, tensors: list, want: np.ndarray,
                             where: str, what: str) -> None:
    """Autograd of the student's surrogate (in the student's kernel) against ``want``."""
    import torch

    d = mean.shape[0]
    describe = f"{label} at {where}"
    grads = gradient(is_surrogate, [torch.tensor(mean), torch.tensor(log_std), *tensors], "sum",
                     (), describe=describe)
    if grads[0] is None or grads[1] is None:
        fail(f"{describe}: the surrogate has no gradient path to mean and log_std; don't "
             ".detach() the ratio (or go through numpy or .item()): the ratio is what "
             "carries theta")
    got = np.concatenate([np.asarray(grads[0].detach(), dtype=np.float64).reshape(d),
                          np.asarray(grads[1].detach(), dtype=np.float64).reshape(d)])
    if close(got, want, atol=1e-8, rtol=1e-6):
        return
    message = diagnose(got, [
        (np.zeros_like(want), "It is 0: the ratio does not depend on theta. The denominator "
                              "is p_theta_old(x), from old_mean and old_log_std"),
        (-want, "It has the wrong sign: the ratio is p_theta(x) / p_theta_old(x), not its "
                "inverse"),
    ])
    fail(f"{describe}: autograd gives the gradient {got.round(5).tolist()}, but it should be "
         f"{want.round(5).tolist()} ({what}). {message or first_mismatch(got, want)}", "unnamed")


@register("lab02.is_surrogate")
def check_is_surrogate(is_surrogate: Callable, *, seed: int = 0) -> int:
    """is_surrogate(mean, log_std, x, f_values, old_mean, old_log_std) -> 0-d tensor."""
    rng = np.random.default_rng(900 + seed)
    old_mean, old_log_std = random_gaussian(rng, 2)
    step = rng.uniform(-0.3, 0.3, size=4)
    run_is_surrogate(is_surrogate, old_mean, old_log_std, step, 200, 900 + seed)
    return 4
