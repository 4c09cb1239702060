"""Hidden checks for lab 04: further cases that students don't see in their notebook, and the
oracles the visible checks ask for by name.

The hidden cases reuse the visible checks' oracles on settings the visible checks leave out:
wider categorical policies and longer batches, float32 Gaussians with per-row log-stds, larger
conjugate-gradient systems, line searches that must shrink all the way, TRPO steps near the
edge of the trust region, other clips and coefficients, vector envs of other shapes, and the
loops on a MuJoCo env with continuous actions.
"""

from __future__ import annotations

import math

import numpy as np

from rlcourse.checks import call, register
from rlcourse.checks.lab04 import (
    POLICY_SPECS,
    TIME_LIMITED,
    _categorical_case,
    _gaussian_case,
    as_values,
    collect_scripts,
    explicit_fisher,
    run_cg,
    run_collect_vector,
    run_fvp,
    run_kl_categorical,
    run_kl_diag_gaussian,
    run_line_search,
    run_ppo,
    run_trpo,
    run_trpo_step,
    spd_matrix,
    trust_problem,
)
from rlcourse.checks.oracles import oracle_def
from rlcourse.checks.toolkit import close
from rlcourse.portable import fail
from rlcourse.probes import course_policy, course_value

# ---------------------------------------------------------------------------------------------
# Oracles: the definitions, literally, and what known mistakes give
# ---------------------------------------------------------------------------------------------


@oracle_def("lab04.kl_estimators")
def kl_estimators(log_ratio):
    """``(k1, k3, k1's known mistakes, k3's known mistakes)`` for per-sample log-ratios."""
    import torch

    x = log_ratio.double()
    k1 = (-x).numpy()
    k3 = (torch.expm1(x) - x).numpy()
    mistakes1 = [
        (x.numpy(), "k1 has the wrong sign: k1 = -log r = log pi_old(a) - log pi_new(a), whose "
                    "mean over actions a ~ pi_old is KL(old || new)"),
        (torch.expm1(x).numpy(), "that is r - 1, the control variate of k3, whose mean under "
                                 "pi_old is 0; k1 = -log r"),
    ]
    mistakes = [
        (k1, "that is k1 = -log r; k3 adds r - 1, which has mean 0 under pi_old and makes "
             "every sample >= 0"),
        ((torch.expm1(-x) + x).numpy(), "it uses r = pi_old / pi_new; r = exp(log_ratio) = "
                                        "pi_new / pi_old"),
        ((torch.exp(x) - 1 + x).numpy(), "it adds log r; k3 = (r - 1) - log r"),
        ((0.5 * x**2).numpy(), "that is k2 = (log r)^2 / 2, which is biased; k3 is "
                               "(r - 1) - log r"),
    ]
    # exp(x) - 1 loses a log-ratio of 1e-9 to cancellation; expm1 keeps it. Only the entries
    # near r = 1 show it, and only relative to their size (k3 ~ x^2 / 2 there).
    cancelled = (torch.exp(x) - 1 - x).numpy()
    tiny = np.abs(x.numpy()) < 1e-6
    if not np.allclose(cancelled[tiny], k3[tiny], atol=1e-30, rtol=1e-6):
        mistakes.append((cancelled, "r - 1 computed as exp(log_ratio) - 1 cancels when r is "
                                    "near 1: use torch.expm1(log_ratio)"))
    return k1, k3, mistakes1, mistakes


def _cg(matrix: np.ndarray, b: np.ndarray, n_iters: int, tol: float, swap: bool = False,
        plus: bool = False) -> np.ndarray:
    x, r = np.zeros_like(b), b.copy()
    p, rr = b.copy(), b @ b
    for _ in range(n_iters):
        if rr < tol:
            break
        ap = matrix @ p
        alpha = rr / (p @ ap)
        x = x + alpha * p
        r = r + alpha * ap if plus else r - alpha * ap
        rr_new = r @ r
        beta = rr_new / rr
        if swap:
            alpha, beta = beta, alpha
            p = r + beta * p
        else:
            p = r + beta * p
        rr = rr_new
    return x


