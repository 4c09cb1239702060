"""Hidden checks for lab 08: further cases that students don't see in their notebook, and the
oracles the visible checks ask for by name.

The hidden cases reuse the visible checks' machinery on settings the visible checks leave out:
one sub-env, longer batches with a continuation, a single-column and a single-row grid, gamma
= 1 with lambda = 1, k = T exactly, other shapes and offsets for the running statistics, and
a scaler with many short episodes.
"""

from __future__ import annotations

import numpy as np

from rlcourse.checks import register
from rlcourse.checks.lab08 import (
    _describe_grid,
    _split,
    collect_scripts,
    grid_case,
    run_agree,
    run_collect_same_step,
    run_gae,
    run_kstep,
    run_reward_scaler,
    run_rms_batches,
    run_rms_frozen,
    run_rms_merge,
    scaler_batches,
)
from rlcourse.checks.oracles import oracle_def

# ---------------------------------------------------------------------------------------------
# Oracles: lab 03's one-dimensional definitions column by column, and what mistakes give
# ---------------------------------------------------------------------------------------------


def _distinct(want, mistakes, tol: float = 1e-9):
    want = np.asarray(want, dtype=np.float64)
    return [(np.asarray(m, dtype=np.float64), t) for m, t in mistakes
            if np.shape(m) != want.shape or not np.allclose(m, want, atol=tol, rtol=0)]


def _columns(fn, rewards, values, next_values, terminated, truncated, *params):
    """``fn`` of lab 03 (one episode sequence, ending at its last step) on every column; the
    batch's last row counts as truncated where it did not end."""
    truncated = np.array(truncated, bool)
    truncated[-1] |= ~np.asarray(terminated, bool)[-1]
    return np.stack([fn(rewards[:, i], values[:, i], next_values[:, i], terminated[:, i],
                        truncated[:, i], *params) for i in range(rewards.shape[1])], axis=1)


def _kstep_sums(rewards, values, next_values, terminated, truncated, gamma, k, *,
                cut=True, bootstrap_terminal=False, bootstrap_truncated=True,
                bootstrap_end=True, power_offset=0, subtract=True):
    """Explicit k-step sums, each knob one way of getting them wrong."""
    T, n = rewards.shape
    out = np.zeros((T, n))
    for i in range(n):
        for t in range(T):
            total, discount = 0.0, 1.0
            for u in range(t, min(t + k, T)):
                total += discount * rewards[u, i]
                discount *= gamma
                end = (terminated[u, i] or truncated[u, i]) if cut else False
                if end and terminated[u, i] and not bootstrap_terminal:
                    break
                if end or u == t + k - 1 or u == T - 1:
                    if (u == T - 1 and u != t + k - 1 and not end and not bootstrap_end) or (
                            truncated[u, i] and not terminated[u, i] and cut
                            and not bootstrap_truncated) or (
                            not cut and terminated[u, i] and not bootstrap_terminal):
                        break
                    total += discount * gamma ** power_offset * next_values[u, i]
                    break
            out[t, i] = total - (values[t, i] if subtract else 0.0)
    return out


@oracle_def("lab08.kstep")
def kstep_oracle(rewards, values, next_values, terminated, truncated, gamma, k):
    """Lab 03's k-step advantages per column, and what known mistakes give."""
    from rlcourse.reference.lab03_policy_gradients import kstep_advantages

    args = (rewards, values, next_values, terminated, truncated, gamma, k)
    want = _columns(kstep_advantages, *args)
    mistakes = [
        (_kstep_sums(*args, bootstrap_terminal=True), "it bootstraps past a termination: a "
         "terminal state is worth 0, so an episode that terminates adds no V"),
        (_kstep_sums(*args, bootstrap_truncated=False), "it treats a truncation as a "
         "termination: a time limit cut the episode, the state still has a value, so bootstrap "
         "from next_values there"),
        (_kstep_sums(*args, cut=False), "it sums across an episode's end into the next "
         "episode of the same column; stop at the first terminated or truncated step"),
        (_kstep_sums(*args, bootstrap_end=False), "it does not bootstrap at the batch's last "
         "row; the batch cut the episode short, so bootstrap from next_values there"),
        (_kstep_sums(rewards, values, next_values, terminated, truncated, gamma, k + 1),
         f"it sums k + 1 = {k + 1} rewards before the bootstrap; sum k"),
        (_kstep_sums(rewards, values, next_values, terminated, truncated, gamma, max(1, k - 1)),
         f"it sums k - 1 = {k - 1} rewards before the bootstrap; sum k"),
        (_kstep_sums(*args, power_offset=-1), "the bootstrap is discounted once too little: "
         "after m rewards it is gamma^m V"),
        (_kstep_sums(*args, subtract=False), "it returns the k-step return without "
         "subtracting V(s_t); the advantage is the return minus values[t]"),
    ]
    return want, _distinct(want, mistakes)


