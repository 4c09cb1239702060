"""Correct alternative solutions for lab 03, each as an edit of the reference solution cell.

See ``tests/alternatives/__init__.py`` for what an :class:`Alternative` holds and how the tests
use it. Most alternatives replace the whole body between ``### BEGIN SOLUTION`` and
``### END SOLUTION`` (the reference bodies are in ``_REFERENCE``); those of ``vpg`` edit a few
lines of the training loop.
"""

from __future__ import annotations

import os

from tests.alternatives import Alternative, reference_bodies

# The reference's own text of each answer cell, which the alternatives replace.
_BODIES = reference_bodies("lab03_policy_gradients")

_REFERENCE = {cell: blocks[0] for cell, blocks in _BODIES.items()}


def _rewrite(name: str, cell: str, body: str) -> Alternative:
    """An alternative that replaces the whole solution body of ``cell`` with ``body``."""
    return Alternative(name, cell, ((_REFERENCE[cell], body),))


# ---------------------------------------------------------------------------------------------
# (a) the score of a trajectory, and REINFORCE
# ---------------------------------------------------------------------------------------------

TRAJECTORY_SCORE = [
    _rewrite("score by a Python loop over the steps, softmax by hand", "trajectory_score", """\
    n_states, n_actions = logits.shape
    score = np.zeros((n_states, n_actions))
    for s, a in zip(states, actions):
        z = np.exp(logits[s] - logits[s].max())
        score[s] -= z / z.sum()
        score[s, a] += 1.0
    return score
"""),
    _rewrite("score by torch autograd of sum_t log pi(a_t|s_t)", "trajectory_score", """\
    theta = torch.tensor(logits, dtype=torch.float64, requires_grad=True)
    log_pi = torch.log_softmax(theta, dim=1)
    log_pi[torch.as_tensor(states), torch.as_tensor(actions)].sum().backward()
    return theta.grad.numpy()
"""),
    _rewrite("score from visit counts, N(s, a) - N(s) pi(.|s)", "trajectory_score", """\
    n_states, n_actions = logits.shape
    pairs = np.bincount(states * n_actions + actions, minlength=n_states * n_actions)
    visits = np.bincount(states, minlength=n_states)
    return pairs.reshape(n_states, n_actions) - visits[:, None] * softmax_policy(logits)
"""),
    _rewrite("score in float32 throughout", "trajectory_score", """\
    theta = logits.astype(np.float32)
    z = np.exp(theta - theta.max(axis=1, keepdims=True))
    pi = z / z.sum(axis=1, keepdims=True)
    score = np.zeros(theta.shape, dtype=np.float32)
    for s, a in zip(states, actions):
        score[s] -= pi[s]
        score[s, a] += 1
    return score
"""),
]

TABULAR_PG_ESTIMATE = [
    _rewrite("estimate by a loop over the steps, episodes counted from the flags",
             "tabular_pg_estimate", """\
    pi = softmax_policy(logits)
    grad = np.zeros_like(logits)
    n_episodes = 0
    for t in range(len(batch)):
        s, a = int(batch.obs[t]), int(batch.actions[t])
        step_score = -pi[s]
        step_score[a] += 1.0
        grad[s] += weights[t] * step_score
        if batch.terminated[t] or batch.truncated[t]:
            n_episodes += 1
    return grad / n_episodes
"""),
    _rewrite("estimate by torch autograd of the weighted log-likelihood", "tabular_pg_estimate",
             """\
    theta = torch.tensor(logits, requires_grad=True)
    log_pi = torch.log_softmax(theta, dim=1)
    obs = torch.as_tensor(np.asarray(batch.obs))
    acts = torch.as_tensor(np.asarray(batch.actions))
    surrogate = (log_pi[obs, acts] * torch.as_tensor(weights)).sum() / batch.n_episodes
    surrogate.backward()
    return theta.grad.numpy()
"""),
    _rewrite("estimate from weighted visit counts (np.bincount)", "tabular_pg_estimate", """\
    n_states, n_actions = logits.shape
    states, actions = np.asarray(batch.obs), np.asarray(batch.actions)
    pairs = np.bincount(states * n_actions + actions, weights=weights,
                        minlength=n_states * n_actions).reshape(n_states, n_actions)
    visits = np.bincount(states, weights=weights, minlength=n_states)
    return (pairs - visits[:, None] * softmax_policy(logits)) / batch.n_episodes
"""),
    _rewrite("estimate per episode, then the mean over episodes", "tabular_pg_estimate", """\
    pi = softmax_policy(logits)
    n_actions = logits.shape[1]
    obs, acts = np.asarray(batch.obs), np.asarray(batch.actions)
    ends = np.flatnonzero(np.asarray(batch.terminated) | np.asarray(batch.truncated))
    per_episode, start = [], 0
    for end in ends:
        s, a, w = obs[start:end + 1], acts[start:end + 1], weights[start:end + 1]
        g = np.zeros_like(logits)
        np.add.at(g, s, (np.eye(n_actions)[a] - pi[s]) * w[:, None])
        per_episode.append(g)
        start = end + 1
    return np.mean(per_episode, axis=0)
"""),
]

