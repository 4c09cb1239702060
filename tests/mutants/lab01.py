"""Catalogue of common mistakes in lab 01, each as an edit of the reference solution cell.

See ``tests/mutants/__init__.py`` for what a :class:`Mutant` holds and how the tests use it.
"""

from __future__ import annotations

from tests.mutants import Mutant

__all__ = ["MUTANTS", "Mutant"]


MUTANTS = [
    # (a) rollout
    Mutant(
        "runs until the env ends, ignoring max_steps",
        "rollout",
        (("for t in range(max_steps):", "for t in range(10**9):"),
         ("truncated = (truncated or t == max_steps - 1) and not terminated",
          "truncated = truncated and not terminated")),
        "must stop at `truncated` too", "check_rollout"),
    Mutant(
        "marks a time limit as a termination (done = terminated or truncated)",
        "rollout",
        (("terminated_flags.append(bool(terminated))\n        truncated_flags.append(bool(truncated))",
          "terminated_flags.append(bool(terminated or truncated))\n        truncated_flags.append(False)"),),
        "never set it for a time limit", "check_rollout"),
    Mutant(
        "marks the last allowed step truncated even when the pole fell on it",
        "rollout",
        (("truncated = (truncated or t == max_steps - 1) and not terminated",
          "truncated = truncated or t == max_steps - 1"),),
        "marked both terminated and truncated", "check_rollout"),
    Mutant(
        "copies the env's truncated where its time limit and a termination coincide",
        "rollout",
        (("truncated = (truncated or t == max_steps - 1) and not terminated",
          "truncated = truncated or (t == max_steps - 1 and not terminated)"),),
        "marked both terminated and truncated", "check_rollout"),
    Mutant(
        "stores each action as an int, which only a Discrete action space survives",
        "rollout",
        (("        actions.append(action)\n",
          "        actions.append(int(np.asarray(action).ravel()[0]))\n"),),
        "InvertedPendulum-v5", "check_rollout", visible_passes=True),
    Mutant(
        "resets without the seed",
        "rollout",
        (("obs, _ = env.reset(seed=seed)", "obs, _ = env.reset()"),),
        "Reset with the seed you are given", "check_rollout"),
    Mutant(
        "records only the observations after each step, losing obs[0]",
        "rollout",
        (("observations, actions, rewards = [obs], [], []", "observations, actions, rewards = [], [], []"),),
        "T + 1", "check_rollout"),
    Mutant(
        "leaves the last reward out of total_reward",
        "rollout",
        (("total_reward=float(np.sum(rewards))", "total_reward=float(np.sum(rewards[:-1]))"),),
        "total_reward is", "check_rollout"),
    # (b) estimate_return
    Mutant(
        "reports the standard deviation of the returns as the standard error",
        "estimate_return",
        (("returns.std(ddof=1) / np.sqrt(n_episodes)", "returns.std(ddof=1)"),),
        "std / sqrt(n_episodes)", "check_estimate_return"),
    Mutant(
        "standard error with ddof=0",
        "estimate_return",
        (("returns.std(ddof=1) / np.sqrt(n_episodes)", "returns.std() / np.sqrt(n_episodes)"),),
        "it divides by n, not n - 1", "check_estimate_return"),
    Mutant(
        "standard error from the population std without sqrt(n)",
        "estimate_return",
        (("returns.std(ddof=1) / np.sqrt(n_episodes)", "returns.std()"),),
        "the standard deviation (with ddof=0)", "check_estimate_return"),
    Mutant(
        "runs every episode with the same seed",
        "estimate_return",
        (("max_steps, seed + i).total_reward", "max_steps, seed).total_reward"),),
        "episode i must use seed + i", "check_estimate_return"),
    Mutant(
        "averages per-step rewards instead of episode returns",
        "estimate_return",
        (("max_steps, seed + i).total_reward", "max_steps, seed + i).rewards.mean()"),),
        "not the per-step rewards", "check_estimate_return"),
    Mutant(
        "runs one episode too few",
        "estimate_return",
        (("for i in range(n_episodes)])", "for i in range(n_episodes - 1)])"),),
        "it should run exactly 5 episodes", "check_estimate_return"),
    # (c) distributions
    Mutant(
        "uses the raw logits as log-probabilities",
        "distributions",
        (("self.log_probs = logits - torch.logsumexp(logits, dim=-1, keepdim=True)",
          "self.log_probs = logits"),),
        "logits[a] - logsumexp(logits)", "check_distributions"),
    Mutant(
        "exponentiates before normalizing, overflowing on large logits",
        "distributions",
        (("self.log_probs = logits - torch.logsumexp(logits, dim=-1, keepdim=True)",
          "self.log_probs = torch.log(logits.exp() / logits.exp().sum(-1, keepdim=True))"),),
        "is not finite", "check_distributions"),
    Mutant(
        "samples by argmax",
        "distributions",
        (("draws = torch.multinomial(flat, 1, generator=generator)",
          "draws = flat.argmax(-1, keepdim=True)"),),
        "Taking the argmax is greedy", "check_distributions"),
    Mutant(
        "detaches the log-probabilities from the graph",
        "distributions",
        (("return self.log_probs.gather(-1, index).squeeze(-1)",
          "return self.log_probs.detach().gather(-1, index).squeeze(-1)"),),
        "no gradient path", "check_distributions"),
    Mutant(
        "drops the -log sigma term of the Gaussian log-density",
        "distributions",
        (("per_dim = -0.5 * z**2 - self.log_std - 0.5 * np.log(2 * np.pi)",
          "per_dim = -0.5 * z**2 - 0.5 * np.log(2 * np.pi)"),),
        "log_prob(actions) is wrong", "check_distributions"),
    Mutant(
        "averages the Gaussian log-density over action dimensions instead of summing",
        "distributions",
        (("return per_dim.sum(-1)", "return per_dim.mean(-1)"),),
        "summed over the action dimensions", "check_distributions"),
    Mutant(
        "leaves the constant out of the Gaussian entropy",
        "distributions",
        (("per_dim = self.log_std + 0.5 * np.log(2 * np.pi * np.e)", "per_dim = self.log_std"),),
        "entropy() is wrong", "check_distributions"),
    # (d) cross-entropy method
    Mutant(
        "keeps the lowest scores as the elite",
        "cem",
        (('elite = np.argsort(scores, kind="stable")[-n_elite:]',
          'elite = np.argsort(scores, kind="stable")[:n_elite]'),),
        "the elite must be the highest scores", "check_cem"),
    Mutant(
        "never refits the standard deviation",
        "cem",
        (("std = thetas[elite].std(axis=0) + extra_std", "std = std + extra_std"),),
        "std never changed", "check_cem"),
    Mutant(
        "ignores extra_std",
        "cem",
        (("std = thetas[elite].std(axis=0) + extra_std", "std = thetas[elite].std(axis=0)"),),
        "extra_std = 0.3 is added", "check_cem"),
    Mutant(
        "re-creates the generator every iteration (the same noise each time)",
        "cem",
        (("        thetas = mean + std * rng.standard_normal(",
          "        rng = np.random.default_rng(seed)\n"
          "        thetas = mean + std * rng.standard_normal("),),
        "the generator is created again each iteration", "check_cem"),
    Mutant(
        "refits the mean to the whole population",
        "cem",
        (("mean = thetas[elite].mean(axis=0)", "mean = thetas.mean(axis=0)"),),
        "within 0.05 of c", "check_cem"),
    Mutant(
        "draws from an unseeded generator",
        "cem",
        (("rng = np.random.default_rng(seed)", "rng = np.random.default_rng()"),),
        "different results for the same seed", "check_cem"),
]
