"""Lab 05's checks, beyond what tests/test_checks.py tests for every lab: the reference
against closed forms, the independent oracles (with the hidden checks), the textbook and
pymdptoolbox."""

from __future__ import annotations

import numpy as np
import pytest

from rlcourse.checks import lab05 as checks
from rlcourse.checks import run_check
from rlcourse.mdp import TabularMDP, make_gridworld, one_hot, run_episodes
from rlcourse.reference import lab05_bellman as reference
from tests.conftest import hidden_module

oracles = hidden_module("lab05")


def test_an_unfinished_exercise_is_told_to_replace_the_stub():
    def value_iteration(mdp, tol=1e-10, max_iterations=10_000):
        raise NotImplementedError()

    verdict = run_check("lab05.value_iteration", value_iteration)
    assert not verdict.passed
    assert "Replace `raise NotImplementedError()` with your code" in verdict.message


def test_writing_into_an_argument_is_named_in_the_notebook():
    """Seen where the student's code runs in the same process (the notebook, nbgrader).

    Over the grader's bridge the kernel works on a copy, and policy iteration's check catches
    the consequence instead.
    """
    def evaluate_iterative(mdp, pi, k, q0=None):
        q = np.zeros((mdp.n_states, mdp.n_actions)) if q0 is None else np.asarray(q0)
        for _ in range(k):
            q[:] = reference.backup_pi(mdp, q, pi)
        return q

    verdict = run_check("lab05.evaluate_iterative", evaluate_iterative)
    assert not verdict.passed
    assert "changed its argument q0 in place" in verdict.message


def test_a_python_loop_over_states_is_still_correct():
    """The checks grade results, not style: a slow loop that is right passes."""
    def backup_opt(mdp, q):
        out = np.zeros((mdp.n_states, mdp.n_actions))
        for s in range(mdp.n_states):
            for a in range(mdp.n_actions):
                for s2 in range(mdp.n_states):
                    future = 0.0 if mdp.terminal[s2] else max(q[s2])
                    out[s, a] += mdp.P[s, a, s2] * (mdp.R[s, a, s2] + mdp.gamma * future)
        return out

    assert run_check("lab05.backup_opt", backup_opt).passed


# --- the reference against closed forms and the checks' oracles -------------------------------

@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9, 0.99])
def test_value_iteration_on_the_two_state_chain_matches_the_closed_form(gamma):
    q, history = reference.value_iteration(checks.chain_mdp(gamma), tol=1e-13)
    np.testing.assert_allclose(q, checks.chain_q_star(gamma), rtol=1e-10)
    assert history[-1] < 1e-13 <= history[:-1].min(initial=np.inf)


@pytest.mark.parametrize("seed", range(5))
def test_exact_evaluation_is_the_fixed_point_of_the_policy_backup(seed):
    rng = np.random.default_rng(seed)
    mdp = TabularMDP.random(12, 4, gamma=0.95, seed=seed, n_terminal=3, branching=5)
    pi = rng.dirichlet(np.ones(4), size=12)
    q_pi = reference.evaluate_exact(mdp, pi)
    np.testing.assert_allclose(q_pi, oracles.q_pi_by_pairs(mdp, pi), atol=1e-10)
    np.testing.assert_allclose(reference.backup_pi(mdp, q_pi, pi), q_pi, atol=1e-10)
    np.testing.assert_array_equal(q_pi[mdp.terminal], 0.0)


@pytest.mark.parametrize("seed", range(5))
def test_backups_are_gamma_contractions_in_the_max_norm(seed):
    rng = np.random.default_rng(seed)
    mdp = TabularMDP.random(10, 3, gamma=0.9, seed=seed, n_terminal=2)
    pi = rng.dirichlet(np.ones(3), size=10)
    for _ in range(50):
        q1, q2 = rng.normal(size=(2, 10, 3)) * 10.0 ** rng.integers(-3, 3)
        gap = np.abs(q1 - q2).max()
        assert np.abs(reference.backup_opt(mdp, q1) - reference.backup_opt(mdp, q2)).max() \
            <= mdp.gamma * gap + 1e-12
        assert np.abs(reference.backup_pi(mdp, q1, pi) - reference.backup_pi(mdp, q2, pi)).max() \
            <= mdp.gamma * gap + 1e-12