# ---------------------------------------------------------------------------------------------
# (b) returns
# ---------------------------------------------------------------------------------------------

TOTAL_RETURN = [
    _rewrite("total return by a forward loop, filling each episode when it ends",
             "total_return", """\
    out = np.zeros(len(rewards))
    start, running = 0, 0.0
    for t, r in enumerate(rewards):
        running += r
        if terminated[t] or truncated[t]:
            out[start:t + 1] = running
            start, running = t + 1, 0.0
    return out
"""),
    _rewrite("total return by np.add.reduceat, repeated by episode lengths", "total_return",
             """\
    ends = np.flatnonzero(terminated | truncated)
    starts = np.r_[0, ends[:-1] + 1]
    totals = np.add.reduceat(rewards, starts)
    return np.repeat(totals, ends - starts + 1)
"""),
    _rewrite("total return as the undiscounted reward-to-go at the episode's first step",
             "total_return", """\
    rtg = reward_to_go(rewards, terminated, truncated, gamma=1.0)
    starts = np.r_[True, (terminated | truncated)[:-1]]
    first = np.maximum.accumulate(np.where(starts, np.arange(len(rewards)), 0))
    return rtg[first]
"""),
]

REWARD_TO_GO = [
    _rewrite("reward-to-go by a discount matrix per episode", "reward_to_go", """\
    ends = np.flatnonzero(terminated | truncated)
    returns = np.zeros(len(rewards))
    start = 0
    for end in ends:
        n = end + 1 - start
        lag = np.arange(n)[None, :] - np.arange(n)[:, None]        # t' - t
        discounts = np.where(lag >= 0, gamma ** np.maximum(lag, 0), 0.0)
        returns[start:end + 1] = discounts @ rewards[start:end + 1]
        start = end + 1
    return returns
"""),
    _rewrite("reward-to-go by a forward double loop over t and t'", "reward_to_go", """\
    ends = terminated | truncated
    T = len(rewards)
    returns = np.zeros(T)
    for t in range(T):
        discount = 1.0
        for u in range(t, T):
            returns[t] += discount * rewards[u]
            if ends[u]:
                break
            discount *= gamma
    return returns
"""),
    _rewrite("reward-to-go by a backward pass with a (1 - done) mask", "reward_to_go", """\
    not_done = 1.0 - (terminated | truncated).astype(np.float64)
    returns = np.empty(len(rewards))
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gamma * not_done[t] * running
        returns[t] = running
    return returns
"""),
]

# ---------------------------------------------------------------------------------------------
# (c) the surrogate loss
# ---------------------------------------------------------------------------------------------

PG_LOSS = [
    _rewrite("loss by torch.dot with the detached advantages", "pg_loss", """\
    return -torch.dot(logp, advantages.detach()) / float(n_episodes)
"""),
    _rewrite("loss as the mean over steps, rescaled by T / N", "pg_loss", """\
    return -(logp * advantages.detach()).mean() * (len(logp) / n_episodes)
"""),
    _rewrite("advantages made constants through numpy", "pg_loss", """\
    weights = torch.as_tensor(advantages.detach().cpu().numpy(), dtype=logp.dtype)
    return -(weights * logp).sum() / n_episodes
"""),
    _rewrite("loss computed in float32", "pg_loss", """\
    return -(logp.float() * advantages.detach().float()).sum() / n_episodes
"""),
]

