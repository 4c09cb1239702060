"""Hidden checks for lab 01: further cases that students don't see in their notebook.

They reuse the visible checks' oracles (replay, exact finite-horizon evaluation,
torch.distributions, finite differences) on envs, shapes and settings the visible checks
leave out: continuous actions (InvertedPendulum-v5), an env with no time limit of its own
(CliffWalking-v1), FrozenLake 8x8, max_steps=1, float32 tensors, other population sizes.
"""

from __future__ import annotations

import math

import numpy as np

from rlcourse.checks import call, fail, register
from rlcourse.checks.lab01 import (
    CartPoleReturn,
    ConstantPolicy,
    LinearFeedbackPolicy,
    TablePolicy,
    cem_fields,
    check_cem_iterations,
    check_gradient,
    compare_tensors,
    estimate_pair,
    exact_finite_horizon_return,
    make_env,
    run_cem_on_quadratic,
    run_rollout,
)
from rlcourse.checks.toolkit import as_tensor
from rlcourse.probes import CountingQuadratic, RecordSeeds


@register("lab01.rollout", hidden=True)
def hidden_rollout(rollout, *, seed: int = 0) -> int:
    rng = np.random.default_rng(500 + seed)
    s = int(rng.integers(1000))

    # Continuous actions: a damping controller on InvertedPendulum-v5.
    pendulum_policy = LinearFeedbackPolicy([0.0, -3.0, 0.0, -0.5], -3.0, 3.0)
    traj = run_rollout(rollout, "InvertedPendulum-v5", pendulum_policy, "damping_policy", 30, s)
    if traj["actions"].shape != (traj["rewards"].shape[0], 1):
        fail(f"rollout(InvertedPendulum-v5, ...): actions should have shape (T, 1) for a Box "
             f"action space of shape (1,), got {traj['actions'].shape}")

    # No time limit of its own: only max_steps stops it.
    traj = run_rollout(rollout, "CliffWalking-v1", ConstantPolicy(0), "always_up", 25, s,
                       obs_shape=())
    if traj["rewards"].shape[0] != 25 or not traj["truncated"][-1]:
        fail("rollout(CliffWalking-v1, always_up, max_steps=25) should stop after 25 steps with "
             "truncated[-1] True; only max_steps ends this episode")

    # The shortest episode.
    traj = run_rollout(rollout, "CartPole-v1", ConstantPolicy(0), "push_left", 1, s)
    if traj["rewards"].shape[0] != 1 or not traj["truncated"][0]:
        fail("rollout(CartPole-v1, push_left, max_steps=1) should take exactly one step and mark "
             "it truncated")

    # The goal reached on the very step where the env's own time limit ends the episode:
    # a termination, and not a truncation as well.
    path = np.array([1, 0, 0, 0, 1, 0, 0, 0, 2, 1, 0, 0, 0, 2, 2, 0])  # 6 steps to the goal
    traj = run_rollout(rollout, "FrozenLake-v1", TablePolicy(path), "path_policy", 50, s,
                       env_kwargs={"is_slippery": False, "max_episode_steps": 6}, obs_shape=())
    if not (traj["terminated"][-1] and not traj["truncated"][-1]):
        fail("rollout(FrozenLake-v1 is_slippery=False, max_episode_steps=6, path_policy, "
             "max_steps=50): the goal is reached on step 6, as the time limit runs out; that is "
             "a termination, so truncated[-1] must be False", mistake="truncated_on_termination")

    # A bigger lake, a random table policy.
    table = rng.integers(0, 4, size=64)
    run_rollout(rollout, "FrozenLake-v1", TablePolicy(table), "random_table", 200,
                s, env_kwargs={"map_name": "8x8"}, obs_shape=())
    return 5


