"""Visible checks for lab 05: value functions, backups, evaluation, value and policy iteration.

The answers these checks compare with, and what each known mistake (no terminal mask, a
forgotten gamma, the wrong axis, in-place updates ...) gives instead, come from the oracles
of ``autograder/hidden_checks/lab05.py`` by name (:mod:`rlcourse.checks.oracles`), or from
the answers recorded for the notebook's seeds. What stays here: the cases, closed forms on a
two-state chain and a three-state line, properties (contraction, monotone improvement, the
gamma^k bound), a success-rate sampler, and the messages. Where the input depends on a
student's answer (the policies policy iteration visits), ``V^pi`` comes from the library's
:func:`rlcourse.mdp.evaluate_policy`. The ``run_*`` helpers are reused by the hidden checks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from rlcourse.bridge import in_kernel
from rlcourse.checks import CheckFailure, call, fail, register
from rlcourse.checks.oracles import oracle
from rlcourse.checks.toolkit import as_array, mistake_id
from rlcourse.mdp import TabularMDP, evaluate_policy
from rlcourse.probes import Aliases

GREEDY_ATOL = 1e-8  # the default tie tolerance of greedy(q, atol)

FORMULA_Q = ("Q(s, a) = sum_s' P[s, a, s'] (R[s, a, s'] + gamma V(s')), with V(s') = 0 at "
             "terminal s'")
FORMULA_B_PI = ("(B^pi Q)(s, a) = sum_s' P[s, a, s'] (R[s, a, s'] + gamma sum_a' pi(a'|s') "
                "Q(s', a')), with terminal s' worth 0")
FORMULA_B = ("(B Q)(s, a) = sum_s' P[s, a, s'] (R[s, a, s'] + gamma max_a' Q(s', a')), with "
             "terminal s' worth 0")

# ---------------------------------------------------------------------------------------------
# Cases
# ---------------------------------------------------------------------------------------------


def label(mdp: TabularMDP) -> str:
    """A short description of an MDP for messages."""
    return f"{mdp.name}, gamma={mdp.gamma:g}"


def chain_mdp(gamma: float) -> TabularMDP:
    """Two states, two actions: 0 stays, 1 switches; every arrival in state 1 pays 1.

    Closed forms: ``Q* = [[gamma, 1], [1, gamma]] / (1 - gamma)`` (switch out of 0, stay in
    1), and under the uniform policy ``V = 1 / (2 (1 - gamma))`` in both states.
    """
    P = np.zeros((2, 2, 2))
    for s in range(2):
        P[s, 0, s] = 1.0
        P[s, 1, 1 - s] = 1.0
    R = np.zeros((2, 2, 2))
    R[:, :, 1] = 1.0
    return TabularMDP(P, R, gamma, np.zeros(2, dtype=bool), None, "two-state chain")


def chain_q_star(gamma: float) -> np.ndarray:
    """``Q*`` of :func:`chain_mdp`."""
    return np.array([[gamma, 1.0], [1.0, gamma]]) / (1.0 - gamma)


def chain_q_uniform(gamma: float) -> np.ndarray:
    """``Q^pi`` of :func:`chain_mdp` under the uniform policy: ``R + gamma / (2 (1 - gamma))``."""
    v = 1.0 / (2.0 * (1.0 - gamma))
    return np.array([[gamma * v, 1.0 + gamma * v], [1.0 + gamma * v, gamma * v]])


def chain_q_stay(gamma: float) -> np.ndarray:
    """``Q^pi`` of :func:`chain_mdp` when pi always stays: ``V = [0, 1 / (1 - gamma)]``."""
    return np.array([[0.0, 1.0 / (1.0 - gamma)], [1.0 / (1.0 - gamma), 0.0]])


def line_mdp(gamma: float) -> TabularMDP:
    """States 0 -> 1 -> 2 (terminal) whatever the action, 1 per step: ``V = [1 + gamma, 1, 0]``."""
    P = np.zeros((3, 2, 3))
    P[0, :, 1] = 1.0
    P[1, :, 2] = 1.0
    P[2, :, 2] = 1.0
    R = np.ones((3, 2, 3))
    terminal = np.array([False, False, True])
    return TabularMDP(P, R, gamma, terminal, None, "three-state line")


def random_mdp(n_states: int, n_actions: int, gamma: float, seed: int, n_terminal: int = 1,
               branching: int | None = None) -> TabularMDP:
    """``TabularMDP.random`` with the checks' own seeds."""
    return TabularMDP.random(n_states, n_actions, gamma=gamma, seed=seed, n_terminal=n_terminal,
                             branching=branching)


def random_policy(rng: np.random.Generator, n_states: int, n_actions: int) -> np.ndarray:
    """A stochastic policy with every probability positive, rows from a Dirichlet."""
    return rng.dirichlet(np.ones(n_actions), size=n_states)


def deterministic(actions: np.ndarray, n_actions: int) -> np.ndarray:
    """One-hot policy table of an action per state."""
    actions = np.asarray(actions, dtype=np.int64)
    pi = np.zeros((actions.shape[0], n_actions))
    pi[np.arange(actions.shape[0]), actions] = 1.0
    return pi


def frozen_lake(map_name: str = "4x4", gamma: float = 0.99, slippery: bool = True) -> TabularMDP:
    """FrozenLake-v1 read from gymnasium's own model."""
    import gymnasium as gym

    env = gym.make("FrozenLake-v1", map_name=map_name, is_slippery=slippery)
    try:
        return TabularMDP.from_gym(env, gamma=gamma)
    finally:
        env.close()


# ---------------------------------------------------------------------------------------------
# Oracles
# ---------------------------------------------------------------------------------------------


def sampled_success(mdp: TabularMDP, actions: np.ndarray, n_episodes: int, max_steps: int,
                    seed: int) -> float:
    """Fraction of ``n_episodes`` episodes with positive return, sampled from the model.

    Each step draws the next state of every running episode by inverse CDF (``searchsorted``
    on the cumulative row of ``P``); episodes stop at a terminal state or after ``max_steps``.
    """
    rng = np.random.default_rng(seed)
    actions = np.asarray(actions, dtype=np.int64)
    cumulative = np.cumsum(mdp.P[np.arange(mdp.n_states), actions], axis=1)  # (S, S')
    states = rng.choice(mdp.n_states, size=n_episodes, p=mdp.initial)
    total = np.zeros(n_episodes)
    done = mdp.terminal[states].copy()
    for _ in range(max_steps):
        if done.all():
            break
        u = rng.random(n_episodes)
        next_states = _vector_draw(cumulative[states], u)
        rewards = mdp.R[states, actions[states], next_states]
        total += np.where(done, 0.0, rewards)
        states = np.where(done, states, next_states)
        done |= mdp.terminal[states]
    return float(np.mean(total > 0))


