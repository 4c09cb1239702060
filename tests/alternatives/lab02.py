"""Correct solutions of lab 02 written differently from the reference, one per entry.

Each alternative replaces the whole body of one answer cell (the text between
``### BEGIN SOLUTION`` and ``### END SOLUTION``, read from the solution notebook) with another
correct answer: Python loops instead of vectorized numpy, float32 samples or arithmetic where
the contract leaves the dtype open, torch distributions instead of hand-written log-densities
or the reverse, a log-sum-exp by hand, a ratio of densities instead of the exponential of a
difference. See ``tests/alternatives/__init__.py`` and ``tests/test_alternatives.py``.

The last two were rejected by a check until it was fixed; their comments say which and why
the answer is right.
"""

from __future__ import annotations

import textwrap

from tests.alternatives import Alternative, reference_bodies

# The reference's own body of each answer cell (each has one solution block).
REFERENCE = {cell: blocks[0] for cell, blocks in reference_bodies("lab02_score_function").items()}


def solution(name: str, cell: str, body: str) -> Alternative:
    """An alternative whose solution body, at the function's indentation, is ``body``."""
    new = textwrap.indent(textwrap.dedent(body).strip("\n") + "\n", "    ")
    return Alternative(name, cell, ((REFERENCE[cell], new),))


