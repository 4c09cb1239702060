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
    check_gradient,
    compare_tensors,
    estimate_pair,
    exact_finite_horizon_return,
    make_env,
    run_cem_on_quadratic,
    run_rollout,
)
from rlcourse.checks.toolkit import as_tensor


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

    # A bigger lake, a random table policy.
    table = rng.integers(0, 4, size=64)
    run_rollout(rollout, "FrozenLake-v1", TablePolicy(table), "random_table", 200,
                s, env_kwargs={"map_name": "8x8"}, obs_shape=())
    return 4


@register("lab01.estimate_return", hidden=True)
def hidden_estimate_return(estimate_return, *, seed: int = 0) -> int:
    s = 1000 + 13 * seed

    # Deterministic lake, a path to the goal: every return is 1.
    path = np.array([1, 0, 0, 0, 1, 0, 0, 0, 2, 1, 0, 0, 0, 2, 2, 0])
    env = make_env("FrozenLake-v1", is_slippery=False)
    describe = f"estimate_return(FrozenLake-v1 is_slippery=False, path_policy, 10, 100, seed={s})"
    try:
        mean, stderr = estimate_pair(call(estimate_return, env, TablePolicy(path), 10, 100, s,
                                     describe=describe), describe)
    finally:
        env.close()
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
    return 2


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

    # Nearly deterministic: the entropy goes to 0, log pi(argmax) to 0.
    logits = torch.tensor([[0.0, 60.0, 0.0]], dtype=torch.float64)
    dist = call(Categorical, logits, describe="Categorical(logits [[0, 60, 0]])")
    describe = "Categorical(logits [[0, 60, 0]]).entropy()"
    entropy = as_tensor(call(dist.entropy, describe=describe), describe, (1,))
    compare_tensors(entropy, torch.distributions.Categorical(logits=logits).entropy(), describe, "")

    logits = torch.randn(7, generator=gen, dtype=torch.float64)
    check_gradient(Categorical, [logits], ["logits"], torch.tensor(3),
                   "Categorical(logits of shape (7,))")
    return 4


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
    run_cem_on_quadratic(cross_entropy_method, rng.uniform(-3, 3, size=3), seed + 300,
                         n_iterations=40, population=80, elite_frac=0.25, init_std=3.0)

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
    return 2
