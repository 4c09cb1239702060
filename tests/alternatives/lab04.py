"""Correct alternative solutions for lab 04, each as an edit of the reference solution cell.

See ``tests/alternatives/__init__.py`` for what an :class:`Alternative` holds and how the tests
use it. A cell of this lab can hold several functions, each with its own solution block
(``reference_bodies`` gives them in order: ``kl`` holds ``kl_categorical``,
``kl_diag_gaussian``, ``kl_k1`` and ``kl_k3``; ``ppo_loss`` holds ``ppo_loss``, ``value_loss``
and ``ppo_objective``); an alternative replaces whole blocks, or, for the two training loops,
a few lines of the reference's loop.

Float32 appears only where the contract leaves the precision to the student: the KLs, the
estimators, conjugate gradient and the line search are handed float64 inputs and are expected
to answer at float64 accuracy, so lowering them to float32 would be a wrong answer, not an
alternative. Where the inputs are float32 (the policies, PPO's minibatches, the collected
batches) the reference already works in float32, and the alternatives go the other way
(float64 internally) instead.
"""

from __future__ import annotations

import os

from tests.alternatives import Alternative, reference_bodies

# The reference's own text of each answer cell, which the alternatives replace.
_BODIES = reference_bodies("lab04_trust_regions")

_KL_CATEGORICAL, _KL_GAUSSIAN, _KL_K1, _KL_K3 = _BODIES["kl"]
_PPO_LOSS, _VALUE_LOSS, _PPO_OBJECTIVE = _BODIES["ppo_loss"]


def _rewrite(name: str, cell: str, *replacements: tuple[str, str]) -> Alternative:
    """An alternative that replaces solution blocks of ``cell``: ``(reference block, body)``."""
    return Alternative(name, cell, tuple(replacements))


def _whole(name: str, cell: str, body: str) -> Alternative:
    """An alternative that replaces the one solution block of ``cell`` with ``body``."""
    (block,) = _BODIES[cell]
    return Alternative(name, cell, ((block, body),))


# ---------------------------------------------------------------------------------------------
# (a) KL divergences and the sampled estimators
# ---------------------------------------------------------------------------------------------

KL = [
    _rewrite("KLs by torch.distributions (Categorical, Independent Normal) and kl_divergence",
             "kl", (_KL_CATEGORICAL, """\
    import torch.distributions as td

    return td.kl_divergence(td.Categorical(logits=logits_old), td.Categorical(logits=logits_new))
"""), (_KL_GAUSSIAN, """\
    import torch.distributions as td

    loc_old, log_scale_old = torch.broadcast_tensors(mean_old, log_std_old)
    loc_new, log_scale_new = torch.broadcast_tensors(mean_new, log_std_new)
    before = td.Independent(td.Normal(loc_old, log_scale_old.exp()), 1)
    after = td.Independent(td.Normal(loc_new, log_scale_new.exp()), 1)
    return td.kl_divergence(before, after)
""")),
    _rewrite("logsumexp by hand, the Gaussian in the textbook form, k3 by exp with a Taylor "
             "series near 0", "kl", (_KL_CATEGORICAL, """\
    log_p = logits_old - torch.logsumexp(logits_old, dim=-1, keepdim=True)
    log_q = logits_new - torch.logsumexp(logits_new, dim=-1, keepdim=True)
    p = torch.softmax(logits_old, dim=-1)
    return torch.sum(p * (log_p - log_q), dim=-1)
"""), (_KL_GAUSSIAN, """\
    var_old = torch.exp(2 * log_std_old)
    var_new = torch.exp(2 * log_std_new)
    per_dim = (log_std_new - log_std_old) \\
        + (var_old + (mean_old - mean_new) ** 2) / (2 * var_new) - 0.5
    return per_dim.sum(dim=-1)
"""), (_KL_K1, """\
    return -1.0 * log_ratio
"""), (_KL_K3, """\
    x = log_ratio
    # exp(x) - 1 - x cancels near x = 0; there its series x^2/2 + x^3/6 + ... is exact to
    # far below float64's rounding (the first term left out is x^9 / 9!).
    series = x * x * (1 / 2 + x * (1 / 6 + x * (1 / 24 + x * (1 / 120 + x * (
        1 / 720 + x * (1 / 5040 + x / 40320))))))
    direct = torch.exp(x) - 1 - x
    return torch.where(x.abs() < 0.1, series, direct)
""")),
    _rewrite("a Python loop over the rows (categorical) and over the action dimensions "
             "(Gaussian)", "kl", (_KL_CATEGORICAL, """\
    n_actions = logits_old.shape[-1]
    rows = []
    for row_old, row_new in zip(logits_old.reshape(-1, n_actions),
                                logits_new.reshape(-1, n_actions)):
        log_p = torch.log_softmax(row_old, dim=0)
        log_q = torch.log_softmax(row_new, dim=0)
        total = 0.0
        for a in range(n_actions):
            total = total + torch.exp(log_p[a]) * (log_p[a] - log_q[a])
        rows.append(total)
    return torch.stack(rows).reshape(logits_old.shape[:-1])
"""), (_KL_GAUSSIAN, """\
    total = torch.zeros(mean_old.shape[:-1], dtype=mean_old.dtype)
    for j in range(mean_old.shape[-1]):
        u = log_std_old[..., j] - log_std_new[..., j]
        z = (mean_old[..., j] - mean_new[..., j]) / torch.exp(log_std_new[..., j])
        total = total + 0.5 * (torch.expm1(2 * u) - 2 * u) + 0.5 * z * z
    return total
""")),
]


