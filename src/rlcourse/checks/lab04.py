"""Visible checks for lab 04: KL divergences, the Fisher-vector product, conjugate gradient,
TRPO's line search and step, PPO's losses, vectorized collection and the two training loops.

Oracles, none of them the reference solution:

* ``torch.distributions.kl_divergence`` for the closed-form KLs, and Monte-Carlo means of the
  sampled estimators against it, within :data:`Z_TOL` standard errors;
* the Fisher matrix built explicitly, as the Hessian (``torch.func.hessian``) of the mean KL of
  ``torch.distributions`` objects over the flat parameters of a small course policy, and its
  symmetry and positive semi-definiteness;
* ``numpy.linalg.solve`` for conjugate gradient on random symmetric positive-definite systems,
  and the count of products it asked for;
* a quadratic trust-region problem whose every evaluation the check sees
  (:class:`~rlcourse.probes.QuadraticTrustProblem`), for the line search;
* properties of the clipped surrogate's gradient in each region of the ratio;
* a replay of a scripted vector env (:class:`~rlcourse.probes.VectorRollout`), call by call,
  for ``collect_vector``; and, for the loops, what they passed to their parts
  (:class:`~rlcourse.probes.Spied`), replayed against the definitions.

Answers that only a solution computes (the estimators' values, conjugate gradient's iterates,
the clipped loss and PPO's objective, TRPO's step) come from the hidden checks' oracles
(:mod:`rlcourse.checks.oracles`). When an answer is wrong, the checks compare it with what known
mistakes give and name the one it matches.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from rlcourse.bridge import in_kernel
from rlcourse.checks import (
    _helper,  # the student's function of a given name (kl_k3), as the helper lending finds it
    call,
    fail,
    gradient,
    register,
)
from rlcourse.checks.oracles import oracle
from rlcourse.checks.toolkit import Z_TOL, close, diagnose, first_mismatch, fmt, is_torch
from rlcourse.portable import CheckFailure
from rlcourse.probes import (  # noqa: F401  (helpers that run in the student's kernel)
    OLD_DISTRIBUTION,
    MatrixProduct,
    QuadraticTrustProblem,
    ScriptedEnv,
    Spied,
    VectorRollout,
    WithPolicy,
    course_policy,
    course_value,
)


def _torch():
    import torch

    return torch


def as_values(value, describe: str, shape: tuple, what: str = "") -> np.ndarray:
    """A tensor answer as a float64 array of ``shape``; fail naming what is off."""
    torch = _torch()
    label = f"{describe}{' ' + what if what else ''}"
    if not isinstance(value, torch.Tensor):
        fail(f"{label} should be a torch.Tensor of shape {tuple(shape)}, got "
             f"{type(value).__name__}", "not_a_tensor")
    if tuple(value.shape) != tuple(shape):
        fail(f"{label} should have shape {tuple(shape)}, got {tuple(value.shape)}",
             "wrong_shape")
    array = value.detach().double().numpy()
    if not np.isfinite(array).all():
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
        fail(f"{label} is not finite ({array[index]} at index {index}): work in log space "
             "(log_softmax, logsumexp) and don't exponentiate large numbers", "not_finite")
    return array


# ---------------------------------------------------------------------------------------------
# (a) KL divergences
# ---------------------------------------------------------------------------------------------


def _categorical_case(rng: np.random.Generator, shape: tuple, scale: float, dtype):
    torch = _torch()
    old = torch.tensor(rng.normal(scale=scale, size=shape), dtype=dtype)
    new = torch.tensor(rng.normal(scale=scale, size=shape), dtype=dtype)
    return old, new


def run_kl_categorical(fn: Callable, old, new, describe: str) -> None:
    """One case of ``kl_categorical``, against ``torch.distributions``, naming mistakes."""
    torch = _torch()
    from torch.distributions import Categorical, kl_divergence

    got = as_values(call(fn, old.clone(), new.clone(), describe=describe), describe,
                    old.shape[:-1])
    p, q = Categorical(logits=old.double()), Categorical(logits=new.double())
    want = kl_divergence(p, q).numpy()
    atol = 1e-5 if old.dtype == torch.float32 else 1e-9
    if close(got, want, atol=atol, rtol=1e-5):
        return
    log_p = torch.log_softmax(old.double(), -1)
    raw = (log_p.exp() * (old.double() - new.double())).sum(-1).numpy()
    hint = diagnose(got, [
        (kl_divergence(q, p).numpy(), "it is KL(new || old), the wrong way round: TRPO's "
                                      "constraint is KL(pi_old || pi_new), an expectation over "
                                      "the old policy's actions, so weight by softmax(logits_old)"),
        (raw, "it uses the raw logits as log-probabilities: log pi(a) = logits[a] - "
              "logsumexp(logits), and the two logsumexps do not cancel"),
        (-want, "it has the wrong sign: KL(p || q) = sum_a p(a) (log p(a) - log q(a)) >= 0"),
    ], atol=atol, rtol=1e-5)
    fail(f"{describe}: {hint}" if hint else
         f"{describe} is wrong {first_mismatch(got, want, atol, 1e-5)}; KL(old || new) = "
         "sum_a p_old(a) (log p_old(a) - log p_new(a)) with log p = log_softmax(logits)",
         None if hint else "unnamed")


@register("lab04.kl_categorical")
def check_kl_categorical(kl_categorical: Callable, *, seed: int = 0) -> int:
    """kl_categorical(logits_old, logits_new) -> (...,) KL(old || new) per row."""
    torch = _torch()
    rng = np.random.default_rng(400 + seed)
    n = 0
    for shape, scale, dtype in (((6, 4), 1.0, torch.float64), ((3,), 2.0, torch.float64),
                                ((2, 5, 3), 1.0, torch.float32)):
        old, new = _categorical_case(rng, shape, scale, dtype)
        describe = f"kl_categorical(logits_old {tuple(shape)}, logits_new {tuple(shape)})"
        run_kl_categorical(kl_categorical, old, new, describe)
        n += 1
    # Large logits: log space or bust (exp(800) overflows even in float64).
    old, new = _categorical_case(rng, (4, 6), 20.0, torch.float64)
    old, new = old + 800, new + 800
    run_kl_categorical(kl_categorical, old, new,
                       "kl_categorical(logits near 800, logits near 800)")
    # KL(p || p) = 0, and its gradient in the new logits is softmax(new) - softmax(old).
    describe = "kl_categorical(logits, logits)"
    same = as_values(call(kl_categorical, old[:2].clone() - 800, old[:2].clone() - 800,
                          describe=describe), describe, (2,))
    if np.abs(same).max() > 1e-12:
        fail(f"{describe} is {fmt(same, 6)}; the KL of a distribution from itself is 0",
             "kl_of_p_from_itself_not_zero")
    old, new = _categorical_case(rng, (3, 4), 1.0, torch.float64)
    describe = "kl_categorical(logits_old (3, 4), logits_new (3, 4))"
    grads = gradient(kl_categorical, [old, new], "sum", (), describe=describe)
    if grads[1] is None:
        fail(f"{describe} has no gradient path to logits_new: TRPO differentiates the KL in the "
             "new policy's parameters, so build it with torch operations (no .detach(), "
             ".item() or numpy)", "no_gradient_to_new_logits")
    want = (torch.softmax(new, -1) - torch.softmax(old, -1)).numpy()
    if not close(np.asarray(grads[1]), want, atol=1e-8, rtol=1e-6):
        fail(f"{describe}: d KL / d logits_new should be softmax(logits_new) - "
             f"softmax(logits_old), {first_mismatch(np.asarray(grads[1]), want)}",
             "wrong_gradient_in_new_logits")
    return n + 3


def _gaussian_case(rng: np.random.Generator, batch: tuple, d: int, shared: bool, dtype):
    torch = _torch()
    shape = (*batch, d)
    std_shape = (d,) if shared else shape
    return (torch.tensor(rng.normal(size=shape), dtype=dtype),
            torch.tensor(rng.normal(scale=0.5, size=std_shape), dtype=dtype),
            torch.tensor(rng.normal(size=shape), dtype=dtype),
            torch.tensor(rng.normal(scale=0.5, size=std_shape), dtype=dtype))


def run_kl_diag_gaussian(fn: Callable, args: tuple, describe: str) -> None:
    """One case of ``kl_diag_gaussian``, against ``torch.distributions``, naming mistakes."""
    torch = _torch()
    from torch.distributions import Independent, Normal, kl_divergence

    mean_old, log_std_old, mean_new, log_std_new = args
    got = as_values(call(fn, *(a.clone() for a in args), describe=describe), describe,
                    mean_old.shape[:-1])

    def normal(mean, log_std):
        return Normal(mean.double(), log_std.double().exp().expand(mean.shape))

    p, q = normal(mean_old, log_std_old), normal(mean_new, log_std_new)
    want = Independent(p, 1), Independent(q, 1)
    want = kl_divergence(*want).numpy()
    atol = 1e-5 if mean_old.dtype == torch.float32 else 1e-9
    if close(got, want, atol=atol, rtol=1e-5):
        return
    per_dim = kl_divergence(p, q).numpy()
    d = mean_old.shape[-1]
    hint = diagnose(got, [
        (kl_divergence(Independent(q, 1), Independent(p, 1)).numpy(),
         "it is KL(new || old), the wrong way round: the constraint is KL(pi_old || pi_new)"),
        (per_dim.mean(-1), f"it averages over the {d} action dimensions; the dimensions are "
                           "independent, so their KLs add: sum over the last axis"),
        (per_dim.sum(-1) + 0.5 * d, "it leaves out the -1/2 of each dimension"),
    ], atol=atol, rtol=1e-5)
    fail(f"{describe}: {hint}" if hint else
         f"{describe} is wrong {first_mismatch(got, want, atol, 1e-5)}; per dimension KL = "
         "log(s_new / s_old) + (s_old^2 + (m_old - m_new)^2) / (2 s_new^2) - 1/2, summed",
         None if hint else "unnamed")


@register("lab04.kl_diag_gaussian")
def check_kl_diag_gaussian(kl_diag_gaussian: Callable, *, seed: int = 0) -> int:
    """kl_diag_gaussian(mean_old, log_std_old, mean_new, log_std_new) -> (...,) per row."""
    torch = _torch()
    rng = np.random.default_rng(410 + seed)
    n = 0
    for batch, d, shared, dtype in (((5,), 3, True, torch.float64),
                                    ((4,), 2, False, torch.float64),
                                    ((2, 3), 1, True, torch.float32),
                                    ((), 4, False, torch.float64)):
        args = _gaussian_case(rng, batch, d, shared, dtype)
        std = "(d,)" if shared else "(..., d)"
        describe = (f"kl_diag_gaussian(mean_old {tuple((*batch, d))}, log_std_old {std}, "
                    f"mean_new, log_std_new) with d = {d}")
        run_kl_diag_gaussian(kl_diag_gaussian, args, describe)
        n += 1
    mean, log_std, _, _ = _gaussian_case(rng, (3,), 2, True, torch.float64)
    describe = "kl_diag_gaussian(mean, log_std, mean, log_std)"
    same = as_values(call(kl_diag_gaussian, mean.clone(), log_std.clone(), mean.clone(),
                          log_std.clone(), describe=describe), describe, (3,))
    if np.abs(same).max() > 1e-12:
        fail(f"{describe} is {fmt(same, 6)}; the KL of a distribution from itself is 0",
             "kl_of_p_from_itself_not_zero")
    args = _gaussian_case(rng, (4,), 2, True, torch.float64)
    describe = "kl_diag_gaussian(mean_old (4, 2), log_std_old (2,), mean_new, log_std_new)"
    grads = gradient(kl_diag_gaussian, list(args), "sum", (), describe=describe)
    if grads[2] is None or grads[3] is None:
        fail(f"{describe} has no gradient path to mean_new and log_std_new: build it with torch "
             "operations", "no_gradient_to_new_parameters")
    return n + 2


@register("lab04.kl_estimators")
def check_kl_estimators(kl_k1: Callable, kl_k3: Callable, *, seed: int = 0) -> int:
    """kl_k1(log_ratio), kl_k3(log_ratio): per-sample estimates of KL(old || new)."""
    torch = _torch()
    from torch.distributions import Categorical, kl_divergence

    rng = np.random.default_rng(420 + seed)
    log_ratio = torch.tensor(rng.normal(scale=0.7, size=9))
    log_ratio[0] = 0.0
    log_ratio[1] = 1e-9   # r - 1 computed as exp(x) - 1 loses this to cancellation
    want1, want3, mistakes1, mistakes3 = oracle("lab04.kl_estimators", log_ratio)
    # Near r = 1 both estimates are tiny (k3 ~ log_ratio^2 / 2), so an absolute tolerance would
    # let cancellation through there: those entries are held to a relative one.
    tiny = np.abs(log_ratio.numpy()) < 1e-6
    n = 0
    for fn, name, want, mistakes in ((kl_k1, "kl_k1", want1, mistakes1),
                                     (kl_k3, "kl_k3", want3, mistakes3)):
        describe = f"{name}(log_ratio of shape (9,))"
        got = as_values(call(fn, log_ratio.clone(), describe=describe), describe, (9,))
        if not (close(got, want, atol=1e-15, rtol=1e-9)
                and close(got[tiny], want[tiny], atol=1e-30, rtol=1e-6)):
            hint = diagnose(got, mistakes, atol=1e-15, rtol=1e-9)
            fail(f"{describe}: {hint}" if hint else
                 f"{describe} is wrong {first_mismatch(got, want, 1e-15, 1e-9)}; with "
                 "r = exp(log_ratio), k1 = -log r and k3 = (r - 1) - log r",
                 None if hint else "unnamed")
        n += 1
    # Unbiased: the mean over samples a ~ pi_old of each estimator is KL(old || new).
    old = Categorical(logits=torch.tensor(rng.normal(size=5)))
    new = Categorical(logits=old.logits + torch.tensor(rng.normal(scale=0.4, size=5)))
    gen = torch.Generator().manual_seed(421 + seed)
    m = 20_000
    actions = torch.multinomial(old.probs, m, replacement=True, generator=gen)
    lr = (new.log_prob(actions) - old.log_prob(actions)).double()
    exact = float(kl_divergence(old, new))
    for fn, name in ((kl_k1, "kl_k1"), (kl_k3, "kl_k3")):
        describe = f"{name}(log_ratio of {m} actions drawn from pi_old)"
        got = as_values(call(fn, lr.clone(), describe=describe), describe, (m,))
        se = got.std(ddof=1) / math.sqrt(m)
        if abs(got.mean() - exact) > Z_TOL * se + 1e-12:
            fail(f"{describe}: the mean estimate is {got.mean():.5f}, but KL(old || new) = "
                 f"{exact:.5f} (standard error {se:.5f}): the estimator must be unbiased for "
                 "KL(old || new) when the actions come from the old policy", "biased")
        if name == "kl_k3" and got.min() < 0:
            fail(f"{describe} gives {got.min():.4g} at one sample; (r - 1) - log r >= 0 for "
                 "every r > 0, so k3 is never negative", "k3_negative")
        n += 1
    # On the same samples, k3's variance is below k1's when the policies are close.
    return n


# ---------------------------------------------------------------------------------------------
# (b) the Fisher-vector product
# ---------------------------------------------------------------------------------------------

POLICY_SPECS = {
    "categorical": {"kind": "categorical", "obs_dim": 3, "out_dim": 4, "hidden": (5,)},
    "gaussian": {"kind": "gaussian", "obs_dim": 3, "out_dim": 2, "hidden": (4,),
                 "init_log_std": -0.3},
}


def explicit_fisher(spec: dict, obs) -> np.ndarray:
    """The Hessian at the policy's parameters of ``theta -> mean_s KL(pi_old || pi_theta)``,
    built with ``torch.func`` over the flat parameters, with ``torch.distributions`` KLs."""
    torch = _torch()
    from torch.distributions import Categorical, Independent, Normal, kl_divergence
    from torch.func import functional_call, hessian

    policy = course_policy(**spec).double()
    names = [name for name, _ in policy.named_parameters()]
    shapes = [p.shape for _, p in policy.named_parameters()]
    flat0 = torch.cat([p.detach().reshape(-1) for p in policy.parameters()])
    obs = obs.double()

    def distribution(flat):
        params, offset = {}, 0
        for name, shape in zip(names, shapes, strict=True):
            size = int(np.prod(shape)) if len(shape) else 1
            params[name] = flat[offset:offset + size].reshape(shape)
            offset += size
        if spec["kind"] == "categorical":
            logits = functional_call(policy.logits_net, {k.split(".", 1)[1]: v for k, v in
                                                         params.items()}, (obs,))
            return Categorical(logits=logits)
        mean = functional_call(policy.mean_net, {k.split(".", 1)[1]: v for k, v in
                                                 params.items() if k != "log_std"}, (obs,))
        return Independent(Normal(mean, params["log_std"].exp().expand(mean.shape)), 1)

    with torch.no_grad():
        old = distribution(flat0)

    def mean_kl(flat):
        return kl_divergence(old, distribution(flat)).mean()

    return hessian(mean_kl)(flat0).numpy()


def run_fvp(fn: Callable, spec: dict, rng: np.random.Generator, n_obs: int, damping: float,
            label: str) -> None:
    """Three products on one policy built in the kernel, against the explicit Fisher matrix:
    the value, no graph kept, no state between calls, symmetry and positive semi-definiteness."""
    torch = _torch()
    obs = torch.tensor(rng.normal(size=(n_obs, spec["obs_dim"])), dtype=torch.float32)
    fisher = explicit_fisher(spec, obs)
    n = fisher.shape[0]
    v1 = torch.tensor(rng.normal(size=n), dtype=torch.float32)
    v2 = torch.tensor(rng.normal(size=n), dtype=torch.float32)
    describe = (f"fisher_vector_product({label} policy with {n} parameters, obs ({n_obs}, "
                f"{spec['obs_dim']}), v, damping={damping})")
    answer = call(in_kernel(WithPolicy(fn, spec, [(obs, v1, damping), (obs, v2, damping),
                                                  (obs, v1, damping)])).run, describe=describe)
    results = [as_values(r, describe, (n,)) for r in answer["results"]]
    if any(answer["attached"]):
        fail(f"{describe} returned a tensor that is still attached to a graph (requires_grad "
             "is True): return the product detached, so that the graph of the KL's gradient "
             "is freed when the call ends", "product_keeps_the_graph")
    params = [np.asarray(p, dtype=np.float64) for p in answer["params"]]
    if any(not np.array_equal(params[0], p) for p in params[1:]):
        fail(f"{describe} changed the policy's parameters; it only differentiates",
             "changes_the_parameters")
    want = [fisher @ v.double().numpy() + damping * v.double().numpy() for v in (v1, v2)]
    scale = max(1.0, float(np.abs(want[0]).max()))
    atol, rtol = 2e-5 * scale, 2e-4
    got = results[0]
    if not close(got, want[0], atol=atol, rtol=rtol):
        v = v1.double().numpy()
        hint = diagnose(got, [
            (fisher @ v, f"it leaves out the damping: return (F + damping I) v, that is F v + "
                         f"{damping} * v"),
            (damping * v, "F v is 0: the old distribution is attached to the graph, so the KL "
                          "of the policy from itself is 0 for every theta; detach the old "
                          "distribution (compute it under torch.no_grad())"),
            (fisher @ v * damping, "it multiplies by the damping instead of adding damping * v"),
            (-fisher @ v + damping * v, "F v has the wrong sign"),
        ], atol=atol, rtol=rtol)
        fail(f"{describe}: {hint}" if hint else
             f"{describe} differs from (F + damping I) v, with F built explicitly as the "
             f"Hessian of the mean KL, {first_mismatch(got, want[0], atol, rtol)}",
             None if hint else "unnamed")
    if not close(results[2], results[0], atol=atol, rtol=rtol):
        fail(f"{describe}: the same v gave a different product on the third call "
             f"({first_mismatch(results[2], results[0], atol, rtol)}): the product must not "
             "keep state from earlier calls (a stored gradient, a graph kept alive)",
             "keeps_state_between_calls")
    if not close(results[1], want[1], atol=atol, rtol=rtol):
        fail(f"{describe}: the second vector's product is wrong "
             f"{first_mismatch(results[1], want[1], atol, rtol)}; each call builds its own "
             "graph", "keeps_state_between_calls")
    # The product is symmetric and positive semi-definite, as F + damping I is.
    a, b = v1.double().numpy(), v2.double().numpy()
    if abs(a @ results[1] - b @ results[0]) > 1e-4 * scale * np.abs(a).sum():
        fail(f"{describe}: v1 . (F v2) = {a @ results[1]:.6g} but v2 . (F v1) = "
             f"{b @ results[0]:.6g}; the Fisher matrix is symmetric", "not_symmetric")
    if a @ results[0] < -1e-6 * scale:
        fail(f"{describe}: v . (F v) = {a @ results[0]:.4g} < 0; the Fisher matrix is positive "
             "semi-definite", "not_positive_semidefinite")


@register("lab04.fisher_vector_product",
          uses={"kl_categorical": "lab04.kl_categorical",
                "kl_diag_gaussian": "lab04.kl_diag_gaussian"})
def check_fisher_vector_product(fisher_vector_product: Callable, *, seed: int = 0) -> int:
    """fisher_vector_product(policy, obs, v, damping) -> (F + damping I) v."""
    rng = np.random.default_rng(430 + seed)
    run_fvp(fisher_vector_product, POLICY_SPECS["categorical"] | {"seed": 430 + seed}, rng, 6,
            0.1, "a categorical")
    run_fvp(fisher_vector_product, POLICY_SPECS["gaussian"] | {"seed": 431 + seed}, rng, 5,
            0.05, "a Gaussian")
    run_fvp(fisher_vector_product, POLICY_SPECS["gaussian"] | {"seed": 432 + seed}, rng, 4,
            0.0, "a Gaussian")
    return 3


# ---------------------------------------------------------------------------------------------
# (c) conjugate gradient
# ---------------------------------------------------------------------------------------------


def spd_matrix(rng: np.random.Generator, n: int, eigenvalues=None) -> np.ndarray:
    """A random symmetric positive-definite matrix (with the given eigenvalues)."""
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    if eigenvalues is None:
        eigenvalues = rng.uniform(0.5, 5.0, size=n)
    return (q * np.asarray(eigenvalues, dtype=np.float64)) @ q.T


def run_cg(fn: Callable, matrix: np.ndarray, b: np.ndarray, n_iters: int, tol: float,
           describe: str, dtype=None) -> tuple[np.ndarray, int]:
    """The student's solution of ``matrix x = b`` and how many products it asked for."""
    torch = _torch()
    dtype = dtype or torch.float64
    product = MatrixProduct(matrix)
    x = call(fn, product, torch.tensor(b, dtype=dtype), n_iters, tol, describe=describe)
    return as_values(x, describe, b.shape), product.n_calls