def _gae_sums(rewards, values, next_values, terminated, truncated, gamma, lam, *,
              delta_terminal=True, delta_truncated=True, reset_terminated=True,
              reset_truncated=True, weight=None, shifted_values=False):
    """Explicit GAE recursions, each knob one way of getting them wrong."""
    T, n = rewards.shape
    weight = gamma * lam if weight is None else weight
    out = np.zeros((T, n))
    for i in range(n):
        running = 0.0
        for t in reversed(range(T)):
            nv = next_values[t, i]
            if shifted_values and t + 1 < T:
                nv = values[t + 1, i]
            boot = 0.0 if (terminated[t, i] and delta_terminal) or (
                truncated[t, i] and not terminated[t, i] and not delta_truncated) else nv
            delta = rewards[t, i] + gamma * boot - values[t, i]
            if t == T - 1 or (terminated[t, i] and reset_terminated) or (
                    truncated[t, i] and reset_truncated) or (
                    terminated[t, i] and truncated[t, i] and (reset_terminated
                                                              or reset_truncated)):
                running = 0.0
            running = delta + weight * running
            out[t, i] = running
    return out


def _gae_flattened(rewards, values, next_values, terminated, truncated, gamma, lam, order):
    """GAE run down the batch flattened into one sequence (``order="C"``: time-major, so the
    sum flows from sub-env to sub-env within a row; ``"F"``: sub-env after sub-env, so it
    flows from the first row of one column into the last row of the one before)."""
    def flat(x):
        return np.asarray(x).reshape(-1, order=order)

    deltas = flat(rewards) + gamma * np.where(flat(terminated), 0.0, flat(next_values)) \
        - flat(values)
    flows = ~(flat(terminated) | flat(truncated))
    out, running = np.zeros(deltas.size), 0.0
    for j in reversed(range(deltas.size)):
        running = deltas[j] + gamma * lam * flows[j] * running
        out[j] = running
    return out.reshape(np.shape(rewards), order=order)


@oracle_def("lab08.gae")
def gae_oracle(rewards, values, next_values, terminated, truncated, gamma, lam):
    """Lab 03's GAE per column, and what known mistakes give."""
    from rlcourse.reference.lab03_policy_gradients import gae

    args = (rewards, values, next_values, terminated, truncated, gamma, lam)
    want = _columns(gae, *args)
    mistakes = [
        (_gae_sums(*args, delta_terminal=False), "delta bootstraps past a termination: use "
         "gamma (1 - terminated_t) next_values_t"),
        (_gae_sums(*args, delta_truncated=False), "it treats a truncation as a termination in "
         "delta: a truncated step still bootstraps from next_values"),
        (_gae_sums(*args, reset_terminated=False, reset_truncated=False), "the advantage flows "
         "back across episode ends: restart the sum after every terminated or truncated step"),
        (_gae_sums(*args, reset_truncated=False), "the advantage flows back across a "
         "truncation into the previous episode: restart after truncated steps too"),
        (_gae_sums(*args, reset_terminated=False), "the advantage flows back across a "
         "termination into the previous episode: restart after terminated steps too"),
        (_gae_sums(*args, weight=gamma), "the recursion uses gamma, not gamma * lam"),
        (_gae_sums(*args, weight=lam), "the recursion uses lam, not gamma * lam"),
        (_gae_sums(*args, shifted_values=True), "delta uses values[t + 1] for V(s_(t+1)); at an "
         "episode's end that is the next episode's first state. Use next_values[t]"),
        (_gae_flattened(*args, order="C"), "the sum runs over the batch flattened time first, "
         "so it flows from one sub-env's column into another's: run the recursion down each "
         "column on its own (over t, for all sub-envs at once)"),
        (_gae_flattened(*args, order="F"), "the sum runs over the batch flattened sub-env after "
         "sub-env, so it flows from one column's first row into the previous column's last "
         "row: each column ends at the batch's last row, where the sum restarts"),
    ]
    return want, _distinct(want, mistakes)


