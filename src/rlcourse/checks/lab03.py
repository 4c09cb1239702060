"""Visible checks for lab 03: policy gradients with temporal structure, baselines and advantages.

Oracles, none of them the reference solution:

* finite differences of the whole ``log p(tau)``, dynamics and start distribution included, for
  the score of a trajectory;
* the exact policy gradient of a tabular MDP (:func:`rlcourse.mdp.exact_policy_gradient`), for
  the REINFORCE estimate and for unbiased baselines, within :data:`Z_TOL` standard errors;
* sums written straight from the definitions (``sum_{t'} gamma^(t'-t) r_t'``,
  ``sum_l (gamma lam)^l delta_{t+l}``), over hand-made batches with episode boundaries,
  terminations and truncations in the middle;
* closed forms: gamma = 0, single steps, constant rewards; GAE with lambda = 0 and 1;
* a replay of the env for ``collect_batch``, step by step.

When an answer is wrong, the checks compare it with the answers of known mistakes and name the
one it matches.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from rlcourse.bridge import in_kernel
from rlcourse.checks import call, fail, gradient, register
from rlcourse.checks.oracles import oracle
from rlcourse.checks.toolkit import (
    Z_TOL,
    as_array,
    check_adam_first_step,
    close,
    diagnose,
    first_mismatch,
    is_torch,
    judge,
)
from rlcourse.mdp import (
    TabularMDP,
    exact_policy_gradient,
    sample_episodes,
    softmax_policy,
    tiny_mdp,
)
from rlcourse.probes import (  # noqa: F401  (helpers that run in the student's kernel)
    HashPolicy,
    RecordSeeds,
    Spied,
)
from rlcourse.sampling import Batch

# ---------------------------------------------------------------------------------------------
# Batches the checks hand out: hand-made, with every kind of episode boundary
# ---------------------------------------------------------------------------------------------


def boundary_batch(rng: np.random.Generator, lengths=(3, 4, 1, 3), kinds="tTtc",
                   obs_dim: int = 0) -> Batch:
    """Episodes of the given lengths end to end; each ends as ``kinds`` says.

    ``"t"`` terminated, ``"T"`` truncated by a time limit, ``"c"`` cut by the end of the batch
    (also truncated, and not in ``episode_returns``). Integer states when ``obs_dim`` is 0.
    """
    steps = int(sum(lengths))
    rewards = np.round(rng.normal(size=steps), 3)
    terminated = np.zeros(steps, dtype=bool)
    truncated = np.zeros(steps, dtype=bool)
    timesteps = np.concatenate([np.arange(n) for n in lengths])
    ends = np.cumsum(lengths) - 1
    for end, kind in zip(ends, kinds, strict=True):
        (terminated if kind == "t" else truncated)[end] = True
    returns = [rewards[e - n + 1:e + 1].sum()
               for e, n, k in zip(ends, lengths, kinds, strict=True) if k != "c"]
    shape = (steps,) if obs_dim == 0 else (steps, obs_dim)
    obs = rng.integers(0, 4, size=shape) if obs_dim == 0 else rng.normal(size=shape)
    return Batch(obs=obs, actions=rng.integers(0, 2, size=steps), rewards=rewards,
                 terminated=terminated, truncated=truncated,
                 next_obs=(rng.integers(0, 4, size=shape) if obs_dim == 0
                           else rng.normal(size=shape)),
                 timesteps=timesteps, episode_returns=np.array(returns, dtype=np.float64))


def episode_ranges(ends: np.ndarray) -> list[tuple[int, int]]:
    """``[(first, last), ...]`` step indices of each episode."""
    last = np.flatnonzero(ends)
    first = np.r_[0, last[:-1] + 1]
    return [(int(a), int(b)) for a, b in zip(first, last, strict=True)]


def describe_boundaries(batch: Batch) -> str:
    """How a batch's episodes end, for a message: lengths and terminated or truncated."""
    parts = []
    for first, last in episode_ranges(batch.ends):
        how = "terminated" if batch.terminated[last] else "truncated"
        parts.append(f"steps {first}..{last} ({how})")
    return "episodes: " + ", ".join(parts)


def _step_arrays(batch: Batch) -> tuple:
    return (np.asarray(batch.rewards), np.asarray(batch.terminated), np.asarray(batch.truncated))


# ---------------------------------------------------------------------------------------------
# (a) trajectory_score and tabular_pg_estimate
# ---------------------------------------------------------------------------------------------


def log_p_trajectory(mdp: TabularMDP, logits: np.ndarray, states, actions, next_states) -> float:
    """``log mu(s_0) + sum_t log pi(a_t|s_t) + sum_t log P(s_{t+1}|s_t, a_t)``: everything."""
    pi = softmax_policy(logits)
    total = math.log(mdp.initial[states[0]])
    for s, a, s_next in zip(states, actions, next_states, strict=True):
        total += math.log(pi[s, a]) + math.log(mdp.P[s, a, s_next])
    return total


def fd_trajectory_score(mdp, logits, states, actions, next_states, eps=1e-6) -> np.ndarray:
    """Central finite differences of the whole ``log p(tau)`` with respect to the logits."""
    grad = np.zeros_like(logits)
    for index in np.ndindex(logits.shape):
        up, down = logits.copy(), logits.copy()
        up[index] += eps
        down[index] -= eps
        grad[index] = (log_p_trajectory(mdp, up, states, actions, next_states)
                       - log_p_trajectory(mdp, down, states, actions, next_states)) / (2 * eps)
    return grad




def run_trajectory_score(trajectory_score: Callable, mdp: TabularMDP, logits: np.ndarray,
                         states, actions, next_states, what: str) -> None:
    """Compare ``trajectory_score`` with the finite differences of ``log p(tau)``."""
    states, actions = np.asarray(states, dtype=np.int64), np.asarray(actions, dtype=np.int64)
    describe = (f"trajectory_score(logits {logits.shape}, states={states.tolist()}, "
                f"actions={actions.tolist()}) ({what})")
    got = as_array(call(trajectory_score, logits.copy(), states, actions, describe=describe),
                 describe, logits.shape)
    want = fd_trajectory_score(mdp, logits, states, actions, next_states)
    # Asked for before the verdict, so the answers recorded from the reference cover it.
    mistakes = oracle("lab03.score_mistakes", logits, states, actions)
    if close(got, want, atol=1e-6, rtol=1e-5):
        return
    hint = diagnose(got, mistakes, atol=1e-6, rtol=1e-5)
    fail(f"{describe} differs from finite differences of the whole log p(tau) = log mu(s_0) + "
         f"sum_t log pi(a_t|s_t) + sum_t log P(s_t+1|s_t, a_t), "
         f"{first_mismatch(got, want, 1e-6, 1e-5)}. "
         f"{hint or 'The dynamics terms have zero gradient, so only the policy terms remain.'}",
         "unnamed")


