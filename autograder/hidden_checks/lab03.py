"""Hidden checks for lab 03: further cases that students don't see in their notebook.

They reuse the visible checks' oracles (finite differences of the whole log p(tau), the exact
policy gradient, sums written from the definitions, a replay of the env) on settings the
visible checks leave out: larger random MDPs, long episodes that revisit states, batches that
start with a one-step episode, gamma = 1 with truncations, lambda near 1, k equal to the batch,
a continuous-action MuJoCo env, and VPG on InvertedPendulum-v5 with a Gaussian policy.
"""

from __future__ import annotations

import numpy as np

from rlcourse.checks import register
from rlcourse.checks.lab03 import (
    HashPolicy,
    advantage_mistakes,
    boundary_batch,
    check_pg_loss,
    deltas_definition,
    episode_ranges,
    gae_definition,
    kstep_definition,
    returns_per_step,
    rtg_definition,
    rtg_mistakes,
    run_advantage,
    run_baseline,
    run_collect_batch,
    run_pg_estimate,
    run_returns,
    run_trajectory_score,
    run_vpg,
    unbiased_with_baseline,
    value_batch,
)
from rlcourse.mdp import TabularMDP, sample_episodes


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
    return 2


@register("lab03.vpg", hidden=True)
def hidden_vpg(vpg, *, seed: int = 0) -> int:
    # A Gaussian policy on MuJoCo: 20 reference seeds end between 31 and 127 after 16k steps
    # (the first batch scores 8 to 10).
    run_vpg(vpg, "InvertedPendulum-v5", 16_000, 2000, seed, threshold=18.0, eval_episodes=3,
            eval_threshold=12.0)
    return 1
