"""Catalogue of common mistakes in lab 07, each as an edit of the reference solution cell.

See ``tests/mutants/__init__.py`` for what a :class:`Mutant` holds and how the tests use it.
"""

from __future__ import annotations

from tests.mutants import Mutant

_SYNC = """        if steps // target_update > before // target_update:
            if tau >= 1.0:"""
_NO_GRAD = """    with torch.no_grad():  # the target is a constant: no gradient flows into it
        next_target = target_net(next_obs)
        if double:
            y = double_td_target(rewards, terminated, q_net(next_obs), next_target, gamma)
        else:
            y = td_target(rewards, terminated, next_target, gamma)
"""

_DETACHED_NOT = """    next_target = target_net(next_obs)
    if double:
        y = double_td_target(rewards, terminated, q_net(next_obs), next_target, gamma)
    else:
        y = td_target(rewards, terminated, next_target, gamma)
"""

MUTANTS = [
    # (a) the targets and the Huber loss
    Mutant("TD target bootstraps through terminated transitions", "targets",
           (("    alive = 1.0 - terminated.to(next_q.dtype)\n",
             "    alive = torch.ones_like(best)\n"),),
           "bootstraps through terminated", "check_targets"),
    Mutant("TD target with the max over the batch axis", "targets",
           (("best = next_q.max(dim=1).values", "best = next_q.max(dim=0).values"),),
           "batch axis", "check_targets"),
    Mutant("TD target without gamma", "targets",
           (("return rewards.to(next_q.dtype) + gamma * alive * best",
             "return rewards.to(next_q.dtype) + alive * best"),),
           "leaves out gamma", "check_targets"),
    Mutant("Double DQN target that chooses with the target network (plain DQN)", "targets",
           (("choice = next_q_online.argmax(dim=1, keepdim=True)",
             "choice = next_q_target.argmax(dim=1, keepdim=True)"),),
           "chooses and evaluates the next action with the target network", "check_targets"),
    Mutant("Double DQN target that chooses and evaluates with the online network", "targets",
           (("chosen = next_q_target.gather(1, choice).squeeze(1)",
             "chosen = next_q_online.gather(1, choice).squeeze(1)"),),
           "with the online network", "check_targets"),
    Mutant("Double DQN target with the roles swapped", "targets",
           (("choice = next_q_online.argmax(dim=1, keepdim=True)",
             "choice = next_q_target.argmax(dim=1, keepdim=True)"),
            ("chosen = next_q_target.gather(1, choice).squeeze(1)",
             "chosen = next_q_online.gather(1, choice).squeeze(1)")),
           "swaps the roles", "check_targets"),
    Mutant("mean squared error where Huber is asked for", "targets",
           (("return (0.5 * quadratic ** 2 + delta * (error - quadratic)).mean()",
             "return ((pred - target) ** 2).mean()"),),
           "mean squared error", "check_targets"),
    Mutant("Huber loss with delta fixed at 1", "targets",
           (("quadratic = torch.clamp(error, max=delta)", "quadratic = torch.clamp(error, max=1.0)"),
            ("return (0.5 * quadratic ** 2 + delta * (error - quadratic)).mean()",
             "return (0.5 * quadratic ** 2 + 1.0 * (error - quadratic)).mean()")),
           "uses delta = 1", "check_targets"),
    Mutant("Huber loss as smooth_l1_loss(beta=delta)", "targets",
           (("return (0.5 * quadratic ** 2 + delta * (error - quadratic)).mean()",
             "return torch.nn.functional.smooth_l1_loss(pred, target, beta=delta)"),),
           "smooth_l1_loss", "check_targets"),
    Mutant("Huber loss summed over the batch", "targets",
           (("return (0.5 * quadratic ** 2 + delta * (error - quadratic)).mean()",
             "return (0.5 * quadratic ** 2 + delta * (error - quadratic)).sum()"),),
           "sums over the batch", "check_targets"),
    # (b) the DQN loss
    Mutant("targets from the online network (no target network)", "dqn_loss",
           (("next_target = target_net(next_obs)", "next_target = q_net(next_obs)"),),
           "online network's values of next_obs", "check_dqn_loss"),
    Mutant("targets not detached", "dqn_loss",
           ((_NO_GRAD, _DETACHED_NOT),),
           "the gradient reaches target_net", "check_dqn_loss"),
    Mutant("truncated transitions treated as terminal in the loss", "dqn_loss",
           (("y = td_target(rewards, terminated, next_target, gamma)",
             "y = td_target(rewards, terminated | torch.as_tensor(batch[\"truncated\"]), "
             "next_target, gamma)"),),
           "treats truncated transitions as terminal", "check_dqn_loss"),
    Mutant("max_a Q(s, a) instead of the action taken", "dqn_loss",
           (("q = q_net(obs).gather(1, actions[:, None]).squeeze(1)",
             "q = q_net(obs).max(dim=1).values"),),
           "of the action taken", "check_dqn_loss"),
    Mutant("MSE in the DQN loss", "dqn_loss",
           (("return huber_loss(q, y, delta)", "return ((q - y) ** 2).mean()"),),
           "mean squared error", "check_dqn_loss"),
    Mutant("double=True ignored", "dqn_loss",
           (("y = double_td_target(rewards, terminated, q_net(next_obs), next_target, gamma)",
             "y = td_target(rewards, terminated, next_target, gamma)"),),
           "still takes the target network's own max", "check_dqn_loss"),
    Mutant("delta not passed to the Huber loss", "dqn_loss",
           (("return huber_loss(q, y, delta)", "return huber_loss(q, y)"),),
           "it ignores delta", "check_dqn_loss"),
    # (c) fitted Q iteration
    Mutant("FQI bootstraps through terminated transitions", "fqi",
           (("alive = 1.0 - np.asarray(data[\"terminated\"], dtype=np.float64)",
             "alive = np.ones(len(rewards))"),),
           "bootstraps through terminated", "check_fqi"),
    Mutant("FQI treats truncation as termination", "fqi",
           (("alive = 1.0 - np.asarray(data[\"terminated\"], dtype=np.float64)",
             "alive = 1.0 - (np.asarray(data[\"terminated\"]) | np.asarray(data[\"truncated\"]))"
             ".astype(np.float64)"),),
           "treats truncated transitions as terminal", "check_fqi"),
    Mutant("FQI evaluates Q at obs instead of next_obs", "fqi",
           (("q.predict(data[\"next_obs\"])", "q.predict(data[\"obs\"])"),),
           "evaluates Q at obs", "check_fqi"),
    Mutant("FQI computes the targets once, before the loop", "fqi",
           (("    for _ in range(n_iterations):\n"
             "        next_q = np.asarray(q.predict(data[\"next_obs\"]), dtype=np.float64)\n",
             "    next_q = np.asarray(q.predict(data[\"next_obs\"]), dtype=np.float64)\n"
             "    for _ in range(n_iterations):\n"),),
           "every iteration's targets are the first iteration's", "check_fqi"),
    Mutant("FQI with one max over the whole batch", "fqi",
           (("next_q.max(axis=1)", "next_q.max()"),),
           "one max over the whole batch", "check_fqi"),
    # (d) the replay buffer and store_step
    Mutant("replay samples only the newest transitions", "replay",
           (("rows = self.rng.integers(0, self.size, size=batch_size)",
             "rows = (self.position - 1 - self.rng.integers(0, min(self.size, 3), "
             "size=batch_size)) % self.capacity"),),
           "not only the newest", "check_replay"),
    Mutant("replay position that never wraps around", "replay",
           (("self.position = (i + 1) % self.capacity",
             "self.position = min(i + 1, self.capacity - 1)"),),
           "no longer holds", "check_replay"),
    Mutant("len counts every add, past capacity", "replay",
           (("self.size = min(self.size + 1, self.capacity)", "self.size = self.size + 1"),),
           "at most capacity", "check_replay"),
    Mutant("observations stored as float32 whatever their dtype", "replay",
           (("self.obs = np.zeros((self.capacity, *self.obs_shape), self.obs_dtype)\n"
             "        self.next_obs = np.zeros((self.capacity, *self.obs_shape), self.obs_dtype)",
             "self.obs = np.zeros((self.capacity, *self.obs_shape), np.float32)\n"
             "        self.next_obs = np.zeros((self.capacity, *self.obs_shape), np.float32)"),),
           "in their own dtype", "check_replay"),
    Mutant("replay sampled with numpy's global generator", "replay",
           (("rows = self.rng.integers(0, self.size, size=batch_size)",
             "rows = np.random.randint(0, self.size, size=batch_size)"),),
           "made from the seed", "check_replay"),
    Mutant("next_obs sampled at other indexes than obs", "replay",
           (("\"next_obs\": self.next_obs[rows]",
             "\"next_obs\": self.next_obs[self.rng.integers(0, self.size, size=batch_size)]"),),
           "the next_obs of another", "check_replay"),
    Mutant("the autoreset step stored as a transition", "replay",
           (("        if autoreset[i]:\n            continue\n", ""),),
           "autoreset step", "check_replay"),
    Mutant("store_step merges truncated into terminated", "replay",
           (("next_obs[i], terminated[i], truncated[i])",
             "next_obs[i], terminated[i] or truncated[i], truncated[i])"),),
           "terminated | truncated", "check_replay"),
    # (e) the target network, ε and acting
    Mutant("hard update that shares the online network's tensors", "target",
           (("        for t, o in zip(target.state_dict().values(), online.state_dict().values(),\n"
             "                        strict=True):\n            t.copy_(o)\n",
             "        for t, o in zip(target.parameters(), online.parameters(), strict=True):\n"
             "            t.data = o.data\n"),),
           "share tensors", "check_target"),
    Mutant("hard update of the parameters only, not the buffers", "target",
           (("        for t, o in zip(target.state_dict().values(), online.state_dict().values(),\n"
             "                        strict=True):\n            t.copy_(o)\n",
             "        for t, o in zip(target.parameters(), online.parameters(), strict=True):\n"
             "            t.copy_(o)\n"),),
           "must be copied too", "check_target"),
    Mutant("hard update copies the target into the online network", "target",
           (("                        strict=True):\n            t.copy_(o)\n",
             "                        strict=True):\n            o.copy_(t)\n"),),
           "changed the online network", "check_target"),
    Mutant("Polyak averaging with tau and 1 - tau swapped", "target",
           (("t.mul_(1.0 - tau).add_(o, alpha=tau)", "t.mul_(tau).add_(o, alpha=1.0 - tau)"),),
           "the other way round", "check_target"),
    Mutant("Polyak averaging that rebinds instead of updating in place", "target",
           (("t.mul_(1.0 - tau).add_(o, alpha=tau)", "t = tau * o + (1 - tau) * t"),),
           "left the target as it was", "check_target"),
    Mutant("ε never decays", "target",
           (("    if duration == 0 or step >= duration:\n        return float(end)\n"
             "    return float(start + (end - start) * max(step, 0) / duration)\n",
             "    return float(start)\n"),),
           "never decays", "check_target"),
    Mutant("ε decays to 0 instead of end", "target",
           (("return float(start + (end - start) * max(step, 0) / duration)",
             "return float(start * (1 - max(step, 0) / duration))"),
            ("    if duration == 0 or step >= duration:\n        return float(end)\n",
             "    if duration == 0 or step >= duration:\n        return 0.0\n")),
           "falls to 0", "check_target"),
    Mutant("ε keeps falling past duration", "target",
           (("    if duration == 0 or step >= duration:\n",
             "    if duration == 0:\n"),),
           "goes on falling past duration", "check_target"),
    Mutant("random action that leaves out the greedy one", "target",
           (("random_actions = rng.integers(0, q.shape[1], size=len(greedy))",
             "random_actions = (greedy + 1 + rng.integers(0, q.shape[1] - 1, size=len(greedy)))"
             " % q.shape[1]"),),
           "leaves out the greedy one", "check_target"),
    Mutant("one coin flip for the whole batch", "target",
           (("explore = rng.random(len(greedy)) < epsilon",
             "explore = np.full(len(greedy), rng.random() < epsilon)"),),
           "Flip one coin per row", "check_target"),
    Mutant("ε-greedy coin from numpy's global generator", "target",
           (("explore = rng.random(len(greedy)) < epsilon",
             "explore = np.random.random(len(greedy)) < epsilon"),),
           "draw every random number from rng", "check_target"),
    Mutant("act with the argmin", "target",
           (("greedy = q.argmax(dim=1)", "greedy = q.argmin(dim=1)"),),
           "argmin", "check_target"),
    # (f) the loop
    Mutant("target network never synced", "dqn",
           ((_SYNC, _SYNC.replace("if steps // target_update > before // target_update:",
                                  "if False:")),),
           "cross a multiple of target_update", "check_dqn"),
    Mutant("target network synced after every step", "dqn",
           ((_SYNC, _SYNC.replace("if steps // target_update > before // target_update:",
                                  "if True:")),),
           "synced too often", "check_dqn"),
    Mutant("the online network passed as the target network", "dqn",
           (("loss = dqn_loss(q_net, target_net, buffer.sample(batch_size), gamma, double,",
             "loss = dqn_loss(q_net, q_net, buffer.sample(batch_size), gamma, double,"),),
           "the online network itself", "check_dqn"),
    Mutant("ε never decays in the loop", "dqn",
           (("epsilon = linear_epsilon(steps, eps_start, eps_end, eps_duration)",
             "epsilon = linear_epsilon(0, eps_start, eps_end, eps_duration)"),),
           "never decays", "check_dqn"),
    Mutant("the loop stores autoreset steps", "dqn",
           (("added = store_step(buffer, obs, actions, rewards, next_obs, terminated, truncated,\n"
             "                           autoreset)",
             "added = store_step(buffer, obs, actions, rewards, next_obs, terminated, truncated,\n"
             "                           np.zeros(n_envs, bool))"),),
           "exactly when the previous call ended its episode", "check_dqn"),
    Mutant("learning before learning_starts", "dqn",
           (("if steps >= learning_starts and calls % train_freq == 0:",
             "if calls % train_freq == 0:"),),
           "learning_starts", "check_dqn"),
    Mutant("no optimizer step", "dqn",
           (("                optimizer.step()\n", ""),),
           "take an optimizer step", "check_dqn"),
    Mutant("double ignored by the loop", "dqn",
           (("buffer.sample(batch_size), gamma, double,", "buffer.sample(batch_size), gamma, False,"),),
           "the loop was called with double", "check_dqn"),
    Mutant("gamma fixed at 0.99 in the loop", "dqn",
           (("buffer.sample(batch_size), gamma, double,", "buffer.sample(batch_size), 0.99, double,"),),
           "the loop was called with gamma", "check_dqn"),
    Mutant("acting on the first observation forever", "dqn",
           (("        obs = next_obs\n", ""),),
           "previous call's next_obs", "check_dqn"),
    Mutant("hard updates whatever tau", "dqn",
           (("            if tau >= 1.0:\n                hard_update", "            if True:\n"
             "                hard_update"),),
           "with tau=0.3 it uses polyak_update", "check_dqn"),
]
