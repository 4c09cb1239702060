"""Catalogue of common mistakes in lab 03, each as an edit of the reference solution cell.

See ``tests/mutants/lab01.py`` for what a :class:`Mutant` holds.
``tests/test_checks.py`` runs the checks of each mutant's test cell on it, directly and
through the grader's bridge; ``tests/test_grading.py`` grades each one with
``rlcourse-grade``.
"""

from __future__ import annotations

from tests.mutants import Mutant

MUTANTS = [
    # (a) the score of a trajectory, and REINFORCE
    Mutant("repeated states overwrite instead of adding (fancy-index +=)", "trajectory_score",
           (("np.add.at(score, states, per_step)", "score[states] += per_step"),),
           "use np.add.at", "check_score"),
    Mutant("score without the softmax term", "trajectory_score",
           (("per_step = np.eye(n_actions)[actions] - pi[states]",
             "per_step = np.eye(n_actions)[actions] + 0 * pi[states]"),),
           "missing the log-sum-exp term", "check_score"),
    Mutant("score with the wrong sign", "trajectory_score",
           (("per_step = np.eye(n_actions)[actions] - pi[states]",
             "per_step = pi[states] - np.eye(n_actions)[actions]"),),
           "wrong sign", "check_score"),
    Mutant("estimate averaged over steps instead of episodes", "tabular_pg_estimate",
           (("return grad / batch.n_episodes", "return grad / len(batch)"),),
           "divide by N = batch.n_episodes", "check_score"),
    Mutant("estimate summed, not averaged over episodes", "tabular_pg_estimate",
           (("return grad / batch.n_episodes", "return grad"),),
           "not averaged over the episodes", "check_score"),
    Mutant("estimate drops repeated states", "tabular_pg_estimate",
           (("np.add.at(grad, states, per_step)", "grad[states] += per_step"),),
           "should be (1/N) sum_t weights[t]", "check_score"),
    # (b) returns
    Mutant("reward-to-go not reset at episode ends", "reward_to_go",
           (("            running = 0.0          # step t is its episode's last",
             "            running = running      # step t is its episode's last"),),
           "runs past the end of each episode", "check_returns"),
    Mutant("reward-to-go reset only on termination", "reward_to_go",
           (("    ends = terminated | truncated\n    returns", "    ends = terminated\n    returns"),),
           "Only `terminated` restarts the sum", "check_returns"),
    Mutant("reversed cumulative sum (forward pass)", "reward_to_go",
           (("for t in reversed(range(len(rewards))):\n        if ends[t]:\n"
             "            running = 0.0          # step t is its episode's last: nothing after it counts\n"
             "        running = rewards[t] + gamma * running\n        returns[t] = running",
             "for t in range(len(rewards)):\n"
             "        running = rewards[t] + gamma * running\n        returns[t] = running\n"
             "        if ends[t]:\n            running = 0.0"),),
           "It is reversed", "check_returns"),
    Mutant("gamma applied one step off", "reward_to_go",
           (("running = rewards[t] + gamma * running\n        returns[t] = running",
             "running = rewards[t] + gamma * running\n        returns[t] = gamma * running"),),
           "gamma is applied one step off", "check_returns"),
    Mutant("reset after adding the boundary step (off by one)", "reward_to_go",
           (("        if ends[t]:\n            running = 0.0          # step t is its episode's last: nothing after it counts\n"
             "        running = rewards[t] + gamma * running\n",
             "        running = rewards[t] + gamma * running\n"
             "        if t + 1 < len(rewards) and ends[t + 1]:\n            running = rewards[t]\n"),),
           "reward_to_go(rewards, terminated, truncated", "check_returns"),
    Mutant("total return is the reward-to-go", "total_return",
           (("    totals = np.bincount(episode, weights=rewards)\n    return totals[episode]",
             "    return reward_to_go(rewards, terminated, truncated)"),),
           "That is the reward-to-go", "check_returns"),
    Mutant("total return sums the whole batch", "total_return",
           (("return totals[episode]", "return np.full(len(rewards), rewards.sum())"),),
           "It sums the whole batch", "check_returns"),
    Mutant("total return ends episodes only on termination", "total_return",
           (("    ends = terminated | truncated\n    episode", "    ends = terminated\n    episode"),),
           "Only `terminated` ends an episode", "check_returns"),
    # (c) the surrogate loss
    Mutant("loss with the wrong sign (gradient descent on the objective)", "pg_loss",
           (("return -(logp * advantages.detach()).sum() / n_episodes",
             "return (logp * advantages.detach()).sum() / n_episodes"),),
           "wrong sign", "check_pg_loss"),
    Mutant("mean over steps where the estimator sums over time", "pg_loss",
           (("return -(logp * advantages.detach()).sum() / n_episodes",
             "return -(logp * advantages.detach()).mean()"),),
           "mean over all T", "check_pg_loss"),
    Mutant("advantages not detached", "pg_loss",
           (("return -(logp * advantages.detach()).sum() / n_episodes",
             "return -(logp * advantages).sum() / n_episodes"),),
           "gradients flow into `advantages`", "check_pg_loss"),
    Mutant("loss computed in numpy, cutting the graph", "pg_loss",
           (("return -(logp * advantages.detach()).sum() / n_episodes",
             "return torch.tensor(-(logp.detach().numpy() * advantages.detach().numpy()).sum()"
             " / n_episodes)"),),
           "no gradient path to logp", "check_pg_loss"),
    # (d) baselines
    Mutant("state baseline that depends on the action", "state_baseline",
           (("states = np.asarray(batch.obs, dtype=int)\n",
             "states = np.asarray(batch.obs, dtype=int) * 10 + np.asarray(batch.actions)\n"),
            ("weights=returns, minlength=n_states)", "weights=returns, minlength=10 * n_states)"),
            ("counts = np.bincount(states, minlength=n_states)",
             "counts = np.bincount(states, minlength=10 * n_states)")),
           "a baseline that depends on the action", "check_baselines"),
    Mutant("state baseline that is one constant", "state_baseline",
           (("return (sums / np.maximum(counts, 1))[states]",
             "return np.full(len(states), returns.mean())"),),
           "It is one constant", "check_baselines"),
    Mutant("time baseline indexed by position in the batch", "time_baseline",
           (("timesteps = np.asarray(batch.timesteps, dtype=int)",
             "timesteps = np.arange(len(returns)) % 4"),),
           "share timesteps", "check_baselines"),
    Mutant("time baseline per (time, action)", "time_baseline",
           (("timesteps = np.asarray(batch.timesteps, dtype=int)",
             "timesteps = 2 * np.asarray(batch.timesteps, dtype=int) + np.asarray(batch.actions)"),),
           "a baseline that depends on the action", "check_baselines"),
    # (e) advantages
    Mutant("TD residual bootstraps through terminal states", "td_residuals",
           (("np.where(terminated, 0.0, next_values)", "next_values"),),
           "bootstraps through terminal states", "check_advantages"),
    Mutant("TD residual without gamma", "td_residuals",
           (("return rewards + gamma * np.where", "return rewards + np.where"),),
           "gamma is missing", "check_advantages"),
    Mutant("GAE not reset at episode boundaries", "gae",
           (("            running = 0.0       # the next step is another episode's",
             "            pass"),),
           "runs across episode boundaries", "check_advantages"),
    Mutant("GAE treats truncation as termination", "gae",
           (("deltas = td_residuals(rewards, values, next_values, terminated, gamma)",
             "deltas = td_residuals(rewards, values, next_values, terminated | truncated, gamma)"),),
           "treats truncation as termination", "check_advantages"),
    Mutant("GAE decays by lambda instead of gamma * lambda", "gae",
           (("running = deltas[t] + gamma * lam * running", "running = deltas[t] + lam * running"),),
           "decays by lambda instead of gamma * lambda", "check_advantages"),
    Mutant("k-step bootstraps through terminal states", "kstep_advantages",
           (("            if terminated[u]:                  # a terminal state is worth 0: no bootstrap\n"
             "                break\n", ""),
            ("if truncated[u] or u == t + k - 1:", "if terminated[u] or truncated[u] or u == t + k - 1:")),
           "bootstraps through terminal states", "check_advantages"),
    Mutant("k-step never bootstraps on truncation", "kstep_advantages",
           (("if truncated[u] or u == t + k - 1:",
             "if truncated[u]:\n                break\n            if u == t + k - 1:"),),
           "treats truncation as termination", "check_advantages"),
    Mutant("k-step sums k + 1 rewards", "kstep_advantages",
           (("for u in range(t, min(t + k, T)):", "for u in range(t, min(t + k + 1, T)):"),
            ("u == t + k - 1:", "u == t + k:")),
           "It sums k + 1", "check_advantages"),
    # (f) collecting a batch
    Mutant("next_obs recorded after the reset", "collect_batch",
           (("        if terminated or truncated:\n            episode_returns.append(episode_return)\n"
             "            obs, _ = env.reset()\n",
             "        if terminated or truncated:\n            episode_returns.append(episode_return)\n"
             "            obs, _ = env.reset()\n            steps['next_obs'][-1] = obs\n"),),
           "record the final observation", "check_collect_batch"),
    Mutant("every reset seeded with the same seed", "collect_batch",
           (("            obs, _ = env.reset()\n", "            obs, _ = env.reset(seed=seed)\n"),),
           "seed only the first reset", "check_collect_batch"),
    Mutant("batch cut mid-episode not marked truncated", "collect_batch",
           (('("truncated", truncated or cut)', '("truncated", truncated)'),),
           "the last step of a batch must end", "check_collect_batch"),
    Mutant("terminated and truncated merged into one flag", "collect_batch",
           (('("terminated", terminated)', '("terminated", terminated or truncated)'),),
           "keep the two flags apart", "check_collect_batch"),
    Mutant("timesteps not reset at episode ends", "collect_batch",
           (("            t, episode_return = 0, 0.0\n", "            episode_return = 0.0\n            t += 1\n"),),
           "restarts at 0 with each new one", "check_collect_batch"),
    # (g) the algorithm
    Mutant("policy ascends the loss (update with the wrong sign)", "vpg",
           (("loss = pg_loss(logp,", "loss = -pg_loss(logp,"),),
           "the mean return of the last two batches", "check_vpg"),
    Mutant("policy optimizer never steps", "vpg",
           (("            pi_optimizer.step()\n", ""),),
           "the mean return of the last two batches", "check_vpg"),
    Mutant("history counts iterations, not environment steps", "vpg",
           (('for key, item in (("steps", steps),', 'for key, item in (("steps", iteration),'),),
           "it should count environment steps", "check_vpg"),
]

# Graded cell -> answer cells of other exercises its checks run. tests/test_grading.py packs
# mutants of independent exercises into one graded notebook; these never share one.
DEPENDS = {
    "check_vpg": ("collect_batch", "td_residuals", "gae", "pg_loss"),
}
