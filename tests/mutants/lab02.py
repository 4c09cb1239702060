"""Catalogue of common mistakes in lab 02, each as an edit of the reference solution cell.

See ``tests/mutants/__init__.py`` for what a :class:`Mutant` holds and how the tests use it.
"""

from __future__ import annotations

from tests.mutants import Mutant

MUTANTS = [
    # (a) scores
    Mutant(
        "log-std score missing the chain rule (d/dsigma instead of d/dlog sigma)",
        "gaussian_score",
        (("score_log_std = z**2 - 1 ", "score_log_std = (z**2 - 1) / std "),),
        "(the chain rule)", "check_scores"),
    Mutant(
        "mean score with the wrong sign",
        "gaussian_score",
        (("score_mean = z / std ", "score_mean = -z / std "),),
        "score_mean has the wrong sign", "check_scores"),
    Mutant(
        "forgets the log: returns grad p instead of grad log p",
        "gaussian_score",
        (("    return score_mean, score_log_std",
          "    density = np.exp(-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi))"
          ".prod(-1, keepdims=True)\n"
          "    return density * score_mean, density * score_log_std"),),
        "that is grad p(x), not grad log p(x)", "check_scores"),
    Mutant(
        "categorical score without the log-sum-exp term (onehot only)",
        "categorical_score",
        (("return onehot - probs", "return onehot"),),
        "the log-sum-exp contributes -softmax(logits)", "check_scores"),
    Mutant(
        "categorical score with the wrong sign (softmax - onehot)",
        "categorical_score",
        (("return onehot - probs", "return probs - onehot"),),
        "it has the wrong sign", "check_scores"),
    Mutant(
        "softmax without subtracting the max, overflowing on large logits",
        "categorical_score",
        (("shifted = logits - logits.max(axis=-1, keepdims=True)", "shifted = logits"),),
        "is not finite", "check_scores"),
    Mutant(
        "normalizes the softmax over axis 0, right only for a single row of logits",
        "categorical_score",
        (("shifted = logits - logits.max(axis=-1, keepdims=True)", "shifted = logits - logits.max(axis=0)"),
         ("probs = np.exp(shifted) / np.exp(shifted).sum(axis=-1, keepdims=True)",
          "probs = np.exp(shifted) / np.exp(shifted).sum(axis=0)")),
        "d log pi(a) / d logits = onehot(a) - softmax(logits)", "check_scores",
        visible_passes=True),
    # (b) score-function estimates
    Mutant(
        "reuses one sample for all n terms",
        "sf_gradient_gaussian",
        (("std * rng.standard_normal((n_samples, mean.shape[0]))",
          "std * rng.standard_normal((1, mean.shape[0])).repeat(n_samples, axis=0)"),),
        "reusing one sample", "check_sf_gradients"),
    Mutant(
        "samples with std = log_std (forgets the exp)",
        "sf_gradient_gaussian",
        (("std = np.exp(log_std)", "std = log_std"),),
        "std exp(log_std)", "check_sf_gradients"),
    Mutant(
        "sums the per-sample terms instead of averaging",
        "sf_gradient_gaussian",
        (("(f_values[:, None] * score_mean).mean(axis=0)",
          "(f_values[:, None] * score_mean).sum(axis=0)"),
         ("(f_values[:, None] * score_log_std).mean(axis=0)",
          "(f_values[:, None] * score_log_std).sum(axis=0)")),
        "you summed the per-sample terms", "check_sf_gradients"),
    Mutant(
        "averages over the wrong axis",
        "sf_gradient_categorical",
        (("(f_values[:, None] * scores).mean(axis=0)",
          "(f_values[:, None] * scores).mean(axis=1)"),),
        "you averaged over the wrong axis", "check_sf_gradients"),
    Mutant(
        "draws actions uniformly instead of from softmax(logits)",
        "sf_gradient_categorical",
        (("size=n_samples, p=probs)", "size=n_samples)"),),
        "draw actions from pi = softmax(logits)", "check_sf_gradients"),
    # (c) pathwise and surrogate gradients
    Mutant(
        "detaches the noise scale, cutting log_std out of the graph",
        "pathwise_gradient",
        (("x = mean + log_std.exp() * eps ", "x = mean + log_std.exp().detach() * eps "),),
        "no gradient path", "check_pathwise"),
    Mutant(
        "pathwise samples with std = log_std (forgets the exp)",
        "pathwise_gradient",
        (("x = mean + log_std.exp() * eps ", "x = mean + log_std * eps "),),
        "std exp(log_std)", "check_pathwise"),
    Mutant(
        "pathwise reuses one noise draw for all samples",
        "pathwise_gradient",
        (("eps = torch.randn((n_samples, mean.shape[0]), generator=generator, dtype=mean.dtype)",
          "eps = torch.randn((1, mean.shape[0]), generator=generator, dtype=mean.dtype)"
          ".expand(n_samples, -1)"),),
        "reusing one sample", "check_pathwise"),
    Mutant(
        "pathwise sums over samples instead of averaging",
        "pathwise_gradient",
        (("f(x).mean().backward()", "f(x).sum().backward()"),),
        "you summed the per-sample terms", "check_pathwise"),
    Mutant(
        "surrogate does not detach the samples (nor f(x))",
        "surrogate_gradient",
        (("x = (mean + log_std.exp() * eps).detach()", "x = mean + log_std.exp() * eps"),),
        "it differentiates through the samples", "check_pathwise"),
    Mutant(
        "surrogate with the wrong sign (a loss to minimize)",
        "surrogate_gradient",
        (("surrogate = (f(x) * log_prob).mean()", "surrogate = -(f(x) * log_prob).mean()"),),
        "it has the wrong sign", "check_pathwise"),
    # (d) step
    Mutant(
        "estimates the step's gradient with the pathwise gradient",
        "step_gradient",
        (("grad_mean, grad_log_std = sf_gradient_gaussian(step, np.array([mean]), "
          "np.array([log_std]),\n" + " " * 51 + "n_samples, rng)",
          "grad_mean, grad_log_std = (g.numpy() for g in pathwise_gradient(\n"
          "        lambda x: (x[:, 0] > threshold).double() + 0 * x[:, 0],\n"
          "        torch.tensor([mean], dtype=torch.float64),\n"
          "        torch.tensor([log_std], dtype=torch.float64),\n"
          "        n_samples, torch.Generator().manual_seed(int(rng.integers(2**31)))))"),),
        "pathwise gradient of a step", "check_step"),
    Mutant(
        "exact log-std gradient missing the chain rule",
        "step_gradient",
        (("density * z]", "density * z / std]"),),
        "(the chain rule)", "check_step"),
    Mutant(
        "exact gradient of P(x < c) instead of P(x > c)",
        "step_gradient",
        (("exact = np.array([density / std, density * z])",
          "exact = -np.array([density / std, density * z])"),),
        "exact has the wrong sign", "check_step"),
    Mutant(
        "exact mean gradient uses phi(z) without the 1/sigma",
        "step_gradient",
        (("[density / std,", "[density,"),),
        "the density of x at the threshold is phi(z) / sigma", "check_step"),
    # (e) importance-sampled surrogate
    Mutant(
        "builds the denominator from theta instead of theta_old",
        "is_surrogate",
        (("DiagGaussian(old_mean, old_log_std)", "DiagGaussian(mean, log_std)"),),
        "not from theta", "check_is_surrogate"),
    Mutant(
        "uses the log-ratio instead of the ratio",
        "is_surrogate",
        (("ratio = torch.exp(log_prob - log_prob_old)", "ratio = log_prob - log_prob_old"),),
        "you used the log-ratio", "check_is_surrogate"),
    Mutant(
        "inverts the ratio",
        "is_surrogate",
        (("torch.exp(log_prob - log_prob_old)", "torch.exp(log_prob_old - log_prob)"),),
        "You inverted the ratio", "check_is_surrogate"),
    Mutant(
        "detaches the ratio, leaving no gradient",
        "is_surrogate",
        (("ratio = torch.exp(log_prob - log_prob_old)",
          "ratio = torch.exp(log_prob - log_prob_old).detach()"),),
        "no gradient path", "check_is_surrogate"),
    Mutant(
        "sums over samples instead of averaging",
        "is_surrogate",
        (("return (ratio * f_values).mean()", "return (ratio * f_values).sum()"),),
        "average over the samples, don't sum", "check_is_surrogate"),
]
