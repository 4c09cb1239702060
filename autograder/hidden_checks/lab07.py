"""Hidden checks for lab 07: further cases that students don't see in their notebook, and the
oracles the visible checks ask for by name.

The hidden cases reuse the visible checks' machinery on settings the visible checks leave out:
wider batches and float32 flags, a Huber delta far from 1, larger networks, a larger MDP for
fitted Q iteration and a network fitted on CartPole data, buffers of capacity 1 and of integer
observations over three sub-envs, other taus and schedules, and the loop with Double DQN,
Polyak averaging and three sub-envs.
"""

from __future__ import annotations

import math

import numpy as np

from rlcourse.bridge import in_kernel
from rlcourse.checks import call, register
from rlcourse.checks.lab07 import (
    LEARNING,
    LEARNING_STEPS,
    STRUCTURE,
    THRESHOLD,
    huber_case,
    proportional_mdp,
    run_act,
    run_buffer_memory,
    run_buffer_seed,
    run_buffer_wraparound,
    run_double_td_target,
    run_dqn,
    run_dqn_loss,
    run_fqi,
    run_hard_update,
    run_huber,
    run_polyak_update,
    run_td_target,
    target_case,
    transition_batch,
    update_specs,
)
from rlcourse.checks.oracles import oracle_def
from rlcourse.checks.toolkit import fmt
from rlcourse.portable import fail
from rlcourse.probes import FittedQRun, course_q_network, module_state

# ---------------------------------------------------------------------------------------------
# Oracles: the definitions, literally, and what known mistakes give
# ---------------------------------------------------------------------------------------------


def _distinct(want, mistakes, tol: float = 1e-9):
    want = np.asarray(want, dtype=np.float64)
    return [(np.asarray(m, dtype=np.float64), t) for m, t in mistakes
            if np.shape(m) != want.shape or not np.allclose(m, want, atol=tol, rtol=0)]


@oracle_def("lab07.td_target")
def td_target_oracle(rewards, terminated, next_q, gamma):
    """``r + gamma (1 - terminated) max_a' next_q``, and what known mistakes give."""
    r = rewards.double().numpy()
    done = terminated.double().numpy()
    q = next_q.double().numpy()
    best = q.max(axis=1)
    want = r + gamma * (1 - done) * best
    mistakes = [
        (r + gamma * best, "it bootstraps through terminated transitions: a terminal state has "
                           "no future, so multiply the bootstrap by (1 - terminated)"),
        (r + gamma * done * best, "it bootstraps only where terminated is True; multiply by "
                                  "(1 - terminated)"),
        (r + (1 - done) * best, "it leaves out gamma"),
        (r + gamma * (1 - done) * q.mean(axis=1), "it averages next_q over the actions; the "
                                                  "target takes the max"),
        (r + gamma * (1 - done) * q.min(axis=1), "it takes the min over the actions; the "
                                                 "target takes the max"),
        (r + gamma * (1 - done) * q.max(), "it takes one max over the whole table; take it "
                                           "over the actions of each row, next_q.max(dim=1)"),
        (r + gamma * (1 - done) * q[:, 0], "it uses the first action's value; take the max "
                                           "over the actions"),
    ]
    if q.shape[0] == q.shape[1]:
        mistakes.append((r + gamma * (1 - done) * q.max(axis=0), "it takes the max over the "
                         "batch axis (dim 0); take it over the actions, next_q.max(dim=1), one "
                         "value per row"))
    return want, _distinct(want, mistakes)


@oracle_def("lab07.double_td_target")
def double_td_target_oracle(rewards, terminated, online, target, gamma):
    """Double DQN's target, and what known mistakes give."""
    r = rewards.double().numpy()
    done = terminated.double().numpy()
    qo, qt = online.double().numpy(), target.double().numpy()
    rows = np.arange(len(r))
    pick_online, pick_target = qo.argmax(axis=1), qt.argmax(axis=1)
    want = r + gamma * (1 - done) * qt[rows, pick_online]
    mistakes = [
        (r + gamma * (1 - done) * qt.max(axis=1), "it chooses and evaluates the next action "
         "with the target network, which is DQN's target: choose with next_q_online's argmax, "
         "evaluate with next_q_target"),
        (r + gamma * (1 - done) * qo.max(axis=1), "it chooses and evaluates the next action with "
         "the online network, so the max's upward bias stays: choose with next_q_online, "
         "evaluate with next_q_target"),
        (r + gamma * (1 - done) * qo[rows, pick_target], "it swaps the roles: the online "
         "network chooses (argmax) and the target network evaluates"),
        (r + gamma * qt[rows, pick_online], "it bootstraps through terminated transitions: "
                                            "multiply the bootstrap by (1 - terminated)"),
        (r + (1 - done) * qt[rows, pick_online], "it leaves out gamma"),
    ]
    return want, _distinct(want, mistakes)


