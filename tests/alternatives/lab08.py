"""Correct alternative solutions for lab 08, each as an edit of the reference solution cell.

See ``tests/alternatives/__init__.py`` for what an :class:`Alternative` holds and how the tests
use it. ``advantages`` holds ``kstep_vector`` and ``gae_vector``; ``normalization`` holds
``update``, ``merge`` (with the shared ``_combine``), ``normalize``, ``frozen_copy`` and
``RewardScaler.__call__``.

The advantages must be exact to float64 (the contract returns float64), so their alternatives
are plain loops and other formulations, not float32.
"""

from __future__ import annotations

from tests.alternatives import Alternative, reference_bodies

_BODIES = reference_bodies("lab08_actor_critic")
(_COLLECT,) = _BODIES["collect"]
_KSTEP, _GAE = _BODIES["advantages"]
_UPDATE, _MERGE, _NORMALIZE, _FROZEN, _SCALER = _BODIES["normalization"]
(_LOSS,) = _BODIES["a2c_loss"]
(_LOOP,) = _BODIES["a2c"]


def _rewrite(name: str, cell: str, *replacements: tuple[str, str]) -> Alternative:
    """An alternative that replaces solution blocks of ``cell``: ``(reference block, body)``."""
    return Alternative(name, cell, tuple(replacements))