@register("lab03.trajectory_score")
def check_trajectory_score(trajectory_score: Callable, *, seed: int = 0) -> int:
    """trajectory_score(logits, states, actions) -> (n_states, n_actions)."""
    rng = np.random.default_rng(300 + seed)
    mdp = tiny_mdp()
    logits = rng.normal(size=(mdp.n_states, mdp.n_actions))
    # One step; then an episode that revisits state 0 with both actions.
    run_trajectory_score(trajectory_score, mdp, logits, [0], [1], [3], "a single step")
    run_trajectory_score(trajectory_score, mdp, logits, [0, 0, 0, 1, 0, 1, 2],
                         [0, 1, 0, 1, 0, 0, 0], [0, 0, 1, 0, 1, 2, 3], "state 0 visited 4 times")
    # Sampled episodes of a random MDP with three actions.
    mdp = TabularMDP.random(5, 3, gamma=1.0, seed=seed, n_terminal=1)
    logits = rng.normal(size=(5, 3))
    batch = sample_episodes(mdp, logits, 3, rng, max_steps=30)
    for first, last in episode_ranges(batch.ends):
        sl = slice(first, last + 1)
        run_trajectory_score(trajectory_score, mdp, logits, batch.obs[sl], batch.actions[sl],
                             batch.next_obs[sl], f"a sampled episode of {mdp.name}")
    return 2 + len(episode_ranges(batch.ends))






def run_pg_estimate(tabular_pg_estimate: Callable, mdp: TabularMDP, logits: np.ndarray,
                    batch: Batch, weights: np.ndarray, what: str) -> np.ndarray:
    """Call ``tabular_pg_estimate`` and read its answer as a ``logits``-shaped array."""
    describe = (f"tabular_pg_estimate(logits {logits.shape}, batch of {batch.n_episodes} "
                f"episodes and {len(batch)} steps, weights {what})")
    got = as_array(call(tabular_pg_estimate, logits.copy(), batch, weights.copy(),
                      describe=describe), describe, logits.shape)
    want, total = oracle("lab03.pg_estimate", logits, batch, weights)
    if close(got, want, atol=1e-8, rtol=1e-6):
        return got
    hint = diagnose(got, [
        (total / len(batch), f"It is divided by the number of steps T = {len(batch)}: the "
                             "estimate sums over the steps of each episode and averages over "
                             f"episodes, so divide by N = batch.n_episodes = {batch.n_episodes}"),
        (total, f"It is not averaged over the episodes: divide the sum by N = batch.n_episodes "
                f"= {batch.n_episodes}"),
        (-want, "It has the wrong sign"),
    ])
    fail(f"{describe} should be (1/N) sum_t weights[t] grad log pi(a_t|s_t) with "
         f"N = {batch.n_episodes}, but differs {first_mismatch(got, want)}. {hint or ''}",
         "unnamed")


@register("lab03.tabular_pg_estimate")
def check_tabular_pg_estimate(tabular_pg_estimate: Callable, *, seed: int = 0) -> int:
    """tabular_pg_estimate(logits, batch, weights) -> (n_states, n_actions)."""
    rng = np.random.default_rng(310 + seed)
    mdp = tiny_mdp()
    logits = rng.normal(scale=0.5, size=(mdp.n_states, mdp.n_actions))
    # Exact arithmetic on a small batch with arbitrary weights.
    batch = sample_episodes(mdp, logits, 5, rng)
    run_pg_estimate(tabular_pg_estimate, mdp, logits, batch, rng.normal(size=len(batch)),
                    "drawn at random")
    # REINFORCE is unbiased: within Z_TOL standard errors of the exact policy gradient.
    n_episodes = 4000
    batch = sample_episodes(mdp, logits, n_episodes, rng)
    weights, se = oracle("lab03.reinforce_weights_and_se", logits, batch)
    got = run_pg_estimate(tabular_pg_estimate, mdp, logits, batch, weights, "R(tau)")
    _, exact = exact_policy_gradient(mdp, logits)
    if (np.abs(got - exact) > Z_TOL * se + 1e-9).any():
        index = tuple(np.argwhere(np.abs(got - exact) > Z_TOL * se + 1e-9)[0])
        fail(f"with weights R(tau), tabular_pg_estimate on {n_episodes} episodes of the tiny MDP "
             f"gives {got[index]:.4f} at {index}, but the exact gradient is {exact[index]:.4f} "
             f"(standard error {se[index]:.4f}, tolerance {Z_TOL:g} SE)")
    return 2


# ---------------------------------------------------------------------------------------------
# (b) total_return and reward_to_go
# ---------------------------------------------------------------------------------------------






def run_returns(fn: Callable, name: str, batch: Batch, gamma: float | None, what: str,
                want: np.ndarray, mistakes: list) -> None:
    """Call a per-step returns function and judge it against ``want`` and ``mistakes``."""
    args = [a.copy() for a in _step_arrays(batch)]
    shown = "" if gamma is None else f", gamma={gamma}"
    describe = f"{name}(rewards, terminated, truncated{shown}) on {what}"
    extra = () if gamma is None else (gamma,)
    judge_per_step(fn, (*args, *extra), describe, batch, want, mistakes,
                   f"; rewards={np.asarray(batch.rewards).tolist()}")


def judge_per_step(fn: Callable, args: tuple, describe: str, batch: Batch, want: np.ndarray,
                   mistakes: list, context: str = "") -> None:
    """Call ``fn(*args)``; fail unless it returns ``want`` ``(T,)``, naming a known mistake."""
    got = as_array(call(fn, *args, describe=describe), describe, (len(batch),))
    # Sums of terms of size ~1 computed in float32 carry rounding of about 1e-7 per term, even
    # where the answer itself is small: allow 2e-6 of the answer's scale (named mistakes are
    # off by 1e-3 or more).
    atol = 2e-6 * max(1.0, float(np.abs(want).max(initial=0.0)))
    if close(got, want, atol=atol):
        return
    hint = diagnose(got, mistakes)
    fail(f"{describe} [{describe_boundaries(batch)}{context}] is wrong "
         f"{first_mismatch(got, want, atol=atol)}. {hint or ''}", "unnamed")


@register("lab03.reward_to_go")
def check_reward_to_go(reward_to_go: Callable, *, seed: int = 0) -> int:
    """reward_to_go(rewards, terminated, truncated, gamma) -> (T,)."""
    rng = np.random.default_rng(320 + seed)
    cases = [
        (boundary_batch(rng, (1,), "t"), 0.9, "a single terminated step"),
        (boundary_batch(rng, (4, 3), "tc"), 0.0, "gamma = 0"),
        (boundary_batch(rng, (3, 4, 1, 3), "tTtc"), 1.0, "four episodes (undiscounted)"),
        (boundary_batch(rng, (2, 5, 2, 4), "Tttc"), 0.9, "four episodes"),
    ]
    constant = boundary_batch(rng, (6,), "t")
    constant.rewards = np.ones(6)
    cases.append((constant, 0.5, "constant rewards 1, six steps"))
    for batch, gamma, what in cases:
        want, mistakes = oracle("lab03.reward_to_go", batch, gamma)
        run_returns(reward_to_go, "reward_to_go", batch, gamma, what, want, mistakes)
    return len(cases)