# ---------------------------------------------------------------------------------------------
# (b) the Fisher-vector product
# ---------------------------------------------------------------------------------------------

FVP = [
    _whole("Hessian-vector product by torch.autograd.functional.hvp over a functional call",
           "fvp", """\
    names = [name for name, p in policy.named_parameters() if p.requires_grad]
    with torch.no_grad():
        old_dist = policy.distribution(obs)

    class MeanKL(nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, x):
            return mean_kl(self.inner, x, old_dist)

    wrapper = MeanKL(policy)

    def kl_of(*values):
        return torch.func.functional_call(
            wrapper, {f"inner.{name}": value for name, value in zip(names, values)}, (obs,))

    pieces = v.detach().to(params[0].dtype).split([p.numel() for p in params])
    tangent = tuple(piece.view_as(p) for piece, p in zip(pieces, params))
    _, products = torch.autograd.functional.hvp(kl_of, tuple(p.detach() for p in params),
                                                tangent)
    fv = torch.cat([product.reshape(-1) for product in products])
    return fv.to(v.dtype) + damping * v.detach()
"""),
    _whole("F v = J^T M J v: J v by forward-mode torch.func.jvp, the Fisher M of the "
           "distribution in closed form, J^T by a backward pass", "fvp", """\
    names = [name for name, p in policy.named_parameters() if p.requires_grad]

    class Outputs(nn.Module):
        # The distribution's own parameters: logits, or the mean and the (row-wise) log-std.
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, x):
            dist = self.inner.distribution(x)
            if isinstance(dist, Categorical):
                return (dist.logits,)
            return (dist.mean, dist.log_std.expand_as(dist.mean))

    wrapper = Outputs(policy)

    def outputs_of(*values):
        return torch.func.functional_call(
            wrapper, {f"inner.{name}": value for name, value in zip(names, values)}, (obs,))

    pieces = v.detach().to(params[0].dtype).split([p.numel() for p in params])
    tangent = tuple(piece.view_as(p) for piece, p in zip(pieces, params))
    _, jv = torch.func.jvp(outputs_of, tuple(p.detach() for p in params), tangent)

    outs = wrapper(obs)
    rows = obs.shape[0]
    with torch.no_grad():
        if len(outs) == 1:      # categorical: M = diag(p) - p p^T per state
            probs = torch.softmax(outs[0], dim=-1)
            weighted = probs * jv[0]
            m_jv = (weighted - probs * weighted.sum(-1, keepdim=True),)
        else:                   # Gaussian: 1 / sigma^2 for the mean, 2 for the log-std
            m_jv = (jv[0] * torch.exp(-2 * outs[1]), 2 * jv[1])
    grads = torch.autograd.grad(outs, params, grad_outputs=tuple(m / rows for m in m_jv),
                                allow_unused=True)
    fv = torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1)
                    for g, p in zip(grads, params)])
    return fv.to(v.dtype) + damping * v.detach()
"""),
    _whole("both backward passes in float64, on a float64 copy of the policy", "fvp", """\
    twin = copy.deepcopy(policy).double()
    twin_params = [p for p in twin.parameters() if p.requires_grad]
    obs64 = obs.double()
    with torch.no_grad():
        old_dist = twin.distribution(obs64)
    kl = mean_kl(twin, obs64, old_dist)
    grads = torch.autograd.grad(kl, twin_params, create_graph=True)
    direction = v.detach().double().split([p.numel() for p in twin_params])
    dot = sum((g * d.view_as(g)).sum() for g, d in zip(grads, direction))
    second = torch.autograd.grad(dot, twin_params, allow_unused=True)
    fv = torch.cat([(torch.zeros_like(p) if s is None else s).reshape(-1)
                    for s, p in zip(second, twin_params)])
    return (fv + damping * v.detach().double()).to(v.dtype)
"""),
    _whole("the KL's gradient kept per parameter tensor, v split to match; no flat_grad",
           "fvp", """\
    v = v.detach()
    with torch.no_grad():
        old_dist = policy.distribution(obs)
    kl = mean_kl(policy, obs, old_dist)
    grads = torch.autograd.grad(kl, params, create_graph=True, allow_unused=True)
    pieces = v.to(params[0].dtype).split([p.numel() for p in params])
    gv = torch.zeros((), dtype=params[0].dtype)
    for g, piece in zip(grads, pieces):
        if g is not None:
            gv = gv + torch.dot(g.reshape(-1), piece)
    second = torch.autograd.grad(gv, params, allow_unused=True)
    out = [torch.zeros(p.numel(), dtype=p.dtype) if s is None else s.detach().reshape(-1)
           for s, p in zip(second, params)]
    return torch.cat(out).to(v.dtype) + damping * v
"""),
]


