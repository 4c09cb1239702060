"""Correct solutions of lab 05 written differently from the reference, each an edit of one cell.

See ``tests/alternatives/__init__.py`` for what an :class:`Alternative` holds and how
``tests/test_alternatives.py`` runs it. Every alternative replaces the whole body of one or
more functions of an answer cell (the ``_..._BODY`` strings below are the reference bodies).

Not here, because the lab's contract rules them out rather than the checks: float32 arithmetic.
The inputs are float64 (``as_values``, ``as_policy``), value iteration is asked to converge to
``tol = 1e-10`` and ``greedy`` to tell apart values ``1e-12`` apart at ``atol = 0``, none of
which float32 (relative precision 6e-8) can do; see the note on float32 at the end.

Also not here: ``evaluate_iterative`` handing back ``q0`` itself when ``k = 0``. The lab says
"``k = 0`` returns a copy of Q_0", and the check (which now looks where the code runs, so the
notebook and the grader agree) holds it to that.
"""

from __future__ import annotations

from tests.alternatives import Alternative, reference_bodies

# The reference's own text of each answer cell, which the alternatives replace.
_BODIES = reference_bodies("lab05_bellman")

# ---------------------------------------------------------------------------------------------
# The reference bodies
# ---------------------------------------------------------------------------------------------

_Q_FROM_V_BODY = _BODIES["relations"][0]

_V_FROM_Q_BODY = _BODIES["relations"][1]

_ADVANTAGE_BODY = _BODIES["relations"][2]

_BACKUP_PI_BODY = _BODIES["backups"][0]

_BACKUP_OPT_BODY = _BODIES["backups"][1]

_GREEDY_BODY = _BODIES["backups"][2]

_EVALUATE_EXACT_BODY = _BODIES["evaluation"][0]

_EVALUATE_ITERATIVE_BODY = _BODIES["evaluation"][1]

_VALUE_ITERATION_BODY = _BODIES["value_iteration"][0]

_POLICY_ITERATION_BODY = _BODIES["policy_iteration"][0]

# ---------------------------------------------------------------------------------------------
# (a) q_from_v, v_from_q, advantage
# ---------------------------------------------------------------------------------------------

_Q_FROM_V_LOOPS = """\
    q = np.zeros((mdp.n_states, mdp.n_actions))
    for s in range(mdp.n_states):
        for a in range(mdp.n_actions):
            for s_next in range(mdp.n_states):
                worth = 0.0 if mdp.terminal[s_next] else v[s_next]
                q[s, a] += mdp.P[s, a, s_next] * (mdp.R[s, a, s_next] + mdp.gamma * worth)
    return q
"""

_V_FROM_Q_LOOPS = """\
    v = np.zeros(q.shape[0])
    for s in range(q.shape[0]):
        for a in range(q.shape[1]):
            v[s] += pi[s, a] * q[s, a]
    return v
"""

_ADVANTAGE_LOOPS = """\
    q = np.asarray(q, dtype=np.float64)
    v = v_from_q(q, pi)
    adv = np.empty_like(q)
    for s in range(q.shape[0]):
        for a in range(q.shape[1]):
            adv[s, a] = q[s, a] - v[s]
    return adv
"""

_Q_FROM_V_EINSUM = """\
    v_next = v * ~mdp.terminal  # a terminal s' is worth 0
    return np.einsum("sat,sat->sa", mdp.P, mdp.R + mdp.gamma * v_next)
"""

_V_FROM_Q_EINSUM = """\
    return np.einsum("sa,sa->s", pi, q)
"""

_ADVANTAGE_KEEPDIMS = """\
    q = np.asarray(q, dtype=np.float64)
    return q - np.sum(np.asarray(pi) * q, axis=1, keepdims=True)
"""

_Q_FROM_V_ALIVE_COLUMNS = """\
    alive = ~mdp.terminal  # drop the terminal next states: they contribute gamma * 0
    r = (mdp.P * mdp.R).sum(axis=-1)
    return r + mdp.gamma * (mdp.P[:, :, alive] @ v[alive])
"""

_V_FROM_Q_ROW_DOTS = """\
    return np.array([np.dot(pi[s], q[s]) for s in range(len(q))])
"""

_ADVANTAGE_TRANSPOSE = """\
    q = np.asarray(q, dtype=np.float64)
    return (q.T - v_from_q(q, pi)).T
"""

# ---------------------------------------------------------------------------------------------
# (b) backup_pi, backup_opt, greedy
# ---------------------------------------------------------------------------------------------

