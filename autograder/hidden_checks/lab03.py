"""Hidden checks for lab 03: further cases that students don't see in their notebook.

They reuse the visible checks' oracles (finite differences of the whole log p(tau), the exact
policy gradient, sums written from the definitions, a replay of the env) on settings the
visible checks leave out: larger random MDPs, long episodes that revisit states, batches that
start with a one-step episode, gamma = 1 with truncations, lambda near 1, k equal to the batch,
a continuous-action MuJoCo env, and VPG on InvertedPendulum-v5 with a Gaussian policy.
"""

from __future__ import annotations

import math

import numpy as np

from rlcourse.checks import register
from rlcourse.checks.lab03 import (
    HashPolicy,
    boundary_batch,
    check_pg_loss,
    episode_ranges,
    run_advantage,
    run_baseline,
    run_collect_batch,
    run_episode_edge_cases,
    run_optimal_baseline,
    run_pg_estimate,
    run_returns,
    run_trajectory_score,
    run_vpg,
    score_rows,
    unbiased_optimal_baseline,
    unbiased_with_baseline,
    value_batch,
)
from rlcourse.checks.oracles import oracle_def
from rlcourse.checks.toolkit import close
from rlcourse.mdp import TabularMDP, sample_episodes, softmax_policy
from rlcourse.sampling import Batch

# ---------------------------------------------------------------------------------------------
# Oracles: the definitions, literally, and what known mistakes give. The visible checks ask for
# them by name (rlcourse.checks.oracles); students' notebooks get their recorded answers.
# ---------------------------------------------------------------------------------------------


def score_mistakes(logits, states, actions) -> list[tuple[np.ndarray, str]]:
    """What known mistakes give for the trajectory score, each with the message naming it."""
    pi = softmax_policy(logits)
    n_actions = logits.shape[1]
    per_step = np.eye(n_actions)[actions] - pi[states]
    right = np.zeros_like(logits)
    np.add.at(right, states, per_step)
    buffered = np.zeros_like(logits)
    buffered[states] += per_step          # numpy keeps one write per repeated index
    onehot = np.zeros_like(logits)
    np.add.at(onehot, states, np.eye(n_actions)[actions])
    return [
        (-right, "It has the wrong sign: d log pi(a|s) / d theta[s] = onehot(a) - pi(.|s)"),
        (buffered, "A state visited several times must add the score of every visit: "
                   "`score[states] += per_step` keeps only one of them (numpy buffers repeated "
                   "indices); use np.add.at(score, states, per_step)"),
        (onehot, "It is missing the log-sum-exp term: d log pi(a|s) / d theta[s, b] = "
                 "1[a = b] - pi(b|s), so subtract softmax(theta[s])"),
        (right / len(states), "It is the mean over steps; log p(tau) is a sum over the steps"),
    ]


def per_episode_estimates(logits: np.ndarray, batch: Batch, weights: np.ndarray) -> np.ndarray:
    """``(N, n_states * n_actions)``: ``sum_t w_t grad log pi(a_t|s_t)`` per episode."""
    pi = softmax_policy(logits)
    n_states, n_actions = logits.shape
    per_step = np.zeros((len(batch), n_states, n_actions))
    per_step[np.arange(len(batch)), batch.obs] = \
        (np.eye(n_actions)[batch.actions] - pi[batch.obs]) * weights[:, None]
    starts = np.flatnonzero(np.r_[True, batch.ends[:-1]])
    return np.add.reduceat(per_step.reshape(len(batch), -1), starts, axis=0)


def returns_per_step(batch: Batch) -> np.ndarray:
    """``R(tau)`` of each step's episode, from the definition."""
    out = np.zeros(len(batch))
    for first, last in episode_ranges(batch.ends):
        out[first:last + 1] = batch.rewards[first:last + 1].sum()
    return out


def rtg_definition(batch: Batch, gamma: float) -> np.ndarray:
    """``sum_{t'=t}^{end} gamma^(t'-t) r_t'``, literally."""
    out = np.zeros(len(batch))
    for first, last in episode_ranges(batch.ends):
        for t in range(first, last + 1):
            out[t] = sum(gamma ** (u - t) * batch.rewards[u] for u in range(t, last + 1))
    return out