# ---------------------------------------------------------------------------------------------
# (c) conjugate gradient
# ---------------------------------------------------------------------------------------------

CG = [
    _whole("the residual recomputed as b - A x from an accumulated A x (no extra products)",
           "cg", """\
    x = torch.zeros_like(b)
    ax = torch.zeros_like(b)       # A x, kept up to date from the products already made
    p = b.clone()
    r = b.clone()
    rr = torch.dot(r, r)
    for _ in range(n_iters):
        if rr < residual_tol:
            break
        ap = Avp(p)
        curvature = torch.dot(p, ap)
        if not curvature > 0:
            raise ValueError(f"p . A p = {float(curvature):.3g} is not positive: A is not "
                             "positive definite along p; add damping")
        alpha = rr / curvature
        x = x + alpha * p
        ax = ax + alpha * ap
        r = b - ax
        rr_next = torch.dot(r, r)
        p = r + (rr_next / rr) * p
        rr = rr_next
    return x
"""),
    _whole("float64 internally with Python-float scalars and a while loop, cast back to "
           "b's dtype", "cg", """\
    dtype = b.dtype
    x = torch.zeros(b.shape, dtype=torch.float64)
    r = b.detach().double().clone()
    p = r.clone()
    rr = float(r @ r)
    k = 0
    while k < n_iters and not rr < residual_tol:
        ap = Avp(p.to(dtype)).double()
        pap = float(p @ ap)
        if not pap > 0:
            raise ValueError(f"p . A p = {pap:.3g} <= 0, so A is not positive definite; "
                             "add damping")
        alpha = rr / pap
        x += alpha * p
        r -= alpha * ap
        rr_new = float(r @ r)
        p = r + (rr_new / rr) * p
        rr = rr_new
        k += 1
    return x.to(dtype)
"""),
    _whole("beta in the Polak-Ribiere form r_new.(r_new - r) / r.r, equal to "
           "Fletcher-Reeves on a linear system", "cg", """\
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    for _ in range(n_iters):
        rr = r @ r
        if rr < residual_tol:
            break
        ap = Avp(p)
        pap = p @ ap
        if not pap > 0:
            raise ValueError("A is not positive definite along a conjugate direction "
                             f"(p . A p = {float(pap):.3g}); add damping")
        alpha = rr / pap
        x = x + alpha * p
        r_next = r - alpha * ap
        beta = (r_next @ (r_next - r)) / rr
        p = r_next + beta * p
        r = r_next
    return x
"""),
]


# ---------------------------------------------------------------------------------------------
# (d) the line search
# ---------------------------------------------------------------------------------------------