# ---------------------------------------------------------------------------------------------
# (d) baselines
# ---------------------------------------------------------------------------------------------

STATE_BASELINE = [
    _rewrite("state baseline by Python sums and counts per state", "state_baseline", """\
    sums, counts = [0.0] * n_states, [0] * n_states
    for s, g in zip(np.asarray(batch.obs).tolist(), returns.tolist()):
        sums[s] += g
        counts[s] += 1
    return np.array([sums[s] / counts[s] for s in np.asarray(batch.obs).tolist()])
"""),
    _rewrite("state baseline by least squares on one-hot state features", "state_baseline",
             """\
    states = np.asarray(batch.obs, dtype=int)
    features = np.eye(n_states)[states]                  # (T, n_states) indicators
    weights, *_ = np.linalg.lstsq(features, returns, rcond=None)
    return features @ weights
"""),
    _rewrite("state baseline by np.unique with return_inverse", "state_baseline", """\
    _, index = np.unique(np.asarray(batch.obs), return_inverse=True)
    index = index.ravel()
    means = np.bincount(index, weights=returns) / np.bincount(index)
    return means[index]
"""),
]

TIME_BASELINE = [
    _rewrite("time baseline by a boolean mask per distinct timestep", "time_baseline", """\
    timesteps = np.asarray(batch.timesteps)
    baseline = np.zeros(len(returns))
    for t in np.unique(timesteps):
        at_t = timesteps == t
        baseline[at_t] = returns[at_t].mean()
    return baseline
"""),
    _rewrite("time baseline by dicts of running sums and counts", "time_baseline", """\
    timesteps = np.asarray(batch.timesteps).tolist()
    sums, counts = {}, {}
    for t, g in zip(timesteps, returns.tolist()):
        sums[t] = sums.get(t, 0.0) + g
        counts[t] = counts.get(t, 0) + 1
    return np.array([sums[t] / counts[t] for t in timesteps])
"""),
    _rewrite("time baseline by torch scatter_add", "time_baseline", """\
    timesteps = torch.as_tensor(np.asarray(batch.timesteps), dtype=torch.long)
    targets = torch.as_tensor(returns)
    size = int(timesteps.max()) + 1
    sums = torch.zeros(size, dtype=torch.float64).scatter_add_(0, timesteps, targets)
    counts = torch.zeros(size, dtype=torch.float64).scatter_add_(
        0, timesteps, torch.ones_like(targets))
    return (sums / counts.clamp(min=1))[timesteps].numpy()
"""),
]

# ---------------------------------------------------------------------------------------------
# (e) td_residuals, kstep_advantages, gae
# ---------------------------------------------------------------------------------------------

OPTIMAL_BASELINE = [
    _rewrite("b* by Python loops over coordinates and episodes", "optimal_baseline", """\
    n, d = scores.shape
    baseline = np.zeros(d)
    for k in range(d):
        num = den = 0.0
        for i in range(n):
            num += scores[i, k] ** 2 * returns[i]
            den += scores[i, k] ** 2
        if den != 0.0:
            baseline[k] = num / den
    return baseline
"""),
    _rewrite("b* by einsum and a mask", "optimal_baseline", """\
    den = np.einsum("ik,ik->k", scores, scores)
    num = np.einsum("ik,ik,i->k", scores, scores, returns)
    visited = den > 0
    baseline = np.zeros_like(den)
    baseline[visited] = num[visited] / den[visited]
    return baseline
"""),
    _rewrite("b* as np.average with squared-score weights, column by column", "optimal_baseline",
             """\
    return np.array([np.average(returns, weights=column**2) if np.any(column) else 0.0
                     for column in scores.T])
"""),
    _rewrite("b* in torch", "optimal_baseline", """\
    s, r = torch.as_tensor(scores), torch.as_tensor(returns)
    den = (s * s).sum(0)
    num = (s * s * r[:, None]).sum(0)
    return torch.where(den > 0, num / torch.where(den > 0, den, 1.0), 0.0).numpy()
"""),
]