_BACKUP_PI_LOOPS = """\
    v = np.zeros(mdp.n_states)
    for s in range(mdp.n_states):
        if not mdp.terminal[s]:
            v[s] = sum(pi[s, a] * q[s, a] for a in range(mdp.n_actions))
    out = np.zeros((mdp.n_states, mdp.n_actions))
    for s in range(mdp.n_states):
        for a in range(mdp.n_actions):
            for t in range(mdp.n_states):
                out[s, a] += mdp.P[s, a, t] * (mdp.R[s, a, t] + mdp.gamma * v[t])
    return out
"""

_BACKUP_OPT_LOOPS = """\
    v = np.zeros(mdp.n_states)
    for s in range(mdp.n_states):
        if not mdp.terminal[s]:
            v[s] = max(q[s, a] for a in range(mdp.n_actions))
    out = np.zeros((mdp.n_states, mdp.n_actions))
    for s in range(mdp.n_states):
        for a in range(mdp.n_actions):
            for t in range(mdp.n_states):
                out[s, a] += mdp.P[s, a, t] * (mdp.R[s, a, t] + mdp.gamma * v[t])
    return out
"""

_GREEDY_LOOPS = """\
    pi = np.zeros(q.shape)
    for s in range(q.shape[0]):
        best = max(q[s])
        for a in range(q.shape[1]):
            if q[s, a] >= best - atol:  # the first action within atol of the best
                pi[s, a] = 1.0
                break
    return pi
"""

_BACKUP_PI_EINSUM = """\
    v_next = np.einsum("sa,sa->s", pi, q) * ~mdp.terminal
    r = np.einsum("sat,sat->sa", mdp.P, mdp.R)
    return r + mdp.gamma * np.einsum("sat,t->sa", mdp.P, v_next)
"""

_BACKUP_OPT_EINSUM = """\
    v_next = np.max(q, axis=1) * ~mdp.terminal
    r = np.einsum("sat,sat->sa", mdp.P, mdp.R)
    return r + mdp.gamma * np.einsum("sat,t->sa", mdp.P, v_next)
"""

_GREEDY_ISCLOSE = """\
    # rtol=0: atol is an absolute tolerance, whatever the size of the values.
    tied = np.isclose(q, q.max(axis=1, keepdims=True), rtol=0.0, atol=atol)
    return np.eye(q.shape[1])[np.argmax(tied, axis=1)]
"""

_GREEDY_INTEGER_ONE_HOT = """\
    best = q.max(axis=1, keepdims=True)
    flat = np.flatnonzero(q >= best - atol)  # flat indices of every tied entry ...
    rows, cols = np.divmod(flat, q.shape[1])
    first = np.full(q.shape[0], q.shape[1])
    np.minimum.at(first, rows, cols)  # ... and the lowest tied action of each row
    return np.eye(q.shape[1], dtype=np.int64)[first]
"""

_BACKUP_PI_PAIRS = """\
    n_pairs = mdp.n_states * mdp.n_actions
    # T[(s, a), (s', a')] = P[s, a, s'] (1 - terminal[s']) pi(a' | s'): pairs to next pairs.
    T = (mdp.P * ~mdp.terminal)[:, :, :, None] * pi[None, None, :, :]
    T = T.reshape(n_pairs, n_pairs)
    r = mdp.expected_reward().reshape(n_pairs)
    return (r + mdp.gamma * (T @ q.reshape(n_pairs))).reshape(mdp.n_states, mdp.n_actions)
"""

_BACKUP_OPT_ALIVE_COLUMNS = """\
    alive = ~mdp.terminal
    best_next = q[alive].max(axis=1)
    return mdp.expected_reward() + mdp.gamma * (mdp.P[:, :, alive] @ best_next)
"""

_GREEDY_FIRST_NOT_BELOW = """\
    below = q < q.max(axis=1, keepdims=True) - atol
    actions = np.argmin(below, axis=1)  # the first action that is not below the best
    return one_hot(actions, q.shape[1])
"""

# ---------------------------------------------------------------------------------------------
# (c) evaluate_exact, evaluate_iterative
# ---------------------------------------------------------------------------------------------

_EVALUATE_EXACT_PAIRS = """\
    n_pairs = mdp.n_states * mdp.n_actions
    keep = (~mdp.terminal).astype(np.float64)
    # Q = r + gamma T Q over state-action pairs, T[(s, a), (s', a')] = P D pi(a' | s').
    T = np.einsum("sat,t,tb->satb", mdp.P, keep, pi).reshape(n_pairs, n_pairs)
    r = mdp.expected_reward().reshape(n_pairs)
    q = np.linalg.solve(np.eye(n_pairs) - mdp.gamma * T, r)
    return q.reshape(mdp.n_states, mdp.n_actions)
"""