@oracle_def("lab04.cg_iterates")
def cg_iterates(matrix, b, n_iters, tol):
    """Conjugate gradient's answer after ``n_iters`` iterations, and known mistakes'."""
    matrix, b = np.asarray(matrix, dtype=np.float64), np.asarray(b, dtype=np.float64)
    want = _cg(matrix, b, n_iters, tol)
    steepest = np.zeros_like(b)
    for _ in range(n_iters):
        r = b - matrix @ steepest
        if r @ r < tol:
            break
        steepest = steepest + (r @ r) / (r @ matrix @ r) * r
    return want, [
        (_cg(matrix, b, n_iters, tol, swap=True), "alpha and beta are swapped: alpha = "
                                                  "r.r / p.A p is the step along p, beta = "
                                                  "r_new.r_new / r.r mixes the old direction "
                                                  "into the new one"),
        (_cg(matrix, b, n_iters, tol, plus=True), "the residual is updated with the wrong "
                                                  "sign: r <- r - alpha A p"),
        (steepest, "it is steepest descent: each new direction must be r + beta p, not r alone"),
    ]


def _flat(policy) -> np.ndarray:
    import torch

    return torch.cat([p.detach().reshape(-1) for p in policy.parameters()]).double().numpy()


def _surrogate_and_kl_at(spec, flat, obs, actions, advantages, logp_old):
    from rlcourse.checks.lab04 import surrogate_and_kl

    return surrogate_and_kl(spec, flat, obs, actions, advantages, logp_old)


@oracle_def("lab04.trpo_step")
def trpo_step_oracle(spec, obs, actions, advantages, max_kl, damping, coef, max_backtracks):
    """The parameters after TRPO's step, with the natural direction from an explicit Fisher
    matrix and a linear solve, and what known mistakes leave."""
    import torch

    policy = course_policy(**spec)
    theta0 = _flat(policy)
    with torch.no_grad():
        logp_old = policy.distribution(obs).log_prob(actions)
    logp = policy.distribution(obs).log_prob(actions)
    surrogate = (torch.exp(logp - logp_old) * advantages).mean()
    g = torch.cat([x.reshape(-1) for x in torch.autograd.grad(surrogate,
                                                              list(policy.parameters()))])
    g = g.double().numpy()
    fisher = explicit_fisher(spec, obs)
    a = fisher + damping * np.eye(fisher.shape[0])

    def search(step, check_kl=True, check_gain=True):
        for i in range(max_backtracks + 1):
            theta = theta0 + coef**i * step
            gain, kl = _surrogate_and_kl_at(spec, theta, obs, actions, advantages, logp_old)
            if (kl <= max_kl or not check_kl) and (gain > 0 or not check_gain):
                return theta
        return theta0.copy()

    s = np.linalg.solve(a, g)
    beta = math.sqrt(2 * max_kl / (s @ a @ s))
    want = search(beta * s)
    s_plain = np.linalg.solve(fisher + 1e-12 * np.eye(fisher.shape[0]), g) \
        if damping == 0 else np.linalg.lstsq(fisher, g, rcond=None)[0]
    mistakes = [
        (search(2 * max_kl / (s @ a @ s) * s), "beta has no square root: the step beta s "
                                               "reaches KL delta when beta = sqrt(2 delta / "
                                               "s.F s)"),
        (theta0 + beta * s, "it takes the full step without the line search: beta s reaches "
                            "KL max_kl only under the quadratic model, so try it and shrink it "
                            "until the true KL is within max_kl and the surrogate improves"),
        (search(math.sqrt(max_kl / (s @ a @ s)) * s), "beta leaves out the factor 2: the "
                                                       "quadratic model of the KL is "
                                                       "s.F s / 2, so beta = sqrt(2 max_kl / "
                                                       "s.F s)"),
        (theta0, "it takes no step, although TRPO's step along s = (F + damping I)^-1 g "
                 "qualifies here: a step of the wrong sign (-s) makes the surrogate worse at "
                 "every try, so the line search rejects them all"),
        (search(math.sqrt(2 * max_kl / (g @ a @ g)) * g), "it steps along the plain gradient "
                                                          "g: the direction is s = F^-1 g, "
                                                          "from conjugate gradient"),
        (search(beta * s, check_kl=False), "its line search tests only the improvement; the "
                                           "KL must also be within max_kl"),
    ]
    if np.isfinite(s_plain).all() and s_plain @ fisher @ s_plain > 0:
        mistakes.append((search(math.sqrt(2 * max_kl / (s_plain @ fisher @ s_plain)) * s_plain),
                         "its Fisher-vector products leave out the damping"))
    return want, [(m, text) for m, text in mistakes if not close(m, want, 1e-9, 1e-9)]


