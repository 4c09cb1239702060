"""Visible checks for lab 01: rollouts, Monte-Carlo estimates of eta(pi), policy
distributions, and the cross-entropy method.

Each check builds its own cases from a seed and compares the student's functions with an
independent oracle: a replay of the env, an exact finite-horizon evaluation of the tabular
model, ``torch.distributions`` and finite differences, or a quadratic with a known maximum.
The helpers here are reused by the hidden checks in ``autograder/hidden_checks/lab01.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from rlcourse.checks import call, fail, gradient, register
from rlcourse.checks.toolkit import (
    Z_TOL,
    as_tensor,
    close,
    finite_differences,
    first_mismatch,
    fmt,
    frequencies_match,
    mistake_id,
)
from rlcourse.probes import (  # noqa: F401  (helpers that run in the student's kernel)
    BALANCE_WEIGHTS,
    FROZEN_LAKE_POLICY,
    CartPoleReturn,
    ConstantPolicy,
    CountingQuadratic,
    LinearFeedbackPolicy,
    RecordingPolicy,
    RecordingQuadratic,
    RecordSeeds,
    TablePolicy,
    balancing_policy,
    frozen_lake_policy,
    make_env,
    push_right_policy,
)


def _seed_recording_env(env_id: str, **kwargs):
    return RecordSeeds(env_id, kwargs)


# ---------------------------------------------------------------------------------------------
# (a) rollout
# ---------------------------------------------------------------------------------------------

_FIELDS = ("obs", "actions", "rewards", "terminated", "truncated", "total_reward")


def well_formed(traj, describe: str, obs_shape: tuple[int, ...]) -> dict[str, np.ndarray]:
    """Check a trajectory's fields, shapes and flags; return its fields as arrays."""
    missing = [f for f in _FIELDS if not hasattr(traj, f)]
    if missing:
        fail(
            f"{describe} returned a {type(traj).__name__} without {', '.join(missing)}: return "
            "Trajectory(obs=..., actions=..., rewards=..., terminated=..., truncated=..., "
            "total_reward=...)"
        )
    out = {f: np.asarray(getattr(traj, f)) for f in _FIELDS[:-1]}
    rewards = out["rewards"]
    if rewards.ndim != 1 or rewards.shape[0] == 0:
        fail(f"{describe}: rewards should have shape (T,) with T >= 1, got {rewards.shape}")
    T = rewards.shape[0]
    if not np.issubdtype(rewards.dtype, np.floating):
        fail(f"{describe}: rewards should be floats, got dtype {rewards.dtype}")
    obs = out["obs"]
    if obs.shape == (T, *obs_shape):
        fail(
            f"{describe}: obs has {T} rows for {T} steps; it should have T + 1 = {T + 1}, the "
            "observation after the last step too (obs[T], which later labs bootstrap from)"
        )
    if obs.shape != (T + 1, *obs_shape):
        fail(f"{describe}: obs should have shape {(T + 1, *obs_shape)}, got {obs.shape}")
    if out["actions"].shape[:1] != (T,):
        fail(f"{describe}: actions should hold T = {T} actions, got shape {out['actions'].shape}")
    for flag in ("terminated", "truncated"):
        value = out[flag]
        if value.shape != (T,) or value.dtype != np.bool_:
            fail(
                f"{describe}: {flag} should be a bool array of shape ({T},), one flag per step, "
                f"got dtype {value.dtype} and shape {value.shape}"
            )
        if value[:-1].any():
            t = int(np.flatnonzero(value[:-1])[0])
            fail(f"{describe}: {flag}[{t}] is True but the episode went on after step {t}")
    if out["terminated"][-1] and out["truncated"][-1]:
        fail(
            f"{describe}: the last step is marked both terminated and truncated; an episode "
            "that reached a terminal state was not cut off, so keep terminated only",
            mistake="both_terminated_and_truncated"
        )
    if not (out["terminated"][-1] or out["truncated"][-1]):
        fail(
            f"{describe}: the episode ended after {T} steps but neither terminated[-1] nor "
            "truncated[-1] is True; mark why it ended"
        )
    total = traj.total_reward
    if not isinstance(total, (float, int, np.floating, np.integer)) or isinstance(total, bool):
        fail(f"{describe}: total_reward should be a float, got {type(total).__name__}")
    if not math.isclose(float(total), float(rewards.sum()), rel_tol=1e-9, abs_tol=1e-9):
        fail(
            f"{describe}: total_reward is {float(total):g} but sum(rewards) is "
            f"{float(rewards.sum()):g}; total_reward is R(tau), the sum of every reward",
            mistake="total_reward_not_the_sum"
        )
    return out