def rtg_mistakes(batch: Batch, gamma: float) -> list[tuple[np.ndarray, str]]:
    """What known mistakes give for the reward-to-go, each with the message naming it."""
    rewards = np.asarray(batch.rewards)
    T = len(rewards)
    no_reset = np.array([sum(gamma ** (u - t) * rewards[u] for u in range(t, T)) for t in range(T)])
    term_only = rtg_definition(_variant(batch, truncated=np.r_[np.zeros(T - 1, bool), True]),
                               gamma)
    forward = np.zeros(T)
    for first, last in episode_ranges(batch.ends):
        for t in range(first, last + 1):
            forward[t] = sum(gamma ** (t - u) * rewards[u] for u in range(first, t + 1))
    return [
        (no_reset, "It runs past the end of each episode into the next one: restart the sum at "
                   "every step where terminated or truncated is True"),
        (term_only, "Only `terminated` restarts the sum: a truncated step ends its episode too, "
                    "and the next step starts a new one"),
        (forward, "It is reversed: it sums the rewards from the episode's start up to t; the "
                  "reward-to-go sums from t to the episode's end (run the loop backwards)"),
        (gamma * rtg_definition(batch, gamma), "gamma is applied one step off: the reward of "
                                               "step t itself is not discounted, gamma^0 = 1"),
        (returns_per_step(batch), "That is R(tau), the whole episode's return: the reward-to-go "
                                  "leaves out the rewards before t"),
    ]


