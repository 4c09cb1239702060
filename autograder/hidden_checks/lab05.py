"""Hidden checks for lab 05: further cases that students don't see in their notebook.

The oracles the visible checks ask for by name are defined here, with the grader, so that no
student's package holds them. The hidden cases run them on MDPs the visible checks leave out:
FrozenLake 8x8 (terminal states scattered over the map), the deterministic lake,
CliffWalking-v1, gamma = 1, larger and sparser random MDPs, plain Python lists as inputs, and
the real gymnasium env as a second opinion on the success rate of the greedy policy.
"""

from __future__ import annotations

import numpy as np

from rlcourse.checks import call, fail, register
from rlcourse.checks.lab05 import (
    GREEDY_ATOL,
    chain_mdp,
    chain_q_uniform,
    deterministic,
    expect_close,
    frozen_lake,
    label,
    line_mdp,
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
from rlcourse.checks.oracles import oracle_def
from rlcourse.mdp import TabularMDP, require_proper

# ---------------------------------------------------------------------------------------------
# Oracles: the answers (and each named mistake's answer) the visible checks ask for by name
# (rlcourse.checks.oracles). Written differently from the reference: look-aheads by einsum over
# R[s, a, s'] instead of P @ v, evaluation by a linear solve over state-action pairs.
# ---------------------------------------------------------------------------------------------

def look_ahead(mdp: TabularMDP, v, *, mask: bool = True, gamma: float | None = None,
               R: np.ndarray | None = None) -> np.ndarray:
    """``sum_s' P[s, a, s'] (R[s, a, s'] + gamma v[s'])``; the keywords build known mistakes."""
    gamma = mdp.gamma if gamma is None else gamma
    R = mdp.R if R is None else R
    v = np.asarray(v, dtype=np.float64)
    v_next = np.where(mdp.terminal, 0.0, v) if mask else v
    return np.einsum("sat,sat->sa", mdp.P, R + gamma * v_next[None, None, :])


def b_pi(mdp: TabularMDP, q: np.ndarray, pi: np.ndarray, **mistake) -> np.ndarray:
    """``B^pi q`` (keywords as in :func:`look_ahead`)."""
    return look_ahead(mdp, np.einsum("sa,sa->s", pi, q), **mistake)


def b_opt(mdp: TabularMDP, q: np.ndarray, **mistake) -> np.ndarray:
    """``B q`` (keywords as in :func:`look_ahead`)."""
    return look_ahead(mdp, np.max(q, axis=1), **mistake)


def q_pi_by_pairs(mdp: TabularMDP, pi: np.ndarray) -> np.ndarray:
    """``Q^pi`` by a linear solve over state-action pairs: ``(I - gamma T_pi) q = r``.

    ``T_pi[(s, a), (s', a')] = P[s, a, s'] (1 - terminal[s']) pi(a' | s')``. Past 64 pairs the
    same equation is solved for ``V^pi`` over states instead: LAPACK turns multithreaded above
    about 100 unknowns, which on a busy two-core machine costs a hundred times more.
    """
    require_proper(mdp, pi)  # at gamma = 1 a never-ending policy has no values to compare
    n_states, n_actions = mdp.n_states, mdp.n_actions
    keep = (~mdp.terminal).astype(np.float64)
    r = np.einsum("sat,sat->sa", mdp.P, mdp.R)
    if n_states * n_actions <= 64:
        T = np.einsum("sat,t,tb->satb", mdp.P, keep, pi).reshape(n_states * n_actions, -1)
        q = np.linalg.solve(np.eye(n_states * n_actions) - mdp.gamma * T, r.reshape(-1))
        return q.reshape(n_states, n_actions)
    T = np.einsum("sa,sat,t->st", pi, mdp.P, keep)
    v = np.linalg.solve(np.eye(n_states) - mdp.gamma * T, np.einsum("sa,sa->s", pi, r))
    return r + mdp.gamma * np.einsum("sat,t,t->sa", mdp.P, keep, v)


def greedy_loop(q: np.ndarray, atol: float = GREEDY_ATOL) -> np.ndarray:
    """One-hot greedy policy, ties (within ``atol``) to the lowest index, written with a loop."""
    q = np.asarray(q, dtype=np.float64)
    actions = np.empty(q.shape[0], dtype=np.int64)
    for s, row in enumerate(q):
        actions[s] = next(a for a in range(row.shape[0]) if row[a] >= row.max() - atol)
    return deterministic(actions, q.shape[1])


def vi_trace(mdp: TabularMDP, tol: float, max_iterations: int, *, gauss_seidel: bool = False,
             gamma: float | None = None) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Value iteration from 0 as the lab specifies it: ``(q, history, iterates)``.

    With ``gauss_seidel`` each state's row is updated in place, in state order: the mistake the
    checks name when the history matches it.
    """
    q = np.zeros((mdp.n_states, mdp.n_actions))
    history, iterates = [], []
    for _ in range(max_iterations):
        if gauss_seidel:
            q_next = q.copy()
            for s in range(mdp.n_states):
                q_next[s] = b_opt(mdp, q_next, gamma=gamma)[s]
        else:
            q_next = b_opt(mdp, q, gamma=gamma)
        change = float(np.max(np.abs(q_next - q)))
        history.append(change)
        q = q_next
        iterates.append(q)
        if change < tol:
            break
    return q, np.array(history), iterates


def q_star_exact(mdp: TabularMDP) -> np.ndarray:
    """``Q*`` exactly: policy iteration with state-action linear solves, from greedy(r)."""
    pi = greedy_loop(np.einsum("sat,sat->sa", mdp.P, mdp.R))
    for _ in range(500):
        q = q_pi_by_pairs(mdp, pi)
        pi_next = greedy_loop(q)
        if np.array_equal(pi_next, pi):
            return q
        pi = pi_next
    raise RuntimeError(f"the oracle's policy iteration did not settle on {label(mdp)}")


def exact_success(mdp: TabularMDP, actions: np.ndarray, max_steps: int) -> float:
    """Probability that a deterministic policy reaches the goal within ``max_steps``.

    For MDPs like FrozenLake, whose only reward is 1 on arrival at the goal.
    """
    states = np.arange(mdp.n_states)
    P_pi = mdp.P[states, actions]
    r_pi = np.einsum("st,st->s", P_pi, mdp.R[states, actions])
    value = np.zeros(mdp.n_states)
    for _ in range(max_steps):
        value = r_pi + P_pi @ value
    return float(mdp.initial @ value)


def _terminals(mdp: TabularMDP) -> list[int]:
    return np.flatnonzero(mdp.terminal).tolist()


@oracle_def("lab05.q_from_v")
def q_from_v_oracle(mdp: TabularMDP, v):
    """``(Q, mistakes)``: the look-ahead and what each known mistake returns instead."""
    return look_ahead(mdp, v), [
        (look_ahead(mdp, v, mask=False),
         f"it does not mask terminal states: it used v at terminal state(s) {_terminals(mdp)}. A "
         "terminal next state is worth 0 whatever v holds there: use "
         "np.where(mdp.terminal, 0, v) (or v * ~mdp.terminal) before the expectation"),
        (look_ahead(mdp, v, R=np.transpose(mdp.R, (2, 1, 0))),
         "it uses the rewards of the wrong transition, R[s', a, s] instead of R[s, a, s']. "
         "The reward of taking a in s and landing in s' is R[s, a, s']; its expectation is "
         "mdp.expected_reward()"),
        (look_ahead(mdp, v, gamma=1.0),
         "it forgets gamma: the value of the next state is discounted, r(s, a) + gamma "
         "sum_s' P[s, a, s'] V(s')"),
        (look_ahead(mdp, v, mask=False, gamma=1.0),
         "it forgets gamma and does not mask terminal states"),
    ]


@oracle_def("lab05.v_from_q")
def v_from_q_oracle(q, pi):
    return np.einsum("sa,sa->s", pi, q), [
        (q.max(axis=1), "it takes the max over actions; V^pi averages Q over pi(a|s) (the max "
                        "is the value of the greedy policy, not of pi)"),
        ((pi * q).sum(axis=0), "it sums over the wrong axis (states, axis 0); sum over the "
                               "actions of each state, axis=1"),
        (q.mean(axis=1), "it averages Q uniformly over actions; weight each action by pi(a|s)"),
    ]


@oracle_def("lab05.advantage")
def advantage_oracle(q, pi):
    v = np.einsum("sa,sa->s", pi, q)
    mistakes = []
    if q.shape[0] == q.shape[1]:
        mistakes.append((q - v[None, :], "it subtracts V along the wrong axis: A[s, a] = Q[s, a] "
                                         "- V[s] needs v[:, None], one V per row (state)"))
    return q - v[:, None], mistakes + [
        (q - q.max(axis=1, keepdims=True), "it subtracts max_a Q(s, a); the advantage of pi "
                                           "subtracts V^pi(s) = sum_a pi(a|s) Q(s, a)"),
        (v[:, None] - q, "its sign is flipped: A = Q - V"),
    ]


@oracle_def("lab05.backup_pi")
def backup_pi_oracle(mdp: TabularMDP, q, pi):
    return b_pi(mdp, q, pi), [
        (b_pi(mdp, q, pi, mask=False),
         f"it does not mask terminal states: it backed up q at terminal state(s) "
         f"{_terminals(mdp)}. A terminal next state is worth 0 whatever q holds there"),
        (b_opt(mdp, q),
         "it takes the max over next actions, which is the optimality backup B. B^pi averages "
         "over the policy: sum_a' pi(a'|s') Q(s', a')"),
        (b_pi(mdp, q, pi, gamma=1.0), "it forgets gamma: the next state's value is discounted"),
    ]


@oracle_def("lab05.backup_opt")
def backup_opt_oracle(mdp: TabularMDP, q):
    mistakes = [
        (b_opt(mdp, q, mask=False),
         f"it does not mask terminal states: it backed up q at terminal state(s) "
         f"{_terminals(mdp)}. A terminal next state is worth 0 whatever q holds there"),
    ]
    if mdp.n_states == mdp.n_actions:
        mistakes.append((look_ahead(mdp, q.max(axis=0)),
                         "it takes the max over the wrong axis (over states, axis 0); V(s') = "
                         "max_a' Q(s', a') is a max over the actions of each state, axis=1"))
    return b_opt(mdp, q), mistakes + [
        (look_ahead(mdp, q.mean(axis=1)),
         "it averages over next actions; the optimality backup takes the max over them"),
        (b_opt(mdp, q, gamma=1.0), "it forgets gamma: the next state's value is discounted"),
    ]


@oracle_def("lab05.greedy")
def greedy_oracle(q, atol):
    return greedy_loop(q, atol)


@oracle_def("lab05.q_pi")
def q_pi_oracle(mdp: TabularMDP, pi):
    return q_pi_by_pairs(mdp, pi)


@oracle_def("lab05.evaluate_exact")
def evaluate_exact_oracle(mdp: TabularMDP, pi):
    """``(Q^pi, mistakes)``; a mistake whose linear system is singular gives no answer."""
    mistakes = []
    keep = (~mdp.terminal).astype(np.float64)
    r_pi = np.einsum("sa,sat,sat->s", pi, mdp.P, mdp.R)
    P_pi = np.einsum("sa,sat->st", pi, mdp.P)
    eye = np.eye(mdp.n_states)
    transposed = ("it uses P_pi transposed: P_pi[s, s'] = sum_a pi(a|s) P[s, a, s'] has one row "
                  "per current state s (einsum 'sa,sat->st')")
    for matrix, message in [
        (eye - P_pi * keep,
         "it forgets gamma in the linear system: solve (I - gamma P_pi D) V = r_pi"),
        (eye - mdp.gamma * P_pi.T * keep[:, None], transposed),
        (eye - mdp.gamma * P_pi.T * keep, transposed),
    ]:
        if np.linalg.cond(matrix) > 1e12:  # singular or nearly: no prediction to compare
            continue
        v = np.linalg.solve(matrix, r_pi)
        mistakes += [(look_ahead(mdp, v), message), (look_ahead(mdp, v, gamma=1.0), message)]
    return q_pi_by_pairs(mdp, pi), mistakes


@oracle_def("lab05.evaluate_iterative")
def evaluate_iterative_oracle(mdp: TabularMDP, pi, k: int, q0, q0_given: bool):
    """``k`` backups of ``B^pi`` from ``q0``, and what the known mistakes return instead."""
    def iterate(n_backups, start=q0, **mistake):
        q = np.array(start, dtype=np.float64)
        for _ in range(n_backups):
            q = b_pi(mdp, q, pi, **mistake)
        return q

    gauss_seidel = np.array(q0, dtype=np.float64)
    for _ in range(k):
        for s in range(mdp.n_states):
            gauss_seidel[s] = b_pi(mdp, gauss_seidel, pi)[s]
    mistakes = [
        (gauss_seidel,
         "it updates the table in place, state by state, so later states already see the new "
         "values of earlier ones (Gauss-Seidel). The backups must be synchronous (Jacobi): "
         "compute the whole new table from the previous one, q = backup_pi(mdp, q, pi)"),
        (iterate(k, mask=False),
         "it does not mask terminal states: a terminal next state is worth 0 whatever q0 holds"),
        (iterate(k, gamma=1.0), "it forgets gamma in the backups"),
    ]
    if q0_given and np.abs(q0).max() > 0:
        mistakes.append((iterate(k, np.zeros_like(q0)),
                         "it ignores q0 and starts from zeros; start from a copy of q0 when it "
                         "is given (policy iteration relies on it)"))
    if k >= 1:
        mistakes.append((iterate(k - 1),
                         f"it ran {k - 1} backups; it should run exactly k = {k} backups"))
    mistakes.append((iterate(k + 1),
                     f"it ran {k + 1} backups; it should run exactly k = {k} backups"))
    return iterate(k), mistakes


@oracle_def("lab05.value_iteration")
def value_iteration_oracle(mdp: TabularMDP, tol: float, max_iterations: int):
    """The trace the lab specifies and the traces of the named mistakes.

    ``{"q", "history", "n_backups", "before_last", "norms"}`` (``norms``: the size of the first
    two iterates, which a history of sizes instead of changes holds), plus ``"mistakes"``, the
    histories of Gauss-Seidel backups and of a forgotten gamma with their messages.
    """
    q, history, iterates = vi_trace(mdp, tol, max_iterations)
    mistakes = [
        (vi_trace(mdp, tol, max_iterations, gauss_seidel=True)[1],
         "its backups are not synchronous: it updates the table in place, state by state, so "
         "later states see the new values of earlier ones (Gauss-Seidel). Compute the whole new "
         "table from the previous one, then replace it"),
        (vi_trace(mdp, tol, max_iterations, gamma=1.0)[1], "it forgets gamma in the backup"),
    ]
    return {"q": q, "history": history, "n_backups": len(iterates),
            "before_last": iterates[-2] if len(iterates) >= 2 else None,
            "norms": np.array([np.abs(it).max() for it in iterates[:2]]), "mistakes": mistakes}


@oracle_def("lab05.policy_iteration")
def policy_iteration_oracle(mdp: TabularMDP, tol: float, max_iterations: int, k):
    """``(Q*, greedy(Q*), value iteration's iterates)``: the last only for ``k = 1``, where
    policy iteration is value iteration iterate by iterate."""
    q_star = q_star_exact(mdp)
    iterates = vi_trace(mdp, tol, max_iterations)[2] if k == 1 else []
    return q_star, greedy_loop(q_star), iterates


def cliff_walking(gamma: float):
    """CliffWalking-v1 read from gymnasium's model: the cliff sends the agent back to the start."""
    import gymnasium as gym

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
    q_pi = q_pi_by_pairs(cliff, pi)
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
    q_star = q_star_exact(lake)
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
    # Large values: atol is absolute, not relative to their size (1e-3 apart at 1e6 is no tie).
    q = np.array([[1e6, 1e6 + 1e-9, 0.0], [1e6, 1e6 + 1e-3, 0.0], [2.0, 2.0, 2.0]])
    run_greedy(greedy, q, "greedy(q = [[1e6, 1e6 + 1e-9, 0], [1e6, 1e6 + 1e-3, 0], [2, 2, 2]])",
               expected_actions=np.array([0, 1, 0]))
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
    q_star = q_star_exact(lake)
    expect_close(q, q_star, f"value_iteration({label(lake)}, tol=1e-10)",
                 "Q* (value iteration's error is at most gamma / (1 - gamma) tol)", atol=1e-7,
                 rtol=0.0)
    actions = greedy_loop(q).argmax(axis=1)
    best = exact_success(lake, greedy_loop(q_star).argmax(axis=1), 100)
    if exact_success(lake, actions, 100) < best - 1e-6:
        fail(f"value_iteration({label(lake)}): the greedy policy of your q succeeds less often "
             "than the optimal one")
    n += 1

    # The real env, not the model: FrozenLake 4x4 with gymnasium's own sampler. 1000 episodes
    # have a standard error of 0.014 around 0.74, so 0.68 is 4 standard errors below.
    import gymnasium as gym

    lake4 = frozen_lake("4x4", gamma=0.99)
    q, _ = run_value_iteration(value_iteration, lake4, 1e-10, 10_000)
    actions = greedy_loop(q).argmax(axis=1)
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
    if exact_success(ice, greedy_loop(q).argmax(axis=1), 100) < 1 - 1e-9:
        fail("value_iteration(FrozenLake-v1 is_slippery=False): its greedy policy should reach "
             "the goal every time")
    cliff = cliff_walking(0.99)
    q, _ = run_value_iteration(value_iteration, cliff, 1e-10, 10_000)
    actions = greedy_loop(q).argmax(axis=1)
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
    # One backup per evaluation is value iteration, iterate by iterate (k is honoured).
    mdp = random_mdp(12, 3, gamma=0.8, seed=8500 + seed, n_terminal=1)
    run_policy_iteration(policy_iteration, mdp, 1, 5000)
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
