"""Catalogue of common mistakes in lab 04, each as an edit of the reference solution cell.

See ``tests/mutants/__init__.py`` for what a :class:`Mutant` holds and how the tests use it.
"""

from __future__ import annotations

from tests.mutants import Mutant

MUTANTS = [
    # (a) KL divergences and their sampled estimates
    Mutant("categorical KL taken the wrong way round", "kl",
           (("return (log_p.exp() * (log_p - log_q)).sum(-1)",
             "return (log_q.exp() * (log_q - log_p)).sum(-1)"),),
           "the wrong way round", "check_kl"),
    Mutant("categorical KL from raw logits", "kl",
           (("return (log_p.exp() * (log_p - log_q)).sum(-1)",
             "return (log_p.exp() * (logits_old - logits_new)).sum(-1)"),),
           "raw logits as log-probabilities", "check_kl"),
    Mutant("Gaussian KL taken the wrong way round", "kl",
           (("    u = log_std_old - log_std_new\n"
             "    z = (mean_old - mean_new) * torch.exp(-log_std_new)\n",
             "    u = log_std_new - log_std_old\n"
             "    z = (mean_new - mean_old) * torch.exp(-log_std_old)\n"),),
           "the wrong way round", "check_kl"),
    Mutant("Gaussian KL averaged over the action dimensions", "kl",
           (("    return per_dim.sum(-1)", "    return per_dim.mean(-1)"),),
           "their KLs add", "check_kl"),
    Mutant("Gaussian KL without the -1/2 of each dimension", "kl",
           (("per_dim = 0.5 * (torch.expm1(2 * u) - 2 * u)",
             "per_dim = 0.5 * (torch.exp(2 * u) - 2 * u)"),),
           "leaves out the -1/2", "check_kl"),
    Mutant("k3 is k1 (a negative estimate where a non-negative one is needed)", "kl",
           (("return torch.expm1(log_ratio) - log_ratio", "return -log_ratio"),),
           "that is k1", "check_kl"),
    Mutant("k3 with r - 1 computed as exp(x) - 1", "kl",
           (("return torch.expm1(log_ratio) - log_ratio",
             "return torch.exp(log_ratio) - 1 - log_ratio"),),
           "use torch.expm1", "check_kl"),
    Mutant("k3 with the ratio inverted", "kl",
           (("return torch.expm1(log_ratio) - log_ratio",
             "return torch.expm1(-log_ratio) + log_ratio"),),
           "pi_old / pi_new", "check_kl"),
    Mutant("k1 with the wrong sign", "kl",
           (("    ### BEGIN SOLUTION\n    return -log_ratio\n",
             "    ### BEGIN SOLUTION\n    return log_ratio\n"),),
           "k1 has the wrong sign", "check_kl"),
    # (b) the Fisher-vector product
    Mutant("FVP without damping", "fvp",
           (("return fv.to(v.dtype) + damping * v.detach()", "return fv.to(v.dtype)"),),
           "leaves out the damping", "check_fvp"),
    Mutant("FVP whose old distribution is not detached", "fvp",
           (("    with torch.no_grad():\n        old_dist = policy.distribution(obs)\n"
             "    kl = mean_kl(policy, obs, old_dist)\n",
             "    new_dist = policy.distribution(obs)\n    old_dist = new_dist\n"
             "    if isinstance(new_dist, Categorical):\n"
             "        kl = kl_categorical(old_dist.logits, new_dist.logits).mean()\n"
             "    else:\n"
             "        kl = kl_diag_gaussian(old_dist.mean, old_dist.log_std, new_dist.mean,\n"
             "                              new_dist.log_std).mean()\n"),),
           "the old distribution is attached", "check_fvp"),
    Mutant("FVP that keeps the graph (returns an attached tensor)", "fvp",
           (("fv = flat_grad(gv, params)", "fv = flat_grad(gv, params, create_graph=True)"),),
           "still attached to a graph", "check_fvp"),
    Mutant("FVP multiplied by the damping", "fvp",
           (("return fv.to(v.dtype) + damping * v.detach()", "return fv.to(v.dtype) * damping"),),
           "multiplies by the damping", "check_fvp"),
    Mutant("FVP accumulated in .grad across calls", "fvp",
           (("    fv = flat_grad(gv, params)\n",
             "    gv.backward()\n"
             "    fv = torch.cat([p.grad.reshape(-1) for p in params])\n"),),
           "must not keep state from earlier calls", "check_fvp"),
    # (c) conjugate gradient
    Mutant("CG with alpha and beta swapped", "cg",
           (("p = r + (rr_new / rr) * p", "p = r + alpha * p"),),
           "alpha and beta are swapped", "check_cg"),
    Mutant("CG without the residual stop", "cg",
           (("        if rr < residual_tol:\n            break\n", ""),),
           "test the residual before each iteration", "check_cg"),
    Mutant("CG is steepest descent (directions not conjugated)", "cg",
           (("p = r + (rr_new / rr) * p", "p = r.clone()"),),
           "it is steepest descent", "check_cg"),
    Mutant("CG residual updated with the wrong sign", "cg",
           (("r = r - alpha * Ap", "r = r + alpha * Ap"),),
           "the residual is updated with the wrong sign", "check_cg"),
    Mutant("CG runs dim iterations, ignoring n_iters", "cg",
           (("for _ in range(n_iters):", "for _ in range(b.numel()):"),),
           "n_iters bounds them", "check_cg"),
    # (d) the line search
    Mutant("line search checks only the improvement", "line_search",
           (("if kl <= max_kl and improvement > 0:", "if improvement > 0:"),),
           "it tests only the improvement", "check_line_search"),
    Mutant("line search checks only the KL", "line_search",
           (("if kl <= max_kl and improvement > 0:", "if kl <= max_kl:"),),
           "it tests only the KL", "check_line_search"),
    Mutant("line search shrinks from the previous try", "line_search",
           (("    for i in range(max_backtracks + 1):\n        fraction = backtrack_coef**i\n",
             "    fraction = 1.0\n    for i in range(max_backtracks + 1):\n"
             "        fraction *= backtrack_coef**i\n"),),
           "this one shrinks the previous try again", "check_line_search"),
    Mutant("line search keeps the last try when it rejects", "line_search",
           (('return {"accepted": False, "params": params_flat_old.clone(),',
             'return {"accepted": False, "params": candidate,'),),
           "params must be theta0 exactly", "check_line_search"),
    Mutant("line search makes one try too few", "line_search",
           (("for i in range(max_backtracks + 1):", "for i in range(max_backtracks):"),),
           "keep shrinking, up to max_backtracks", "check_line_search"),
    Mutant("line search never tries the full step", "line_search",
           (("fraction = backtrack_coef**i", "fraction = backtrack_coef**(i + 1)"),),
           "try i is theta0 + coef**i * full_step", "check_line_search"),
    # (e) one TRPO step
    Mutant("beta without the square root", "trpo_step",
           (("beta = math.sqrt(2 * max_kl / sFs)", "beta = 2 * max_kl / sFs"),),
           "beta has no square root", "check_trpo_step"),
    Mutant("TRPO step along the plain gradient", "trpo_step",
           (("s = conjugate_gradient(fvp, g, n_iters=cg_iters) if g.norm() > 0 else "
             "torch.zeros_like(g)", "s = g.clone()"),),
           "it steps along the plain gradient", "check_trpo_step"),
    Mutant("beta without the factor 2", "trpo_step",
           (("beta = math.sqrt(2 * max_kl / sFs)", "beta = math.sqrt(max_kl / sFs)"),),
           "beta leaves out the factor 2", "check_trpo_step"),
    Mutant("TRPO step of the wrong sign", "trpo_step",
           (("full_step = (beta * s).to(old_flat.dtype)",
             "full_step = (-beta * s).to(old_flat.dtype)"),),
           "it takes no step", "check_trpo_step"),
    Mutant("TRPO step that keeps the aliased old distribution", "trpo_step",
           (("    old_dist = snapshot_distribution(old_dist)   # it may alias the parameters we "
             "change\n", ""),),
           "its old distribution moved with the parameters", "check_trpo_step"),
    Mutant("TRPO step without the line search", "trpo_step",
           (("    result = line_search(old_flat, full_step, evaluate, max_kl, backtrack_coef, "
             "max_backtracks)\n",
             "    gain, kl = evaluate(old_flat + full_step)\n"
             "    result = {\"accepted\": True, \"params\": old_flat + full_step, "
             "\"step_fraction\": 1.0, \"kl\": kl, \"improvement\": gain, \"n_backtracks\": 0}\n"),),
           "without the line search", "check_trpo_step"),
    # (f) PPO's losses
    Mutant("clip applied to the advantages instead of the ratio", "ppo_loss",
           (("clipped = torch.clamp(ratio, 1 - clip, 1 + clip) * advantages",
             "clipped = ratio * torch.clamp(advantages, 1 - clip, 1 + clip)"),),
           "it clips the advantage", "check_ppo_loss"),
    Mutant("max in place of min", "ppo_loss",
           (("return -torch.minimum(unclipped, clipped).mean()",
             "return -torch.maximum(unclipped, clipped).mean()"),),
           "it takes the max of the two terms", "check_ppo_loss"),
    Mutant("ratio against the current policy (always 1)", "ppo_loss",
           (("ratio = torch.exp(logp - logp_old.detach())", "ratio = torch.exp(logp - logp.detach())"),),
           "the ratio is 1 everywhere", "check_ppo_loss"),
    Mutant("old log-probabilities not detached", "ppo_loss",
           (("ratio = torch.exp(logp - logp_old.detach())", "ratio = torch.exp(logp - logp_old)"),),
           "gradients flow into `logp_old`", "check_ppo_loss"),
    Mutant("clipped loss with the wrong sign", "ppo_loss",
           (("return -torch.minimum(unclipped, clipped).mean()",
             "return torch.minimum(unclipped, clipped).mean()"),),
           "it has the wrong sign", "check_ppo_loss"),
    Mutant("value loss takes gradient through the targets", "ppo_loss",
           (("return ((values - returns.detach()) ** 2).mean()",
             "return ((values - returns) ** 2).mean()"),),
           "gradients flow into `returns`", "check_ppo_loss"),
    Mutant("value loss with a factor 1/2", "ppo_loss",
           (("return ((values - returns.detach()) ** 2).mean()",
             "return 0.5 * ((values - returns.detach()) ** 2).mean()"),),
           "it has a factor 1/2", "check_ppo_loss"),
    Mutant("advantages not normalized within the minibatch", "ppo_loss",
           (("        advantages = (advantages - advantages.mean()) / (advantages.std(correction=0)"
             " + 1e-8)\n", "        pass\n"),),
           "not standardized within the minibatch", "check_ppo_loss"),
    Mutant("entropy bonus with the wrong sign", "ppo_loss",
           (("total = policy_loss + vf_coef * v_loss - ent_coef * entropy",
             "total = policy_loss + vf_coef * v_loss + ent_coef * entropy"),),
           "it adds the entropy to the loss", "check_ppo_loss"),
    Mutant("approx_kl logged as the mean k1", "ppo_loss",
           (('"approx_kl": kl_k3(log_ratio).mean().item()',
             '"approx_kl": kl_k1(log_ratio).mean().item()'),),
           "that is the mean k1", "check_ppo_loss"),
    # (g) collecting from a vector env
    Mutant("the carry forgets which sub-envs must reset", "collect_vector",
           (('"carry": {"obs": raw, "needs_reset": needs_reset,',
             '"carry": {"obs": raw, "needs_reset": np.zeros(n, bool),'),),
           "This step is not a transition", "check_collect_vector", visible_passes=True),
    Mutant("the carry restarts every episode's return at a new batch", "collect_vector",
           (('"carry": {"obs": raw, "needs_reset": needs_reset, "episode_return": episode_return,',
             '"carry": {"obs": raw, "needs_reset": needs_reset, "episode_return": np.zeros(n),'),),
           "expected the undiscounted return of each episode", "check_collect_vector",
           visible_passes=True),
    Mutant("autoreset transitions stored as real steps", "collect_vector",
           (("        valid[t] = ~needs_reset\n", "        valid[t] = True\n"),),
           "This step is not a transition", "check_collect_vector"),
    Mutant("next_obs recorded after the reset", "collect_vector",
           (("        next_obs_buf[t] = obs\n",
             "        next_obs_buf[t] = obs\n"
             "        if t > 0 and needs_reset.any():\n"
             "            next_obs_buf[t - 1][needs_reset] = obs[needs_reset]\n"),),
           "the first observation of the next episode", "check_collect_vector"),
    Mutant("episode returns and lengths include the autoreset step", "collect_vector",
           (("        episode_return += np.where(valid[t], reward, 0.0)\n"
             "        episode_length += valid[t]\n",
             "        episode_return += reward\n        episode_length += 1\n"),),
           "counts the autoreset call", "check_collect_vector"),
    Mutant("episode returns not restarted at episode ends", "collect_vector",
           (("            episode_return[ended], episode_length[ended] = 0.0, 0\n",
             "            episode_length[ended] = 0\n"),),
           "does not restart", "check_collect_vector"),
    Mutant("terminated and truncated merged", "collect_vector",
           (("rewards[t], terminated[t], truncated[t] = reward, term, trunc",
             "rewards[t], terminated[t], truncated[t] = reward, term | trunc, trunc"),),
           "keep terminated and truncated apart", "check_collect_vector"),
    Mutant("next_values are V(obs)", "collect_vector",
           (("next_values = value_net(torch.from_numpy(next_obs_buf.reshape(T * n, obs_dim)))",
             "next_values = value_net(torch.from_numpy(obs_buf.reshape(T * n, obs_dim)))"),),
           "expected V(next_obs_t)", "check_collect_vector"),
    Mutant("n_valid counts every call", "collect_vector",
           (('"n_valid": int(valid.sum())', '"n_valid": T * n'),),
           "real transitions", "check_collect_vector"),
    # (h) the PPO loop
    Mutant("PPO value targets are the advantages", "ppo",
           (("            returns = advantages + batch[\"values\"]\n",
             "            returns = advantages\n"),),
           "they are the advantages", "check_ppo"),
    Mutant("PPO value targets from the current, updated V", "ppo",
           (("                    minibatch = {key: item[idx] for key, item in data.items()}\n",
             "                    minibatch = {key: item[idx] for key, item in data.items()}\n"
             "                    with torch.no_grad():\n"
             "                        minibatch[\"returns\"] = minibatch[\"advantages\"] + "
             "value_net(\n"
             "                            minibatch[\"obs\"]).squeeze(-1)\n"),),
           "value targets that are not advantages + values", "check_ppo"),
    Mutant("PPO logp_old recomputed from the current policy each minibatch", "ppo",
           (("                    minibatch = {key: item[idx] for key, item in data.items()}\n",
             "                    minibatch = {key: item[idx] for key, item in data.items()}\n"
             "                    with torch.no_grad():\n"
             "                        minibatch[\"logp_old\"] = policy.distribution(\n"
             "                            minibatch[\"obs\"]).log_prob(minibatch[\"actions\"])\n"),),
           "not the log-probabilities from collection time", "check_ppo"),
    Mutant("PPO passes terminated | truncated as terminated", "ppo",
           (("                                    batch[\"terminated\"], batch[\"truncated\"], "
             "gamma, lam,\n",
             "                                    batch[\"terminated\"] | batch[\"truncated\"], "
             "batch[\"truncated\"], gamma, lam,\n"),),
           "treats truncation as termination", "check_ppo"),
    Mutant("PPO does not pass the valid mask to gae_vector", "ppo",
           (("                                    batch[\"terminated\"], batch[\"truncated\"], "
             "gamma, lam,\n                                    batch[\"valid\"])\n",
             "                                    batch[\"terminated\"], batch[\"truncated\"], "
             "gamma, lam)\n"),),
           "did not get the batch's valid mask", "check_ppo"),
    Mutant("PPO minibatches not shuffled", "ppo",
           (("                order = torch.from_numpy(shuffle.permutation(n_rows))\n"
             "                for lo in range(0, n_rows, minibatch_size):\n"
             "                    idx = order[lo:lo + minibatch_size]\n"
             "                    minibatch",
             "                order = torch.arange(n_rows)\n"
             "                for lo in range(0, n_rows, minibatch_size):\n"
             "                    idx = order[lo:lo + minibatch_size]\n"
             "                    minibatch"),),
           "shuffle the rows anew at each epoch", "check_ppo"),
    Mutant("PPO shuffles once, the same order every epoch", "ppo",
           (("            for _ in range(n_epochs):\n"
             "                order = torch.from_numpy(shuffle.permutation(n_rows))\n",
             "            order = torch.from_numpy(shuffle.permutation(n_rows))\n"
             "            for _ in range(n_epochs):\n"),),
           "shuffle the rows anew at each epoch", "check_ppo"),
    Mutant("PPO minibatches drawn with replacement", "ppo",
           (("                    idx = order[lo:lo + minibatch_size]\n                    minibatch",
             "                    idx = torch.randint(n_rows, (minibatch_size,))\n"
             "                    minibatch"),),
           "every valid row exactly once", "check_ppo"),
    Mutant("PPO drops the last, partial minibatch", "ppo",
           (("                for lo in range(0, n_rows, minibatch_size):\n"
             "                    idx = order[lo:lo + minibatch_size]\n                    minibatch",
             "                for lo in range(0, n_rows - minibatch_size + 1, minibatch_size):\n"
             "                    idx = order[lo:lo + minibatch_size]\n                    minibatch"),),
           "drops the last, partial minibatch", "check_ppo"),
    Mutant("PPO optimizer never steps", "ppo",
           (("                    optimizer.step()\n", ""),),
           "the mean return of the last three iterations", "check_ppo"),
    # (i) the TRPO loop
    Mutant("TRPO advantages not standardized", "trpo",
           (("            adv = (adv - adv.mean()) / (adv.std(correction=0) + 1e-8)\n", ""),),
           "they are not standardized", "check_trpo"),
    Mutant("TRPO value net fit on the advantages", "trpo",
           (('data["returns"][idx])', 'data["advantages"][idx])'),),
           "they are the advantages", "check_trpo"),
    Mutant("TRPO value targets built from the standardized advantages", "trpo",
           (('data["returns"][idx])', '(adv + data["returns"] - data["advantages"])[idx])'),),
           "the standardized ones are for the policy step only", "check_trpo"),
    Mutant("TRPO passes terminated | truncated as terminated", "trpo",
           (("                                    batch[\"terminated\"], batch[\"truncated\"], "
             "gamma, lam,\n",
             "                                    batch[\"terminated\"] | batch[\"truncated\"], "
             "batch[\"truncated\"], gamma, lam,\n"),),
           "treats truncation as termination", "check_trpo"),
    Mutant("TRPO does not pass the valid mask to gae_vector", "trpo",
           (("                                    batch[\"terminated\"], batch[\"truncated\"], "
             "gamma, lam,\n                                    batch[\"valid\"])\n",
             "                                    batch[\"terminated\"], batch[\"truncated\"], "
             "gamma, lam)\n"),),
           "did not get the batch's valid mask", "check_trpo"),
]