def replay(env_id: str, env_kwargs: dict, traj: dict, seed: int, describe: str) -> None:
    """Step a fresh env with the recorded actions and compare every field."""
    env = make_env(env_id, **env_kwargs)
    try:
        obs, _ = env.reset(seed=seed)
        if not np.allclose(traj["obs"][0], obs):
            fail(
                f"{describe}: obs[0] is {traj['obs'][0]!r}, not the observation that "
                f"env.reset(seed={seed}) gives ({obs!r}). Reset with the seed you are given, and "
                "store the observation the policy sees before each action",
                mistake="reset_without_seed"
            )
        T = traj["rewards"].shape[0]
        for t in range(T):
            action = traj["actions"][t]
            action = action.item() if np.ndim(action) == 0 else action
            obs, reward, terminated, truncated, _ = env.step(action)
            if not np.allclose(traj["obs"][t + 1], obs):
                fail(
                    f"{describe}: obs[{t + 1}] should be the observation returned by step {t} "
                    f"({obs!r}), got {traj['obs'][t + 1]!r}; obs[t] is what the policy saw "
                    "before actions[t]"
                )
            if not math.isclose(float(traj["rewards"][t]), float(reward), abs_tol=1e-9):
                fail(
                    f"{describe}: rewards[{t}] should be the reward of step {t} "
                    f"({float(reward):g}), got {float(traj['rewards'][t]):g}"
                )
            if bool(traj["terminated"][t]) != bool(terminated):
                fail(
                    f"{describe}: terminated[{t}] is {bool(traj['terminated'][t])} but env.step "
                    f"returned terminated={bool(terminated)} at step {t}; copy terminated from the "
                    "env, and never set it for a time limit", mistake="time_limit_as_termination"
                )
            if truncated and not terminated and t == T - 1 and not traj["truncated"][t]:
                fail(
                    f"{describe}: the env returned truncated=True at step {t} (its own time "
                    f"limit) but truncated[{t}] is False; `rollout` must stop at `truncated` too"
                )
            if (terminated or truncated) and t < T - 1:
                fail(
                    f"{describe}: the env ended the episode at step {t} "
                    f"(terminated={bool(terminated)}, truncated={bool(truncated)}) but the "
                    f"trajectory goes on to step {T - 1}; stop at `terminated` or `truncated`"
                )
    finally:
        env.close()


def run_rollout(rollout: Callable, env_id: str, policy: Callable, policy_name: str,
                max_steps: int, seed: int, env_kwargs: dict | None = None,
                obs_shape: tuple[int, ...] | None = None) -> dict[str, np.ndarray]:
    """Call the student's rollout on a fresh env, check its form and replay it."""
    env_kwargs = env_kwargs or {}
    env = make_env(env_id, **env_kwargs)
    limit = f", max_episode_steps={env_kwargs['max_episode_steps']}" \
        if "max_episode_steps" in env_kwargs else ""
    describe = f"rollout({env_id}{limit}, {policy_name}, max_steps={max_steps}, seed={seed})"
    recorder = RecordingPolicy(policy, limit=max_steps)
    try:
        traj = call(rollout, env, recorder, max_steps, seed, describe=describe)
        shape = env.observation_space.shape if obs_shape is None else obs_shape
        action_shape = tuple(env.action_space.shape or ())
    finally:
        env.close()
    fields = well_formed(traj, describe, tuple(shape))
    T = fields["rewards"].shape[0]
    if fields["actions"].shape[1:] != action_shape:
        fail(f"{describe}: actions should have shape {(T, *action_shape)}, one action of the "
             f"env's action space {action_shape} per step, got {fields['actions'].shape}: keep "
             "each action as the policy returned it", mistake="action_shape")
    if T > max_steps:
        fail(
            f"`rollout` must stop at `truncated` too: the episode at seed {seed} ran past "
            f"max_steps={max_steps} ({T} steps)", mistake="ignores_max_steps"
        )
    if len(recorder.seen) != T:
        fail(f"{describe}: the policy was asked for {len(recorder.seen)} actions in {T} steps; "
             "call it once per step")
    if not np.allclose(np.stack(recorder.seen), fields["obs"][:-1]):
        t = int(np.flatnonzero(~np.isclose(np.stack(recorder.seen), fields["obs"][:-1])
                               .reshape(T, -1).all(axis=1))[0])
        fail(f"{describe}: obs[{t}] is not the observation the policy was shown before "
             f"actions[{t}]; record each observation before stepping")
    replay(env_id, env_kwargs, fields, seed, describe)
    return fields