COLLECT = [
    _rewrite("lists stacked at the end, the final observations by the _final_obs mask, "
             "values computed step by step in float32", "collect", (_COLLECT, """\
    n = envs.num_envs
    if carry is None:
        current, _ = envs.reset(seed=seed)
        if obs_normalizer is not None:
            obs_normalizer.update(current)
        running, lengths = np.zeros(n), np.zeros(n, dtype=np.int64)
    else:
        current = carry["obs"]
        running = np.asarray(carry["episode_return"], dtype=np.float64).copy()
        lengths = np.asarray(carry["episode_length"], dtype=np.int64).copy()

    def seen(raw):
        out = raw if obs_normalizer is None else obs_normalizer.normalize(raw)
        return np.asarray(out, dtype=np.float32)

    keys = ("obs", "actions", "rewards", "terminated", "truncated", "next_obs", "logp_old",
            "values", "next_values")
    rows = {k: [] for k in keys}
    returns, lengths_done = [], []
    for _ in range(n_steps):
        x = seen(current)
        with torch.no_grad():
            dist = policy.distribution(torch.as_tensor(x))
            a = dist.sample(policy.generator)
            rows["logp_old"].append(dist.log_prob(a).numpy())
            rows["values"].append(value_net(torch.as_tensor(x)).squeeze(-1).numpy())
        a = a.numpy()
        step_action = a if discrete else np.clip(a, act_space.low, act_space.high)
        current, r, te, tr, info = envs.step(step_action)
        last = np.array(current, dtype=np.float32)
        mask = info.get("_final_obs", np.zeros(n, bool))
        if mask.any():
            last[mask] = np.stack(list(info["final_obs"][mask]))
            if obs_normalizer is not None:
                obs_normalizer.update(last[mask])
        if obs_normalizer is not None:
            obs_normalizer.update(current)
        y = seen(last)
        with torch.no_grad():
            rows["next_values"].append(value_net(torch.as_tensor(y)).squeeze(-1).numpy())
        for key, value in (("obs", x), ("actions", a), ("rewards", r), ("terminated", te),
                           ("truncated", tr), ("next_obs", y)):
            rows[key].append(np.asarray(value))
        running = running + r
        lengths = lengths + 1
        for i in range(n):
            if te[i] or tr[i]:
                returns.append(running[i])
                lengths_done.append(lengths[i])
                running[i], lengths[i] = 0.0, 0
    out = {k: np.stack(v) for k, v in rows.items()}
    out["rewards"] = out["rewards"].astype(np.float64)
    out.update(episode_returns=np.array(returns, dtype=np.float64),
               episode_lengths=np.array(lengths_done, dtype=np.int64), n_valid=n_steps * n,
               carry={"obs": current, "episode_return": running, "episode_length": lengths})
    return out
""")),
    _rewrite("one preallocated dict, the final observations by np.where over the flags",
             "collect", (_COLLECT, """\
    n, d, T = envs.num_envs, obs_space.shape[0], n_steps
    norm = (lambda o: np.asarray(o, np.float32)) if obs_normalizer is None else (
        lambda o: np.asarray(obs_normalizer.normalize(o), np.float32))
    if carry is None:
        raw, _ = envs.reset(seed=seed)
        if obs_normalizer is not None:
            obs_normalizer.update(raw)
        carry = {"obs": raw, "episode_return": np.zeros(n), "episode_length": np.zeros(n, int)}
    raw = carry["obs"]
    ret = np.array(carry["episode_return"], float)
    length = np.array(carry["episode_length"], int)
    b = {"obs": np.zeros((T, n, d), np.float32), "next_obs": np.zeros((T, n, d), np.float32),
         "actions": np.zeros((T, n) if discrete else (T, n, act_space.shape[0]),
                             np.int64 if discrete else np.float32),
         "rewards": np.zeros((T, n)), "terminated": np.zeros((T, n), bool),
         "truncated": np.zeros((T, n), bool), "logp_old": np.zeros((T, n), np.float32)}
    done_returns, done_lengths = [], []
    for t in range(T):
        b["obs"][t] = norm(raw)
        with torch.no_grad():
            dist = policy.distribution(torch.tensor(b["obs"][t]))
            action = dist.sample(policy.generator)
            b["logp_old"][t] = dist.log_prob(action).numpy()
        b["actions"][t] = action.numpy()
        raw, r, te, tr, infos = envs.step(
            b["actions"][t] if discrete else np.clip(b["actions"][t], act_space.low,
                                                     act_space.high))
        done = te | tr
        if done.any():
            finals = np.stack([infos["final_obs"][i] if done[i] else raw[i] for i in range(n)])
        else:
            finals = raw
        if obs_normalizer is not None:
            obs_normalizer.update(np.concatenate([finals[done], raw]))
        b["next_obs"][t] = norm(np.where(done[:, None], finals, raw))
        b["rewards"][t], b["terminated"][t], b["truncated"][t] = r, te, tr
        ret, length = ret + r, length + 1
        done_returns += list(ret[done])
        done_lengths += list(length[done])
        ret, length = np.where(done, 0.0, ret), np.where(done, 0, length)
    with torch.no_grad():
        for key, src in (("values", "obs"), ("next_values", "next_obs")):
            b[key] = value_net(torch.tensor(b[src].reshape(-1, d))).numpy().reshape(T, n)
    b.update(episode_returns=np.array(done_returns), episode_lengths=np.array(done_lengths, int),
             n_valid=T * n, carry={"obs": raw, "episode_return": ret, "episode_length": length})
    return b
""")),
]