@register("lab04.conjugate_gradient")
def check_conjugate_gradient(conjugate_gradient: Callable, *, seed: int = 0) -> int:
    """conjugate_gradient(Avp, b, n_iters, residual_tol) -> x with A x = b."""
    torch = _torch()
    rng = np.random.default_rng(440 + seed)
    n = 0
    # Enough iterations: the solve, in at most dim products.
    for dim in (5, 12):
        matrix, b = spd_matrix(rng, dim), rng.normal(size=dim)
        describe = (f"conjugate_gradient(Avp of a {dim}x{dim} SPD matrix, b, n_iters={dim + 5}, "
                    "residual_tol=1e-20)")
        _, mistakes = oracle("lab04.cg_iterates", matrix, b, dim + 5, 1e-20)
        x, calls = run_cg(conjugate_gradient, matrix, b, dim + 5, 1e-20, describe)
        want = np.linalg.solve(matrix, b)
        if not close(x, want, atol=1e-7, rtol=1e-6):
            hint = diagnose(x, mistakes, atol=1e-7, rtol=1e-6)
            fail(f"{describe}: {hint}" if hint else
                 f"{describe} is not the solution of A x = b "
                 f"{first_mismatch(x, want, 1e-7, 1e-6)} (np.linalg.solve gives it)",
                 None if hint else "unnamed")
        n += 1
    # Few distinct eigenvalues: converged after 2 products; the residual test stops it there.
    matrix, b = spd_matrix(rng, 8, [1.0] * 4 + [3.0] * 4), rng.normal(size=8)
    describe = ("conjugate_gradient(Avp of an 8x8 SPD matrix with 2 distinct eigenvalues, b, "
                "n_iters=10, residual_tol=1e-10)")
    x, calls = run_cg(conjugate_gradient, matrix, b, 10, 1e-10, describe)
    if not close(x, np.linalg.solve(matrix, b), atol=1e-7, rtol=1e-6):
        fail(f"{describe} is not the solution; in exact arithmetic CG solves a system with k "
             "distinct eigenvalues in k iterations", "unnamed")
    if calls > 3:
        fail(f"{describe} asked for {calls} products A v; it converges after 2, and r . r "
             "falls below residual_tol there: test the residual before each iteration and "
             "stop", "no_residual_stop")
    n += 1
    # Too few iterations: the n_iters-th iterate, not the solution.
    matrix, b = spd_matrix(rng, 10), rng.normal(size=10)
    describe = ("conjugate_gradient(Avp of a 10x10 SPD matrix, b, n_iters=3, "
                "residual_tol=1e-10)")
    want, mistakes = oracle("lab04.cg_iterates", matrix, b, 3, 1e-10)
    x, calls = run_cg(conjugate_gradient, matrix, b, 3, 1e-10, describe)
    if calls > 3:
        fail(f"{describe} asked for {calls} products A v; n_iters bounds them", "ignores_n_iters")
    if not close(x, want, atol=1e-9, rtol=1e-7):
        hint = diagnose(x, mistakes, atol=1e-9, rtol=1e-7)
        fail(f"{describe}: {hint}" if hint else
             f"{describe} is not the third iterate of conjugate gradient from x = 0 "
             f"{first_mismatch(x, want, 1e-9, 1e-7)}", None if hint else "unnamed")
    n += 1
    # float32 in, float32 out.
    matrix, b = spd_matrix(rng, 4), rng.normal(size=4)
    describe = "conjugate_gradient(Avp, b in float32, n_iters=10, residual_tol=1e-10)"
    x = call(conjugate_gradient, MatrixProduct(matrix), torch.tensor(b, dtype=torch.float32), 10,
             1e-10, describe=describe)
    if not isinstance(x, torch.Tensor) or x.dtype != torch.float32:
        fail(f"{describe} returned {getattr(x, 'dtype', type(x).__name__)}; return x in b's "
             "dtype", "wrong_dtype")
    return n + 1