ALTERNATIVES = [
    # (a) gaussian_score
    solution("gaussian score: a Python loop over samples and coordinates with math.exp",
             "gaussian_score", """
        import math

        n, d = x.shape
        mean_rows = np.broadcast_to(mean, x.shape)
        log_std_rows = np.broadcast_to(log_std, x.shape)
        score_mean = np.empty((n, d))
        score_log_std = np.empty((n, d))
        for j in range(n):
            for i in range(d):
                sigma = math.exp(log_std_rows[j, i])
                z = (x[j, i] - mean_rows[j, i]) / sigma
                score_mean[j, i] = z / sigma
                score_log_std[j, i] = z * z - 1.0
        return score_mean, score_log_std
        """),
    solution("gaussian score: written with the inverse variance exp(-2 log_std)",
             "gaussian_score", """
        diff = x - mean
        inv_var = np.exp(-2.0 * log_std)
        score_mean = diff * inv_var
        score_log_std = diff**2 * inv_var - 1.0
        return score_mean, score_log_std
        """),
    # (a) categorical_score
    solution("categorical score: log-sum-exp by hand, one-hot by fancy indexing",
             "categorical_score", """
        n, k = actions.shape[0], logits.shape[-1]
        top = logits.max(axis=-1, keepdims=True)
        log_norm = top + np.log(np.exp(logits - top).sum(axis=-1, keepdims=True))
        probs = np.exp(logits - log_norm)
        score = -np.broadcast_to(probs, (n, k)).copy()
        score[np.arange(n), actions] += 1.0
        return score
        """),
    solution("categorical score: a Python loop over samples and actions with math.exp",
             "categorical_score", """
        import math

        n, k = actions.shape[0], logits.shape[-1]
        rows = np.broadcast_to(logits, (n, k))
        score = np.zeros((n, k))
        for j in range(n):
            top = max(rows[j])
            weights = [math.exp(v - top) for v in rows[j]]
            total = sum(weights)
            for b in range(k):
                score[j, b] = (1.0 if b == actions[j] else 0.0) - weights[b] / total
        return score
        """),
    solution("categorical score: scipy.special.softmax and np.eye(k)[actions]",
             "categorical_score", """
        from scipy.special import softmax

        return np.eye(logits.shape[-1])[actions] - softmax(logits, axis=-1)
        """),
    # (b) sf_gradient_gaussian
    solution("sf gaussian: per-sample terms accumulated in a Python loop",
             "sf_gradient_gaussian", """
        d = mean.shape[0]
        std = np.exp(log_std)
        x = mean + std * rng.standard_normal((n_samples, d))
        f_values = f(x)
        grad_mean = np.zeros(d)
        grad_log_std = np.zeros(d)
        for i in range(n_samples):
            z = (x[i] - mean) / std
            grad_mean += float(f_values[i]) * z / std
            grad_log_std += float(f_values[i]) * (z**2 - 1.0)
        return grad_mean / n_samples, grad_log_std / n_samples
        """),
    solution("sf gaussian: scores from the noise eps, averaged by a matrix product",
             "sf_gradient_gaussian", """
        std = np.exp(log_std)
        eps = rng.standard_normal((n_samples, mean.shape[0]))
        f_values = np.asarray(f(mean + std * eps), dtype=np.float64)
        grad_mean = f_values @ eps / (n_samples * std)
        grad_log_std = f_values @ (eps**2 - 1.0) / n_samples
        return grad_mean, grad_log_std
        """),
    # (b) sf_gradient_categorical
    solution("sf categorical: np.bincount of f by action minus sum(f) * probs",
             "sf_gradient_categorical", """
        k = logits.shape[0]
        probs = np.exp(logits - logits.max())
        probs /= probs.sum()
        actions = rng.choice(k, size=n_samples, p=probs)
        f_values = np.asarray(f(actions), dtype=np.float64)
        counts = np.bincount(actions, weights=f_values, minlength=k)
        return (counts - f_values.sum() * probs) / n_samples
        """),
    solution("sf categorical: per-sample terms accumulated in a Python loop",
             "sf_gradient_categorical", """
        k = logits.shape[0]
        weights = np.exp(logits - logits.max())
        probs = weights / weights.sum()
        actions = rng.choice(k, size=n_samples, p=probs)
        f_values = f(actions)
        total = np.zeros(k)
        for a, value in zip(actions, f_values, strict=True):
            score = -probs.copy()
            score[a] += 1.0
            total += float(value) * score
        return total / n_samples
        """),
    # (c) pathwise_gradient
    solution("pathwise: torch.autograd.grad of sum / n, x by torch.addcmul",
             "pathwise_gradient", """
        mean = mean.detach().clone().requires_grad_(True)
        log_std = log_std.detach().clone().requires_grad_(True)
        eps = torch.randn((n_samples, mean.shape[0]), generator=generator, dtype=mean.dtype)
        x = torch.addcmul(mean, torch.exp(log_std), eps)
        objective = f(x).sum() / n_samples
        grad_mean, grad_log_std = torch.autograd.grad(objective, (mean, log_std))
        return grad_mean, grad_log_std
        """),
    solution("pathwise: autograd with respect to the samples, chain rule by hand",
             "pathwise_gradient", """
        std = log_std.detach().exp()
        eps = torch.randn((n_samples, mean.shape[0]), generator=generator, dtype=mean.dtype)
        x = (mean.detach() + std * eps).requires_grad_(True)
        (grad_x,) = torch.autograd.grad(f(x).sum(), x)      # (n, d): f'(x_i)
        grad_mean = grad_x.mean(dim=0)                     # dx/dmean = 1
        grad_log_std = (grad_x * std * eps).mean(dim=0)    # dx/dlog_std = sigma eps
        return grad_mean, grad_log_std
        """),
    solution("pathwise: float32 arithmetic (noise drawn as the contract says, then cast)",
             "pathwise_gradient", """
        mean32 = mean.detach().to(torch.float32).requires_grad_(True)
        log_std32 = log_std.detach().to(torch.float32).requires_grad_(True)
        eps = torch.randn((n_samples, mean.shape[0]), generator=generator, dtype=mean.dtype)
        x = mean32 + log_std32.exp() * eps.to(torch.float32)
        f(x).mean().backward()
        return mean32.grad, log_std32.grad
        """),
    # (c) surrogate_gradient
    solution("surrogate: log-density written out, f(x) under no_grad, torch.autograd.grad",
             "surrogate_gradient", """
        import math

        mean = mean.detach().clone().requires_grad_(True)
        log_std = log_std.detach().clone().requires_grad_(True)
        eps = torch.randn((n_samples, mean.shape[0]), generator=generator, dtype=mean.dtype)
        with torch.no_grad():
            x = mean + log_std.exp() * eps
            weights = f(x)
        z = (x - mean) / log_std.exp()
        log_prob = (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(dim=-1)
        surrogate = (weights * log_prob).mean()
        grad_mean, grad_log_std = torch.autograd.grad(surrogate, (mean, log_std))
        return grad_mean, grad_log_std
        """),
    solution("surrogate: torch.distributions.Normal log_prob, f(x).detach()",
             "surrogate_gradient", """
        mean = mean.detach().clone().requires_grad_(True)
        log_std = log_std.detach().clone().requires_grad_(True)
        eps = torch.randn((n_samples, mean.shape[0]), generator=generator, dtype=mean.dtype)
        x = (mean + log_std.exp() * eps).detach()
        dist = torch.distributions.Normal(mean, log_std.exp())
        surrogate = (f(x).detach() * dist.log_prob(x).sum(dim=-1)).mean()
        surrogate.backward()
        return mean.grad, log_std.grad
        """),
    solution("surrogate: log-density without its constant, sum / n",
             "surrogate_gradient", """
        mean = mean.detach().clone().requires_grad_(True)
        log_std = log_std.detach().clone().requires_grad_(True)
        eps = torch.randn((n_samples, mean.shape[0]), generator=generator, dtype=mean.dtype)
        x = mean.detach() + log_std.detach().exp() * eps
        f_values = f(x).detach()
        # log p up to a constant: the constant has no gradient.
        log_prob = -(0.5 * ((x - mean) / log_std.exp()) ** 2 + log_std).sum(dim=-1)
        (f_values * log_prob).sum().div(n_samples).backward()
        return mean.grad, log_std.grad
        """),
    # (d) step_gradient
    solution("step: the estimate inline with rng.normal, the exact gradient with math",
             "step_gradient", """
        import math

        std = math.exp(log_std)
        x = rng.normal(mean, std, size=n_samples)
        f_values = (x > threshold).astype(np.float64)
        z_samples = (x - mean) / std
        estimate = np.array([np.mean(f_values * z_samples / std),
                             np.mean(f_values * (z_samples**2 - 1.0))])
        z = (threshold - mean) / std
        phi = math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
        exact = np.array([phi / std, phi * z])
        return estimate, exact
        """),
    solution("step: sf_gradient_gaussian with np.where, exact from the density p(c) of x",
             "step_gradient", """
        grads = sf_gradient_gaussian(lambda x: np.where(x[:, 0] > threshold, 1.0, 0.0),
                                     np.array([mean]), np.array([log_std]), n_samples, rng)
        estimate = np.hstack(grads)
        std = np.exp(log_std)
        # p(c) = phi(z) / sigma, and phi(z) z = p(c) sigma z = p(c) (c - mean).
        density_at_c = np.exp(-0.5 * ((threshold - mean) / std) ** 2) / (std * np.sqrt(2 * np.pi))
        exact = np.array([density_at_c, density_at_c * (threshold - mean)])
        return estimate, exact
        """),
    solution("step: score function with a leave-one-out baseline, exact via scipy.stats.norm",
             "step_gradient", """
        from scipy.stats import norm

        std = np.exp(log_std)
        eps = rng.standard_normal(n_samples)
        f_values = (mean + std * eps > threshold).astype(np.float64)
        # Each sample's baseline is the mean of the others: independent of it, so unbiased.
        if n_samples > 1:
            baseline = (f_values.sum() - f_values) / (n_samples - 1)
        else:
            baseline = np.zeros(1)
        advantage = f_values - baseline
        estimate = np.array([np.mean(advantage * eps / std),
                             np.mean(advantage * (eps**2 - 1.0))])
        z = (threshold - mean) / std
        exact = np.array([norm.pdf(z) / std, norm.pdf(z) * z])
        return estimate, exact
        """),
    # (e) is_surrogate
    solution("is surrogate: log-densities written out by hand, torch.mean",
             "is_surrogate", """
        import math

        def log_density(m, s):
            z = (x - m) / s.exp()
            return (-0.5 * z**2 - s - 0.5 * math.log(2 * math.pi)).sum(dim=-1)

        log_ratio = log_density(mean, log_std) - log_density(old_mean, old_log_std).detach()
        return torch.mean(torch.exp(log_ratio) * f_values)
        """),
    solution("is surrogate: the ratio as a division of densities, sum / n",
             "is_surrogate", """
        import math

        def density(m, s):
            std = s.exp()
            z = (x - m) / std
            return (torch.exp(-0.5 * z**2) / (std * math.sqrt(2 * math.pi))).prod(dim=-1)

        ratio = density(mean, log_std) / density(old_mean, old_log_std).detach()
        return (ratio * f_values).sum() / x.shape[0]
        """),
    solution("is surrogate: torch.distributions.Normal log_prob, torch.dot",
             "is_surrogate", """
        new = torch.distributions.Normal(mean, log_std.exp())
        old = torch.distributions.Normal(old_mean.detach(), old_log_std.detach().exp())
        ratio = (new.log_prob(x) - old.log_prob(x)).sum(dim=-1).exp()
        return torch.dot(ratio, f_values) / f_values.shape[0]
        """),
]