TD_RESIDUALS = [
    _rewrite("TD residuals by a Python loop over the steps", "td_residuals", """\
    deltas = np.empty(len(rewards))
    for t in range(len(rewards)):
        bootstrap = 0.0 if terminated[t] else gamma * next_values[t]
        deltas[t] = rewards[t] + bootstrap - values[t]
    return deltas
"""),
    _rewrite("TD residuals with a (1 - terminated) float mask", "td_residuals", """\
    not_terminal = 1.0 - terminated.astype(np.float64)
    return rewards + gamma * not_terminal * next_values - values
"""),
    _rewrite("TD residuals in torch, returned as numpy", "td_residuals", """\
    r, v, v_next = (torch.as_tensor(x) for x in (rewards, values, next_values))
    alive = ~torch.as_tensor(terminated)
    return (r + gamma * v_next * alive - v).numpy()
"""),
]

KSTEP_ADVANTAGES = [
    _rewrite("k-step by each step's episode end, then the sum from the definition",
             "kstep_advantages", """\
    T = len(rewards)
    ends = terminated | truncated
    last = np.zeros(T, dtype=int)          # the last step of each step's episode
    end = T - 1
    for t in reversed(range(T)):
        if ends[t]:
            end = t
        last[t] = end
    advantages = np.zeros(T)
    for t in range(T):
        u_end = min(t + k - 1, last[t])
        partial = sum(gamma ** (u - t) * rewards[u] for u in range(t, u_end + 1))
        if not terminated[u_end]:
            partial += gamma ** (u_end - t + 1) * next_values[u_end]
        advantages[t] = partial - values[t]
    return advantages
"""),
    _rewrite("k-step vectorized over t, one shifted slice per lag", "kstep_advantages", """\
    T = len(rewards)
    ends = terminated | truncated
    index = np.arange(T)
    advantages = -values.copy()
    alive = np.ones(T, dtype=bool)         # step t + l still belongs to step t's episode
    discount = 1.0
    for lag in range(min(k, T)):
        u = np.minimum(index + lag, T - 1)
        alive &= index + lag < T
        advantages[alive] += discount * rewards[u[alive]]
        stop = alive & (ends[u] | (lag == k - 1))          # the last reward summed
        boot = stop & ~terminated[u]
        advantages[boot] += discount * gamma * next_values[u[boot]]
        alive &= ~stop
        discount *= gamma
    return advantages
"""),
    _rewrite("k-step per episode, with np.dot on a window of rewards", "kstep_advantages", """\
    advantages = np.zeros(len(rewards))
    start = 0
    for end in np.flatnonzero(terminated | truncated):
        for t in range(start, end + 1):
            stop = min(t + k, end + 1)            # one past the last reward summed
            n = stop - t
            G = np.dot(gamma ** np.arange(n), rewards[t:stop])
            if not terminated[stop - 1]:
                G += gamma ** n * next_values[stop - 1]
            advantages[t] = G - values[t]
        start = end + 1
    return advantages
"""),
]

GAE = [
    _rewrite("GAE as the discounted sum of TD residuals, per episode", "gae", """\
    deltas = td_residuals(rewards, values, next_values, terminated, gamma)
    advantages = np.zeros(len(deltas))
    start = 0
    for end in np.flatnonzero(terminated | truncated):
        for t in range(start, end + 1):
            advantages[t] = np.dot((gamma * lam) ** np.arange(end + 1 - t), deltas[t:end + 1])
        start = end + 1
    return advantages
"""),
    _rewrite("GAE by a backward loop, TD residuals inline", "gae", """\
    values = np.asarray(values, dtype=np.float64)
    next_values = np.asarray(next_values, dtype=np.float64)
    advantages = np.zeros(len(rewards))
    last_gae = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        nonterminal = 0.0 if terminated[t] else 1.0
        delta = rewards[t] + gamma * nonterminal * next_values[t] - values[t]
        carry = 0.0 if (terminated[t] or truncated[t]) else last_gae
        last_gae = delta + gamma * lam * carry
        advantages[t] = last_gae
    return advantages
"""),
    _rewrite("GAE by a backward loop on torch tensors", "gae", """\
    deltas = torch.as_tensor(td_residuals(rewards, values, next_values, terminated, gamma))
    goes_on = ~torch.as_tensor(terminated | truncated)
    advantages = torch.zeros_like(deltas)
    running = torch.zeros((), dtype=deltas.dtype)
    for t in range(len(deltas) - 1, -1, -1):
        running = deltas[t] + gamma * lam * running * goes_on[t]
        advantages[t] = running
    return advantages.numpy()
"""),
]