@oracle_def("lab04.ppo_loss")
def ppo_loss_oracle(logp, logp_old, advantages, clip):
    """The clipped loss, and what known mistakes give."""
    import torch

    ratio = torch.exp(logp.double() - logp_old.double())
    a = advantages.double()
    clipped = torch.clamp(ratio, 1 - clip, 1 + clip)
    want = float(-torch.minimum(ratio * a, clipped * a).mean())
    mistakes = [
        (float(-torch.maximum(ratio * a, clipped * a).mean()), "it takes the max of the two "
         "terms: the min makes the objective a pessimistic bound, flat once the ratio has moved "
         "past the clip in the direction the advantage rewards"),
        (float(-torch.minimum(ratio * a, ratio * torch.clamp(a, -clip, clip)).mean()),
         "it clips the advantage; clip the ratio r to [1 - clip, 1 + clip]"),
        (float(-torch.minimum(ratio * a, ratio * torch.clamp(a, 1 - clip, 1 + clip)).mean()),
         "it clips the advantage; clip the ratio r to [1 - clip, 1 + clip], then multiply by A"),
        (float(-torch.minimum(ratio * a, ratio.clamp(1 - clip, 1 + clip)).mean()),
         "the clipped term is clip(r) alone; it is clip(r) * A"),
        (float(torch.minimum(ratio * a, clipped * a).mean()), "it has the wrong sign: "
         "optimizers minimize, so return minus the clipped surrogate"),
        (float(-torch.minimum(ratio * a, clipped * a).sum()), "it sums over the batch; take "
         "the mean"),
        (float(-a.mean()), "the ratio is 1 everywhere: compute it against logp_old, the old "
         "policy's log-probabilities, not against the current ones"),
        (float(-(ratio * a).mean()), "it is the unclipped surrogate; take the min with the "
         "clipped term"),
    ]
    return want, [(m, text) for m, text in mistakes if not math.isclose(m, want, rel_tol=1e-9)]


@oracle_def("lab04.ppo_objective")
def ppo_objective_oracle(spec, value, minibatch, clip, vf_coef, ent_coef):
    """PPO's total loss on one minibatch with the course's policy, and known mistakes'."""
    import torch

    policy, value_net = course_policy(**spec), course_value(**value)
    with torch.no_grad():
        dist = policy.distribution(minibatch["obs"])
        logp = dist.log_prob(minibatch["actions"]).double()
        entropy = float(dist.entropy().double().mean())
        v = value_net(minibatch["obs"]).squeeze(-1).double()
    adv = minibatch["advantages"].double()
    ratio = torch.exp(logp - minibatch["logp_old"].double())

    def clipped(a):
        return float(-torch.minimum(ratio * a, torch.clamp(ratio, 1 - clip, 1 + clip) * a).mean())

    normed = (adv - adv.mean()) / (adv.std(correction=0) + 1e-8)
    value_loss = float(((v - minibatch["returns"].double()) ** 2).mean())
    want = clipped(normed) + vf_coef * value_loss - ent_coef * entropy
    mistakes = [
        (clipped(adv) + vf_coef * value_loss - ent_coef * entropy,
         "the advantages are not standardized within the minibatch"),
        (clipped(normed) + vf_coef * value_loss + ent_coef * entropy,
         "it adds the entropy to the loss: the bonus rewards entropy, so subtract "
         "ent_coef * entropy"),
        (clipped(normed) + value_loss - ent_coef * entropy, "the value loss is not weighted by "
                                                            "vf_coef"),
        (clipped(normed) - ent_coef * entropy, "it leaves out the value loss"),
        (clipped(normed) + vf_coef * value_loss, "it leaves out the entropy bonus"),
        (clipped(adv - adv.mean()) + vf_coef * value_loss - ent_coef * entropy,
         "the advantages are centred but not divided by their std"),
    ]
    return want, [(m, text) for m, text in mistakes if not math.isclose(m, want, rel_tol=1e-9)]


