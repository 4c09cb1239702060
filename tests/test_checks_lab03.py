"""Lab 03's checks, beyond what tests/test_checks.py tests for every lab: the exact policy
gradient against finite differences and Monte Carlo, batches, and the variance ordering."""

from __future__ import annotations

import re

import numpy as np
import pytest

from rlcourse.checks import run_check
from rlcourse.mdp import (
    TabularMDP,
    exact_policy_gradient,
    policy_values,
    sample_episodes,
    softmax_policy,
    state_visitation,
    tiny_mdp,
)
from rlcourse.reference import lab03_policy_gradients as reference


def test_an_unfinished_exercise_is_told_to_replace_the_stub():
    def gae(rewards, values, next_values, terminated, truncated, gamma, lam):
        raise NotImplementedError()

    verdict = run_check("lab03.gae", gae)
    assert not verdict.passed
    assert "Replace `raise NotImplementedError()` with your code" in verdict.message


def test_a_loss_returned_as_a_float_is_told_to_return_a_tensor():
    def pg_loss(logp, advantages, n_episodes):
        return float(-(logp * advantages).sum() / n_episodes)

    verdict = run_check("lab03.pg_loss", pg_loss)
    assert not verdict.passed and "return a 0-d torch tensor" in verdict.message


# The library's exact policy gradient, which the checks rely on, against independent oracles.