# ---------------------------------------------------------------------------------------------
# (f) collect_batch
# ---------------------------------------------------------------------------------------------

COLLECT_BATCH = [
    _rewrite("collect into preallocated numpy arrays", "collect_batch", """\
    obs, _ = env.reset(seed=seed)
    obs_buf = np.zeros((n_steps, *np.shape(obs)))
    next_obs_buf = np.zeros((n_steps, *np.shape(obs)))
    rewards = np.zeros(n_steps)
    terminated = np.zeros(n_steps, dtype=bool)
    truncated = np.zeros(n_steps, dtype=bool)
    timesteps = np.zeros(n_steps, dtype=np.int64)
    actions, episode_returns = [], []
    t, episode_return = 0, 0.0
    for i in range(n_steps):
        action = policy.act(obs)
        next_obs, reward, term, trunc, _ = env.step(action)
        obs_buf[i], next_obs_buf[i], rewards[i] = obs, next_obs, reward
        terminated[i], truncated[i], timesteps[i] = term, trunc, t
        actions.append(action)
        episode_return += float(reward)
        if term or trunc:
            episode_returns.append(episode_return)
            obs, _ = env.reset()
            t, episode_return = 0, 0.0
        else:
            obs, t = next_obs, t + 1
    if not terminated[-1]:
        truncated[-1] = True          # the batch cut its last episode short
    return Batch(obs=obs_buf, actions=np.asarray(actions), rewards=rewards,
                 terminated=terminated, truncated=truncated, next_obs=next_obs_buf,
                 timesteps=timesteps,
                 episode_returns=np.asarray(episode_returns, dtype=np.float64))
"""),
    _rewrite("collect episode by episode, resetting at each episode's start", "collect_batch",
             """\
    names = ("obs", "actions", "rewards", "terminated", "truncated", "next_obs", "timesteps")
    fields = {name: [] for name in names}
    episode_returns = []
    first = True
    while len(fields["rewards"]) < n_steps:
        obs, _ = env.reset(seed=seed) if first else env.reset()
        first = False
        t, episode_return, done = 0, 0.0, False
        while not done and len(fields["rewards"]) < n_steps:
            action = policy.act(obs)
            next_obs, reward, term, trunc, _ = env.step(action)
            for name, value in zip(names, (obs, action, float(reward), bool(term), bool(trunc),
                                           next_obs, t)):
                fields[name].append(value)
            episode_return += float(reward)
            done = term or trunc
            obs, t = next_obs, t + 1
        if done:
            episode_returns.append(episode_return)
        else:
            fields["truncated"][-1] = True     # the batch ran out in the middle of an episode
    arrays = {name: np.asarray(values) for name, values in fields.items()}
    return Batch(**arrays, episode_returns=np.asarray(episode_returns, dtype=np.float64))
"""),
    _rewrite("collect step records as tuples, transposed with zip", "collect_batch", """\
    records, episode_returns = [], []
    obs, _ = env.reset(seed=seed)
    t, episode_return = 0, 0.0
    for i in range(n_steps):
        action = policy.act(obs)
        next_obs, reward, term, trunc, _ = env.step(action)
        episode_return += float(reward)
        cut = i == n_steps - 1 and not term
        records.append((obs, action, float(reward), bool(term), bool(trunc or cut), next_obs, t))
        if term or trunc:
            episode_returns.append(episode_return)
            obs, t, episode_return = env.reset()[0], 0, 0.0
        else:
            obs, t = next_obs, t + 1
    obs_, actions, rewards, terminated, truncated, next_obs_, timesteps = (
        np.asarray(column) for column in zip(*records))
    return Batch(obs=obs_, actions=actions, rewards=rewards.astype(np.float64),
                 terminated=terminated, truncated=truncated, next_obs=next_obs_,
                 timesteps=timesteps.astype(np.int64),
                 episode_returns=np.asarray(episode_returns, dtype=np.float64))
"""),
    _rewrite("lab 01's flags: a step that terminated is never also marked truncated",
             "collect_batch", """\
    keys = ("obs", "actions", "rewards", "terminated", "truncated", "next_obs", "timesteps")
    out = {key: [] for key in keys}
    episode_returns = []
    obs, _ = env.reset(seed=seed)
    t, total = 0, 0.0
    for i in range(n_steps):
        action = policy.act(obs)
        next_obs, reward, term, trunc, _ = env.step(action)
        total += float(reward)
        ended = term or trunc
        # A termination stays a termination, even on the step the time limit ends.
        cut = (trunc or i == n_steps - 1) and not term
        for key, value in zip(keys, (obs, action, float(reward), bool(term), bool(cut),
                                     next_obs, t)):
            out[key].append(value)
        if ended:
            episode_returns.append(total)
            obs, _ = env.reset()
            t, total = 0, 0.0
        else:
            obs, t = next_obs, t + 1
    return Batch(**{key: np.asarray(value) for key, value in out.items()},
                 episode_returns=np.asarray(episode_returns, dtype=np.float64))
"""),
]