@pytest.mark.parametrize("map_name", ["4x4", "8x8"])
def test_policy_iteration_and_value_iteration_agree_on_frozen_lake(map_name):
    mdp = checks.frozen_lake(map_name, gamma=0.99)
    q_vi, _ = reference.value_iteration(mdp, tol=1e-10)
    pi, q, history = reference.policy_iteration(mdp)
    np.testing.assert_array_equal(reference.greedy(q_vi), pi)
    np.testing.assert_allclose(q_vi, q, atol=1e-7)
    values = [reference.v_from_q(q_i, pi_i) for pi_i, q_i in history]
    assert len(values) >= 3, f"policy iteration stopped after {len(values)} evaluations"
    for before, after in zip(values, values[1:], strict=False):
        assert (after >= before - 1e-10).all()
    pi_modified, q_modified, _ = reference.policy_iteration(mdp, k=5)
    np.testing.assert_array_equal(pi_modified, pi)
    np.testing.assert_allclose(q_modified, q, atol=1e-7)


def test_modified_policy_iteration_with_one_backup_is_value_iteration():
    mdp = TabularMDP.random(6, 3, gamma=0.9, seed=7, n_terminal=1)
    _, _, iterates = oracles.vi_trace(mdp, 1e-10, 5000)
    _, _, history = reference.policy_iteration(mdp, k=1, max_iterations=5000)
    # Both stop at the first change below tol; with one backup per evaluation the policy is
    # already stable there, so the two sequences have the same length, iterate by iterate.
    assert len(history) == len(iterates) > 10
    for (_, q_i), q_vi in zip(history, iterates, strict=True):
        np.testing.assert_allclose(q_i, q_vi, atol=1e-12)


def test_greedy_policy_of_frozen_lake_succeeds_as_published():
    """About 0.74 on the slippery 4x4 lake at gamma = 0.99 (exactly 0.7402 within 100 steps)."""
    mdp = checks.frozen_lake("4x4", gamma=0.99)
    q, _ = reference.value_iteration(mdp, tol=1e-10)
    actions = reference.greedy(q).argmax(axis=1)
    assert oracles.exact_success(mdp, actions, 100) == pytest.approx(0.7402, abs=1e-4)
    returns, lengths = run_episodes(mdp, reference.greedy(q), 10_000, 100, seed=0)
    assert abs(returns.mean() - 0.7402) < 4 * np.sqrt(0.74 * 0.26 / 10_000)
    assert lengths.max() <= 100
    deterministic = checks.frozen_lake("4x4", gamma=0.99, slippery=False)
    q, _ = reference.value_iteration(deterministic, tol=1e-10)
    actions = reference.greedy(q).argmax(axis=1)
    assert oracles.exact_success(deterministic, actions, 100) == pytest.approx(1.0)


def test_gridworld_matches_the_textbook_utilities():
    """Russell and Norvig's 4x3 world (0.8 / 0.1 / 0.1, step -0.04, gamma = 1)."""
    mdp = make_gridworld(["...G", ".#.P", "S..."], slip=0.2, step_reward=-0.04,
                                   gamma=1.0)
    q, _ = reference.value_iteration(mdp, tol=1e-12)
    v = np.where(mdp.terminal, np.nan, q.max(axis=1)).reshape(3, 4)
    textbook = np.array([[0.812, 0.868, 0.918, np.nan],
                         [0.762, np.nan, 0.660, np.nan],
                         [0.705, 0.655, 0.611, 0.388]])
    np.testing.assert_allclose(v, textbook, atol=1e-3)


