"""Hidden checks for lab 05: further cases that students don't see in their notebook.

They reuse the visible checks' oracles on MDPs the visible checks leave out: FrozenLake 8x8
(terminal states scattered over the map), the deterministic lake, CliffWalking-v1, gamma = 1,
larger and sparser random MDPs, plain Python lists as inputs, and the real gymnasium env as a
second opinion on the success rate of the greedy policy.
"""

from __future__ import annotations

import numpy as np

from rlcourse.checks import call, fail, register
from rlcourse.checks.lab05 import (
    chain_mdp,
    chain_q_uniform,
    deterministic,
    exact_success,
    expect_close,
    frozen_lake,
    label,
    line_mdp,
    oracle_greedy,
    oracle_q_pi,
    oracle_q_star,
    random_mdp,
    random_policy,
    run_advantage,
    run_backup_opt,
    run_backup_pi,
    run_evaluate_exact,
    run_evaluate_iterative,
    run_greedy,
    run_policy_iteration,
    run_q_from_v,
    run_v_from_q,
    run_value_iteration,
)


def cliff_walking(gamma: float):
    """CliffWalking-v1 read from gymnasium's model: the cliff sends the agent back to the start."""
    import gymnasium as gym

    from rlcourse.mdp import TabularMDP

    env = gym.make("CliffWalking-v1")
    try:
        return TabularMDP.from_gym(env, gamma=gamma)
    finally:
        env.close()


@register("lab05.q_from_v", hidden=True)
def hidden_q_from_v(q_from_v, *, seed: int = 0) -> int:
    """FrozenLake 8x8, gamma = 1 with sparse rows, a list as input."""
    rng = np.random.default_rng(1000 + seed)
    lake = frozen_lake("8x8", gamma=0.99)
    run_q_from_v(q_from_v, lake, rng.normal(size=64))  # holes all over the map
    mdp = random_mdp(30, 5, gamma=1.0, seed=2000 + seed, n_terminal=5, branching=4)
    run_q_from_v(q_from_v, mdp, rng.normal(size=30))
    # A list is a fine input too.
    mdp = random_mdp(3, 2, gamma=0.5, seed=3000 + seed)
    run_q_from_v(q_from_v, mdp, rng.normal(size=3).tolist(), "v as a list")
    return 3


@register("lab05.v_from_q", hidden=True)
def hidden_v_from_q(v_from_q, *, seed: int = 0) -> int:
    """A larger table and a single state."""
    rng = np.random.default_rng(1100 + seed)
    run_v_from_q(v_from_q, rng.normal(size=(40, 6)), random_policy(rng, 40, 6),
                 "v_from_q(q of shape (40, 6), stochastic pi)")
    run_v_from_q(v_from_q, rng.normal(size=(1, 3)), np.array([[0.2, 0.3, 0.5]]),
                 "v_from_q(q of shape (1, 3), pi of one state)")
    return 2


@register("lab05.advantage", hidden=True)
def hidden_advantage(advantage, *, seed: int = 0) -> int:
    """A deterministic policy's own action has advantage 0; the chain's closed form."""
    rng = np.random.default_rng(1200 + seed)
    q = rng.normal(size=(9, 4))
    actions = rng.integers(0, 4, size=9)
    got = run_advantage(advantage, q, deterministic(actions, 4),
                        "advantage(q of shape (9, 4), deterministic pi)")
    if not np.allclose(got[np.arange(9), actions], 0.0):
        fail("advantage(q, deterministic pi): A(s, pi(s)) should be 0, the policy's own action "
             "is exactly as good as the policy")
    gamma = 0.9
    run_advantage(advantage, chain_q_uniform(gamma), np.full((2, 2), 0.5),
                  "advantage(closed-form Q^pi of the chain, uniform pi)",
                  np.array([[-0.5, 0.5], [0.5, -0.5]]))
    return 2


@register("lab05.backup_pi", hidden=True)
def hidden_backup_pi(backup_pi, *, seed: int = 0) -> int:
    """FrozenLake 8x8, the fixed point on CliffWalking, gamma = 1."""
    rng = np.random.default_rng(1300 + seed)
    lake = frozen_lake("8x8", gamma=0.99)
    run_backup_pi(backup_pi, lake, rng.normal(size=(64, 4)), random_policy(rng, 64, 4))
    cliff = cliff_walking(0.9)
    pi = random_policy(rng, cliff.n_states, 4)
    q_pi = oracle_q_pi(cliff, pi)
    run_backup_pi(backup_pi, cliff, q_pi, pi, "Q^pi, pi", expected=q_pi)
    mdp = random_mdp(5, 3, gamma=1.0, seed=4000 + seed, n_terminal=2)
    run_backup_pi(backup_pi, mdp, rng.normal(size=(5, 3)), random_policy(rng, 5, 3))
    return 3