# ---------------------------------------------------------------------------------------------
# (d) the line search
# ---------------------------------------------------------------------------------------------


ONLY_IMPROVEMENT = ("it tests only the improvement, and this step leaves the trust region: "
                    "accept a try only if its KL <= max_kl too")
ONLY_KL = ("it tests only the KL, and this step makes the surrogate worse: accept a try only "
           "if its improvement > 0 too")


def _gain_and_kl(gain: float, kl: float, max_kl: float) -> str:
    """``improvement ... and KL ... > max_kl ...``, with digits enough to tell KL from max_kl."""
    shown = repr(float(kl)) if abs(kl - max_kl) < 1e-3 * max_kl else f"{kl:.3g}"
    return (f"improvement {gain:.3g} and KL {shown} {'>' if kl > max_kl else '<='} "
            f"max_kl = {max_kl:g}")


def run_line_search(fn: Callable, problem: QuadraticTrustProblem, full_step: np.ndarray,
                    max_kl: float, coef: float, max_backtracks: int, describe: str) -> dict:
    """One line search on a quadratic problem that records every try: the tries, in order,
    stop at the first that qualifies; the answer's fields are those of that try."""
    torch = _torch()
    theta0 = torch.tensor(problem.theta0, dtype=torch.float64)
    out = call(fn, theta0.clone(), torch.tensor(full_step), problem, max_kl, coef,
               max_backtracks, describe=describe)
    if not isinstance(out, dict):
        fail(f"{describe} returned a {type(out).__name__}; return a dict with accepted, params, "
             "step_fraction, improvement, kl and n_backtracks", "not_a_dict")
    missing = [k for k in ("accepted", "params", "step_fraction", "improvement", "kl",
                           "n_backtracks") if k not in out]
    if missing:
        fail(f"{describe} returned a dict without {missing}", "missing_keys")
    tried = [np.asarray(t) for t in problem.tried]
    theta0 = np.asarray(problem.theta0)
    # What was tried: theta0 + coef^i full_step, i = 0, 1, ... in order.
    for i, theta in enumerate(tried):
        want = theta0 + coef**i * full_step
        if not close(theta, want, atol=1e-10, rtol=1e-8):
            compounding = theta0 + np.prod([coef**j for j in range(i + 1)]) * full_step
            named = close(theta, compounding, atol=1e-10, rtol=1e-8)
            fail(f"{describe}: try {i} evaluated theta0 + "
                 f"{np.dot(theta - theta0, full_step) / np.dot(full_step, full_step):.4g} "
                 f"full_step; try i is theta0 + coef**i * full_step = theta0 + {coef**i:.4g} "
                 "full_step" + (", each from theta0: this one shrinks the previous try again"
                                if named else ""),
                 "shrinks_from_the_previous_try" if named else "wrong_candidate")
    values = [problem.values(t) for t in tried]
    first_ok = next((i for i, (gain, kl) in enumerate(values) if gain > 0 and kl <= max_kl), None)
    accepted = bool(out["accepted"])
    params = np.asarray(out["params"].detach() if is_torch(out["params"]) else out["params"],
                        dtype=np.float64).ravel()
    if first_ok is None:
        if accepted:
            gain, kl = values[-1]
            why = (ONLY_KL if kl <= max_kl else ONLY_IMPROVEMENT)
            fail(f"{describe} accepted a step although none of the tries it made qualifies "
                 f"(the last has {_gain_and_kl(gain, kl, max_kl)}): {why}",
                 "checks_kl_only" if kl <= max_kl else "checks_improvement_only")
        if len(tried) < max_backtracks + 1:
            gains = ", ".join(f"({g:.3g}, {k:.3g})" for g, k in values)
            fail(f"{describe} stopped after {len(tried)} tries with (improvement, kl) = "
                 f"{gains}: none of them qualifies, so keep shrinking, up to max_backtracks = "
                 f"{max_backtracks} times", "stops_too_early")
        if not close(params, theta0, atol=0, rtol=0):
            fail(f"{describe}: no try qualifies, so params must be theta0 exactly; got "
                 f"{fmt(params)}", "does_not_restore_the_parameters")
        return out
    # Something qualifies: the first such try is the answer.
    if len(tried) > first_ok + 1:
        fail(f"{describe} went on after try {first_ok}, which qualifies (improvement "
             f"{values[first_ok][0]:.3g} > 0, KL {values[first_ok][1]:.3g} <= {max_kl:g}); "
             "accept the first try that does", "does_not_stop_at_the_first_good_step")
    if not accepted:
        fail(f"{describe} did not accept try {first_ok}, which qualifies (improvement "
             f"{values[first_ok][0]:.3g} > 0, KL {values[first_ok][1]:.3g} <= {max_kl:g})",
             "rejects_a_good_step")
    # Which tries did it skip? A search that tests one condition only accepts too early.
    for i in range(first_ok):
        gain, kl = values[i]
        if len(tried) == i + 1:
            fail(f"{describe} accepted try {i}, which has {_gain_and_kl(gain, kl, max_kl)}: "
                 + (ONLY_IMPROVEMENT if kl > max_kl else ONLY_KL),
                 "checks_improvement_only" if kl > max_kl else "checks_kl_only")
    want = theta0 + coef**first_ok * full_step
    if not close(params, want, atol=1e-10, rtol=1e-8):
        fail(f"{describe}: params should be the accepted try, theta0 + {coef**first_ok:.4g} "
             f"full_step, {first_mismatch(params, want, 1e-10, 1e-8)}", "wrong_params")
    for key, expected in (("step_fraction", coef**first_ok), ("n_backtracks", first_ok),
                          ("improvement", values[first_ok][0]), ("kl", values[first_ok][1])):
        if not math.isclose(float(out[key]), float(expected), rel_tol=1e-7, abs_tol=1e-10):
            fail(f"{describe}: {key} is {out[key]}, expected {expected:.6g}", f"wrong_{key}")
    return out


def trust_problem(rng: np.random.Generator, dim: int, curvature: float) -> QuadraticTrustProblem:
    """A quadratic surrogate with Hessian ``-curvature * F`` around a random ``theta0``."""
    f = spd_matrix(rng, dim)
    return QuadraticTrustProblem(rng.normal(size=dim), rng.normal(size=dim), curvature * f, f)


@register("lab04.line_search")
def check_line_search(line_search: Callable, *, seed: int = 0) -> int:
    """line_search(params_flat_old, full_step, evaluate, max_kl, backtrack_coef, max_backtracks)."""
    rng = np.random.default_rng(450 + seed)
    n = 0
    # The natural step beta s of the quadratic model, on a surrogate curved like the KL: the
    # KL of the full step is max_kl, but the surrogate overshoots when the curvature is large.
    for curvature, scale, max_kl in ((0.3, 1.0, 0.01), (6.0, 1.0, 0.01), (0.5, 3.0, 0.02)):
        problem = trust_problem(rng, 4, curvature)
        f, g = np.asarray(problem.f), np.asarray(problem.g)
        s = np.linalg.solve(f, g)
        full_step = scale * math.sqrt(2 * max_kl / (s @ f @ s)) * s
        describe = (f"line_search(theta0, full_step, evaluate, max_kl={max_kl}, "
                    f"backtrack_coef=0.8, max_backtracks=10) on a quadratic surrogate "
                    f"(curvature {curvature}, full step {scale}x the trust region's edge)")
        run_line_search(line_search, problem, full_step, max_kl, 0.8, 10, describe)
        n += 1
    # A direction that makes the surrogate worse: nothing qualifies, theta0 comes back.
    problem = trust_problem(rng, 3, 0.5)
    full_step = -0.1 * np.asarray(problem.g)
    describe = ("line_search(theta0, full_step downhill, evaluate, max_kl=0.05, "
                "backtrack_coef=0.5, max_backtracks=4) where no step improves the surrogate")
    run_line_search(line_search, problem, full_step, 0.05, 0.5, 4, describe)
    # Improvement everywhere but outside the trust region until it has shrunk a lot.
    problem = trust_problem(rng, 3, 0.0)
    full_step = 5.0 * np.asarray(problem.g) / np.linalg.norm(problem.g)
    describe = ("line_search(theta0, a long full_step, evaluate, max_kl=0.001, "
                "backtrack_coef=0.5, max_backtracks=3) where every try improves but none "
                "is inside the trust region")
    run_line_search(line_search, problem, full_step, 0.001, 0.5, 3, describe)
    return n + 2