def group_means(keys: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Entry t: the mean of ``values`` over the steps whose key equals ``keys[t]``."""
    out = np.zeros(len(values))
    for key in np.unique(keys, axis=0):
        mask = np.all(keys.reshape(len(keys), -1) == np.reshape(key, -1), axis=1)
        out[mask] = values[mask].mean()
    return out


def rtg_definition_fast(batch: Batch, gamma: float) -> np.ndarray:
    """The reward-to-go by a backward pass, for large batches (checked against the definition)."""
    out = np.zeros(len(batch))
    running = 0.0
    ends = batch.ends
    for t in range(len(batch) - 1, -1, -1):
        running = batch.rewards[t] + (0.0 if ends[t] else gamma * running)
        out[t] = running
    return out


def deltas_definition(batch, values, next_values, gamma) -> np.ndarray:
    """The TD residuals written as their definition, one step at a time."""
    return np.array([batch.rewards[t] + (0.0 if batch.terminated[t] else gamma * next_values[t])
                     - values[t] for t in range(len(batch))])


def gae_definition(batch, values, next_values, gamma, lam, *, decay: float | None = None,
                   restart: bool = True) -> np.ndarray:
    """``sum_{l=0}^{end-t} (gamma lam)^l delta_{t+l}``, literally.

    ``decay`` replaces ``gamma * lam``, and ``restart=False`` lets the sums run across episode
    ends: the answers of two known mistakes.
    """
    deltas = deltas_definition(batch, values, next_values, gamma)
    weight = gamma * lam if decay is None else decay
    ranges = episode_ranges(batch.ends) if restart else [(0, len(batch) - 1)]
    out = np.zeros(len(batch))
    for first, last in ranges:
        for t in range(first, last + 1):
            out[t] = sum(weight ** (u - t) * deltas[u] for u in range(t, last + 1))
    return out


def kstep_definition(batch, values, next_values, gamma, k) -> np.ndarray:
    """The k-step advantages written as their definition, episode by episode."""
    out = np.zeros(len(batch))
    for first, last in episode_ranges(batch.ends):
        for t in range(first, last + 1):
            u_end = min(t + k - 1, last)
            partial = sum(gamma ** (u - t) * batch.rewards[u] for u in range(t, u_end + 1))
            if not batch.terminated[u_end]:
                partial += gamma ** (u_end - t + 1) * next_values[u_end]
            out[t] = partial - values[t]
    return out


def _variant(batch: Batch, **changes) -> Batch:
    return Batch(**{**batch.portable_args(), **changes})


def advantage_mistakes(batch, values, next_values, gamma, solver) -> list[tuple[np.ndarray, str]]:
    """Answers of the usual boundary mistakes, computed by ``solver(batch, ...)``."""
    T = len(batch)
    never_terminal = _variant(batch, terminated=np.zeros(T, bool), truncated=batch.ends)
    all_terminal = _variant(batch, terminated=batch.ends, truncated=np.zeros(T, bool))
    one_episode = _variant(batch, terminated=np.r_[np.zeros(T - 1, bool), batch.terminated[-1]],
                           truncated=np.r_[np.zeros(T - 1, bool), batch.truncated[-1]])
    term_steps = [int(t) for t in np.flatnonzero(batch.terminated)]
    trunc_steps = [int(t) for t in np.flatnonzero(batch.truncated)]
    return [
        (solver(never_terminal, values, next_values, gamma),
         f"It bootstraps through terminal states (terminated at steps {term_steps}): a terminal "
         "state is worth 0, so drop gamma V(s_t+1) there"),
        (solver(all_terminal, values, next_values, gamma),
         f"It treats truncation as termination (truncated at steps {trunc_steps}): a time limit "
         "or the end of the batch is not a terminal state, so bootstrap with gamma V(s_t+1) there"),
        (solver(one_episode, values, next_values, gamma),
         "It runs across episode boundaries: the next step after terminated or truncated belongs "
         "to another episode, so restart the backward pass there"),
    ]


@oracle_def("lab03.score_mistakes")
def score_mistakes_oracle(logits, states, actions):
    return score_mistakes(logits, states, actions)


@oracle_def("lab03.pg_estimate")
def pg_estimate_oracle(logits, batch, weights):
    """``(want, total)``: the estimate and its sum over episodes (not averaged)."""
    per_episode = per_episode_estimates(logits, batch, weights)
    return (per_episode.mean(axis=0).reshape(logits.shape),
            per_episode.sum(axis=0).reshape(logits.shape))


@oracle_def("lab03.reinforce_weights_and_se")
def reinforce_oracle(logits, batch):
    """``R(tau)`` per step, and the standard errors of the REINFORCE estimate with them."""
    weights = returns_per_step(batch)
    se = per_episode_estimates(logits, batch, weights).std(axis=0).reshape(logits.shape) \
        / math.sqrt(batch.n_episodes)
    return weights, se


@oracle_def("lab03.pg_terms")
def pg_terms_oracle(logits, batch, weights):
    return per_episode_estimates(logits, batch, weights)


@oracle_def("lab03.reward_to_go")
def reward_to_go_oracle(batch, gamma):
    want = rtg_definition(batch, gamma)
    if len(batch) == 6 and np.all(np.asarray(batch.rewards) == 1.0) and batch.ends[-1] \
            and batch.ends.sum() == 1:
        # Closed form for constant rewards: (1 - gamma^(L - t)) / (1 - gamma).
        assert np.allclose(want, (1 - gamma ** (6 - np.arange(6))) / (1 - gamma))
    return want, rtg_mistakes(batch, gamma)


@oracle_def("lab03.reward_to_go_fast")
def reward_to_go_fast_oracle(batch, gamma):
    return rtg_definition_fast(batch, gamma)


@oracle_def("lab03.total_return")
def total_return_oracle(batch):
    T = len(batch)
    mistakes = [
        (rtg_definition(batch, 1.0), "That is the reward-to-go: total_return gives every "
                                     "step of an episode the same R(tau), its whole return"),
        (np.full(T, np.sum(batch.rewards)), "It sums the whole batch: R(tau) is the sum over "
                                            "the step's own episode only"),
        (returns_per_step(_variant(batch, truncated=np.r_[np.zeros(T - 1, bool), True])),
         "Only `terminated` ends an episode in your code: a truncated step ends one too"),
    ]
    return returns_per_step(batch), mistakes


@oracle_def("lab03.group_means")
def group_means_oracle(key, pair, returns):
    return group_means(key, returns), group_means(pair, returns)


def optimal_baseline_mistakes(scores, returns) -> list[tuple[np.ndarray, str]]:
    """What known mistakes give for b*, each with the message naming it."""
    d = scores.shape[1]
    squared = scores**2

    def ratio(weights, denominator=None):
        total = weights.sum(axis=0) if denominator is None else denominator
        return np.divide(weights.T @ returns, total, out=np.zeros(d), where=total != 0)

    visited = squared.sum(axis=0) > 0
    norms = np.broadcast_to(squared.sum(axis=1, keepdims=True), scores.shape)
    return [
        # First: on scores of order 1e-6 it gives exact zeros, which dividing by N only
        # approaches.
        (np.where(squared.sum(axis=0) > 1e-8, ratio(squared), 0.0),
         "It returns 0 for a coordinate whose scores are small but not zero: only a sum "
         "sum_i S_ik^2 that is exactly 0 means no episode visited it. Scale does not matter "
         "to b*, so compare with 0, not with a threshold"),
        (np.full(d, returns.mean()), "It is the mean return, the plain constant baseline: b* "
                                     "weights each episode by its squared score, column by "
                                     "column"),
        (ratio(np.abs(scores)), "It weights the returns by |S_ik|: the weights are the squared "
                                "scores S_ik^2"),
        (ratio(scores), "It weights the returns by S_ik, whose signs cancel: the weights are "
                        "the squared scores S_ik^2"),
        (ratio(squared, np.full(d, float(len(returns)))),
         "It divides by the number of episodes: divide sum_i S_ik^2 R_i by sum_i S_ik^2"),
        (np.where(visited, ratio(norms)[0], 0.0),
         "It is one number for every parameter, weighted by each episode's squared norm "
         "||S_i||^2: b* has its own value for each coordinate k, weighted by S_ik^2"),
        (np.where(visited, ratio(squared), returns.mean()),
         "Where no episode has a score (sum_i S_ik^2 = 0) it returns the mean return: the "
         "contract says 0 there"),
    ]


@oracle_def("lab03.optimal_baseline")
def optimal_baseline_oracle(scores, returns):
    scores, returns = np.asarray(scores, np.float64), np.asarray(returns, np.float64)
    squared = scores**2
    total = squared.sum(axis=0)
    want = np.zeros(squared.shape[1])
    for k in np.flatnonzero(total > 0):                  # the definition, column by column
        want[k] = sum(w * r for w, r in zip(squared[:, k], returns, strict=True)) / total[k]
    mistakes = optimal_baseline_mistakes(scores, returns)
    # A mistake that gives the right answer on these inputs can't be told apart here.
    return want, [(wrong, message) for wrong, message in mistakes if not close(wrong, want)]


@oracle_def("lab03.td_residuals")
def td_residuals_oracle(batch, values, next_values, gamma):
    def solver(b, v, nv, g):
        return deltas_definition(b, v, nv, g)

    mistakes = advantage_mistakes(batch, values, next_values, gamma, solver)[:1] + [
        (deltas_definition(batch, values, next_values, 1.0),
         "gamma is missing: delta_t = r_t + gamma V(s_t+1) - V(s_t)"),
        (np.asarray(batch.rewards) + gamma * values - next_values,
         "values and next_values are swapped: delta_t = r_t + gamma V(s_t+1) - V(s_t)"),
    ]
    return deltas_definition(batch, values, next_values, gamma), mistakes


def with_boundary_mistakes(solver, batch, values, next_values, gamma, extra):
    """``(solver(batch, ...), the usual boundary mistakes followed by ``extra``)``."""
    return (solver(batch, values, next_values, gamma),
            advantage_mistakes(batch, values, next_values, gamma, solver) + extra)


@oracle_def("lab03.gae")
def gae_oracle(batch, values, next_values, gamma, lam):
    def solver(b, v, nv, g):
        return gae_definition(b, v, nv, g, lam)

    want, mistakes = with_boundary_mistakes(solver, batch, values, next_values, gamma, [
        (gae_definition(batch, values, next_values, gamma, lam, restart=False),
         "It runs across episode boundaries: the next step after terminated or truncated "
         "belongs to another episode, so restart the backward pass there"),
        (gae_definition(batch, values, next_values, gamma, lam, decay=lam),
         "Each step decays by lambda instead of gamma * lambda: A_t = delta_t + gamma lam "
         "A_t+1"),
    ])
    # The two ends of lambda, as properties of the oracle itself.
    if lam == 0.0:
        assert close(want, deltas_definition(batch, values, next_values, gamma))
    if lam == 1.0 and not batch.truncated.any():
        assert close(want, rtg_definition(batch, gamma) - values)
    return want, mistakes


@oracle_def("lab03.kstep_advantages")
def kstep_oracle(batch, values, next_values, gamma, k):
    def solver(b, v, nv, g):
        return kstep_definition(b, v, nv, g, k)

    fewer = kstep_definition(batch, values, next_values, gamma, k - 1) if k > 1 else \
        solver(batch, values, next_values, gamma) + 1e9
    want, mistakes = with_boundary_mistakes(solver, batch, values, next_values, gamma, [
        (fewer, f"It sums k - 1 = {k - 1} rewards before bootstrapping; sum k = {k}"),
        (kstep_definition(batch, values, next_values, gamma, k + 1),
         f"It sums k + 1 = {k + 1} rewards before bootstrapping; sum k = {k}"),
    ])
    if k == 1:
        assert close(want, deltas_definition(batch, values, next_values, gamma))
    if k >= len(batch):
        assert close(want, gae_definition(batch, values, next_values, gamma, 1.0))
    return want, mistakes


@register("lab03.trajectory_score", hidden=True)
def hidden_trajectory_score(trajectory_score, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1300 + seed)
    mdp = TabularMDP.random(7, 4, gamma=1.0, seed=100 + seed, n_terminal=1)
    logits = rng.normal(scale=2.0, size=(7, 4))
    batch = sample_episodes(mdp, logits, 2, rng, max_steps=60)
    for first, last in episode_ranges(batch.ends):
        sl = slice(first, last + 1)
        run_trajectory_score(trajectory_score, mdp, logits, batch.obs[sl], batch.actions[sl],
                             batch.next_obs[sl], f"a long sampled episode of {mdp.name}")
    return 2


@register("lab03.tabular_pg_estimate", hidden=True)
def hidden_tabular_pg_estimate(tabular_pg_estimate, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1310 + seed)
    mdp = TabularMDP.random(6, 3, gamma=1.0, seed=200 + seed, n_terminal=2)
    logits = rng.normal(size=(6, 3))
    batch = sample_episodes(mdp, logits, 40, rng, max_steps=8)   # some episodes truncated
    run_pg_estimate(tabular_pg_estimate, mdp, logits, batch, rng.normal(size=len(batch)),
                    "drawn at random, some episodes truncated")
    run_pg_estimate(tabular_pg_estimate, mdp, logits, batch, np.zeros(len(batch)), "all 0")
    return 2


@register("lab03.reward_to_go", hidden=True)
def hidden_reward_to_go(reward_to_go, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1320 + seed)
    cases = [(boundary_batch(rng, (1, 6, 1, 2), "tTTc"), 1.0, "one-step episodes, gamma = 1"),
             (boundary_batch(rng, (9, 7), "Tt"), 0.99, "gamma = 0.99"),
             (boundary_batch(rng, (2, 2, 2, 2, 2), "ttttt"), 0.5, "five terminated episodes")]
    for batch, gamma, what in cases:
        run_returns(reward_to_go, "reward_to_go", batch, gamma, what,
                    rtg_definition(batch, gamma), rtg_mistakes(batch, gamma))
    return len(cases)


@register("lab03.total_return", hidden=True)
def hidden_total_return(total_return, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1330 + seed)
    batch = boundary_batch(rng, (1, 1, 6, 2), "tTtc")
    run_returns(total_return, "total_return", batch, None, "one-step episodes first",
                returns_per_step(batch), [])
    return 1


@register("lab03.pg_loss", hidden=True)
def hidden_pg_loss(pg_loss, *, seed: int = 0) -> int:
    return check_pg_loss(pg_loss, seed=1000 + seed)


@register("lab03.time_baseline", hidden=True)
def hidden_time_baseline(time_baseline, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1350 + seed)
    batch = boundary_batch(rng, (7, 1, 7, 2, 7), "tTTtc")
    returns = rng.normal(scale=10.0, size=len(batch))
    run_baseline(time_baseline, "time_baseline", batch, returns, (), np.asarray(batch.timesteps),
                 "timesteps")
    unbiased_with_baseline(time_baseline, "time_baseline", (), 1351 + seed)
    return 2


@register("lab03.state_baseline", hidden=True)
def hidden_state_baseline(state_baseline, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1360 + seed)
    batch = boundary_batch(rng, (6, 6, 6), "ttT")
    returns = rng.normal(scale=10.0, size=len(batch))
    run_baseline(state_baseline, "state_baseline", batch, returns, (4,), np.asarray(batch.obs),
                 "state")
    unbiased_with_baseline(state_baseline, "state_baseline", (4,), 1361 + seed)
    return 2


@register("lab03.optimal_baseline", hidden=True)
def hidden_optimal_baseline(optimal_baseline, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1365 + seed)
    cases = [
        (score_rows(rng, 1, 4, zero=(2,)), np.array([3.5]), ", one episode"),
        (score_rows(rng, 9, 1), np.round(rng.normal(size=9), 3), ", one parameter"),
        (score_rows(rng, 6, 3, scale=1e-6), np.round(rng.normal(loc=2.0, size=6), 3),
         ", scores of order 1e-6"),
        (score_rows(rng, 8, 4, zero=(0, 3)), np.full(8, -2.5), ", every return -2.5"),
        (score_rows(rng, 10, 6), 1e6 + np.round(rng.normal(size=10), 3),
         ", returns near 1e6"),
    ]
    for scores, returns, shown in cases:
        run_optimal_baseline(optimal_baseline, scores, returns, shown)
    unbiased_optimal_baseline(optimal_baseline, 1366 + seed)
    return len(cases) + 1


@register("lab03.td_residuals", hidden=True)
def hidden_td_residuals(td_residuals, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1370 + seed)
    batch, values, next_values = value_batch(rng, (1, 1, 1, 4), "tTtc")
    want = deltas_definition(batch, values, next_values, 0.97)
    run_advantage(td_residuals, "td_residuals", batch, values, next_values, (0.97,),
                  "gamma=0.97", want, advantage_mistakes(
                      batch, values, next_values, 0.97,
                      lambda b, v, nv, g: deltas_definition(b, v, nv, g))[:1])
    return 1


@register("lab03.gae", hidden=True)
def hidden_gae(gae, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1380 + seed)
    cases = 0
    for gamma, lam, lengths, kinds in ((0.99, 0.97, (1, 8, 1, 6), "tTtc"),
                                       (1.0, 1.0, (5, 5), "Tc"),
                                       (0.5, 0.9, (2, 1, 2, 1), "TTtt")):
        batch, values, next_values = value_batch(rng, lengths, kinds)
        want = gae_definition(batch, values, next_values, gamma, lam)
        mistakes = advantage_mistakes(batch, values, next_values, gamma,
                                      lambda b, v, nv, g, lam=lam: gae_definition(b, v, nv, g, lam))
        run_advantage(gae, "gae", batch, values, next_values, (gamma, lam),
                      f"gamma={gamma}, lam={lam}", want, mistakes)
        cases += 1
    return cases


@register("lab03.kstep_advantages", hidden=True)
def hidden_kstep_advantages(kstep_advantages, *, seed: int = 0) -> int:
    rng = np.random.default_rng(1390 + seed)
    cases = 0
    for gamma, k, lengths, kinds in ((0.97, 3, (1, 8, 1, 6), "tTtc"), (1.0, 16, (10, 6), "Tt")):
        batch, values, next_values = value_batch(rng, lengths, kinds)
        want = kstep_definition(batch, values, next_values, gamma, k)
        mistakes = advantage_mistakes(batch, values, next_values, gamma,
                                      lambda b, v, nv, g, k=k: kstep_definition(b, v, nv, g, k))
        run_advantage(kstep_advantages, "kstep_advantages", batch, values, next_values,
                      (gamma, k), f"gamma={gamma}, k={k}", want, mistakes)
        cases += 1
    return cases


@register("lab03.collect_batch", hidden=True)
def hidden_collect_batch(collect_batch, *, seed: int = 0) -> int:
    # Continuous actions on MuJoCo, and a time limit that ends the batch exactly.
    run_collect_batch(collect_batch, "InvertedPendulum-v5", {"max_episode_steps": 15},
                      HashPolicy(low=-3.0, high=3.0, act_dim=1), 45, 1400 + seed)
    run_collect_batch(collect_batch, "CartPole-v1", {"max_episode_steps": 8},
                      HashPolicy(n_actions=2), 8, 1401 + seed)
    # The visible edge cases on other episodes: a fall on the batch's last step, a fall on
    # the time limit's last step, and episodes that end on their first step.
    run_episode_edge_cases(collect_batch, 1402 + seed, 5, 5 + seed % 2)
    return 5


@register("lab03.vpg", hidden=True)
def hidden_vpg(vpg, *, seed: int = 0) -> int:
    # A Gaussian policy on MuJoCo. `python -m tests.calibrate --run hidden --seeds 0-38`
    # prints where this run ends: the reference between 20.9 and 127.0 (its first batch
    # 7 to 12), a policy step ten times too small between 12.0 and 20.7. The floor of 18 only
    # catches a VPG that does not learn; the replayed policy step catches a slow one.
    run_vpg(vpg, "InvertedPendulum-v5", 16_000, 2000, seed, threshold=18.0, eval_episodes=3,
            eval_threshold=12.0)
    return 1
