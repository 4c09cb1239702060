"""Correct solutions of lab 01 written differently from the reference, each as edits of the
reference solution cell.

See ``tests/alternatives/__init__.py`` for what an :class:`Alternative` holds and
``tests/test_alternatives.py`` for how they are graded.
"""

from __future__ import annotations

from tests.alternatives import Alternative, reference_bodies

# The reference's own text of each answer cell, which the alternatives replace.
_BODIES = reference_bodies("lab01_mdps")

__all__ = ["ALTERNATIVES", "Alternative"]


# ---------------------------------------------------------------------------------------------
# The reference bodies that some alternatives replace whole, copied from the solution notebook.
# ---------------------------------------------------------------------------------------------

_ROLLOUT_BODY = _BODIES["rollout"][0]

_ESTIMATE_BODY = _BODIES["estimate_return"][0]

_CEM_BODY = _BODIES["cem"][0]

# The distributions cell has one solution block per method; these are their reference bodies.
_CAT_INIT = _BODIES["distributions"][0]
_CAT_SAMPLE = _BODIES["distributions"][1]
_CAT_LOG_PROB = _BODIES["distributions"][2]
_CAT_ENTROPY = _BODIES["distributions"][3]
_GAUSS_SAMPLE = _BODIES["distributions"][4]
_GAUSS_LOG_PROB = _BODIES["distributions"][5]
_GAUSS_ENTROPY = _BODIES["distributions"][6]