LINE_SEARCH = [
    _whole("a while loop over the tries", "line_search", """\
    i = 0
    while i <= max_backtracks:
        fraction = backtrack_coef ** i
        theta = params_flat_old + fraction * full_step
        gain, kl = (float(value) for value in evaluate(theta))
        if gain > 0 and kl <= max_kl:
            return dict(accepted=True, params=theta, step_fraction=fraction, improvement=gain,
                        kl=kl, n_backtracks=i)
        i += 1
    return dict(accepted=False, params=params_flat_old.clone(), step_fraction=0.0,
                improvement=0.0, kl=0.0, n_backtracks=i)
"""),
    _whole("a running fraction shrunk by backtrack_coef, torch.add, for-else", "line_search",
           """\
    fraction = 1.0
    for i in range(max_backtracks + 1):
        candidate = torch.add(params_flat_old, full_step, alpha=fraction)
        improvement, kl = evaluate(candidate)
        improvement, kl = float(improvement), float(kl)
        if improvement > 0 and kl <= max_kl:
            result = {"accepted": True, "params": candidate, "step_fraction": fraction,
                      "improvement": improvement, "kl": kl, "n_backtracks": i}
            break
        fraction *= backtrack_coef
    else:
        result = {"accepted": False, "params": params_flat_old.detach().clone(),
                  "step_fraction": 0.0, "improvement": 0.0, "kl": 0.0,
                  "n_backtracks": max_backtracks + 1}
    return result
"""),
    _whole("the fractions listed first, a finiteness test before the two conditions",
           "line_search", """\
    fractions = [backtrack_coef ** i for i in range(max_backtracks + 1)]
    for i, fraction in enumerate(fractions):
        theta = params_flat_old + full_step * fraction
        improvement, kl = map(float, evaluate(theta))
        finite = math.isfinite(improvement) and math.isfinite(kl)
        if finite and improvement > 0 and kl <= max_kl:
            return {"accepted": True, "params": theta, "step_fraction": fraction,
                    "improvement": improvement, "kl": kl, "n_backtracks": i}
    return {"accepted": False, "params": params_flat_old.clone(), "step_fraction": 0.0,
            "improvement": 0.0, "kl": 0.0, "n_backtracks": len(fractions)}
"""),
]


# ---------------------------------------------------------------------------------------------
# (e) one TRPO step
# ---------------------------------------------------------------------------------------------

TRPO_STEP = [
    _whole("its own closures for the surrogate and the KL, parameters_to_vector and "
           "vector_to_parameters", "trpo_step", """\
    from torch.nn.utils import parameters_to_vector, vector_to_parameters

    frozen_old = snapshot_distribution(old_dist)
    theta_old = parameters_to_vector(params).detach().clone()

    def surrogate_now():
        logp = policy.distribution(obs).log_prob(actions)
        return torch.mean(torch.exp(logp - logp_old) * advantages)

    start = surrogate_now()
    grads = torch.autograd.grad(start, params, allow_unused=True)
    g = torch.cat([(torch.zeros_like(p) if gr is None else gr).reshape(-1)
                   for gr, p in zip(grads, params)]).to(torch.float64)
    start = start.detach().item()
    info = {"accepted": False, "step_fraction": 0.0, "kl": 0.0, "improvement": 0.0,
            "expected_improvement": 0.0, "beta": 0.0, "n_backtracks": 0,
            "grad_norm": float(torch.linalg.vector_norm(g))}
    if torch.count_nonzero(g) == 0:
        return info                       # no gradient, no direction: leave theta alone

    def fvp(u):
        return fisher_vector_product(policy, obs, u, damping)

    s = conjugate_gradient(fvp, g, n_iters=cg_iters)
    s_f_s = float(torch.dot(s, fvp(s)))
    if not (math.isfinite(s_f_s) and s_f_s > 0):
        return info
    beta = math.sqrt(2 * max_kl / s_f_s)

    def gain_and_kl(theta):
        vector_to_parameters(theta, params)
        with torch.no_grad():
            return (float(surrogate_now()) - start,
                    float(mean_kl(policy, obs, frozen_old)))

    result = line_search(theta_old, (beta * s).to(theta_old.dtype), gain_and_kl, max_kl,
                         backtrack_coef, max_backtracks)
    vector_to_parameters(result["params"].detach().clone(), params)
    info.update(accepted=bool(result["accepted"]), step_fraction=result["step_fraction"],
                kl=result["kl"], improvement=result["improvement"],
                n_backtracks=result["n_backtracks"], beta=beta,
                expected_improvement=float(result["step_fraction"] * beta * torch.dot(g, s)))
    return info
"""),
    _whole("the gradient by backward() into .grad (restored after), the step scaled as "
           "OpenAI baselines does (half_sfs = s.Fs / 2)", "trpo_step", """\
    old_dist = snapshot_distribution(old_dist)
    theta_old = get_flat(params)
    saved_grads = [p.grad for p in params]
    for p in params:
        p.grad = None
    objective = surrogate(policy, obs, actions, advantages, logp_old)
    objective.backward()
    g = torch.cat([(torch.zeros_like(p) if p.grad is None else p.grad).reshape(-1)
                   for p in params]).double()
    for p, saved in zip(params, saved_grads):
        p.grad = saved
    objective_old = objective.detach().item()
    info = {"accepted": False, "step_fraction": 0.0, "kl": 0.0, "improvement": 0.0,
            "expected_improvement": 0.0, "beta": 0.0, "n_backtracks": 0,
            "grad_norm": float(g.norm())}
    if float(g.abs().max()) == 0.0:
        return info
    s = conjugate_gradient(lambda u: fisher_vector_product(policy, obs, u, damping), g,
                           n_iters=cg_iters)
    half_sfs = 0.5 * float(s @ fisher_vector_product(policy, obs, s, damping))
    if not (half_sfs > 0 and math.isfinite(half_sfs)):
        return info
    lagrange = math.sqrt(half_sfs / max_kl)      # the step s / lagrange has model KL max_kl
    full_step = (s / lagrange).to(theta_old.dtype)

    def evaluate(theta):
        set_flat(params, theta)
        with torch.no_grad():
            now = float(surrogate(policy, obs, actions, advantages, logp_old))
            return now - objective_old, float(mean_kl(policy, obs, old_dist))

    result = line_search(theta_old, full_step, evaluate, max_kl, backtrack_coef,
                         max_backtracks)
    set_flat(params, result["params"])
    for key in ("accepted", "step_fraction", "kl", "improvement", "n_backtracks"):
        info[key] = result[key]
    info["beta"] = 1.0 / lagrange
    info["expected_improvement"] = float(g @ (s / lagrange)) * result["step_fraction"]
    return info
"""),
    _whole("candidates evaluated on a deep copy of the policy; the policy written once at "
           "the end", "trpo_step", """\
    old_dist = snapshot_distribution(old_dist)
    theta_old = get_flat(params)
    base = surrogate(policy, obs, actions, advantages, logp_old)
    g = flat_grad(base, params).to(torch.float64)
    base = base.item()
    grad_norm = g.norm().item()
    info = dict(accepted=False, step_fraction=0.0, kl=0.0, improvement=0.0,
                expected_improvement=0.0, beta=0.0, n_backtracks=0, grad_norm=grad_norm)
    if grad_norm == 0.0:
        return info
    s = conjugate_gradient(lambda u: fisher_vector_product(policy, obs, u, damping), g,
                           cg_iters)
    curvature = (s @ fisher_vector_product(policy, obs, s, damping)).item()
    if not curvature > 0 or not math.isfinite(curvature):
        return info
    beta = (2 * max_kl / curvature) ** 0.5
    trial = copy.deepcopy(policy)
    trial_params = [p for p in trial.parameters() if p.requires_grad]

    def evaluate(theta):
        set_flat(trial_params, theta)
        with torch.no_grad():
            gain = surrogate(trial, obs, actions, advantages, logp_old).item() - base
            return gain, mean_kl(trial, obs, old_dist).item()

    result = line_search(theta_old, (beta * s).to(theta_old.dtype), evaluate, max_kl,
                         backtrack_coef, max_backtracks)
    if result["accepted"]:
        set_flat(params, result["params"])
    info.update({key: result[key] for key in ("accepted", "step_fraction", "kl",
                                              "improvement", "n_backtracks")})
    info["beta"] = beta
    info["expected_improvement"] = result["step_fraction"] * beta * (g @ s).item()
    return info
"""),
]