@oracle_def("lab07.huber_loss")
def huber_oracle(pred, target, delta):
    """The mean Huber loss, its gradient in ``pred``, and what known mistakes give."""
    import torch

    e = (pred.double() - target.double()).numpy()
    a = np.abs(e)

    def huber(d):
        return float(np.where(a <= d, 0.5 * e**2, d * (a - 0.5 * d)).mean())

    want = huber(delta)
    grad = np.clip(e, -delta, delta) / e.size
    smooth = float(torch.nn.functional.smooth_l1_loss(pred.double(), target.double(),
                                                      beta=delta))
    mistakes = [
        (float((e**2).mean()), "that is the mean squared error; the Huber loss is quadratic "
                               "only where |e| <= delta and linear beyond"),
        (float((0.5 * e**2).mean()), "that is half the mean squared error; beyond delta the "
                                     "Huber loss grows linearly, delta (|e| - delta / 2)"),
        (huber(1.0), f"it uses delta = 1, not the delta it was given ({delta:g})"),
        (smooth, "that is torch's smooth_l1_loss with beta = delta, which is the Huber loss "
                 "divided by delta; use torch.nn.functional.huber_loss(..., delta=delta) or "
                 "write it out"),
        (float(np.where(a <= delta, 0.5 * e**2, delta * (a - 0.5 * delta)).sum()),
         "it sums over the batch; take the mean"),
        (float(a.mean()), "that is the mean absolute error"),
        (float(np.where(a <= delta, 0.5 * e**2, delta * a).mean()), "beyond delta it is "
         "delta |e|; subtract delta^2 / 2 so the two pieces meet at |e| = delta"),
    ]
    return want, grad, [(m, t) for m, t in mistakes if not math.isclose(m, want, rel_tol=1e-9)]


@oracle_def("lab07.dqn_loss")
def dqn_loss_oracle(specs, batch, gamma, double, delta):
    """The DQN loss with two course networks, its gradient in the online network's parameters,
    and what known mistakes give."""
    import torch

    online, target = (course_q_network(**spec) for spec in specs)
    obs, next_obs = batch["obs"].float(), batch["next_obs"].float()
    actions = batch["actions"].long()
    r = batch["rewards"].double()
    term = batch["terminated"].double()
    trunc = batch["truncated"].double()
    q_all = online(obs)
    q = q_all.gather(1, actions[:, None]).squeeze(1)
    with torch.no_grad():
        nt = target(next_obs).double()
        no = online(next_obs).double()
    rows = torch.arange(len(r))

    def y(table_eval, table_choose, done):
        pick = table_choose.argmax(dim=1)
        return r + gamma * (1 - done) * table_eval[rows, pick]

    def huber(pred, tgt, d=delta):
        e = (pred.double() - tgt).abs()
        return torch.where(e <= d, 0.5 * e**2, d * (e - 0.5 * d)).mean()

    want_y = y(nt, no if double else nt, term)
    loss = huber(q, want_y)
    grads = torch.autograd.grad(loss, list(online.parameters()))
    qd = q.detach()
    other_y = y(nt, nt if double else no, term)
    mistakes = [
        (huber(qd, y(no, no, term)), "its target uses the online network's values of next_obs; "
         "DQN's target evaluates next_obs with target_net, the lagged copy"),
        (huber(qd, y(nt, nt if not double else no, torch.clamp(term + trunc, max=1))),
         "it treats truncated transitions as terminal (terminated | truncated): a time limit "
         "is not a terminal state, so the target must bootstrap there"),
        (huber(qd, y(nt, nt if not double else no, torch.zeros_like(term))),
         "it bootstraps through terminated transitions: pass batch['terminated']"),
        (huber(q_all.detach().double().max(dim=1).values, want_y), "it uses max_a Q(s, a), not "
         "Q(s, a) of the action taken: gather the actions column, "
         "q_net(obs).gather(1, actions[:, None])"),
        (float(((qd.double() - want_y) ** 2).mean()), "it uses the mean squared error; the DQN "
         "loss here is huber_loss(..., delta)"),
        (huber(qd, want_y, 1.0), f"it ignores delta: pass delta={delta:g} to huber_loss"),
    ]
    if double:
        mistakes.insert(0, (huber(qd, other_y), "with double=True it still takes the target "
                            "network's own max: use double_td_target, where q_net chooses the "
                            "next action and target_net evaluates it"))
    else:
        mistakes.insert(0, (huber(qd, other_y), "with double=False it uses Double DQN's target; "
                            "use td_target on target_net(next_obs)"))
    want = float(loss)
    return want, [g.detach() for g in grads], [
        (float(m), t) for m, t in mistakes if not math.isclose(float(m), want, rel_tol=1e-7)]