@register("lab03.total_return")
def check_total_return(total_return: Callable, *, seed: int = 0) -> int:
    """total_return(rewards, terminated, truncated) -> (T,)."""
    rng = np.random.default_rng(330 + seed)
    cases = [
        (boundary_batch(rng, (1,), "t"), "a single terminated step"),
        (boundary_batch(rng, (3, 4, 1, 3), "tTtc"), "four episodes"),
        (boundary_batch(rng, (5, 2, 3), "Ttt"), "three episodes"),
    ]
    for batch, what in cases:
        want, mistakes = oracle("lab03.total_return", batch)
        run_returns(total_return, "total_return", batch, None, what, want, mistakes)
    return len(cases)


# ---------------------------------------------------------------------------------------------
# (c) pg_loss
# ---------------------------------------------------------------------------------------------


@register("lab03.pg_loss")
def check_pg_loss(pg_loss: Callable, *, seed: int = 0) -> int:
    """pg_loss(logp, advantages, n_episodes) -> 0-d tensor, gradient -A/N with respect to logp."""
    import torch

    rng = np.random.default_rng(340 + seed)
    cases = 0
    for T, n_episodes in ((7, 3), (1, 1), (12, 4)):
        logp = torch.tensor(-rng.uniform(0.1, 2.0, size=T))
        advantages = torch.tensor(rng.normal(size=T))
        describe = f"pg_loss(logp ({T},), advantages ({T},), n_episodes={n_episodes})"
        out = call(pg_loss, logp.clone(), advantages.clone(), n_episodes, describe=describe)
        if not is_torch(out):
            fail(f"{describe} returned a {type(out).__name__}; return a 0-d torch tensor, so "
                 "that loss.backward() can reach the policy")
        if out.numel() != 1:
            fail(f"{describe} returned shape {tuple(out.shape)}; the loss is one number")
        got = float(out.detach().reshape(()))
        total = float((logp * advantages).sum())
        want = -total / n_episodes
        if not math.isclose(got, want, rel_tol=1e-6, abs_tol=1e-9):
            hint = diagnose(np.array(got), [
                (np.array(total / n_episodes), "It has the wrong sign: optimizers minimize, so "
                                               "the loss is minus the objective's surrogate"),
                (np.array(-total / T), f"It is the mean over all T = {T} steps: the estimator "
                                       "sums over the steps of each episode, so divide the sum "
                                       f"by n_episodes = {n_episodes}"),
                (np.array(-total), f"It is not divided by n_episodes = {n_episodes}"),
                (np.array(total / T), "It has the wrong sign, and divides by T instead of "
                                      "n_episodes"),
            ], atol=1e-9, rtol=1e-6)
            fail(f"{describe} is {got:.6g}; expected -(1/N) sum_t logp[t] advantages[t] = "
                 f"{want:.6g}. {hint or ''}")
        grads = gradient(pg_loss, [logp, advantages], "sum", (), describe=describe,
                         extra_args=(n_episodes,))
        if grads[0] is None:
            fail(f"{describe} has no gradient path to logp: build it from logp with torch "
                 "operations (no .item(), numpy or .detach() on logp)")
        g_logp = np.asarray(grads[0].detach(), dtype=np.float64)
        want_grad = -advantages.numpy() / n_episodes
        if not close(g_logp, want_grad):
            fail(f"{describe}: d loss / d logp should be -advantages / n_episodes, "
                 f"{first_mismatch(g_logp, want_grad)}")
        if grads[1] is not None and np.abs(np.asarray(grads[1].detach())).max() > 0:
            fail(f"{describe}: gradients flow into `advantages` (d loss / d advantages = "
                 f"{np.asarray(grads[1].detach()).round(4).tolist()}). The advantages are fixed "
                 "weights: use advantages.detach(), or a value network would be trained by the "
                 "policy's loss")
        cases += 1
    return cases


# ---------------------------------------------------------------------------------------------
# (d) baselines
# ---------------------------------------------------------------------------------------------




def run_baseline(fn: Callable, name: str, batch: Batch, returns: np.ndarray, extra: tuple,
                 key: np.ndarray, key_name: str) -> np.ndarray:
    """Call a baseline function and read its per-step answer."""
    shown = "".join(", " + str(e) for e in extra)
    describe = f"{name}(batch of {len(batch)} steps, returns{shown})"
    got = as_array(call(fn, batch, returns.copy(), *extra, describe=describe), describe,
                 (len(batch),))
    # A baseline may depend on what it is fitted to, never on the action taken at the step.
    for k in np.unique(key):
        same = np.flatnonzero(key == k)
        if len(same) > 1 and not np.allclose(got[same], got[same[0]], atol=1e-9):
            i = same[~np.isclose(got[same], got[same[0]], atol=1e-9)][0]
            j = same[0]
            action_note = (" They took different actions: a baseline that depends on the action "
                           "biases the gradient" if batch.actions[i] != batch.actions[j] else "")
            fail(f"{describe} gives {got[j]:.4g} at step {j} and {got[i]:.4g} at step {i}, which "
                 f"share {key_name} = {k}; b must take one value per {key_name}.{action_note}. "
                 f"Average the returns of every step with that {key_name}",
                 f"not_one_value_per_{key_name}")
    pair = key * 10 + np.asarray(batch.actions)
    want, pair_means = oracle("lab03.group_means", key, pair, returns)
    if not close(got, want):
        hint = diagnose(got, [
            (np.full(len(batch), returns.mean()), f"It is one constant, the mean of all returns: "
                                                  f"average per {key_name}"),
            (pair_means, f"It averages per ({key_name}, action) pair: the "
                         "baseline must not depend on the action"),
        ])
        fail(f"{describe}: entry t should be the mean of returns over the steps with the same "
             f"{key_name}, {first_mismatch(got, want)}. {hint or ''}", "unnamed")
    return got


def unbiased_with_baseline(fn: Callable, name: str, extra: tuple, seed: int) -> None:
    """The tiny MDP: reward-to-go minus the student's baseline is within Z_TOL SE of exact."""
    rng = np.random.default_rng(seed)
    mdp = tiny_mdp()
    logits = rng.normal(scale=0.5, size=(mdp.n_states, mdp.n_actions))
    n_episodes = 4000
    batch = sample_episodes(mdp, logits, n_episodes, rng)
    # Weighted by the student's baseline, the estimate can't be recorded in advance: without
    # the hidden checks the unbiasedness test is left to the grader.
    rtg = oracle("lab03.reward_to_go_fast", batch, 1.0, live_only=True)
    if rtg is None:
        return
    shown = "".join(", " + str(e) for e in extra)
    describe = f"{name}(batch of {n_episodes} tiny-MDP episodes, reward-to-go{shown})"
    b = as_array(call(fn, batch, rtg.copy(), *extra, describe=describe), describe, (len(batch),))
    terms = oracle("lab03.pg_terms", logits, batch, rtg - b, live_only=True)
    got = terms.mean(axis=0).reshape(logits.shape)
    se = terms.std(axis=0).reshape(logits.shape) / math.sqrt(n_episodes)
    _, exact = exact_policy_gradient(mdp, logits)
    bad = np.abs(got - exact) > Z_TOL * se + 1e-9
    if bad.any():
        index = tuple(np.argwhere(bad)[0])
        fail(f"with reward-to-go minus your {name} as weights, the policy-gradient estimate on "
             f"{n_episodes} episodes of the tiny MDP is {got[index]:.4f} at {index}, but the "
             f"exact gradient is {exact[index]:.4f} (SE {se[index]:.4f}, tolerance {Z_TOL:g} SE): "
             "the baseline biases the gradient. It must not depend on the action")