# ---------------------------------------------------------------------------------------------
# (f) PPO's losses
# ---------------------------------------------------------------------------------------------

PPO_LOSS = [
    _rewrite("ppo_loss by torch.where on the advantage's sign, no min and no clamp",
             "ppo_loss", (_PPO_LOSS, """\
    a = advantages.detach()
    ratio = torch.exp(logp - logp_old.detach())
    # min(r A, clip(r) A) is A min(r, 1 + eps) for A >= 0 and A max(r, 1 - eps) for A < 0.
    capped = torch.where(ratio > 1 + clip, torch.full_like(ratio, 1 + clip), ratio)
    floored = torch.where(ratio < 1 - clip, torch.full_like(ratio, 1 - clip), ratio)
    pessimistic = torch.where(a >= 0, capped, floored) * a
    return -pessimistic.mean()
""")),
    _rewrite("value_loss by nn.functional.mse_loss, the minibatch standardized by hand",
             "ppo_loss", (_VALUE_LOSS, """\
    return nn.functional.mse_loss(values, returns.detach())
"""), (_PPO_OBJECTIVE, """\
    adv = minibatch["advantages"]
    if normalize_advantages:
        count = adv.numel()
        centre = adv.sum() / count
        spread = torch.sqrt(((adv - centre) ** 2).sum() / count)
        adv = (adv - centre) / (spread + 1e-8)
    obs = minibatch["obs"]
    dist = policy.distribution(obs)
    logp = dist.log_prob(minibatch["actions"])
    pi_loss = ppo_loss(logp, minibatch["logp_old"], adv, clip)
    v_loss = value_loss(value_net(obs).reshape(-1), minibatch["returns"])
    mean_entropy = dist.entropy().mean()
    total = pi_loss + vf_coef * v_loss - ent_coef * mean_entropy
    with torch.no_grad():
        log_ratio = logp - minibatch["logp_old"]
        ratio = torch.exp(log_ratio)
        outside = (ratio > 1 + clip) | (ratio < 1 - clip)
        info = {"policy_loss": float(pi_loss), "value_loss": float(v_loss),
                "entropy": float(mean_entropy),
                "approx_kl": float(kl_k3(log_ratio).mean()),
                "clip_fraction": float(outside.double().mean())}
    return total, info
""")),
    _rewrite("ppo_loss by a Python loop over the samples", "ppo_loss", (_PPO_LOSS, """\
    terms = []
    for lp, lp_old, a in zip(logp, logp_old.detach(), advantages.detach()):
        r = torch.exp(lp - lp_old)
        terms.append(torch.minimum(r * a, torch.clamp(r, 1 - clip, 1 + clip) * a))
    return -torch.stack(terms).mean()
""")),
    _rewrite("PPO's objective computed in float64 (advantages, ratios and both losses)",
             "ppo_loss", (_PPO_OBJECTIVE, """\
    adv = minibatch["advantages"].double()
    if normalize_advantages:
        adv = (adv - adv.mean()) / (adv.std(correction=0) + 1e-8)
    dist = policy.distribution(minibatch["obs"])
    logp = dist.log_prob(minibatch["actions"]).double()
    logp_old = minibatch["logp_old"].double()
    policy_loss = ppo_loss(logp, logp_old, adv, clip)
    values = value_net(minibatch["obs"]).squeeze(-1).double()
    v_loss = value_loss(values, minibatch["returns"].double())
    entropy = dist.entropy().double().mean()
    total = policy_loss + vf_coef * v_loss - ent_coef * entropy
    with torch.no_grad():
        log_ratio = logp - logp_old
        info = {"policy_loss": policy_loss.item(), "value_loss": v_loss.item(),
                "entropy": entropy.item(), "approx_kl": kl_k3(log_ratio).mean().item(),
                "clip_fraction": (torch.expm1(log_ratio).abs() > clip).double().mean().item()}
    return total, info
""")),
]