_EVALUATE_ITERATIVE_EINSUM = """\
    q = np.zeros((mdp.n_states, mdp.n_actions)) if q0 is None else q0.copy()
    r = np.einsum("sat,sat->sa", mdp.P, mdp.R)
    discounted = mdp.gamma * mdp.P * ~mdp.terminal
    for _ in range(k):
        q = r + np.einsum("sat,t->sa", discounted, np.einsum("sa,sa->s", pi, q))
    return q
"""

_EVALUATE_EXACT_INVERSE_LOOPS = """\
    keep = ~mdp.terminal
    r = mdp.expected_reward()
    P_pi = np.zeros((mdp.n_states, mdp.n_states))
    r_pi = np.zeros(mdp.n_states)
    for s in range(mdp.n_states):
        for a in range(mdp.n_actions):
            P_pi[s] += pi[s, a] * mdp.P[s, a] * keep
            r_pi[s] += pi[s, a] * r[s, a]
    v = np.linalg.inv(np.eye(mdp.n_states) - mdp.gamma * P_pi) @ r_pi
    return q_from_v(mdp, v)
"""

_EVALUATE_ITERATIVE_LOOPS = """\
    q = np.zeros((mdp.n_states, mdp.n_actions)) if q0 is None else np.copy(q0)
    for _ in range(k):
        v = np.where(mdp.terminal, 0.0, (pi * q).sum(axis=1))
        q_new = np.empty_like(q)
        for s in range(mdp.n_states):
            for a in range(mdp.n_actions):
                q_new[s, a] = mdp.P[s, a] @ (mdp.R[s, a] + mdp.gamma * v)
        q = q_new  # synchronous: every row of q_new came from the old q
    return q
"""

_EVALUATE_EXACT_LSTSQ = """\
    alive = np.flatnonzero(~mdp.terminal)  # terminal states are worth 0: not unknowns
    r_pi = np.einsum("sa,sa->s", pi, mdp.expected_reward())
    P_pi = np.einsum("sa,sat->st", pi, mdp.P)
    lhs = np.eye(alive.size) - mdp.gamma * P_pi[np.ix_(alive, alive)]
    v = np.zeros(mdp.n_states)
    v[alive] = np.linalg.lstsq(lhs, r_pi[alive], rcond=None)[0]
    return q_from_v(mdp, v)
"""

_EVALUATE_ITERATIVE_MATRIX_POWER = """\
    n_pairs = mdp.n_states * mdp.n_actions
    keep = (~mdp.terminal).astype(np.float64)
    T = np.einsum("sat,t,tb->satb", mdp.P, keep, pi).reshape(n_pairs, n_pairs)
    # B^pi is affine, q -> r + gamma T q: one linear map on (q, 1), applied k times.
    affine = np.zeros((n_pairs + 1, n_pairs + 1))
    affine[:n_pairs, :n_pairs] = mdp.gamma * T
    affine[:n_pairs, n_pairs] = mdp.expected_reward().reshape(n_pairs)
    affine[n_pairs, n_pairs] = 1.0
    start = np.zeros(n_pairs) if q0 is None else q0.reshape(n_pairs)
    q = np.linalg.matrix_power(affine, int(k)) @ np.append(start, 1.0)
    return q[:n_pairs].reshape(mdp.n_states, mdp.n_actions)
"""

# ---------------------------------------------------------------------------------------------
# (d) value_iteration
# ---------------------------------------------------------------------------------------------

_VALUE_ITERATION_BACKUP_OPT = """\
    q = np.zeros((mdp.n_states, mdp.n_actions))
    history = []
    for _ in range(max_iterations):
        q_next = backup_opt(mdp, q)
        change = np.max(np.abs(q_next - q))
        history.append(change)
        q = q_next
        if change < tol:
            break
    return q, np.array(history)
"""

_VALUE_ITERATION_WHILE_EINSUM = """\
    r = np.einsum("sat,sat->sa", mdp.P, mdp.R)
    discounted = mdp.gamma * mdp.P * ~mdp.terminal  # (S, A, S')
    q = np.zeros_like(r)
    history = []
    while True:
        q_next = r + np.einsum("sat,t->sa", discounted, q.max(axis=1))
        history.append(np.linalg.norm((q_next - q).ravel(), ord=np.inf))
        q = q_next
        if history[-1] < tol or len(history) == max_iterations:
            break
    return q, np.asarray(history)
"""