# ---------------------------------------------------------------------------------------------
# (e) one TRPO step
# ---------------------------------------------------------------------------------------------


def trpo_case(spec: dict, rng: np.random.Generator, n_obs: int, zero_advantages: bool = False,
              narrowing: bool = False):
    """Observations, actions drawn from the policy, advantages and ``logp_old`` for one step.

    With ``narrowing`` (a Gaussian policy), the advantages reward actions near the mean,
    ``1 - mean_d z_d^2`` with ``z = (a - mean) / std``: the step shrinks the log-stds, where the
    true KL grows faster than its quadratic model, so the full step ``beta s`` leaves the trust
    region and the line search has to shrink it.
    """
    torch = _torch()
    policy = course_policy(**spec)
    obs = torch.tensor(rng.normal(size=(n_obs, spec["obs_dim"])), dtype=torch.float32)
    with torch.no_grad():
        dist = policy.distribution(obs)
        actions = dist.sample(torch.Generator().manual_seed(int(rng.integers(1 << 30))))
        logp_old = dist.log_prob(actions)
        if narrowing:
            z = (actions - dist.mean) / dist.log_std.exp()
            return obs, actions, (1.0 - (z**2).mean(-1)).float(), logp_old
    advantages = torch.zeros(n_obs) if zero_advantages else \
        torch.tensor(rng.normal(size=n_obs), dtype=torch.float32)
    return obs, actions, advantages, logp_old


def surrogate_and_kl(spec: dict, flat, obs, actions, advantages, logp_old,
                     same_std: bool = False) -> tuple[float, float]:
    """The surrogate's gain over theta_old and the mean KL(old || new) at the flat parameters
    ``flat``, with ``torch.distributions`` on a copy of the policy. With ``same_std`` (a
    Gaussian), the KL is taken as if the old distribution had the new log-stds: what a kept
    ``DiagGaussian`` that shares the policy's ``log_std`` parameter measures."""
    torch = _torch()
    from torch.distributions import Categorical, Independent, Normal, kl_divergence

    policy = course_policy(**spec)
    with torch.no_grad():
        def dist(net):
            d = net.distribution(obs)
            if spec["kind"] == "categorical":
                return Categorical(logits=d.logits.double())
            return Independent(Normal(d.mean.double(),
                                      d.log_std.double().exp().expand(d.mean.shape)), 1)

        old = dist(policy)
        offset = 0
        for p in policy.parameters():
            p.copy_(torch.as_tensor(flat[offset:offset + p.numel()]).reshape(p.shape))
            offset += p.numel()
        new = dist(policy)
        ratio = (new.log_prob(actions) - logp_old.double()).exp()
        gain = float((ratio * advantages.double()).mean() - advantages.double().mean())
        if same_std and spec["kind"] != "categorical":
            old = Independent(Normal(old.base_dist.loc, new.base_dist.scale), 1)
        return gain, float(kl_divergence(old, new).mean())


def run_trpo_step(fn: Callable, spec: dict, rng: np.random.Generator, n_obs: int,
                  max_kl: float, label: str, zero_advantages: bool = False,
                  narrowing: bool = False) -> None:
    """One TRPO step on a policy built in the kernel: the parameters it leaves against the
    oracle's step, inside the trust region, with the KL it reports."""
    torch = _torch()
    obs, actions, advantages, logp_old = trpo_case(spec, rng, n_obs, zero_advantages, narrowing)
    damping, cg_iters, coef, max_backtracks = 0.1, 60, 0.8, 10
    which = ("zero advantages" if zero_advantages else
             "advantages rewarding actions near the mean" if narrowing else "advantages")
    describe = (f"trpo_step({label} policy, obs ({n_obs}, {spec['obs_dim']}), actions, "
                f"{which}, logp_old, old_dist, max_kl={max_kl}, damping={damping}, "
                f"cg_iters={cg_iters})")
    args = (obs, actions, advantages, logp_old, OLD_DISTRIBUTION, max_kl, damping, cg_iters,
            coef, max_backtracks)
    answer = call(in_kernel(WithPolicy(fn, spec, [args])).run, describe=describe)
    info = answer["results"][0]
    flat = np.asarray(answer["params"][0], dtype=np.float64)
    theta0 = torch.cat([p.detach().reshape(-1) for p in course_policy(**spec).parameters()])
    theta0 = theta0.double().numpy()
    if not np.isfinite(flat).all():
        fail(f"{describe} left non-finite parameters" + (
            ": with zero advantages g = 0, so s = 0 and s.F s = 0; take no step then instead "
            "of dividing by it" if zero_advantages else ""), "non_finite_parameters")
    if not isinstance(info, dict) or "accepted" not in info:
        fail(f"{describe} returned a {type(info).__name__}; return the line search's dict "
             "(with accepted, step_fraction, kl, improvement, beta)", "not_a_dict")
    if zero_advantages:
        if not np.array_equal(flat, theta0):
            fail(f"{describe} changed the parameters although the gradient is 0", "moves_at_g_0")
        return
    want, mistakes = oracle("lab04.trpo_step", spec, obs, actions, advantages, max_kl, damping,
                            coef, max_backtracks)
    atol = 2e-4 * max(1.0, float(np.abs(want - theta0).max()))
    gain, kl = surrogate_and_kl(spec, flat, obs, actions, advantages, logp_old)
    moved = not np.array_equal(flat, theta0)
    reported = info.get("kl")
    if moved and isinstance(reported, (int, float)) and not math.isclose(
            float(reported), kl, rel_tol=1e-3, abs_tol=1e-6):
        _, aliased = surrogate_and_kl(spec, flat, obs, actions, advantages, logp_old,
                                      same_std=True)
        named = spec["kind"] != "categorical" and math.isclose(float(reported), aliased,
                                                               rel_tol=1e-3, abs_tol=1e-6)
        fail(f"{describe}: info['kl'] is {float(reported):.6g}, but the mean KL(old || new) at "
             f"the parameters it left is {kl:.6g}" +
             (": its old distribution moved with the parameters. GaussianPolicy.distribution "
              "puts the log_std parameter itself into the DiagGaussian, so once set_flat "
              "changes it the kept old_dist changes too and the KL loses its log-std part: "
              "take snapshot_distribution(old_dist) before changing anything" if named else
              ": measure the KL against the old distribution, at the accepted parameters"),
             "old_distribution_moves_with_the_parameters" if named else "reported_kl_wrong")
    if moved and kl > max_kl * (1 + 1e-4):
        hint = diagnose(flat, mistakes, atol=atol, rtol=1e-4)
        fail(f"{describe} left the policy at mean KL(old || new) = {kl:.4g} > max_kl = "
             f"{max_kl}" + (f": {hint}" if hint else ": accept a step only inside the trust "
                            "region, and leave the parameters at the accepted point"),
             None if hint else "leaves_the_trust_region")
    if moved and gain <= 0:
        fail(f"{describe} left the policy where the surrogate is {gain:.3g} below its value at "
             "theta_old: accept only a step that improves it", "makes_the_surrogate_worse")
    if not close(flat, want, atol=atol, rtol=1e-4):
        hint = diagnose(flat, mistakes, atol=atol, rtol=1e-4)
        fail(f"{describe}: {hint}" if hint else
             f"{describe} leaves the parameters away from TRPO's step (natural direction "
             "s = (F + damping I)^-1 g by conjugate gradient, beta = sqrt(2 max_kl / s.F s), "
             f"then the line search) {first_mismatch(flat, want, atol, 1e-4)}",
             None if hint else "unnamed")
    if not bool(info["accepted"]) == moved:
        fail(f"{describe}: info['accepted'] is {info['accepted']}, but the parameters "
             f"{'moved' if moved else 'did not move'}", "accepted_flag_wrong")


@register("lab04.trpo_step",
          uses={"fisher_vector_product": "lab04.fisher_vector_product",
                "conjugate_gradient": "lab04.conjugate_gradient",
                "line_search": "lab04.line_search", "kl_categorical": "lab04.kl_categorical",
                "kl_diag_gaussian": "lab04.kl_diag_gaussian"})
def check_trpo_step(trpo_step: Callable, *, seed: int = 0) -> int:
    """trpo_step(policy, obs, actions, advantages, logp_old, old_dist, max_kl, ...) in place."""
    rng = np.random.default_rng(460 + seed)
    run_trpo_step(trpo_step, POLICY_SPECS["categorical"] | {"seed": 460 + seed}, rng, 48, 0.01,
                  "a categorical")
    run_trpo_step(trpo_step, POLICY_SPECS["gaussian"] | {"seed": 461 + seed}, rng, 40, 0.02,
                  "a Gaussian")
    run_trpo_step(trpo_step, POLICY_SPECS["gaussian"] | {"seed": 463 + seed}, rng, 40, 0.2,
                  "a Gaussian", narrowing=True)
    run_trpo_step(trpo_step, POLICY_SPECS["categorical"] | {"seed": 462 + seed}, rng, 16, 0.01,
                  "a categorical", zero_advantages=True)
    return 4


# ---------------------------------------------------------------------------------------------
# (f) PPO's losses
# ---------------------------------------------------------------------------------------------


def ratio_case(rng: np.random.Generator, clip: float):
    """``logp``, ``logp_old`` and advantages with ratios in every region: inside the clip,
    past it on either side, with advantages of both signs."""
    torch = _torch()
    ratios = np.array([1.0, 1.05, 0.97, 1.0 + 2 * clip, 1.0 + 3 * clip, 1.0 - 2 * clip,
                       1.0 - 2.5 * clip, 1.0 + 2 * clip, 1.0 - 2 * clip, 1.1])
    signs = np.array([1, -1, 1, 1, -1, 1, -1, -1, 1, -1], dtype=np.float64)
    advantages = signs * rng.uniform(0.3, 2.0, size=ratios.size)
    logp_old = -rng.uniform(0.2, 2.0, size=ratios.size)
    logp = logp_old + np.log(ratios)
    return (torch.tensor(logp), torch.tensor(logp_old), torch.tensor(advantages), ratios)