@register("lab01.rollout")
def check_rollout(rollout: Callable, *, seed: int = 0) -> int:
    """rollout(env, policy, max_steps, seed) -> Trajectory."""
    s = 3 + 7 * seed
    n = 0

    # Cut off by max_steps: a truncation, not a termination.
    traj = run_rollout(rollout, "CartPole-v1", balancing_policy, "balancing_policy", 50, s)
    T = traj["rewards"].shape[0]
    if T < 50:
        fail(
            f"rollout(CartPole-v1, balancing_policy, max_steps=50, seed={s}) stopped after {T} "
            "steps, but this policy keeps the pole up: stop only when the env says terminated "
            "or truncated, or after max_steps steps"
        )
    if not traj["truncated"][-1]:
        fail(
            f"rollout(CartPole-v1, balancing_policy, max_steps=50, seed={s}): the episode was cut "
            "off by max_steps=50, so truncated[-1] should be True and terminated[-1] False. A "
            "time limit is a truncation, not a termination"
        )
    n += 1

    # Ended by the env: a termination.
    traj = run_rollout(rollout, "CartPole-v1", push_right_policy, "push_right_policy", 200, s)
    if not traj["terminated"][-1]:
        fail(
            f"rollout(CartPole-v1, push_right_policy, max_steps=200, seed={s}): the pole fell, "
            "so terminated[-1] should be True"
        )
    n += 1

    # The corners: the pole falls on the very step max_steps allows, or on the step the env's
    # own time limit ends; and an episode of one step. A termination stays a termination.
    fall = traj["rewards"].shape[0]
    for max_steps, kwargs, where in ((fall, {}, f"max_steps={fall}"),
                                     (200, {"max_episode_steps": fall},
                                      f"max_episode_steps={fall}")):
        corner = run_rollout(rollout, "CartPole-v1", push_right_policy, "push_right_policy",
                             max_steps, s, env_kwargs=kwargs)
        if corner["rewards"].shape[0] != fall or not corner["terminated"][-1] \
                or corner["truncated"][-1]:
            fail(
                f"rollout(CartPole-v1, push_right_policy, {where}, seed={s}): the pole falls at "
                f"step {fall}, the last one the limit allows, so the episode has {fall} steps "
                f"and ends terminated (terminated[-1] True, truncated[-1] False); got "
                f"{corner['rewards'].shape[0]} steps, terminated[-1]="
                f"{bool(corner['terminated'][-1])}, truncated[-1]="
                f"{bool(corner['truncated'][-1])}"
            )
    one = run_rollout(rollout, "CartPole-v1", balancing_policy, "balancing_policy", 1, s)
    if one["rewards"].shape[0] != 1 or not one["truncated"][-1]:
        fail(
            f"rollout(CartPole-v1, balancing_policy, max_steps=1, seed={s}) should take one step "
            f"and mark it truncated, got {one['rewards'].shape[0]} steps and truncated[-1]="
            f"{bool(one['truncated'][-1])}"
        )
    # A hole right of the start: the first step ends the episode, with or without a limit.
    pit = {"desc": ["SH", "FG"], "is_slippery": False}
    for max_steps in (1, 10):
        first = run_rollout(rollout, "FrozenLake-v1", ConstantPolicy(2), "always_right",
                            max_steps, s, env_kwargs=pit, obs_shape=())
        if first["rewards"].shape[0] != 1 or not first["terminated"][0] \
                or first["truncated"][0]:
            fail(
                f"rollout(FrozenLake-v1 with a hole right of the start, always_right, "
                f"max_steps={max_steps}, seed={s}): the first step falls in the hole, so the "
                "episode has one step and ends terminated (terminated[0] True, truncated[0] "
                f"False); got {first['rewards'].shape[0]} steps, terminated[0]="
                f"{bool(first['terminated'][0])}, truncated[0]={bool(first['truncated'][0])}"
            )
    n += 4

    # Cut off by the env's own time limit.
    traj = run_rollout(rollout, "CartPole-v1", balancing_policy, "balancing_policy", 100, s,
                       env_kwargs={"max_episode_steps": 20})
    if traj["rewards"].shape[0] != 20 or not traj["truncated"][-1]:
        fail(
            f"rollout(CartPole-v1, max_episode_steps=20, balancing_policy, max_steps=100, "
            f"seed={s}) should stop after 20 steps with truncated[-1] True, got "
            f"{traj['rewards'].shape[0]} steps and truncated[-1]={bool(traj['truncated'][-1])}"
        )
    n += 1

    # Stochastic dynamics, discrete observations: same seed, same episode.
    first = run_rollout(rollout, "FrozenLake-v1", frozen_lake_policy, "table_policy", 100, s,
                        obs_shape=())
    again = run_rollout(rollout, "FrozenLake-v1", frozen_lake_policy, "table_policy", 100, s,
                        obs_shape=())
    if first["obs"].shape != again["obs"].shape or not np.array_equal(first["obs"], again["obs"]):
        fail(
            f"rollout(FrozenLake-v1, table_policy, max_steps=100, seed={s}) gave two different "
            "episodes for the same seed; it must be reproducible: pass seed to env.reset"
        )
    n += 2

    # Different seeds, different starts.
    starts = {
        tuple(run_rollout(rollout, "CartPole-v1", push_right_policy, "push_right_policy", 200,
                          s + k)["obs"][0].round(8))
        for k in range(3)
    }
    if len(starts) < 3:
        fail(f"rollout on CartPole-v1 with seeds {s}, {s + 1}, {s + 2} started from the same "
             "state; "
             "pass seed to env.reset(seed=seed)")
    n += 3
    return n


# ---------------------------------------------------------------------------------------------
# (b) Monte-Carlo estimate of eta(pi)
# ---------------------------------------------------------------------------------------------


