"""Correct alternative solutions for lab 07, each as an edit of the reference solution cell.

See ``tests/alternatives/__init__.py`` for what an :class:`Alternative` holds and how the tests
use it. Several cells hold more than one solution block (``reference_bodies`` gives them in
order): ``targets`` holds ``td_target``, ``double_td_target`` and ``huber_loss``; ``replay``
holds the four methods of ``ReplayBuffer`` and ``store_step``; ``target`` holds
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
_INIT, _LEN, _ADD, _SAMPLE, _STORE = _BODIES["replay"]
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
    _rewrite("a dict of arrays and a full flag; a vectorized store_step", "replay", (_INIT, """\
        shapes = {"obs": (self.obs_shape, self.obs_dtype),
                  "next_obs": (self.obs_shape, self.obs_dtype), "actions": ((), np.int64),
                  "rewards": ((), np.float64), "terminated": ((), bool), "truncated": ((), bool)}
        self.store = {k: np.zeros((self.capacity, *shape), dtype)
                      for k, (shape, dtype) in shapes.items()}
        self.cursor = 0
        self.full = False
"""), (_LEN, """\
        return self.capacity if self.full else self.cursor
"""), (_ADD, """\
        for key, value in zip(BATCH_KEYS, (obs, action, reward, next_obs, terminated, truncated)):
            self.store[key][self.cursor] = value
        self.cursor += 1
        if self.cursor == self.capacity:
            self.cursor, self.full = 0, True
"""), (_SAMPLE, """\
        picks = self.rng.choice(len(self), size=batch_size, replace=True)
        return {key: self.store[key][picks].copy() for key in BATCH_KEYS}
"""), (_STORE, """\
    live = np.flatnonzero(~np.asarray(autoreset, dtype=bool))
    for i in live:
        buffer.add(obs[i], int(actions[i]), float(rewards[i]), next_obs[i],
                   bool(terminated[i]), bool(truncated[i]))
    return int(live.size)
""")),
    _rewrite("torch tensors as storage, a torch Generator for the draws", "replay", (_INIT, """\
        def empty(shape, dtype):
            return torch.from_numpy(np.zeros((self.capacity, *shape), dtype))

        self.obs = empty(self.obs_shape, self.obs_dtype)
        self.next_obs = empty(self.obs_shape, self.obs_dtype)
        self.actions = empty((), np.int64)
        self.rewards = empty((), np.float32)
        self.terminated = empty((), bool)
        self.truncated = empty((), bool)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.added = 0
"""), (_LEN, """\
        return min(self.added, self.capacity)
"""), (_ADD, """\
        i = self.added % self.capacity
        self.obs[i] = torch.from_numpy(np.array(obs, dtype=self.obs_dtype))
        self.next_obs[i] = torch.from_numpy(np.array(next_obs, dtype=self.obs_dtype))
        self.actions[i] = int(action)
        self.rewards[i] = float(reward)
        self.terminated[i] = bool(terminated)
        self.truncated[i] = bool(truncated)
        self.added += 1
"""), (_SAMPLE, """\
        rows = torch.randint(len(self), (batch_size,), generator=self.generator)
        return {"obs": self.obs[rows], "actions": self.actions[rows],
                "rewards": self.rewards[rows], "next_obs": self.next_obs[rows],
                "terminated": self.terminated[rows], "truncated": self.truncated[rows]}
"""), (_STORE, """\
    added = 0
    for i, skip in enumerate(autoreset):
        if not skip:
            buffer.add(obs[i], actions[i], rewards[i], next_obs[i], terminated[i],
                       truncated[i])
            added = added + 1
    return added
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