def test_the_sampler_matches_the_exact_success_probability():
    mdp = checks.frozen_lake("4x4", gamma=0.99)
    actions = np.array([0, 3, 3, 3, 0, 0, 0, 0, 3, 1, 0, 0, 0, 2, 1, 0])
    exact = oracles.exact_success(mdp, actions, 50)
    stderr = np.sqrt(exact * (1 - exact) / 20_000)
    assert abs(checks.sampled_success(mdp, actions, 20_000, 50, seed=0) - exact) < 4 * stderr
    returns, _ = run_episodes(mdp, one_hot(actions, 4), 20_000, 50, seed=1)
    assert abs(returns.mean() - exact) < 4 * stderr


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda mdp: reference.q_from_v(mdp, np.zeros(3)), r"v must have shape \(4,\)"),
        (lambda mdp: reference.backup_pi(mdp, np.zeros((4, 2)), np.ones((4, 2))),
         r"pi\[0\] = \[1.0, 1.0\]"),
        (lambda mdp: reference.evaluate_iterative(mdp, np.full((4, 2), 0.5), -1), "k must be"),
        (lambda mdp: reference.value_iteration(mdp, max_iterations=0), "max_iterations must be"),
        (lambda mdp: reference.policy_iteration(mdp, k=0), "k must be None"),
        (lambda mdp: reference.greedy(np.zeros(4)), "q must have shape"),
    ],
    ids=["v shape", "pi rows", "k < 0", "max_iterations", "k = 0", "q ndim"],
)
def test_bad_arguments_are_rejected_naming_the_argument(call, message):
    mdp = TabularMDP.random(4, 2, gamma=0.9, seed=0)
    with pytest.raises(ValueError, match=message):
        call(mdp)


def test_pymdptoolbox_finds_the_same_optimal_policy():
    import mdptoolbox.mdp as mdptoolbox  # pinned: a failed import is a failure, not a skip
    mdp = TabularMDP.random(20, 4, gamma=0.9, seed=3)
    q, _ = reference.value_iteration(mdp, tol=1e-12)
    solver = mdptoolbox.PolicyIteration(np.transpose(mdp.P, (1, 0, 2)),
                                        mdp.expected_reward(), mdp.gamma)
    solver.run()
    np.testing.assert_array_equal(reference.greedy(q).argmax(axis=1), solver.policy)
    np.testing.assert_allclose(q.max(axis=1), solver.V, atol=1e-8)


def test_a_broken_helper_costs_only_its_own_exercise_and_the_verdict_says_so():
    from tests.conftest import mutant_namespace, mutants_of

    mutant = next(m for m in mutants_of("lab05_bellman") if m.name.startswith("greedy takes"))
    namespace = mutant_namespace("lab05_bellman", mutant)
    assert not run_check("lab05.greedy", namespace["greedy"]).passed
    verdict = run_check("lab05.policy_iteration", namespace["policy_iteration"])
    assert verdict.passed, verdict.message
    assert "graded with the reference `greedy`, since yours fails lab05.greedy" in verdict.message
    # The student's own greedy is back afterwards.
    assert namespace["greedy"].__code__.co_filename.startswith("<")


def test_a_borrowed_helper_carries_no_reference_of_the_exercise_being_graded():
    """The reference's helpers are sent as source, with the reference helpers they call, but
    never the graded exercise's own reference: a policy_iteration that breaks greedy on purpose
    and reaches for greedy.__globals__ finds only the student's code there."""
    from rlcourse.checks import _reference_sources
    from tests.conftest import mutant_namespace, mutants_of

    sources = "\n".join(_reference_sources("lab05", ("evaluate_iterative",),
                                           {"policy_iteration"}))
    assert "def evaluate_iterative(" in sources and "def backup_pi(" in sources
    assert "def policy_iteration(" not in sources
    mutant = next(m for m in mutants_of("lab05_bellman") if m.name.startswith("greedy takes"))
    namespace = mutant_namespace("lab05_bellman", mutant)
    exec(
        "def policy_iteration(mdp, k=None, tol=1e-10, max_iterations=100):\n"
        "    found = greedy.__globals__.get('policy_iteration')\n"
        "    if found is policy_iteration:\n"
        "        raise RuntimeError('only my own code here')\n"
        "    return found(mdp, k, tol, max_iterations)\n", namespace)
    verdict = run_check("lab05.policy_iteration", namespace["policy_iteration"])
    assert not verdict.passed and "only my own code here" in verdict.message, verdict.message