@oracle_def("lab04.ppo_info")
def ppo_info_oracle(spec, minibatch, clip):
    """What ``ppo_objective`` logs on one minibatch with the course's policy: the log-ratios,
    the mean k3 estimate, the share of ratios past the clip (as a range: ratios within 1e-5 of
    the clip's edge may count either way in float32), and what known mistakes log."""
    import torch

    policy = course_policy(**spec)
    with torch.no_grad():
        logp = policy.distribution(minibatch["obs"]).log_prob(minibatch["actions"]).double()
    log_ratio = logp - minibatch["logp_old"].double()
    approx_kl = float((torch.expm1(log_ratio) - log_ratio).mean())
    kl_mistakes = [
        (float((-log_ratio).mean()), "that is the mean k1 = -log r, whose samples are negative "
                                     "about half the time; log the mean k3 = (r - 1) - log r, "
                                     "every sample of which is >= 0"),
        (float((torch.expm1(-log_ratio) + log_ratio).mean()), "it uses r = pi_old / pi_new; "
                                                              "r = exp(logp - logp_old)"),
        (float((0.5 * log_ratio**2).mean()), "that is the mean k2 = (log r)^2 / 2; log the mean "
                                             "k3 = (r - 1) - log r"),
    ]
    off = torch.expm1(log_ratio).abs() - clip
    sure, edge = int((off > 1e-5).sum()), int((off.abs() <= 1e-5).sum())
    size = log_ratio.numel()
    fraction = (sure / size, (sure + edge) / size)
    fraction_mistakes = [
        (float((log_ratio.abs() > clip).double().mean()), "it compares |log r| with clip; count "
                                                          "the ratios r outside [1 - clip, "
                                                          "1 + clip]"),
        (1 - sure / size, "it is the share of ratios inside the clip range; log the share "
                          "outside it"),
    ]
    return {"log_ratio": log_ratio.numpy(), "approx_kl": approx_kl,
            "approx_kl_mistakes": [(m, t) for m, t in kl_mistakes
                                   if not math.isclose(m, approx_kl, rel_tol=1e-3)],
            "clip_fraction": fraction,
            "clip_fraction_mistakes": [(m, t) for m, t in fraction_mistakes
                                       if not fraction[0] - 1e-9 <= m <= fraction[1] + 1e-9]}


# ---------------------------------------------------------------------------------------------
# Hidden cases
# ---------------------------------------------------------------------------------------------


@register("lab04.kl_categorical", hidden=True)
def hidden_kl_categorical(kl_categorical, *, seed: int = 0) -> int:
    import torch

    rng = np.random.default_rng(1400 + seed)
    for shape, scale in (((50, 9), 3.0), ((1, 2), 0.5)):
        old, new = _categorical_case(rng, shape, scale, torch.float64)
        run_kl_categorical(kl_categorical, old, new,
                           f"kl_categorical(logits_old {shape}, logits_new {shape})")
    return 2


@register("lab04.kl_diag_gaussian", hidden=True)
def hidden_kl_diag_gaussian(kl_diag_gaussian, *, seed: int = 0) -> int:
    import torch

    rng = np.random.default_rng(1410 + seed)
    for batch, d, shared, dtype in (((30,), 6, False, torch.float32),
                                    ((7,), 1, True, torch.float64)):
        args = _gaussian_case(rng, batch, d, shared, dtype)
        run_kl_diag_gaussian(kl_diag_gaussian, args,
                             f"kl_diag_gaussian(mean_old {(*batch, d)}, ...) with d = {d}")
    return 2