@register("lab01.estimate_return", hidden=True)
def hidden_estimate_return(estimate_return, *, seed: int = 0) -> int:
    s = 1000 + 13 * seed

    # Deterministic lake, a path to the goal: every return is 1. Every episode is run, each
    # reset with its own seed.
    path = np.array([1, 0, 0, 0, 1, 0, 0, 0, 2, 1, 0, 0, 0, 2, 2, 0])
    env = RecordSeeds("FrozenLake-v1", {"is_slippery": False})
    describe = f"estimate_return(FrozenLake-v1 is_slippery=False, path_policy, 10, 100, seed={s})"
    try:
        mean, stderr = estimate_pair(call(estimate_return, env, TablePolicy(path), 10, 100, s,
                                     describe=describe), describe)
    finally:
        env.close()
    if env.reset_seeds != [s + i for i in range(10)]:
        fail(f"{describe} reset the env with seeds {env.reset_seeds}; it should run exactly 10 "
             f"episodes, episode i with seed {s} + i", mistake="wrong_episodes")
    if not (math.isclose(mean, 1.0) and math.isclose(stderr, 0.0, abs_tol=1e-12)):
        fail(f"{describe} returned ({mean:g}, {stderr:g}); every episode reaches the goal, so "
             "it should be (1, 0)")

    # Slippery lake, a horizon shorter than the env's limit: max_steps must be honoured.
    rng = np.random.default_rng(seed)
    table = np.array([0, 3, 3, 3, 0, 0, 0, 0, 3, 1, 0, 0, 0, 2, 1, 0])
    table[rng.integers(0, 16, size=2)] = rng.integers(0, 4, size=2)
    horizon, n_episodes = 20, 3000
    eta = exact_finite_horizon_return("FrozenLake-v1", table, horizon)
    exact_stderr = math.sqrt(max(eta * (1 - eta), 1e-12) / n_episodes)
    env = make_env("FrozenLake-v1")
    describe = (f"estimate_return(FrozenLake-v1, table_policy, n_episodes={n_episodes}, "
                f"max_steps={horizon}, seed={s})")
    try:
        mean, stderr = estimate_pair(call(estimate_return, env, TablePolicy(table),
                                     n_episodes, horizon, s, describe=describe), describe)
    finally:
        env.close()
    if abs(mean - eta) > 4 * exact_stderr + 1e-12:
        fail(f"{describe} returned mean={mean:.4f}, but the exact eta(pi) within {horizon} steps "
             f"is {eta:.4f} (±{4 * exact_stderr:.4f}); stop each episode after max_steps")
    if eta > 0 and abs(stderr / exact_stderr - 1) > 0.2:
        fail(f"{describe} returned stderr={stderr:.4g}; expected about {exact_stderr:.4g}")

    # Eight episodes whose returns the check replays itself: the standard error exactly, with
    # the sample standard deviation (ddof=1). The lake's good policy reaches the goal in some
    # of them and not in others (at 39 of the first 40 seeds).
    n_small, horizon = 8, 100
    good = np.array([0, 3, 3, 3, 0, 0, 0, 0, 3, 1, 0, 0, 0, 2, 1, 0])
    env = make_env("FrozenLake-v1")
    returns = []
    for i in range(n_small):
        obs, _ = env.reset(seed=s + i)
        total = 0.0
        for _ in range(horizon):
            obs, reward, terminated, truncated, _ = env.step(int(good[int(obs)]))
            total += float(reward)
            if terminated or truncated:
                break
        returns.append(total)
    describe = (f"estimate_return(FrozenLake-v1, good_table_policy, n_episodes={n_small}, "
                f"max_steps={horizon}, seed={s})")
    try:
        mean, stderr = estimate_pair(call(estimate_return, env, TablePolicy(good), n_small,
                                          horizon, s, describe=describe), describe)
    finally:
        env.close()
    want = float(np.std(returns, ddof=1) / math.sqrt(n_small))
    if not (math.isclose(mean, float(np.mean(returns)), abs_tol=1e-12)
            and math.isclose(stderr, want, rel_tol=1e-9, abs_tol=1e-12)):
        fail(f"{describe} returned ({mean:.6g}, {stderr:.6g}); these episodes' returns are "
             f"{returns}, so (mean, std(ddof=1) / sqrt(n)) = ({np.mean(returns):.6g}, "
             f"{want:.6g})", mistake="wrong_stderr")
    return 3


