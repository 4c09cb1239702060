"""Visible checks for lab 06: exploration rules, one-sample backups, Q-learning and SARSA.

The oracles are independent of the reference solution:

* exploration: exact action probabilities (the ε-greedy formula, a softmax computed by
  ``torch.softmax`` in float64), compared with draw frequencies within 5 standard errors;
* single-step updates: TD targets computed by hand on small tables;
* learning loops: the env and the student's callables are wrapped so that every reset, step,
  policy call and step-size call is logged. The check then replays the logged transitions
  through the update rule of the lecture and compares the Q-table it gets with the student's,
  exactly. When they differ, it replays known mistakes too and names the one that matches;
* convergence: ``Q*`` by value iteration on the env's model (``TabularMDP``) and the greedy
  policy's exact value by a linear solve (:func:`rlcourse.mdp.optimal_q`,
  :func:`rlcourse.mdp.evaluate_policy`).

The helpers are reused by the hidden checks in ``autograder/hidden_checks/lab06.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from rlcourse.bridge import in_kernel
from rlcourse.checks import CheckFailure, call, fail, register
from rlcourse.checks.oracles import oracle
from rlcourse.checks.toolkit import Z_TOL, fmt, mistake_id, worst_frequency
from rlcourse.mdp import evaluate_policy, optimal_q
from rlcourse.probes import (
    Draws,
    ExploringPolicy,
    Mutates,
    PowerStepSize,
    RecordedLoop,
    RngUse,
    UniformBehaviour,
    make_env,
)

# What a check hands the student's code runs where that code runs: in the notebook, or in the
# kernel under the grader. The draws, the in-place updates and the recorded loops go through
# probes (rlcourse.probes), which run there and answer with plain data.

# ``Q*`` and the exact value of a policy come from the library (rlcourse.mdp), and envs from
# the same make_env the probes use.


# ---------------------------------------------------------------------------------------------
# (a) exploration
# ---------------------------------------------------------------------------------------------


def _as_action(value, n_actions: int, describe: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        fail(f"{describe} should return an int action, got {type(value).__name__} {value!r}")
    if not 0 <= int(value) < n_actions:
        fail(f"{describe} returned action {int(value)}, outside 0..{n_actions - 1}")
    return int(value)


def draw_many(fn: Callable, args: tuple, n_draws: int, n_actions: int, seed: int,
              describe: str) -> tuple[np.ndarray, tuple]:
    """Call ``fn(*args, rng)`` ``n_draws`` times with one seeded Generator; return the counts
    of each action and the arguments as they are after the calls."""
    first, rest, after = call(in_kernel(Draws(fn, args, n_draws, seed)).run, describe=describe)
    first = _as_action(first, n_actions, describe)
    actions = np.concatenate([[first], np.asarray(rest, dtype=np.int64)])
    return np.bincount(actions, minlength=n_actions), after




def epsilon_greedy_probs(q_values: np.ndarray, epsilon: float) -> np.ndarray:
    """The exact ε-greedy distribution: ``epsilon / n`` each, plus ``1 - epsilon`` on argmax."""
    n = q_values.shape[0]
    probs = np.full(n, epsilon / n)
    probs[int(np.argmax(q_values))] += 1 - epsilon
    return probs




def check_epsilon_greedy_case(epsilon_greedy: Callable, q_values: np.ndarray, epsilon: float,
                              n_draws: int, seed: int) -> None:
    """Draw frequencies of ``epsilon_greedy`` must match the exact distribution (5 SE)."""
    n = q_values.shape[0]
    describe = f"epsilon_greedy(q_values={fmt(q_values)}, epsilon={epsilon}, rng)"
    counts, (after, _) = draw_many(epsilon_greedy, (q_values, epsilon), n_draws, n, seed,
                                   describe)
    if not np.array_equal(after, q_values):
        fail(f"{describe} changed q_values; read the row, don't modify it")
    probs = epsilon_greedy_probs(q_values, epsilon)
    action, z = worst_frequency(counts, probs)
    if z <= Z_TOL:
        return
    greedy = int(np.argmax(q_values))
    freq = counts / n_draws
    where = (f"over {n_draws} draws action {action} came up {freq[action]:.4f} of the time; "
             f"it should be {probs[action]:.4f} (±{Z_TOL:g} standard errors = "
             f"±{Z_TOL * math.sqrt(probs[action] * (1 - probs[action]) / n_draws):.4f})")

    def near(p: float) -> bool:  # is the greedy action's frequency within 5 SE of p?
        return abs(freq[greedy] - p) <= Z_TOL * math.sqrt(max(p * (1 - p), 1e-12) / n_draws)

    if near(epsilon + (1 - epsilon) / n) and not near(probs[greedy]):
        fail(f"{describe} explores with probability 1 - epsilon instead of epsilon: {where}. "
             "Explore when rng.random() < epsilon, act greedily otherwise")
    if epsilon == 0:
        fail(f"{describe}: with epsilon = 0 every draw should be the greedy action {greedy}; "
             f"{where}")
    if near(1 - epsilon) and not near(probs[greedy]):
        fail(f"{describe} never picks the greedy action when exploring: {where}. When exploring, "
             f"draw uniformly over ALL {n} actions (rng.integers({n})), the greedy one included, "
             f"so the greedy action has probability 1 - epsilon + epsilon / n")
    fail(f"{describe}: {where}. With probability epsilon draw uniformly over all {n} actions, "
         f"otherwise take np.argmax(q_values) = {greedy}")


def check_uses_rng(fn: Callable, args: tuple, describe: str, seed: int) -> None:
    """``fn(*args, rng)`` from two Generators seeded alike must give the same draws, whatever
    np.random does; and different draws for another seed."""
    first, second, third = call(in_kernel(RngUse(fn, args, seed)).run, describe=describe)
    if first != second:
        fail(f"{describe} gave different actions from two Generators seeded alike: draw every "
             "random number from the rng you are given (rng.random(), rng.integers(...), "
             "rng.choice(...)), not from np.random or random")
    if len(set(first)) > 1 and first == third:
        fail(f"{describe} gave the same 200 actions for two different rng seeds; draw from "
             "the rng you are given")


@register("lab06.epsilon_greedy")
def check_epsilon_greedy(epsilon_greedy: Callable, *, seed: int = 0) -> int:
    """epsilon_greedy(q_values, epsilon, rng) -> int."""
    rng = np.random.default_rng(600 + seed)
    n = 0
    q_values = rng.normal(size=4)
    # epsilon = 0 is greedy: 300 draws, every one the argmax.
    check_epsilon_greedy_case(epsilon_greedy, q_values, 0.0, 300, seed)
    n += 1
    # Exploration: the greedy action keeps its share of the uniform draw.
    for epsilon, n_actions in [(0.5, 4), (0.2, 3)]:
        q_values = rng.normal(size=n_actions)
        check_epsilon_greedy_case(epsilon_greedy, q_values, epsilon, 20_000, seed + n)
        n += 1
    # epsilon = 1 is uniform over all actions.
    check_epsilon_greedy_case(epsilon_greedy, rng.normal(size=5), 1.0, 20_000, seed + n)
    n += 1
    q_values = rng.normal(size=4)
    check_uses_rng(epsilon_greedy, (q_values, 0.5),
                   f"epsilon_greedy(q_values={fmt(q_values)}, epsilon=0.5, rng)", seed)
    return n + 1


def softmax_oracle(q_values: np.ndarray, temperature: float) -> np.ndarray:
    """``torch.softmax(q / tau)`` in float64: an implementation independent of the lab's."""
    import torch

    return torch.softmax(torch.as_tensor(q_values, dtype=torch.float64) / temperature, 0).numpy()