@oracle_def("lab07.fqi_targets")
def fqi_targets_oracle(mdp, data, n_iterations, gamma, init):
    """The targets of each FQI iteration when the fit is exact, from ``Q_0 = init``: value
    iteration's ``Q_k = B Q_(k-1)`` computed from the MDP's tables (0 at the terminal state,
    which the data never holds as an observation, so a least-squares fit gives it 0), and what
    known mistakes give (each with the one-hot least-squares fit of its own targets)."""
    P, R, terminal = mdp.P, mdp.R, mdp.terminal
    expected_r = (P * R).sum(axis=2)
    r = np.asarray(data["rewards"], dtype=np.float64)
    s = np.asarray(data["obs"], dtype=np.int64)
    a = np.asarray(data["actions"], dtype=np.int64)
    s2 = np.asarray(data["next_obs"], dtype=np.int64)
    done = np.asarray(data["terminated"], dtype=np.float64)
    trunc = np.asarray(data["truncated"], dtype=np.float64)
    q0 = np.asarray(init, dtype=np.float64)

    def value_iteration(q):
        q_next = expected_r + gamma * P @ (q.max(axis=1) * ~terminal)
        q_next[terminal] = 0.0
        return q_next

    want, q = [], q0.copy()
    for _ in range(n_iterations):
        want.append(r + gamma * (1 - done) * q[s2].max(axis=1))
        q = value_iteration(q)

    def run(targets):
        out, q = [], q0.copy()
        for _ in range(n_iterations):
            y = targets(q)
            out.append(y)
            q = _fit(s, a, y, P.shape[:2])
        return out

    mistakes = [
        (run(lambda q: r + gamma * q[s2].max(axis=1)), "it bootstraps through terminated "
         "transitions: a terminal state has no future, so multiply by (1 - terminated)"),
        (run(lambda q: r + gamma * (1 - np.minimum(done + trunc, 1)) * q[s2].max(axis=1)),
         "it treats truncated transitions as terminal; only terminated stops the bootstrap"),
        (run(lambda q: r + gamma * (1 - done) * q[s].max(axis=1)), "it evaluates Q at obs; the "
         "bootstrap is max_a' Q(s', a') at next_obs"),
        (run(lambda q: r + (1 - done) * q[s2].max(axis=1)), "it leaves out gamma"),
        (run(lambda q: r + gamma * (1 - done) * q[s2].max()), "it takes one max over the whole "
         "batch of next-state values; take it over the actions of each row, axis=1"),
        (run(lambda q: r + gamma * (1 - done) * q[s2].mean(axis=1)), "it averages over the "
         "next actions, a backup for the uniform policy; FQI backs up with the max"),
        ([r + gamma * (1 - done) * q0[s2].max(axis=1)] * n_iterations, "every iteration's "
         "targets are the first iteration's: recompute them from q.predict(next_obs) after "
         "each fit"),
    ]
    return want, [(m, t) for m, t in mistakes
                  if not all(np.allclose(x, y) for x, y in zip(m, want, strict=True))]


