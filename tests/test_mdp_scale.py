"""Tabular MDPs at scale: the sparse model agrees with the dense one, builds without a dense
detour, runs value iteration on a 100 000-state maze, and every linear solve refuses a
policy that never ends at gamma = 1 with a message that names the cause."""

from __future__ import annotations

import tracemalloc
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from scipy import sparse

from rlcourse.mdp import (
    SparseMDP,
    TabularMDP,
    evaluate_policy,
    make_gridworld,
    maze_layout,
    optimal_q,
    require_proper,
    state_visitation,
    uniform_policy,
)
from rlcourse.reference import lab05_bellman as reference

IMPROPER = "never reaches a terminal state at gamma = 1"
ENVS = [("FrozenLake-v1", {}), ("FrozenLake-v1", {"map_name": "8x8"}), ("Taxi-v3", {}),
        ("CliffWalking-v1", {})]
LAYOUTS = [["...G", ".#.P", "S..."], ["S..#.", ".#..G", "..P.."]]


def frozen_lake_8x8(gamma: float) -> tuple[TabularMDP, SparseMDP]:
    env = gym.make("FrozenLake-v1", map_name="8x8")
    try:
        return TabularMDP.from_gym(env, gamma), SparseMDP.from_gym(env, gamma)
    finally:
        env.close()


@pytest.mark.parametrize("env_id, kwargs", ENVS)
def test_sparse_model_read_from_gymnasium_equals_the_dense_one(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    dense, thin = TabularMDP.from_gym(env, 0.95), SparseMDP.from_gym(env, 0.95)
    env.close()
    assert isinstance(thin.P, sparse.csr_array)
    assert thin.P.shape == (dense.n_states * dense.n_actions, dense.n_states)
    np.testing.assert_array_equal(thin.P.toarray().reshape(dense.P.shape), dense.P)
    np.testing.assert_allclose(thin.reward, dense.expected_reward(), rtol=0, atol=1e-14)
    np.testing.assert_array_equal(thin.terminal, dense.terminal)
    np.testing.assert_allclose(thin.initial, dense.initial, rtol=0, atol=1e-15)
    assert thin.name == dense.name


def test_sparse_model_is_built_without_a_dense_array():
    env = gym.make("Taxi-v3")  # 500 states x 6 actions: a dense P alone is 12 MB
    tracemalloc.start()
    try:
        mdp = SparseMDP.from_gym(env, 0.99)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        env.close()
    dense_bytes = 8 * mdp.n_states * mdp.n_actions * mdp.n_states
    assert peak < dense_bytes / 4, f"building used {peak} bytes; one dense P is {dense_bytes}"
    assert mdp.nbytes < dense_bytes / 100


@pytest.mark.parametrize("layout", LAYOUTS)
def test_sparse_gridworld_is_the_dense_gridworld(layout):
    kwargs = {"slip": 0.3, "step_reward": -1.0, "exit_rewards": {"G": 5.0, "P": -3.0},
              "gamma": 1.0}
    dense, thin = make_gridworld(layout, **kwargs), SparseMDP.gridworld(layout, **kwargs)
    np.testing.assert_allclose(thin.P.toarray().reshape(dense.P.shape), dense.P, atol=1e-15)
    np.testing.assert_allclose(thin.reward, dense.expected_reward(), atol=1e-14)
    np.testing.assert_array_equal(thin.terminal, dense.terminal)
    np.testing.assert_array_equal(thin.initial, dense.initial)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("gamma, n_terminal", [(0.9, 0), (0.99, 3), (1.0, 3)])
def test_sparse_backups_values_and_iterations_match_the_dense_reference(seed, gamma, n_terminal):
    dense = TabularMDP.random(40, 3, gamma=gamma, seed=seed, n_terminal=n_terminal, branching=4)
    if n_terminal:  # every step ends the episode with probability 0.2: every policy is proper
        P = 0.8 * dense.P
        P[:, :, -1] += 0.2
        dense = TabularMDP(P, dense.R, gamma, dense.terminal, None, dense.name)
    thin = SparseMDP.from_tabular(dense)
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(40, 3))
    pi = uniform_policy(dense)
    np.testing.assert_allclose(thin.backup(q), reference.backup_opt(dense, q), atol=1e-12)
    np.testing.assert_allclose(thin.backup(q, pi), reference.backup_pi(dense, q, pi), atol=1e-12)
    for got, want in zip(thin.evaluate(pi), evaluate_policy(dense, pi), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-9)
    q_vi, history = thin.value_iteration(tol=1e-10)
    q_ref, history_ref = reference.value_iteration(dense, tol=1e-10)
    assert len(history) == len(history_ref)
    np.testing.assert_allclose(q_vi, q_ref, atol=1e-12)
    actions, q_pi, n_evaluations = thin.policy_iteration()
    assert n_evaluations >= 2
    np.testing.assert_allclose(q_pi, optimal_q(dense), atol=1e-8)
    np.testing.assert_allclose(q_pi.max(axis=1), q_pi[np.arange(40), actions], atol=1e-9)