def _pooled(data: np.ndarray, sizes: list) -> list[dict]:
    """What merging batches of ``sizes`` rows gives with the known wrong merges."""
    parts = np.split(data, np.cumsum(sizes)[:-1])
    parts = [p for p in parts if len(p)]
    mean_of_means = np.mean([p.mean(0) for p in parts], axis=0)
    out = [{"mean": mean_of_means, "var": np.mean([p.var(0) for p in parts], axis=0),
            "text": "it averages the batches' means and variances with equal weights; weight "
                    "each by its count"}]
    # Counts merged without the spread between the batches' means.
    n, mean, var = 0, None, None
    for p in parts:
        m = len(p)
        if mean is None:
            n, mean, var = m, p.mean(0), p.var(0)
            continue
        total = n + m
        mean_new = mean + (p.mean(0) - mean) * m / total
        var = (n * var + m * p.var(0)) / total
        n, mean = total, mean_new
    out.append({"mean": None, "var": var,
                "text": "the merged variance leaves out the term for the spread between the "
                        "two means, delta^2 n m / (n + m)"})
    last = parts[-1]
    out.append({"mean": last.mean(0), "var": last.var(0),
                "text": "each update replaces the statistics with the last batch's; merge them"})
    out.append({"mean": None, "var": data.var(0, ddof=1) if len(data) > 1 else None,
                "text": "it is the sample variance (ddof=1); use the population variance, "
                        "np.var's default"})
    return out


@oracle_def("lab08.rms_mistakes")
def rms_mistakes(data, sizes):
    """What known wrong updates and merges give on ``data`` fed in batches of ``sizes``."""
    return _pooled(np.asarray(data, np.float64), list(sizes))


@oracle_def("lab08.normalize")
def normalize_oracle(x, mean, var, epsilon, clip):
    """``clip((x - mean) / sqrt(var + epsilon))`` and what known mistakes give."""
    x = np.asarray(x, np.float64)
    want = np.clip((x - mean) / np.sqrt(var + epsilon), -clip, clip)
    mistakes = [
        (np.clip((x - mean) / (var + epsilon), -clip, clip), "it divides by the variance; "
         "divide by the standard deviation, sqrt(var + epsilon)"),
        ((x - mean) / np.sqrt(var + epsilon), "it does not clip to [-clip, clip]"),
        (np.clip(x / np.sqrt(var + epsilon), -clip, clip), "it does not subtract the mean"),
    ]
    return want, _distinct(want, mistakes)


def _scaled(batches, n_envs, gamma, *, restart=True, restart_first=False, center=False,
            reward_std=False, clip=10.0):
    returns = np.zeros(n_envs)
    pool = []
    out = []
    for rewards, terminated, truncated in batches:
        ends = np.asarray(terminated, bool) | np.asarray(truncated, bool)
        for t in range(rewards.shape[0]):
            if restart_first:
                returns = np.where(ends[t], 0.0, returns)
            returns = gamma * returns + rewards[t]
            pool.extend(rewards[t] if reward_std else returns)
            if restart and not restart_first:
                returns = np.where(ends[t], 0.0, returns)
        var = np.var(pool)
        scaled = ((rewards - np.mean(pool)) if center else rewards) / np.sqrt(var + 1e-8)
        out.append(np.clip(scaled, -clip, clip) if clip else scaled)
    return out