def _fit(s, a, y, shape):
    """The one-hot least-squares fit: the mean target of each (s, a) in the data, 0 elsewhere."""
    sums = np.zeros(shape)
    counts = np.zeros(shape)
    np.add.at(sums, (s, np.asarray(a, dtype=np.int64)), y)
    np.add.at(counts, (s, np.asarray(a, dtype=np.int64)), 1)
    return np.divide(sums, counts, out=np.zeros(shape), where=counts > 0)


@oracle_def("lab07.polyak")
def polyak_oracle(specs, tau):
    """The target's state after a Polyak update, and what known mistakes leave there."""
    target, online = (module_state(course_q_network(**spec)) for spec in specs)

    def mix(weight):
        return {k: (weight * online[k] + (1 - weight) * target[k]) if t.is_floating_point()
                else online[k].clone() for k, t in target.items()}

    want = mix(tau)
    mistakes = [
        (mix(1 - tau), f"it weights the two the other way round: tau={tau:g} is the share of the "
                       "online network, theta_target <- tau theta_online + (1 - tau) "
                       "theta_target"),
        (mix(1.0), "it copies the online network (a hard update); average with tau"),
        (dict(target), "it left the target as it was; update the target's tensors in place "
                       "(mul_ and add_, or copy_, under no_grad)"),
    ]
    return want, mistakes


@oracle_def("lab07.linear_epsilon")
def linear_epsilon_oracle(steps, start, end, duration):
    """The schedule at ``steps``, and what known mistakes give."""
    steps = np.asarray(steps, dtype=np.float64)
    frac = np.clip(steps / max(duration, 1), 0.0, 1.0)
    want = start + (end - start) * frac
    mistakes = [
        (np.full(steps.shape, start), "ε never decays: it stays at start"),
        (start * (1 - frac), "it falls to 0, not to end"),
        (start + (end - start) * steps / max(duration, 1), "it goes on falling past duration; "
                                                           "from there on it stays at end"),
        (end + (start - end) * frac, "it rises from end to start; it falls from start to end"),
        (np.where(steps >= duration, end, start), "it jumps from start to end at duration; it "
                                                  "falls linearly on the way"),
        (start * (end / start) ** frac if start > 0 and end > 0 else np.full(steps.shape, -1.0),
         "it decays exponentially; the schedule is linear"),
    ]
    return want, _distinct(want, mistakes)


# ---------------------------------------------------------------------------------------------
# Hidden cases
# ---------------------------------------------------------------------------------------------


@register("lab07.td_target", hidden=True)
def hidden_td_target(td_target, *, seed: int = 0) -> int:
    import torch

    rng = np.random.default_rng(10_700 + seed)
    for rows, n_actions, dtype, flags, gamma in ((64, 6, torch.float32, "float", 1.0),
                                                 (9, 2, torch.float64, "bool", 0.0)):
        case = target_case(rng, rows, n_actions, dtype, flags)
        run_td_target(td_target, case, gamma, f"td_target(batch of {rows}, {n_actions} actions, "
                                              f"{flags} flags, gamma={gamma})")
    rewards, terminated, _, target = target_case(rng, 5, 3, torch.float64, "bool")
    terminated = torch.ones(5, dtype=torch.bool)
    run_td_target(td_target, (rewards, terminated, None, target), 0.99,
                  "td_target(every transition terminated, gamma=0.99)")
    return 3


@register("lab07.double_td_target", hidden=True)
def hidden_double_td_target(double_td_target, *, seed: int = 0) -> int:
    import torch

    rng = np.random.default_rng(10_710 + seed)
    for rows, n_actions, dtype, flags, gamma in ((48, 5, torch.float32, "bool", 0.99),
                                                 (1, 4, torch.float64, "float", 0.5)):
        case = target_case(rng, rows, n_actions, dtype, flags)
        run_double_td_target(double_td_target, case, gamma,
                             f"double_td_target(batch of {rows}, {n_actions} actions, "
                             f"gamma={gamma})")
    return 2