@register("lab05.backup_opt", hidden=True)
def hidden_backup_opt(backup_opt, *, seed: int = 0) -> int:
    """FrozenLake 8x8, Q* of FrozenLake 4x4 as a fixed point, gamma = 1."""
    rng = np.random.default_rng(1400 + seed)
    lake = frozen_lake("8x8", gamma=0.99)
    run_backup_opt(backup_opt, lake, 2.0 * rng.normal(size=(64, 4)))
    # Q* of FrozenLake 4x4 is a fixed point of B.
    lake = frozen_lake("4x4", gamma=0.9)
    q_star = oracle_q_star(lake)
    run_backup_opt(backup_opt, lake, q_star, "Q*", q_star)
    mdp = random_mdp(25, 6, gamma=1.0, seed=5000 + seed, n_terminal=4, branching=2)
    run_backup_opt(backup_opt, mdp, rng.normal(size=(25, 6)))
    return 3


@register("lab05.greedy", hidden=True)
def hidden_greedy(greedy, *, seed: int = 0) -> int:
    """Planted round-off ties, large values, a single action."""
    rng = np.random.default_rng(1500 + seed)
    # Planted ties at random places, negative values, a larger table.
    q = -np.abs(rng.normal(size=(50, 5)))
    rows = rng.integers(0, 50, size=15)
    for s in rows:
        tied = rng.choice(5, size=2, replace=False)
        q[s, tied] = q[s].max() + 1.0 + np.array([0.0, 3e-9])
    run_greedy(greedy, q, "greedy(q of shape (50, 5) with planted round-off ties)")
    # Large values: atol is absolute.
    q = np.array([[1e6, 1e6 + 1e-9, 0.0], [2.0, 2.0, 2.0]])
    run_greedy(greedy, q, "greedy(q = [[1e6, 1e6 + 1e-9, 0], [2, 2, 2]])",
               expected_actions=np.array([0, 0]))
    run_greedy(greedy, np.zeros((1, 1)), "greedy(q of shape (1, 1))",
               expected_actions=np.array([0]))
    return 3


@register("lab05.evaluate_exact", hidden=True)
def hidden_evaluate_exact(evaluate_exact, *, seed: int = 0) -> int:
    """FrozenLake 8x8 and 4x4 (gamma = 1), CliffWalking, the three-state line."""
    rng = np.random.default_rng(1600 + seed)
    lake = frozen_lake("8x8", gamma=0.99)
    run_evaluate_exact(evaluate_exact, lake, np.full((64, 4), 0.25), "uniform pi")
    # gamma = 1: the uniform policy on the slippery lake always ends, in a hole or the goal.
    lake1 = frozen_lake("4x4", gamma=1.0)
    run_evaluate_exact(evaluate_exact, lake1, np.full((16, 4), 0.25), "uniform pi")
    cliff = cliff_walking(0.9)
    run_evaluate_exact(evaluate_exact, cliff,
                       deterministic(rng.integers(0, 4, size=cliff.n_states), 4),
                       "deterministic pi")
    run_evaluate_exact(evaluate_exact, line_mdp(0.5), np.full((3, 2), 0.5), "uniform pi",
                       np.array([[1.5, 1.5], [1.0, 1.0], [0.0, 0.0]]))
    return 4


@register("lab05.evaluate_iterative", hidden=True)
def hidden_evaluate_iterative(evaluate_iterative, *, seed: int = 0) -> int:
    """FrozenLake 8x8, gamma = 1, the default start on the chain."""
    rng = np.random.default_rng(1700 + seed)
    lake = frozen_lake("8x8", gamma=0.99)
    pi = random_policy(rng, 64, 4)
    run_evaluate_iterative(evaluate_iterative, lake, pi, 25, rng.normal(size=(64, 4)),
                           "stochastic pi")
    mdp = random_mdp(10, 3, gamma=1.0, seed=6000 + seed, n_terminal=3)
    run_evaluate_iterative(evaluate_iterative, mdp, random_policy(rng, 10, 3), 6,
                           rng.normal(size=(10, 3)), "stochastic pi")
    run_evaluate_iterative(evaluate_iterative, chain_mdp(0.9), np.full((2, 2), 0.5), 2, None,
                           "uniform pi")
    return 3