def test_the_library_oracles_take_a_sparse_mdp():
    dense, thin = frozen_lake_8x8(0.99)
    np.testing.assert_allclose(optimal_q(thin), optimal_q(dense), atol=1e-12)
    actions = optimal_q(dense).argmax(axis=1)
    np.testing.assert_allclose(evaluate_policy(thin, actions)[0],
                               evaluate_policy(dense, actions)[0], atol=1e-12)


# --------------------------------------------------------------------------------------------
# gamma = 1 and a policy that never ends: refused everywhere, with the cause named
# --------------------------------------------------------------------------------------------

def test_numpy_alone_solves_the_singular_system_without_complaint():
    """Why the check exists: on this system np.linalg.solve returns an answer."""
    dense, _ = frozen_lake_8x8(1.0)
    left = np.eye(4)[np.zeros(64, dtype=int)]
    matrix = np.eye(64) - np.einsum("sa,sat->st", left, dense.P) * ~dense.terminal
    assert np.linalg.cond(matrix) > 1e15
    np.linalg.solve(matrix, (left * dense.expected_reward()).sum(axis=1))  # no exception


def always_left_refusals():
    dense, thin = frozen_lake_8x8(1.0)
    left = np.zeros(64, dtype=np.int64)
    table = np.eye(4)[left]
    from autograder.hidden_checks.lab05 import q_pi_by_pairs

    yield "evaluate_policy (dense)", lambda: evaluate_policy(dense, left)
    yield "evaluate_policy (sparse)", lambda: evaluate_policy(thin, left)
    yield "SparseMDP.evaluate", lambda: thin.evaluate(table)
    yield "SparseMDP.policy_iteration", lambda: thin.policy_iteration(left)
    yield "state_visitation", lambda: state_visitation(dense, np.where(table > 0, 0.0, -np.inf))
    yield "reference evaluate_exact", lambda: reference.evaluate_exact(dense, table)
    yield "reference policy_iteration", lambda: reference.policy_iteration(dense)
    yield "hidden check's oracle", lambda: q_pi_by_pairs(dense, table)


@pytest.mark.parametrize("name, solve", list(always_left_refusals()),
                         ids=[name for name, _ in always_left_refusals()])
def test_a_never_ending_policy_at_gamma_one_is_refused_with_its_cause(name, solve):
    with pytest.raises(ValueError, match=IMPROPER) as error:
        solve()
    message = str(error.value)
    assert "Use gamma < 1 or a proper policy" in message
    assert "FrozenLake-v1" in message and "(state " in message


def test_a_policy_that_almost_never_ends_is_refused_as_ill_conditioned():
    dense, _ = frozen_lake_8x8(1.0)
    nearly_left = np.where(np.eye(4)[np.zeros(64, dtype=int)] > 0, 0.0, -690.0)  # 1e-300 off
    with pytest.raises(ValueError, match="ill-conditioned.*almost never reach a terminal state"):
        state_visitation(dense, nearly_left)


def test_the_refusal_names_a_state_that_really_never_ends():
    dense, thin = frozen_lake_8x8(1.0)
    with pytest.raises(ValueError, match=r"from (\d+) of the 53 non-terminal states") as error:
        require_proper(thin, np.zeros(64, dtype=np.int64))
    state = int(str(error.value).split("(state ")[1].split()[0])
    # Follow every transition "always LEFT" allows from that state: no terminal state is hit.
    seen, frontier = {state}, deque([state])
    while frontier:
        s = frontier.popleft()
        assert not dense.terminal[s]
        for s2 in np.flatnonzero(dense.P[s, 0] > 0):
            if int(s2) not in seen:
                seen.add(int(s2))
                frontier.append(int(s2))


def test_a_proper_policy_at_gamma_one_and_any_policy_below_one_are_accepted():
    dense, thin = frozen_lake_8x8(1.0)
    # FrozenLake's optimal policy at gamma = 1 may loop forever where no action risks a hole;
    # the shortest-path policy of CliffWalking always ends.
    env = gym.make("CliffWalking-v1")
    cliff, cliff_thin = TabularMDP.from_gym(env, 1.0), SparseMDP.from_gym(env, 1.0)
    env.close()
    path = cliff_thin.value_iteration()[0].argmax(axis=1)
    require_proper(cliff, path)
    require_proper(cliff_thin, path)
    np.testing.assert_allclose(cliff_thin.evaluate(path)[0], evaluate_policy(cliff, path)[0],
                               atol=1e-9)
    assert evaluate_policy(cliff, path)[0][36] == -13.0  # 13 steps along the cliff's edge
    require_proper(dense.with_gamma(0.999), np.zeros(64, dtype=np.int64))
    thin.with_gamma(0.999).evaluate(np.zeros(64, dtype=np.int64))