ALTERNATIVES = [
    # -----------------------------------------------------------------------------------------
    # (a) rollout
    # -----------------------------------------------------------------------------------------
    Alternative(
        "a while loop with a step counter, the return summed in a Python loop",
        "rollout",
        ((_ROLLOUT_BODY, """\
    obs, _ = env.reset(seed=seed)
    observations = [obs]
    actions = []
    rewards = []
    terminated_flags = []
    truncated_flags = []
    steps = 0
    done = False
    while not done:
        action = policy(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        steps += 1
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        if terminated:
            truncated = False  # a terminal state is not a cut-off, even at the time limit
        elif steps >= max_steps:
            truncated = True
        terminated_flags.append(bool(terminated))
        truncated_flags.append(bool(truncated))
        done = terminated or truncated
    total = 0.0
    for r in rewards:
        total += r
    return Trajectory(obs=np.array(observations), actions=np.array(actions),
                      rewards=np.array(rewards), terminated=np.array(terminated_flags),
                      truncated=np.array(truncated_flags), total_reward=total)
"""),),
    ),
    Alternative(
        "steps kept as (obs, action, reward) tuples, unzipped and stacked; flags set after",
        "rollout",
        ((_ROLLOUT_BODY, """\
    obs, _ = env.reset(seed=seed)
    steps = []
    ended_in_terminal_state = False
    for _ in range(max_steps):
        action = policy(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        steps.append((obs, action, reward))
        obs = next_obs
        if terminated or truncated:
            ended_in_terminal_state = bool(terminated)
            break
    seen, taken, gained = zip(*steps, strict=True)
    terminated = np.zeros(len(steps), dtype=bool)
    truncated = np.zeros(len(steps), dtype=bool)
    if ended_in_terminal_state:
        terminated[-1] = True
    else:
        truncated[-1] = True  # the env's time limit or max_steps cut the episode off
    rewards = np.array(gained, dtype=float)
    return Trajectory(obs=np.stack([*seen, obs]), actions=np.stack(taken), rewards=rewards,
                      terminated=terminated, truncated=truncated,
                      total_reward=float(rewards.sum()))
"""),),
    ),
    Alternative(
        "rewards stored as float32, total_reward summed from that array",
        "rollout",
        (("rewards=np.asarray(rewards, dtype=np.float64),",
          "rewards=np.asarray(rewards, dtype=np.float32),"),
         ("total_reward=float(np.sum(rewards)),",
          "total_reward=float(np.asarray(rewards, dtype=np.float32).sum()),")),
    ),
    # -----------------------------------------------------------------------------------------
    # (b) estimate_return
    # -----------------------------------------------------------------------------------------
    Alternative(
        "a plain loop, mean and sample variance summed by hand",
        "estimate_return",
        ((_ESTIMATE_BODY, """\
    import math

    returns = []
    for i in range(n_episodes):
        traj = rollout(env, policy, max_steps, seed + i)
        returns.append(traj.total_reward)
    mean = sum(returns) / n_episodes
    variance = sum((r - mean) ** 2 for r in returns) / (n_episodes - 1)
    return mean, math.sqrt(variance / n_episodes)
"""),),
    ),
    Alternative(
        "Welford's online mean and variance",
        "estimate_return",
        ((_ESTIMATE_BODY, """\
    count, mean, m2 = 0, 0.0, 0.0
    for i in range(n_episodes):
        x = rollout(env, policy, max_steps, seed + i).total_reward
        count += 1
        delta = x - mean
        mean += delta / count
        m2 += delta * (x - mean)
    return float(mean), float((m2 / (count - 1) / count) ** 0.5)
"""),),
    ),
    Alternative(
        "the statistics module: fmean and stdev",
        "estimate_return",
        ((_ESTIMATE_BODY, """\
    import statistics

    returns = [rollout(env, policy, max_steps, seed + i).total_reward for i in range(n_episodes)]
    return statistics.fmean(returns), statistics.stdev(returns) / n_episodes ** 0.5
"""),),
    ),
    Alternative(
        "a torch tensor of returns, Tensor.std (unbiased by default)",
        "estimate_return",
        ((_ESTIMATE_BODY, """\
    returns = torch.tensor([rollout(env, policy, max_steps, seed + i).total_reward
                            for i in range(n_episodes)], dtype=torch.float64)
    return returns.mean().item(), (returns.std() / n_episodes ** 0.5).item()
"""),),
    ),
    # -----------------------------------------------------------------------------------------
    # (c) Categorical and DiagGaussian
    # -----------------------------------------------------------------------------------------
    Alternative(
        "logsumexp by hand with a max shift, one-hot log_prob, Gumbel-max sampling, entropy "
        "from softmax; Gaussian by torch.normal, log-density from the variance",
        "distributions",
        ((_CAT_INIT, """\
        shift = logits.max(dim=-1, keepdim=True).values.detach()
        log_norm = shift + (logits - shift).exp().sum(dim=-1, keepdim=True).log()
        self.log_probs = logits - log_norm
"""),
         (_CAT_SAMPLE, """\
        logits = self.log_probs.detach()
        uniform = torch.rand(logits.shape, generator=generator, dtype=logits.dtype,
                             device=logits.device)
        gumbel = -torch.log(-torch.log(uniform))
        return (logits + gumbel).argmax(dim=-1)
"""),
         (_CAT_LOG_PROB, """\
        actions = torch.as_tensor(actions, dtype=torch.int64, device=self.log_probs.device)
        n_actions = self.log_probs.shape[-1]
        one_hot = torch.nn.functional.one_hot(actions, n_actions).to(self.log_probs.dtype)
        return (one_hot * self.log_probs).sum(dim=-1)
"""),
         (_CAT_ENTROPY, """\
        probs = torch.softmax(self.logits, dim=-1)
        return -(probs * self.log_probs).sum(dim=-1)
"""),
         (_GAUSS_SAMPLE, """\
        mean, std = torch.broadcast_tensors(self.mean.detach(), self.log_std.detach().exp())
        return torch.normal(mean, std, generator=generator)
"""),
         (_GAUSS_LOG_PROB, """\
        var = torch.exp(2 * self.log_std)
        log_2pi = float(np.log(2 * np.pi))
        per_dim = -((actions - self.mean) ** 2) / (2 * var) - self.log_std - 0.5 * log_2pi
        return per_dim.sum(dim=-1)
"""),
         (_GAUSS_ENTROPY, """\
        d = self.mean.shape[-1]
        log_std = torch.broadcast_to(self.log_std, self.mean.shape)
        return log_std.sum(dim=-1) + d * 0.5 * float(1 + np.log(2 * np.pi))
""")),
    ),
    Alternative(
        "log_softmax, take_along_dim, inverse-CDF sampling, entropy as logsumexp minus the "
        "expected logit; Gaussian noise by normal_, log-density as a scaled squared norm",
        "distributions",
        ((_CAT_INIT, """\
        self.log_probs = torch.log_softmax(logits, dim=-1)
"""),
         (_CAT_SAMPLE, """\
        probs = self.log_probs.detach().exp()
        cdf = probs.cumsum(dim=-1)
        u = torch.rand((*probs.shape[:-1], 1), generator=generator, dtype=probs.dtype,
                       device=probs.device)
        index = (u > cdf).sum(dim=-1)  # how many cumulative probabilities u is past
        return index.clamp(max=probs.shape[-1] - 1).to(torch.int64)
"""),
         (_CAT_LOG_PROB, """\
        index = torch.as_tensor(actions).long()
        picked = torch.take_along_dim(self.log_probs, index.unsqueeze(-1), dim=-1)
        return picked.squeeze(-1)
"""),
         (_CAT_ENTROPY, """\
        probs = self.log_probs.exp()
        return torch.logsumexp(self.logits, dim=-1) - (probs * self.logits).sum(dim=-1)
"""),
         (_GAUSS_SAMPLE, """\
        noise = torch.empty(self.mean.shape, dtype=self.mean.dtype, device=self.mean.device)
        noise.normal_(generator=generator)
        with torch.no_grad():
            return self.mean + noise * torch.exp(self.log_std)
"""),
         (_GAUSS_LOG_PROB, """\
        d = self.mean.shape[-1]
        scaled = (actions - self.mean) * torch.exp(-self.log_std)
        return (-0.5 * (scaled**2).sum(-1) - self.log_std.sum(-1)
                - 0.5 * d * float(np.log(2 * np.pi)))
"""),
         (_GAUSS_ENTROPY, """\
        d = self.mean.shape[-1]
        total = self.log_std.sum(-1) + 0.5 * d * float(np.log(2 * np.pi * np.e))
        return total.expand(self.mean.shape[:-1])
""")),
    ),
    # -----------------------------------------------------------------------------------------
    # (d) cross-entropy method
    # -----------------------------------------------------------------------------------------
    Alternative(
        "a float32 search distribution and float32 samples",
        "cem",
        ((_CEM_BODY, """\
    rng = np.random.default_rng(seed)
    mean = np.zeros(theta_dim, dtype=np.float32)
    std = np.full(theta_dim, init_std, dtype=np.float32)
    history = []
    for _ in tqdm(range(n_iterations), desc="CEM", disable=not progress):
        noise = rng.standard_normal((population, theta_dim), dtype=np.float32)
        thetas = mean + std * noise
        scores = np.array([objective(theta) for theta in thetas])
        elite = np.argsort(scores, kind="stable")[-n_elite:]
        mean = thetas[elite].mean(axis=0)
        std = (thetas[elite].std(axis=0) + extra_std).astype(np.float32)
        history.append({"mean_score": float(scores.mean()),
                        "elite_score": float(scores[elite].mean())})
    return CEMResult(mean=mean, std=std, history=history)
"""),),
    ),
    Alternative(
        "one sample at a time in Python loops, the elite chosen with sorted()",
        "cem",
        ((_CEM_BODY, """\
    rng = np.random.default_rng(seed)
    mean = [0.0] * theta_dim
    std = [float(init_std)] * theta_dim
    history = []
    iterations = range(n_iterations)
    if progress:
        iterations = tqdm(iterations, desc="CEM")
    for _ in iterations:
        samples, scores = [], []
        for _ in range(population):
            theta = np.array([mean[k] + std[k] * rng.standard_normal()
                              for k in range(theta_dim)])
            samples.append(theta)
            scores.append(float(objective(theta)))
        order = sorted(range(population), key=scores.__getitem__)  # sorted() is stable
        elite = order[population - n_elite:]
        for k in range(theta_dim):
            values = [samples[j][k] for j in elite]
            m = sum(values) / n_elite
            mean[k] = m
            std[k] = (sum((v - m) ** 2 for v in values) / n_elite) ** 0.5 + extra_std
        history.append({"mean_score": sum(scores) / population,
                        "elite_score": sum(scores[j] for j in elite) / n_elite})
    return CEMResult(mean=np.array(mean), std=np.array(std), history=history)
"""),),
    ),
    Alternative(
        "rng.normal with array loc and scale, the elite by a stable sort of the negated scores",
        "cem",
        ((_CEM_BODY, """\
    rng = np.random.default_rng(seed)
    mu = np.zeros(theta_dim)
    sigma = np.ones(theta_dim) * init_std
    history = []
    with tqdm(total=n_iterations, desc="CEM", disable=not progress) as bar:
        for _ in range(n_iterations):
            thetas = rng.normal(mu, sigma, size=(population, theta_dim))
            scores = np.fromiter((objective(theta) for theta in thetas), dtype=float,
                                 count=population)
            best = np.argsort(-scores, kind="stable")[:n_elite]
            elite = thetas[best]
            mu = elite.mean(axis=0)
            sigma = np.sqrt(((elite - mu) ** 2).mean(axis=0)) + extra_std
            history.append(dict(mean_score=float(np.mean(scores)),
                                elite_score=float(np.mean(scores[best]))))
            bar.update(1)
    return CEMResult(mean=mu, std=sigma, history=history)
"""),),
    ),
]
