"""Correct alternative solutions for lab 07, each as an edit of the reference solution cell.

See ``tests/alternatives/__init__.py`` for what an :class:`Alternative` holds and how the tests
use it. Several cells hold more than one solution block (``reference_bodies`` gives them in
order): ``targets`` holds ``td_target``, ``double_td_target`` and ``huber_loss``; ``replay``
holds the four methods of ``ReplayBuffer``; ``target`` holds
``hard_update``, ``polyak_update``, ``linear_epsilon`` and ``act``.

Float32 appears where the contract leaves the precision open (the targets of a float32 batch,
the losses); the targets of a float64 batch must be exact to float64, so there the plain loops
work in Python floats instead.
"""

from __future__ import annotations

from tests.alternatives import Alternative, reference_bodies

_BODIES = reference_bodies("lab07_dqn")
_TD, _DOUBLE, _HUBER = _BODIES["targets"]
(_DQN_LOSS,) = _BODIES["dqn_loss"]
(_FQI,) = _BODIES["fqi"]
_INIT, _LEN, _ADD, _SAMPLE = _BODIES["replay"]
_HARD, _POLYAK, _EPSILON, _ACT = _BODIES["target"]
(_DQN,) = _BODIES["dqn"]


def _rewrite(name: str, cell: str, *replacements: tuple[str, str]) -> Alternative:
    """An alternative that replaces solution blocks of ``cell``: ``(reference block, body)``."""
    return Alternative(name, cell, tuple(replacements))


TARGETS = [
    _rewrite("torch.where on the flags, index-gathering, torch's huber_loss", "targets",
             (_TD, """\
    best = torch.amax(next_q, dim=-1)
    return torch.where(terminated.bool(), rewards.to(next_q.dtype),
                       rewards.to(next_q.dtype) + gamma * best)
"""), (_DOUBLE, """\
    rows = torch.arange(next_q_target.shape[0])
    chosen = next_q_target[rows, next_q_online.argmax(dim=-1)]
    return torch.where(terminated.bool(), rewards.to(chosen.dtype),
                       rewards.to(chosen.dtype) + gamma * chosen)
"""), (_HUBER, """\
    return torch.nn.functional.huber_loss(pred, target, delta=delta)
""")),
    _rewrite("plain Python loops over the rows", "targets", (_TD, """\
    out = []
    for i in range(len(rewards)):
        y = float(rewards[i])
        if not bool(terminated[i]):
            y += gamma * max(float(v) for v in next_q[i])
        out.append(y)
    return torch.tensor(out, dtype=next_q.dtype)
"""), (_DOUBLE, """\
    out = []
    for i in range(len(rewards)):
        y = float(rewards[i])
        if not bool(terminated[i]):
            best = max(range(next_q_online.shape[1]), key=lambda a: float(next_q_online[i, a]))
            y += gamma * float(next_q_target[i, best])
        out.append(y)
    return torch.tensor(out, dtype=next_q_target.dtype)
"""), (_HUBER, """\
    terms = []
    for e in (pred - target).reshape(-1):
        a = e.abs()
        terms.append(0.5 * e * e if float(a) <= delta else delta * (a - 0.5 * delta))
    return torch.stack(terms).mean()
""")),
    _rewrite("the Huber loss as delta times smooth_l1_loss(beta=delta), in float32", "targets",
             (_HUBER, """\
    loss = torch.nn.functional.smooth_l1_loss(pred.float(), target.float(), beta=delta)
    return delta * loss
""")),
]

DQN_LOSS = [
    _rewrite(".detach() instead of no_grad, advanced indexing, torch's huber_loss", "dqn_loss",
             (_DQN_LOSS, """\
    q = q_net(obs)[torch.arange(len(actions)), actions]
    next_target = target_net(next_obs).detach()
    if double:
        y = double_td_target(rewards, terminated, q_net(next_obs).detach(), next_target, gamma)
    else:
        y = td_target(rewards, terminated, next_target, gamma)
    return torch.nn.functional.huber_loss(q, y.detach(), delta=delta)
""")),
    _rewrite("the target written out with a boolean mask, in float64", "dqn_loss",
             (_DQN_LOSS, """\
    q = q_net(obs).gather(1, actions.view(-1, 1)).view(-1).double()
    with torch.no_grad():
        values = target_net(next_obs).double()
        if double:
            picks = q_net(next_obs).argmax(dim=1)
        else:
            picks = values.argmax(dim=1)
        bootstrap = values[torch.arange(len(picks)), picks]
        bootstrap[terminated.bool()] = 0.0
        y = rewards.double() + gamma * bootstrap
    return huber_loss(q, y, delta)
""")),
]