# ---------------------------------------------------------------------------------------------
# (g) collecting from a vector env
# ---------------------------------------------------------------------------------------------

COLLECT_VECTOR = [
    _whole("per-step lists stacked at the end, the values computed step by step",
           "collect_vector", """\
    def normalized(raw):
        if obs_normalizer is None:
            return np.asarray(raw, dtype=np.float32)
        obs_normalizer.update(raw)
        return obs_normalizer.normalize(raw)

    if carry is None:
        raw, _ = envs.reset(seed=seed)
        carry = {"obs": normalized(raw), "raw": raw, "reset_next": np.zeros(n, bool),
                 "returns": np.zeros(n), "lengths": np.zeros(n, np.int64)}
    obs = carry["obs"]
    reset_next = carry["reset_next"].copy()
    running_return = carry["returns"].copy()
    running_length = carry["lengths"].copy()

    def value_of(x):
        return value_net(torch.from_numpy(x)).reshape(-1).double().numpy()

    columns = {key: [] for key in ("obs", "actions", "rewards", "terminated", "truncated",
                                   "valid", "next_obs", "logp_old", "values", "next_values")}
    returns_done, lengths_done = [], []
    time_env = 0.0
    raw = carry["raw"]
    for _ in range(n_steps):
        live = ~reset_next
        with torch.no_grad():
            dist = policy.distribution(torch.from_numpy(obs))
            action = dist.sample(policy.generator)
            logp = dist.log_prob(action)
            value = value_of(obs)
        action = action.numpy()
        sent = action if discrete else np.clip(action, act_space.low, act_space.high)
        tic = time.perf_counter()
        raw, reward, term, trunc, _ = envs.step(sent)
        time_env += time.perf_counter() - tic
        next_obs = normalized(raw)
        with torch.no_grad():
            next_value = value_of(next_obs)
        reward = np.asarray(reward, dtype=np.float64)
        for key, item in (("obs", obs), ("actions", action), ("rewards", reward),
                          ("terminated", np.asarray(term, bool)),
                          ("truncated", np.asarray(trunc, bool)), ("valid", live),
                          ("next_obs", next_obs), ("logp_old", logp.numpy()),
                          ("values", value), ("next_values", next_value)):
            columns[key].append(item)
        for i in range(n):
            if not live[i]:
                continue                  # the autoreset step: not part of any episode
            running_return[i] += reward[i]
            running_length[i] += 1
            if term[i] or trunc[i]:
                returns_done.append(float(running_return[i]))
                lengths_done.append(int(running_length[i]))
                running_return[i], running_length[i] = 0.0, 0
        reset_next = np.logical_or(term, trunc)
        obs = next_obs

    batch = {key: np.stack(items) for key, items in columns.items()}
    batch["obs"] = batch["obs"].astype(np.float32)
    batch["next_obs"] = batch["next_obs"].astype(np.float32)
    batch["actions"] = batch["actions"].astype(np.int64 if discrete else np.float32)
    batch["logp_old"] = batch["logp_old"].astype(np.float32)
    batch.update(
        episode_returns=np.array(returns_done, dtype=np.float64),
        episode_lengths=np.array(lengths_done, dtype=np.int64),
        n_valid=int(batch["valid"].sum()), time_env=time_env,
        carry={"obs": obs, "raw": raw, "reset_next": reset_next, "returns": running_return,
               "lengths": running_length})
    return batch
"""),
    _whole("a previous-done flag carried between calls; episodes tallied after the rollout "
           "from the arrays", "collect_vector", """\
    if carry is None:
        first, _ = envs.reset(seed=seed)
        if obs_normalizer is not None:
            obs_normalizer.update(first)
        carry = {"raw": first, "prev_terminated": np.zeros(n, bool),
                 "prev_truncated": np.zeros(n, bool), "ret": np.zeros(n),
                 "len": np.zeros(n, np.int64)}

    def seen(raw):
        return (np.asarray(raw, dtype=np.float32) if obs_normalizer is None
                else obs_normalizer.normalize(raw))

    T = n_steps
    obs = np.zeros((T, n, obs_dim), np.float32)
    next_obs = np.zeros((T, n, obs_dim), np.float32)
    actions = np.zeros((T, n) if discrete else (T, n, act_space.shape[0]),
                       np.int64 if discrete else np.float32)
    logp_old = np.zeros((T, n), np.float32)
    rewards = np.zeros((T, n))
    terminated = np.zeros((T, n), bool)
    truncated = np.zeros((T, n), bool)
    valid = np.zeros((T, n), bool)
    prev_term, prev_trunc = carry["prev_terminated"], carry["prev_truncated"]
    raw = carry["raw"]
    current = seen(raw)
    time_env = 0.0
    for t in range(T):
        # Under NEXT_STEP a sub-env that ended at the previous call only resets at this one.
        valid[t] = ~(prev_term | prev_trunc)
        obs[t] = current
        with torch.no_grad():
            dist = policy.distribution(torch.as_tensor(current))
            sampled = dist.sample(policy.generator)
            logp_old[t] = dist.log_prob(sampled).numpy()
        actions[t] = sampled.numpy()
        to_send = actions[t] if discrete else np.clip(actions[t], act_space.low,
                                                       act_space.high)
        started = time.perf_counter()
        raw, rewards[t], terminated[t], truncated[t], _ = envs.step(to_send)
        time_env += time.perf_counter() - started
        if obs_normalizer is not None:
            obs_normalizer.update(raw)
        current = seen(raw)
        next_obs[t] = current
        prev_term, prev_trunc = terminated[t].copy(), truncated[t].copy()

    # The episodes that ended in this call, in order of ending, from the arrays.
    ret, length = carry["ret"].copy(), carry["len"].copy()
    returns_done, lengths_done = [], []
    for t in range(T):
        ret = ret + np.where(valid[t], rewards[t], 0.0)
        length = length + valid[t].astype(np.int64)
        for i in np.flatnonzero(valid[t] & (terminated[t] | truncated[t])):
            returns_done.append(ret[i])
            lengths_done.append(length[i])
            ret[i], length[i] = 0.0, 0

    with torch.no_grad():
        values = value_net(torch.as_tensor(obs.reshape(-1, obs_dim))).double()
        next_values = value_net(torch.as_tensor(next_obs.reshape(-1, obs_dim))).double()
    return {"obs": obs, "actions": actions, "rewards": rewards, "terminated": terminated,
            "truncated": truncated, "valid": valid, "next_obs": next_obs,
            "logp_old": logp_old, "values": values.numpy().reshape(T, n),
            "next_values": next_values.numpy().reshape(T, n),
            "episode_returns": np.array(returns_done, np.float64),
            "episode_lengths": np.array(lengths_done, np.int64),
            "n_valid": int(np.count_nonzero(valid)), "time_env": time_env,
            "carry": {"raw": raw, "prev_terminated": prev_term, "prev_truncated": prev_trunc,
                      "ret": ret, "len": length}}
"""),
]


