"""Hidden checks for lab 06: further cases that students don't see in their notebook.

They reuse the visible checks' oracles (exact action probabilities, hand-computed targets,
the replay of logged transitions, greedy paths on the model) on settings the visible checks
leave out: two and six actions, tiny and huge temperatures, very negative Q-values, a bigger
table, Taxi-v3 (500 states, 6 actions) and the 8x8 lake, a Boltzmann behaviour policy, and
Q-learning's greedy path on CliffWalking with a constant step size.
"""

from __future__ import annotations

import numpy as np

from rlcourse.checks import fail, register
from rlcourse.checks.lab06 import (
    CLIFF_SHORTEST,
    LoopCase,
    check_boltzmann_draws,
    check_boltzmann_probs_case,
    check_epsilon_greedy_case,
    check_replay,
    check_reproducible,
    check_sarsa_is_safe,
    check_update,
    check_uses_rng,
    greedy_cliff_return,
    make_boltzmann,
    make_epsilon_greedy,
    run_cliff,
    uniform_behaviour,
)
from rlcourse.checks.oracles import oracle_def
from rlcourse.checks.toolkit import fmt

# ---------------------------------------------------------------------------------------------
# Oracles the visible checks ask for by name (rlcourse.checks.oracles)
# ---------------------------------------------------------------------------------------------


@oracle_def("lab06.update")
def update_oracle(q, obs, action, reward, next_obs, next_action, terminated, alpha, gamma,
                  sarsa):
    """The lecture's one-step update, from scratch: the TD error and the new ``q[obs,
    action]``; and the TD errors of three mistakes: bootstrapping from the max (Q-learning's
    target in SARSA), from the current action's ``Q(s', a)`` instead of the next one's, and
    through ``terminated``."""
    if sarsa:
        bootstrap = q[next_obs, next_action]
    else:
        bootstrap = max(q[next_obs])
    through = reward + gamma * bootstrap - q[obs, action]
    td_error = reward - q[obs, action] if terminated else through
    return {"td_error": float(td_error), "value": float(q[obs, action] + alpha * td_error),
            "max_error": float(reward + gamma * max(q[next_obs]) - q[obs, action]),
            "current_error": float(reward + gamma * q[next_obs, action] - q[obs, action]),
            "through_error": float(through)}


@register("lab06.epsilon_greedy", hidden=True)
def hidden_epsilon_greedy(epsilon_greedy, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1600 + seed)
    n = 0
    for epsilon, n_actions in [(0.05, 2), (0.9, 6), (0.4, 2)]:
        q_values = rng.normal(size=n_actions) * 100  # large values change nothing here
        check_epsilon_greedy_case(epsilon_greedy, q_values, epsilon, 20_000, seed + n)
        n += 1
    # A column of a table: a strided view, not a fresh array.
    table = rng.normal(size=(5, 3))
    check_epsilon_greedy_case(epsilon_greedy, table[:, 1], 0.3, 10_000, seed + n)
    n += 1
    # Every draw from the rng it is given, with another epsilon and action count.
    q_values = rng.normal(size=6)
    check_uses_rng(epsilon_greedy, (q_values, 0.7),
                   f"epsilon_greedy(q_values={fmt(q_values)}, epsilon=0.7, rng)", seed + 50)
    return n + 1


@register("lab06.boltzmann", hidden=True)
def hidden_boltzmann(boltzmann_probs, boltzmann, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1700 + seed)
    n = 0
    # exp(-1000) underflows to 0, and 0 / 0 is nan, unless the max is subtracted.
    check_boltzmann_probs_case(boltzmann_probs, -1000.0 + rng.normal(size=4), 1.0)
    # A tiny temperature is nearly greedy; a huge one nearly uniform.
    check_boltzmann_probs_case(boltzmann_probs, rng.normal(size=3), 0.01)
    check_boltzmann_probs_case(boltzmann_probs, rng.normal(size=6), 100.0)
    check_boltzmann_probs_case(boltzmann_probs, 500.0 * rng.normal(size=5), 0.5)
    n += 4
    check_boltzmann_draws(boltzmann, rng.normal(size=6), 2.0, 10_000, seed + 1)
    check_boltzmann_draws(boltzmann, 5000.0 + rng.normal(size=2), 1.0, 5_000, seed + 2)
    return n + 2


@register("lab06.q_learning_update", hidden=True)
def hidden_q_learning_update(q_learning_update, *, seed: int = 0) -> int:
    return check_update(q_learning_update, sarsa=False, seed=seed + 50, n_states=12,
                        n_actions=4, n_random=60)


@register("lab06.sarsa_update", hidden=True)
def hidden_sarsa_update(sarsa_update, *, seed: int = 0) -> int:
    return check_update(sarsa_update, sarsa=True, seed=seed + 50, n_states=12, n_actions=4,
                        n_random=60)


@register("lab06.q_learning", hidden=True)
def hidden_q_learning(q_learning, *, seed: int = 0) -> int:
    s = 1000 + 13 * seed
    n = 0
    # A bigger table and an off-policy behaviour of another kind.
    case = LoopCase("Taxi-v3", {"max_episode_steps": 12}, 1500, 0.9, 0.7, make_boltzmann(2.0),
                    "boltzmann(2.0)", s)
    check_replay(q_learning, case, sarsa=False)
    case = LoopCase("FrozenLake-v1", {"map_name": "8x8", "max_episode_steps": 6}, 1500, 0.99,
                    0.8, uniform_behaviour, "uniform_random", s + 1, end_probability=0.05,
                    state_rewards=True)
    check_replay(q_learning, case, sarsa=False)
    n += 2
    check_reproducible(q_learning, LoopCase("CliffWalking-v1", {}, 300, 1.0, 0.5,
                                            make_epsilon_greedy(0.2), "epsilon_greedy(0.2)", s),
                       sarsa=False)
    n += 1
    # Q-learning learns Q*: its greedy path is the shortest one, along the edge of the cliff.
    fields, describe = run_cliff(q_learning, "q_learning", s, n_steps=10_000, omega=0.0,
                                 alpha=0.5)
    total, path = greedy_cliff_return(fields["q"])
    if total != CLIFF_SHORTEST:
        fail(f"{describe}: the greedy path of the learned Q scores {total} (states {path[:15]}); "
             f"Q-learning learns Q*, whose greedy path is the shortest one, {CLIFF_SHORTEST:g}. "
             "Bootstrap from max_a' Q(s', a')")
    return n + 1


@register("lab06.sarsa", hidden=True)
def hidden_sarsa(sarsa, *, seed: int = 0) -> int:
    s = 2000 + 17 * seed
    n = 0
    case = LoopCase("Taxi-v3", {"max_episode_steps": 12}, 1500, 0.9, 0.7, make_boltzmann(2.0),
                    "boltzmann(2.0)", s)
    check_replay(sarsa, case, sarsa=True)
    case = LoopCase("FrozenLake-v1", {"map_name": "8x8", "max_episode_steps": 6}, 1500, 0.99,
                    0.8, make_epsilon_greedy(0.4), "epsilon_greedy(0.4)", s + 1,
                    end_probability=0.1, state_rewards=True)
    check_replay(sarsa, case, sarsa=True)
    n += 2
    check_reproducible(sarsa, LoopCase("CliffWalking-v1", {}, 300, 1.0, 0.5,
                                       make_epsilon_greedy(0.2), "epsilon_greedy(0.2)", s),
                       sarsa=True)
    n += 1
    check_sarsa_is_safe(sarsa, seed=s)
    return n + 1