def finite_difference_eta(mdp: TabularMDP, logits: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    grad = np.zeros_like(logits)
    for index in np.ndindex(logits.shape):
        up, down = logits.copy(), logits.copy()
        up[index] += eps
        down[index] -= eps
        grad[index] = (exact_policy_gradient(mdp, up)[0]
                       - exact_policy_gradient(mdp, down)[0]) / (2 * eps)
    return grad


@pytest.mark.parametrize("mdp", [tiny_mdp(), tiny_mdp(0.9),
                                 TabularMDP.random(6, 3, gamma=0.95, seed=4, n_terminal=1),
                                 TabularMDP.random(5, 2, gamma=1.0, seed=2, n_terminal=2)],
                         ids=["tiny", "tiny-0.9", "random-0.95", "random-episodic"])
def test_exact_policy_gradient_matches_finite_differences_of_eta(mdp):
    logits = np.random.default_rng(0).normal(size=(mdp.n_states, mdp.n_actions))
    _, grad = exact_policy_gradient(mdp, logits)
    np.testing.assert_allclose(grad, finite_difference_eta(mdp, logits), atol=1e-6)


def test_eta_and_visitation_match_monte_carlo_on_the_tiny_mdp():
    mdp = tiny_mdp()
    logits = np.array([[0.3, -0.2], [0.1, 0.4], [-0.5, 0.2], [0.0, 0.0]])
    eta, _ = exact_policy_gradient(mdp, logits)
    batch = sample_episodes(mdp, logits, 40_000, np.random.default_rng(0))
    se = batch.episode_returns.std() / np.sqrt(40_000)
    # 4 standard errors (docs/adding-a-lab.md): 0.14 on eta = -4.57; the gap was 1.9 SE.
    assert abs(batch.episode_returns.mean() - eta) < 4 * se
    visits = np.bincount(batch.obs, minlength=4) / 40_000
    np.testing.assert_allclose(visits, state_visitation(mdp, logits), atol=0.05)
    v, q = policy_values(mdp, logits)
    np.testing.assert_allclose(v, (softmax_policy(logits) * q).sum(axis=1), atol=1e-12)


def test_a_policy_that_never_terminates_is_refused_with_gamma_one():
    P = np.zeros((2, 1, 2))
    P[0, 0, 0] = 1.0
    P[1, 0, 1] = 1.0
    mdp = TabularMDP(P, np.ones_like(P), 1.0, np.array([False, True]), np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="never reaches a terminal state at gamma = 1"):
        exact_policy_gradient(mdp, np.zeros((2, 1)))


def test_sampled_batches_end_every_episode_and_restart_timesteps():
    batch = sample_episodes(tiny_mdp(), np.zeros((4, 2)), 50, np.random.default_rng(3),
                            max_steps=4)
    assert batch.n_episodes == 50 and batch.ends[-1]
    starts = np.r_[0, np.flatnonzero(batch.ends[:-1]) + 1]
    assert (batch.timesteps[starts] == 0).all()
    assert (batch.truncated <= (batch.timesteps == 3)).all()
    assert not (batch.terminated & batch.truncated).any()


# The variance study of the notebook (exported with it): the talk's ordering holds batch after
# batch, as a sign test over seeds states it, not on one chosen seed.


def step_wins(W, seeds):
    """For each step of the stack, in how many of the seeds' batches it lowered the variance;
    the variance ratios (to R(tau)) of every batch; and each batch's mean return."""
    ratios, returns = [], []
    for seed in seeds:
        variances, batch = reference.cartpole_variances(W, 150, seed=seed)
        ratios.append(variances / variances[0])
        returns.append(batch.episode_returns.mean())
    ratios = np.array(ratios)
    return (np.diff(ratios, axis=1) < 0).sum(axis=0), ratios, np.array(returns)


@pytest.mark.slow
def test_each_trick_lowers_the_gradient_variance_in_nearly_every_cartpole_batch():
    # The random policy, 20 seeds of the notebook's fast-mode study (150 episodes, V refitted
    # each time). Each step must win at least 16 of 20 batches: a one-sided sign test rejects
    # "no better than a coin" at p = 0.006. Only the step to a fitted V(s) ever lost a batch
    # when this was written (4 of seeds 0-59 with the notebook's 500 fitting steps, among
    # them seed 2), and the medians over the batches must keep the talk's order.
    wins, ratios, _ = step_wins(np.zeros((4, 2)), range(20))
    assert (wins >= 16).all(), dict(zip(reference.ESTIMATORS[1:], wins.tolist(), strict=True))
    medians = np.median(ratios, axis=0)
    assert (np.diff(medians) < 0).all(), medians.round(4)


@pytest.mark.slow
def test_the_good_policy_keeps_the_order_in_every_batch_tried():
    # Its episodes last about 200 steps, so each batch is ten times the work: 3 seeds. V(s)
    # against the discounted b(t) is its closest step (ratios 0.63-0.91 over seeds 0-19).
    wins, ratios, returns = step_wins(reference.GOOD_W, range(3))
    assert (wins == 3).all(), ratios.round(4)
    assert (returns > 100).all(), returns


def test_the_vpg_thresholds_calibration_runs(capsys):
    # The script that prints where the VPG checks' thresholds come from (tests/calibrate.py),
    # on a short budget: one seed, the reference and a catalogued mistake side by side.
    from tests.calibrate import main

    main(["--run", "hidden", "--seeds", "0", "--steps", "4000", "--mutant", "swaps the policy"])
    out = capsys.readouterr().out
    assert "InvertedPendulum-v5, 4000 steps" in out and "threshold is 18" in out
    assert "| 0 | " in out and "swaps the policy's and the value's step sizes: final" in out
    assert "reference: final between" in out


@pytest.mark.parametrize(("field", "value", "says"), [
    ("n_episodes", np.arange(3), "n_episodes=array"),
    ("n_episodes", True, "n_episodes=True"),
    ("n_episodes", "3", "n_episodes='3'"),
    ("n_episodes", 6, "(the number of steps)"),
    ("advantages", "<Tensor>", "advantages"),
    ("advantages", np.full(6, np.nan), "not finite"),
    ("policy", "<CategoricalPolicy>", "not given the policy network"),
])
def test_odd_records_of_the_policy_step_fail_with_a_message(field, value, says):
    # What the kernel sent about vpg's policy step is plain data of any shape: each odd value
    # fails the check with a message, never crashes it.
    from rlcourse.checks import CheckFailure
    from rlcourse.checks.lab03 import check_vpg_policy_step
    from rlcourse.sampling import Batch

    T = 6
    batch = Batch(obs=np.zeros((T, 1)), actions=np.zeros(T, dtype=int), rewards=np.ones(T),
                  terminated=np.array([0, 0, 1, 0, 0, 0], bool),
                  truncated=np.array([0, 0, 0, 0, 0, 1], bool), next_obs=np.zeros((T, 1)),
                  timesteps=np.array([0, 1, 2, 0, 1, 2]), episode_returns=np.array([3.0, 3.0]))
    advantages = np.linspace(-1, 1, T)
    loss = {"advantages": advantages, "n_episodes": batch.n_episodes, "logp": np.zeros(T)}
    policy = {"env": "<Env>", "policy": "<CategoricalPolicy>" if field == "policy" else None}
    loss[field] = value if field != "policy" else loss.get(field)
    calls = [{"name": "collect_batch", "arguments": dict(policy), "result": batch, "after": {}},
             {"name": "gae", "arguments": {"values": np.zeros(T)}, "result": advantages,
              "after": {}},
             {"name": "pg_loss", "arguments": loss, "result": 0.0, "after": {}},
             {"name": "collect_batch", "arguments": dict(policy), "result": batch, "after": {}}]
    with pytest.raises(CheckFailure, match=re.escape(says)):
        check_vpg_policy_step(calls, batch, "vpg(...)", 1e-2)