def test_a_verdict_carries_a_stable_id_of_the_mistake_it_recognized():
    from tests.conftest import mutant_namespace, mutants_of

    mutant = next(m for m in mutants_of("lab05_bellman") if m.cell == "relations"
                  and "terminal" in m.name)
    verdict = run_check("lab05.q_from_v", mutant_namespace("lab05_bellman", mutant)["q_from_v"])
    assert verdict.mistake == "lab05.q_from_v/does_not_mask_terminal_states", verdict
    assert run_check("lab05.q_from_v", reference.q_from_v).mistake is None

    def q_from_v(mdp, v):
        raise NotImplementedError()

    assert run_check("lab05.q_from_v", q_from_v).mistake == "lab05.q_from_v/not_done"

    def q_from_v(mdp, v):  # noqa: F811
        return {}["missing"]

    assert run_check("lab05.q_from_v", q_from_v).mistake == "lab05.q_from_v/raised_keyerror"

    def q_from_v(mdp, v):  # noqa: F811
        return np.full((mdp.n_states, mdp.n_actions), 7.0)

    assert run_check("lab05.q_from_v", q_from_v).mistake == "lab05.q_from_v/unnamed"


@pytest.mark.parametrize(("message", "slug"), [
    ("rollout(CartPole-v1, balancing_policy, max_steps=50, seed=3): obs has 50 rows for 50 "
     "steps; it should have 51", "obs_has_rows_for_steps"),
    ("collect_batch(gym.make('CartPole-v1', max_episode_steps=20), policy, n_steps=97, seed=40), "
     "step 19: batch.next_obs[19] is not the observation env.step returned",
     "batch_next_obs_not_observation_env"),
    ("Categorical(logits of size 1000).log_prob(actions) is not finite (nan)", "not_finite_nan"),
    ("q_learning(env, n_steps=1500, seed=3) on FrozenLake-v1 (max_episode_steps=4, a reward for "
     "each state) kept stepping after step 1, which terminated", "kept_stepping_after_step"),
    ("cross_entropy_method(f, theta_dim=3) with f(theta) = -||theta - c||^2: after 30 "
     "iterations the mean should be within 0.05 of c", "after_iterations_mean_should_be_within_of"),
])
def test_an_unnamed_failure_gets_an_id_from_what_its_message_says_is_wrong(message, slug):
    from rlcourse.checks.toolkit import failure_id

    assert failure_id(message) == slug
    # The same failure on other inputs (other numbers) gets the same id.
    assert failure_id(message.replace("3", "7").replace("50", "20")) == slug


def test_a_helper_that_passes_only_with_borrowed_helpers_lends_them_on():
    """A broken q_from_v breaks the student's (correct) backup_pi, which evaluate_iterative
    calls: evaluate_iterative is graded with the reference q_from_v, and keeps its points."""
    from tests.conftest import mutant_namespace, mutants_of

    mutant = next(m for m in mutants_of("lab05_bellman") if m.cell == "relations"
                  and "terminal" in m.name)
    namespace = mutant_namespace("lab05_bellman", mutant)
    helper = run_check("lab05.backup_pi", namespace["backup_pi"])
    assert helper.passed and helper.borrowed == (("q_from_v", "lab05.q_from_v"),), helper
    verdict = run_check("lab05.evaluate_iterative", namespace["evaluate_iterative"])
    assert verdict.passed, verdict.message
    assert "graded with the reference `q_from_v`, since yours fails lab05.q_from_v" \
        in verdict.message


def test_a_helpers_verdict_is_computed_once_per_graded_cell(monkeypatch):
    """The visible and the hidden policy_iteration check both fall back on the reference
    greedy; within one cell (``with checks():``, or the grader's cell) greedy's own check runs
    once, and its verdict still reaches both. Outside such a scope nothing is cached."""
    import rlcourse.checks as checks_module
    from rlcourse.checks import helper_verdicts
    from tests.conftest import mutant_namespace, mutants_of

    runs = []
    real = checks_module._run_once

    def counting(name, *args, **kwargs):
        runs.append(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(checks_module, "_run_once", counting)
    mutant = next(m for m in mutants_of("lab05_bellman") if m.name.startswith("greedy takes"))
    namespace = mutant_namespace("lab05_bellman", mutant)
    with helper_verdicts():
        for hidden in (False, True):
            verdict = run_check("lab05.policy_iteration", namespace["policy_iteration"],
                                hidden=hidden)
            assert verdict.passed and "since yours fails lab05.greedy" in verdict.message
    assert runs.count("lab05.greedy") == 1, runs
    runs.clear()
    for hidden in (False, True):
        run_check("lab05.policy_iteration", namespace["policy_iteration"], hidden=hidden)
    assert runs.count("lab05.greedy") == 2, runs