def exact_finite_horizon_return(env_id: str, policy_table: np.ndarray, horizon: int,
                                **env_kwargs) -> float:
    """eta(pi) over ``horizon`` steps for a deterministic tabular policy, by backward induction.

    ``V_0 = 0``, ``V_{k+1} = r_pi + P_pi V_k``, ``eta = mu . V_horizon``; terminal states absorb
    with zero reward, so an episode that ends early adds nothing more.
    """
    from rlcourse.mdp import TabularMDP

    env = make_env(env_id, **env_kwargs)
    try:
        mdp = TabularMDP.from_gym(env, gamma=1.0)
    finally:
        env.close()
    states = np.arange(mdp.n_states)
    P_pi = mdp.P[states, policy_table]
    r_pi = mdp.expected_reward()[states, policy_table]
    value = np.zeros(mdp.n_states)
    for _ in range(horizon):
        value = r_pi + P_pi @ value
    return float(mdp.initial @ value)


def steps_until_end(env_id: str, policy: Callable, seed: int, max_steps: int) -> int:
    """How many steps an episode of a deterministic ``policy`` lasts from ``reset(seed)``."""
    env = make_env(env_id)
    try:
        obs, _ = env.reset(seed=seed)
        for t in range(1, max_steps + 1):
            obs, _, terminated, truncated, _ = env.step(policy(obs))
            if terminated or truncated:
                return t
    finally:
        env.close()
    return max_steps


def estimate_pair(result, describe: str) -> tuple[float, float]:
    """``estimate_return``'s answer as ``(mean, stderr)`` floats; fail naming what is off."""
    try:
        mean, stderr = result
        return float(mean), float(stderr)
    except (TypeError, ValueError):
        fail(f"{describe} should return a pair (mean, stderr) of floats, got {result!r}")
        raise  # unreachable: fail raises


@register("lab01.estimate_return", uses={"rollout": "lab01.rollout"})
def check_estimate_return(estimate_return: Callable, *, seed: int = 0) -> int:
    """estimate_return(env, policy, n_episodes, max_steps, seed) -> (mean, stderr)."""
    s = 11 * seed
    n = 0

    # Which episodes were run: seeds s, s+1, ..., s+n-1.
    env = _seed_recording_env("CartPole-v1")
    describe = ("estimate_return(CartPole-v1, balancing_policy, n_episodes=5, max_steps=50, "
                f"seed={s})")
    try:
        mean, stderr = estimate_pair(
            call(estimate_return, env, balancing_policy, 5, 50, s, describe=describe), describe
        )
    finally:
        env.close()
    seeds = env.reset_seeds
    if seeds != [s + i for i in range(5)]:
        if len(seeds) != 5:
            fail(f"{describe} reset the env {len(seeds)} times; it should run exactly 5 episodes",
                 mistake="wrong_number_of_episodes")
        fail(
            f"{describe} reset its episodes with seeds {seeds}; episode i must use seed + i "
            f"({[s + i for i in range(5)]}) so the episodes are independent and reproducible",
            mistake="episodes_share_a_seed"
        )
    if not math.isclose(mean, 50.0, abs_tol=1e-9):
        fail(
            f"{describe} returned mean={mean:g}; every episode lasts 50 steps with reward 1, so "
            "the mean total reward per episode is 50. Average R(tau) over episodes, not the "
            "per-step rewards"
        )
    if not math.isclose(stderr, 0.0, abs_tol=1e-9):
        fail(f"{describe} returned stderr={stderr:g}; all 5 returns are equal, so it should be 0")
    n += 1

    # Three episodes whose returns are known exactly (the pole falls after a set number of
    # steps for each seed): at n = 3 the sample standard deviation's n - 1 is a factor of
    # 1.22, which a large-n case cannot see.
    # (The first base seed whose three returns are not all equal.)
    base = next(b for b in range(s, s + 100) if len({steps_until_end(
        "CartPole-v1", push_right_policy, b + i, 200) for i in range(3)}) > 1)
    returns = np.array([float(steps_until_end("CartPole-v1", push_right_policy, base + i, 200))
                        for i in range(3)])
    env = make_env("CartPole-v1")
    describe = f"estimate_return(CartPole-v1, push_right_policy, n_episodes=3, max_steps=200, " \
               f"seed={base})"
    try:
        mean, stderr = estimate_pair(
            call(estimate_return, env, push_right_policy, 3, 200, base, describe=describe),
            describe)
    finally:
        env.close()
    want = float(returns.std(ddof=1) / math.sqrt(3))
    if not math.isclose(mean, returns.mean(), abs_tol=1e-9):
        fail(f"{describe} returned mean={mean:g}; the three episodes return {fmt(returns)}, "
             f"whose mean is {returns.mean():g}")
    if not math.isclose(stderr, want, rel_tol=1e-6, abs_tol=1e-12):
        mistakes = [
            (returns.std(ddof=0) / math.sqrt(3), "it divides by n, not n - 1: the sample standard "
             "deviation of the returns uses ddof=1 (np.std(returns, ddof=1))"),
            (returns.std(ddof=1), "that is the standard deviation of the returns; the standard "
             "error of their mean divides it by sqrt(n): std / sqrt(n_episodes)"),
            (returns.std(ddof=0), "that is the standard deviation (with ddof=0) of the returns; "
             "the standard error of the mean is np.std(returns, ddof=1) / sqrt(n)"),
        ]
        why = next((m for v, m in mistakes if math.isclose(stderr, v, rel_tol=1e-6)),
                   "it should be np.std(returns, ddof=1) / sqrt(n)")
        fail(f"{describe} returned stderr={stderr:.6g}, expected {want:.6g} for the returns "
             f"{fmt(returns)}: {why}", mistake=mistake_id(why))
    n += 1

    # Stochastic returns against the exact eta(pi) of the tabular model.
    n_episodes, horizon = 2000, 100
    eta = exact_finite_horizon_return("FrozenLake-v1", FROZEN_LAKE_POLICY, horizon)
    exact_stderr = math.sqrt(eta * (1 - eta) / n_episodes)  # returns are 0 or 1
    env = make_env("FrozenLake-v1")
    describe = (f"estimate_return(FrozenLake-v1, table_policy, n_episodes={n_episodes}, "
                f"max_steps={horizon}, seed={s})")
    try:
        mean, stderr = estimate_pair(
            call(estimate_return, env, frozen_lake_policy, n_episodes, horizon, s,
                 describe=describe),
            describe,
        )
    finally:
        env.close()
    if not np.isfinite(stderr) or abs(stderr / exact_stderr - 1) > 0.2:
        hint = (" That is the spread of single returns; the standard error of their mean is "
                "std / sqrt(n_episodes).") if stderr > 5 * exact_stderr else ""
        fail(
            f"{describe} returned stderr={stderr:.4g}, but the standard error of the mean of "
            f"{n_episodes} returns is {exact_stderr:.4g} (within 20%).{hint}"
        )
    # 4 standard errors: a correct estimator fails this about once in 16 000 seeds.
    if abs(mean - eta) > 4 * exact_stderr:
        fail(
            f"{describe} returned mean={mean:.4f}, but the exact eta(pi) over {horizon} steps is "
            f"{eta:.4f}; a correct estimate lies within 4 standard errors "
            f"(±{4 * exact_stderr:.4f})"
        )
    n += 2
    return n