@register("lab04.ppo_loss")
def check_ppo_loss(ppo_loss: Callable, *, seed: int = 0) -> int:
    """ppo_loss(logp, logp_old, advantages, clip) -> -mean min(r A, clip(r) A)."""
    torch = _torch()
    rng = np.random.default_rng(470 + seed)
    n = 0
    for clip in (0.2, 0.1):
        logp, logp_old, advantages, ratios = ratio_case(rng, clip)
        describe = (f"ppo_loss(logp (10,), logp_old (10,), advantages (10,), clip={clip}) with "
                    f"ratios {fmt(ratios, 2)}")
        out = call(ppo_loss, logp.clone(), logp_old.clone(), advantages.clone(), clip,
                   describe=describe)
        if not is_torch(out) or out.numel() != 1:
            fail(f"{describe} returned {type(out).__name__}"
                 f"{' of shape ' + str(tuple(out.shape)) if is_torch(out) else ''}; return a "
                 "0-d torch tensor, the loss to minimize", "not_a_scalar_tensor")
        got = float(out.detach().reshape(()))
        want, mistakes = oracle("lab04.ppo_loss", logp, logp_old, advantages, clip)
        if not math.isclose(got, float(want), rel_tol=1e-7, abs_tol=1e-10):
            hint = diagnose(np.array(got), [(np.array(m), text) for m, text in mistakes],
                            atol=1e-10, rtol=1e-7)
            fail(f"{describe} is {got:.6g}, expected {float(want):.6g}" +
                 (f": {hint}" if hint else ". The loss is -mean_t min(r_t A_t, "
                  "clip(r_t, 1 - clip, 1 + clip) A_t), r_t = exp(logp - logp_old)"),
                 None if hint else "unnamed")
        grads = gradient(ppo_loss, [logp, logp_old, advantages], "sum", (), describe=describe,
                         extra_args=(clip,))
        if grads[0] is None:
            fail(f"{describe} has no gradient path to logp; build it from logp with torch "
                 "operations", "no_gradient_to_logp")
        g = np.asarray(grads[0], dtype=np.float64)
        # The unclipped term is active (and pulls) inside the clip and where the ratio moved
        # the wrong way; past the clip in the direction the advantage rewards it is flat.
        a = advantages.numpy()
        flat = ((a > 0) & (ratios > 1 + clip)) | ((a < 0) & (ratios < 1 - clip))
        for i in range(ratios.size):
            region = ("past the clip in the direction its advantage rewards" if flat[i] else
                      "inside the clip" if abs(ratios[i] - 1) <= clip else
                      "past the clip in the direction its advantage punishes")
            want_g = 0.0 if flat[i] else -ratios[i] * a[i] / ratios.size
            if not math.isclose(g[i], want_g, rel_tol=1e-6, abs_tol=1e-12):
                if flat[i]:
                    why = ("there the clipped term is the smaller one and constant, so nothing "
                           "should push the ratio further: take the min of the two terms, and "
                           "clip the ratio, not the advantage")
                    mistake = "gradient_past_the_clip"
                elif g[i] == 0:
                    why = ("there the unclipped term r A is the smaller one and must pull the "
                           "ratio back: a max instead of the min, or clipping both terms, "
                           "loses that")
                    mistake = "no_gradient_where_the_clip_hurts"
                else:
                    why = "d loss / d logp_t = -r_t A_t / B where the unclipped term is active"
                    mistake = "wrong_gradient"
                fail(f"{describe}: d loss / d logp[{i}] is {g[i]:.4g}, expected {want_g:.4g} "
                     f"(ratio {ratios[i]:.2f}, advantage {a[i]:.2f}, {region}): {why}",
                     mistake)
        for j, name in ((1, "logp_old"), (2, "advantages")):
            if grads[j] is not None and np.abs(np.asarray(grads[j])).max() > 0:
                fail(f"{describe}: gradients flow into `{name}`; it is a constant of the loss: "
                     f"use {name}.detach()" + (" (the old policy's log-probabilities come from "
                                               "collection time)" if j == 1 else ""),
                     f"{name}_not_detached")
        n += 1
    # At r = 1 the clipped surrogate is the plain one: -mean(A), gradient -A / B.
    logp = torch.tensor(-rng.uniform(0.2, 2.0, size=6))
    advantages = torch.tensor(rng.normal(size=6))
    describe = "ppo_loss(logp, logp_old = logp, advantages (6,), clip=0.2)"
    out = call(ppo_loss, logp.clone(), logp.clone(), advantages.clone(), 0.2, describe=describe)
    got = float(out.detach().reshape(()))
    if not math.isclose(got, -float(advantages.mean()), rel_tol=1e-9, abs_tol=1e-12):
        fail(f"{describe} is {got:.6g}; at r = 1 the clipped surrogate is the plain one, "
             f"-mean(A) = {-float(advantages.mean()):.6g}", "unnamed")
    return n + 1


@register("lab04.value_loss")
def check_value_loss(value_loss: Callable, *, seed: int = 0) -> int:
    """value_loss(values, returns) -> mean squared error, no gradient into returns."""
    torch = _torch()
    rng = np.random.default_rng(480 + seed)
    for size in (7, 1):
        values = torch.tensor(rng.normal(size=size))
        returns = torch.tensor(rng.normal(size=size))
        describe = f"value_loss(values ({size},), returns ({size},))"
        out = call(value_loss, values.clone(), returns.clone(), describe=describe)
        if not is_torch(out) or out.numel() != 1:
            fail(f"{describe} returned {type(out).__name__}; return a 0-d torch tensor",
                 "not_a_scalar_tensor")
        got = float(out.detach().reshape(()))
        want = float(torch.nn.functional.mse_loss(values, returns))
        if not math.isclose(got, want, rel_tol=1e-9, abs_tol=1e-12):
            hint = diagnose(np.array(got), [
                (np.array(want / 2), "it has a factor 1/2; this lab's value loss is the plain "
                                     "mean squared error, as lab 03's fit_value"),
                (np.array(want * size), "it sums the squared errors; take their mean"),
                (np.array(math.sqrt(want)), "it is the root of the mean squared error"),
            ], atol=1e-12, rtol=1e-9) if size > 1 else None
            fail(f"{describe} is {got:.6g}, expected mean((values - returns)^2) = {want:.6g}" +
                 (f": {hint}" if hint else ""), None if hint else "unnamed")
        grads = gradient(value_loss, [values, returns], "sum", (), describe=describe)
        if grads[0] is None:
            fail(f"{describe} has no gradient path to values", "no_gradient_to_values")
        if grads[1] is not None and np.abs(np.asarray(grads[1])).max() > 0:
            fail(f"{describe}: gradients flow into `returns`; the targets (GAE advantages plus "
                 "values) are constants of the regression: use returns.detach(), or the loss "
                 "moves the targets towards the predictions", "returns_not_detached")
    return 2


def minibatch_case(spec: dict, rng: np.random.Generator, size: int) -> dict:
    """A minibatch for ``ppo_objective`` whose ratios are not 1 and whose advantages are far
    from standardized."""
    torch = _torch()
    obs, actions, advantages, logp_old = trpo_case(spec, rng, size)
    # Old log-probabilities a little off the current policy's, so that ratios are not 1.
    logp_old = logp_old + torch.tensor(rng.normal(scale=0.15, size=size), dtype=torch.float32)
    advantages = 3.0 + 2.0 * advantages   # mean and scale far from 0 and 1
    returns = torch.tensor(rng.normal(size=size), dtype=torch.float32)
    return {"obs": obs, "actions": actions, "logp_old": logp_old, "advantages": advantages,
            "returns": returns}


@register("lab04.ppo_objective",
          uses={"ppo_loss": "lab04.ppo_loss", "value_loss": "lab04.value_loss"})
def check_ppo_objective(ppo_objective: Callable, *, seed: int = 0) -> int:
    """ppo_objective(policy, value_net, minibatch, clip, vf_coef, ent_coef) -> (total, info)."""
    rng = np.random.default_rng(490 + seed)
    n = 0
    for kind, clip, vf_coef, ent_coef in (("categorical", 0.2, 0.5, 0.01),
                                          ("gaussian", 0.15, 0.7, 0.05)):
        spec = POLICY_SPECS[kind] | {"seed": 490 + seed + n}
        value = {"obs_dim": spec["obs_dim"], "hidden": (6,), "seed": 491 + seed + n}
        minibatch = minibatch_case(spec, rng, 32)
        describe = (f"ppo_objective({kind} policy, value_net, minibatch of 32 rows, clip={clip}, "
                    f"vf_coef={vf_coef}, ent_coef={ent_coef})")
        answer = call(in_kernel(WithPolicy(ppo_objective, spec,
                                           [(minibatch, clip, vf_coef, ent_coef)], value)).run,
                      describe=describe)
        out = answer["results"][0]
        if not isinstance(out, (tuple, list)) or len(out) != 2 or not isinstance(out[1], dict):
            fail(f"{describe} returned a {type(out).__name__}; return (total, info) with info a "
                 "dict", "not_a_pair")
        total, info = out
        if not is_torch(total) or total.numel() != 1:
            fail(f"{describe}: total should be a 0-d tensor, got {type(total).__name__}",
                 "not_a_scalar_tensor")
        got = float(total.reshape(()))
        want, mistakes = oracle("lab04.ppo_objective", spec, value, minibatch, clip, vf_coef,
                                ent_coef)
        facts = oracle("lab04.ppo_info", spec, minibatch, clip)
        if not math.isclose(got, float(want), rel_tol=1e-5, abs_tol=1e-6):
            hint = diagnose(np.array(got), [(np.array(m), text) for m, text in mistakes],
                            atol=1e-6, rtol=1e-5)
            fail(f"{describe}: total is {got:.6g}, expected {float(want):.6g}" +
                 (f": {hint}" if hint else ". total = ppo_loss(logp, logp_old, standardized "
                  "advantages, clip) + vf_coef * value_loss - ent_coef * mean entropy"),
                 None if hint else "unnamed")
        reach = answer["reaches"][0]
        if reach and not all(reach):
            which = "the policy" if not reach[0] else "the value network"
            fail(f"{describe}: total has no gradient path to {which}; both are trained by "
                 "this one loss", "loss_misses_a_network")
        for key in ("approx_kl", "clip_fraction", "entropy"):
            if key not in info:
                fail(f"{describe}: info has no {key!r}; the loops log it", "info_missing_keys")
        judge_info(ppo_objective, info, facts, describe)
        n += 1
    return n


def _own_k3_mean(ppo_objective: Callable, log_ratio: np.ndarray) -> float | None:
    """The mean of the student's own ``kl_k3`` over ``log_ratio``, or None if it can't be had.

    ``kl_k3`` is graded with the KL estimators; a wrong ``approx_kl`` that only repeats its
    mistake costs that exercise, not this one."""
    torch = _torch()
    describe = f"kl_k3(log_ratio of shape {log_ratio.shape})"
    try:
        out = call(_helper(ppo_objective, "kl_k3"), torch.tensor(log_ratio), describe=describe)
        return float(torch.as_tensor(out).double().mean())
    except (CheckFailure, TypeError, ValueError, RuntimeError):
        return None


def judge_info(ppo_objective: Callable, info: dict, facts: dict, describe: str) -> None:
    """``info['approx_kl']`` is the mean k3 estimate and ``info['clip_fraction']`` the share of
    ratios outside ``[1 - clip, 1 + clip]``, on the minibatch's log-ratios."""
    got = info["approx_kl"]
    got = float(got.reshape(())) if is_torch(got) else float(got)
    want = float(facts["approx_kl"])
    if not math.isclose(got, want, rel_tol=1e-3, abs_tol=1e-6):
        own = _own_k3_mean(ppo_objective, np.asarray(facts["log_ratio"], dtype=np.float64))
        if own is None or not math.isclose(got, own, rel_tol=1e-3, abs_tol=1e-6):
            hint = diagnose(np.array(got), [(np.array(m), text) for m, text in
                                            facts["approx_kl_mistakes"]], atol=1e-6, rtol=1e-3)
            fail(f"{describe}: info['approx_kl'] is {got:.6g}, expected the mean k3 estimate "
                 f"of KL(old || new), {want:.6g}" + (f": {hint}" if hint else ", with "
                                                     "log_ratio = logp - logp_old"),
                 None if hint else "approx_kl_wrong")
    got = info["clip_fraction"]
    got = float(got.reshape(())) if is_torch(got) else float(got)
    low, high = (float(x) for x in facts["clip_fraction"])
    if not low - 1e-9 <= got <= high + 1e-9:
        hint = diagnose(np.array(got), [(np.array(m), text) for m, text in
                                        facts["clip_fraction_mistakes"]], atol=1e-9, rtol=1e-9)
        fail(f"{describe}: info['clip_fraction'] is {got:.6g}, expected the share of ratios "
             f"outside [1 - clip, 1 + clip], {low:.6g}" + (f": {hint}" if hint else ""),
             None if hint else "clip_fraction_wrong")


