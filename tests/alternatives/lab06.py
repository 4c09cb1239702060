"""Correct solutions of lab 06 written differently from the reference, each an edit of one cell.

See ``tests/alternatives/__init__.py`` for what an :class:`Alternative` holds and how
``tests/test_alternatives.py`` runs it. The loop alternatives replace the whole body of the
reference (``_Q_LEARNING_BODY``, ``_SARSA_BODY``) by another loop.
"""

from __future__ import annotations

from tests.alternatives import Alternative, reference_bodies

# The reference's own text of each answer cell, which the alternatives replace.
_BODIES = reference_bodies("lab06_sampled_backups")

# The reference bodies, replaced whole by the loop alternatives.

_EPSILON_GREEDY_BODY = _BODIES["exploration"][0]

_BOLTZMANN_PROBS_BODY = """\
    logits = (q_values - q_values.max()) / temperature
    weights = np.exp(logits)
    return weights / weights.sum()
"""

_BOLTZMANN_BODY = _BODIES["exploration"][2]

_Q_LEARNING_UPDATE_BODY = _BODIES["updates"][0]

_SARSA_UPDATE_BODY = _BODIES["updates"][1]

_Q_LEARNING_BODY = _BODIES["q_learning"][0]

_SARSA_BODY = _BODIES["sarsa"][0]