# ---------------------------------------------------------------------------------------------
# (c) policy distributions
# ---------------------------------------------------------------------------------------------






def compare_tensors(got, expected, describe: str, formula: str, atol: float = 1e-6) -> None:
    """Fail unless ``got`` is finite and close to ``expected``; the message shows ``formula``."""
    import torch

    if not torch.isfinite(got).all():
        fail(
            f"{describe} is not finite ({got.flatten()[~torch.isfinite(got.flatten())][0]}); "
            f"compute it in log space without exponentiating large numbers. {formula}"
        )
    if not torch.allclose(got.double(), expected.double(), atol=atol, rtol=1e-6):
        fail(f"{describe} is wrong {first_mismatch(got.detach(), expected.detach(), atol)}. "
             f"{formula}", "unnamed")




def check_gradient(make_dist: Callable, params: list, names: list[str], actions,
                   describe: str) -> None:
    """Autograd of sum(log_prob(actions)) against central finite differences, per parameter."""
    import torch

    grads = gradient(make_dist, params, "log_prob", (actions,), describe=f"{describe}.log_prob")
    if all(g is None for g in grads):
        fail(
            f"{describe}: log_prob returned a tensor with no gradient path to "
            f"{' and '.join(names)}; don't .detach(), call .item() or go through numpy"
        )
    for i, (param, grad, name) in enumerate(zip(params, grads, names, strict=True)):
        if grad is None:
            fail(f"{describe}: log_prob does not depend on {name} through autograd")

        def total(x, i=i):
            args = [p.detach() for p in params]
            args[i] = x
            dist = call(make_dist, *args, describe=describe)
            return call(dist.log_prob, actions, describe=f"{describe}.log_prob(actions)").sum()

        numeric = finite_differences(total, param.detach())
        if not torch.allclose(grad.double(), numeric.double(), atol=1e-5, rtol=1e-4):
            fail(
                f"{describe}: the gradient of log_prob with respect to {name} does not match "
                f"finite differences {first_mismatch(grad, numeric, 1e-5, 1e-4)}"
            )


def frequencies_match_softmax(samples, probs, describe: str) -> None:
    """Each action's frequency within :data:`Z_TOL` standard errors of its probability."""
    ok, a, freq = frequencies_match(samples, probs)
    if not ok:
        n = np.asarray(samples).size
        greedy = " Taking the argmax is greedy, not a sample." if freq.max() == 1.0 else ""
        fail(
            f"{describe} should draw each action with probability softmax(logits); action {a} "
            f"came up {freq[a]:.1%} of {n} times, expected {probs[a]:.1%}.{greedy}"
        )