@register("lab04.kl_estimators", hidden=True)
def hidden_kl_estimators(kl_k1, kl_k3, *, seed: int = 0) -> int:
    import torch

    rng = np.random.default_rng(1420 + seed)
    log_ratio = torch.tensor(rng.normal(scale=2.0, size=50))
    k1, k3, _, _ = kl_estimators(log_ratio)
    for fn, name, want in ((kl_k1, "kl_k1", k1), (kl_k3, "kl_k3", k3)):
        describe = f"{name}(log_ratio of shape (50,))"
        got = as_values(call(fn, log_ratio.clone(), describe=describe), describe, (50,))
        if not close(got, want, atol=1e-12, rtol=1e-9):
            fail(f"{describe} is wrong on wide log-ratios", "unnamed")
    # The visible cases (tiny ratios among them, where exp(x) - 1 loses its digits) on other
    # numbers.
    from rlcourse.checks.lab04 import check_kl_estimators

    return 2 + check_kl_estimators(kl_k1, kl_k3, seed=1000 + seed)


@register("lab04.fisher_vector_product", hidden=True)
def hidden_fisher_vector_product(fisher_vector_product, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1430 + seed)
    spec = {"kind": "categorical", "obs_dim": 4, "out_dim": 6, "hidden": (6,),
            "seed": 1430 + seed}
    run_fvp(fisher_vector_product, spec, rng, 20, 0.2, "a six-action categorical")
    spec = POLICY_SPECS["gaussian"] | {"seed": 1431 + seed, "init_log_std": 0.4}
    run_fvp(fisher_vector_product, spec, rng, 12, 1e-3, "a wide Gaussian")
    return 2


@register("lab04.conjugate_gradient", hidden=True)
def hidden_conjugate_gradient(conjugate_gradient, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1440 + seed)
    matrix = spd_matrix(rng, 30, np.geomspace(0.1, 50.0, 30))
    b = rng.normal(size=30)
    describe = "conjugate_gradient(Avp of a 30x30 SPD matrix, b, n_iters=80, residual_tol=1e-18)"
    x, _ = run_cg(conjugate_gradient, matrix, b, 80, 1e-18, describe)
    if not close(x, np.linalg.solve(matrix, b), atol=1e-6, rtol=1e-5):
        fail(f"{describe} is not the solution of A x = b", "unnamed")
    describe = "conjugate_gradient(Avp of the identity, b, n_iters=10, residual_tol=1e-10)"
    x, calls = run_cg(conjugate_gradient, np.eye(6), b[:6], 10, 1e-10, describe)
    if calls > 2 or not close(x, b[:6]):
        fail(f"{describe} asked for {calls} products or missed x = b; one iteration solves it",
             "no_residual_stop")
    return 2


@register("lab04.line_search", hidden=True)
def hidden_line_search(line_search, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1450 + seed)
    problem = trust_problem(rng, 5, 20.0)
    f, g = np.asarray(problem.f), np.asarray(problem.g)
    s = np.linalg.solve(f, g)
    full_step = 4.0 * math.sqrt(2 * 0.01 / (s @ f @ s)) * s
    run_line_search(line_search, problem, full_step, 0.01, 0.7, 15,
                    "line_search(theta0, full_step, evaluate, max_kl=0.01, backtrack_coef=0.7, "
                    "max_backtracks=15) on a sharply curved surrogate")
    problem = trust_problem(rng, 2, 0.5)
    run_line_search(line_search, problem, np.asarray(problem.g) * 0.01, 1.0, 0.9, 0,
                    "line_search(theta0, a short full_step, evaluate, max_kl=1.0, "
                    "backtrack_coef=0.9, max_backtracks=0)")
    # The visible cases (steps that break only the KL, only the improvement, or both) on other
    # problems.
    from rlcourse.checks.lab04 import check_line_search

    return 2 + check_line_search(line_search, seed=1000 + seed)