ALTERNATIVES = [
    # (a) exploration: epsilon_greedy, boltzmann_probs, boltzmann
    Alternative(
        "ε-greedy explores with rng.choice(n) instead of rng.integers",
        "exploration",
        ((_EPSILON_GREEDY_BODY, """\
    n_actions = len(q_values)
    if rng.random() < epsilon:
        return int(rng.choice(n_actions))
    return int(np.argmax(q_values))
"""),)),
    Alternative(
        "ε-greedy reuses the one uniform draw u < ε as the random action, int(n * u / ε)",
        "exploration",
        ((_EPSILON_GREEDY_BODY, """\
    u = rng.random()
    n_actions = q_values.shape[0]
    if u < epsilon:
        # Given u < epsilon, u / epsilon is uniform on [0, 1).
        return min(int(n_actions * u / epsilon), n_actions - 1)
    return int(np.argmax(q_values))
"""),)),
    Alternative(
        "ε-greedy builds the action probabilities and draws with rng.choice(n, p=probs)",
        "exploration",
        ((_EPSILON_GREEDY_BODY, """\
    n_actions = q_values.shape[0]
    probs = np.full(n_actions, epsilon / n_actions)
    probs[np.argmax(q_values)] += 1.0 - epsilon
    return int(rng.choice(n_actions, p=probs))
"""),)),
    Alternative(
        "ε-greedy always draws both the coin and a random action; plain-Python argmax",
        "exploration",
        ((_EPSILON_GREEDY_BODY, """\
    values = q_values.tolist()
    greedy = values.index(max(values))
    explore = rng.random() < epsilon
    random_action = int(rng.integers(0, len(values)))
    return random_action if explore else greedy
"""),)),
    Alternative(
        "softmax through a hand-written log-sum-exp, exp(z - logsumexp(z))",
        "exploration",
        ((_BOLTZMANN_PROBS_BODY, """\
    z = q_values / temperature
    m = np.max(z)
    log_normalizer = m + np.log(np.sum(np.exp(z - m)))
    return np.exp(z - log_normalizer)
"""),)),
    Alternative(
        "softmax in plain Python with math.exp over a list",
        "exploration",
        ((_BOLTZMANN_PROBS_BODY, """\
    import math

    best = max(q_values.tolist())
    weights = [math.exp((v - best) / temperature) for v in q_values.tolist()]
    total = sum(weights)
    return np.array([w / total for w in weights])
"""),)),
    Alternative(
        "Boltzmann sampling by inverse CDF: searchsorted of rng.random() in the cumsum",
        "exploration",
        ((_BOLTZMANN_BODY, """\
    probs = boltzmann_probs(q_values, temperature)
    cdf = np.cumsum(probs)
    u = rng.random()
    index = int(np.searchsorted(cdf, u, side="right"))
    return min(index, probs.shape[0] - 1)
"""),)),
    Alternative(
        "Boltzmann sampling by the Gumbel-max trick, argmax(logits + rng.gumbel)",
        "exploration",
        ((_BOLTZMANN_BODY, """\
    q = np.asarray(q_values, dtype=np.float64)
    logits = (q - q.max()) / temperature
    return int(np.argmax(logits + rng.gumbel(size=q.shape[0])))
"""),)),
    Alternative(
        "Boltzmann sampling by a plain loop accumulating probabilities until they pass u",
        "exploration",
        ((_BOLTZMANN_BODY, """\
    probs = boltzmann_probs(q_values, temperature)
    u = rng.random()
    cumulative = 0.0
    for a, p in enumerate(probs):
        cumulative += p
        if u < cumulative:
            return a
    return len(probs) - 1
"""),)),
    # (b) one-sample backups
    Alternative(
        "plain Python: if/else on terminated, builtin max, explicit old value",
        "updates",
        ((_Q_LEARNING_UPDATE_BODY, """\
    old = float(q[obs, action])
    if terminated:
        td_target = float(reward)
    else:
        td_target = reward + gamma * float(max(q[next_obs]))
    td_error = td_target - old
    q[obs, action] = old + alpha * td_error
    return td_error
"""), (_SARSA_UPDATE_BODY, """\
    old = float(q[obs, action])
    if terminated:
        td_target = float(reward)
    else:
        td_target = reward + gamma * float(q[next_obs, next_action])
    td_error = td_target - old
    q[obs, action] = old + alpha * td_error
    return td_error
"""))),
    Alternative(
        "convex combination (1 - alpha) Q + alpha target, chained q[obs][action] indexing",
        "updates",
        ((_Q_LEARNING_UPDATE_BODY, """\
    bootstrap = 0.0 if terminated else q[next_obs].max()
    td_target = reward + gamma * bootstrap
    td_error = td_target - q[obs][action]
    q[obs][action] = (1 - alpha) * q[obs][action] + alpha * td_target
    return float(td_error)
"""), (_SARSA_UPDATE_BODY, """\
    bootstrap = 0.0 if terminated else q[next_obs][next_action]
    td_target = reward + gamma * bootstrap
    td_error = td_target - q[obs][action]
    q[obs][action] = (1 - alpha) * q[obs][action] + alpha * td_target
    return float(td_error)
"""))),
    Alternative(
        "both updates through one shared helper taking the bootstrap value",
        "updates",
        (("def q_learning_update(", """\
def _td_backup(q, obs, action, reward, bootstrap, terminated, alpha, gamma):
    target = reward + (0.0 if terminated else gamma * bootstrap)
    delta = target - q[obs, action]
    q[obs, action] = q[obs, action] + alpha * delta
    return float(delta)


def q_learning_update("""),
         (_Q_LEARNING_UPDATE_BODY, """\
    return _td_backup(q, obs, action, reward, q[next_obs].max(), terminated, alpha, gamma)
"""),
         (_SARSA_UPDATE_BODY, """\
    return _td_backup(q, obs, action, reward, q[next_obs, next_action], terminated, alpha,
                      gamma)
"""))),
    # (c) the Q-learning loop
    Alternative(
        "a while loop over a step counter, alpha from int(visits), rewards summed as given",
        "q_learning",
        ((_Q_LEARNING_BODY, """\
    rng = np.random.default_rng(seed)
    q = np.zeros((n_states, n_actions))
    visits = np.zeros((n_states, n_actions), dtype=np.int64)
    returns, ends = [], []
    ret = 0.0
    obs, _ = env.reset(seed=seed)
    t = 0
    while t < n_steps:
        action = behaviour(q[obs], rng)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        t += 1
        visits[obs, action] += 1
        q_learning_update(q, obs, action, reward, next_obs, terminated,
                          step_size(int(visits[obs, action])), gamma)
        ret += reward
        if terminated or truncated:
            returns.append(ret)
            ends.append(t)
            ret = 0.0
            obs, _ = env.reset()
        else:
            obs = next_obs
    return TDResult(q, visits, np.array(returns, dtype=float), np.array(ends, dtype=int))
"""),)),
    Alternative(
        "an outer loop over episodes and an inner one over steps; the TD update inline",
        "q_learning",
        ((_Q_LEARNING_BODY, """\
    rng = np.random.default_rng(seed)
    q = np.zeros((n_states, n_actions))
    visits = np.zeros_like(q, dtype=np.int64)
    episode_returns, episode_ends = [], []
    steps = 0
    reset_seed = seed
    while steps < n_steps:
        obs, _ = env.reset(seed=reset_seed)
        reset_seed = None
        rewards = []
        done = False
        while not done and steps < n_steps:
            action = behaviour(q[obs], rng)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            steps += 1
            rewards.append(float(reward))
            visits[obs, action] += 1
            alpha = step_size(visits[obs, action])
            target = reward if terminated else reward + gamma * q[next_obs].max()
            q[obs, action] += alpha * (target - q[obs, action])
            done = terminated or truncated
            obs = next_obs
        if done:
            episode_returns.append(sum(rewards))
            episode_ends.append(steps)
    return TDResult(q=q, visits=visits, episode_returns=np.array(episode_returns),
                    episode_ends=np.array(episode_ends, dtype=np.int64))
"""),)),
    Alternative(
        "a reward log per step; episode returns from differences of its cumulative sum",
        "q_learning",
        ((_Q_LEARNING_BODY, """\
    rng = np.random.default_rng(seed)
    q = np.zeros((n_states, n_actions))
    visits = np.zeros((n_states, n_actions), dtype=np.int64)
    rewards = np.zeros(n_steps)
    ends = []
    obs, _ = env.reset(seed=seed)
    for t in range(n_steps):
        action = behaviour(q[obs], rng)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rewards[t] = reward
        visits[obs, action] += 1
        q_learning_update(q, obs, action, reward, next_obs, terminated,
                          step_size(visits[obs, action]), gamma)
        obs = next_obs
        if terminated or truncated:
            ends.append(t + 1)
            obs, _ = env.reset()
    ends = np.array(ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    cumulative = np.concatenate([[0.0], np.cumsum(rewards)])
    return TDResult(q=q, visits=visits, episode_returns=cumulative[ends] - cumulative[starts],
                    episode_ends=ends)
"""),)),
    # (d) the SARSA loop
    Alternative(
        "a while loop with the TD update inline, the bootstrap masked by (not terminated)",
        "sarsa",
        ((_SARSA_BODY, """\
    rng = np.random.default_rng(seed)
    q = np.zeros((n_states, n_actions))
    visits = np.zeros((n_states, n_actions), dtype=np.int64)
    returns, ends = [], []
    ret = 0.0
    obs, _ = env.reset(seed=seed)
    action = policy(q[obs], rng)
    t = 0
    while t < n_steps:
        next_obs, reward, terminated, truncated, _ = env.step(action)
        t += 1
        next_action = policy(q[next_obs], rng)
        visits[obs, action] += 1
        alpha = step_size(visits[obs, action])
        target = reward + (not terminated) * gamma * q[next_obs, next_action]
        q[obs, action] += alpha * (target - q[obs, action])
        ret += reward
        if terminated or truncated:
            returns.append(ret)
            ends.append(t)
            ret = 0.0
            obs, _ = env.reset()
            action = policy(q[obs], rng)
        else:
            obs, action = next_obs, next_action
    return TDResult(q, visits, np.array(returns, dtype=float), np.array(ends, dtype=int))
"""),)),
    Alternative(
        "an outer loop over episodes, an inner while True that breaks at the end or budget",
        "sarsa",
        ((_SARSA_BODY, """\
    rng = np.random.default_rng(seed)
    q = np.zeros((n_states, n_actions))
    visits = np.zeros((n_states, n_actions), dtype=np.int64)
    episode_returns, episode_ends = [], []
    t = 0
    first = True
    while t < n_steps:
        obs, _ = env.reset(seed=seed) if first else env.reset()
        first = False
        action = policy(q[obs], rng)
        total = 0.0
        while True:
            next_obs, reward, terminated, truncated, _ = env.step(action)
            t += 1
            next_action = policy(q[next_obs], rng)
            visits[obs, action] += 1
            sarsa_update(q, obs, action, reward, next_obs, next_action, terminated,
                         step_size(visits[obs, action]), gamma)
            total += float(reward)
            if terminated or truncated:
                episode_returns.append(total)
                episode_ends.append(t)
                break
            if t == n_steps:
                break
            obs, action = next_obs, next_action
    return TDResult(q=q, visits=visits, episode_returns=np.array(episode_returns),
                    episode_ends=np.array(episode_ends, dtype=np.int64))
"""),)),
    Alternative(
        "visits counted in a collections.Counter; returns as a running total minus its start",
        "sarsa",
        ((_SARSA_BODY, """\
    from collections import Counter

    rng = np.random.default_rng(seed)
    q = np.zeros((n_states, n_actions))
    counts = Counter()
    episode_returns, episode_ends = [], []
    total_reward = 0.0
    start_total = 0.0
    obs, _ = env.reset(seed=seed)
    action = policy(q[obs], rng)
    for t in range(1, n_steps + 1):
        next_obs, reward, terminated, truncated, _ = env.step(action)
        next_action = policy(q[next_obs], rng)
        counts[obs, action] += 1
        sarsa_update(q, obs, action, reward, next_obs, next_action, terminated,
                     step_size(counts[obs, action]), gamma)
        total_reward += reward
        if terminated or truncated:
            episode_returns.append(total_reward - start_total)
            episode_ends.append(t)
            start_total = total_reward
            obs, _ = env.reset()
            action = policy(q[obs], rng)
        else:
            obs, action = next_obs, next_action
    visits = np.zeros((n_states, n_actions), dtype=np.int64)
    for (s, a), n in counts.items():
        visits[s, a] = n
    return TDResult(q=q, visits=visits, episode_returns=np.array(episode_returns),
                    episode_ends=np.array(episode_ends, dtype=np.int64))
"""),)),
]