_VALUE_ITERATION_LOOPS = """\
    q = np.zeros((mdp.n_states, mdp.n_actions))
    history = []
    for _ in range(max_iterations):
        v = np.array([0.0 if mdp.terminal[s] else q[s].max() for s in range(mdp.n_states)])
        q_next = np.empty_like(q)
        for s in range(mdp.n_states):
            for a in range(mdp.n_actions):
                q_next[s, a] = np.dot(mdp.P[s, a], mdp.R[s, a] + mdp.gamma * v)
        change = float(np.abs(q_next - q).max())
        history.append(change)
        q = q_next
        if change < tol:
            break
    return q, np.array(history)
"""

# ---------------------------------------------------------------------------------------------
# (e) policy_iteration
# ---------------------------------------------------------------------------------------------

_POLICY_ITERATION_ACTIONS = """\
    actions = np.zeros(mdp.n_states, dtype=np.int64)  # greedy(0): action 0 everywhere
    q = np.zeros((mdp.n_states, mdp.n_actions))
    history = []
    while len(history) < max_iterations:
        pi = one_hot(actions, mdp.n_actions)
        if k is None:
            q_new = evaluate_exact(mdp, pi)
        else:
            q_new = evaluate_iterative(mdp, pi, k, q0=q)
        history.append((pi, q_new))
        new_actions = greedy(q_new).argmax(axis=1)
        done = bool((new_actions == actions).all())
        if k is not None:
            done = done and np.max(np.abs(q_new - q)) < tol
        q, actions = q_new, new_actions
        if done:
            break
    return one_hot(actions, mdp.n_actions), q, history
"""

_POLICY_ITERATION_NO_BETTER_ACTION = """\
    q = np.zeros((mdp.n_states, mdp.n_actions))
    pi = greedy(q)
    history = []
    states = np.arange(mdp.n_states)
    for _ in range(max_iterations):
        q_new = evaluate_exact(mdp, pi) if k is None else evaluate_iterative(mdp, pi, k, q0=q)
        history.append((pi, q_new))
        # Stable when no action beats the policy's own by more than greedy's tolerance: pi is
        # already greedy w.r.t. its own Q, up to ties.
        own = q_new[states, pi.argmax(axis=1)]
        stable = bool(np.all(own >= q_new.max(axis=1) - 1e-8))
        settled = k is None or np.abs(q_new - q).max() < tol
        q, pi = q_new, greedy(q_new)
        if stable and settled:
            break
    return pi, q, history
"""

_POLICY_ITERATION_VALUES_STOP = """\
    q = np.zeros((mdp.n_states, mdp.n_actions))
    pi = greedy(q)
    history = []
    for i in range(max_iterations):
        if k is None:
            q_new = evaluate_exact(mdp, pi)
        else:
            q_new = evaluate_iterative(mdp, pi, k, q0=q)
        history.append((pi, q_new))
        pi_new = greedy(q_new)
        change = np.abs(q_new - q).max()
        if k is None:
            # Exact evaluation: stop once the values stop improving (the policy evaluated
            # twice in a row, or an equally good one).
            done = i >= 1 and change <= 1e-12 * max(1.0, np.abs(q_new).max())
        else:
            done = np.array_equal(pi_new, pi) and change < tol
        q, pi = q_new, pi_new
        if done:
            break
    return pi, q, history
"""