# ---------------------------------------------------------------------------------------------
# (g) vpg: edits of the training loop
# ---------------------------------------------------------------------------------------------

_PG_STEP = """\
            # 3. One step on the surrogate: -grad L is the policy-gradient estimate.
            actions = torch.as_tensor(batch.actions)
            if not isinstance(env.action_space, gym.spaces.Discrete):
                actions = actions.float().reshape(len(batch), -1)
            logp = policy.distribution(obs).log_prob(actions)
            loss = pg_loss(logp, torch.as_tensor(advantages, dtype=torch.float32),
                           batch.n_episodes)
            pi_optimizer.zero_grad()
            loss.backward()
            pi_optimizer.step()
"""
_VALUE_FIT = """\
            # 4. Refit the baseline on the lambda-returns.
            targets = torch.as_tensor(advantages + values, dtype=torch.float32)
            value_loss = fit_value(value, vf_optimizer, obs, targets, vf_iters)
"""

VPG = [
    Alternative("advantages normalized to zero mean and unit std for the policy step", "vpg", (
        ("            loss = pg_loss(logp, torch.as_tensor(advantages, dtype=torch.float32),",
         "            normalized = (advantages - advantages.mean()) / (advantages.std() + 1e-8)\n"
         "            loss = pg_loss(logp, torch.as_tensor(normalized, dtype=torch.float32),"),
    )),
    Alternative("value fitted on the discounted rewards-to-go (Monte Carlo targets)", "vpg", (
        ("            targets = torch.as_tensor(advantages + values, dtype=torch.float32)",
         "            rtg = reward_to_go(batch.rewards, batch.terminated, batch.truncated,\n"
         "                               gamma)\n"
         "            targets = torch.as_tensor(rtg, dtype=torch.float32)"),
    )),
    Alternative("value refit first, advantages recomputed with the refitted V", "vpg", (
        (_PG_STEP + _VALUE_FIT, _VALUE_FIT + """\
            with torch.no_grad():
                values = value(obs).squeeze(-1).double().numpy()
                next_values = value(next_obs).squeeze(-1).double().numpy()
            advantages = gae(batch.rewards, values, next_values, batch.terminated,
                             batch.truncated, gamma, lam)
""" + _PG_STEP),
    )),
    Alternative("a for loop over ceil(total_steps / steps_per_batch) iterations", "vpg", (
        ("    steps, iteration = 0, 0\n", "    steps = 0\n"
         "    n_iterations = -(-total_steps // steps_per_batch)\n"),
        ("        while steps < total_steps:\n",
         "        for iteration in range(n_iterations):\n"),
        ("            iteration += 1\n", ""),
    )),
]

ALTERNATIVES = (TRAJECTORY_SCORE + TABULAR_PG_ESTIMATE + TOTAL_RETURN + REWARD_TO_GO + PG_LOSS
                + STATE_BASELINE + TIME_BASELINE + OPTIMAL_BASELINE + TD_RESIDUALS
                + KSTEP_ADVANTAGES + GAE + COLLECT_BATCH + VPG)

# ---------------------------------------------------------------------------------------------
# Correct solutions that the checks reject: not run by the tests (see the comment of each)
# ---------------------------------------------------------------------------------------------