# ---------------------------------------------------------------------------------------------
# (g) collecting from a vector env
# ---------------------------------------------------------------------------------------------

_COLLECT_FIELDS = ("obs", "actions", "rewards", "terminated", "truncated", "valid", "next_obs",
                   "logp_old", "values", "next_values", "episode_returns", "episode_lengths",
                   "n_valid")


def collect_scripts(n_steps: int, seed: int) -> list:
    """Episode scripts of four sub-envs: every way an episode can end, at different steps, a
    termination on an episode's first step, and one on the batch's very last step."""
    shift = seed % 2
    return [
        [(3 + shift, "terminated"), (2, "truncated"), (2, "both")],
        [(5, "truncated"), (1, "terminated"), (2 + shift, "terminated")],
        [(n_steps, "terminated")],
        [(1, "terminated"), (1, "truncated"), (4, "terminated")],
    ]


def run_collect_vector(fn: Callable, scripts: list, discrete: bool, n_steps: int, seed: int,
                       describe: str, before: int = 0) -> None:
    """``collect_vector`` on scripted envs, replayed call by call from what the envs saw.

    With ``before > 0``, a first call collects ``before`` steps and the batch checked is a
    second call's, continued from the first one's ``carry``: a sub-env that ended on the first
    call's last step starts the second with an autoreset, and an episode that spans both calls
    counts its rewards from both."""
    torch = _torch()
    answer = call(in_kernel(VectorRollout(fn, scripts, discrete, n_steps, seed,
                                          before=before)).run, describe=describe)
    batch, every_event = answer["result"], answer["events"]
    if len(every_event) != before + n_steps:
        fail(f"{describe} called envs.step {len(every_event)} times over its calls; each call "
             "makes n_steps calls, autoreset calls included", "wrong_number_of_steps")
    events = every_event[before:]
    if not isinstance(batch, dict):
        fail(f"{describe} returned a {type(batch).__name__}; return a dict of arrays",
             "not_a_dict")
    missing = [k for k in _COLLECT_FIELDS if k not in batch]
    if missing:
        fail(f"{describe} returned a dict without {missing}", "missing_keys")
    n_envs = len(scripts)

    def field(name, shape, dtype=np.float64):
        value = batch[name]
        value = value.detach().numpy() if is_torch(value) else np.asarray(value)
        if value.shape != tuple(shape):
            fail(f"{describe}: batch[{name!r}] has shape {value.shape}; expected {tuple(shape)} "
                 "(time first, then the sub-env)", "wrong_shape")
        return value.astype(dtype)

    T, n = n_steps, n_envs
    obs = field("obs", (T, n, 3))
    next_obs = field("next_obs", (T, n, 3))
    valid = field("valid", (T, n), bool)
    rewards, terminated = field("rewards", (T, n)), field("terminated", (T, n), bool)
    truncated = field("truncated", (T, n), bool)
    act_shape = (T, n) if discrete else (T, n, 2)
    actions = field("actions", act_shape)
    logp_old, values = field("logp_old", (T, n)), field("values", (T, n))
    next_values = field("next_values", (T, n))
    policy = course_policy("categorical" if discrete else "gaussian", 3, 3 if discrete else 2,
                           (8,), seed)
    value_net = course_value(3, (8,), seed)
    first = np.stack([ScriptedEnv(i, scripts[i], discrete).observe(0, 0) for i in range(n)])
    current = np.asarray(every_event[before - 1]["obs"]) if before else first
    for t, event in enumerate(events):
        where = f"{describe}, call {t} of envs.step"
        resetting = np.asarray(event["resetting"], dtype=bool)
        if not np.allclose(obs[t], current, atol=1e-6):
            i = int(np.argwhere(~np.isclose(obs[t], current, atol=1e-6).all(-1))[0][0])
            fail(f"{where}: batch['obs'][{t}, {i}] is not the observation sub-env {i} was in"
                 " (the one envs.reset or the previous envs.step returned)", "obs_not_current")
        sent = np.asarray(event["actions"], dtype=np.float64)
        want_sent = actions[t] if discrete else np.clip(actions[t], -1.0, 1.0)
        if not np.allclose(sent, want_sent, atol=1e-6):
            fail(f"{where}: envs.step got {fmt(sent)}, but batch['actions'][{t}] is "
                 f"{fmt(actions[t])}" + ("" if discrete else ": store the sampled action and "
                                         "send it clipped to the action space"),
                 "actions_not_the_ones_sent")
        for i in range(n):
            if bool(valid[t, i]) == bool(resetting[i]):
                if resetting[i]:
                    fail(f"{where}: sub-env {i} ended its episode at the previous call, so "
                         "here gymnasium's NEXT_STEP autoreset ignored the action and only "
                         f"reset it; batch['valid'][{t}, {i}] must be False. This step is not "
                         "a transition: never train on it", "autoreset_step_stored_as_real")
                fail(f"{where}: batch['valid'][{t}, {i}] is False, but sub-env {i} took a real "
                     "step here; only the call right after an episode ends is an autoreset",
                     "real_step_marked_invalid")
        if not np.allclose(next_obs[t][valid[t]], np.asarray(event["obs"])[valid[t]],
                           atol=1e-6):
            i = int(np.argwhere(valid[t] & ~np.isclose(next_obs[t], event["obs"],
                                                       atol=1e-6).all(-1))[0][0])
            ended = bool(event["terminated"][i] or event["truncated"][i])
            later = events[t + 1] if t + 1 < len(events) else None
            after_reset = (ended and later is not None and bool(later["resetting"][i])
                           and np.allclose(next_obs[t, i], later["obs"][i], atol=1e-6))
            fail(f"{where}: batch['next_obs'][{t}, {i}] is not the observation envs.step "
                 "returned" + (": at an episode's last step that is its true final "
                               "observation; under NEXT_STEP it is what step returns there"
                               if ended else "") +
                 (f", but this is the first observation of the next episode, which the "
                  f"autoreset call {t + 1} returned" if after_reset else ""),
                 "next_obs_recorded_after_the_reset" if after_reset
                 else "next_obs_not_returned_obs")
        for name, got, want in (("rewards", rewards[t], event["rewards"]),
                                ("terminated", terminated[t], event["terminated"]),
                                ("truncated", truncated[t], event["truncated"])):
            want = np.asarray(want, dtype=got.dtype)
            bad = valid[t] & ~np.isclose(got, want, atol=1e-9)
            if bad.any():
                i = int(np.argwhere(bad)[0][0])
                fail(f"{where}: batch[{name!r}][{t}, {i}] is {got[i]}, envs.step returned "
                     f"{want[i]}" + (": keep terminated and truncated apart, as step returns "
                                     "them" if name != "rewards" else ""), f"{name}_not_the_envs")
        current = np.asarray(event["obs"])
    # What the networks say: logp_old, values and next values.
    with torch.no_grad():
        flat_obs = torch.tensor(obs.reshape(T * n, 3), dtype=torch.float32)
        act = torch.tensor(actions.reshape(T * n, *act_shape[2:]),
                           dtype=torch.int64 if discrete else torch.float32)
        want_logp = policy.distribution(flat_obs).log_prob(act).double().numpy().reshape(T, n)
        want_values = value_net(flat_obs).double().numpy().reshape(T, n)
        want_next = value_net(torch.tensor(next_obs.reshape(T * n, 3), dtype=torch.float32))
        want_next = want_next.double().numpy().reshape(T, n)
    for name, got, want, what in (
            ("logp_old", logp_old, want_logp, "log pi(a_t | obs_t) of the stored action"),
            ("values", values, want_values, "V(obs_t)"),
            ("next_values", next_values, want_next, "V(next_obs_t), the observation the step "
                                                    "led to (at an episode's end, its final "
                                                    "one)")):
        bad = valid & ~np.isclose(got, want, atol=1e-5, rtol=1e-5)
        if bad.any():
            t, i = (int(x) for x in np.argwhere(bad)[0])
            fail(f"{describe}: batch[{name!r}][{t}, {i}] is {got[t, i]:.6g}; expected {what}, "
                 f"{want[t, i]:.6g}", f"{name}_wrong")
    # Episodes that ended, in order, with the rewards of their real steps only.
    # An episode that began in the first call counts that call's rewards too.
    want_returns, want_lengths, sub_env, after_reset = [], [], [], []
    running, length = np.zeros(n), np.zeros(n, dtype=int)
    ended_before: set[int] = set()
    for k, event in enumerate(every_event):
        live = ~np.asarray(event["resetting"], dtype=bool)
        running += np.where(live, event["rewards"], 0.0)
        length += live
        for i in np.flatnonzero(live & (np.asarray(event["terminated"]) |
                                        np.asarray(event["truncated"]))):
            if k >= before:
                want_returns.append(running[i])
                want_lengths.append(length[i])
                # began with an autoreset call, not envs.reset
                after_reset.append(i in sub_env or i in ended_before)
                sub_env.append(i)
            else:
                ended_before.add(int(i))
            running[i], length[i] = 0.0, 0
    got_returns = np.asarray(batch["episode_returns"], dtype=np.float64).ravel()
    got_lengths = np.asarray(batch["episode_lengths"], dtype=np.int64).ravel()
    if got_returns.shape != (len(want_returns),) or not np.allclose(got_returns, want_returns):
        # Summed since envs.reset, per sub-env: the sum was never restarted at an episode's end.
        unrestarted = [sum(r for r, j in zip(want_returns[:k + 1], sub_env[:k + 1],
                                             strict=True) if j == i)
                       for k, i in enumerate(sub_env)]
        named = (got_returns.shape == (len(want_returns),) and len(set(sub_env)) < len(sub_env)
                 and np.allclose(got_returns, unrestarted))
        fail(f"{describe}: batch['episode_returns'] is {fmt(got_returns)}; expected the "
             f"undiscounted return of each episode that ended, in order, {fmt(want_returns)}" +
             (": it does not restart the sum at each episode's end, so a return includes the "
              "earlier episodes of its sub-env" if named else " (an autoreset step adds nothing)"),
             "return_not_restarted_at_episode_end" if named else "episode_returns_wrong")
    if got_lengths.shape != (len(want_lengths),) or not np.array_equal(got_lengths,
                                                                        want_lengths):
        counted = np.asarray(want_lengths) + np.asarray(after_reset, dtype=int)
        named = (got_lengths.shape == counted.shape and any(after_reset)
                 and np.array_equal(got_lengths, counted))
        fail(f"{describe}: batch['episode_lengths'] is {got_lengths.tolist()}; expected "
             f"{[int(x) for x in want_lengths]}, real steps only" +
             (": it counts the autoreset call as a step of the episode it starts. Under "
              "NEXT_STEP that call only resets the sub-env (its valid is False): count valid "
              "steps only" if named else ""),
             "counts_the_autoreset_step" if named else "episode_lengths_wrong")
    if int(batch["n_valid"]) != int(valid.sum()):
        fail(f"{describe}: batch['n_valid'] is {batch['n_valid']}; the batch holds "
             f"{int(valid.sum())} real transitions", "n_valid_wrong")


@register("lab04.collect_vector")
def check_collect_vector(collect_vector: Callable, *, seed: int = 0) -> int:
    """collect_vector(envs, policy, value_net, n_steps, obs_normalizer, carry, seed) -> dict."""
    n = 0
    for discrete, n_steps in ((True, 9), (False, 8)):
        scripts = collect_scripts(n_steps, seed)
        describe = (f"collect_vector(SyncVectorEnv of 4 scripted envs "
                    f"({'Discrete(3)' if discrete else 'Box(-1, 1, (2,))'} actions), policy, "
                    f"value_net, n_steps={n_steps}, seed={500 + seed})")
        run_collect_vector(collect_vector, scripts, discrete, n_steps, 500 + seed, describe)
        n += 1
    return n