ALTERNATIVES = [
    # (a) q_from_v, v_from_q, advantage
    Alternative(
        "relations as plain Python loops over states, actions and next states",
        "relations",
        ((_Q_FROM_V_BODY, _Q_FROM_V_LOOPS), (_V_FROM_Q_BODY, _V_FROM_Q_LOOPS),
         (_ADVANTAGE_BODY, _ADVANTAGE_LOOPS))),
    Alternative(
        "relations by einsum over R[s, a, s'], advantage with keepdims",
        "relations",
        ((_Q_FROM_V_BODY, _Q_FROM_V_EINSUM), (_V_FROM_Q_BODY, _V_FROM_Q_EINSUM),
         (_ADVANTAGE_BODY, _ADVANTAGE_KEEPDIMS))),
    Alternative(
        "relations dropping terminal columns of P, row dot products, advantage by transposes",
        "relations",
        ((_Q_FROM_V_BODY, _Q_FROM_V_ALIVE_COLUMNS), (_V_FROM_Q_BODY, _V_FROM_Q_ROW_DOTS),
         (_ADVANTAGE_BODY, _ADVANTAGE_TRANSPOSE))),
    # (b) backup_pi, backup_opt, greedy
    Alternative(
        "backups and greedy as plain Python loops, greedy breaking at the first tied action",
        "backups",
        ((_BACKUP_PI_BODY, _BACKUP_PI_LOOPS), (_BACKUP_OPT_BODY, _BACKUP_OPT_LOOPS),
         (_GREEDY_BODY, _GREEDY_LOOPS))),
    Alternative(
        "backups written from scratch with einsum, greedy ties by np.isclose(rtol=0) and np.eye",
        "backups",
        ((_BACKUP_PI_BODY, _BACKUP_PI_EINSUM), (_BACKUP_OPT_BODY, _BACKUP_OPT_EINSUM),
         (_GREEDY_BODY, _GREEDY_ISCLOSE))),
    Alternative(
        "backup_pi over state-action pairs, backup_opt on live columns, greedy by argmin",
        "backups",
        ((_BACKUP_PI_BODY, _BACKUP_PI_PAIRS), (_BACKUP_OPT_BODY, _BACKUP_OPT_ALIVE_COLUMNS),
         (_GREEDY_BODY, _GREEDY_FIRST_NOT_BELOW))),
    Alternative(
        "greedy alone: the lowest tied index by np.minimum.at, an integer one-hot table",
        "backups",
        ((_GREEDY_BODY, _GREEDY_INTEGER_ONE_HOT),)),
    # (c) evaluate_exact, evaluate_iterative
    Alternative(
        "evaluation solving for Q over state-action pairs, iterating with inline einsum",
        "evaluation",
        ((_EVALUATE_EXACT_BODY, _EVALUATE_EXACT_PAIRS),
         (_EVALUATE_ITERATIVE_BODY, _EVALUATE_ITERATIVE_EINSUM))),
    Alternative(
        "evaluation by a matrix inverse built in loops, iterating with loops over (s, a)",
        "evaluation",
        ((_EVALUATE_EXACT_BODY, _EVALUATE_EXACT_INVERSE_LOOPS),
         (_EVALUATE_ITERATIVE_BODY, _EVALUATE_ITERATIVE_LOOPS))),
    Alternative(
        "evaluation by lstsq over non-terminal states, iterating by a matrix power",
        "evaluation",
        ((_EVALUATE_EXACT_BODY, _EVALUATE_EXACT_LSTSQ),
         (_EVALUATE_ITERATIVE_BODY, _EVALUATE_ITERATIVE_MATRIX_POWER))),
    # (d) value_iteration
    Alternative(
        "value iteration on an (S, A) table by calling backup_opt",
        "value_iteration",
        ((_VALUE_ITERATION_BODY, _VALUE_ITERATION_BACKUP_OPT),)),
    Alternative(
        "value iteration in a while loop, einsum backups, the max norm by np.linalg.norm",
        "value_iteration",
        ((_VALUE_ITERATION_BODY, _VALUE_ITERATION_WHILE_EINSUM),)),
    Alternative(
        "value iteration with Python loops over states and actions",
        "value_iteration",
        ((_VALUE_ITERATION_BODY, _VALUE_ITERATION_LOOPS),)),
    # (e) policy_iteration
    Alternative(
        "policy iteration on an action vector, stopping when the actions repeat",
        "policy_iteration",
        ((_POLICY_ITERATION_BODY, _POLICY_ITERATION_ACTIONS),)),
    Alternative(
        "policy iteration stopping when no action beats the policy's own by more than atol",
        "policy_iteration",
        ((_POLICY_ITERATION_BODY, _POLICY_ITERATION_NO_BETTER_ACTION),)),
    Alternative(
        "exact policy iteration stopping when the values stop improving",
        "policy_iteration",
        ((_POLICY_ITERATION_BODY, _POLICY_ITERATION_VALUES_STOP),)),
]


# float32, tried and left out (seed 0, direct): every check compares at 1e-8 (1e-7 for
# evaluate_exact) and float32 is off by about 1e-7 relative, so it fails everywhere, e.g.
#   q_from_v: "q_from_v(random(S=4, A=4, seed=0), gamma=0.9, v)[s=0, a=3] is 0.203373,
#   expected 0.203373. Q(s, a) = ..."
#   greedy (float32 rounds 1 + 1e-12 to 1): "greedy(q, atol=0.0)[s=1] picks action 1 with
#   q = 1, but action 2 has q = 1; pick argmax_a q[s, a]"
#   value_iteration: "history[2] = 0.414112, expected ||Q_3 - Q_2|| = 0.414112 ..."
# The rejection is right (the lab works in float64 throughout: tol = 1e-10, greedy's
# atol = 1e-8 and ties 1e-12 apart are below float32's resolution), but the messages print
# both numbers to 6 digits, so they read "is x, expected x" without naming precision.
