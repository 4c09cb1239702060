"""Lab 06's checks, beyond what tests/test_checks.py tests for every lab: the oracles the
checks lean on (value iteration, the replay of a logged run) and the updates' edge cases."""

from __future__ import annotations

import numpy as np
import pytest

from rlcourse.checks import run_check
from rlcourse.checks.lab06 import Rule, parse_log, replay
from rlcourse.mdp import TabularMDP, evaluate_policy, optimal_q
from rlcourse.probes import RecordEvents, make_env
from rlcourse.reference import lab06_sampled_backups as reference

# --- the oracles the checks lean on -------------------------------------------------------------

def test_value_iteration_on_a_two_state_chain_matches_the_closed_form():
    # State 0 pays 1 per step and stays (action 0) or moves to the terminal state 1 paying 0.
    P = np.zeros((2, 2, 2))
    P[0, 0, 0] = P[0, 1, 1] = 1.0
    P[1, :, 1] = 1.0
    R = np.zeros((2, 2, 2))
    R[0, 0, 0] = 1.0
    mdp = TabularMDP(P, R, 0.9, np.array([False, True]))
    q = optimal_q(mdp)
    np.testing.assert_allclose(q[0], [1 / (1 - 0.9), 0.0], atol=1e-9)
    np.testing.assert_allclose(evaluate_policy(mdp, np.array([0, 0]))[0], [10.0, 0.0], atol=1e-9)


def test_greedy_policy_of_q_star_is_optimal_on_frozen_lake():
    env = make_env("FrozenLake-v1")
    mdp = TabularMDP.from_gym(env, gamma=0.95)
    env.close()
    q = optimal_q(mdp)
    v, _ = evaluate_policy(mdp, q.argmax(axis=1))
    np.testing.assert_allclose(v, q.max(axis=1), atol=1e-9)


def test_replay_of_the_reference_log_reproduces_its_q_table():
    events = []
    env = RecordEvents(make_env("FrozenLake-v1", max_episode_steps=5), events)
    result = reference.q_learning(env, 500, 0.9, reference.polynomial_step_size(0.7),
                                  reference.uniform_random, seed=4)
    env.close()
    steps, episodes = parse_log(events, "q_learning(...)", 500, 4)
    q, visits = replay(steps, 16, 4, 0.9, reference.polynomial_step_size(0.7), Rule(sarsa=False))
    np.testing.assert_allclose(result.q, q, atol=1e-12)
    np.testing.assert_array_equal(result.visits, visits)
    assert [e.end for e in episodes] == result.episode_ends.tolist()
    assert any(s.truncated for s in steps) and any(s.terminated for s in steps)


def test_two_seeded_runs_match_and_another_seed_differs():
    def policy(q_values, rng):
        return reference.epsilon_greedy(q_values, 0.2, rng)

    def run(seed):
        env = make_env("CliffWalking-v1")
        out = reference.sarsa(env, 400, 1.0, reference.constant_step_size(0.5), policy, seed)
        env.close()
        return out.q

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


def test_boltzmann_is_finite_for_huge_values_and_near_greedy_when_cold():
    probs = reference.boltzmann_probs(np.array([1e6, 1e6 - 1.0, -1e6]), 1.0)
    np.testing.assert_allclose(probs, [1 / (1 + np.exp(-1)), np.exp(-1) / (1 + np.exp(-1)), 0.0])
    assert reference.boltzmann_probs(np.array([0.0, 1.0]), 1e-3)[1] == pytest.approx(1.0)


def test_a_truncated_step_bootstraps_and_a_terminated_one_does_not():
    q = np.array([[0.0, 0.0], [4.0, 2.0]])
    assert reference.q_learning_update(q.copy(), 0, 0, 1.0, 1, False, 1.0, 0.5) == 3.0
    assert reference.q_learning_update(q.copy(), 0, 0, 1.0, 1, True, 1.0, 0.5) == 1.0
    assert reference.sarsa_update(q.copy(), 0, 0, 1.0, 1, 1, False, 1.0, 0.5) == 2.0


def test_an_unfinished_loop_is_told_to_replace_the_stub():
    def q_learning(env, n_steps, gamma, step_size, behaviour, seed=0):
        raise NotImplementedError()

    verdict = run_check("lab06.q_learning", q_learning)
    assert not verdict.passed
    assert "Replace `raise NotImplementedError()` with your code" in verdict.message


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_loop_cases_reach_every_episode_boundary_corner(seed):
    """The replays of both loops meet, at every seed: a fall into a hole on the step the time
    limit ends (terminated and truncated at once), a termination on an episode's first step,
    and plain truncations. The counts are of the reference's runs; a student's loop that
    follows its behaviour sees the same env."""
    from rlcourse.checks import lab06 as c
    from rlcourse.reference import lab06_sampled_backups as ref

    def corners(loop, case, sarsa):
        _, steps, _, _ = c.run_loop(loop, case, sarsa)
        both = first = cut = 0
        new_episode = True
        for step in steps:
            both += step.terminated and step.truncated
            first += new_episode and step.terminated
            cut += step.truncated and not step.terminated
            new_episode = step.terminated or step.truncated
        return np.array([both, first, cut])

    q = sum(corners(ref.q_learning, case, False) for case in c.q_learning_cases(seed))
    sarsa = sum(corners(ref.sarsa, case, True) for case in c.sarsa_cases(seed))
    assert (q >= 3).all() and (sarsa >= 3).all(), (q, sarsa)