@register("lab03.time_baseline")
def check_time_baseline(time_baseline: Callable, *, seed: int = 0) -> int:
    """time_baseline(batch, returns) -> (T,)."""
    rng = np.random.default_rng(350 + seed)
    batch = boundary_batch(rng, (3, 4, 1, 5, 4), "tTttc")
    returns = rng.normal(size=len(batch))
    run_baseline(time_baseline, "time_baseline", batch, returns, (), np.asarray(batch.timesteps),
                 "timesteps")
    unbiased_with_baseline(time_baseline, "time_baseline", (), 351 + seed)
    return 2


@register("lab03.state_baseline")
def check_state_baseline(state_baseline: Callable, *, seed: int = 0) -> int:
    """state_baseline(batch, returns, n_states) -> (T,)."""
    rng = np.random.default_rng(360 + seed)
    batch = boundary_batch(rng, (3, 4, 1, 5, 4), "tTttc")
    returns = rng.normal(size=len(batch))
    run_baseline(state_baseline, "state_baseline", batch, returns, (4,), np.asarray(batch.obs),
                 "state")
    # States that never appear must not break it (n_states larger than what was visited).
    run_baseline(state_baseline, "state_baseline", batch, returns, (9,), np.asarray(batch.obs),
                 "state")
    unbiased_with_baseline(state_baseline, "state_baseline", (4,), 361 + seed)
    return 3


def score_rows(rng: np.random.Generator, n: int, d: int, zero: tuple[int, ...] = (),
               scale: float = 1.0) -> np.ndarray:
    """``(n, d)`` per-episode scores of mixed signs; the columns in ``zero`` are never visited."""
    scores = np.round(rng.normal(scale=scale, size=(n, d)), 3) if scale == 1.0 \
        else rng.normal(scale=scale, size=(n, d))
    scores[:, list(zero)] = 0.0
    return scores


def run_optimal_baseline(fn: Callable, scores: np.ndarray, returns: np.ndarray, shown: str,
                         rtol: float = 1e-6) -> np.ndarray:
    """Call ``optimal_baseline``, read its ``(d,)`` answer and judge it."""
    n, d = scores.shape
    describe = f"optimal_baseline(scores of shape {scores.shape}, returns{shown})"
    unvisited = np.flatnonzero(~(scores != 0).any(axis=0))
    got = as_array(call(fn, scores.copy(), returns.copy(), describe=describe), describe, (d,),
                   hints={(n,): "one value per episode: b* has one value per parameter, a sum "
                                "over the episodes (axis 0) for each column"},
                   finite_hint=(f"coordinates {unvisited.tolist()} have a zero score in every "
                                "episode, so sum_i S_ik^2 = 0 and the ratio is 0/0: return 0 "
                                "there" if len(unvisited) else ""))
    want, mistakes = oracle("lab03.optimal_baseline", scores, returns)
    judge(got, want, describe, mistakes, "b*_k = sum_i S_ik^2 R_i / sum_i S_ik^2, and 0 where "
          "sum_i S_ik^2 = 0", rtol=rtol)
    return got