@register("lab01.categorical")
def check_categorical(Categorical: Callable, *, seed: int = 0) -> int:
    """Categorical(logits) with sample(generator), log_prob(actions) and entropy()."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    n = 0
    formula = "log pi(a) = logits[a] - logsumexp(logits) (use torch.logsumexp)."
    for shape in ((7,), (5, 7), (3, 4, 6)):
        logits = 2 * torch.randn(*shape, generator=gen, dtype=torch.float64)
        actions = torch.randint(0, shape[-1], shape[:-1], generator=gen)
        reference = torch.distributions.Categorical(logits=logits)
        dist = call(Categorical, logits, describe=f"Categorical(logits of shape {shape})")
        describe = f"Categorical(logits of shape {shape}).log_prob(actions)"
        got = as_tensor(call(dist.log_prob, actions, describe=describe), describe, shape[:-1])
        compare_tensors(got, reference.log_prob(actions), describe, formula)
        describe = f"Categorical(logits of shape {shape}).entropy()"
        got = as_tensor(call(dist.entropy, describe=describe), describe, shape[:-1])
        compare_tensors(got, reference.entropy(), describe, "H = -sum_a pi(a) log pi(a).")
        n += 2

    # Large logits: exp(1000) overflows, log-sum-exp does not.
    logits = torch.tensor([[1000.0, 0.0, -1000.0], [-1000.0, 999.0, 1000.0]], dtype=torch.float64)
    actions = torch.tensor([0, 1])
    reference = torch.distributions.Categorical(logits=logits)
    dist = call(Categorical, logits, describe="Categorical(logits of size 1000)")
    describe = "Categorical(logits of size 1000).log_prob(actions)"
    got = as_tensor(call(dist.log_prob, actions, describe=describe), describe, (2,))
    compare_tensors(got, reference.log_prob(actions), describe,
             "Subtract the max before exponentiating: " + formula)
    describe = "Categorical(logits of size 1000).entropy()"
    got = as_tensor(call(dist.entropy, describe=describe), describe, (2,))
    compare_tensors(got, reference.entropy(), describe,
                    "Compute pi(a) log pi(a) from log-probabilities.")
    n += 2

    # Sampling: shape, dtype, reproducibility and frequencies.
    probs = np.array([0.1, 0.2, 0.25, 0.45])
    logits = torch.log(torch.tensor(probs)).expand(20000, 4)
    dist = call(Categorical, logits, describe="Categorical(logits of shape (20000, 4))")
    describe = "Categorical(logits of shape (20000, 4)).sample(generator)"
    draws = as_tensor(call(dist.sample, generator=torch.Generator().manual_seed(seed),
                         describe=describe), describe, (20000,))
    if draws.dtype != torch.int64:
        fail(f"{describe} should return int64 action indices, got {draws.dtype}")
    again = call(dist.sample, generator=torch.Generator().manual_seed(seed), describe=describe)
    if not torch.equal(draws, again):
        fail(f"{describe} gave different samples for the same generator seed; draw all randomness "
             "from the generator you are given")
    frequencies_match_softmax(draws.numpy(), probs, describe)
    n += 3

    logits = torch.randn(3, 5, generator=gen, dtype=torch.float64)
    actions = torch.randint(0, 5, (3,), generator=gen)
    check_gradient(Categorical, [logits], ["logits"], actions,
                   "Categorical(logits of shape (3, 5))")
    return n + 1


@register("lab01.diag_gaussian")
def check_diag_gaussian(DiagGaussian: Callable, *, seed: int = 0) -> int:
    """DiagGaussian(mean, log_std) with sample(generator), log_prob(actions) and entropy()."""
    import torch

    gen = torch.Generator().manual_seed(1000 + seed)
    n = 0
    formula = ("log pi(a) = -sum_i [ (a_i - mu_i)^2 / (2 sigma_i^2) + log sigma_i "
               "+ log(2 pi) / 2 ], summed over the action dimensions.")
    for batch, dim, per_sample_std in (((), 3, False), ((6,), 2, False), ((4, 2), 3, True)):
        mean = torch.randn(*batch, dim, generator=gen, dtype=torch.float64)
        std_shape = (*batch, dim) if per_sample_std else (dim,)
        log_std = 0.5 * torch.randn(*std_shape, generator=gen, dtype=torch.float64)
        actions = mean + torch.randn(*batch, dim, generator=gen, dtype=torch.float64) * 1.5
        reference = torch.distributions.Independent(
            torch.distributions.Normal(mean, log_std.exp()), 1)
        label = f"DiagGaussian(mean of shape {(*batch, dim)}, log_std of shape {std_shape})"
        dist = call(DiagGaussian, mean, log_std, describe=label)
        describe = f"{label}.log_prob(actions)"
        got = as_tensor(call(dist.log_prob, actions, describe=describe), describe, batch)
        compare_tensors(got, reference.log_prob(actions), describe, formula)
        describe = f"{label}.entropy()"
        got = as_tensor(call(dist.entropy, describe=describe), describe, batch)
        compare_tensors(got, reference.entropy(), describe,
                 "H = sum_i [ log sigma_i + log(2 pi e) / 2 ].")
        n += 2

    # Sampling: shape, reproducibility, moments.
    mean = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    log_std = torch.log(torch.tensor([0.5, 2.0, 1.0], dtype=torch.float64))
    batch_mean = mean.expand(20000, 3)
    dist = call(DiagGaussian, batch_mean, log_std,
                describe="DiagGaussian(mean (20000, 3), log_std (3,))")
    describe = "DiagGaussian(mean (20000, 3), log_std (3,)).sample(generator)"
    draws = as_tensor(call(dist.sample, generator=torch.Generator().manual_seed(seed),
                         describe=describe), describe, (20000, 3))
    again = call(dist.sample, generator=torch.Generator().manual_seed(seed), describe=describe)
    if not torch.equal(draws, again):
        fail(f"{describe} gave different samples for the same generator seed; draw all randomness "
             "from the generator you are given")
    std = log_std.exp()
    se_mean = std / math.sqrt(20000)
    if ((draws.mean(0) - mean).abs() > Z_TOL * se_mean).any():
        fail(f"{describe}: the sample mean is {draws.mean(0).numpy().round(3)}, expected "
             f"{mean.numpy()} (within 5 standard errors); samples are mean + std * noise")
    se_std = std / math.sqrt(2 * 20000)
    if ((draws.std(0) - std).abs() > Z_TOL * se_std).any():
        fail(f"{describe}: the sample std is {draws.std(0).numpy().round(3)}, expected "
             f"{std.numpy()} = exp(log_std) (within 5 standard errors)")
    n += 3

    mean = torch.randn(4, 2, generator=gen, dtype=torch.float64)
    log_std = 0.3 * torch.randn(2, generator=gen, dtype=torch.float64)
    actions = torch.randn(4, 2, generator=gen, dtype=torch.float64)
    check_gradient(DiagGaussian, [mean, log_std], ["mean", "log_std"], actions,
                   "DiagGaussian(mean (4, 2), log_std (2,))")
    return n + 1


# ---------------------------------------------------------------------------------------------
# (d) the cross-entropy method
# ---------------------------------------------------------------------------------------------


def cem_fields(result, describe: str, dim: int) -> tuple[np.ndarray, np.ndarray, list]:
    """A CEM result's ``(mean, std, history)``, with their shapes checked."""
    for attr in ("mean", "std", "history"):
        if not hasattr(result, attr):
            fail(f"{describe} should return a CEMResult(mean=..., std=..., history=...), got "
                 f"{type(result).__name__} without .{attr}")
    mean = np.asarray(result.mean, dtype=np.float64)
    std = np.asarray(result.std, dtype=np.float64)
    if mean.shape != (dim,) or std.shape != (dim,):
        fail(f"{describe}: mean and std should have shape ({dim},), got {mean.shape} and "
             f"{std.shape}")
    return mean, std, list(result.history)