ADVANTAGES = [
    _rewrite("plain Python loops over columns and steps", "advantages", (_KSTEP, """\
    T, n = rewards.shape
    out = np.zeros((T, n))
    for i in range(n):
        for t in range(T):
            g, power = 0.0, 1.0
            for u in range(t, min(t + k, T)):
                g += power * float(rewards[u, i])
                power *= gamma
                if terminated[u, i]:
                    break
                if truncated[u, i] or u == t + k - 1 or u == T - 1:
                    g += power * float(next_values[u, i])
                    break
            out[t, i] = g - float(values[t, i])
    return out
"""), (_GAE, """\
    T, n = rewards.shape
    out = np.zeros((T, n))
    for i in range(n):
        acc = 0.0
        for t in range(T - 1, -1, -1):
            if terminated[t, i] or truncated[t, i] or t == T - 1:
                acc = 0.0
            bootstrap = 0.0 if terminated[t, i] else float(next_values[t, i])
            delta = float(rewards[t, i]) + gamma * bootstrap - float(values[t, i])
            acc = delta + gamma * lam * acc
            out[t, i] = acc
    return out
""")),
    _rewrite("k-step from discounted returns to each episode's end; GAE as a forward sum of "
             "(gamma lam)^l delta", "advantages", (_KSTEP, """\
    T, n = rewards.shape
    ends = terminated | truncated
    ends_or_last = ends.copy()
    ends_or_last[-1] = True
    # The index of the last step of each step's episode within the batch.
    last = np.zeros((T, n), dtype=int)
    for i in range(n):
        stop = T - 1
        for t in range(T - 1, -1, -1):
            if ends_or_last[t, i]:
                stop = t
            last[t, i] = stop
    out = np.empty((T, n))
    cols = np.arange(n)
    for t in range(T):
        m_last = np.minimum(last[t], t + k - 1)     # the step where the sum stops
        total = np.zeros(n)
        for u in range(t, T):
            inside = u <= m_last
            total += np.where(inside, gamma ** (u - t) * rewards[u], 0.0)
        boot = np.where(terminated[m_last, cols], 0.0, next_values[m_last, cols])
        out[t] = total + gamma ** (m_last - t + 1) * boot - values[t]
    return out
"""), (_GAE, """\
    T, n = rewards.shape
    deltas = rewards + gamma * (~terminated) * next_values - values
    cut = terminated | truncated
    out = np.zeros((T, n))
    for t in range(T):
        open_ = np.ones(n, dtype=bool)
        for u in range(t, T):
            out[t] += open_ * (gamma * lam) ** (u - t) * deltas[u]
            open_ &= ~cut[u]
    return out
""")),
]

NORMALIZATION = [
    _rewrite("Welford one sample at a time; merge through the same loop over a copy of the "
             "sums", "normalization", (_UPDATE, """\
        if self.frozen:
            return
        for x in batch:
            self.count += 1
            if self.count == 1:
                self.mean, self.var = x.copy(), np.zeros(self.shape)
                continue
            old = self.mean
            self.mean = old + (x - old) / self.count
            # var * count is the running sum of squared deviations, M2.
            m2 = self.var * (self.count - 1) + (x - old) * (x - self.mean)
            self.var = m2 / self.count
"""), (_MERGE, """\
        if self.frozen or other.count == 0:
            return
        if self.count == 0:
            self.mean, self.var = np.array(other.mean, float), np.array(other.var, float)
            self.count = int(other.count)
            return
        na, nb = self.count, other.count
        delta = other.mean - self.mean
        m2 = self.var * na + other.var * nb + delta * delta * na * nb / (na + nb)
        self.count = na + nb
        self.mean = self.mean + delta * nb / self.count
        self.var = m2 / self.count
"""), (_NORMALIZE, """\
        std = np.sqrt(self.var + self.epsilon)
        return np.minimum(np.maximum((np.asarray(x, float) - self.mean) / std, -self.clip),
                          self.clip).astype(np.float32)
"""), (_SCALER, """\
        seen = []
        out = np.zeros(rewards.shape)
        for t in range(rewards.shape[0]):
            for i in range(rewards.shape[1]):
                self.returns[i] = self.gamma * self.returns[i] + rewards[t, i]
                seen.append(self.returns[i])
                if ends[t, i]:
                    self.returns[i] = 0.0
        self.rms.update(np.array(seen))
        scale = float(np.sqrt(self.rms.var + 1e-8))
        for t in range(rewards.shape[0]):
            for i in range(rewards.shape[1]):
                out[t, i] = min(max(rewards[t, i] / scale, -self.clip), self.clip)
        return out
""")),
    _rewrite("sums of deviations kept as attributes; frozen_copy by hand; float32 "
             "normalization", "normalization", (_MERGE, """\
        if other.count == 0:
            return
        self._combine(other.count, np.asarray(other.mean), np.asarray(other.var))

    def _combine(self, m: int, mean, var) -> None:
        if self.frozen:
            return
        total = self.count + m
        delta = mean - self.mean
        m2 = self.count * self.var + m * var + delta**2 * self.count * m / total
        self.mean = (self.count * self.mean + m * mean) / total if self.count else mean.copy()
        self.var = m2 / total
        self.count = total
"""), (_NORMALIZE, """\
        x32 = np.asarray(x, dtype=np.float64)
        z = (x32 - self.mean) * (1.0 / np.sqrt(self.var + self.epsilon))
        return np.clip(z.astype(np.float32), -self.clip, self.clip)
"""), (_FROZEN, """\
        other = RunningMeanStd(self.shape, self.epsilon, self.clip)
        other.mean, other.var, other.count = self.mean.copy(), self.var.copy(), self.count
        other.frozen = True
        return other
""")),
]

