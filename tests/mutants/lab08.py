"""Catalogue of common mistakes in lab 08, each as an edit of the reference solution cell.

See ``tests/mutants/__init__.py`` for what a :class:`Mutant` holds and how the tests use it.
"""

from __future__ import annotations

from tests.mutants import Mutant

_FINAL = """        for i in np.flatnonzero(ended):
            final[i] = infos["final_obs"][i]
"""

MUTANTS = [
    # (a) collecting in SAME_STEP mode
    Mutant("next_obs is the observation step returned (the next episode's first)", "collect",
           ((_FINAL, ""),),
           "infos['final_obs']", "check_collect"),
    Mutant("acts on the final observation after an episode ends", "collect",
           (("        obs = prepare(raw)\n        rewards[t]",
             "        obs = prepare(final)\n        rewards[t]"),),
           "act on that one", "check_collect"),
    Mutant("truncated merged into terminated", "collect",
           (("rewards[t], terminated[t], truncated[t] = reward, term, trunc",
             "rewards[t], terminated[t], truncated[t] = reward, ended, trunc"),),
           "keep terminated and truncated apart", "check_collect"),
    Mutant("episode return never restarted", "collect",
           (("        episode_return[ended], episode_length[ended] = 0.0, 0\n",
             "        episode_length[ended] = 0\n"),),
           "does not restart the sum", "check_collect"),
    Mutant("carry drops the running returns", "collect",
           (('    episode_return = np.array(carry["episode_return"], dtype=np.float64)\n',
             "    episode_return = np.zeros(n)\n"),),
           "keep the running returns in carry", "check_collect"),
    Mutant("resets the envs even with a carry", "collect",
           (("    if carry is None:\n        raw, _ = envs.reset(seed=seed)",
             "    if True:\n        raw, _ = envs.reset(seed=seed)"),),
           "do not reset", "check_collect"),
    Mutant("stores the clipped action instead of the sampled one", "collect",
           (("        actions[t] = action\n        sent = action if discrete else "
             "np.clip(action, act_space.low, act_space.high)\n",
             "        sent = action if discrete else np.clip(action, act_space.low, "
             "act_space.high)\n        actions[t] = sent\n"),),
           "logp_old", "check_collect"),
    Mutant("next_values from the current observations", "collect",
           (("next_values = value_net(torch.from_numpy(next_obs_buf.reshape(T * n, obs_dim)))",
             "next_values = value_net(torch.from_numpy(obs_buf.reshape(T * n, obs_dim)))"),),
           "V(next_obs_t)", "check_collect"),
    Mutant("n_valid counts calls, not steps", "collect",
           (('"n_valid": T * n,', '"n_valid": T,'),),
           "every one of the", "check_collect"),
    # (b) k-step and GAE advantages
    Mutant("k-step bootstraps past a termination", "advantages",
           (("    bootstrap = np.where(terminated, 0.0, next_values)\n",
             "    bootstrap = next_values\n"),),
           "bootstraps past a termination", "check_advantages"),
    Mutant("k-step treats a truncation as a termination", "advantages",
           (("    bootstrap = np.where(terminated, 0.0, next_values)\n",
             "    bootstrap = np.where(ends, 0.0, next_values)\n"),),
           "treats a truncation as a termination", "check_advantages"),
    Mutant("k-step sums across episode ends", "advantages",
           (("        stop = live & (ends[j] | (offset == k - 1) | (j == T - 1)[:, None])\n",
             "        stop = live & ((offset == k - 1) | (j == T - 1)[:, None])\n"),),
           "across an episode's end", "check_advantages"),
    Mutant("k-step without the bootstrap at the batch's last row", "advantages",
           (("(offset == k - 1) | (j == T - 1)[:, None])",
             "(offset == k - 1))"),),
           "batch's last row", "check_advantages"),
    Mutant("k-step sums k + 1 rewards", "advantages",
           (("    for offset in range(min(int(k), T)):\n",
             "    k = k + 1\n    for offset in range(min(int(k), T)):\n"),),
           "k + 1", "check_advantages"),
    Mutant("k-step forgets to subtract V", "advantages",
           (("    advantages = -values.copy()\n", "    advantages = np.zeros_like(values)\n"),),
           "without subtracting V", "check_advantages"),
    Mutant("GAE bootstraps past a termination", "advantages",
           (("    deltas = rewards + gamma * np.where(terminated, 0.0, next_values) - values\n",
             "    deltas = rewards + gamma * next_values - values\n"),),
           "bootstraps past a termination", "check_advantages"),
    Mutant("GAE flows back across episode ends", "advantages",
           (("    flows = ~(terminated | truncated)\n",
             "    flows = np.ones_like(terminated)\n"),),
           "flows back across episode ends", "check_advantages"),
    Mutant("GAE flows back across truncations", "advantages",
           (("    flows = ~(terminated | truncated)\n", "    flows = ~terminated\n"),),
           "across a truncation", "check_advantages"),
    Mutant("GAE treats a truncation as a termination in delta", "advantages",
           (("    deltas = rewards + gamma * np.where(terminated, 0.0, next_values) - values\n",
             "    deltas = rewards + gamma * np.where(terminated | truncated, 0.0, next_values)"
             " - values\n"),),
           "treats a truncation as a termination", "check_advantages"),
    Mutant("GAE carried across sub-env columns (one recursion over the flattened batch)",
           "advantages",
           (("    running = np.zeros(rewards.shape[1])\n"
             "    for t in reversed(range(rewards.shape[0])):\n"
             "        running = deltas[t] + gamma * lam * flows[t] * running\n"
             "        advantages[t] = running\n",
             "    d, f, flat, running = deltas.reshape(-1), flows.reshape(-1), [], 0.0\n"
             "    for j in reversed(range(d.size)):\n"
             "        running = d[j] + gamma * lam * f[j] * running\n"
             "        flat.append(running)\n"
             "    advantages = np.array(flat[::-1]).reshape(deltas.shape)\n"),),
           "into another's", "check_advantages"),
    Mutant("GAE recursion without lambda", "advantages",
           (("running = deltas[t] + gamma * lam * flows[t] * running",
             "running = deltas[t] + gamma * flows[t] * running"),),
           "uses gamma, not gamma * lam", "check_advantages"),
    Mutant("GAE uses values[t + 1] for the next state's value", "advantages",
           (("    deltas = rewards + gamma * np.where(terminated, 0.0, next_values) - values\n",
             "    shifted = np.concatenate([values[1:], next_values[-1:]])\n"
             "    deltas = rewards + gamma * np.where(terminated, 0.0, shifted) - values\n"),),
           "Use next_values[t]", "check_advantages"),
    # (c) running normalization
    Mutant("merged variance without the spread between the means", "normalization",
           (("        self.var = (n * self.var + m * var + delta**2 * (n * m / total)) / total\n",
             "        self.var = (n * self.var + m * var) / total\n"),),
           "spread between the", "check_normalization"),
    Mutant("equal weights for the old statistics and the batch", "normalization",
           (("        self.mean = self.mean + delta * (m / total)\n",
             "        self.mean = self.mean + delta * 0.5\n"),),
           ".mean is wrong", "check_normalization"),
    Mutant("each update replaces the statistics", "normalization",
           (("        if self.count == 0:\n            self.mean = np.array(mean",
             "        if True:\n            self.mean = np.array(mean"),),
           "replaces the statistics", "check_normalization"),
    Mutant("count not accumulated", "normalization",
           (("        self.count = int(total)\n", "        self.count = int(m)\n"),),
           ".count is", "check_normalization"),
    Mutant("E[x^2] - E[x]^2 over running sums", "normalization",
           (("        self._combine(batch.shape[0], batch.mean(axis=0), batch.var(axis=0))\n",
             "        sq = (batch**2).mean(axis=0) - batch.mean(axis=0) ** 2\n"
             "        self._combine(batch.shape[0], batch.mean(axis=0), sq)\n"),
            ("        self.var = (n * self.var + m * var + delta**2 * (n * m / total)) / total\n",
             "        ex2 = (n * (self.var + self.mean**2) + m * (var + mean**2)) / total\n"
             "        self.var = ex2 - (self.mean + delta * (m / total)) ** 2\n")),
           ".var is wrong", "check_normalization"),
    Mutant("an empty batch is merged", "normalization",
           (("        if batch.shape[0] == 0:\n            return\n", ""),),
           "not finite", "check_normalization"),
    Mutant("frozen is ignored", "normalization",
           (("        if self.frozen:\n            return\n", ""),),
           "although it is frozen", "check_normalization"),
    Mutant("frozen_copy shares the arrays (a shallow copy)", "normalization",
           (("        other = copy.deepcopy(self)\n", "        other = copy.copy(self)\n"),
            ("        self.mean = self.mean + delta * (m / total)\n",
             "        self.mean += delta * (m / total)\n"),
            ("        self.var = (n * self.var + m * var + delta**2 * (n * m / total)) / total\n",
             "        self.var *= n / total\n"
             "        self.var += (m * var + delta**2 * (n * m / total)) / total\n")),
           "shares its statistics", "check_normalization"),
    Mutant("normalize divides by the variance", "normalization",
           (("/ np.sqrt(self.var + self.epsilon)", "/ (self.var + self.epsilon)"),),
           "divides by the variance", "check_normalization"),
    Mutant("normalize does not clip", "normalization",
           (("        return np.clip(z, -self.clip, self.clip).astype(np.float32)\n",
             "        return z.astype(np.float32)\n"),),
           "does not clip", "check_normalization"),
    Mutant("reward scaler never restarts the return", "normalization",
           (("            self.returns = np.where(ends[t], 0.0, self.returns)\n", ""),),
           "never restarted", "check_normalization"),
    Mutant("reward scaler restarts before the last reward", "normalization",
           (("            self.returns = self.gamma * self.returns + rewards[t]\n"
             "            history[t] = self.returns\n"
             "            self.returns = np.where(ends[t], 0.0, self.returns)\n",
             "            self.returns = np.where(ends[t], 0.0, self.returns)\n"
             "            self.returns = self.gamma * self.returns + rewards[t]\n"
             "            history[t] = self.returns\n"),),
           "before adding that step's reward", "check_normalization"),
    Mutant("reward scaler centres the rewards", "normalization",
           (("        return np.clip(rewards / np.sqrt(self.rms.var + 1e-8), -self.clip, "
             "self.clip)\n",
             "        return np.clip((rewards - self.rms.mean) / np.sqrt(self.rms.var + 1e-8), "
             "-self.clip, self.clip)\n"),),
           "never centre", "check_normalization"),
    Mutant("reward scaler uses the rewards' spread", "normalization",
           (("        self.rms.update(history.reshape(-1))\n",
             "        self.rms.update(rewards.reshape(-1))\n"),),
           "standard deviation of the rewards", "check_normalization"),
    # (d) the A2C loss
    Mutant("policy term with the wrong sign", "a2c_loss",
           (("    policy_loss = -(logp * advantages).mean()\n",
             "    policy_loss = (logp * advantages).mean()\n"),),
           "the policy term has the wrong sign", "check_a2c_loss"),
    Mutant("entropy added to the loss", "a2c_loss",
           (("- entropy_coef * entropy\n", "+ entropy_coef * entropy\n"),),
           "adds the entropy", "check_a2c_loss"),
    Mutant("value loss not weighted", "a2c_loss",
           (("total = policy_loss + value_coef * value_loss", "total = policy_loss + value_loss"),),
           "not weighted by value_coef", "check_a2c_loss"),
    Mutant("value loss halved", "a2c_loss",
           (("    value_loss = ((value_net", "    value_loss = 0.5 * ((value_net"),),
           "factor 1/2", "check_a2c_loss"),
    Mutant("advantages standardized in the loss", "a2c_loss",
           (("    policy_loss = -(logp * advantages).mean()\n",
             "    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)\n"
             "    policy_loss = -(logp * advantages).mean()\n"),),
           "standardized", "check_a2c_loss"),
    Mutant("policy term summed over the batch", "a2c_loss",
           (("    policy_loss = -(logp * advantages).mean()\n",
             "    policy_loss = -(logp * advantages).sum()\n"),),
           "sums over the batch", "check_a2c_loss"),
    Mutant("log pi weighted by the returns", "a2c_loss",
           (("    policy_loss = -(logp * advantages).mean()\n",
             "    policy_loss = -(logp * returns).mean()\n"),),
           "weights log pi by the returns", "check_a2c_loss"),
    Mutant("value output not squeezed (broadcast to B x B)", "a2c_loss",
           (("value_net(batch[\"obs\"]).squeeze(-1) - returns", "value_net(batch[\"obs\"]) - returns"),),
           "squeeze(-1)", "check_a2c_loss"),
    Mutant("total detached", "a2c_loss",
           (("    total = policy_loss + value_coef * value_loss - entropy_coef * entropy\n",
             "    total = (policy_loss + value_coef * value_loss - entropy_coef * entropy).detach()"
             "\n"),),
           "has no graph", "check_a2c_loss"),
    Mutant("value net cut off from the loss", "a2c_loss",
           (("value_net(batch[\"obs\"]).squeeze(-1)", "value_net(batch[\"obs\"]).detach().squeeze(-1)"),),
           "no gradient path to the value network", "check_a2c_loss"),
    Mutant("info holds the weighted value loss", "a2c_loss",
           (('"value_loss": value_loss.item()', '"value_loss": value_coef * value_loss.item()'),),
           "info['value_loss']", "check_a2c_loss"),
    # (d) the A2C loop
    Mutant("every batch resets the envs (no carry)", "a2c",
           (("n_steps, obs_rms, carry,\n", "n_steps, obs_rms, None,\n"),),
           "did not get the previous batch's carry", "check_a2c"),
    Mutant("first reset not seeded", "a2c",
           (("seed=seed if carry is None else None)", "seed=None)"),),
           "reset the envs with the loop's seed", "check_a2c"),
    Mutant("truncation merged into termination for GAE", "a2c",
           (('batch["terminated"], batch["truncated"], gamma, lam)',
             'batch["terminated"] | batch["truncated"], batch["truncated"], gamma, lam)'),),
           "treats truncation as termination", "check_a2c"),
    Mutant("GAE gets values for next_values", "a2c",
           (('advantages = gae_vector(rewards, batch["values"], batch["next_values"],',
             'advantages = gae_vector(rewards, batch["values"], batch["values"],'),),
           "the values of obs", "check_a2c"),
    Mutant("gamma hard-coded in the GAE call", "a2c",
           (('batch["truncated"], gamma, lam)', 'batch["truncated"], 0.99, lam)'),),
           "got gamma=0.99", "check_a2c"),
    Mutant("value targets are the advantages", "a2c",
           (('            returns = advantages + batch["values"]\n',
             '            returns = advantages\n'),),
           "they are the advantages", "check_a2c"),
    Mutant("advantages standardized in the loop", "a2c",
           (('            returns = advantages + batch["values"]\n',
             '            returns = advantages + batch["values"]\n'
             '            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)'
             '\n'),),
           "they are standardized", "check_a2c"),
    Mutant("trains on the first sub-env only", "a2c",
           (('            rows = n_steps * n_envs\n',
             '            rows = n_steps\n'
             '            batch = {**batch, "obs": batch["obs"][:, :1], "actions": batch["actions"]'
             '[:, :1]}\n'
             '            advantages, returns = advantages[:, :1], returns[:, :1]\n'),),
           "pass them all", "check_a2c"),
    Mutant("several epochs on each batch", "a2c",
           (("            loss, info = a2c_loss(policy, value_net, flat, value_coef, entropy_coef)\n"
             "            optimizer.zero_grad(set_to_none=True)\n"
             "            loss.backward()\n"
             "            nn.utils.clip_grad_norm_(params, max_grad_norm)\n"
             "            optimizer.step()\n",
             "            for _ in range(4):\n"
             "                loss, info = a2c_loss(policy, value_net, flat, value_coef, "
             "entropy_coef)\n"
             "                optimizer.zero_grad(set_to_none=True)\n"
             "                loss.backward()\n"
             "                nn.utils.clip_grad_norm_(params, max_grad_norm)\n"
             "                optimizer.step()\n"),),
           "one gradient step per batch", "check_a2c"),
    Mutant("the loss weights swapped in the call", "a2c",
           (("a2c_loss(policy, value_net, flat, value_coef, entropy_coef)",
             "a2c_loss(policy, value_net, flat, entropy_coef, value_coef)"),),
           "got value_coef=", "check_a2c"),
    Mutant("value network left out of the optimizer", "a2c",
           (("    params = [*policy.parameters(), *value_net.parameters()]\n",
             "    params = [*policy.parameters()]\n"),),
           "the value network is where it was", "check_a2c"),
    Mutant("no optimizer step", "a2c",
           (("            optimizer.step()\n", ""),),
           "the policy is where it was", "check_a2c"),
    Mutant("learning rate ignored", "a2c",
           (("torch.optim.Adam(params, lr=lr, eps=1e-5)", "torch.optim.Adam(params, lr=7e-4, eps=1e-5)"),),
           "not one Adam step", "check_a2c"),
    Mutant("plain SGD for Adam", "a2c",
           (("torch.optim.Adam(params, lr=lr, eps=1e-5)", "torch.optim.SGD(params, lr=lr)"),),
           "not one Adam step", "check_a2c"),
    Mutant("gradient ascent", "a2c",
           (("            loss.backward()\n", "            (-loss).backward()\n"),),
           "away from their targets", "check_a2c"),
    Mutant("normalize_obs ignored", "a2c",
           (("    obs_rms = RunningMeanStd((obs_dim,)) if normalize_obs else None\n",
             "    obs_rms = None\n"),),
           "although normalize_obs is True", "check_a2c"),
    Mutant("normalize_reward ignored", "a2c",
           (("    scaler = RewardScaler(n_envs, gamma) if normalize_reward else None\n",
             "    scaler = None\n"),),
           "scaled by the RewardScaler", "check_a2c"),
    Mutant("a new observation normalizer for every batch", "a2c",
           (("            batch = collect_same_step(envs, policy, value_net, n_steps, obs_rms, "
             "carry,",
             "            obs_rms = RunningMeanStd((obs_dim,)) if normalize_obs else None\n"
             "            batch = collect_same_step(envs, policy, value_net, n_steps, obs_rms, "
             "carry,"),),
           "build it once, before the loop", "check_a2c", visible_passes=True),
]