# Correct answers a check used to reject (the comments quote the old message); the checks
# were fixed, and these keep them fixed.
ALTERNATIVES += [
    # Hidden check lab02.sf_gradient_gaussian (check_points), on every seed and mode run, e.g.
    # "sf_gradient_gaussian(quadratic f, mean=[-0.312], log_std=[0.686], n_samples=30000,
    # rng=default_rng(2401)) evaluated f at 29994 distinct points; it should draw
    # n_samples = 30000 independent samples and evaluate f at each (x = mean + exp(log_std) *
    # rng.standard_normal((n_samples, d)))".
    # The answer is correct: it draws n_samples independent normals from rng, evaluates f once
    # at all of them and averages the right terms; the other cases and the statistical
    # comparisons pass. float32 normals take only about 2^32 values, so among 30000 draws in
    # one dimension a few coincide by chance (six for each of default_rng(2401), 2402 and 2403;
    # the duplicates are ordinary values such as 0.2672238). The check counts distinct points
    # as if the draws were continuous, which holds for float64 only.
    solution("sf gaussian: the noise drawn in float32 (standard_normal(dtype=np.float32))",
             "sf_gradient_gaussian", """
        std = np.exp(log_std)
        eps = rng.standard_normal((n_samples, mean.shape[0]), dtype=np.float32)
        x = mean + std * eps
        f_values = np.asarray(f(x), dtype=np.float64)
        score_mean, score_log_std = gaussian_score(x, mean, log_std)
        grad_mean = (f_values[:, None] * score_mean).mean(axis=0)
        grad_log_std = (f_values[:, None] * score_log_std).mean(axis=0)
        return grad_mean, grad_log_std
        """),
    # Visible and hidden check lab02.sf_gradient_categorical, on every seed and mode run, e.g.
    # "sf_gradient_categorical(reward table f, logits=[0.698, -0.867, -0.288, 0.627, 1.943],
    # n_samples=20000, rng=default_rng(0)): the components sum to 4.51e-06, but every score
    # onehot(a) - softmax(logits) sums to 0 (adding a constant to all logits changes nothing),
    # so the estimate must too; build it from your categorical_score" (hidden: "sum to
    # 1.16e-05" with logits (8,) at default_rng(2500)).
    # The answer is correct: actions from softmax(logits) drawn with rng.choice, f evaluated
    # once, the mean of f(a) (onehot(a) - softmax) from categorical_score; only the product
    # and the average are taken in float32, which the docstring does not forbid and which
    # statistically_close explicitly allows for. numpy averages axis 0 of an (n, k) float32
    # array by plain accumulation, so the components carry rounding of about 1e-5 relative,
    # and their sum is of that order, while the estimate's standard errors are about 1e-2.
    # The sum-to-zero test's tolerance, 1e-8 * max(1, max |estimate|), is below float32's
    # precision (1.2e-7).
    solution("sf categorical: the terms and their average in float32",
             "sf_gradient_categorical", """
        shifted = logits - logits.max()
        probs = np.exp(shifted) / np.exp(shifted).sum()
        actions = rng.choice(logits.shape[0], size=n_samples, p=probs)
        f_values = np.asarray(f(actions), dtype=np.float32)
        scores = categorical_score(actions, logits).astype(np.float32)
        return (f_values[:, None] * scores).mean(axis=0)
        """),
]