A2C = [
    _rewrite("F.mse_loss and the distribution's log-probabilities summed by hand; info as 0-d "
             "tensors", "a2c_loss", (_LOSS, """\
    import torch.nn.functional as F

    dist = policy.distribution(batch["obs"])
    logp = dist.log_prob(batch["actions"]).reshape(-1)
    weights = batch["advantages"].detach().reshape(-1)
    v = value_net(batch["obs"]).reshape(-1)
    policy_loss = -torch.mean(logp * weights)
    value_loss = F.mse_loss(v, batch["returns"].detach().reshape(-1))
    entropy = torch.mean(dist.entropy())
    total = policy_loss - entropy_coef * entropy + value_coef * value_loss
    return total, {"policy_loss": policy_loss.detach(), "value_loss": value_loss.detach(),
                   "entropy": entropy.detach()}
""")),
    _rewrite("one expression under no_grad for the weights; float() for info", "a2c_loss",
             (_LOSS, """\
    with torch.no_grad():
        adv, ret = batch["advantages"].clone(), batch["returns"].clone()
    dist = policy.distribution(batch["obs"])
    terms = (-(dist.log_prob(batch["actions"]) * adv).mean(),
             (value_net(batch["obs"])[:, 0] - ret).pow(2).mean(), dist.entropy().mean())
    total = terms[0] + value_coef * terms[1] - entropy_coef * terms[2]
    return total, dict(zip(("policy_loss", "value_loss", "entropy"),
                           (float(t.detach()) for t in terms)))
""")),
    _rewrite("a counted for-loop over iterations; zero_grad before the collection; the rows "
             "through torch.from_numpy", "a2c", (_LOOP, """\
    import math

    t_start = time.perf_counter()
    envs = make_same_step_env(env_id, n_envs)
    dim = envs.single_observation_space.shape[0]
    policy = make_policy(envs.single_observation_space, envs.single_action_space, hidden_sizes,
                         seed, init_log_std)
    value_net = make_value(dim, hidden_sizes, seed)
    optimizer = torch.optim.Adam(list(policy.parameters()) + list(value_net.parameters()),
                                 lr=lr)
    obs_rms = RunningMeanStd((dim,)) if normalize_obs else None
    scaler = RewardScaler(n_envs, gamma) if normalize_reward else None
    history = {}
    carry, per_batch = None, n_envs * n_steps
    bar = tqdm(total=total_steps, disable=not progress)
    for it in range(math.ceil(total_steps / per_batch)):
        optimizer.zero_grad()
        batch = collect_same_step(envs, policy, value_net, n_steps, obs_normalizer=obs_rms,
                                  carry=carry, seed=seed if it == 0 else None)
        carry = batch.pop("carry")
        rewards = batch["rewards"]
        if scaler:
            rewards = scaler(rewards, batch["terminated"], batch["truncated"])
        adv = gae_vector(rewards, batch["values"], batch["next_values"], batch["terminated"],
                         batch["truncated"], gamma=gamma, lam=lam)
        flat = {"obs": torch.from_numpy(batch["obs"].reshape(per_batch, dim)),
                "actions": torch.from_numpy(batch["actions"].reshape(
                    per_batch, *batch["actions"].shape[2:])),
                "advantages": torch.from_numpy(adv.reshape(-1).astype(np.float32)),
                "returns": torch.from_numpy((adv + batch["values"]).reshape(-1)
                                            .astype(np.float32))}
        loss, info = a2c_loss(policy, value_net, flat, value_coef=value_coef,
                              entropy_coef=entropy_coef)
        loss.backward()
        nn.utils.clip_grad_norm_(list(policy.parameters()) + list(value_net.parameters()),
                                 max_grad_norm)
        optimizer.step()
        ended = batch["episode_returns"]
        targets = (adv + batch["values"]).reshape(-1)
        residual = targets - batch["values"].reshape(-1)
        record = dict(steps=(it + 1) * per_batch, time=time.perf_counter() - t_start,
                      mean_return=float(np.mean(ended)) if len(ended) else float("nan"),
                      n_episodes=len(ended), episode_returns=[float(x) for x in ended],
                      explained_variance=float(1 - residual.var() / targets.var())
                      if targets.var() > 0 else float("nan"), **info)
        for key, item in record.items():
            history.setdefault(key, []).append(item)
        bar.update(per_batch)
    bar.close()
    envs.close()
    return TrainResult(policy, value_net, obs_rms, history)
""")),
    _rewrite("one Adam per network with PyTorch's default eps, each network's gradient clipped "
             "on its own; rows flattened sub-env first; lists for the history", "a2c",
             (_LOOP, """\
    envs = make_same_step_env(env_id, n_envs)
    space = envs.single_observation_space
    obs_dim = int(np.prod(space.shape))
    policy = make_policy(space, envs.single_action_space, hidden_sizes, seed, init_log_std)
    value_net = make_value(obs_dim, hidden_sizes, seed)
    optimizers = [torch.optim.Adam(policy.parameters(), lr=lr),
                  torch.optim.Adam(value_net.parameters(), lr=lr)]
    obs_rms = RunningMeanStd((obs_dim,)) if normalize_obs else None
    scaler = RewardScaler(n_envs, gamma) if normalize_reward else None
    keys = ("steps", "time", "mean_return", "n_episodes", "episode_returns",
            "explained_variance", "policy_loss", "value_loss", "entropy")
    history = {key: [] for key in keys}
    begin, steps, carry = time.perf_counter(), 0, None
    bar = tqdm(total=total_steps, desc="A2C", disable=not progress)
    while steps < total_steps:
        if carry is None:
            batch = collect_same_step(envs, policy, value_net, n_steps, obs_rms, seed=seed)
        else:
            batch = collect_same_step(envs, policy, value_net, n_steps, obs_rms, carry=carry)
        carry = batch["carry"]
        r = batch["rewards"] if scaler is None else scaler(batch["rewards"],
                                                           batch["terminated"],
                                                           batch["truncated"])
        adv = gae_vector(r, batch["values"], batch["next_values"], batch["terminated"],
                         batch["truncated"], gamma, lam)
        target = adv + batch["values"]

        def env_major(x, dtype=None):
            x = np.swapaxes(x, 0, 1)
            return torch.as_tensor(x.reshape(-1, *x.shape[2:]).copy(), dtype=dtype)

        rows = {"obs": env_major(batch["obs"]), "actions": env_major(batch["actions"]),
                "advantages": env_major(adv, torch.float32),
                "returns": env_major(target, torch.float32)}
        loss, info = a2c_loss(policy, value_net, rows, value_coef, entropy_coef)
        for optimizer in optimizers:
            optimizer.zero_grad()
        loss.backward()
        for net, optimizer in zip((policy, value_net), optimizers):
            nn.utils.clip_grad_norm_(net.parameters(), max_grad_norm)
            optimizer.step()
        steps += n_steps * n_envs
        done = list(batch["episode_returns"])
        flat_t, flat_v = target.ravel(), batch["values"].ravel()
        explained = 1 - np.var(flat_t - flat_v) / np.var(flat_t) if np.var(flat_t) > 0 \
            else float("nan")
        row = {"steps": steps, "time": time.perf_counter() - begin,
               "mean_return": float(np.mean(done)) if done else float("nan"),
               "n_episodes": len(done), "episode_returns": done,
               "explained_variance": float(explained), **info}
        for key in keys:
            history[key].append(row[key])
        bar.update(n_steps * n_envs)
    bar.close()
    envs.close()
    return TrainResult(policy, value_net, obs_rms, history)
""")),
]

ALTERNATIVES = COLLECT + ADVANTAGES + NORMALIZATION + A2C