# ---------------------------------------------------------------------------------------------
# (h) PPO and (i) TRPO: a few lines of the reference's loops, written another way
# ---------------------------------------------------------------------------------------------

_PPO_SLICES = """\
                for lo in range(0, n_rows, minibatch_size):
                    idx = order[lo:lo + minibatch_size]
"""

PPO = [
    Alternative("minibatch indexes from torch.randperm with a seeded torch.Generator", "ppo", (
        ("    shuffle = np.random.default_rng(seed)\n",
         "    shuffle = torch.Generator().manual_seed(seed)\n"),
        ("                order = torch.from_numpy(shuffle.permutation(n_rows))\n",
         "                order = torch.randperm(n_rows, generator=shuffle)\n"),
    )),
    Alternative("minibatches as torch.split of the epoch's permutation", "ppo", (
        (_PPO_SLICES, "                for idx in torch.split(order, minibatch_size):\n"),
    )),
    Alternative("the gradient norm of both networks clipped by hand", "ppo", (
        ("                    nn.utils.clip_grad_norm_(params, max_grad_norm)\n", """\
                    grads = [p.grad for p in params if p.grad is not None]
                    norm = torch.sqrt(sum(torch.sum(g * g) for g in grads))
                    if norm > max_grad_norm:
                        for g in grads:
                            g.mul_(max_grad_norm / (norm + 1e-6))
"""),
    )),
]