def check_boltzmann_probs_case(boltzmann_probs: Callable, q_values: np.ndarray,
                               temperature: float) -> None:
    """``boltzmann_probs`` must equal the softmax oracle, and be finite."""
    n = q_values.shape[0]
    describe = f"boltzmann_probs(q_values={fmt(q_values)}, temperature={temperature})"
    probs, (after, _) = call(in_kernel(Mutates(boltzmann_probs, (q_values, temperature))).run,
                             describe=describe)
    if not np.array_equal(after, q_values):
        fail(f"{describe} changed q_values; compute on a copy")
    probs = np.asarray(probs, dtype=np.float64)
    if probs.shape != (n,):
        fail(f"{describe} should return probabilities of shape ({n},), got {probs.shape}")
    expected = softmax_oracle(q_values, temperature)
    if not np.isfinite(probs).all():
        fail(f"{describe} returned {fmt(probs)}, which is not finite: exp(q / temperature) "
             "overflowed. Subtract max(q_values) before exponentiating; the softmax is the same "
             "and the largest exponent becomes 0")
    if np.allclose(probs, expected, atol=1e-10, rtol=1e-8):
        return
    if not math.isclose(probs.sum(), 1.0, abs_tol=1e-9):
        fail(f"{describe} returned {fmt(probs)}, which sums to {probs.sum():.6g}; divide by "
             "the sum of the weights")
    scaled = softmax_oracle(q_values * temperature**2, temperature)  # softmax(q * tau)
    if temperature != 1 and np.allclose(probs, scaled, atol=1e-10, rtol=1e-8):
        fail(f"{describe} returned {fmt(probs)}: that is softmax(q * temperature). Divide by "
             f"the temperature, softmax(q / temperature) = {fmt(expected)}")
    fail(f"{describe} returned {fmt(probs)}, expected softmax(q / temperature) = "
         f"{fmt(expected)}")


def check_boltzmann_draws(boltzmann: Callable, q_values: np.ndarray, temperature: float,
                          n_draws: int, seed: int) -> None:
    """Draw frequencies of ``boltzmann`` must match the softmax oracle (5 SE)."""
    n = q_values.shape[0]
    describe = f"boltzmann(q_values={fmt(q_values)}, temperature={temperature}, rng)"
    counts, _ = draw_many(boltzmann, (q_values, temperature), n_draws, n, seed, describe)
    probs = softmax_oracle(q_values, temperature)
    action, z = worst_frequency(counts, probs)
    if z <= Z_TOL:
        return
    freq = counts / n_draws
    hint = ("Taking the argmax is greedy: draw from the probabilities, "
            "rng.choice(n, p=boltzmann_probs(...))"
            if counts[int(np.argmax(q_values))] == n_draws else
            "draw from boltzmann_probs(q_values, temperature), for example with "
            "rng.choice(n, p=...)")
    fail(f"{describe}: over {n_draws} draws the action frequencies are {fmt(freq)}, but the "
         f"probabilities are {fmt(probs)} (action {action} is {z:.1f} standard errors off; "
         f"{Z_TOL:g} are allowed). {hint}")


@register("lab06.boltzmann")
def check_boltzmann(boltzmann_probs: Callable, boltzmann: Callable, *, seed: int = 0) -> int:
    """boltzmann_probs(q_values, temperature) -> (n,); boltzmann(q_values, temperature, rng)."""
    rng = np.random.default_rng(700 + seed)
    n = 0
    for temperature in (1.0, 0.5, 3.0):
        check_boltzmann_probs_case(boltzmann_probs, rng.normal(size=4), temperature)
        n += 1
    # Large values: exp(1000) overflows unless the max is subtracted.
    big = 1000.0 + rng.normal(size=3)
    check_boltzmann_probs_case(boltzmann_probs, big, 1.0)
    n += 1
    for temperature, n_actions in [(1.0, 4), (0.3, 3)]:
        check_boltzmann_draws(boltzmann, rng.normal(size=n_actions), temperature, 10_000, seed + n)
        n += 1
    q_values = rng.normal(size=4)
    check_uses_rng(boltzmann, (q_values, 1.0),
                   f"boltzmann(q_values={fmt(q_values)}, temperature=1.0, rng)", seed)
    return n + 1


# ---------------------------------------------------------------------------------------------
# (b) single-step updates
# ---------------------------------------------------------------------------------------------


@dataclass
class UpdateCase:
    """One hand-made transition and the TD error and new ``q[obs, action]`` it must give."""

    obs: int
    action: int
    reward: float
    next_obs: int
    terminated: bool
    alpha: float
    gamma: float
    next_action: int | None = None  # SARSA only
    note: str = ""