def second_moments(scores: np.ndarray, returns: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(d,)``: ``sum_i (R_i - b_k)^2 S_ik^2``, what b* minimizes coordinate by coordinate."""
    return (((returns[:, None] - b[None, :]) * scores) ** 2).sum(axis=0)


@register("lab03.optimal_baseline")
def check_optimal_baseline(optimal_baseline: Callable, *, seed: int = 0) -> int:
    """optimal_baseline(scores (N, d), returns (N,)) -> (d,)."""
    rng = np.random.default_rng(365 + seed)
    scores = score_rows(rng, 7, 5, zero=(3,))
    returns = np.round(rng.normal(loc=5.0, scale=3.0, size=7), 3)
    got = run_optimal_baseline(optimal_baseline, scores, returns, "")
    # Whatever the definition, b* can't lose to the batch's mean return, coordinate by
    # coordinate, on the quantity it minimizes.
    mean = np.full(scores.shape[1], returns.mean())
    worse = second_moments(scores, returns, got) > second_moments(scores, returns, mean) + 1e-9
    if worse.any():
        k = int(np.flatnonzero(worse)[0])
        fail(f"optimal_baseline: in coordinate {k}, sum_i (R_i - b_k)^2 S_ik^2 is larger with "
             f"your b_k = {got[k]:.4g} than with the mean return {mean[k]:.4g}; b* minimizes it",
             "does_not_minimize_the_second_moment")
    unbiased_optimal_baseline(optimal_baseline, 366 + seed)
    return 2


def unbiased_optimal_baseline(fn: Callable, seed: int) -> None:
    """The tiny MDP: R(tau) minus the student's b*, fitted on the same batch, is within Z_TOL
    standard errors of the exact gradient (b* from the batch itself biases it by O(1/N) only)."""
    rng = np.random.default_rng(seed)
    mdp = tiny_mdp()
    logits = rng.normal(scale=0.5, size=(mdp.n_states, mdp.n_actions))
    n_episodes = 4000
    batch = sample_episodes(mdp, logits, n_episodes, rng)
    scores = oracle("lab03.pg_terms", logits, batch, np.ones(len(batch)), live_only=True)
    if scores is None:
        return
    returns = np.asarray(batch.episode_returns, dtype=np.float64)      # every episode ends
    describe = f"optimal_baseline(scores of {n_episodes} tiny-MDP episodes, their returns)"
    b = as_array(call(fn, scores.copy(), returns.copy(), describe=describe), describe,
                 (scores.shape[1],))
    terms = (returns[:, None] - b[None, :]) * scores
    got = terms.mean(axis=0).reshape(logits.shape)
    se = terms.std(axis=0).reshape(logits.shape) / math.sqrt(n_episodes)
    _, exact = exact_policy_gradient(mdp, logits)
    bad = np.abs(got - exact) > Z_TOL * se + 1e-9
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        fail(f"{describe}: with R(tau) minus your b* as weights, the estimate is "
             f"{got[index]:.4f} at {index}, but the exact gradient is {exact[index]:.4f} (SE "
             f"{se[index]:.4f}, tolerance {Z_TOL:g} SE): b* must be one constant per parameter, "
             "the same for every episode", "biases_the_gradient")


# ---------------------------------------------------------------------------------------------
# (e) td_residuals, kstep_advantages, gae
# ---------------------------------------------------------------------------------------------


def value_batch(rng: np.random.Generator, lengths=(3, 4, 1, 3), kinds="tTtc") -> tuple:
    """A boundary batch with values and next values. Next values are non-zero at every
    episode end, terminations included: a network's output for a terminal observation is not
    0, so only the code can make it count as 0."""
    batch = boundary_batch(rng, lengths, kinds)
    values = np.round(rng.normal(size=len(batch)), 3)
    next_values = np.round(rng.normal(size=len(batch)), 3)
    # Inside an episode s_{t+1} is the next step's observation, so V agrees there.
    inside = ~batch.ends
    next_values[:-1][inside[:-1]] = values[1:][inside[:-1]]
    return batch, values, next_values












def run_advantage(fn: Callable, name: str, batch: Batch, values, next_values, extra: tuple,
                  shown: str, want: np.ndarray, mistakes: list) -> None:
    """Call an advantage function and judge it against ``want`` and ``mistakes``."""
    rewards, terminated, truncated = _step_arrays(batch)
    if name == "td_residuals":
        args = (rewards.copy(), values.copy(), next_values.copy(), terminated.copy())
        signature = "rewards, values, next_values, terminated"
    else:
        args = (rewards.copy(), values.copy(), next_values.copy(), terminated.copy(),
                truncated.copy())
        signature = "rewards, values, next_values, terminated, truncated"
    judge_per_step(fn, (*args, *extra), f"{name}({signature}, {shown})", batch, want, mistakes)


@register("lab03.td_residuals")
def check_td_residuals(td_residuals: Callable, *, seed: int = 0) -> int:
    """td_residuals(rewards, values, next_values, terminated, gamma) -> (T,)."""
    rng = np.random.default_rng(370 + seed)
    cases = 0
    for gamma, lengths, kinds in ((0.9, (3, 4, 1, 3), "tTtc"), (0.0, (2, 2), "tc"),
                                  (1.0, (1, 5), "Tt")):
        batch, values, next_values = value_batch(rng, lengths, kinds)
        want, mistakes = oracle("lab03.td_residuals", batch, values, next_values, gamma)
        run_advantage(td_residuals, "td_residuals", batch, values, next_values, (gamma,),
                      f"gamma={gamma}", want, mistakes)
        cases += 1
    return cases


@register("lab03.gae")
def check_gae(gae: Callable, *, seed: int = 0) -> int:
    """gae(rewards, values, next_values, terminated, truncated, gamma, lam) -> (T,)."""
    rng = np.random.default_rng(380 + seed)
    cases = 0
    for gamma, lam, lengths, kinds in ((0.9, 0.8, (3, 4, 1, 3), "tTtc"),
                                       (0.99, 0.95, (5, 2, 4), "Ttc"),
                                       (0.9, 0.0, (3, 3), "tT"),
                                       (0.95, 1.0, (4, 1, 3), "ttt"),
                                       (0.8, 0.5, (1,), "c")):
        batch, values, next_values = value_batch(rng, lengths, kinds)
        want, mistakes = oracle("lab03.gae", batch, values, next_values, gamma, lam)
        shown = f"gamma={gamma}, lam={lam}"
        run_advantage(gae, "gae", batch, values, next_values, (gamma, lam), shown, want,
                      mistakes)
        cases += 1
    return cases


@register("lab03.kstep_advantages")
def check_kstep_advantages(kstep_advantages: Callable, *, seed: int = 0) -> int:
    """kstep_advantages(rewards, values, next_values, terminated, truncated, gamma, k) -> (T,)."""
    rng = np.random.default_rng(390 + seed)
    cases = 0
    for gamma, k, lengths, kinds in ((0.9, 2, (3, 4, 1, 3), "tTtc"), (0.99, 5, (7, 3, 6), "tTc"),
                                     (0.9, 1, (3, 2), "Tt"), (0.8, 20, (4, 3), "tc")):
        batch, values, next_values = value_batch(rng, lengths, kinds)
        want, mistakes = oracle("lab03.kstep_advantages", batch, values, next_values, gamma, k)
        shown = f"gamma={gamma}, k={k}"
        run_advantage(kstep_advantages, "kstep_advantages", batch, values, next_values,
                      (gamma, k), shown, want, mistakes)
        cases += 1
    return cases


# ---------------------------------------------------------------------------------------------
# (f) collect_batch
# ---------------------------------------------------------------------------------------------


_BATCH_FIELDS = ("obs", "actions", "rewards", "terminated", "truncated", "next_obs", "timesteps",
                 "episode_returns")


def run_collect_batch(collect_batch: Callable, env_id: str, env_kwargs: dict, policy: HashPolicy,
                      n_steps: int, seed: int) -> int:
    """Call ``collect_batch`` on a recording env, then replay the env step by step."""
    import gymnasium as gym

    env = RecordSeeds(env_id, env_kwargs)
    shown = ", ".join(f"{k}={v}" for k, v in env_kwargs.items())
    describe = (f"collect_batch(gym.make({env_id!r}{', ' + shown if shown else ''}), policy, "
                f"n_steps={n_steps}, seed={seed})")
    batch = call(collect_batch, env, policy, n_steps, seed, describe=describe)
    env.close()
    missing = [f for f in _BATCH_FIELDS if not hasattr(batch, f)]
    if missing:
        fail(f"{describe} returned a {type(batch).__name__} without {missing}; return a Batch")
    obs_shape = gym.make(env_id, **env_kwargs).observation_space.shape
    fields = {}
    for name in _BATCH_FIELDS:
        value = getattr(batch, name)
        if is_torch(value):
            value = value.detach().numpy()
        fields[name] = np.asarray(value)
    for name, shape in (("obs", (n_steps, *obs_shape)), ("next_obs", (n_steps, *obs_shape)),
                        ("rewards", (n_steps,)), ("terminated", (n_steps,)),
                        ("truncated", (n_steps,)), ("timesteps", (n_steps,))):
        if fields[name].shape != shape:
            fail(f"{describe}: batch.{name} has shape {fields[name].shape}; expected {shape}")
    if len(fields["actions"]) != n_steps:
        fail(f"{describe}: batch.actions has {len(fields['actions'])} entries for {n_steps} steps")
    if policy.n_calls != n_steps:
        fail(f"{describe} called policy.act {policy.n_calls} times for {n_steps} steps; call it "
             "once per step, on the observation the step starts from")
    seeds = env.reset_seeds
    if not seeds or seeds[0] != seed:
        fail(f"{describe}: the first reset had seed {seeds[0] if seeds else 'none'}; start with "
             f"env.reset(seed={seed})")
    if any(s is not None for s in seeds[1:]):
        fail(f"{describe} reset with seeds {seeds}: seed only the first reset; reseeding every "
             "episode with the same seed replays the same episode over and over")

    replay = gym.make(env_id, **env_kwargs)
    try:
        obs, _ = replay.reset(seed=seed)
        t, episode_return, returns = 0, 0.0, []
        for i in range(n_steps):
            where = f"{describe}, step {i}"
            if not np.allclose(fields["obs"][i], obs, atol=1e-6):
                after = i > 0 and (fields["terminated"][i - 1] or fields["truncated"][i - 1])
                fail(f"{where}: batch.obs[{i}] is not the observation the env was in"
                     + (": after an episode ends, the next step starts from the observation "
                        "env.reset() returns" if after else ""))
            action = policy.action(obs)
            if not np.allclose(np.asarray(fields["actions"][i], dtype=np.float64),
                               np.asarray(action, dtype=np.float64)):
                fail(f"{where}: batch.actions[{i}] is {fields['actions'][i]}, but policy.act(obs) "
                     f"returned {action}")
            next_obs, reward, terminated, truncated, _ = replay.step(action)
            episode_return += float(reward)
            cut = i == n_steps - 1 and not (terminated or truncated)
            if not math.isclose(float(fields["rewards"][i]), float(reward), abs_tol=1e-9):
                fail(f"{where}: batch.rewards[{i}] is {fields['rewards'][i]}, the env gave "
                     f"{reward}")
            if bool(fields["terminated"][i]) != bool(terminated):
                fail(f"{where}: batch.terminated[{i}] is {bool(fields['terminated'][i])}, but the "
                     f"env returned terminated={terminated} (truncated={truncated}): keep the two "
                     "flags apart, as step returns them", "terminated_is_not_the_envs")
            # A step that terminated may keep the env's truncated flag (both True when the
            # time limit ends on a fall) or drop it, as lab 01's rollout does: it ends either way.
            expect_truncated = bool(truncated or cut)
            if terminated and truncated and not fields["truncated"][i]:
                expect_truncated = False
            if bool(fields["truncated"][i]) != expect_truncated:
                if cut:
                    fail(f"{where}: the batch ends here in the middle of an episode, so "
                         f"batch.truncated[{i}] must be True: the last step of a batch must end "
                         "an episode")
                fail(f"{where}: batch.truncated[{i}] is {bool(fields['truncated'][i])}, but the "
                     f"env returned truncated={truncated} (terminated={terminated}): keep the "
                     "two flags apart, as step returns them", "truncated_is_not_the_envs")
            if not np.allclose(fields["next_obs"][i], next_obs, atol=1e-6):
                ended = terminated or truncated
                fail(f"{where}: batch.next_obs[{i}] is not the observation env.step returned"
                     + (": at the end of an episode record the final observation, before "
                        "env.reset() replaces it" if ended else ""))
            if int(fields["timesteps"][i]) != t:
                fail(f"{where}: batch.timesteps[{i}] is {int(fields['timesteps'][i])}, expected "
                     f"{t}: it counts the steps of the current episode and restarts at 0 with "
                     "each new one")
            if terminated or truncated:
                returns.append(episode_return)
                obs, _ = replay.reset()
                t, episode_return = 0, 0.0
            else:
                obs, t = next_obs, t + 1
    finally:
        replay.close()
    got_returns = np.asarray(fields["episode_returns"], dtype=np.float64).ravel()
    if got_returns.shape != (len(returns),) or not np.allclose(got_returns, returns):
        fail(f"{describe}: batch.episode_returns is {np.round(got_returns, 3).tolist()}; expected "
             f"the undiscounted return of each episode that ended, {np.round(returns, 3).tolist()}"
             " (an episode cut off by the end of the batch is left out)")
    return len(returns)


@register("lab03.collect_batch")
def check_collect_batch(collect_batch: Callable, *, seed: int = 0) -> int:
    """collect_batch(env, policy, n_steps, seed) -> Batch."""
    # A short time limit gives both truncations and terminations; 97 steps cut an episode.
    run_collect_batch(collect_batch, "CartPole-v1", {"max_episode_steps": 20},
                      HashPolicy(n_actions=2), 97, 40 + seed)
    # A batch of one step: the episode goes on, so the batch cuts it there.
    run_collect_batch(collect_batch, "CartPole-v1", {"max_episode_steps": 10},
                      HashPolicy(n_actions=2), 1, 41 + seed)
    run_episode_edge_cases(collect_batch, 42 + seed, 7, 4 + seed % 3)
    return 5


def run_episode_edge_cases(collect_batch: Callable, seed: int, extra_steps: int,
                           first_step_batch: int) -> None:
    """Episodes that end where a batch is easy to get wrong, from ``reset(seed=seed)``."""
    # The pole falls on the batch's very last step: terminated there, and not also cut.
    fall = steps_to_fall(HashPolicy(n_actions=2), seed)
    run_collect_batch(collect_batch, "CartPole-v1", {}, HashPolicy(n_actions=2), fall, seed)
    # The pole falls on the step the time limit ends: the env says terminated and truncated
    # at once (either truncated flag is accepted there); then a new episode starts.
    run_collect_batch(collect_batch, "CartPole-v1", {"max_episode_steps": fall},
                      HashPolicy(n_actions=2), fall + extra_steps, seed)
    # A hole left of the start, where the policy steps: every episode ends on its first step.
    run_collect_batch(collect_batch, "FrozenLake-v1", {"desc": ["HS", "FG"], "is_slippery": False},
                      HashPolicy(n_actions=4), first_step_batch, seed + 1)


def steps_to_fall(policy: HashPolicy, seed: int) -> int:
    """How many steps the first CartPole episode from ``reset(seed=seed)`` lasts under
    ``policy`` (a deterministic one), with no time limit in the way."""
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    try:
        obs, _ = env.reset(seed=seed)
        for t in range(1, 501):
            obs, _, terminated, truncated, _ = env.step(policy.action(obs))
            if terminated or truncated:
                return t
    finally:
        env.close()
    return 500


# ---------------------------------------------------------------------------------------------
# (g) vpg
# ---------------------------------------------------------------------------------------------


# vpg is built from the notebook's parts; the check watches what it passes them (Spied) and
# replays its first iteration against the definitions, before it looks at the returns.
VPG_PARTS = ("collect_batch", "gae", "pg_loss", "fit_value")


def _argument(record: dict, name: str, position: int):
    """A watched call's argument by the lab's parameter name, or by position when the
    student renamed the parameters."""
    arguments = record["arguments"]
    if name in arguments:
        return arguments[name]
    values = list(arguments.values())
    return values[position] if position < len(values) else None


def _values_of(net, obs: np.ndarray, describe: str) -> np.ndarray:
    """``net(obs)`` as a flat float64 array (``net``: a snapshot of the student's value net)."""
    import torch

    x = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(obs.shape[0], -1))
    out = call(net.forward, x, describe=describe)
    return np.asarray(out.detach() if is_torch(out) else out, dtype=np.float64).reshape(-1)


def check_vpg_iteration(answer: dict, describe: str, steps_per_batch: int, gamma: float,
                        lam: float, pi_lr: float = 1e-2, partial: bool = False) -> None:
    """Replay the first iteration of a student's ``vpg`` from what it passed its parts.

    The batch ``collect_batch`` returned must reach ``gae`` as it is (rewards, ``terminated``
    and ``truncated`` kept apart), with vpg's gamma and lambda; ``values`` and
    ``next_values`` must be the value network's outputs on ``obs`` and ``next_obs`` (the
    network as ``fit_value`` received it, or as it left it, for a loop that fits first);
    ``fit_value`` must regress on returns, not on the advantages; ``pg_loss`` must weigh the
    scores with GAE's advantages (as they are, or standardized) over the batch's episodes; and
    the policy the second batch is collected with must be one Adam step of ``pi_lr`` from the
    first's. With ``partial`` (vpg raised) only what was reached is replayed.
    """
    calls = answer.get("calls") if isinstance(answer, dict) else None
    counts = answer.get("counts") if isinstance(answer, dict) else None
    if not isinstance(calls, list) or not isinstance(counts, dict) or not all(
            isinstance(r, dict) and isinstance(r.get("arguments"), dict)
            and isinstance(r.get("after"), dict) and "result" in r for r in calls):
        fail(f"{describe}: the record of what vpg passed its parts came back malformed; run the "
             "notebook from the top in a fresh kernel, and don't redefine rlcourse's helpers")
    missing = [name for name in VPG_PARTS if not counts.get(name)]
    if missing and partial and ("collect_batch" in missing or "gae" in missing):
        return
    if missing and not partial:
        fail(f"{describe} never called {', '.join(missing)}. Build vpg from this notebook's "
             f"{', '.join(VPG_PARTS)}: the check watches what vpg passes them and replays its "
             "first iteration", mistake="loop_skips_a_part")
    first = {}
    for record in calls:
        first.setdefault(record.get("name"), record)
    if any(name not in first for name in VPG_PARTS) and not partial:
        fail(f"{describe}: the record of what vpg passed its parts came back malformed")
    if first["collect_batch"].get("raised"):
        return
    batch = first["collect_batch"]["result"]
    if not isinstance(batch, Batch):
        fail(f"{describe}: collect_batch returned a {type(batch).__name__}; it returns a Batch")
    T = len(batch)
    where = f"{describe}, first iteration: gae(...)"
    gae_call = first["gae"]
    rewards = as_array(_argument(gae_call, "rewards", 0), where, (T,), "rewards")
    if not close(rewards, batch.rewards):
        fail(f"{where} got rewards that are not the batch's: pass batch.rewards")
    got_terminated = as_array(_argument(gae_call, "terminated", 3), where, (T,),
                              "terminated", dtype=bool)
    got_truncated = as_array(_argument(gae_call, "truncated", 4), where, (T,), "truncated",
                             dtype=bool)
    terminated = np.asarray(batch.terminated, dtype=bool)
    truncated = np.asarray(batch.truncated, dtype=bool)
    if not np.array_equal(got_terminated, terminated):
        if np.array_equal(got_terminated, terminated | truncated) and truncated.any():
            fail(f"{where} treats truncation as termination: it was passed terminated | "
                 "truncated. A time limit or the end of the batch is not a terminal state: pass "
                 "batch.terminated, and batch.truncated apart, so that GAE bootstraps there",
                 mistake="loop_truncation_as_termination")
        if not got_terminated.any() and terminated.any():
            fail(f"{where} bootstraps through terminations: the terminated it was passed is "
                 f"False everywhere, but {int(terminated.sum())} steps of the batch entered a "
                 "terminal state. Pass batch.terminated, so that V(s_t+1) is dropped where an "
                 "episode really ended", mistake="loop_bootstraps_through_terminations")
        fail(f"{where} was passed a terminated that differs from the batch's at step "
             f"{int(np.flatnonzero(got_terminated != terminated)[0])}: pass batch.terminated")
    if not np.array_equal(got_truncated, truncated):
        fail(f"{where} was passed a truncated that differs from the batch's at step "
             f"{int(np.flatnonzero(got_truncated != truncated)[0])}: pass batch.truncated")
    for name, position, want in (("gamma", 5, gamma), ("lam", 6, lam)):
        got = _argument(gae_call, name, position)
        if not isinstance(got, (int, float, np.floating)) or not math.isclose(got, want):
            ignored = " It ignores gamma: the advantages must be discounted." \
                if name == "gamma" and got == 1 else ""
            fail(f"{where} was passed {name}={got!r}, but vpg was called with {name}={want}: "
                 f"pass vpg's own {name} on.{ignored}",
                 mistake="loop_ignores_gamma" if ignored else f"loop_wrong_{name}")
    values = as_array(_argument(gae_call, "values", 1), where, (T,), "values")
    next_values = as_array(_argument(gae_call, "next_values", 2), where, (T,), "next_values")
    if "fit_value" not in first or gae_call.get("raised"):
        return  # vpg stopped before it fit the value function: nothing more to replay
    fit = first["fit_value"]
    nets = [net for net in (fit["arguments"].get("value"), fit["after"].get("value"))
            if net is not None and not isinstance(net, str)]
    if not nets:
        fail(f"{describe}: fit_value was not given the value network as its first argument, "
             "value")
    net = next((n for n in nets
                if close(values, _values_of(n, batch.obs, describe), atol=1e-5, rtol=1e-4)),
               None)
    if net is None:
        fail(f"{where} was passed values that are not the value network's V(obs): compute "
             "values = value(batch.obs) with the network vpg fits, before the update")
    alive = ~terminated  # after a terminal step V(s_t+1) is unused, and may be anything
    want_next = _values_of(net, batch.next_obs, describe)
    if not close(next_values[alive], want_next[alive], atol=1e-5, rtol=1e-4):
        if close(next_values[alive], values[alive], atol=1e-5, rtol=1e-4):
            fail(f"{where} uses V(s_t) where V(s_t+1) belongs: next_values must be "
                 "value(batch.next_obs), the value of the state each step led to (at the end "
                 "of an episode, its final observation)", mistake="loop_values_for_next_values")
        fail(f"{where} was passed next_values that are not the value network's "
             "V(batch.next_obs): compute next_values = value(batch.next_obs)")
    advantages = np.asarray(gae_call["result"], dtype=np.float64).reshape(-1)
    targets = as_array(_argument(fit, "targets", 3), f"{describe}, first iteration: "
                       "fit_value(...)", (T,), "targets")
    if close(targets, advantages, atol=1e-4, rtol=1e-4) and \
            not close(advantages, advantages + values, atol=1e-4, rtol=1e-4):
        fail(f"{describe} fits the value function to the advantages instead of the returns: "
             "fit_value's targets should be advantages + values (the lambda-returns) or the "
             "rewards-to-go, what V(s) estimates", mistake="loop_fits_value_to_advantages")
    if close(targets, values, atol=1e-6, rtol=1e-6):
        fail(f"{describe} fits the value function to its own predictions (targets = values), "
             "so it never learns: regress on advantages + values, the lambda-returns",
             mistake="loop_fits_value_to_itself")
    check_vpg_policy_step(calls, batch, describe, pi_lr)


def check_vpg_policy_step(calls: list, batch: Batch, describe: str, pi_lr: float) -> None:
    """The first iteration's policy step: what ``pg_loss`` was given (the advantages of the
    ``gae`` call just before it: a loop may refit V and recompute them first), and where the
    step took the policy (the one the second ``collect_batch`` was given)."""
    at = next((i for i, r in enumerate(calls) if r.get("name") == "pg_loss"), None)
    if at is None or calls[at].get("raised"):
        return
    loss_call = calls[at]
    gae_call = next((r for r in reversed(calls[:at]) if r.get("name") == "gae"), None)
    if gae_call is None:
        fail(f"{describe} called pg_loss before gae: the policy step weighs the scores with "
             "the batch's advantages, so compute them first", mistake="loop_pg_before_gae")
    if gae_call.get("raised"):
        return
    T = len(batch)
    advantages = as_array(gae_call["result"], f"{describe}: gae(...)", (T,), "advantages")
    values = as_array(_argument(gae_call, "values", 1), f"{describe}: gae(...)", (T,), "values")
    where = f"{describe}, first iteration: pg_loss(...)"
    weights = as_array(_argument(loss_call, "advantages", 1), where, (T,), "advantages")
    spread = float(advantages.std())
    standardized = (advantages - advantages.mean()) / spread if spread > 0 else advantages
    if not (close(weights, advantages, atol=1e-4, rtol=1e-4)
            or close(weights, standardized, atol=1e-3, rtol=1e-3)):
        if close(weights, advantages + values, atol=1e-4, rtol=1e-4):
            fail(f"{where} weighs the scores with the lambda-returns A_t + V(s_t), the value "
                 "targets, instead of the advantages A_t: the baseline V(s_t) must be "
                 "subtracted. Pass gae's result to pg_loss", mistake="loop_pg_weights_returns")
        fail(f"{where} was passed advantages that are not gae's result on this batch (nor "
             f"gae's result standardized): {first_mismatch(weights, advantages, 1e-4, 1e-4)}. "
             "Pass the advantages gae returned", mistake="loop_pg_wrong_weights")
    n = _argument(loss_call, "n_episodes", 2)
    whole = isinstance(n, (int, np.integer)) and not isinstance(n, bool)
    if not whole or n != batch.n_episodes:
        steps = " (the number of steps)" if whole and n == T else ""
        fail(f"{where} was passed n_episodes={n!r}{steps}, but the batch holds "
             f"{batch.n_episodes} episodes, counting the one cut off at its end: pass "
             "batch.n_episodes, the N of the estimator's 1/N", mistake="loop_pg_wrong_n")
    collects = [r for r in calls if r.get("name") == "collect_batch"]
    if len(collects) < 2:
        return
    before, after = (_argument(r, "policy", 1) for r in collects[:2])
    if any(p is None or isinstance(p, str) for p in (before, after)):
        fail(f"{describe}: collect_batch was not given the policy network as its second "
             "argument, policy")
    check_adam_first_step(before, after, pi_lr, f"{describe}, between the first and the second "
                          "collect_batch", "the policy", mistake="loop_not_one_adam_step")


def run_vpg(vpg: Callable, env_id: str, total_steps: int, steps_per_batch: int, seed: int,
            threshold: float, eval_episodes: int, eval_threshold: float, **kwargs) -> None:
    """Train with the student's ``vpg`` and check its history and its final policy."""
    import gymnasium as gym

    env = gym.make(env_id)
    shown = "".join(f", {k}={v}" for k, v in kwargs.items())
    describe = (f"vpg(gym.make({env_id!r}), total_steps={total_steps}, "
                f"steps_per_batch={steps_per_batch}, seed={seed}{shown}, progress=False)")
    spied = Spied(vpg, (env, total_steps), dict(steps_per_batch=steps_per_batch, seed=seed,
                                                progress=False, **kwargs), VPG_PARTS, limit=2)
    answer = call(in_kernel(spied).run, describe=describe)
    env.close()
    raised = answer.get("raised") if isinstance(answer, dict) else None
    # What vpg passed its parts names a mistake even when a part then raised on it.
    check_vpg_iteration(answer, describe, steps_per_batch, kwargs.get("gamma", 0.99),
                        kwargs.get("lam", 0.95), kwargs.get("pi_lr", 1e-2),
                        partial=raised is not None)
    if raised is not None:
        from rlcourse.bridge import StudentError

        def rethrow():
            raise StudentError(str(raised.get("type", "Error")), str(raised.get("message", "")),
                               str(raised.get("where", "")))
        call(rethrow, describe=describe)
    result = answer["result"]
    history = getattr(result, "history", None)
    if not isinstance(history, dict):
        fail(f"{describe} returned {type(result).__name__}; return a VPGResult whose history is "
             "a dict of lists")
    for key in ("steps", "mean_return", "n_episodes"):
        if key not in history:
            fail(f"{describe}: history has no {key!r}; it should record steps, mean_return, "
                 "n_episodes and value_loss per iteration")
    steps = np.asarray(history["steps"], dtype=np.float64)
    n_iterations = math.ceil(total_steps / steps_per_batch)
    want_steps = steps_per_batch * np.arange(1, n_iterations + 1)
    if steps.shape != want_steps.shape or not np.allclose(steps, want_steps):
        fail(f"{describe}: history['steps'] is {steps[:6].astype(int).tolist()}...; it should "
             f"count environment steps so far, {want_steps[:6].tolist()}..., one entry per "
             f"batch of {steps_per_batch} steps until total_steps is reached")
    returns = np.asarray(history["mean_return"], dtype=np.float64)
    if returns.shape != steps.shape:
        fail(f"{describe}: history['mean_return'] has {returns.shape[0]} entries, history['steps'] "
             f"{steps.shape[0]}")
    final = float(np.nanmean(returns[-2:]))
    if not final >= threshold:
        fail(f"{describe}: the mean return of the last two batches is {final:.1f} (first batch: "
             f"{returns[0]:.1f}); a working VPG reaches {threshold:g} by then. Check the sign of "
             "the update (pg_loss is minimized), that the policy's optimizer steps once per "
             "batch, and the advantages")
    # The returned policy itself must be as good as the history says.
    policy = getattr(result, "policy", None)
    if policy is None:
        fail(f"{describe}: the result has no policy")
    eval_env = gym.make(env_id)
    total = 0.0
    try:
        for episode in range(eval_episodes):
            obs, _ = eval_env.reset(seed=10_000 + seed * 100 + episode)
            done = False
            while not done:
                action = call(policy.act, obs, describe="result.policy.act(obs)")
                obs, reward, terminated, truncated, _ = eval_env.step(action)
                total += float(reward)
                done = terminated or truncated
    finally:
        eval_env.close()
    mean = total / eval_episodes
    if not mean >= eval_threshold:
        fail(f"{describe}: the returned policy scores {mean:.1f} on {eval_episodes} fresh "
             f"episodes, though history says {final:.1f}; return the policy that was trained")


@register("lab03.vpg", uses={"collect_batch": "lab03.collect_batch", "gae": "lab03.gae",
                             "pg_loss": "lab03.pg_loss"})
def check_vpg(vpg: Callable, *, seed: int = 0) -> int:
    """vpg(env, total_steps, steps_per_batch=..., seed=..., progress=False) -> VPGResult."""
    # `python -m tests.calibrate --run visible --seeds 0-19` prints where this run ends: the
    # reference between 116.2 and 274.9 (a random policy scores about 22), a policy step ten
    # times too small between 30.4 and 42.3.
    run_vpg(vpg, "CartPole-v1", 20_000, 2000, seed, threshold=60.0, eval_episodes=3,
            eval_threshold=35.0)
    return 1