# Correct answers a check used to reject (the comments quote the old message); the checks
# were fixed, and these keep them fixed.
ALTERNATIVES += [
    # check_sarsa (visible) and the hidden check_sarsa both reject it, in check_policy_calls:
    #   "sarsa(env, n_steps=1500, gamma=0.9, step_size=1/n**0.6, policy=epsilon_greedy(0.5),
    #   seed=6) on FrozenLake-v1 (max_episode_steps=4, a reward for each state): step 57 was
    #   truncated and policy was not called before the reset. SARSA still needs a' =
    #   policy(q[next_obs], rng) there: a time limit is not an ending, so the target bootstraps
    #   from Q(s', a')"
    # Step 57 is both terminated (a hole, reached on the 4th step) and truncated (the time
    # limit), as gymnasium's TimeLimit reports it. With terminated the target is r alone and
    # no a' is needed; the check should ask for a' only when truncated and not terminated
    # (``previous.truncated and not previous.terminated``). The replay itself already ignores
    # a' there (the bootstrap is 0 when terminated).
    Alternative(
        "a while loop with the update inline; a' drawn only when the step did not terminate",
        "sarsa",
        ((_SARSA_BODY, """\
    rng = np.random.default_rng(seed)
    q = np.zeros((n_states, n_actions))
    visits = np.zeros((n_states, n_actions), dtype=np.int64)
    returns, ends = [], []
    ret = 0.0
    obs, _ = env.reset(seed=seed)
    action = policy(q[obs], rng)
    t = 0
    while t < n_steps:
        next_obs, reward, terminated, truncated, _ = env.step(action)
        t += 1
        visits[obs, action] += 1
        alpha = step_size(visits[obs, action])
        if terminated:
            # A terminal state has no future: no a' is needed.
            q[obs, action] += alpha * (reward - q[obs, action])
            next_action = None
        else:
            next_action = policy(q[next_obs], rng)
            target = reward + gamma * q[next_obs, next_action]
            q[obs, action] += alpha * (target - q[obs, action])
        ret += reward
        if terminated or truncated:
            returns.append(ret)
            ends.append(t)
            ret = 0.0
            obs, _ = env.reset()
            action = policy(q[obs], rng)
        else:
            obs, action = next_obs, next_action
    return TDResult(q, visits, np.array(returns, dtype=float), np.array(ends, dtype=int))
"""),)),
    # A float32 Q-table (int32 visits). _result_fields accepts any floating dtype for q, and
    # the docstrings ask only for a "float Q-table", but the replay compares with rtol=1e-7,
    # atol=1e-9, below float32's resolution (about 6e-8 relative), so check_replay rejects
    # it with messages whose two tables print identically:
    #   q_learning: "... before step 2 the agent was in state 0, but behaviour was shown
    #   [ 0.   ,  0.   ,  0.   , -0.105] instead of q[0] = [ 0.   ,  0.   ,  0.   , -0.105].
    #   After each step continue from next_obs (obs = next_obs), and pass q[obs] as it is now"
    #   sarsa: "... q[0, 2] is -4.77033, but replaying the transitions your loop made with
    #   Q(s, a) += alpha * (...) gives -4.77033 (pair (0, 2), first updated at step 52). ..."
    # Either the checks should compare float32 tables with a float32 tolerance (or replay in
    # the student's dtype), or the contract should say float64 and the dtype check say so.
    Alternative(
        "float32 Q-table and int32 visit counts",
        "q_learning",
        (("    q = np.zeros((n_states, n_actions))\n",
          "    q = np.zeros((n_states, n_actions), dtype=np.float32)\n"),
         ("visits = np.zeros((n_states, n_actions), dtype=np.int64)",
          "visits = np.zeros((n_states, n_actions), dtype=np.int32)"))),
    # The same float32 table in SARSA, rejected by check_replay the same way (above).
    Alternative(
        "float32 Q-table and int32 visit counts",
        "sarsa",
        (("    q = np.zeros((n_states, n_actions))\n",
          "    q = np.zeros((n_states, n_actions), dtype=np.float32)\n"),
         ("visits = np.zeros((n_states, n_actions), dtype=np.int64)",
          "visits = np.zeros((n_states, n_actions), dtype=np.int32)"))),
]