# --------------------------------------------------------------------------------------------
# At scale: a 100 000-state maze
# --------------------------------------------------------------------------------------------

def test_value_iteration_solves_a_100k_state_maze_in_o_nonzeros_memory():
    layout = maze_layout(158, 158, seed=0, loops=0.1)
    assert layout.size >= 100_000
    maze = SparseMDP.gridworld(layout, slip=0.1, step_reward=-1.0, exit_rewards={"G": 0.0},
                               gamma=1.0)
    assert maze.nbytes < 30e6  # the dense P and R would take 8 * 2 * 4 * S^2 = 646 GB
    q, history = maze.value_iteration(tol=1e-6)
    assert history[-1] < 1e-6 and len(history) < 5000
    # Follow the greedy policy's intended moves from S: it reaches G through open cells.
    n_cols = layout.shape[1]
    moves = {0: (0, -1), 1: (1, 0), 2: (0, 1), 3: (-1, 0)}
    state, steps = int(np.flatnonzero(layout.ravel() == "S")[0]), 0
    while layout.ravel()[state] != "G":
        row, col = divmod(state, n_cols)
        d_row, d_col = moves[int(q[state].argmax())]
        assert layout[row + d_row, col + d_col] != "#", f"the greedy path hits a wall at {state}"
        state, steps = (row + d_row) * n_cols + col + d_col, steps + 1
        assert steps < layout.size
    v_start = q[int(np.flatnonzero(layout.ravel() == "S")[0])].max()
    assert -v_start >= steps  # slipping only adds steps to the intended path's length


@pytest.mark.parametrize("seed", range(3))
def test_a_maze_without_loops_is_a_tree_that_reaches_every_room(seed):
    layout = maze_layout(12, 9, seed=seed, loops=0.0)
    assert layout.shape == (25, 19) and layout[1, 1] == "S" and layout[-2, -2] == "G"
    open_cells = layout != "#"
    start = (1, 1)
    seen, frontier = {start}, deque([start])
    while frontier:
        r, c = frontier.popleft()
        for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            if open_cells[r + dr, c + dc] and (r + dr, c + dc) not in seen:
                seen.add((r + dr, c + dc))
                frontier.append((r + dr, c + dc))
    assert len(seen) == open_cells.sum()  # connected
    assert open_cells.sum() == 12 * 9 + (12 * 9 - 1)  # rooms plus exactly rooms - 1 passages
    assert (maze_layout(12, 9, seed=seed, loops=0.3) != "#").sum() > open_cells.sum()


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------

def test_sparse_mdp_rejects_bad_input_with_what_to_do():
    dense = TabularMDP.random(5, 2, seed=0)
    good = sparse.csr_array(dense.P.reshape(10, 5))
    with pytest.raises(TypeError, match="scipy sparse matrix.*from_tabular"):
        SparseMDP(dense.P.reshape(10, 5), dense.expected_reward(), 0.9, dense.terminal)
    with pytest.raises(ValueError, match=r"shape \(n_states \* n_actions, n_states\) = \(10, 5\)"):
        SparseMDP(good[:8], dense.expected_reward(), 0.9, dense.terminal)
    bad = good.toarray()
    bad[7] *= 0.5
    with pytest.raises(ValueError, match=r"first bad row: P\[7\], that is s = 3, a = 1"):
        SparseMDP(sparse.csr_array(bad), dense.expected_reward(), 0.9, dense.terminal)
    with pytest.raises(ValueError, match="gamma must lie in"):
        SparseMDP(good, dense.expected_reward(), 1.5, dense.terminal)
    thin = SparseMDP(good, dense.expected_reward(), 0.9, dense.terminal)
    with pytest.raises(ValueError, match=r"actions must lie in \[0, 2\)"):
        thin.evaluate(np.full(5, 2))
    with pytest.raises(ValueError, match="distribution over actions"):
        thin.evaluate(np.full((5, 2), 0.7))
    with pytest.raises(ValueError, match="no start cell"):
        SparseMDP.gridworld(["..G", "..."])
    big = SparseMDP.gridworld(maze_layout(40, 40, seed=0))
    with pytest.raises(MemoryError, match="keep it sparse"):
        big.to_tabular()


def test_sparse_model_is_read_only_and_round_trips_through_dense():
    dense = TabularMDP.random(6, 3, gamma=0.8, seed=5, n_terminal=1)
    thin = SparseMDP.from_tabular(dense)
    with pytest.raises(ValueError):
        thin.P.data[0] = 2.0
    with pytest.raises(ValueError):
        thin.reward[0, 0] = 2.0
    back = thin.to_tabular()
    np.testing.assert_allclose(back.P, dense.P, atol=1e-15)
    np.testing.assert_allclose(optimal_q(back), optimal_q(dense), atol=1e-12)