@register("lab01.categorical", hidden=True)
def hidden_categorical(Categorical, *, seed: int = 0) -> int:
    import torch

    gen = torch.Generator().manual_seed(77 + seed)
    logits = torch.randn(2, 3, 4, 5, generator=gen)  # float32, three batch dimensions
    actions = torch.randint(0, 5, (2, 3, 4), generator=gen)
    reference = torch.distributions.Categorical(logits=logits)
    dist = call(Categorical, logits, describe="Categorical(float32 logits of shape (2, 3, 4, 5))")
    describe = "Categorical(float32 logits (2, 3, 4, 5)).log_prob(actions)"
    got = as_tensor(call(dist.log_prob, actions, describe=describe), describe, (2, 3, 4))
    compare_tensors(got, reference.log_prob(actions), describe, "", atol=1e-5)
    describe = "Categorical(float32 logits (2, 3, 4, 5)).sample(generator)"
    draws = as_tensor(call(dist.sample, generator=torch.Generator().manual_seed(seed),
                         describe=describe), describe, (2, 3, 4))
    if draws.min() < 0 or draws.max() > 4:
        fail(f"{describe} drew actions outside 0..4")

    # Large logits: only their differences matter, and nothing may overflow.
    logits = torch.tensor([[1000.0, 999.0, 990.0]] * 3, dtype=torch.float64)
    describe = "Categorical(logits [1000, 999, 990] in 3 rows).log_prob([0, 1, 2])"
    dist = call(Categorical, logits, describe="Categorical(logits [1000, 999, 990] in 3 rows)")
    got = as_tensor(call(dist.log_prob, torch.tensor([0, 1, 2]), describe=describe),
                    describe, (3,))
    compare_tensors(got, torch.distributions.Categorical(logits=logits).log_prob(
        torch.tensor([0, 1, 2])), describe, "subtract the largest logit before exp (or "
        "use torch.log_softmax): exp(1000) overflows", atol=1e-9)

    # Sampling draws every action in proportion: on logits [0, 0] both halves come up.
    describe = "Categorical(logits [0, 0]).sample(generator) x 4000"
    dist = call(Categorical, torch.zeros(4000, 2), describe="Categorical(logits zeros(4000, 2))")
    draws = as_tensor(call(dist.sample, generator=torch.Generator().manual_seed(seed + 5),
                           describe=describe), describe, (4000,))
    share = float((draws == 1).double().mean())
    if abs(share - 0.5) > 5 * 0.5 / math.sqrt(4000):
        fail(f"{describe}: action 1 came up in {share:.1%} of draws from two equal logits; "
             "expected about 50%. Sample from the distribution (torch.multinomial, or inverse "
             "CDF with the generator), not its argmax", mistake="samples_by_argmax")

    # Nearly deterministic: the entropy goes to 0, log pi(argmax) to 0.
    logits = torch.tensor([[0.0, 60.0, 0.0]], dtype=torch.float64)
    dist = call(Categorical, logits, describe="Categorical(logits [[0, 60, 0]])")
    describe = "Categorical(logits [[0, 60, 0]]).entropy()"
    entropy = as_tensor(call(dist.entropy, describe=describe), describe, (1,))
    compare_tensors(entropy, torch.distributions.Categorical(logits=logits).entropy(), describe, "")

    logits = torch.randn(7, generator=gen, dtype=torch.float64)
    check_gradient(Categorical, [logits], ["logits"], torch.tensor(3),
                   "Categorical(logits of shape (7,))")
    return 6