def run_update_case(update: Callable, q: np.ndarray, case: UpdateCase, sarsa: bool) -> None:
    """Call one update on a copy of ``q`` and compare the TD error and the table."""
    name = "sarsa_update" if sarsa else "q_learning_update"
    args = [q.copy(), case.obs, case.action, case.reward, case.next_obs]
    if sarsa:
        args.append(case.next_action)
    args += [case.terminated, case.alpha, case.gamma]
    shown = ", ".join(f"{a:g}" if isinstance(a, float) else str(a) for a in args[1:])
    describe = f"{name}(q, {shown}){case.note}"
    td_error, after = call(in_kernel(Mutates(update, tuple(args))).run, describe=describe)
    table = np.asarray(after[0])
    # The lecture's TD error and new value, and two known mistakes' TD errors (rlcourse.checks
    # .oracles: computed beside the hidden checks, or recorded for a student's package).
    expected = oracle("lab06.update", q, case.obs, case.action, case.reward, case.next_obs,
                      case.next_action, case.terminated, case.alpha, case.gamma, sarsa)
    expected_error, expected_value = expected["td_error"], expected["value"]
    if isinstance(td_error, np.ndarray) and td_error.shape == q.shape:
        fail(f"{describe} returned an array of shape {q.shape}; return the TD error delta, a "
             "float, and change q[obs, action] in place")
    try:
        td_error = float(td_error)
    except (TypeError, ValueError):
        fail(f"{describe} should return the TD error as a float, got {td_error!r}")
    changed = np.argwhere(~np.isclose(table, q, rtol=0, atol=1e-12))
    others = [tuple(int(i) for i in ij) for ij in changed if tuple(ij) != (case.obs, case.action)]
    if others:
        fail(f"{describe} changed q{list(others[0])}; an update changes q[obs, action] only")
    s, a = case.obs, case.action
    if sarsa and not case.terminated \
            and not math.isclose(td_error, expected_error, abs_tol=1e-9):
        # Two ways to miss next_action; where both give this delta, say both.
        is_max = math.isclose(td_error, expected["max_error"], abs_tol=1e-9)
        is_current = case.next_action != case.action and math.isclose(
            td_error, expected["current_error"], abs_tol=1e-9)
        wanted = (f"SARSA bootstraps from Q(s', a') of the next action a' the policy chose, "
                  f"Q[{case.next_obs}, {case.next_action}] = "
                  f"{q[case.next_obs, case.next_action]:.6g}")
        if is_max and is_current:
            fail(f"{describe} returned delta = {td_error:.6g}, which bootstraps from "
                 f"Q[{case.next_obs}, {case.action}] = {q[case.next_obs, case.action]:.6g}: "
                 "either the max over next actions (that is Q-learning) or Q(s', a) with the "
                 f"action just taken. {wanted}", mistake="sarsa_max_or_current_action")
        if is_max:
            fail(f"{describe} returned delta = {td_error:.6g}, which bootstraps from max_a' "
                 f"Q(s', a') = {max(q[case.next_obs]):.6g}: that is Q-learning. {wanted}",
                 mistake="sarsa_takes_the_max")
        if is_current:
            fail(f"{describe} returned delta = {td_error:.6g}, which bootstraps from Q(s', a) = "
                 f"Q[{case.next_obs}, {case.action}] = {q[case.next_obs, case.action]:.6g}, "
                 f"with the action just taken. {wanted}", mistake="sarsa_current_action")
    if case.terminated and not math.isclose(td_error, expected_error, abs_tol=1e-9):
        if math.isclose(td_error, expected["through_error"], abs_tol=1e-9):
            fail(f"{describe} bootstraps through `terminated`: returned delta = {td_error:.6g}, "
                 f"but a terminal state has no future, so the target is just r and delta = r - "
                 f"Q(s, a) = {expected_error:.6g}. Multiply the bootstrap by (1 - terminated)",
                 mistake="bootstraps_through_terminated")
    if not math.isclose(td_error, expected_error, rel_tol=1e-9, abs_tol=1e-9):
        if math.isclose(td_error, -expected_error, rel_tol=1e-9, abs_tol=1e-9):
            fail(f"{describe} returned delta = {td_error:.6g}; the TD error is target - Q(s, a) "
                 f"= {expected_error:.6g}, not the other way round", mistake="td_error_sign")
        target = expected_error + q[s, a]
        fail(f"{describe} returned delta = {td_error:.6g}, expected {expected_error:.6g} "
             f"(target {target:.6g} - Q[{s}, {a}] = {q[s, a]:.6g}), with q as it was before the "
             "update")
    if not math.isclose(table[s, a], expected_value, rel_tol=1e-9, abs_tol=1e-9):
        if math.isclose(table[s, a], q[s, a], abs_tol=1e-12) and case.alpha > 0:
            fail(f"{describe} left q[{s}, {a}] at {q[s, a]:.6g}; update it in place: "
                 "q[obs, action] += alpha * td_error", mistake="no_update_in_place")
        if math.isclose(table[s, a], expected_error + q[s, a], rel_tol=1e-9, abs_tol=1e-9):
            fail(f"{describe} set q[{s}, {a}] to the target {table[s, a]:.6g}, ignoring the step "
                 f"size alpha = {case.alpha:g}: move only alpha of the way, "
                 f"q[obs, action] += alpha * td_error = {expected_value:.6g}",
                 mistake="ignores_alpha")
        fail(f"{describe} set q[{s}, {a}] to {table[s, a]:.6g}; expected Q + alpha * delta = "
             f"{q[s, a]:.6g} + {case.alpha:g} * {expected_error:.6g} = {expected_value:.6g}")