FQI = [
    _rewrite("one predict on obs and next_obs together, the targets in a Python loop", "fqi",
             (_FQI, """\
    n = len(data["rewards"])
    history = []
    for _ in range(n_iterations):
        both = np.asarray(q.predict(np.concatenate([data["obs"], data["next_obs"]])))
        next_q = both[n:]
        targets = np.zeros(n)
        for i in range(n):
            targets[i] = float(data["rewards"][i])
            if not data["terminated"][i]:
                targets[i] += gamma * float(np.max(next_q[i]))
        q.fit(data["obs"], data["actions"], targets)
        history.append(targets)
    return history
""")),
    _rewrite("torch for the targets", "fqi", (_FQI, """\
    rewards = torch.as_tensor(np.asarray(data["rewards"]), dtype=torch.float64)
    done = torch.as_tensor(np.asarray(data["terminated"]).astype(bool))
    history = []
    for _ in range(n_iterations):
        next_q = torch.as_tensor(np.asarray(q.predict(data["next_obs"])), dtype=torch.float64)
        targets = torch.where(done, rewards, rewards + gamma * next_q.max(dim=1).values)
        history.append(targets.numpy())
        q.fit(data["obs"], data["actions"], history[-1])
    return history
""")),
]

REPLAY = [
    _rewrite("a ring of capacity + 1 frames beside capacity rows of fields, a dict of arrays, "
             "rejection sampling", "replay", (_INIT, """\
        n = self.n_envs
        self.frames = np.zeros((self.capacity + 1, n, *self.obs_shape), self.obs_dtype)
        self.store = {"actions": np.zeros((self.capacity, n), np.int64),
                      "rewards": np.zeros((self.capacity, n), np.float64),
                      "terminated": np.zeros((self.capacity, n), bool),
                      "truncated": np.zeros((self.capacity, n), bool),
                      "real": np.zeros((self.capacity, n), bool)}
        self.steps = 0
"""), (_LEN, """\
        return int(self.store["real"][: min(self.steps, self.capacity)].sum())
"""), (_ADD, """\
        t = self.steps
        row = t % self.capacity
        self.frames[t % (self.capacity + 1)] = obs
        self.frames[(t + 1) % (self.capacity + 1)] = next_obs
        for key, value in (("actions", actions), ("rewards", rewards),
                           ("terminated", terminated), ("truncated", truncated)):
            self.store[key][row] = value
        real = ~np.asarray(autoreset, dtype=bool)
        self.store["real"][row] = real
        self.steps += 1
        return int(real.sum())
"""), (_SAMPLE, """\
        held = min(self.steps, self.capacity)
        rows, envs = np.empty(0, np.int64), np.empty(0, np.int64)
        while rows.size < batch_size:  # draw (row, sub-env) uniformly, keep the transitions
            r = self.rng.integers(0, held, size=batch_size)
            e = self.rng.integers(0, self.n_envs, size=batch_size)
            keep = self.store["real"][r, e]
            rows, envs = np.concatenate([rows, r[keep]]), np.concatenate([envs, e[keep]])
        rows, envs = rows[:batch_size], envs[:batch_size]
        newest = self.steps - 1
        t = newest - (newest - rows) % self.capacity  # the step each row holds
        out = {key: self.store[key][rows, envs]
               for key in ("actions", "rewards", "terminated", "truncated")}
        out["obs"] = self.frames[t % (self.capacity + 1), envs]
        out["next_obs"] = self.frames[(t + 1) % (self.capacity + 1), envs]
        return out
""")),
    _rewrite("torch tensors as storage, a torch Generator for the draws", "replay", (_INIT, """\
        def empty(*shape, dtype):
            return torch.from_numpy(np.zeros(shape, dtype))

        rows = self.capacity + 1
        self.obs = empty(rows, self.n_envs, *self.obs_shape, dtype=self.obs_dtype)
        self.actions = empty(rows, self.n_envs, dtype=np.int64)
        self.rewards = empty(rows, self.n_envs, dtype=np.float32)
        self.terminated = empty(rows, self.n_envs, dtype=bool)
        self.truncated = empty(rows, self.n_envs, dtype=bool)
        self.whole = empty(rows, self.n_envs, dtype=bool)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.row = 0
"""), (_LEN, """\
        return int(self.whole.sum())
"""), (_ADD, """\
        nxt = (self.row + 1) % (self.capacity + 1)
        self.obs[self.row] = torch.as_tensor(np.asarray(obs, dtype=self.obs_dtype))
        self.obs[nxt] = torch.as_tensor(np.asarray(next_obs, dtype=self.obs_dtype))
        self.actions[self.row] = torch.as_tensor(np.asarray(actions, dtype=np.int64))
        self.rewards[self.row] = torch.as_tensor(np.asarray(rewards, dtype=np.float32))
        self.terminated[self.row] = torch.as_tensor(np.asarray(terminated, dtype=bool))
        self.truncated[self.row] = torch.as_tensor(np.asarray(truncated, dtype=bool))
        fresh = ~torch.as_tensor(np.asarray(autoreset, dtype=bool))
        self.whole[self.row] = fresh
        self.whole[nxt] = False
        self.row = nxt
        return int(fresh.sum())
"""), (_SAMPLE, """\
        entries = torch.nonzero(self.whole)  # (k, 2): row, sub-env
        picks = entries[torch.randint(len(entries), (batch_size,), generator=self.generator)]
        rows, envs = picks[:, 0], picks[:, 1]
        after = (rows + 1) % (self.capacity + 1)
        return {"obs": self.obs[rows, envs], "actions": self.actions[rows, envs],
                "rewards": self.rewards[rows, envs], "next_obs": self.obs[after, envs],
                "terminated": self.terminated[rows, envs],
                "truncated": self.truncated[rows, envs]}
""")),
]