@register("lab07.huber_loss", hidden=True)
def hidden_huber_loss(huber_loss, *, seed: int = 0) -> int:
    import torch

    rng = np.random.default_rng(10_720 + seed)
    for size, delta, dtype in ((40, 0.1, torch.float32), (3, 10.0, torch.float64)):
        pred, target = huber_case(rng, size, delta, dtype)
        run_huber(huber_loss, pred, target, delta, f"huber_loss(pred ({size},), target ({size},),"
                                                   f" delta={delta}) with errors "
                                                   f"{fmt((pred - target).numpy()[:6], 2)}...")
    return 2


@register("lab07.dqn_loss", hidden=True)
def hidden_dqn_loss(dqn_loss, *, seed: int = 0) -> int:
    rng = np.random.default_rng(10_730 + seed)
    n = 0
    for double, gamma, delta in ((True, 0.99, 0.5), (False, 1.0, 3.0)):
        specs = [{"obs_dim": 6, "n_actions": 5, "hidden": (16, 16), "seed": 10_731 + seed + n},
                 {"obs_dim": 6, "n_actions": 5, "hidden": (16, 16), "seed": 11_731 + seed + n}]
        batch = transition_batch(rng, 40, 6, 5)
        run_dqn_loss(dqn_loss, specs, batch, gamma, double, delta,
                     f"dqn_loss(two networks 6 -> 16 -> 16 -> 5, batch of 40, gamma={gamma}, "
                     f"double={double}, delta={delta})")
        n += 1
    return n


def cartpole_random_data(n: int, seed: int) -> tuple[dict, float]:
    """``n`` transitions of a uniformly random policy on CartPole-v1, and its mean return."""
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")}
    obs, _ = env.reset(seed=seed)
    returns, total = [], 0.0
    episode = 0
    for _ in range(n):
        action = int(rng.integers(2))
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, reward, next_obs, terminated, truncated),
                              strict=True):
            rows[key].append(value)
        total += reward
        obs = next_obs
        if terminated or truncated:
            returns.append(total)
            total, episode = 0.0, episode + 1
            obs, _ = env.reset(seed=seed + episode)
    env.close()
    data = {k: np.asarray(v) for k, v in rows.items()}
    data["obs"] = data["obs"].astype(np.float32)
    data["next_obs"] = data["next_obs"].astype(np.float32)
    return data, float(np.mean(returns))


@register("lab07.fitted_q_iteration", hidden=True)
def hidden_fitted_q_iteration(fitted_q_iteration, *, seed: int = 0) -> int:
    rng = np.random.default_rng(10_740 + seed)
    mdp, data = proportional_mdp(rng, 8, 3, 4)
    run_fqi(fitted_q_iteration, mdp, data, 10, 0.95,
            f"fitted_q_iteration(data of {len(data['rewards'])} transitions on an 8-state MDP, "
            "q=OneHotQ(8, 3), n_iterations=10, gamma=0.95)")
    # A network fitted on data of a random policy: its greedy policy must beat that policy.
    data, behaviour = cartpole_random_data(6000, 10_741 + seed)
    spec = {"obs_dim": 4, "n_actions": 2, "hidden": (64, 64), "epochs": 2, "batch_size": 256,
            "lr": 1e-3, "seed": seed}
    describe = ("fitted_q_iteration(6000 transitions of a random policy on CartPole-v1, "
                "q=NetworkQ(4, 2, hidden=(64, 64)), n_iterations=25, gamma=0.99)")
    answer = call(in_kernel(FittedQRun(fitted_q_iteration, data, spec, 25, 0.99, "CartPole-v1",
                                       list(range(20_000 + 20 * seed, 20_000 + 20 * seed + 20)))
                            ).run, describe=describe)
    score = float(np.mean(answer["returns"]))
    if not score >= 2 * behaviour:
        fail(f"{describe}: the fitted Q's greedy policy returns {score:.1f} on average over 20 "
             f"episodes, not twice the random behaviour's {behaviour:.1f}; the course's FQI gets "
             "far more. The tabular case passed, so look at how the targets reach the fit",
             "does_not_improve_on_the_behaviour")
    return 2


