"""Catalogue of common mistakes in lab 05, each as an edit of the reference solution cell.

See ``tests/mutants/__init__.py`` for what a :class:`Mutant` holds and how the tests use it.
"""

from __future__ import annotations

from tests.mutants import Mutant

GAUSS_SEIDEL_EVALUATION = """for s in range(mdp.n_states):
            q[s] = backup_pi(mdp, q, pi)[s]  # in place: later states see the new rows"""

GAUSS_SEIDEL_VI = """q_next = q.copy()
        for s in range(n_states):  # in place: later states see the new rows
            rows = np.arange(n_actions) * n_states + s
            v = q_next.reshape(n_actions, n_states).max(axis=0)
            q_next[rows] = r[rows] + discounted[rows] @ v"""

MUTANTS = [
    # (a) q_from_v, v_from_q, advantage
    Mutant(
        "q_from_v does not mask terminal states",
        "relations",
        (("v_next = np.where(mdp.terminal, 0.0, v)", "v_next = v"),),
        "does not mask terminal states", "check_relations"),
    Mutant(
        "q_from_v uses the rewards of the reverse transition R[s', a, s]",
        "relations",
        (("return mdp.expected_reward() + mdp.gamma",
          'return np.einsum("sat,tas->sa", mdp.P, mdp.R) + mdp.gamma'),),
        "rewards of the wrong transition", "check_relations"),
    Mutant(
        "q_from_v forgets gamma",
        "relations",
        (("mdp.gamma * (mdp.P @ v_next)", "(mdp.P @ v_next)"),),
        "forgets gamma", "check_relations"),
    Mutant(
        "v_from_q takes the max over actions instead of the expectation under pi",
        "relations",
        (("return (pi * q).sum(axis=1)", "return q.max(axis=1)"),),
        "takes the max over actions", "check_relations"),
    Mutant(
        "v_from_q sums over states (the wrong axis)",
        "relations",
        (("return (pi * q).sum(axis=1)", "return (pi * q).sum(axis=0)"),),
        "wrong axis", "check_relations"),
    Mutant(
        "advantage subtracts V along the wrong axis",
        "relations",
        (("return q - v_from_q(q, pi)[:, None]", "return q - v_from_q(q, pi)[None, :]"),),
        "wrong axis", "check_relations"),
    # (b) backup_pi, backup_opt, greedy
    Mutant(
        "backup_opt written without the terminal mask",
        "backups",
        (("return q_from_v(mdp, q.max(axis=1))",
          "return mdp.expected_reward() + mdp.gamma * (mdp.P @ q.max(axis=1))"),),
        "does not mask terminal states", "check_backups"),
    Mutant(
        "backup_opt takes the max over states (the wrong axis)",
        "backups",
        (("return q_from_v(mdp, q.max(axis=1))", "return q_from_v(mdp, q.max(axis=0))"),),
        "max over the wrong axis", "check_backups"),
    Mutant(
        "backup_pi takes the max over next actions (B instead of B^pi)",
        "backups",
        (("return q_from_v(mdp, v_from_q(q, pi))", "return q_from_v(mdp, q.max(axis=1))"),),
        "takes the max over next actions", "check_backups"),
    Mutant(
        "greedy takes the argmax over states (the wrong axis)",
        "backups",
        (("best = q.max(axis=1, keepdims=True)\n    actions = np.argmax(q >= best - atol, axis=1)",
          "actions = np.argmax(q, axis=0)"),),
        "argmax over the wrong axis", "check_backups"),
    Mutant(
        "greedy ignores round-off ties (a plain argmax)",
        "backups",
        (("actions = np.argmax(q >= best - atol, axis=1)", "actions = np.argmax(q, axis=1)"),),
        "tied within atol", "check_backups"),
    Mutant(
        "greedy breaks ties towards the highest index",
        "backups",
        (("actions = np.argmax(q >= best - atol, axis=1)",
          "actions = q.shape[1] - 1 - np.argmax((q >= best - atol)[:, ::-1], axis=1)"),),
        "the tie goes to the lowest index", "check_backups"),
    Mutant(
        "greedy scales atol by the size of the values (a relative tolerance)",
        "backups",
        (("actions = np.argmax(q >= best - atol, axis=1)",
          "actions = np.argmax(q >= best - atol * np.abs(best), axis=1)"),),
        "atol is an absolute tolerance", "check_backups", visible_passes=True),
    Mutant(
        "greedy splits probability over tied actions",
        "backups",
        (("return one_hot(actions, q.shape[1])",
          "return (q >= best - atol) / (q >= best - atol).sum(axis=1, keepdims=True)"),),
        "splits probability over tied actions", "check_backups"),
    # (c) evaluate_exact, evaluate_iterative
    Mutant(
        "evaluate_exact forgets gamma in the linear system",
        "evaluation",
        (("np.eye(mdp.n_states) - mdp.gamma * P_pi * keep", "np.eye(mdp.n_states) - P_pi * keep"),),
        "forget", "check_evaluation"),
    Mutant(
        "evaluate_exact does not mask terminal states (singular at gamma = 1)",
        "evaluation",
        (("np.eye(mdp.n_states) - mdp.gamma * P_pi * keep",
          "np.eye(mdp.n_states) - mdp.gamma * P_pi"),),
        "mask terminal states", "check_evaluation"),
    Mutant(
        "evaluate_exact builds P_pi transposed",
        "evaluation",
        (('P_pi = np.einsum("sa,sat->st", pi, mdp.P)',
          'P_pi = np.einsum("sa,sat->ts", pi, mdp.P)'),),
        "P_pi transposed", "check_evaluation"),
    Mutant(
        "evaluate_iterative runs k - 1 backups",
        "evaluation",
        (("for _ in range(k):", "for _ in range(k - 1):"),),
        "it should run exactly k", "check_evaluation"),
    Mutant(
        "evaluate_iterative ignores q0 and always starts from zeros",
        "evaluation",
        (("if q0 is None else np.array(q0, dtype=np.float64)", ""),),
        "ignores q0", "check_evaluation"),
    Mutant(
        "evaluate_iterative updates states in place (Gauss-Seidel, not synchronous)",
        "evaluation",
        (("q = backup_pi(mdp, q, pi)  # synchronous: the whole new table from the old one",
          GAUSS_SEIDEL_EVALUATION),),
        "Gauss-Seidel", "check_evaluation"),
    # (d) value_iteration
    Mutant(
        "value_iteration updates states in place (Gauss-Seidel, not synchronous)",
        "value_iteration",
        (("q_next = r + discounted @ q.reshape(n_actions, n_states).max(axis=0)  # Q <- B Q",
          GAUSS_SEIDEL_VI),),
        "not synchronous", "check_value_iteration"),
    Mutant(
        "value_iteration ignores max_iterations",
        "value_iteration",
        (("for _ in range(max_iterations):", "while True:"),),
        "stop after max_iterations", "check_value_iteration"),
    Mutant(
        "value_iteration records the size of Q instead of its change",
        "value_iteration",
        (("change = float(np.abs(q_next - q).max())", "change = float(np.abs(q_next).max())"),),
        "history must hold the change", "check_value_iteration"),
    Mutant(
        "value_iteration returns the table before the last backup",
        "value_iteration",
        (("        q = q_next\n        if change < tol:\n            break\n",
          "        if change < tol:\n            break\n        q = q_next\n"),),
        "before the last backup", "check_value_iteration"),
    Mutant(
        "value_iteration forgets gamma",
        "value_iteration",
        (("(mdp.gamma * mdp.P * ~mdp.terminal)", "(mdp.P * ~mdp.terminal)"),),
        "forgets gamma", "check_value_iteration"),
    # (e) policy_iteration
    Mutant(
        "policy_iteration compares the improved policy with itself and stops at once",
        "policy_iteration",
        (("stable = np.array_equal(pi_next, pi)",
          "stable = np.array_equal(pi_next, greedy(q_next))"),),
        "Stop only when the improved policy equals", "check_policy_iteration"),
    Mutant(
        "modified policy iteration restarts every evaluation from zeros",
        "policy_iteration",
        (("evaluate_iterative(mdp, pi, k, q0=q)", "evaluate_iterative(mdp, pi, k)"),),
        "start each evaluation from the previous estimate",
        "check_policy_iteration"),
    Mutant(
        "modified policy iteration ignores k and evaluates exactly",
        "policy_iteration",
        (("q_next = evaluate_exact(mdp, pi) if k is None else evaluate_iterative(mdp, pi, k, q0=q)",
          "q_next = evaluate_exact(mdp, pi)"),),
        "evaluate with k backups", "check_policy_iteration"),
    Mutant(
        "modified policy iteration stops as soon as the policy repeats",
        "policy_iteration",
        (("converged = stable and (k is None or np.abs(q_next - q).max() < tol)",
          "converged = stable"),),
        "changed by less than tol", "check_policy_iteration"),
    Mutant(
        "policy_iteration starts from the uniform policy instead of greedy(zeros)",
        "policy_iteration",
        (("pi = greedy(q)  # pi_0: action 0 everywhere",
          "pi = np.full((mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions)"),),
        "which is not one-hot (a uniform policy)", "check_policy_iteration"),
]