def run_cem_on_quadratic(cem: Callable, center: np.ndarray, seed: int, n_iterations: int = 30,
                         population: int = 100, elite_frac: float = 0.2,
                         init_std: float = 2.0) -> None:
    """CEM must find the maximum of a quadratic, with the right number of evaluations."""
    dim = center.shape[0]
    objective = CountingQuadratic(center)
    describe = (f"cross_entropy_method(f, theta_dim={dim}, n_iterations={n_iterations}, "
                f"population={population}, elite_frac={elite_frac}, init_std={init_std}, "
                f"seed={seed}) with f(theta) = -||theta - c||^2")
    result = call(cem, objective, dim, n_iterations=n_iterations, population=population,
                  elite_frac=elite_frac, init_std=init_std, extra_std=0.0, seed=seed,
                  describe=describe)
    mean, std, history = cem_fields(result, describe, dim)
    if objective.calls != n_iterations * population:
        fail(f"{describe} called the objective {objective.calls} times; it should evaluate each "
             f"of the {population} samples once per iteration ({n_iterations * population} calls)")
    if len(history) != n_iterations:
        fail(f"{describe}: history should have one entry per iteration ({n_iterations}), "
             f"got {len(history)}")
    for i, entry in enumerate(history):
        try:
            mean_score, elite_score = float(entry["mean_score"]), float(entry["elite_score"])
        except (KeyError, TypeError, ValueError):
            fail(f"{describe}: history[{i}] should be a dict with 'mean_score' and "
                 f"'elite_score', got {entry!r}")
        if elite_score < mean_score - 1e-9:
            fail(f"{describe}: history[{i}] has elite_score {elite_score:.4g} below mean_score "
                 f"{mean_score:.4g}; the elite must be the highest scores (np.argsort sorts "
                 "ascending, so take the last n_elite)", mistake="elite_lowest_scores")
    error = float(np.max(np.abs(mean - center)))
    if error > 0.05:
        start = -float(np.sum(center**2))
        end = -float(np.sum((mean - center) ** 2))
        if end < start:
            hint = ("the mean moved away from the maximum: the elite must be the highest scores "
                    "(np.argsort sorts ascending, so take the last n_elite)")
        elif np.allclose(std, init_std):
            hint = "std never changed: refit std to the elite too, each iteration"
        else:
            hint = "refit mean and std to the elite, the top elite_frac of the population"
        fail(f"{describe}: after {n_iterations} iterations the mean should be within 0.05 of c = "
             f"{center.round(3)}, got {mean.round(3)}; {hint}")
    if not (std < init_std).all():
        fail(f"{describe}: std should shrink as the elite concentrate near the maximum, got "
             f"{std.round(4)}")