@oracle_def("lab08.reward_scaler")
def reward_scaler_oracle(batches, n_envs, gamma):
    """Per batch, the scaled rewards and what known mistakes give."""
    want = _scaled(batches, n_envs, gamma)
    wrong = [
        (_scaled(batches, n_envs, gamma, restart=False), "the running return G is never "
         "restarted: set it to 0 after an episode ends (terminated or truncated)"),
        (_scaled(batches, n_envs, gamma, restart_first=True), "it restarts G at the end step "
         "before adding that step's reward; the last reward belongs to the ending episode"),
        (_scaled(batches, n_envs, gamma, center=True), "it subtracts a mean; scale rewards, "
         "never centre them"),
        (_scaled(batches, n_envs, gamma, reward_std=True), "it divides by the standard "
         "deviation of the rewards; use that of the discounted returns G"),
        (_scaled(batches, n_envs, gamma, clip=0.0), "it does not clip to [-clip, clip]"),
    ]
    return [(w, _distinct(w, [(m[k], text) for m, text in wrong]))
            for k, w in enumerate(want)]


@oracle_def("lab08.a2c_loss")
def a2c_loss_oracle(spec, value, batch, value_coef, entropy_coef):
    """A2C's loss on one batch with the course's networks, its three terms, and what known
    mistakes give."""
    import math

    import torch

    from rlcourse.probes import course_policy, course_value

    policy, value_net = course_policy(**spec), course_value(**value)
    with torch.no_grad():
        dist = policy.distribution(batch["obs"])
        logp = dist.log_prob(batch["actions"]).double()
        entropy_rows = dist.entropy().double()
        v = value_net(batch["obs"]).squeeze(-1).double()
    adv, returns = batch["advantages"].double(), batch["returns"].double()
    entropy = float(entropy_rows.mean())
    policy_loss = float(-(logp * adv).mean())
    value_loss = float(((v - returns) ** 2).mean())
    want = policy_loss + value_coef * value_loss - entropy_coef * entropy
    normed = (adv - adv.mean()) / (adv.std(correction=0) + 1e-8)
    normed1 = (adv - adv.mean()) / (adv.std() + 1e-8)
    mistakes = [
        (-policy_loss + value_coef * value_loss - entropy_coef * entropy,
         "the policy term has the wrong sign: minimizing +mean(log pi(a|s) * A) makes the "
         "actions with positive advantages less likely. The policy loss is "
         "-mean(log pi(a|s) * A)"),
        (policy_loss + value_coef * value_loss + entropy_coef * entropy,
         "it adds the entropy to the loss: the bonus rewards entropy, so subtract "
         "entropy_coef * entropy"),
        (policy_loss + value_loss - entropy_coef * entropy,
         "the value loss is not weighted by value_coef"),
        (policy_loss + value_coef * 0.5 * value_loss - entropy_coef * entropy,
         "the value loss carries a factor 1/2: the course's value loss is mean((V(s) - R)^2) "
         "with none (lab 04's value_loss), so that value_coef means the same in every loop"),
        (float(-(logp * normed).mean()) + value_coef * value_loss - entropy_coef * entropy,
         "the advantages are standardized; a2c_loss uses them as given"),
        (float(-(logp * normed1).mean()) + value_coef * value_loss - entropy_coef * entropy,
         "the advantages are standardized; a2c_loss uses them as given"),
        (float(-(logp * adv).sum()) + value_coef * value_loss - entropy_coef * entropy,
         "the policy term sums over the batch; take the mean, so that the step does not grow "
         "with the batch size"),
        (float(-(logp * adv).sum()) + value_coef * float(((v - returns) ** 2).sum())
         - entropy_coef * float(entropy_rows.sum()),
         "it sums the terms over the batch; take means, so that the step does not grow with "
         "the batch size"),
        (policy_loss - entropy_coef * entropy, "it leaves out the value loss: one loss "
                                               "trains both networks"),
        (policy_loss + value_coef * value_loss, "it leaves out the entropy bonus"),
        (policy_loss + entropy_coef * value_loss - value_coef * entropy,
         "value_coef and entropy_coef are swapped"),
        (float(-(logp * returns).mean()) + value_coef * value_loss - entropy_coef * entropy,
         "the policy term weights log pi by the returns; weight it by the advantages"),
        (policy_loss + value_coef * float(((v[:, None] - returns[None, :]) ** 2).mean())
         - entropy_coef * entropy,
         "the value loss broadcasts a (B, 1) column against the (B,) returns, which averages "
         "all B x B differences: value_net(obs) has shape (B, 1), so squeeze(-1) it first"),
    ]
    return want, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy}, [
        (m, t) for m, t in mistakes if not math.isclose(m, want, rel_tol=1e-6, abs_tol=1e-9)]