def update_cases(rng: np.random.Generator, n_states: int, n_actions: int, sarsa: bool,
                 n_random: int) -> tuple[np.ndarray, list[UpdateCase]]:
    """A random table with distinct values and hand-made cases on it, then random ones."""
    q = rng.normal(size=(n_states, n_actions)) * 2
    # s' = 2 has a non-greedy next action 0 and a better action 1.
    q[2, 1] = 2.0
    q[2, 0] = 0.3
    cases = [
        UpdateCase(0, 1, 1.0, 2, False, 0.5, 0.9, next_action=0, note=" (s' = 2 not terminal)"),
        UpdateCase(0, 1, 1.0, 2, True, 0.5, 0.9, next_action=0,
                   note=" (terminated: Q[2] is non-zero on purpose)"),
        UpdateCase(1, 0, -0.5, 1, False, 0.3, 0.99, next_action=1, note=" (a self-loop, s' = s)"),
        UpdateCase(3, 2, 2.0, 2, False, 1.0, 0.0, next_action=2, note=" (gamma = 0)"),
        UpdateCase(1, 2, 0.25, 2, False, 0.0, 0.9, next_action=0, note=" (alpha = 0)"),
    ]
    for _ in range(n_random):
        cases.append(UpdateCase(
            int(rng.integers(n_states)), int(rng.integers(n_actions)), float(rng.normal()),
            int(rng.integers(n_states)), bool(rng.random() < 0.3), float(rng.uniform(0.05, 1)),
            float(rng.uniform(0.5, 1)), next_action=int(rng.integers(n_actions))))
    if not sarsa:
        for case in cases:
            case.next_action = None
    return q, cases


def check_update(update: Callable, sarsa: bool, seed: int, n_states: int = 5,
                 n_actions: int = 3, n_random: int = 30) -> int:
    """Run the hand-made and random cases of one update function; return how many ran."""
    rng = np.random.default_rng((800 if sarsa else 900) + seed)
    q, cases = update_cases(rng, n_states, n_actions, sarsa, n_random)
    for case in cases:
        run_update_case(update, q, case, sarsa)
    # numpy scalars, as envs and tables hand them over.
    case = UpdateCase(np.int64(4), np.int64(0), np.float64(0.5), np.int64(2), np.bool_(False),
                      0.5, 0.9, next_action=np.int64(0) if sarsa else None,
                      note=" (numpy scalars, as env.step returns them)")
    run_update_case(update, q, case, sarsa)
    return len(cases) + 1


@register("lab06.q_learning_update")
def check_q_learning_update(q_learning_update: Callable, *, seed: int = 0) -> int:
    """q_learning_update(q, obs, action, reward, next_obs, terminated, alpha, gamma) -> delta."""
    return check_update(q_learning_update, sarsa=False, seed=seed)


@register("lab06.sarsa_update")
def check_sarsa_update(sarsa_update: Callable, *, seed: int = 0) -> int:
    """sarsa_update(q, obs, action, reward, next_obs, next_action, terminated, alpha, gamma)."""
    return check_update(sarsa_update, sarsa=True, seed=seed)


# ---------------------------------------------------------------------------------------------
# (c, d) learning loops: record everything, replay the transitions, compare
# ---------------------------------------------------------------------------------------------


# The env and the policy a loop is run with log to one list, in the order things happen
# (rlcourse.probes.RecordedLoop): ("reset", seed, obs), ("step", action, next_obs, reward,
# terminated, truncated) and ("policy", q_values shown, action).


@dataclass
class Step:
    """One ``env.step`` as logged, with the policy calls around it."""

    t: int
    obs: int
    action: int
    reward: float
    next_obs: int
    terminated: bool
    truncated: bool
    calls_before: list = field(default_factory=list)  # since the previous step or reset
    calls_after: list = field(default_factory=list)   # after it, before the next step or reset


@dataclass
class Episode:
    """One episode that ended: its undiscounted return and the steps taken when it ended."""

    ret: float
    end: int


def parse_log(events: list, describe: str, n_steps: int,
              seed: int) -> tuple[list[Step], list[Episode]]:
    """Turn the event log into steps; fail where resets and steps break the contract.

    Policy calls are filed by where they fall: those after a step (before the next step or
    reset) are that step's ``calls_after``; those before a step (since the previous step or
    reset) are its ``calls_before``. Between two steps of one episode both are the same list.
    """
    steps: list[Step] = []
    episodes: list[Episode] = []
    resets = 0
    current = None          # the observation the agent is in, None before the first reset
    last = None             # the last boundary event: None, "reset" or "step"
    pending: list = []      # policy calls since the last boundary
    episode_return = 0.0
    for event in events:
        kind = event[0]
        if kind == "policy":
            pending.append(event)
        elif kind == "reset":
            _, reset_seed, obs = event
            if resets == 0 and reset_seed != seed:
                fail(f"{describe} reset the env first with seed={reset_seed!r}; the first reset "
                     f"must be env.reset(seed={seed}) so the run is reproducible")
            if resets > 0 and reset_seed == seed:
                fail(f"{describe} reset a later episode with seed={seed} again, which replays the "
                     "same randomness every episode; seed only the first reset, then call "
                     "env.reset()")
            if last == "step":
                previous = steps[-1]
                if not (previous.terminated or previous.truncated):
                    fail(f"{describe} reset the env after step {previous.t}, which neither "
                         "terminated nor truncated; reset only when an episode has ended")
                previous.calls_after = pending
            pending = []
            resets += 1
            current, last = obs, "reset"
        elif kind == "step":
            _, action, next_obs, reward, terminated, truncated = event
            if current is None:
                fail(f"{describe} stepped the env before resetting it; call env.reset(seed=seed)")
            if last == "step" and (steps[-1].terminated or steps[-1].truncated):
                previous = steps[-1]
                why = "terminated" if previous.terminated else "truncated"
                fail(f"{describe} kept stepping after step {previous.t}, which {why}: after "
                     "terminated or truncated, call env.reset() before the next step")
            if last == "step":
                steps[-1].calls_after = pending
            try:
                action = int(action)
            except (TypeError, ValueError):
                fail(f"{describe} passed env.step the action {action!r}; pass an int")
            steps.append(Step(len(steps), current, action, reward, next_obs, terminated,
                              truncated, calls_before=pending))
            pending = []
            episode_return += reward
            if terminated or truncated:
                episodes.append(Episode(episode_return, len(steps)))
                episode_return = 0.0
            current, last = next_obs, "step"
    if last == "step":
        steps[-1].calls_after = pending
    if len(steps) != n_steps:
        fail(f"{describe} called env.step {len(steps)} times; it should take exactly "
             f"n_steps = {n_steps} steps in all, across episodes")
    return steps, episodes


@dataclass(frozen=True)
class Rule:
    """An update rule to replay: the lecture's, or a known mistake."""

    sarsa: bool
    truncation_ends: bool = False     # treat truncated like terminated
    ignore_terminated: bool = False   # bootstrap through terminated
    alpha_count: str = "pair"         # "pair": n(s, a); "one": always 1; "global": t + 1
    use_max: bool = False             # SARSA that takes the max (that is Q-learning)