@register("lab07.replay_buffer", hidden=True)
def hidden_replay_buffer(replay_buffer, *, seed: int = 0) -> int:
    n = run_buffer_wraparound(replay_buffer, seed + 100, 1, 2, 3, (2,), np.float32,
                              "ReplayBuffer(capacity=1, n_envs=2) after 3 calls of add")
    n += run_buffer_wraparound(replay_buffer, seed + 200, 10, 3, 37, (), np.int64,
                               "ReplayBuffer(capacity=10, n_envs=3, obs_shape=(), "
                               "obs_dtype=int64) after 37 calls of add")
    n += run_buffer_seed(replay_buffer, seed + 300,
                         f"ReplayBuffer(capacity=16, n_envs=2, seed={seed + 300})")
    n += run_buffer_memory(replay_buffer, seed, 12, 3, (84, 84),
                           "ReplayBuffer(capacity=12, n_envs=3, obs_shape=(84, 84), "
                           "obs_dtype=uint8)")
    return n


@register("lab07.hard_update", hidden=True)
def hidden_hard_update(hard_update, *, seed: int = 0) -> int:
    specs = [{"obs_dim": 5, "n_actions": 3, "hidden": (7, 6), "seed": 10_760 + seed,
              "norm": True},
             {"obs_dim": 5, "n_actions": 3, "hidden": (7, 6), "seed": 11_760 + seed,
              "norm": True}]
    run_hard_update(hard_update, specs, "hard_update(target, online), 5 -> 7 -> 6 -> 3 with "
                                        "BatchNorm")
    return 1


@register("lab07.polyak_update", hidden=True)
def hidden_polyak_update(polyak_update, *, seed: int = 0) -> int:
    for tau in (0.005, 1.0):
        run_polyak_update(polyak_update, update_specs(seed + 50, True), tau,
                          f"polyak_update(target, online, tau={tau}), with BatchNorm buffers")
    return 2


@register("lab07.linear_epsilon", hidden=True)
def hidden_linear_epsilon(linear_epsilon, *, seed: int = 0) -> int:
    from rlcourse.checks.lab07 import judge_vector

    for start, end, duration in ((0.5, 0.5, 100), (0.2, 0.0, 100_000 + seed)):
        steps = [0, 3, duration // 4, duration - 2, duration, 2 * duration]
        got = [float(call(linear_epsilon, s, start, end, duration,
                          describe=f"linear_epsilon({s}, {start}, {end}, {duration})"))
               for s in steps]
        from rlcourse.checks.oracles import oracle

        want, mistakes = oracle("lab07.linear_epsilon", steps, start, end, duration)
        judge_vector(np.array(got), want, mistakes,
                     f"linear_epsilon(step, start={start}, end={end}, duration={duration}) at "
                     f"steps {steps}", "from start at step 0 to end at duration, then end",
                     1e-9)
    return 2


@register("lab07.act", hidden=True)
def hidden_act(act, *, seed: int = 0) -> int:
    rng = np.random.default_rng(10_780 + seed)
    spec = {"obs_dim": 2, "n_actions": 2, "hidden": (), "seed": 10_781 + seed}
    states = rng.normal(size=(2, 2)).astype(np.float32)
    obs = np.repeat(states, 2000, axis=0)
    for epsilon in (0.05, 0.9):
        run_act(act, spec, obs, epsilon, seed + 7,
                f"act(q_net with 2 actions, obs (4000, 2): 2 states, epsilon={epsilon}, rng)")
    return 2


@register("lab07.dqn", hidden=True)
def hidden_dqn(dqn, *, seed: int = 0) -> int:
    settings = dict(STRUCTURE, n_envs=3, double=False, tau=0.3, target_update=4, delta=2.0,
                    gradient_steps=1, train_freq=3, gamma=0.9, eps_end=0.2,
                    env_kwargs={"max_episode_steps": 20})
    run_dqn(dqn, "CartPole-v1", 300, seed + 1, settings, None)
    # Double DQN's target, replayed against the definition, with the same other settings.
    run_dqn(dqn, "CartPole-v1", 300, seed + 2, dict(settings, double=True), None)
    run_dqn(dqn, "CartPole-v1", LEARNING_STEPS, seed + 1000, LEARNING, THRESHOLD,
            structure=False)
    return 3