# ---------------------------------------------------------------------------------------------
# Hidden cases
# ---------------------------------------------------------------------------------------------


@register("lab08.collect_same_step", hidden=True)
def hidden_collect_same_step(collect_same_step, *, seed: int = 0) -> int:
    """One sub-env with Box actions; a long continuation across several episode ends."""
    n = 0
    for scripts, discrete, n_steps, before in (
            ([[(2, "truncated"), (3, "terminated"), (1, "both")]], False, 7, 0),
            (collect_scripts(20, seed + 1), False, 11, 9)):
        describe = (f"collect_same_step(SAME_STEP SyncVectorEnv of {len(scripts)} scripted "
                    f"envs, n_steps={n_steps}" + (f", continued after {before} steps)" if before
                                                  else ")"))
        run_collect_same_step(collect_same_step, scripts, discrete, n_steps, 860 + seed,
                              describe, before)
        n += 1
    return n


@register("lab08.kstep_vector", hidden=True)
def hidden_kstep_vector(kstep_vector, *, seed: int = 0) -> int:
    """One column, one row, k = T exactly, gamma = 1, many episode ends."""
    rng = np.random.default_rng(870 + seed)
    n = 0
    for T, n_envs, gamma, k, rate in ((11, 1, 0.9, 4, 0.3), (1, 4, 0.9, 3, 0.5),
                                      (6, 3, 1.0, 6, 0.4), (9, 5, 0.99, 2, 0.5)):
        case = grid_case(rng, T, n_envs, rate)
        run_kstep(kstep_vector, case, gamma, k,
                  _describe_grid("kstep_vector", case, gamma=gamma, k=k))
        n += 1
    return n


@register("lab08.gae_vector", hidden=True)
def hidden_gae_vector(gae_vector, *, seed: int = 0) -> int:
    """One column, one row, gamma = lambda = 1, many episode ends."""
    rng = np.random.default_rng(880 + seed)
    n = 0
    for T, n_envs, gamma, lam, rate in ((11, 1, 0.9, 0.8, 0.3), (1, 4, 0.9, 0.5, 0.5),
                                        (7, 3, 1.0, 1.0, 0.4), (10, 5, 0.96, 0.98, 0.5)):
        case = grid_case(rng, T, n_envs, rate)
        run_gae(gae_vector, case, gamma, lam,
                _describe_grid("gae_vector", case, gamma=gamma, lam=lam))
        n += 1
    return n


@register("lab08.advantages_agree", hidden=True)
def hidden_advantages_agree(kstep_vector, gae_vector, *, seed: int = 0) -> int:
    """A longer rollout with many episode ends, a small lambda and gamma = 1."""
    rng = np.random.default_rng(885 + seed)
    return (run_agree(kstep_vector, gae_vector, grid_case(rng, 12, 4, 0.4), 0.99, 0.3)
            + run_agree(kstep_vector, gae_vector, grid_case(rng, 7, 2), 1.0, 0.9))