TRPO = [
    Alternative("value minibatches by torch.split of a seeded torch.randperm; advantages "
                "standardized by hand", "trpo", (
        ("    shuffle = np.random.default_rng(seed)\n",
         "    shuffle = torch.Generator().manual_seed(seed)\n"),
        ("""\
                order = torch.from_numpy(shuffle.permutation(n_rows))
                for lo in range(0, n_rows, vf_minibatch_size):
                    idx = order[lo:lo + vf_minibatch_size]
""", """\
                order = torch.randperm(n_rows, generator=shuffle)
                for idx in torch.split(order, vf_minibatch_size):
"""),
        ("            adv = (adv - adv.mean()) / (adv.std(correction=0) + 1e-8)\n", """\
            centred = adv - adv.mean()
            adv = centred / (centred.pow(2).mean().sqrt() + 1e-8)
"""),
    )),
    Alternative("advantages standardized in float64; trpo_step and value_loss called by "
                "keyword", "trpo", (
        ("            adv = (adv - adv.mean()) / (adv.std(correction=0) + 1e-8)\n", """\
            adv64 = adv.double()
            adv = ((adv64 - adv64.mean()) / (adv64.std(correction=0) + 1e-8)).float()
"""),
        ("""\
            info = trpo_step(policy, data["obs"], data["actions"], adv, data["logp_old"],
                             old_dist, max_kl, damping, cg_iters, backtrack_coef, max_backtracks)
""", """\
            info = trpo_step(policy=policy, obs=data["obs"], actions=data["actions"],
                             advantages=adv, logp_old=data["logp_old"], old_dist=old_dist,
                             max_kl=max_kl, damping=damping, cg_iters=cg_iters,
                             backtrack_coef=backtrack_coef, max_backtracks=max_backtracks)
"""),
        ("""\
                    loss = value_loss(value_net(data["obs"][idx]).squeeze(-1),
                                      data["returns"][idx])
""", """\
                    loss = value_loss(values=value_net(data["obs"][idx]).squeeze(-1),
                                      returns=data["returns"][idx])
"""),
    )),
]


# Every alternative of a cell the loops call also trains PPO and TRPO (their checks reach it),
# so the suite runs two per cell; RLCOURSE_ALL_ALTERNATIVES=1 runs these as well. All of them
# passed when they were written.
SLOW_LEFT_OUT = {
    "a Python loop over the rows (categorical) and over the action dimensions (Gaussian)",
    "both backward passes in float64, on a float64 copy of the policy",
    "the KL's gradient kept per parameter tensor, v split to match; no flat_grad",
    "beta in the Polak-Ribiere form r_new.(r_new - r) / r.r, equal to Fletcher-Reeves on a "
    "linear system",
    "the fractions listed first, a finiteness test before the two conditions",
    "candidates evaluated on a deep copy of the policy; the policy written once at the end",
    "ppo_loss by a Python loop over the samples",
    "PPO's objective computed in float64 (advantages, ratios and both losses)",
    "the gradient norm of both networks clipped by hand",
}

ALTERNATIVES = [a for a in (KL + FVP + CG + LINE_SEARCH + TRPO_STEP + PPO_LOSS + COLLECT_VECTOR
                            + PPO + TRPO)
                if os.environ.get("RLCOURSE_ALL_ALTERNATIVES") or a.name not in SLOW_LEFT_OUT]