@register("lab04.trpo_step", hidden=True)
def hidden_trpo_step(trpo_step, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1460 + seed)
    spec = {"kind": "categorical", "obs_dim": 2, "out_dim": 3, "hidden": (4,),
            "seed": 1460 + seed}
    run_trpo_step(trpo_step, spec, rng, 80, 0.001, "a small categorical")
    spec = POLICY_SPECS["gaussian"] | {"seed": 1461 + seed, "init_log_std": -1.0}
    run_trpo_step(trpo_step, spec, rng, 64, 0.05, "a narrow Gaussian")
    # The visible cases (a full step the line search must shrink among them) on other policies.
    from rlcourse.checks.lab04 import check_trpo_step

    return 2 + check_trpo_step(trpo_step, seed=1000 + seed)


@register("lab04.ppo_loss", hidden=True)
def hidden_ppo_loss(ppo_loss, *, seed: int = 0) -> int:
    from rlcourse.checks.lab04 import check_ppo_loss

    return check_ppo_loss(ppo_loss, seed=1000 + seed)


@register("lab04.value_loss", hidden=True)
def hidden_value_loss(value_loss, *, seed: int = 0) -> int:
    from rlcourse.checks.lab04 import check_value_loss

    return check_value_loss(value_loss, seed=1000 + seed)


@register("lab04.ppo_objective", hidden=True)
def hidden_ppo_objective(ppo_objective, *, seed: int = 0) -> int:
    from rlcourse.checks.lab04 import check_ppo_objective

    return check_ppo_objective(ppo_objective, seed=1000 + seed)


@register("lab04.collect_vector", hidden=True)
def hidden_collect_vector(collect_vector, *, seed: int = 0) -> int:
    scripts = [[(2, "both"), (2, "both"), (2, "both")], [(6, "truncated")],
               [(1, "terminated")] * 6]
    run_collect_vector(collect_vector, scripts, True, 6, 1500 + seed,
                       "collect_vector(SyncVectorEnv of 3 scripted envs, policy, value_net, "
                       "n_steps=6)")
    run_collect_vector(collect_vector, collect_scripts(1, seed)[:1], False, 1, 1501 + seed,
                       "collect_vector(SyncVectorEnv of 1 scripted env, policy, value_net, "
                       "n_steps=1)")
    # A second call continued through the first one's carry: sub-env 0 ended on the first
    # call's last step (its first row here is an autoreset), sub-env 1's episode spans both.
    scripts = [[(4, "terminated"), (3, "truncated"), (5, "terminated")],
               [(6, "both"), (2, "truncated")],
               [(2, "truncated"), (1, "terminated"), (9, "terminated")]]
    run_collect_vector(collect_vector, scripts, seed % 2 == 0, 5, 1502 + seed,
                       "collect_vector(SyncVectorEnv of 3 scripted envs, policy, value_net, "
                       "n_steps=5, carry=the carry of a first call of 4 steps)", before=4)
    return 3


@register("lab04.ppo", hidden=True)
def hidden_ppo(ppo, *, seed: int = 0) -> int:
    # Three sub-envs whose time limit (step 200) falls inside the first batch, other settings.
    run_ppo(ppo, TIME_LIMITED, 1, 1602 + seed, None, n_envs=3, n_steps=210, n_epochs=1,
            minibatch_size=315, gamma=0.95, lam=0.85, clip=0.25, vf_coef=0.7, ent_coef=0.01,
            normalize_reward=False)
    run_ppo(ppo, "InvertedPendulum-v5", 12_288, 1600 + seed, 30.0, n_envs=4, n_steps=128,
            n_epochs=3, minibatch_size=256, gamma=0.97, lam=0.92, normalize_reward=False)
    return 2


@register("lab04.trpo", hidden=True)
def hidden_trpo(trpo, *, seed: int = 0) -> int:
    # Three sub-envs whose time limit (step 200) falls inside the first batch: the structure
    # replayed against the definitions, with truncations kept apart from terminations.
    run_trpo(trpo, TIME_LIMITED, 1, 1612 + seed, None, n_envs=3, n_steps=210, gamma=0.95,
             lam=0.85, max_kl=0.01, vf_epochs=1, normalize_reward=False)
    run_trpo(trpo, "InvertedPendulum-v5", 12_288, 1610 + seed, 30.0, n_envs=2, n_steps=512,
             gamma=0.97, lam=0.92, max_kl=0.02, normalize_reward=False)
    return 2