# Each is the reference algorithm carried out in float32, so its answers differ from the
# float64 definitions by float32 rounding (about 1e-7 on partial sums of order 1). The checks
# compare with np.allclose's tolerances atol=1e-8, rtol=1e-6 (toolkit.close), which float32
# cannot meet where a result is small next to the terms summed into it, e.g. -0.0447 out of
# rewards of order 1. trajectory_score and pg_loss in float32 pass (atol=1e-6, rtol=1e-5 for
# the score; for the loss, rel_tol=1e-6 on sums that happen not to cancel in the checks' data).
# Correct answers a check used to reject (the comments quote the old message); the checks
# were fixed, and these keep them fixed.
FLOAT32 = [
    # lab03.reward_to_go (hidden), seed 0: "reward_to_go(rewards, terminated, truncated,
    # gamma=0.99) on gamma = 0.99 [episodes: steps 0..8 (truncated), steps 9..15 (terminated);
    # rewards=[...]] is wrong at index (2,): got -0.044731, expected -0.0447309."
    # (visible, seed 1: "... on four episodes [...] is wrong at index (4,): got -0.0664401,
    # expected -0.06644.")
    _rewrite("reward-to-go in float32", "reward_to_go", """\
    ends = terminated | truncated
    returns = np.zeros(len(rewards), dtype=np.float32)
    running = np.float32(0.0)
    for t in reversed(range(len(rewards))):
        if ends[t]:
            running = np.float32(0.0)
        running = np.float32(rewards[t]) + np.float32(gamma) * running
        returns[t] = running
    return returns
"""),
    # Passes lab03.td_residuals itself, but the reference gae built on it fails lab03.gae,
    # seed 0: "gae(rewards, values, next_values, terminated, truncated, gamma=0.95, lam=1.0)
    # [episodes: steps 0..3 (terminated), steps 4..4 (terminated), steps 5..7 (terminated)] is
    # wrong at index (0,): got -0.0814085, expected -0.0814086."
    _rewrite("TD residuals in float32", "td_residuals", """\
    r, v, v_next = (x.astype(np.float32) for x in (rewards, values, next_values))
    return r + np.float32(gamma) * np.where(terminated, np.float32(0), v_next) - v
"""),
    # lab03.gae, seed 0: "gae(rewards, values, next_values, terminated, truncated, gamma=0.95,
    # lam=1.0) [episodes: steps 0..3 (terminated), steps 4..4 (terminated), steps 5..7
    # (terminated)] is wrong at index (0,): got -0.0814087, expected -0.0814086." (hidden,
    # seed 0: "gae(..., gamma=1.0, lam=1.0) [...] is wrong at index (0,): got -0.0480001,
    # expected -0.048.")
    _rewrite("GAE in float32", "gae", """\
    deltas = td_residuals(rewards, values, next_values, terminated, gamma).astype(np.float32)
    ends = terminated | truncated
    advantages = np.zeros(len(deltas), dtype=np.float32)
    running = np.float32(0.0)
    decay = np.float32(gamma * lam)
    for t in reversed(range(len(deltas))):
        if ends[t]:
            running = np.float32(0.0)
        running = deltas[t] + decay * running
        advantages[t] = running
    return advantages
"""),
]

# Every alternative of a cell that vpg calls also trains a policy twice (the visible and the
# hidden vpg check, CartPole and InvertedPendulum), about a minute on a busy machine. The suite
# runs two of each (three of vpg) and leaves these out; RLCOURSE_ALL_ALTERNATIVES=1 runs them.
SLOW_LEFT_OUT = {
    "loss by torch.dot with the detached advantages",
    "loss as the mean over steps, rescaled by T / N",
    "TD residuals with a (1 - terminated) float mask",
    "TD residuals in torch, returned as numpy",
    "GAE as the discounted sum of TD residuals, per episode",
    "GAE by a backward loop on torch tensors",
    "collect step records as tuples, transposed with zip",
    "a for loop over ceil(total_steps / steps_per_batch) iterations",
}
ALTERNATIVES = [a for a in (*ALTERNATIVES, *FLOAT32)
                if os.environ.get("RLCOURSE_ALL_ALTERNATIVES") or a.name not in SLOW_LEFT_OUT]