@register("lab01.diag_gaussian", hidden=True)
def hidden_diag_gaussian(DiagGaussian, *, seed: int = 0) -> int:
    import torch

    gen = torch.Generator().manual_seed(99 + seed)
    mean = torch.randn(2, 3, 4, generator=gen)  # float32
    log_std = 0.2 * torch.randn(2, 3, 4, generator=gen)
    actions = torch.randn(2, 3, 4, generator=gen)
    reference = torch.distributions.Independent(torch.distributions.Normal(mean, log_std.exp()), 1)
    label = "DiagGaussian(float32 mean (2, 3, 4), log_std (2, 3, 4))"
    dist = call(DiagGaussian, mean, log_std, describe=label)
    describe = f"{label}.log_prob(actions)"
    compare_tensors(as_tensor(call(dist.log_prob, actions, describe=describe), describe, (2, 3)),
             reference.log_prob(actions), describe, "", atol=1e-4)
    describe = f"{label}.entropy()"
    compare_tensors(as_tensor(call(dist.entropy, describe=describe), describe, (2, 3)),
             reference.entropy(), describe, "", atol=1e-5)
    describe = f"{label}.sample(generator)"
    as_tensor(call(dist.sample, generator=torch.Generator().manual_seed(seed), describe=describe),
            describe, (2, 3, 4))

    mean = torch.randn(3, generator=gen, dtype=torch.float64)
    log_std = torch.randn(3, generator=gen, dtype=torch.float64)
    check_gradient(DiagGaussian, [mean, log_std], ["mean", "log_std"],
                   torch.randn(3, generator=gen, dtype=torch.float64),
                   "DiagGaussian(mean (3,), log_std (3,))")
    return 4


@register("lab01.cem", hidden=True)
def hidden_cem(cross_entropy_method, *, seed: int = 0) -> int:
    rng = np.random.default_rng(300 + seed)
    target = rng.uniform(-3, 3, size=3)
    run_cem_on_quadratic(cross_entropy_method, target, seed + 300,
                         n_iterations=40, population=80, elite_frac=0.25, init_std=3.0)

    # The same seed gives the same run: all randomness from the generator seeded with it.
    describe = (f"cross_entropy_method(f, theta_dim=3, n_iterations=3, population=20, "
                f"elite_frac=0.25, init_std=1.0, seed={seed + 7}) run twice, with "
                "f(theta) = -||theta - c||^2")
    runs = [cem_fields(call(cross_entropy_method, CountingQuadratic(target), 3, n_iterations=3,
                            population=20, elite_frac=0.25, init_std=1.0, seed=seed + 7,
                            describe=describe), describe, 3)[0] for _ in range(2)]
    if not np.array_equal(runs[0], runs[1]):
        fail(f"{describe} gave two different means, {np.round(runs[0], 4).tolist()} and "
             f"{np.round(runs[1], 4).tolist()}: draw every sample from "
             "np.random.default_rng(seed), never from an unseeded generator",
             mistake="not_reproducible")

    # Fresh noise every iteration, and extra_std added to the refitted std: replayed from the
    # samples the objective saw.
    check_cem_iterations(cross_entropy_method, rng.uniform(-2, 2, size=4), seed + 900)

    objective = CartPoleReturn(seed + 1000)
    describe = ("cross_entropy_method(cartpole_return, theta_dim=5, n_iterations=15, "
                f"population=60, elite_frac=0.25, init_std=0.5, extra_std=0.1, seed={seed + 1000})")
    try:
        result = call(cross_entropy_method, objective, 5, n_iterations=15, population=60,
                      elite_frac=0.25, init_std=0.5, extra_std=0.1, seed=seed + 1000,
                      describe=describe)
        mean, _, _ = cem_fields(result, describe, 5)
        returns = [objective.episode(mean, 20_000_033 + 31 * seed + k) for k in range(10)]
    finally:
        objective.close()
    if objective.calls != 15 * 60:
        fail(f"{describe} called the objective {objective.calls} times; expected {15 * 60}")
    if np.mean(returns) < 475:
        fail(f"{describe}: the final policy scores {np.mean(returns):.1f}; expected 475 or more")
    return 4