# ---------------------------------------------------------------------------------------------
# (h, i) the loops, checked by structure: what they pass their parts, replayed
# ---------------------------------------------------------------------------------------------

PPO_PARTS = ("collect_vector", "gae_vector", "ppo_objective")
TRPO_PARTS = ("collect_vector", "gae_vector", "trpo_step", "value_loss")


def _arg(record: dict, name: str, position: int):
    arguments = record["arguments"]
    if name in arguments:
        return arguments[name]
    values = list(arguments.values())
    return values[position] if position < len(values) else None


def _np(x, dtype=np.float64) -> np.ndarray:
    if is_torch(x):
        x = x.detach().numpy()
    return np.asarray(x, dtype=dtype)


def spy(loop: Callable, name: str, env_id: str, parts: tuple, limit: int, **kwargs) -> tuple:
    """Run the student's loop with its parts watched; return (answer, describe)."""
    shown = ", ".join(f"{k}={v}" for k, v in kwargs.items())
    describe = f"{name}({env_id!r}, {shown}, progress=False)"
    spied = Spied(loop, (env_id,), dict(kwargs, progress=False), parts, limit=limit)
    answer = call(in_kernel(spied).run, describe=describe)
    if not isinstance(answer, dict) or not isinstance(answer.get("calls"), list):
        fail(f"{describe}: the record of what {name} passed its parts came back malformed; run "
             "the notebook from the top in a fresh kernel", "malformed_record")
    missing = [p for p in parts if not answer["counts"].get(p)]
    if missing and answer.get("raised") is None:
        fail(f"{describe} never called {', '.join(missing)}. Build {name} from this notebook's "
             f"{', '.join(parts)}: the check watches what it passes them and replays its first "
             "iteration", "loop_skips_a_part")
    return answer, describe


def first_iteration(answer: dict, describe: str, name: str) -> tuple[dict, dict, list]:
    """The first ``collect_vector`` and ``gae_vector`` records, and every record made before
    the second ``collect_vector``."""
    calls = answer["calls"]
    collects = [i for i, r in enumerate(calls) if r["name"] == "collect_vector"]
    if not collects:
        reraise(answer, describe)
    end = collects[1] if len(collects) > 1 else len(calls)
    first = calls[:end]
    collect = calls[collects[0]]
    if collect.get("raised"):
        reraise(answer, describe)
    gae = next((r for r in first if r["name"] == "gae_vector"), None)
    if gae is None:
        reraise(answer, describe)
        fail(f"{describe}: the first iteration never called gae_vector", "loop_skips_a_part")
    return collect, gae, first


def reraise(answer: dict, describe: str) -> None:
    """Fail with the exception the loop raised, if it raised one, as ``call`` reports it."""
    raised = answer.get("raised")
    if raised is None:
        return
    from rlcourse.bridge import StudentError

    def rethrow():
        raise StudentError(str(raised.get("type", "Error")), str(raised.get("message", "")),
                           str(raised.get("where", "")))

    call(rethrow, describe=describe)


def check_collect_and_gae(collect: dict, gae: dict, describe: str, n_steps: int, seed: int,
                          gamma: float, lam: float, normalized_obs: bool) -> dict:
    """The first batch must reach gae_vector as it came (rewards, both flags, the valid mask),
    with the loop's gamma and lambda; return the batch."""
    where = f"{describe}, first iteration"
    if int(_arg(collect, "n_steps", 3) or -1) != n_steps:
        fail(f"{where}: collect_vector got n_steps={_arg(collect, 'n_steps', 3)}, the loop's "
             f"n_steps is {n_steps}", "wrong_n_steps")
    if _arg(collect, "carry", 5) is not None or _arg(collect, "seed", 6) != seed:
        carry = "a dict" if _arg(collect, "carry", 5) else None
        fail(f"{where}: the first collect_vector call must reset the envs with the loop's seed "
             f"(carry=None, seed={seed}); got carry={carry}, seed={_arg(collect, 'seed', 6)}",
             "first_reset_not_seeded")
    normalizer = _arg(collect, "obs_normalizer", 4)
    if normalized_obs and normalizer is None:
        fail(f"{where}: collect_vector got obs_normalizer=None although normalize_obs is True",
             "observations_not_normalized")
    batch = collect["result"]
    if not isinstance(batch, dict) or "valid" not in batch:
        fail(f"{where}: collect_vector returned a {type(batch).__name__}, not its dict of arrays",
             "malformed_record")
    gae_where = f"{where}: gae_vector(...)"
    for key, position in (("rewards", 0), ("values", 1), ("next_values", 2)):
        got = _np(_arg(gae, key, position))
        if got.shape != _np(batch[key]).shape or not np.allclose(got, batch[key]):
            fail(f"{gae_where} got {key} that are not the batch's: pass batch[{key!r}]" +
                 (" (with normalize_reward=False the rewards go in as collected)"
                  if key == "rewards" else ""), f"gae_{key}_not_the_batchs")
    terminated, truncated = _np(batch["terminated"], bool), _np(batch["truncated"], bool)
    got_term = _np(_arg(gae, "terminated", 3), bool)
    got_trunc = _np(_arg(gae, "truncated", 4), bool)
    if not np.array_equal(got_term, terminated):
        merged = np.array_equal(got_term, terminated | truncated) and truncated.any()
        fail(f"{gae_where} " + ("treats truncation as termination (it got terminated | "
                                "truncated): a time limit is not a terminal state, so GAE "
                                "must bootstrap there" if merged else
                                "got a terminated mask that is not the batch's"),
             "truncation_treated_as_termination" if merged else "gae_terminated_not_the_batchs")
    if not np.array_equal(got_trunc, truncated):
        fail(f"{gae_where} got a truncated mask that is not the batch's", "gae_truncated_wrong")
    got_valid = _arg(gae, "valid", 7)
    if got_valid is None or not np.array_equal(_np(got_valid, bool), _np(batch["valid"], bool)):
        fail(f"{gae_where} did not get the batch's valid mask: without it the autoreset steps "
             "count as transitions and join two episodes", "autoreset_steps_not_masked")
    for key, want, position in (("gamma", gamma, 5), ("lam", lam, 6)):
        got = _arg(gae, key, position)
        if got is None or not math.isclose(float(got), want):
            fail(f"{gae_where} got {key}={got}; the loop was called with {key}={want}",
                 f"ignores_{key}")
    return batch


def flat_rows(batch: dict, advantages: np.ndarray) -> dict:
    """The valid rows of a batch, flattened time-major as ``flatten_valid`` does."""
    keep = _np(batch["valid"], bool).reshape(-1)
    T, n = keep.size // _np(batch["valid"]).shape[1], _np(batch["valid"]).shape[1]

    def flat(x):
        x = _np(x)
        return x.reshape(T * n, *x.shape[2:])[keep]

    adv = flat(advantages)
    return {"obs": flat(batch["obs"]), "actions": flat(batch["actions"]),
            "logp_old": flat(batch["logp_old"]), "advantages": adv,
            "returns": adv + flat(batch["values"])}


def _standardize(x: np.ndarray) -> np.ndarray:
    return (x - x.mean()) / (x.std() + 1e-8)


def match_rows(rows: dict, obs: np.ndarray, where: str) -> np.ndarray:
    """Indexes of the batch's rows that ``obs`` (a minibatch's observations) are."""
    index = {}
    for i, row in enumerate(np.round(rows["obs"], 5)):
        index.setdefault(row.tobytes(), i)
    found = []
    for row in np.round(obs.reshape(obs.shape[0], -1), 5):
        i = index.get(row.tobytes())
        if i is None:
            fail(f"{where} got an observation that is not one of the batch's real steps: build "
                 "minibatches from the valid rows (flatten_valid), never from autoreset steps",
                 "minibatch_not_from_the_batch")
        found.append(i)
    return np.asarray(found)


def check_minibatch(mb: dict, rows: dict, where: str) -> np.ndarray:
    """A minibatch ``ppo_objective`` got: valid rows of the batch, with their collection-time
    ``logp_old``, targets ``A + V`` and GAE advantages; answers the rows' indexes."""
    if not isinstance(mb, dict) or any(k not in mb for k in ("obs", "actions", "logp_old",
                                                             "advantages", "returns")):
        fail(f"{where} got a minibatch that is not a dict of obs, actions, logp_old, advantages "
             "and returns", "malformed_minibatch")
    idx = match_rows(rows, _np(mb["obs"]), where)
    logp_old = _np(mb["logp_old"])
    if not np.allclose(logp_old, rows["logp_old"][idx], atol=1e-5):
        fail(f"{where} got logp_old that are not the log-probabilities from collection time: "
             "they must stay fixed while the policy moves, or the ratio is 1 and nothing is "
             "clipped", "logp_old_recomputed")
    returns = _np(mb["returns"])
    if not np.allclose(returns, rows["returns"][idx], atol=1e-4, rtol=1e-4):
        named = np.allclose(returns, rows["advantages"][idx], atol=1e-4, rtol=1e-4)
        fail(f"{where} got value targets that are not advantages + values" +
             (": they are the advantages. V(s) estimates a return, so regress it on "
              "A + V(s), the lambda-return" if named else ""),
             "value_fit_to_the_advantages" if named else "value_targets_wrong")
    adv = _np(mb["advantages"])
    if adv.size > 1 and not np.allclose(_standardize(adv), _standardize(rows["advantages"][idx]),
                                        atol=1e-3):
        fail(f"{where} got advantages that are not the batch's GAE advantages (up to a "
             "positive affine map)", "advantages_not_gaes")
    return idx