@register("lab08.running_mean_std", hidden=True)
def hidden_running_mean_std(RunningMeanStd, *, seed: int = 0) -> int:  # noqa: N803
    """A (2,) shape with large offsets and many batches; a merge into an empty summary and of
    an empty one; the frozen copy of scalars."""
    rng = np.random.default_rng(890 + seed)
    data = rng.normal(size=(60, 2)) * np.array([0.5, 1e3]) + np.array([-3e7, 4e4])
    run_rms_batches(RunningMeanStd, data, _split(rng, data, 9),
                    "RunningMeanStd((2,)) fed 60 rows of mean [-3e7, 4e4]")
    run_rms_merge(RunningMeanStd, data[:1], data[1:],
                  "a = RunningMeanStd((2,)) fed 1 row, b fed 59 others")
    run_rms_merge(RunningMeanStd, data[:0], data,
                  "a = RunningMeanStd((2,)) fed nothing, b fed 60 rows")
    scalars = rng.normal(7.0, 2.0, size=(30,))
    run_rms_frozen(RunningMeanStd, scalars, np.array([7.0, 100.0, -50.0]),
                   "RunningMeanStd(()) fed 15 scalars, then frozen_copy()")
    return 4


@register("lab08.reward_scaler", hidden=True)
def hidden_reward_scaler(RewardScaler, *, seed: int = 0) -> int:  # noqa: N803
    """Five sub-envs with many short episodes, gamma = 0.99."""
    rng = np.random.default_rng(895 + seed)
    run_reward_scaler(RewardScaler, scaler_batches(rng, 4, 5, 5), 5, 0.99,
                      "RewardScaler(5, gamma=0.99) fed four 5x5 batches")
    return 1


@register("lab08.a2c_loss", hidden=True)
def hidden_a2c_loss(a2c_loss, *, seed: int = 0) -> int:
    from rlcourse.checks.lab08 import A2C_SPECS, a2c_batch, run_a2c_loss

    rng = np.random.default_rng(1860 + seed)
    spec = A2C_SPECS["categorical"] | {"obs_dim": 2, "out_dim": 2, "seed": 1860 + seed}
    value = {"obs_dim": 2, "hidden": (3,), "seed": 1861 + seed}
    run_a2c_loss(a2c_loss, spec, value, a2c_batch(spec, rng, 1), 0.25, 0.0,
                 "a2c_loss(categorical policy, value_net, batch of 1 row, value_coef=0.25, "
                 "entropy_coef=0.0)")
    spec = A2C_SPECS["gaussian"] | {"out_dim": 3, "seed": 1862 + seed}
    value = {"obs_dim": 3, "hidden": (4,), "seed": 1863 + seed}
    run_a2c_loss(a2c_loss, spec, value, a2c_batch(spec, rng, 40), 1.0, 0.2,
                 "a2c_loss(gaussian policy with 3 action dims, value_net, batch of 40 rows, "
                 "value_coef=1.0, entropy_coef=0.2)")
    return 2


@register("lab08.a2c", hidden=True)
def hidden_a2c(a2c, *, seed: int = 0) -> int:
    from rlcourse.checks.lab08 import run_a2c

    # One sub-env, a batch of one step: every iteration is a single transition.
    run_a2c(a2c, "Pendulum-v1", 6, 1870 + seed, None, 3, n_envs=1, n_steps=1, gamma=0.9,
            lam=0.5, lr=3e-3, value_coef=1.0, entropy_coef=0.0)
    # Three sub-envs whose time limit falls on the last row of the second batch, with both
    # normalizations on.
    run_a2c(a2c, "Pendulum-v1", 600, 1872 + seed, None, 3, n_envs=3, n_steps=100, gamma=0.95,
            lam=0.8, lr=1e-3, value_coef=0.3, entropy_coef=0.05, normalize_obs=True,
            normalize_reward=True)
    run_a2c(a2c, "CartPole-v1", 12_000, 1871 + seed, 50.0, 1, n_envs=4, n_steps=8, lam=0.95,
            lr=1e-3)
    return 3