@register("lab05.value_iteration", hidden=True)
def hidden_value_iteration(value_iteration, *, seed: int = 0) -> int:
    """FrozenLake 8x8, the real env, the deterministic lake, CliffWalking."""
    n = 0
    # FrozenLake 8x8: close to Q*, and its greedy policy reaches the goal as often as the
    # optimal one within 100 steps (exactly, from the model, not sampled).
    lake = frozen_lake("8x8", gamma=0.99)
    q, _ = run_value_iteration(value_iteration, lake, 1e-10, 10_000)
    q_star = oracle_q_star(lake)
    expect_close(q, q_star, f"value_iteration({label(lake)}, tol=1e-10)",
                 "Q* (value iteration's error is at most gamma / (1 - gamma) tol)", atol=1e-7,
                 rtol=0.0)
    actions = oracle_greedy(q).argmax(axis=1)
    best = exact_success(lake, oracle_greedy(q_star).argmax(axis=1), 100)
    if exact_success(lake, actions, 100) < best - 1e-6:
        fail(f"value_iteration({label(lake)}): the greedy policy of your q succeeds less often "
             "than the optimal one")
    n += 1

    # The real env, not the model: FrozenLake 4x4 with gymnasium's own sampler. 1000 episodes
    # have a standard error of 0.014 around 0.74, so 0.68 is 4 standard errors below.
    import gymnasium as gym

    lake4 = frozen_lake("4x4", gamma=0.99)
    q, _ = run_value_iteration(value_iteration, lake4, 1e-10, 10_000)
    actions = oracle_greedy(q).argmax(axis=1)
    env = gym.make("FrozenLake-v1")
    successes = 0
    try:
        for episode in range(1000):
            obs, _ = env.reset(seed=10_000 * seed + episode)
            while True:
                obs, reward, terminated, truncated, _ = env.step(int(actions[obs]))
                if terminated or truncated:
                    successes += reward > 0
                    break
    finally:
        env.close()
    if successes / 1000 < 0.68:
        fail(f"value_iteration(FrozenLake-v1, gamma=0.99): its greedy policy reached the goal in "
             f"{successes} of 1000 episodes of the real env; the optimal policy does in about "
             "740 (0.68 is 4 standard errors below)")
    n += 1

    # The deterministic lake: always reaches the goal. CliffWalking: the path along the cliff,
    # 13 steps, return -13.
    ice = frozen_lake("4x4", gamma=0.99, slippery=False)
    q, _ = run_value_iteration(value_iteration, ice, 1e-10, 10_000)
    if exact_success(ice, oracle_greedy(q).argmax(axis=1), 100) < 1 - 1e-9:
        fail("value_iteration(FrozenLake-v1 is_slippery=False): its greedy policy should reach "
             "the goal every time")
    cliff = cliff_walking(0.99)
    q, _ = run_value_iteration(value_iteration, cliff, 1e-10, 10_000)
    actions = oracle_greedy(q).argmax(axis=1)
    env = gym.make("CliffWalking-v1")
    try:
        obs, _ = env.reset(seed=seed)
        total = 0.0
        for _ in range(100):
            obs, reward, terminated, truncated, _ = env.step(int(actions[obs]))
            total += reward
            if terminated or truncated:
                break
    finally:
        env.close()
    if total != -13:
        fail(f"value_iteration(CliffWalking-v1, gamma=0.99): its greedy policy scored {total:g}; "
             "the optimal path along the cliff takes 13 steps, return -13")
    n += 2

    # A hard cap and gamma = 1 on an MDP that always ends.
    mdp = random_mdp(12, 4, gamma=1.0, seed=7000 + seed, n_terminal=3)
    run_value_iteration(value_iteration, mdp, 1e-9, 10_000)
    run_value_iteration(value_iteration, mdp, 1e-9, 1)
    return n + 2


@register("lab05.policy_iteration", hidden=True)
def hidden_policy_iteration(policy_iteration, *, seed: int = 0) -> int:
    """FrozenLake 8x8, CliffWalking, modified with a few backups, max_iterations."""
    rng = np.random.default_rng(1800 + seed)
    n = 0
    # The same policy as value iteration on FrozenLake 8x8 (true ties in several states).
    run_policy_iteration(policy_iteration, frozen_lake("8x8", gamma=0.99), None, 100)
    n += 1
    run_policy_iteration(policy_iteration, cliff_walking(0.95), None, 100)
    n += 1
    # Modified with a few backups; a larger random MDP.
    mdp = random_mdp(20, 4, gamma=0.9, seed=8000 + seed, n_terminal=2, branching=5)
    run_policy_iteration(policy_iteration, mdp, int(rng.integers(2, 6)), 5000)
    n += 1
    # max_iterations caps the number of evaluations.
    mdp = random_mdp(15, 4, gamma=0.95, seed=9000 + seed)
    describe = f"policy_iteration({label(mdp)}, k=1, tol=1e-10, max_iterations=3)"
    result = call(policy_iteration, mdp, 1, 1e-10, 3, describe=describe)
    try:
        _, _, history = result
        length = len(history)
    except (TypeError, ValueError):
        fail(f"{describe} should return a triple (pi, q, history)")
    if length != 3:
        fail(f"{describe} ran {length} evaluations; with k=1 it cannot converge in 3, so it "
             "should stop after max_iterations = 3")
    n += 1
    return n