def check_ppo_iteration(answer: dict, describe: str, n_steps: int, seed: int, gamma: float,
                        lam: float, n_epochs: int, minibatch_size: int, clip: float,
                        vf_coef: float, ent_coef: float) -> None:
    """PPO's first iteration, replayed from what the loop passed its parts."""
    collect, gae, first = first_iteration(answer, describe, "ppo")
    batch = check_collect_and_gae(collect, gae, describe, n_steps, seed, gamma, lam, True)
    if gae.get("raised"):
        reraise(answer, describe)
    rows = flat_rows(batch, _np(gae["result"]))
    steps = [r for r in first if r["name"] == "ppo_objective"]
    n_rows = rows["obs"].shape[0]
    per_epoch = math.ceil(n_rows / minibatch_size)
    if answer.get("raised") is None and len(steps) != n_epochs * per_epoch:
        dropped = n_rows % minibatch_size and len(steps) == n_epochs * (n_rows // minibatch_size)
        fail(f"{describe}: the first iteration made {len(steps)} minibatch steps; with "
             f"{n_rows} valid rows, minibatch_size={minibatch_size} and n_epochs={n_epochs} it "
             f"makes {n_epochs} x {per_epoch}" +
             (f": it drops the last, partial minibatch of each epoch (its "
              f"{n_rows % minibatch_size} rows are never trained on); take "
              "range(0, n_rows, minibatch_size)" if dropped else ""),
             "drops_the_last_minibatch" if dropped else "wrong_number_of_minibatch_steps")
    for k, record in enumerate(steps):
        where = f"{describe}, first iteration, minibatch step {k}: ppo_objective(...)"
        for key, want, position in (("clip", clip, 3), ("vf_coef", vf_coef, 4),
                                    ("ent_coef", ent_coef, 5)):
            got = _arg(record, key, position)
            if got is None or not math.isclose(float(got), want):
                fail(f"{where} got {key}={got}; the loop was called with {key}={want}",
                     f"ignores_{key}")
        idx = check_minibatch(_arg(record, "minibatch", 2), rows, where)
        if idx.size > minibatch_size:
            fail(f"{where} got {idx.size} rows; minibatch_size is {minibatch_size}",
                 "minibatch_too_large")
    if answer.get("raised") is None:
        orders = []
        for epoch in range(n_epochs):
            seen = np.concatenate([check_minibatch(_arg(r, "minibatch", 2), rows, describe)
                                   for r in steps[epoch * per_epoch:(epoch + 1) * per_epoch]])
            if np.sort(seen).tolist() != list(range(n_rows)):
                fail(f"{describe}: epoch {epoch} of the first iteration did not use every valid "
                     "row exactly once; an epoch is one pass over the batch, in shuffled "
                     "minibatches", "epoch_not_a_pass_over_the_batch")
            orders.append(seen.tolist())
        # A random order is never the batch's own; nor, for 2 epochs and more, the same twice.
        if n_rows > 2 and orders[0] == list(range(n_rows)):
            fail(f"{describe}: epoch 0 of the first iteration took the rows in the batch's "
                 "order, so every minibatch holds consecutive steps of the same episodes: "
                 "shuffle the rows anew at each epoch (a permutation of the row indexes)",
                 "minibatches_not_shuffled")
        if n_rows > 2 and n_epochs > 1 and all(o == orders[0] for o in orders[1:]):
            fail(f"{describe}: every epoch of the first iteration took the rows in the same "
                 "order, so each epoch repeats the same minibatches: shuffle the rows anew at "
                 "each epoch", "same_minibatches_every_epoch")
    reraise(answer, describe)


def check_trpo_iteration(answer: dict, describe: str, n_steps: int, seed: int, gamma: float,
                         lam: float, max_kl: float) -> None:
    """TRPO's first iteration, replayed from what the loop passed its parts."""
    collect, gae, first = first_iteration(answer, describe, "trpo")
    batch = check_collect_and_gae(collect, gae, describe, n_steps, seed, gamma, lam, True)
    if gae.get("raised"):
        reraise(answer, describe)
    rows = flat_rows(batch, _np(gae["result"]))
    step = next((r for r in first if r["name"] == "trpo_step"), None)
    if step is None:
        reraise(answer, describe)
        fail(f"{describe}: the first iteration never called trpo_step", "loop_skips_a_part")
    where = f"{describe}, first iteration: trpo_step(...)"
    obs = _np(_arg(step, "obs", 1))
    if obs.shape != rows["obs"].shape or not np.allclose(obs, rows["obs"], atol=1e-6):
        fail(f"{where} did not get the batch's valid observations (flatten_valid)",
             "trpo_step_obs_not_the_batchs")
    if not np.allclose(_np(_arg(step, "logp_old", 4)), rows["logp_old"], atol=1e-5):
        fail(f"{where} got logp_old that are not the log-probabilities from collection time",
             "logp_old_recomputed")
    adv = _np(_arg(step, "advantages", 3))
    want = _standardize(rows["advantages"])
    n_rows = want.size
    # Either standard deviation will do: with ddof=1 the result is want * sqrt((n - 1) / n).
    if adv.shape == want.shape and not np.allclose(adv, want, atol=1e-4) and n_rows > 1 and \
            np.allclose(adv, want * math.sqrt((n_rows - 1) / n_rows), atol=1e-4):
        want = adv
    if adv.shape != want.shape or not np.allclose(adv, want, atol=1e-4):
        raw = adv.shape == want.shape and np.allclose(adv, rows["advantages"], atol=1e-4)
        fail(f"{where} got advantages that are not the batch's GAE advantages standardized over "
             "the whole batch" + (": they are not standardized; one TRPO step uses the whole "
                                  "batch, so standardize it once (mean 0, std 1)" if raw else ""),
             "advantages_not_standardized" if raw else "advantages_not_gaes")
    got = _arg(step, "max_kl", 6)
    if got is None or not math.isclose(float(got), max_kl):
        fail(f"{where} got max_kl={got}; the loop was called with max_kl={max_kl}",
             "ignores_max_kl")
    def among(values: np.ndarray, pool: np.ndarray) -> bool:
        pool = np.sort(pool)
        at = np.clip(np.searchsorted(pool, values), 1, pool.size - 1)
        nearest = np.minimum(np.abs(pool[at] - values), np.abs(pool[at - 1] - values))
        return bool((nearest <= 1e-4 * np.maximum(1.0, np.abs(values))).all())

    for record in [r for r in first if r["name"] == "value_loss"]:
        targets = _np(_arg(record, "returns", 1)).ravel()
        where = f"{describe}, first iteration: value_loss(...)"
        if not among(targets, rows["returns"]):
            named = among(targets, rows["advantages"])
            scaled = not named and among(targets, want + rows["returns"] - rows["advantages"])
            fail(f"{where} got targets that are not advantages + values" +
                 (": they are the advantages; regress V on the lambda-returns A + V(s)"
                  if named else
                  ": they add the standardized advantages to the values; the standardized "
                  "ones are for the policy step only, V regresses on A + V(s) with the raw "
                  "GAE advantages" if scaled else ""),
                 "value_fit_to_the_advantages" if named else
                 "value_targets_use_standardized_advantages" if scaled else
                 "value_targets_wrong")
    reraise(answer, describe)


def check_history(result, describe: str, keys: tuple, total_steps: int) -> dict:
    """The loop's history: a dict with ``keys`` whose step counts rise to ``total_steps``."""
    history = getattr(result, "history", None)
    if not isinstance(history, dict):
        fail(f"{describe} returned {type(result).__name__}; return a TrainResult whose history "
             "is a dict of lists", "no_history")
    missing = [k for k in keys if k not in history]
    if missing:
        fail(f"{describe}: history has no {missing}", "history_missing_keys")
    steps = np.asarray(history["steps"], dtype=np.float64)
    if steps.size == 0 or steps[-1] < total_steps or np.any(np.diff(steps) <= 0):
        fail(f"{describe}: history['steps'] is {steps[:5].astype(int).tolist()}...; it counts "
             f"the real environment steps so far and ends at or past total_steps = "
             f"{total_steps}", "steps_not_counted")
    return history


def learns(history: dict, describe: str, threshold: float, what: str) -> None:
    """The mean return of the last three iterations reaches ``threshold``."""
    returns = np.asarray(history["mean_return"], dtype=np.float64)
    tail = returns[-3:][np.isfinite(returns[-3:])]
    score = float(tail.mean()) if tail.size else float("nan")
    if not score >= threshold:
        fail(f"{describe}: the mean return of the last three iterations is {score:.1f}; "
             f"{what} reaches {threshold:g} and more on this budget. The structure above "
             "checked out, so look at the update itself: the sign of the loss, the optimizer "
             "step, and the learning rate", "does_not_learn")


# Pendulum-v1 never terminates and its time limit cuts every episode at step 200: one
# iteration of 256 steps per env is enough to see truncations and autoreset steps reach the
# loop's parts, which the learning runs' first batches may not show (a CartPole episode that
# lasts 500 steps comes late, if at all).
TIME_LIMITED = "Pendulum-v1"


def run_ppo(ppo: Callable, env_id: str, total_steps: int, seed: int, threshold: float | None,
            **kwargs) -> None:
    """Run ``ppo`` with its parts watched; check its first iteration, its history and (unless
    ``threshold`` is None) that it learns."""
    settings = dict(total_steps=total_steps, seed=seed, **kwargs)
    n_epochs, mb = settings.get("n_epochs", 10), settings.get("minibatch_size", 512)
    n_steps, n_envs = settings.get("n_steps", 256), settings.get("n_envs", 8)
    per_epoch = math.ceil(n_steps * n_envs / mb)
    answer, describe = spy(ppo, "ppo", env_id, PPO_PARTS, n_epochs * per_epoch + 2, **settings)
    check_ppo_iteration(answer, describe, n_steps, seed, settings.get("gamma", 0.99),
                        settings.get("lam", 0.95), n_epochs, mb, settings.get("clip", 0.2),
                        settings.get("vf_coef", 0.5), settings.get("ent_coef", 0.0))
    history = check_history(answer["result"], describe, ("steps", "mean_return", "approx_kl",
                                                         "clip_fraction"), total_steps)
    if threshold is not None:
        learns(history, describe, threshold, "the course's PPO")


def run_trpo(trpo: Callable, env_id: str, total_steps: int, seed: int, threshold: float | None,
             **kwargs) -> None:
    """Run ``trpo`` with its parts watched; check its first iteration, its history and (unless
    ``threshold`` is None) that it learns."""
    settings = dict(total_steps=total_steps, seed=seed, **kwargs)
    answer, describe = spy(trpo, "trpo", env_id, TRPO_PARTS, 64, **settings)
    check_trpo_iteration(answer, describe, settings.get("n_steps", 1024), seed,
                         settings.get("gamma", 0.99), settings.get("lam", 0.95),
                         settings.get("max_kl", 0.01))
    history = check_history(answer["result"], describe, ("steps", "mean_return", "kl"),
                            total_steps)
    kls = np.asarray(history["kl"], dtype=np.float64)
    if (kls > settings.get("max_kl", 0.01) * 1.0001).any():
        fail(f"{describe}: history['kl'] reaches {kls.max():.4g} > max_kl: every accepted step "
             "stays in the trust region", "leaves_the_trust_region")
    if threshold is not None:
        learns(history, describe, threshold, "the course's TRPO")


@register("lab04.ppo", uses={"collect_vector": "lab04.collect_vector",
                             "ppo_objective": "lab04.ppo_objective",
                             "ppo_loss": "lab04.ppo_loss", "value_loss": "lab04.value_loss"})
def check_ppo(ppo: Callable, *, seed: int = 0) -> int:
    """ppo(env_id, total_steps, ...) -> TrainResult, built from the notebook's parts."""
    run_ppo(ppo, TIME_LIMITED, 1, seed, None, n_envs=2, n_steps=256, n_epochs=2,
            minibatch_size=128, gamma=0.97, lam=0.9, clip=0.2, vf_coef=0.5, ent_coef=0.0,
            normalize_reward=False)
    run_ppo(ppo, "CartPole-v1", 16_384, seed, 75.0, n_envs=4, n_steps=128, n_epochs=4,
            minibatch_size=128, gamma=0.98, lam=0.9, clip=0.2, vf_coef=0.5, ent_coef=0.01,
            lr=1e-3, normalize_reward=False)
    return 2


@register("lab04.trpo", uses={"collect_vector": "lab04.collect_vector",
                              "trpo_step": "lab04.trpo_step", "value_loss": "lab04.value_loss",
                              "fisher_vector_product": "lab04.fisher_vector_product",
                              "conjugate_gradient": "lab04.conjugate_gradient",
                              "line_search": "lab04.line_search",
                              "kl_categorical": "lab04.kl_categorical",
                              "kl_diag_gaussian": "lab04.kl_diag_gaussian"})
def check_trpo(trpo: Callable, *, seed: int = 0) -> int:
    """trpo(env_id, total_steps, ...) -> TrainResult, built from the notebook's parts."""
    run_trpo(trpo, TIME_LIMITED, 1, seed, None, n_envs=2, n_steps=256, gamma=0.97, lam=0.9,
             max_kl=0.02, vf_epochs=2, normalize_reward=False)
    run_trpo(trpo, "CartPole-v1", 16_384, seed, 70.0, n_envs=4, n_steps=256, gamma=0.98,
             lam=0.9, max_kl=0.02, normalize_reward=False)
    return 2