def _vector_draw(rows: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Per row of cumulative probabilities, the first index whose value exceeds ``u * total``."""
    return np.argmax(rows > (u * rows[:, -1])[:, None], axis=1)


# ---------------------------------------------------------------------------------------------
# Validating and comparing results
# ---------------------------------------------------------------------------------------------




def _where(index: tuple[int, ...]) -> str:
    names = ("s", "a")
    if len(index) <= 2:
        return "[" + ", ".join(f"{n}={i}" for n, i in zip(names, index, strict=False)) + "]"
    return str(list(index))


def expect_close(got: np.ndarray, expected: np.ndarray, describe: str, formula: str,
                 wrong: Sequence[tuple[np.ndarray, str]] = (), atol: float = 1e-8,
                 rtol: float = 1e-8) -> None:
    """Pass if ``got`` matches ``expected``; else name a known mistake it matches, or the entry."""
    expected = np.asarray(expected, dtype=np.float64)
    if np.allclose(got, expected, atol=atol, rtol=rtol):
        return
    for candidate, message in wrong:
        candidate = np.asarray(candidate, dtype=np.float64)
        if candidate.shape == got.shape and np.isfinite(candidate).all() \
                and np.allclose(got, candidate, atol=atol, rtol=rtol):
            fail(f"{describe} is wrong: {message}", mistake_id(message))
    error = np.abs(got - expected) - rtol * np.abs(expected)
    index = tuple(int(i) for i in np.unravel_index(int(np.argmax(error)), got.shape))
    gap = abs(float(got[index]) - float(expected[index]))
    rounding = (f" (they differ by {gap:.1g}, the rounding of float32: compute in float64, as "
                "the inputs are)" if gap < 1e-6 * max(1.0, abs(float(expected[index]))) else "")
    fail(f"{describe}{_where(index)} is {got[index]:.6g}, expected {expected[index]:.6g}"
         f"{rounding}. {formula}", "float32_rounding" if rounding else "unnamed")


def expect_unchanged(before: np.ndarray, after: np.ndarray, describe: str, name: str) -> None:
    """The student's function must not write into an argument.

    This only sees writes made in this process (the student's notebook, nbgrader); over the
    grader's bridge the kernel works on its own copy of the argument.
    """
    if not np.array_equal(before, after):
        fail(f"{describe} changed its argument {name} in place; leave the caller's array alone "
             f"and build a new one (np.array({name}) copies, np.asarray does not)")


def terminal_rows_zero(got: np.ndarray, mdp: TabularMDP, describe: str) -> None:
    """Rows of terminal states must be 0: nothing follows the end of an episode."""
    rows = np.flatnonzero(mdp.terminal)
    bad = [int(s) for s in rows if not np.allclose(got[s], 0.0, atol=1e-10)]
    if bad:
        fail(f"{describe}[s={bad[0]}] is {np.round(got[bad[0]], 6).tolist()}, but state "
             f"{bad[0]} is terminal and must be 0: mask terminal states, whose value is 0 "
             "whatever the input table holds there")


def wrong_axis_hint(n_states: int, n_actions: int) -> dict[tuple[int, ...], str]:
    """Shape hints for a reduction over states (axis 0) where actions (axis 1) were meant."""
    return {(n_actions,): "that is one entry per action: reduce over the actions, axis=1",
            (n_actions, n_actions): "that is one row per action: take the argmax over the "
                                    "actions of each state, axis=1"}


# ---------------------------------------------------------------------------------------------
# (a) q_from_v, v_from_q, advantage
# ---------------------------------------------------------------------------------------------


def run_q_from_v(q_from_v: Callable, mdp: TabularMDP, v: np.ndarray, name: str = "v",
                 expected: np.ndarray | None = None) -> np.ndarray:
    """Call ``q_from_v`` and compare with the oracle; return the result."""
    describe = f"q_from_v({label(mdp)}, {name})"
    v_in = np.array(v, dtype=np.float64)
    got = as_array(call(q_from_v, mdp, v_in, describe=describe), describe,
                   (mdp.n_states, mdp.n_actions))
    expect_unchanged(np.asarray(v, dtype=np.float64), v_in, describe, "v")
    want, mistakes = oracle("lab05.q_from_v", mdp, np.asarray(v, dtype=np.float64))
    expect_close(got, want if expected is None else expected, describe, FORMULA_Q, mistakes)
    terminal_rows_zero(got, mdp, describe)
    return got


@register("lab05.q_from_v")
def check_q_from_v(q_from_v: Callable, *, seed: int = 0) -> int:
    """q_from_v(mdp, v) -> (n_states, n_actions)."""
    rng = np.random.default_rng(seed)
    n = 0

    # Square (4 states, 4 actions) so that no mistake hides behind a shape error; the last
    # state is terminal and v is far from 0 there.
    mdp = random_mdp(4, 4, gamma=0.9, seed=seed)
    v = rng.normal(size=4)
    v[-1] = 5.0 + rng.random()
    run_q_from_v(q_from_v, mdp, v)
    n += 1

    # Non-square, sparse, two terminal states.
    mdp = random_mdp(7, 3, gamma=0.8, seed=100 + seed, n_terminal=2, branching=3)
    run_q_from_v(q_from_v, mdp, 3.0 * rng.normal(size=7))
    n += 1

    # gamma = 0: only the immediate reward is left.
    mdp0 = mdp.with_gamma(0.0)
    run_q_from_v(q_from_v, mdp0, rng.normal(size=7), "v (any)", mdp0.expected_reward())
    n += 1

    # Closed form: the two-state chain, V* -> Q*.
    gamma = float(rng.choice([0.5, 0.9, 0.95]))
    chain = chain_mdp(gamma)
    run_q_from_v(q_from_v, chain, chain_q_star(gamma).max(axis=1), "V*", chain_q_star(gamma))
    n += 1
    return n


V_FORMULA = "V(s) = sum_a pi(a|s) Q(s, a)"


def run_v_from_q(v_from_q: Callable, q: np.ndarray, pi: np.ndarray, describe: str,
                 expected: np.ndarray | None = None) -> np.ndarray:
    """Call ``v_from_q`` and compare with ``sum_a pi q``."""
    n_states, n_actions = q.shape
    q_in, pi_in = q.copy(), pi.copy()
    got = as_array(call(v_from_q, q_in, pi_in, describe=describe), describe, (n_states,),
                   hints=wrong_axis_hint(n_states, n_actions))
    expect_unchanged(q, q_in, describe, "q")
    expect_unchanged(pi, pi_in, describe, "pi")
    want, mistakes = oracle("lab05.v_from_q", q, pi)
    expect_close(got, want if expected is None else expected, describe, V_FORMULA, mistakes)
    return got


@register("lab05.v_from_q")
def check_v_from_q(v_from_q: Callable, *, seed: int = 0) -> int:
    """v_from_q(q, pi) -> (n_states,)."""
    rng = np.random.default_rng(10 + seed)
    n = 0
    q = rng.normal(size=(4, 4))
    pi = random_policy(rng, 4, 4)
    run_v_from_q(v_from_q, q, pi, "v_from_q(q of shape (4, 4), stochastic pi)")
    n += 1

    q = rng.normal(size=(6, 3))
    actions = rng.integers(0, 3, size=6)
    run_v_from_q(v_from_q, q, deterministic(actions, 3),
                 "v_from_q(q of shape (6, 3), deterministic pi)", q[np.arange(6), actions])
    n += 1

    gamma = float(rng.choice([0.5, 0.9]))
    run_v_from_q(v_from_q, chain_q_uniform(gamma), np.full((2, 2), 0.5),
                 f"v_from_q(Q^pi of the two-state chain, uniform pi, gamma={gamma:g})",
                 np.full(2, 1.0 / (2.0 * (1.0 - gamma))))
    n += 1
    return n


A_FORMULA = ("A(s, a) = Q(s, a) - V(s) with V(s) = sum_a pi(a|s) Q(s, a), so sum_a pi(a|s) "
             "A(s, a) = 0")


def run_advantage(advantage: Callable, q: np.ndarray, pi: np.ndarray, describe: str,
                  expected: np.ndarray | None = None) -> np.ndarray:
    """Call ``advantage`` and compare with ``Q - V``; check it averages to 0 under pi."""
    q_in, pi_in = q.copy(), pi.copy()
    got = as_array(call(advantage, q_in, pi_in, describe=describe), describe, q.shape)
    expect_unchanged(q, q_in, describe, "q")
    want, mistakes = oracle("lab05.advantage", q, pi)
    expect_close(got, want if expected is None else expected, describe, A_FORMULA, mistakes)
    mean = np.einsum("sa,sa->s", pi, got)
    if not np.allclose(mean, 0.0, atol=1e-8):
        fail(f"{describe}: sum_a pi(a|s) A(s, a) should be 0 in every state, got "
             f"{np.round(mean, 6).tolist()}")
    return got


@register("lab05.advantage")
def check_advantage(advantage: Callable, *, seed: int = 0) -> int:
    """advantage(q, pi) -> (n_states, n_actions)."""
    rng = np.random.default_rng(20 + seed)
    n = 0
    run_advantage(advantage, rng.normal(size=(4, 4)), random_policy(rng, 4, 4),
                  "advantage(q of shape (4, 4), stochastic pi)")
    n += 1
    run_advantage(advantage, rng.normal(size=(5, 2)), random_policy(rng, 5, 2),
                  "advantage(q of shape (5, 2), stochastic pi)")
    n += 1
    # The chain under the uniform policy: every advantage is +-1/2, whatever gamma.
    gamma = float(rng.choice([0.5, 0.9, 0.99]))
    run_advantage(advantage, chain_q_uniform(gamma), np.full((2, 2), 0.5),
                  f"advantage(Q^pi of the two-state chain, uniform pi, gamma={gamma:g})",
                  np.array([[-0.5, 0.5], [0.5, -0.5]]))
    n += 1
    return n


# ---------------------------------------------------------------------------------------------
# (b) backup_pi, backup_opt, greedy
# ---------------------------------------------------------------------------------------------


def run_backup_pi(backup_pi: Callable, mdp: TabularMDP, q: np.ndarray, pi: np.ndarray,
                  names: str = "q, pi", expected: np.ndarray | None = None) -> np.ndarray:
    """Call ``backup_pi`` and compare with the oracle, naming known mistakes."""
    describe = f"backup_pi({label(mdp)}, {names})"
    q_in, pi_in = q.copy(), pi.copy()
    got = as_array(call(backup_pi, mdp, q_in, pi_in, describe=describe), describe,
                   (mdp.n_states, mdp.n_actions))
    expect_unchanged(q, q_in, describe, "q")
    expect_unchanged(pi, pi_in, describe, "pi")
    want, mistakes = oracle("lab05.backup_pi", mdp, q, pi)
    expect_close(got, want if expected is None else expected, describe, FORMULA_B_PI, mistakes)
    terminal_rows_zero(got, mdp, describe)
    return got


@register("lab05.backup_pi", uses={"q_from_v": "lab05.q_from_v", "v_from_q": "lab05.v_from_q"})
def check_backup_pi(backup_pi: Callable, *, seed: int = 0) -> int:
    """backup_pi(mdp, q, pi) -> (n_states, n_actions)."""
    rng = np.random.default_rng(30 + seed)
    n = 0

    # Square, a terminal state, q far from 0 everywhere (terminal rows included).
    mdp = random_mdp(4, 4, gamma=0.9, seed=200 + seed)
    q = rng.normal(size=(4, 4)) + 3.0
    run_backup_pi(backup_pi, mdp, q, random_policy(rng, 4, 4))
    n += 1

    # The fixed point: B^pi Q^pi = Q^pi, with Q^pi from a linear solve.
    mdp = random_mdp(6, 3, gamma=0.95, seed=300 + seed, n_terminal=2, branching=4)
    pi = random_policy(rng, 6, 3)
    q_pi = oracle("lab05.q_pi", mdp, pi)
    run_backup_pi(backup_pi, mdp, q_pi, pi, "Q^pi, pi", expected=q_pi)
    n += 1

    # gamma = 0: the immediate rewards, whatever q is.
    mdp0 = mdp.with_gamma(0.0)
    run_backup_pi(backup_pi, mdp0, rng.normal(size=(6, 3)), pi, "q (any), pi",
                  expected=mdp0.expected_reward())
    n += 1

    # Closed form: the chain's Q^pi under the uniform policy is a fixed point.
    gamma = float(rng.choice([0.5, 0.9]))
    q_chain = chain_q_uniform(gamma)
    run_backup_pi(backup_pi, chain_mdp(gamma), q_chain, np.full((2, 2), 0.5),
                  "closed-form Q^pi, uniform pi", expected=q_chain)
    n += 1
    return n


def run_backup_opt(backup_opt: Callable, mdp: TabularMDP, q: np.ndarray, name: str = "q",
                   expected: np.ndarray | None = None) -> np.ndarray:
    """Call ``backup_opt`` and compare with the oracle, naming known mistakes."""
    describe = f"backup_opt({label(mdp)}, {name})"
    q_in = q.copy()
    got = as_array(call(backup_opt, mdp, q_in, describe=describe), describe,
                   (mdp.n_states, mdp.n_actions))
    expect_unchanged(q, q_in, describe, "q")
    want, mistakes = oracle("lab05.backup_opt", mdp, q)
    expect_close(got, want if expected is None else expected, describe, FORMULA_B, mistakes)
    terminal_rows_zero(got, mdp, describe)
    return got


@register("lab05.backup_opt", uses={"q_from_v": "lab05.q_from_v"})
def check_backup_opt(backup_opt: Callable, *, seed: int = 0) -> int:
    """backup_opt(mdp, q) -> (n_states, n_actions)."""
    rng = np.random.default_rng(40 + seed)
    n = 0

    mdp = random_mdp(4, 4, gamma=0.9, seed=400 + seed)
    run_backup_opt(backup_opt, mdp, rng.normal(size=(4, 4)) + 3.0)
    n += 1

    mdp = random_mdp(7, 3, gamma=0.95, seed=500 + seed, n_terminal=2, branching=3)
    run_backup_opt(backup_opt, mdp, 5.0 * rng.normal(size=(7, 3)))
    n += 1

    mdp0 = mdp.with_gamma(0.0)
    run_backup_opt(backup_opt, mdp0, rng.normal(size=(7, 3)), "q (any)", mdp0.expected_reward())
    n += 1

    # Closed form: Q* of the chain is the fixed point of B.
    gamma = float(rng.choice([0.5, 0.9, 0.99]))
    q_star = chain_q_star(gamma)
    run_backup_opt(backup_opt, chain_mdp(gamma), q_star, "closed-form Q*", q_star)
    n += 1

    # Contraction: ||B q1 - B q2|| <= gamma ||q1 - q2|| on random pairs.
    mdp = random_mdp(6, 3, gamma=0.9, seed=600 + seed)
    for _ in range(5):
        q1, q2 = rng.normal(size=(2, 6, 3)) * 10.0 ** rng.integers(-2, 3)
        describe = f"backup_opt({label(mdp)}, q)"
        b1 = as_array(call(backup_opt, mdp, q1, describe=describe), describe, (6, 3))
        b2 = as_array(call(backup_opt, mdp, q2, describe=describe), describe, (6, 3))
        ratio = np.abs(b1 - b2).max() / np.abs(q1 - q2).max()
        if ratio > mdp.gamma + 1e-9:
            fail(f"backup_opt is not a gamma-contraction on {label(mdp)}: for a random pair "
                 f"||B q1 - B q2|| / ||q1 - q2|| = {ratio:.4f} > gamma. {FORMULA_B}")
    n += 1
    return n


def run_greedy(greedy: Callable, q: np.ndarray, describe: str, atol: float | None = None,
               expected_actions: np.ndarray | None = None) -> np.ndarray:
    """Call ``greedy`` (with ``atol`` if given) and compare with the lowest-index argmax."""
    n_states, n_actions = q.shape
    q_in = q.copy()
    args = () if atol is None else (atol,)
    got = as_array(call(greedy, q_in, *args, describe=describe), describe, q.shape,
                   hints=wrong_axis_hint(n_states, n_actions))
    expect_unchanged(q, q_in, describe, "q")
    tol = GREEDY_ATOL if atol is None else atol
    want = oracle("lab05.greedy", q, tol)
    expected = want if expected_actions is None else deterministic(expected_actions, n_actions)
    if np.array_equal(got, expected):
        return got
    one_hot = np.isin(got, (0.0, 1.0)).all() and np.allclose(got.sum(axis=1), 1.0)
    ties = (q >= q.max(axis=1, keepdims=True) - tol)
    if not one_hot:
        s = int(np.flatnonzero(~(np.isin(got, (0.0, 1.0)).all(axis=1)
                                 & np.isclose(got.sum(axis=1), 1.0)))[0])
        spread = np.allclose(got, ties / ties.sum(axis=1, keepdims=True))
        fail(f"{describe}[s={s}] is {np.round(got[s], 4).tolist()}; greedy must return a "
             "one-hot policy, a single 1 per row"
             + ("; it splits probability over tied actions: break ties towards the lowest "
                "index instead" if spread else ""))
    got_actions = got.argmax(axis=1)
    s = int(np.flatnonzero(got_actions != expected.argmax(axis=1))[0])
    row, a_got, a_exp = q[s], int(got_actions[s]), int(expected.argmax(axis=1)[s])
    if n_states == n_actions and np.array_equal(got, deterministic(q.argmax(axis=0), n_actions)):
        fail(f"{describe} took the argmax over the wrong axis (over states, axis 0): the greedy "
             "action of state s is argmax_a q[s, a], axis=1")
    if ties[s].sum() > 1:
        tied = np.flatnonzero(ties[s]).tolist()
        if row[a_got] > row[a_exp]:
            fail(f"{describe}[s={s}]: q[{s}] = {row.tolist()} has actions {tied} tied within "
                 f"atol={tol:g} (they differ only by round-off), so the lowest index, {a_exp}, "
                 f"should win, not {a_got}. Count every action within atol of the best as tied "
                 "(q >= q.max(axis=1, keepdims=True) - atol)")
        fail(f"{describe}[s={s}]: q[{s}] = {row.tolist()} has tied actions {tied}; the tie goes "
             f"to the lowest index, {a_exp}, not {a_got}")
    gap = float(row[a_exp] - row[a_got])
    if gap <= tol * float(np.abs(row).max()):
        fail(f"{describe}[s={s}] picks action {a_got} with q = {row[a_got]:.12g}, but action "
             f"{a_exp} has q = {row[a_exp]:.12g}, higher by {gap:.3g}, more than atol={tol:g}: "
             "atol is an absolute tolerance, not one relative to the size of q (q >= "
             "q.max(axis=1, keepdims=True) - atol)")
    fail(f"{describe}[s={s}] picks action {a_got} with q = {row[a_got]:.6g}, but action {a_exp} "
         f"has q = {row[a_exp]:.6g}; pick argmax_a q[s, a]")


@register("lab05.greedy")
def check_greedy(greedy: Callable, *, seed: int = 0) -> int:
    """greedy(q, atol=1e-8) -> one-hot (n_states, n_actions), ties to the lowest index."""
    rng = np.random.default_rng(50 + seed)
    n = 0
    run_greedy(greedy, rng.normal(size=(4, 4)), "greedy(q of shape (4, 4))")
    n += 1
    run_greedy(greedy, rng.normal(size=(7, 3)), "greedy(q of shape (7, 3))")
    n += 1

    # Exact ties, on random rows: the lowest tied index wins.
    q = rng.integers(0, 3, size=(8, 4)).astype(np.float64)
    q[0] = 2.0  # all tied
    run_greedy(greedy, q, f"greedy(q = {q.tolist()})")
    n += 1

    # Round-off ties: within atol counts as tied, beyond it does not.
    base = rng.normal()
    q = np.array([[base, base + 1e-12, base - 1.0],
                  [base - 1.0, base + 1e-6, base],
                  [base, base - 1e-13, base + 2e-13]])
    run_greedy(greedy, q, "greedy(q with round-off ties of 1e-12)",
               expected_actions=np.array([0, 1, 0]))
    n += 1

    # The atol argument is honoured.
    q = np.array([[1.0, 1.05, 0.0], [0.0, 1.0, 1.0 + 1e-12]])
    run_greedy(greedy, q, "greedy(q, atol=0.1)", atol=0.1, expected_actions=np.array([0, 1]))
    run_greedy(greedy, q, "greedy(q, atol=0.0)", atol=0.0, expected_actions=np.array([1, 2]))
    n += 2
    return n


# ---------------------------------------------------------------------------------------------
# (c) evaluate_exact, evaluate_iterative
# ---------------------------------------------------------------------------------------------


def call_solve(fn: Callable, *args, describe: str, gamma: float):
    """Call a linear-solve evaluation; explain a singular system."""
    try:
        return call(fn, *args, describe=describe)
    except CheckFailure as failure:
        if "LinAlgError" not in str(failure):
            raise
        if gamma < 1:
            hint = ("with gamma < 1, I - gamma P_pi D is never singular: did you forget gamma? "
                    "(I - P_pi is singular)")
        else:
            hint = ("at gamma = 1 the system is singular unless you mask terminal states: a "
                    "terminal state's row of P_pi loops back to itself, so I - P_pi has a zero "
                    "row there. Drop terminal next states (multiply the columns of P_pi by "
                    "1 - terminal) so that the row reads V(s) = 0")
        raise CheckFailure(f"{failure}. {hint}") from None


def run_evaluate_exact(evaluate_exact: Callable, mdp: TabularMDP, pi: np.ndarray, name: str,
                       expected: np.ndarray | None = None) -> np.ndarray:
    """Call ``evaluate_exact`` and compare with the state-action linear solve."""
    describe = f"evaluate_exact({label(mdp)}, {name})"
    pi_in = pi.copy()
    got = as_array(call_solve(evaluate_exact, mdp, pi_in, describe=describe, gamma=mdp.gamma),
                   describe, (mdp.n_states, mdp.n_actions))
    expect_unchanged(pi, pi_in, describe, "pi")
    want, mistakes = oracle("lab05.evaluate_exact", mdp, pi)
    expect_close(got, want if expected is None else expected, describe,
                 "Q^pi solves Q = B^pi Q: solve (I - gamma P_pi D) V = r_pi, then "
                 "Q = q_from_v(mdp, V)",
                 mistakes, atol=1e-7, rtol=1e-7)
    terminal_rows_zero(got, mdp, describe)
    return got


@register("lab05.evaluate_exact", uses={"q_from_v": "lab05.q_from_v"})
def check_evaluate_exact(evaluate_exact: Callable, *, seed: int = 0) -> int:
    """evaluate_exact(mdp, pi) -> Q^pi (n_states, n_actions)."""
    rng = np.random.default_rng(60 + seed)
    n = 0

    # Seeded random MDPs: the linear-solve fixed point.
    mdp = random_mdp(6, 3, gamma=0.9, seed=700 + seed, n_terminal=2)
    run_evaluate_exact(evaluate_exact, mdp, random_policy(rng, 6, 3), "stochastic pi")
    n += 1
    mdp = random_mdp(5, 5, gamma=0.99, seed=800 + seed, branching=2)
    run_evaluate_exact(evaluate_exact, mdp, deterministic(rng.integers(0, 5, size=5), 5),
                       "deterministic pi")
    n += 1

    # Closed forms on the chain.
    gamma = float(rng.choice([0.5, 0.9, 0.95]))
    chain = chain_mdp(gamma)
    run_evaluate_exact(evaluate_exact, chain, np.full((2, 2), 0.5), "uniform pi",
                       chain_q_uniform(gamma))
    run_evaluate_exact(evaluate_exact, chain, deterministic(np.array([0, 0]), 2), "always stay",
                       chain_q_stay(gamma))
    run_evaluate_exact(evaluate_exact, chain, deterministic(np.array([1, 0]), 2),
                       "switch then stay (optimal)", chain_q_star(gamma))
    n += 3

    # gamma = 0: the immediate rewards.
    mdp0 = random_mdp(5, 3, gamma=0.0, seed=900 + seed)
    run_evaluate_exact(evaluate_exact, mdp0, random_policy(rng, 5, 3), "stochastic pi",
                       mdp0.expected_reward())
    n += 1

    # gamma = 1 with terminal states: every policy ends, the values are finite.
    line = line_mdp(1.0)
    run_evaluate_exact(evaluate_exact, line, np.full((3, 2), 0.5), "uniform pi",
                       np.array([[2.0, 2.0], [1.0, 1.0], [0.0, 0.0]]))
    mdp1 = random_mdp(6, 2, gamma=1.0, seed=1000 + seed, n_terminal=2)
    run_evaluate_exact(evaluate_exact, mdp1, random_policy(rng, 6, 2), "stochastic pi")
    n += 2
    return n


def run_evaluate_iterative(evaluate_iterative: Callable, mdp: TabularMDP, pi: np.ndarray, k: int,
                           q0: np.ndarray | None, names: str) -> np.ndarray:
    """Call ``evaluate_iterative`` and compare with ``k`` oracle backups."""
    describe = f"evaluate_iterative({label(mdp)}, {names}, k={k}" + \
        (", q0=None)" if q0 is None else ", q0)")
    pi_in = pi.copy()
    q0_in = None if q0 is None else q0.copy()
    args = (mdp, pi_in, k) if q0 is None else (mdp, pi_in, k, q0_in)
    answer, shared, after = call(in_kernel(Aliases(evaluate_iterative, args)).run,
                                 describe=describe)
    got = as_array(answer, describe, (mdp.n_states, mdp.n_actions))
    if q0 is not None:
        expect_unchanged(q0, np.asarray(after[3]), describe, "q0")
        if 3 in shared:
            fail(f"{describe} returned an array that shares memory with q0; return a new array "
                 "(np.array(q0) makes a copy)")
    start = np.zeros((mdp.n_states, mdp.n_actions)) if q0 is None else q0
    expected, mistakes = oracle("lab05.evaluate_iterative", mdp, pi, k, start, q0 is not None)
    expect_close(got, expected, describe, f"apply q <- B^pi q exactly k = {k} times from q0 "
                 f"(zeros if None). {FORMULA_B_PI}",
                 mistakes, atol=1e-9, rtol=1e-9)
    if k >= 1:
        terminal_rows_zero(got, mdp, describe)
    return got


@register("lab05.evaluate_iterative", uses={"backup_pi": "lab05.backup_pi"})
def check_evaluate_iterative(evaluate_iterative: Callable, *, seed: int = 0) -> int:
    """evaluate_iterative(mdp, pi, k, q0=None) -> (B^pi)^k q0."""
    rng = np.random.default_rng(70 + seed)
    n = 0

    # A start far from Q^pi, terminal rows included.
    mdp = random_mdp(5, 3, gamma=0.9, seed=1100 + seed)
    pi = random_policy(rng, 5, 3)
    q0 = 4.0 + rng.normal(size=(5, 3))
    run_evaluate_iterative(evaluate_iterative, mdp, pi, 3, q0, "stochastic pi")
    n += 1

    # k = 0 returns (a copy of) the start; default start is zeros.
    run_evaluate_iterative(evaluate_iterative, mdp, pi, 0, q0, "stochastic pi")
    run_evaluate_iterative(evaluate_iterative, mdp, pi, 1, None, "stochastic pi")
    n += 2

    # Many backups: within gamma^k of Q^pi (the contraction bound).
    mdp = random_mdp(6, 2, gamma=0.8, seed=1200 + seed, n_terminal=2, branching=3)
    pi = random_policy(rng, 6, 2)
    q0 = rng.normal(size=(6, 2))
    k = 40
    got = run_evaluate_iterative(evaluate_iterative, mdp, pi, k, q0, "stochastic pi")
    q_pi = oracle("lab05.q_pi", mdp, pi)
    bound = mdp.gamma**k * np.abs(q0 - q_pi).max()
    if np.abs(got - q_pi).max() > bound + 1e-9:
        fail(f"evaluate_iterative({label(mdp)}, pi, k={k}) is {np.abs(got - q_pi).max():.3g} "
             f"from Q^pi, more than gamma^k ||q0 - Q^pi|| = {bound:.3g}")
    n += 1

    # The chain: Q^pi is a fixed point of every number of backups.
    gamma = float(rng.choice([0.5, 0.9]))
    q_chain = chain_q_uniform(gamma)
    run_evaluate_iterative(evaluate_iterative, chain_mdp(gamma), np.full((2, 2), 0.5), 7,
                           q_chain, "uniform pi, q0 = Q^pi")
    n += 1
    return n


# ---------------------------------------------------------------------------------------------
# (d) value_iteration
# ---------------------------------------------------------------------------------------------


def vi_result(result, describe: str, mdp: TabularMDP) -> tuple[np.ndarray, np.ndarray]:
    """Unpack and validate ``(q, history)``."""
    try:
        q, history = result
    except (TypeError, ValueError):
        fail(f"{describe} should return a pair (q, history), got {type(result).__name__}")
    q = as_array(q, f"{describe}: q", (mdp.n_states, mdp.n_actions))
    history = np.asarray(history, dtype=np.float64)
    if history.ndim != 1 or history.shape[0] == 0:
        fail(f"{describe}: history should be a 1-D array with one change per backup, got shape "
             f"{history.shape}")
    return q, history


def run_value_iteration(value_iteration: Callable, mdp: TabularMDP, tol: float,
                        max_iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Call ``value_iteration``; diff its trace with the oracle's and compare the last iterate."""
    describe = f"value_iteration({label(mdp)}, tol={tol:g}, max_iterations={max_iterations})"
    q, history = vi_result(call(value_iteration, mdp, tol, max_iterations, describe=describe),
                           describe, mdp)
    ref = oracle("lab05.value_iteration", mdp, tol, max_iterations)
    q_ref, history_ref, n_backups = ref["q"], ref["history"], ref["n_backups"]
    same_trace = history.shape == history_ref.shape and np.allclose(history, history_ref,
                                                                     rtol=1e-7, atol=1e-12)
    if not same_trace:
        for history_bad, message in ref["mistakes"]:
            if history.shape == history_bad.shape and np.allclose(history, history_bad, rtol=1e-7,
                                                                   atol=1e-12):
                fail(f"{describe} is wrong: {message}", mistake_id(message))
        norms = ref["norms"]
        if history.shape[0] >= 2 and np.allclose(history[:2], norms[:2], rtol=1e-7):
            fail(f"{describe}: history[1] = {history[1]:.6g} is ||Q_2||, the size of the table; "
                 "history must hold the change of each backup, ||Q_{n+1} - Q_n|| (max norm)")
        if history.shape[0] == max_iterations and history_ref.shape[0] < max_iterations \
                and history.shape[0] > history_ref.shape[0]:
            fail(f"{describe} ran {history.shape[0]} backups; the change fell below tol after "
                 f"backup {history_ref.shape[0]} (history[{history_ref.shape[0] - 1}] = "
                 f"{history_ref[-1]:.3g}), so it should stop there")
        if history.shape[0] > max_iterations:
            fail(f"{describe} ran {history.shape[0]} backups; stop after max_iterations = "
                 f"{max_iterations} even if the change is still above tol")
        common = min(history.shape[0], history_ref.shape[0])
        bad = np.flatnonzero(~np.isclose(history[:common], history_ref[:common], rtol=1e-7,
                                         atol=1e-12))
        if bad.size:
            i = int(bad[0])
            fail(f"{describe}: history[{i}] = {history[i]:.6g}, expected ||Q_{i + 1} - Q_{i}|| = "
                 f"{history_ref[i]:.6g} (start from Q_0 = 0; one entry per backup). {FORMULA_B}")
        fail(f"{describe} ran {history.shape[0]} backups, expected {history_ref.shape[0]}: stop "
             "after the first backup whose change is below tol, or after max_iterations backups")
    if not np.allclose(q, q_ref, rtol=1e-9, atol=1e-12):
        before = ref["before_last"]
        if before is not None and np.allclose(q, before, rtol=1e-9, atol=1e-12):
            fail(f"{describe} returned Q_{n_backups - 1}, the table before the last backup; "
                 f"return the last iterate Q_{n_backups}")
        expect_close(q, q_ref, f"{describe}: q", f"q should be the last iterate Q_n, n = "
                     f"{n_backups}", atol=1e-12, rtol=1e-9)
    return q, history


@register("lab05.value_iteration")
def check_value_iteration(value_iteration: Callable, *, seed: int = 0) -> int:
    """value_iteration(mdp, tol, max_iterations) -> (q, history)."""
    rng = np.random.default_rng(80 + seed)
    n = 0

    # Trace against the oracle's, backup by backup.
    mdp = random_mdp(6, 3, gamma=0.9, seed=1300 + seed)
    run_value_iteration(value_iteration, mdp, 1e-8, 1000)
    n += 1

    # max_iterations is a hard limit.
    run_value_iteration(value_iteration, mdp, 1e-10, 3)
    n += 1

    # gamma = 0: Q = r after one backup; the second changes nothing.
    mdp0 = random_mdp(5, 2, gamma=0.0, seed=1400 + seed)
    q, history = run_value_iteration(value_iteration, mdp0, 1e-10, 100)
    n += 1

    # Closed form: the chain's Q*.
    gamma = float(rng.choice([0.5, 0.9, 0.95]))
    chain = chain_mdp(gamma)
    q, _ = run_value_iteration(value_iteration, chain, 1e-12, 10_000)
    expect_close(q, chain_q_star(gamma), f"value_iteration({label(chain)}, tol=1e-12)",
                 "Q* = [[gamma, 1], [1, gamma]] / (1 - gamma)", atol=1e-9, rtol=1e-9)
    n += 1

    # FrozenLake 4x4, slippery, gamma = 0.99: the greedy policy of Q succeeds in about 74% of
    # episodes (exactly 0.7402 within FrozenLake-v1's 100 steps). Over 10 000 episodes the
    # standard error is 0.0044, so the threshold 0.72 sits 4.6 standard errors below.
    lake = frozen_lake("4x4", gamma=0.99)
    describe = f"value_iteration({label(lake)}, tol=1e-10)"
    q, _ = run_value_iteration(value_iteration, lake, 1e-10, 10_000)
    actions = np.argmax(q, axis=1)
    rate = sampled_success(lake, actions, n_episodes=10_000, max_steps=100, seed=seed)
    if rate < 0.72:
        fail(f"{describe}: the greedy policy of your q reaches the goal in {rate:.3f} of 10 000 "
             "episodes (at most 100 steps each); the optimal policy does in about 0.74, and "
             "anything below 0.72 is more than 4 standard errors short")
    n += 1
    return n


# ---------------------------------------------------------------------------------------------
# (e) policy_iteration
# ---------------------------------------------------------------------------------------------


def pi_result(result, describe: str, mdp: TabularMDP, max_iterations: int):
    """Unpack and validate ``(pi, q, history)``."""
    try:
        pi, q, history = result
    except (TypeError, ValueError):
        fail(f"{describe} should return a triple (pi, q, history), got {type(result).__name__}")
    shape = (mdp.n_states, mdp.n_actions)
    pi = as_array(pi, f"{describe}: pi", shape)
    q = as_array(q, f"{describe}: q", shape)
    if not np.isin(pi, (0.0, 1.0)).all() or not np.allclose(pi.sum(axis=1), 1.0):
        fail(f"{describe}: pi should be a one-hot policy (one 1 per row), as greedy returns")
    try:
        history = [(as_array(p, f"{describe}: history[{i}][0]", shape),
                    as_array(h, f"{describe}: history[{i}][1]", shape))
                   for i, (p, h) in enumerate(history)]
    except (TypeError, ValueError):
        fail(f"{describe}: history should be a list of (pi_i, q_i) pairs, one per evaluation")
    if not 1 <= len(history) <= max_iterations:
        fail(f"{describe}: history has {len(history)} entries; it should have one per "
             f"evaluation, between 1 and max_iterations = {max_iterations}")
    return pi, q, history


def run_policy_iteration(policy_iteration: Callable, mdp: TabularMDP, k: int | None,
                         max_iterations: int, tol: float = 1e-10):
    """Call ``policy_iteration``; check the result is optimal and the history is sound."""
    describe = (f"policy_iteration({label(mdp)}, k={k}, tol={tol:g}, "
                f"max_iterations={max_iterations})")
    pi, q, history = pi_result(call(policy_iteration, mdp, k, tol, max_iterations,
                                    describe=describe), describe, mdp, max_iterations)
    q_star, pi_star, vi_iterates = oracle("lab05.policy_iteration", mdp, tol, max_iterations, k)
    first = history[0][0]
    if not np.array_equal(first, deterministic(np.zeros(mdp.n_states, dtype=np.int64),
                                               mdp.n_actions)):
        one_hot = np.isin(first, (0.0, 1.0)).all() and np.allclose(first.sum(axis=1), 1.0)
        got = (f"actions {first.argmax(axis=1).tolist()}" if one_hot else
               f"pi_0[s=0] = {np.round(first[0], 4).tolist()}, which is not one-hot"
               + (" (a uniform policy)" if np.allclose(first, 1.0 / mdp.n_actions) else ""))
        fail(f"{describe}: history[0] should hold pi_0 = greedy(zeros), the one-hot policy of "
             f"action 0 in every state (ties go to the lowest index), got {got}",
             mistake="pi0_not_greedy_of_zeros")
    if k == 1:
        for i, (pi_i, q_i) in enumerate(history[: len(vi_iterates)]):
            if np.allclose(q_i, vi_iterates[i], rtol=1e-9, atol=1e-11):
                continue
            if np.allclose(q_i, evaluate_policy(mdp, pi_i)[1], rtol=1e-9, atol=1e-9):
                fail(f"{describe}: history[{i}][1] is the exact Q^pi_{i}; with k given, evaluate "
                     "with k backups (evaluate_iterative), not exactly. With k=1 policy "
                     "iteration is value iteration")
            if np.allclose(q_i, mdp.expected_reward(), rtol=1e-9):  # one backup of zeros
                fail(f"{describe}: history[{i}][1] is one backup from zeros; start each "
                     "evaluation from the previous estimate, evaluate_iterative(mdp, pi, k, q0=q)")
            fail(f"{describe}: history[{i}][1] should equal value iteration's Q_{i + 1} (with "
                 "k=1 each evaluation is one backup of B^pi_i = B from the previous estimate)")
    v_star = q_star.max(axis=1)
    if k is None:
        q_pis = [evaluate_policy(mdp, pi_i)[1] for pi_i, _ in history]
        for i, (_, q_i) in enumerate(history):
            expect_close(q_i, q_pis[i], f"{describe}: history[{i}][1]",
                         "with k=None each q_i must be Q^{pi_i} from evaluate_exact", atol=1e-7,
                         rtol=1e-7)
        values = [np.einsum("sa,sa->s", pi_i, q_pi)
                  for (pi_i, _), q_pi in zip(history, q_pis, strict=True)]
        for i in range(1, len(values)):
            worse = np.flatnonzero(values[i] < values[i - 1] - 1e-9)
            if worse.size:
                s = int(worse[0])
                fail(f"{describe}: policy iteration must improve monotonically, but "
                     f"V^pi_{i}(s={s}) = {values[i][s]:.6g} < V^pi_{i - 1}(s={s}) = "
                     f"{values[i - 1][s]:.6g}. Each new policy must be greedy w.r.t. the Q of "
                     "the one before")
    last_pi, last_q = history[-1]
    picked = last_q[np.arange(mdp.n_states), last_pi.argmax(axis=1)]
    if len(history) < max_iterations and (picked < last_q.max(axis=1) - GREEDY_ATOL).any():
        fail(f"{describe} stopped after {len(history)} evaluation(s) although the improved policy "
             "greedy(q) still differs from the policy just evaluated. Stop only when the "
             "improved policy equals the one evaluated")
    if k is not None and len(history) < max_iterations:
        before = history[-2][1] if len(history) >= 2 else np.zeros_like(last_q)
        change = float(np.abs(last_q - before).max())
        if change >= tol:
            fail(f"{describe} stopped after {len(history)} evaluations although the last one "
                 f"still changed q by {change:.3g} >= tol. With k backups per evaluation the "
                 "policy can stop changing long before q converges: stop only when the policy "
                 "is stable and q changed by less than tol")
    v_pi = evaluate_policy(mdp, pi)[0]
    if not np.array_equal(pi, pi_star) and (v_pi < v_star - 1e-7).any():
        s = int(np.flatnonzero(v_pi < v_star - 1e-7)[0])
        fail(f"{describe} returned a policy that is not optimal: V^pi(s={s}) = {v_pi[s]:.6g} < "
             f"V*(s={s}) = {v_star[s]:.6g} after {len(history)} evaluations")
    if not np.array_equal(pi, pi_star):
        s = int(np.flatnonzero(pi.argmax(axis=1) != pi_star.argmax(axis=1))[0])
        fail(f"{describe}: pi picks action {int(pi[s].argmax())} in state {s}, but value "
             f"iteration's greedy policy picks {int(pi_star[s].argmax())} (Q*[{s}] = "
             f"{np.round(q_star[s], 10).tolist()}): break ties towards the lowest index with "
             "greedy")
    if k is not None and np.abs(q - q_star).max() > 1e-7 * max(1.0, np.abs(q_star).max()):
        fail(f"{describe} returned q that is still {np.abs(q - q_star).max():.3g} from Q* after "
             f"{len(history)} evaluations. With k backups per evaluation the policy can stop "
             "changing long before q converges: stop only when the policy is stable and q "
             "changed by less than tol")
    if k is None:
        expect_close(q, q_star, f"{describe}: q", "q should be Q^pi of the final policy",
                     atol=1e-7, rtol=1e-7)
    return pi, q, history


@register("lab05.policy_iteration", uses={"greedy": "lab05.greedy",
                                          "evaluate_exact": "lab05.evaluate_exact",
                                          "evaluate_iterative": "lab05.evaluate_iterative"})
def check_policy_iteration(policy_iteration: Callable, *, seed: int = 0) -> int:
    """policy_iteration(mdp, k=None, tol, max_iterations) -> (pi, q, history)."""
    rng = np.random.default_rng(90 + seed)
    n = 0

    # Exact policy iteration: optimal, monotone, a handful of evaluations.
    mdp = random_mdp(8, 3, gamma=0.95, seed=1500 + seed)
    run_policy_iteration(policy_iteration, mdp, None, 100)
    n += 1

    # The same policy as value iteration on FrozenLake 4x4 (state 6 has a true tie).
    run_policy_iteration(policy_iteration, frozen_lake("4x4", gamma=0.99), None, 100)
    n += 1

    # Closed form: the chain.
    gamma = float(rng.choice([0.5, 0.9]))
    run_policy_iteration(policy_iteration, chain_mdp(gamma), None, 100)
    n += 1

    # Modified policy iteration with k = 1 is value iteration, iterate by iterate.
    run_policy_iteration(policy_iteration, random_mdp(5, 3, gamma=0.9, seed=1600 + seed), 1, 5000)
    n += 1

    # Modified policy iteration with k = 5 reaches Q* too.
    mdp = random_mdp(7, 4, gamma=0.95, seed=1700 + seed, n_terminal=2)
    run_policy_iteration(policy_iteration, mdp, 5, 5000)
    n += 1
    return n