def replay(steps: list[Step], n_states: int, n_actions: int, gamma: float,
           step_size: Callable[[int], float], rule: Rule,
           on_call: Callable | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``rule`` to the logged transitions in order; return ``(q, visits)``.

    ``on_call(step, q)`` is called before each step's update with the table as it is then.
    """
    q = np.zeros((n_states, n_actions))
    visits = np.zeros((n_states, n_actions), dtype=np.int64)
    for step in steps:
        if on_call is not None:
            on_call(step, q)
        s, a = step.obs, step.action
        visits[s, a] += 1
        n = {"pair": visits[s, a], "one": 1, "global": step.t + 1}[rule.alpha_count]
        alpha = step_size(int(n))
        ends = (step.terminated and not rule.ignore_terminated) or \
            (step.truncated and rule.truncation_ends)
        if ends:
            bootstrap = 0.0
        elif rule.sarsa and not rule.use_max:
            bootstrap = q[step.next_obs, sarsa_next_action(step)]
        else:
            bootstrap = q[step.next_obs].max()
        q[s, a] += alpha * (step.reward + gamma * bootstrap - q[s, a])
    return q, visits


def sarsa_next_action(step: Step) -> int:
    """The ``a'`` SARSA bootstraps from at ``step``: the first policy call after it."""
    return step.calls_after[0][2] if step.calls_after else 0


MISTAKES = [
    (Rule(sarsa=False, truncation_ends=True),
     "treats truncation as termination: after a `truncated` step it stops the bootstrap. A "
     "time limit is not an ending; bootstrap on truncated, pass only `terminated` to the "
     "update"),
    (Rule(sarsa=False, ignore_terminated=True),
     "bootstraps through `terminated`: after a terminal step the target must be r alone; pass "
     "`terminated` to the update"),
    (Rule(sarsa=False, alpha_count="one"),
     "never decays the step size: it uses step_size(1) for every update. Count the updates of "
     "each pair, visits[obs, action] += 1, and use alpha = step_size(visits[obs, action])"),
    (Rule(sarsa=False, alpha_count="global"),
     "counts steps globally for the step size (step_size(t + 1)); the schedule is per pair: "
     "alpha = step_size(n(s, a)), the number of updates of that pair, this one included"),
]


def _mistakes(sarsa: bool) -> list[tuple[Rule, str]]:
    """The known mistakes for one loop, each a rule to replay and the message that names it."""
    out = [(replace(rule, sarsa=sarsa), message) for rule, message in MISTAKES]
    if sarsa:
        out.append((Rule(sarsa=True, use_max=True),
                    "takes the max: it bootstraps from max_a' Q(s', a'), which is Q-learning. "
                    "SARSA bootstraps from Q(s', a') of the action a' the policy drew, with "
                    "sarsa_update"))
    return out


def _result_fields(result, describe: str, n_states: int, n_actions: int) -> dict[str, np.ndarray]:
    fields = ("q", "visits", "episode_returns", "episode_ends")
    missing = [f for f in fields if not hasattr(result, f)]
    if missing:
        kind = getattr(result, "_type_name", type(result).__name__)
        fail(f"{describe} returned a {kind} without {', '.join(missing)}: "
             "return TDResult(q=..., visits=..., episode_returns=..., episode_ends=...)")
    out = {f: np.asarray(getattr(result, f)) for f in fields}
    for name in ("q", "visits"):
        if out[name].shape != (n_states, n_actions):
            fail(f"{describe}: {name} should have shape ({n_states}, {n_actions}), got "
                 f"{out[name].shape}")
    if not np.issubdtype(out["q"].dtype, np.floating):
        fail(f"{describe}: q should be a float table, got dtype {out['q'].dtype}")
    return out


@dataclass
class LoopCase:
    """One run of a student's loop on a recorded env, for the replay check."""

    env_id: str
    env_kwargs: dict
    n_steps: int
    gamma: float
    omega: float
    policy: Callable
    policy_name: str
    seed: int
    end_probability: float = 0.0
    state_rewards: bool = False

    def label(self, loop: str) -> str:
        """The call as messages show it."""
        policy = "policy" if loop == "sarsa" else "behaviour"
        details = [f"{k}={v}" for k, v in self.env_kwargs.items()]
        if self.end_probability:
            details.append(f"random termination with p={self.end_probability} per step")
        if self.state_rewards:
            details.append("a reward for each state")
        env = self.env_id + (f" ({', '.join(details)})" if details else "")
        return (f"{loop}(env, n_steps={self.n_steps}, gamma={self.gamma}, "
                f"step_size=1/n**{self.omega}, {policy}={self.policy_name}, seed={self.seed}) on "
                f"{env}")


def run_loop(loop: Callable, case: LoopCase,
             sarsa: bool) -> tuple[dict, list[Step], list[Episode], str]:
    """Run the student's loop on a recorded env; return its result fields and the log."""
    describe = case.label("sarsa" if sarsa else "q_learning")
    env = make_env(case.env_id, **case.env_kwargs)
    n_states, n_actions = int(env.observation_space.n), int(env.action_space.n)
    env.close()
    probe = RecordedLoop(loop, case.env_id, case.env_kwargs, case.n_steps, case.gamma,
                         case.omega, case.policy, "policy" if sarsa else "behaviour", case.seed,
                         case.end_probability, case.state_rewards)
    answer = call(in_kernel(probe).run, describe=describe)
    fields = _result_fields(answer["result"], describe, n_states, n_actions)
    steps, episodes = parse_log(answer["events"], describe, case.n_steps, case.seed)
    return fields, steps, episodes, describe


def check_policy_calls(steps: list[Step], sarsa: bool, describe: str) -> None:
    """Q-learning: one behaviour call before each step, its action taken. SARSA: a' once per
    step, taken next; one fresh call after each reset."""
    for k, step in enumerate(steps):
        if not sarsa:
            if len(step.calls_before) != 1:
                fail(f"{describe} called behaviour {len(step.calls_before)} times before step "
                     f"{step.t}; call it exactly once per step, with q[obs], and take its action")
            if step.calls_before[0][2] != step.action:
                fail(f"{describe}: behaviour chose action {step.calls_before[0][2]} before step "
                     f"{step.t}, but env.step got {step.action}; take the action it returns")
            continue
        previous = steps[k - 1] if k else None
        starts_episode = previous is None or previous.terminated or previous.truncated
        if starts_episode:
            if len(step.calls_before) != 1:
                fail(f"{describe} called policy {len(step.calls_before)} times between the reset "
                     f"and step {step.t}; draw the first action of an episode once")
            if step.calls_before[0][2] != step.action:
                fail(f"{describe}: policy drew {step.calls_before[0][2]} as the first action of "
                     f"an episode but env.step got {step.action}; take the action you drew")
            if previous is not None and previous.truncated and not previous.terminated \
                    and not previous.calls_after:
                fail(f"{describe}: step {previous.t} was truncated and policy was not called "
                     "before the reset. SARSA still needs a' = policy(q[next_obs], rng) there: "
                     "a time limit is not an ending, so the target bootstraps from Q(s', a')")
        else:
            if len(step.calls_before) != 1:
                fail(f"{describe} called policy {len(step.calls_before)} times between steps "
                     f"{step.t - 1} and {step.t}. SARSA draws a' once per step, uses it in the "
                     "target, and then takes that same action: take the action you bootstrapped "
                     "from")
            if step.calls_before[0][2] != step.action:
                fail(f"{describe}: at step {step.t} the env got action {step.action}, but the a' "
                     f"drawn after step {step.t - 1} was {step.calls_before[0][2]}. Take the "
                     "action you bootstrapped from: SARSA's a' is the next action it takes")


def check_replay(loop: Callable, case: LoopCase, sarsa: bool) -> None:
    """The loop's Q-table must equal the replay of its own transitions under the lecture's rule."""
    fields, steps, episodes, describe = run_loop(loop, case, sarsa)
    n_states, n_actions = fields["q"].shape
    omega = case.omega

    def step_size(n):
        return float(n) ** -omega

    # The replay runs in float64. A float32 table (allowed: "a float table") rounds each update
    # to about 1e-7 of its size, and over a run that adds up to about 1e-5: compare it to that.
    rtol, atol = (1e-7, 1e-9) if fields["q"].dtype == np.float64 else (1e-4, 1e-5)
    try:
        check_policy_calls(steps, sarsa, describe)
    except CheckFailure:
        # Extra behaviour calls in Q-learning: name them if they were SARSA's a'.
        if not sarsa and np.allclose(fields["q"], replay(steps, n_states, n_actions, case.gamma,
                                                         step_size, Rule(sarsa=True))[0],
                                     rtol=rtol, atol=atol):
            fail(f"{describe} bootstraps from the action behaviour draws in the next state: "
                 "that is SARSA. Q-learning's target takes max_a' Q(s', a'), whatever the "
                 "behaviour does next; call behaviour once per step, for the action to take",
                 mistake="loop_bootstraps_from_next_behaviour_action")
        raise
    shown_wrong = []

    def on_call(step: Step, q: np.ndarray) -> None:
        if sarsa or shown_wrong:
            return
        shown = step.calls_before[0][1]
        if not np.allclose(shown, q[step.obs], rtol=0 if rtol < 1e-6 else rtol, atol=atol):
            shown_wrong.append((step, shown, q[step.obs].copy()))

    rule = Rule(sarsa=sarsa)
    q, visits = replay(steps, n_states, n_actions, case.gamma, step_size, rule, on_call)
    matches = np.allclose(fields["q"], q, rtol=rtol, atol=atol)
    if not matches:
        for mistake, message in _mistakes(sarsa):
            other, _ = replay(steps, n_states, n_actions, case.gamma, step_size, mistake)
            if np.allclose(fields["q"], other, rtol=rtol, atol=atol):
                fail(f"{describe} {message}", mistake_id(message))
        if shown_wrong:
            step, shown, expected = shown_wrong[0]
            fail(f"{describe}: before step {step.t} the agent was in state {step.obs}, but "
                 f"behaviour was shown {fmt(shown)} instead of q[{step.obs}] = "
                 f"{fmt(expected)}. After each step continue from next_obs (obs = next_obs), "
                 "and pass q[obs] as it is now")
        bad = np.argwhere(~np.isclose(fields["q"], q, rtol=rtol, atol=atol))[0]
        s, a = int(bad[0]), int(bad[1])
        first = next(st for st in steps if (st.obs, st.action) == (s, a)) \
            if visits[s, a] else None
        where = f", first updated at step {first.t}" if first else ", never visited"
        target = ("r + gamma * (1 - terminated) * Q(s', a') with a' the next action drawn"
                  if sarsa else "r + gamma * (1 - terminated) * max_a' Q(s', a')")
        fail(f"{describe}: q[{s}, {a}] is {fields['q'][s, a]:.6g}, but replaying the "
             f"transitions your loop made with Q(s, a) += alpha * ({target} - Q(s, a)) gives "
             f"{q[s, a]:.6g} (pair ({s}, {a}){where}). Update after every step, in the order "
             "of the steps, with alpha = step_size(n(s, a))")
    if not np.array_equal(fields["visits"], visits):
        bad = np.argwhere(fields["visits"] != visits)[0]
        fail(f"{describe}: visits[{bad[0]}, {bad[1]}] is {fields['visits'][tuple(bad)]}, but the "
             f"pair was updated {visits[tuple(bad)]} times; add 1 to visits[obs, action] per step")
    returns = np.array([e.ret for e in episodes])
    ends = np.array([e.end for e in episodes], dtype=np.int64)
    got_returns = fields["episode_returns"].astype(np.float64).ravel()
    if got_returns.shape != returns.shape or not np.allclose(got_returns, returns):
        fail(f"{describe}: episode_returns has {got_returns.shape[0]} entries; the log shows "
             f"{returns.shape[0]} episodes that ended (terminated or truncated) with returns "
             f"starting {fmt(returns[:5])}. Record the undiscounted return of each one that "
             "ends; leave out the one still running when the budget is spent")
    got_ends = fields["episode_ends"].ravel()
    if got_ends.shape != ends.shape or not np.array_equal(got_ends, ends):
        fail(f"{describe}: episode_ends should hold the environment steps taken when each "
             f"episode ended, starting {ends[:5].tolist()}, got {got_ends[:5].tolist()}")


def check_reproducible(loop: Callable, case: LoopCase, sarsa: bool) -> None:
    """The same seed gives the same table; another seed, another."""
    def q_of(seed):
        env = make_env(case.env_id, **case.env_kwargs)
        describe = case.label("sarsa" if sarsa else "q_learning")
        try:
            result = call(loop, env, case.n_steps, case.gamma, PowerStepSize(case.omega),
                          case.policy, seed, describe=describe)
        finally:
            env.close()
        fields = _result_fields(result, describe, *np.shape(result.q))
        return np.concatenate([fields["q"].ravel(), fields["visits"].ravel()])

    first, again, other = q_of(case.seed), q_of(case.seed), q_of(case.seed + 1)
    name = "sarsa" if sarsa else "q_learning"
    if not np.array_equal(first, again):
        fail(f"{name} gave two different Q-tables for seed={case.seed}; use "
             "rng = np.random.default_rng(seed), pass it to the policy, and reset the first "
             "episode with env.reset(seed=seed)")
    if np.array_equal(first, other):
        fail(f"{name} gave the same Q-table for seeds {case.seed} and {case.seed + 1}; seed the "
             "rng and the first reset with the seed you are given")


uniform_behaviour = UniformBehaviour()


def make_epsilon_greedy(epsilon: float) -> ExploringPolicy:
    """An ε-greedy policy of the check's own, so loop checks don't depend on exercise (a)."""
    return ExploringPolicy("epsilon", epsilon)


def make_boltzmann(temperature: float) -> ExploringPolicy:
    """A Boltzmann policy of the check's own."""
    return ExploringPolicy("boltzmann", temperature)


# The convergence test: Q-learning from a uniformly random behaviour policy on the slippery
# 4x4 FrozenLake, gamma = 0.95, alpha_n = 1/n(s,a)^0.8. The greedy policy's exact discounted
# value at the start must be within LAKE_TOLERANCE of V*(start) = 0.1805. The states next to
# the goal are rare under random behaviour, so their Q-values are still noisy after
# LAKE_STEPS steps: a correct learner misses the tolerance in about 1 run in 100 (3 of 300
# seeds of the reference, worst gap 0.043). The check therefore passes when any of LAKE_TRIES
# seeded runs is within it (a later run starts only if the earlier ones missed), so a correct
# learner fails about once in 10^6, while one whose step size does not decay fails every run.
LAKE_GAMMA = 0.95
LAKE_OMEGA = 0.8
LAKE_STEPS = 120_000
LAKE_TOLERANCE = 0.03
LAKE_TRIES = 3


def lake_gap(q_learning: Callable, seed: int, n_steps: int) -> tuple[float, float, float, str]:
    """Run Q-learning on FrozenLake from random behaviour; return the greedy policy's gap."""
    env = make_env("FrozenLake-v1")
    mdp = _lake_model(env)
    describe = (f"q_learning(FrozenLake-v1, n_steps={n_steps}, gamma={LAKE_GAMMA}, "
                f"step_size=1/n**{LAKE_OMEGA}, behaviour=uniform_random, seed={seed})")
    try:
        result = call(q_learning, env, n_steps, LAKE_GAMMA, PowerStepSize(LAKE_OMEGA),
                      uniform_behaviour, seed, describe=describe)
    finally:
        env.close()
    fields = _result_fields(result, describe, mdp.n_states, mdp.n_actions)
    q_opt = optimal_q(mdp)
    v_opt = float(mdp.initial @ q_opt.max(axis=1))
    v_greedy = float(mdp.initial @ evaluate_policy(mdp, fields["q"].argmax(axis=1))[0])
    error = float(np.abs(fields["q"] - q_opt)[~mdp.terminal].max())
    return v_opt - v_greedy, v_greedy, error, describe


def check_lake_convergence(q_learning: Callable, seed: int, n_steps: int = LAKE_STEPS) -> None:
    """Off-policy Q-learning from random behaviour must find a near-optimal greedy policy."""
    for attempt in range(LAKE_TRIES):
        gap, v_greedy, error, describe = lake_gap(q_learning, seed + 1000 * attempt, n_steps)
        if gap <= LAKE_TOLERANCE:
            return
    v_opt = v_greedy + gap
    fail(f"{describe}: the greedy policy of the learned Q is worth {v_greedy:.4f} at the start, "
         f"but V*(start) = {v_opt:.4f} (gamma = {LAKE_GAMMA}, exact, from the model); the gap "
         f"must be at most {LAKE_TOLERANCE} in one of {LAKE_TRIES} seeded runs, and was more in "
         f"each. max |Q - Q*| over non-terminal states is {error:.3f}. Q-learning is off-policy: "
         "with the max in the target and a step size that decays per pair, random behaviour is "
         "enough")


_LAKE_MODELS: dict = {}


def _lake_model(env):
    from rlcourse.mdp import TabularMDP

    key = (env.spec.id, tuple(sorted(env.spec.kwargs.items())), LAKE_GAMMA)
    if key not in _LAKE_MODELS:
        _LAKE_MODELS[key] = TabularMDP.from_gym(env, gamma=LAKE_GAMMA)
    return _LAKE_MODELS[key]


def q_learning_cases(seed: int) -> list[LoopCase]:
    """The runs of ``check_q_learning`` that are replayed. Together they meet, at every seed,
    terminations on an episode's first step and on the step the time limit ends, and plain
    truncations (``tests/test_checks_lab06.py`` counts them)."""
    s = 3 + 7 * seed
    return [
        # A short time limit: many truncations, some terminations (holes, goal), some of them
        # on the limit's last step.
        LoopCase("FrozenLake-v1", {"max_episode_steps": 4}, 1500, 0.9, 0.7,
                 uniform_behaviour, "uniform_random", s, state_rewards=True),
        # Terminations into states whose Q is not 0, some on the first step, and truncations,
        # with an exploring policy.
        LoopCase("CliffWalking-v1", {"max_episode_steps": 15}, 1500, 0.95, 0.6,
                 make_epsilon_greedy(0.3), "epsilon_greedy(0.3)", s + 1, end_probability=0.1),
    ]


def sarsa_cases(seed: int) -> list[LoopCase]:
    """The runs of ``check_sarsa`` that are replayed, with the same corners as
    :func:`q_learning_cases`."""
    s = 5 + 11 * seed
    return [
        # Frequent truncations: a' must still be drawn and bootstrapped from.
        LoopCase("CliffWalking-v1", {"max_episode_steps": 10}, 1500, 0.95, 0.7,
                 make_epsilon_greedy(0.3), "epsilon_greedy(0.3)", s, end_probability=0.05),
        LoopCase("FrozenLake-v1", {"max_episode_steps": 4}, 1500, 0.9, 0.6,
                 make_epsilon_greedy(0.5), "epsilon_greedy(0.5)", s + 1, state_rewards=True),
    ]


@register("lab06.q_learning", uses={"q_learning_update": "lab06.q_learning_update"})
def check_q_learning(q_learning: Callable, *, seed: int = 0) -> int:
    """q_learning(env, n_steps, gamma, step_size, behaviour, seed) -> TDResult."""
    s = 3 + 7 * seed
    n = 0
    for case in q_learning_cases(seed):
        check_replay(q_learning, case, sarsa=False)
        n += 1
    # A run of one step, which ends in the middle of an episode.
    check_replay(q_learning, LoopCase("CliffWalking-v1", {}, 1, 0.9, 0.7, uniform_behaviour,
                                      "uniform_random", s), sarsa=False)
    n += 1
    check_reproducible(q_learning, LoopCase("FrozenLake-v1", {}, 300, 0.9, 0.7, uniform_behaviour,
                                            "uniform_random", s), sarsa=False)
    n += 1
    check_lake_convergence(q_learning, seed=s)
    return n + 1


# ---------------------------------------------------------------------------------------------
# (d) SARSA on CliffWalking: the safe path
# ---------------------------------------------------------------------------------------------

CLIFF_STEPS = 20_000
CLIFF_EPSILON = 0.1
CLIFF_OMEGA = 0.5
CLIFF_SHORTEST = -13.0


def greedy_cliff_return(q: np.ndarray, max_steps: int = 100) -> tuple[float | None, list[int]]:
    """Return and path of the greedy policy of ``q`` on CliffWalking-v1; None if it never ends."""
    env = make_env("CliffWalking-v1")
    try:
        obs, _ = env.reset(seed=0)
        total, path = 0.0, [int(obs)]
        for _ in range(max_steps):
            obs, reward, terminated, _, _ = env.step(int(np.argmax(q[obs])))
            total += float(reward)
            path.append(int(obs))
            if terminated:
                return total, path
        return None, path
    finally:
        env.close()


def run_cliff(loop: Callable, name: str, seed: int, n_steps: int = CLIFF_STEPS,
              omega: float = CLIFF_OMEGA, alpha: float = 1.0) -> tuple[dict, str]:
    """Run a loop on CliffWalking-v1, undiscounted, acting ε-greedily (ε = 0.1).

    The step size is ``alpha / n**omega``; ``omega = 0`` makes it the constant ``alpha``.
    """
    env = make_env("CliffWalking-v1")
    schedule = f"{alpha:g}" if omega == 0 else f"{alpha:g}/n**{omega}"
    describe = (f"{name}(CliffWalking-v1, n_steps={n_steps}, gamma=1.0, step_size={schedule}, "
                f"epsilon_greedy({CLIFF_EPSILON}), seed={seed})")
    try:
        result = call(loop, env, n_steps, 1.0, PowerStepSize(omega, alpha),
                      make_epsilon_greedy(CLIFF_EPSILON), seed, describe=describe)
    finally:
        env.close()
    return _result_fields(result, describe, 48, 4), describe


def check_sarsa_is_safe(sarsa: Callable, seed: int, n_steps: int = CLIFF_STEPS) -> None:
    """SARSA's online return beats -35 (Q-learning's is near -50), and its greedy path is not
    the shortest one along the edge.

    Over 400 seeded runs of the reference with these settings, the online return over the
    last 100 episodes ranged from -31 to -19 (mean -22); Q-learning's, from -74 to -31.
    """
    fields, describe = run_cliff(sarsa, "sarsa", seed, n_steps)
    returns = fields["episode_returns"].astype(np.float64)
    if returns.shape[0] < 100:
        fail(f"{describe}: only {returns.shape[0]} episodes ended in {n_steps} steps; expected "
             "hundreds. Reset after each episode that ends")
    online = float(returns[-100:].mean())
    if online < -35:
        fail(f"{describe}: the online return over the last 100 episodes is {online:.1f}; SARSA "
             "with ε = 0.1 scores about -22 there. It learns the value of the ε-greedy policy it "
             "follows, so it keeps away from the cliff it would fall off while exploring. "
             "Q-learning, which walks the edge, scores about -50")
    total, path = greedy_cliff_return(fields["q"])
    if total is not None and total >= CLIFF_SHORTEST:
        fail(f"{describe}: the greedy path scores {total:g}, the shortest path along the cliff's "
             "edge. That is what Q-learning finds; SARSA, which learns the value of its own "
             "ε-greedy policy, should prefer a path further from the cliff. Bootstrap from "
             "Q(s', a') of the action you take next, not from the max")


@register("lab06.sarsa", uses={"sarsa_update": "lab06.sarsa_update"})
def check_sarsa(sarsa: Callable, *, seed: int = 0) -> int:
    """sarsa(env, n_steps, gamma, step_size, policy, seed) -> TDResult."""
    s = 5 + 11 * seed
    n = 0
    for case in sarsa_cases(seed):
        check_replay(sarsa, case, sarsa=True)
        n += 1
    # Episodes of one step each, every one truncated: a' is drawn after every step.
    check_replay(sarsa, LoopCase("FrozenLake-v1", {"max_episode_steps": 1}, 3, 0.9, 0.7,
                                 make_epsilon_greedy(0.3), "epsilon_greedy(0.3)", s), sarsa=True)
    n += 1
    check_reproducible(sarsa, LoopCase("FrozenLake-v1", {}, 300, 0.9, 0.7,
                                       make_epsilon_greedy(0.5), "epsilon_greedy(0.5)", s),
                       sarsa=True)
    n += 1
    check_sarsa_is_safe(sarsa, seed=s)
    return n + 1