TARGET = [
    _rewrite("load_state_dict, lerp_, np.interp, and lab 06's epsilon_greedy row by row",
             "target", (_HARD, """\
    target.load_state_dict(online.state_dict())
"""), (_POLYAK, """\
    with torch.no_grad():
        source = online.state_dict()
        for name, t in target.state_dict().items():
            if t.is_floating_point():
                t.lerp_(source[name], tau)
            else:
                t.copy_(source[name])
"""), (_EPSILON, """\
    return float(np.interp(step, [0, max(duration, 1e-12)], [start, end]))
"""), (_ACT, """\
    with torch.no_grad():
        q = q_net(torch.as_tensor(np.asarray(obs), dtype=torch.float32)).numpy()
    actions = np.empty(len(q), dtype=np.int64)
    for i, row in enumerate(q):
        if rng.random() < epsilon:
            actions[i] = rng.integers(len(row))
        else:
            actions[i] = int(np.argmax(row))
    return actions
""")),
    _rewrite("parameters and buffers walked apart, min() for the schedule, random actions "
             "drawn only for the exploring rows", "target", (_HARD, """\
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters()):
            t.copy_(o)
        for t, o in zip(target.buffers(), online.buffers()):
            t.copy_(o)
"""), (_POLYAK, """\
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters()):
            t.copy_(tau * o + (1 - tau) * t)
        for t, o in zip(target.buffers(), online.buffers()):
            if torch.is_floating_point(t):
                t.copy_(tau * o + (1 - tau) * t)
            else:
                t.copy_(o)
"""), (_EPSILON, """\
    fraction = 1.0 if duration == 0 else min(max(step, 0) / duration, 1.0)
    return float(start + fraction * (end - start))
"""), (_ACT, """\
    with torch.no_grad():
        actions = q_net(torch.as_tensor(np.asarray(obs)).float()).argmax(dim=1).numpy()
    actions = actions.astype(np.int64)
    explore = rng.random(len(actions)) < epsilon
    n_actions = q_net(torch.as_tensor(np.asarray(obs[:1])).float()).shape[1]
    actions[explore] = rng.integers(0, n_actions, size=int(explore.sum()))
    return actions
""")),
]

DQN = [
    _rewrite("a next-sync counter, batches turned into tensors first, zero_grad(set_to_none="
             "False)", "dqn", (
                 "        if steps // target_update > before // target_update:\n",
                 "        if steps >= next_sync:\n"
                 "            next_sync += target_update * ((steps - next_sync) // target_update"
                 " + 1)\n"),
             ("    steps, calls, updates = 0, 0, 0\n",
              "    steps, calls, updates = 0, 0, 0\n    next_sync = target_update\n"),
             ("                loss = dqn_loss(q_net, target_net, buffer.sample(batch_size), "
              "gamma, double,\n                                delta)\n"
              "                optimizer.zero_grad()\n",
              "                batch = {k: torch.as_tensor(v) for k, v in "
              "buffer.sample(batch_size).items()}\n"
              "                loss = dqn_loss(q_net, target_net, batch, gamma, double, delta)\n"
              "                optimizer.zero_grad(set_to_none=False)\n")),
    _rewrite("episode bookkeeping in a Python loop over the sub-envs", "dqn", (
        "        real = ~autoreset\n"
        "        episode_return += np.where(real, rewards, 0.0)\n"
        "        episode_length += real\n",
        "        real = ~autoreset\n"
        "        for i in range(n_envs):\n"
        "            if real[i]:\n"
        "                episode_return[i] += float(rewards[i])\n"
        "                episode_length[i] += 1\n"),),
]

ALTERNATIVES = TARGETS + DQN_LOSS + FQI + REPLAY + TARGET + DQN
