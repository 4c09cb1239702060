"""Catalogue of common mistakes in lab 06, each as an edit of the reference solution cell.

See ``tests/mutants/__init__.py`` for what a :class:`Mutant` holds and how the tests use it.
"""

from __future__ import annotations

from tests.mutants import Mutant

MUTANTS = [
    # (a) exploration
    Mutant(
        "ε-greedy explores only among the non-greedy actions",
        "exploration",
        (("        return int(rng.integers(q_values.shape[0]))\n",
          "        others = np.delete(np.arange(q_values.shape[0]), np.argmax(q_values))\n"
          "        return int(rng.choice(others))\n"),),
        "never picks the greedy action when exploring", "check_exploration"),
    Mutant(
        "ε-greedy explores with probability 1 − ε",
        "exploration",
        (("if rng.random() < epsilon:", "if rng.random() > epsilon:"),),
        "explores with probability 1 - epsilon", "check_exploration"),
    Mutant(
        "ε-greedy draws from the global np.random instead of rng",
        "exploration",
        (("if rng.random() < epsilon:", "if np.random.random() < epsilon:"),),
        "draw every random number from the rng you are given", "check_exploration"),
    Mutant(
        "Boltzmann exponentiates without subtracting the max",
        "exploration",
        (("logits = (q_values - q_values.max()) / temperature",
          "logits = q_values / temperature"),),
        "Subtract max(q_values) before exponentiating", "check_exploration"),
    Mutant(
        "Boltzmann subtracts the mean instead of the max, which overflows on a wide spread",
        "exploration",
        (("logits = (q_values - q_values.max()) / temperature",
          "logits = (q_values - q_values.mean()) / temperature"),),
        "Subtract max(q_values) before exponentiating", "check_exploration",
        visible_passes=True),
    Mutant(
        "Boltzmann multiplies by the temperature",
        "exploration",
        (("logits = (q_values - q_values.max()) / temperature",
          "logits = (q_values - q_values.max()) * temperature"),),
        "softmax(q * temperature)", "check_exploration"),
    Mutant(
        "Boltzmann sampling takes the argmax",
        "exploration",
        (("return int(rng.choice(probs.shape[0], p=probs))", "return int(np.argmax(probs))"),),
        "Taking the argmax is greedy", "check_exploration"),
    # (b) one-sample backups
    Mutant(
        "Q-learning bootstraps through terminated",
        "updates",
        (("td_target = reward + gamma * (1.0 - float(terminated)) * np.max(q[next_obs])",
          "td_target = reward + gamma * np.max(q[next_obs])"),),
        "bootstraps through `terminated`", "check_updates"),
    Mutant(
        "SARSA takes the max over next actions (that is Q-learning)",
        "updates",
        (("td_target = reward + gamma * (1.0 - float(terminated)) * q[next_obs, next_action]",
          "td_target = reward + gamma * (1.0 - float(terminated)) * np.max(q[next_obs])"),),
        "that is Q-learning", "check_updates"),
    Mutant(
        "SARSA bootstraps from the action just taken, not the next one",
        "updates",
        (("td_target = reward + gamma * (1.0 - float(terminated)) * q[next_obs, next_action]",
          "td_target = reward + gamma * (1.0 - float(terminated)) * q[next_obs, action]"),),
        "with the action just taken", "check_updates"),
    Mutant(
        "Q-learning replaces Q(s, a) by the target, ignoring alpha",
        "updates",
        (("    td_error = td_target - q[obs, action]\n    q[obs, action] += alpha * td_error\n"
          "    return float(td_error)\n    ### END SOLUTION\n\n\ndef sarsa_update",
          "    td_error = td_target - q[obs, action]\n    q[obs, action] = td_target\n"
          "    return float(td_error)\n    ### END SOLUTION\n\n\ndef sarsa_update"),),
        "ignoring the step size alpha", "check_updates"),
    Mutant(
        "SARSA returns the TD error with the wrong sign",
        "updates",
        (("q[next_obs, next_action]\n    td_error = td_target - q[obs, action]\n"
          "    q[obs, action] += alpha * td_error\n    return float(td_error)",
          "q[next_obs, next_action]\n    td_error = td_target - q[obs, action]\n"
          "    q[obs, action] += alpha * td_error\n    return float(-td_error)"),),
        "not the other way round", "check_updates"),
    # (c) Q-learning loop
    Mutant(
        "Q-learning treats truncation as termination (no bootstrap on truncated)",
        "q_learning",
        (("q_learning_update(q, obs, action, reward, next_obs, terminated, alpha, gamma)",
          "q_learning_update(q, obs, action, reward, next_obs, terminated or truncated, alpha, "
          "gamma)"),),
        "treats truncation as termination", "check_q_learning"),
    Mutant(
        "Q-learning never decays the step size",
        "q_learning",
        (("alpha = step_size(visits[obs, action])", "alpha = step_size(1)"),),
        "never decays the step size", "check_q_learning"),
    Mutant(
        "Q-learning counts steps globally for the step size",
        "q_learning",
        (("alpha = step_size(visits[obs, action])", "alpha = step_size(t + 1)"),),
        "counts steps globally", "check_q_learning"),
    Mutant(
        "Q-learning keeps stepping after an episode ends",
        "q_learning",
        (("            obs, _ = env.reset()\n        else:\n            obs = next_obs",
          "        obs = next_obs"),),
        "call env.reset() before the next step", "check_q_learning"),
    Mutant(
        "Q-learning forgets to move on to next_obs",
        "q_learning",
        (("        else:\n            obs = next_obs\n", "\n"),),
        "continue from next_obs", "check_q_learning"),
    Mutant(
        "Q-learning bootstraps from the behaviour's next action (that is SARSA)",
        "q_learning",
        (("        q_learning_update(q, obs, action, reward, next_obs, terminated, alpha, gamma)\n",
          "        next_action = behaviour(q[next_obs], rng)\n"
          "        sarsa_update(q, obs, action, reward, next_obs, next_action, terminated, alpha,"
          " gamma)\n"),),
        "that is SARSA", "check_q_learning"),
    # (d) SARSA loop
    Mutant(
        "SARSA treats truncation as termination (no bootstrap on truncated)",
        "sarsa",
        (("sarsa_update(q, obs, action, reward, next_obs, next_action, terminated, alpha, gamma)",
          "sarsa_update(q, obs, action, reward, next_obs, next_action, terminated or truncated, "
          "alpha, gamma)"),),
        "treats truncation as termination", "check_sarsa"),
    Mutant(
        "SARSA bootstraps from one action and takes another",
        "sarsa",
        (("            obs, action = next_obs, next_action",
          "            obs, action = next_obs, policy(q[next_obs], rng)"),),
        "take the action you bootstrapped from", "check_sarsa"),
    Mutant(
        "SARSA loop uses the Q-learning update (the max)",
        "sarsa",
        (("sarsa_update(q, obs, action, reward, next_obs, next_action, terminated, alpha, gamma)",
          "q_learning_update(q, obs, action, reward, next_obs, terminated, alpha, gamma)"),),
        "which is Q-learning", "check_sarsa"),
    Mutant(
        "SARSA never decays the step size",
        "sarsa",
        (("alpha = step_size(visits[obs, action])", "alpha = step_size(1)"),),
        "never decays the step size", "check_sarsa"),
]