def check_cem_iterations(cem: Callable, center: np.ndarray, seed: int) -> None:
    """Replay two iterations from the samples the objective saw: fresh noise each iteration,
    and ``extra_std`` added to the refitted standard deviation."""
    dim, population, n_elite, extra_std = center.shape[0], 40, 10, 0.3
    objective = RecordingQuadratic(center)
    describe = (f"cross_entropy_method(f, theta_dim={dim}, n_iterations=2, population=40, "
                f"elite_frac=0.25, init_std=1.5, extra_std={extra_std}, seed={seed})")
    result = call(cem, objective, dim, n_iterations=2, population=population, elite_frac=0.25,
                  init_std=1.5, extra_std=extra_std, seed=seed, describe=describe)
    _, std, _ = cem_fields(result, describe, dim)
    seen = np.asarray(objective.seen, dtype=np.float64).reshape(-1, dim)
    if seen.shape[0] != 2 * population:
        fail(f"{describe} evaluated {seen.shape[0]} samples; it should evaluate {population} "
             "per iteration")
    first, second = seen[:population], seen[population:]
    # The same standard normals reused: each coordinate of the second population is an affine
    # function of the first, correlation exactly 1.
    same = [abs(np.corrcoef(first[:, j], second[:, j])[0, 1]) > 1 - 1e-9 for j in range(dim)]
    if all(same):
        fail(f"{describe}: the second iteration drew the same standard normals as the first "
             "(only shifted and scaled): the generator is created again each iteration. Create "
             "rng = np.random.default_rng(seed) once, before the loop, and keep drawing from it",
             mistake="cem_same_noise_every_iteration")
    scores = -np.sum((second - center) ** 2, axis=1)
    elite = second[np.argsort(scores, kind="stable")[-n_elite:]]
    for ddof in (0, 1):
        if close(std, elite.std(axis=0, ddof=ddof), atol=1e-9, rtol=1e-9):
            fail(f"{describe} returned std = {fmt(std)}, the spread of the last elite alone: "
                 f"extra_std = {extra_std} is added to the refitted standard deviation every "
                 "iteration, std = elite.std(axis=0) + extra_std", mistake="cem_ignores_extra_std")


@register("lab01.cem")
def check_cem(cross_entropy_method: Callable, *, seed: int = 0) -> int:
    """cross_entropy_method(objective, theta_dim, ...) -> CEMResult."""
    rng = np.random.default_rng(seed)
    n = 0
    run_cem_on_quadratic(cross_entropy_method, rng.uniform(-2, 2, size=3), seed)
    n += 1
    check_cem_iterations(cross_entropy_method, rng.uniform(-2, 2, size=3), seed)
    n += 1

    # Reproducible under a seed; a different seed draws different samples.
    def short(s):
        describe = f"cross_entropy_method(f, theta_dim=2, n_iterations=3, population=10, seed={s})"
        result = call(cross_entropy_method, CountingQuadratic(np.ones(2)), 2, n_iterations=3,
                      population=10, elite_frac=0.2, init_std=1.0, extra_std=0.0, seed=s,
                      describe=describe)
        return cem_fields(result, describe, 2)[0]

    if not np.array_equal(short(seed), short(seed)):
        fail("cross_entropy_method gave different results for the same seed; draw every sample "
             "from np.random.default_rng(seed)", mistake="not_reproducible")
    if np.array_equal(short(seed), short(seed + 1)):
        fail("cross_entropy_method gave the same result for seeds "
             f"{seed} and {seed + 1}; draw every sample from np.random.default_rng(seed)",
             mistake="same_result_for_two_seeds")
    n += 2

    # The real thing: a linear policy on CartPole-v1.
    objective = CartPoleReturn(seed)
    describe = (f"cross_entropy_method(cartpole_return, theta_dim=5, n_iterations=15, "
                f"population=50, elite_frac=0.2, init_std=1.0, extra_std=0.1, seed={seed})")
    try:
        result = call(cross_entropy_method, objective, 5, n_iterations=15, population=50,
                      elite_frac=0.2, init_std=1.0, extra_std=0.1, seed=seed, describe=describe)
        mean, _, _ = cem_fields(result, describe, 5)
        returns = [objective.episode(mean, 10_000_019 + 97 * seed + k) for k in range(10)]
    finally:
        objective.close()
    if np.mean(returns) < 475:
        fail(f"{describe}: the final mean policy scores {np.mean(returns):.1f} on 10 fresh "
             "episodes; CEM with these settings reaches 475 or more (CartPole-v1 is solved at 475)")
    return n + 1
