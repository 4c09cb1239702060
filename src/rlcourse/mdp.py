"""Finite MDPs as dense arrays, built from gymnasium's toy-text envs or drawn at random.

A :class:`TabularMDP` holds the whole model of a finite, discounted MDP (lecture 01):

* ``P[s, a, s']``: the probability of landing in ``s'`` after taking ``a`` in ``s``.
  Each ``P[s, a]`` sums to 1.
* ``R[s, a, s']``: the reward received on that transition, in the env's reward units.
* ``gamma``: the discount, in ``[0, 1]``.
* ``terminal[s]``: ``True`` where the episode ends on arrival. A terminal state absorbs: by
  convention its rows of ``P`` point back to itself with zero reward, so every backup leaves
  its value at 0 whatever the arrays say.
* ``initial[s]``: the initial-state distribution mu (S 17:57 introduces it beside the MDP).

Later labs (05, 06) run Bellman backups on these arrays, vectorized with numpy.

Also here, once, the oracles the checks and lectures share: :func:`evaluate_policy` (``V^pi``
and ``Q^pi`` by a linear solve), :func:`optimal_q` (``Q*`` by value iteration) and
:func:`exact_policy_gradient`; and the helpers of labs 05 and 06: policies as tables
(:func:`one_hot`, :func:`uniform_policy`), :func:`make_gridworld` and :func:`run_episodes`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rlcourse.portable import Portable

__all__ = ["ACTIONS", "SparseMDP", "TabularMDP", "as_policy", "as_values", "evaluate_policy",
           "exact_policy_gradient", "gridworld_path", "make_gridworld", "maze_layout", "one_hot",
           "optimal_q", "policy_values", "require_proper", "run_episodes", "sample_episodes",
           "softmax_policy", "state_visitation", "tiny_mdp", "uniform_policy"]


def _as_float_array(name: str, value: object, ndim: int) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {array.shape}")
    return array


def _initial_distribution(initial, terminal: np.ndarray) -> np.ndarray:
    """The start distribution mu: ``initial`` checked, or uniform over the non-terminal states
    (over all states if every one is terminal) when it is None."""
    n_states = terminal.shape[0]
    if initial is None:
        mu = (~terminal).astype(np.float64)
        return mu / mu.sum() if mu.sum() > 0 else np.full(n_states, 1 / n_states)
    mu = _as_float_array("initial", initial, 1)
    if mu.shape != (n_states,) or not np.isclose(mu.sum(), 1.0):
        raise ValueError(f"initial must be a distribution of shape ({n_states},), got shape "
                         f"{mu.shape} summing to {mu.sum():.4g}")
    return mu


@dataclass(frozen=True)
class TabularMDP(Portable):
    """A finite MDP ``(S, A, P, R, gamma, mu)`` with terminal states.

    Args:
        P: ``(n_states, n_actions, n_states)`` transition probabilities ``P[s, a, s']``.
        R: ``(n_states, n_actions, n_states)`` rewards ``R[s, a, s']``.
        gamma: discount factor in ``[0, 1]``.
        terminal: ``(n_states,)`` bool, ``True`` for states where the episode ends.
        initial: ``(n_states,)`` start distribution mu; uniform over non-terminal states if
            omitted.
        name: a label for plots and messages.

    Raises:
        ValueError: if shapes disagree, a row of ``P`` is not a distribution, or ``gamma`` is
            outside ``[0, 1]``.
    """

    P: np.ndarray
    R: np.ndarray
    gamma: float
    terminal: np.ndarray
    initial: np.ndarray = field(default=None)  # type: ignore[assignment]
    name: str = "mdp"

    def __post_init__(self) -> None:
        P = _as_float_array("P", self.P, 3)
        R = _as_float_array("R", self.R, 3)
        n_states, n_actions, n_next = P.shape
        if n_next != n_states:
            raise ValueError(
                f"P must have shape (n_states, n_actions, n_states), got {P.shape}: "
                f"the last axis ({n_next}) must equal the first ({n_states})"
            )
        if R.shape != P.shape:
            raise ValueError(f"R must have the same shape as P {P.shape}, got {R.shape}")
        if (P < 0).any() or not np.allclose(P.sum(axis=2), 1.0, atol=1e-8):
            bad = np.argwhere(~np.isclose(P.sum(axis=2), 1.0, atol=1e-8))
            where = f" (first bad row: P[{bad[0][0]}, {bad[0][1]}])" if len(bad) else ""
            raise ValueError(f"every P[s, a] must be a probability distribution over s'{where}")
        if not 0.0 <= float(self.gamma) <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {self.gamma}")
        terminal = np.asarray(self.terminal, dtype=bool)
        if terminal.shape != (n_states,):
            raise ValueError(f"terminal must have shape ({n_states},), got {terminal.shape}")
        # Terminal states absorb with zero reward, whatever the source arrays held.
        P = P.copy()
        R = R.copy()
        P[terminal] = 0.0
        for s in np.flatnonzero(terminal):
            P[s, :, s] = 1.0
        R[terminal] = 0.0
        initial = _initial_distribution(self.initial, terminal)
        for name, value in (("P", P), ("R", R), ("terminal", terminal), ("initial", initial)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "gamma", float(self.gamma))

    def portable_args(self) -> dict:
        """Rebuilds the same MDP on the other side of the grader's bridge."""
        return {"P": self.P, "R": self.R, "gamma": self.gamma, "terminal": self.terminal,
                "initial": self.initial, "name": self.name}

    @property
    def n_states(self) -> int:
        """Number of states ``|S|``."""
        return self.P.shape[0]

    @property
    def n_actions(self) -> int:
        """Number of actions ``|A|``."""
        return self.P.shape[1]

    def expected_reward(self) -> np.ndarray:
        """``r[s, a] = sum_s' P[s, a, s'] R[s, a, s']``, shape ``(n_states, n_actions)``."""
        return np.einsum("ijk,ijk->ij", self.P, self.R)

    def with_gamma(self, gamma: float) -> TabularMDP:
        """The same MDP with another discount."""
        return TabularMDP(self.P, self.R, gamma, self.terminal, self.initial, self.name)

    @classmethod
    def from_gym(cls, env: object, gamma: float = 0.99) -> TabularMDP:
        """Read the model of a gymnasium toy-text env (FrozenLake, CliffWalking, Taxi).

        These envs expose ``env.unwrapped.P[s][a]`` as a list of
        ``(probability, next_state, reward, terminated)`` tuples. A state is terminal when
        every transition into it is marked ``terminated``; the start distribution comes from
        ``env.unwrapped.initial_state_distrib``.

        Args:
            env: a gymnasium env, wrapped or not, with discrete observation and action spaces.
            gamma: discount factor.

        Raises:
            TypeError: if the env has no tabular model ``P``.
        """
        import gymnasium as gym

        base = getattr(env, "unwrapped", env)
        model = getattr(base, "P", None)
        if not isinstance(model, dict):
            raise TypeError(
                f"env must expose a tabular model env.unwrapped.P (FrozenLake, CliffWalking, "
                f"Taxi do), got {type(base).__name__} without one"
            )
        obs_space = getattr(env, "observation_space", None)
        act_space = getattr(env, "action_space", None)
        if not isinstance(obs_space, gym.spaces.Discrete) or not isinstance(
            act_space, gym.spaces.Discrete
        ):
            raise TypeError(
                "env must have Discrete observation and action spaces, got "
                f"{obs_space!r} and {act_space!r}"
            )
        n_states, n_actions = int(obs_space.n), int(act_space.n)
        P = np.zeros((n_states, n_actions, n_states))
        R = np.zeros((n_states, n_actions, n_states))
        into_terminal = np.zeros(n_states, dtype=bool)
        into_nonterminal = np.zeros(n_states, dtype=bool)
        for s in range(n_states):
            for a in range(n_actions):
                for prob, next_state, reward, terminated in model[s][a]:
                    P[s, a, next_state] += prob
                    # Several outcomes may share s'; keep the probability-weighted reward.
                    R[s, a, next_state] += prob * reward
                    if prob > 0:
                        if terminated:
                            into_terminal[next_state] = True
                        else:
                            into_nonterminal[next_state] = True
        with np.errstate(invalid="ignore", divide="ignore"):
            R = np.where(P > 0, R / np.where(P > 0, P, 1.0), 0.0)
        terminal = into_terminal & ~into_nonterminal
        initial = getattr(base, "initial_state_distrib", None)
        if initial is not None:
            initial = np.asarray(initial, dtype=np.float64)
            initial = initial / initial.sum()
        spec = getattr(env, "spec", None)
        name = spec.id if spec is not None else type(base).__name__
        return cls(P, R, gamma, terminal, initial, name)

    @classmethod
    def random(
        cls,
        n_states: int,
        n_actions: int,
        gamma: float = 0.9,
        seed: int = 0,
        n_terminal: int = 0,
        branching: int | None = None,
    ) -> TabularMDP:
        """A random MDP, the same for the same seed.

        Args:
            n_states: number of states (>= 1).
            n_actions: number of actions (>= 1).
            gamma: discount factor.
            seed: seed for numpy's ``default_rng``.
            n_terminal: how many of the last states are terminal.
            branching: if given, each ``(s, a)`` reaches at most this many next states.
        """
        for arg, value in (("n_states", n_states), ("n_actions", n_actions)):
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{arg} must be a positive integer, got {value!r}")
        if not 0 <= n_terminal < n_states:
            raise ValueError(f"n_terminal must lie in [0, n_states), got {n_terminal}")
        rng = np.random.default_rng(seed)
        P = rng.random((n_states, n_actions, n_states))
        if branching is not None:
            if branching < 1:
                raise ValueError(f"branching must be >= 1, got {branching}")
            ranks = np.argsort(rng.random(P.shape), axis=2)
            P = np.where(ranks < branching, P, 0.0)
        P /= P.sum(axis=2, keepdims=True)
        R = rng.normal(size=(n_states, n_actions, n_states))
        terminal = np.zeros(n_states, dtype=bool)
        if n_terminal:
            terminal[-n_terminal:] = True
        return cls(P, R, gamma, terminal, None, f"random(S={n_states}, A={n_actions}, seed={seed})")


# --------------------------------------------------------------------------------------------
# Softmax policies on a TabularMDP: exact values, visitation and the exact policy gradient
# (lecture 03). Labs 03 and 04 check sampled estimators against these.
# --------------------------------------------------------------------------------------------


def softmax_policy(logits: np.ndarray) -> np.ndarray:
    """``pi[s, a] = exp(logits[s, a]) / sum_b exp(logits[s, b])``, without overflow.

    Args:
        logits: ``(n_states, n_actions)`` the tabular policy's parameters theta.

    Returns:
        ``(n_states, n_actions)``, each row a distribution over actions.
    """
    logits = np.asarray(logits, dtype=np.float64)
    if logits.ndim != 2:
        raise ValueError(f"logits must have shape (n_states, n_actions), got {logits.shape}")
    shifted = np.exp(logits - logits.max(axis=1, keepdims=True))
    return shifted / shifted.sum(axis=1, keepdims=True)


def _check_logits(mdp: TabularMDP, logits) -> np.ndarray:
    logits = np.asarray(logits, dtype=np.float64)
    if logits.shape != (mdp.n_states, mdp.n_actions):
        raise ValueError(f"logits must have shape ({mdp.n_states}, {mdp.n_actions}) for "
                         f"{mdp.name}, got {logits.shape}")
    return logits


def _never_ending(mdp, support) -> np.ndarray:
    """The non-terminal states from which no path of ``support`` (a boolean or sparse
    ``(S, S)`` matrix, ``support[s, s'] != 0`` where ``s'`` can follow ``s``) reaches a
    terminal state: a search backwards from the terminal states, O(non-zeros)."""
    from scipy import sparse
    from scipy.sparse.csgraph import breadth_first_order

    n = mdp.n_states
    support = sparse.coo_array(support)
    keep = support.data != 0
    frm, to = support.row[keep], support.col[keep]
    live_edge = ~mdp.terminal[frm]
    terminals = np.flatnonzero(mdp.terminal)
    # Reversed edges s' -> s, plus a source node n pointing at every terminal state.
    src = np.concatenate([to[live_edge], np.full(terminals.size, n)])
    dst = np.concatenate([frm[live_edge], terminals])
    graph = sparse.csr_array((np.ones(src.size, dtype=np.int8), (src, dst)), shape=(n + 1, n + 1))
    reach = np.zeros(n + 1, dtype=bool)
    reach[breadth_first_order(graph, n, directed=True, return_predecessors=False)] = True
    return np.flatnonzero(~reach[:n] & ~mdp.terminal)


def _improper_message(mdp, never: np.ndarray) -> str:
    n_live = int((~mdp.terminal).sum())
    singular = "singular" if mdp.gamma == 1.0 else "nearly singular"
    return (f"the policy never reaches a terminal state at gamma = {mdp.gamma:g} from "
            f"{never.size} of the {n_live} non-terminal states of {mdp.name} (state "
            f"{int(never[0])} is one): its values there are infinite or undefined, and the "
            f"linear system (I - gamma P_pi) V = r_pi is {singular}. Use gamma < 1 or a proper "
            "policy, one under which every episode ends")


def require_proper(mdp, pi) -> None:
    """Refuse, at ``gamma = 1``, a policy under which some episode never ends.

    Then ``V^pi`` is infinite or undefined somewhere, and the Bellman equation's linear system
    is singular: ``np.linalg.solve`` may return garbage instead of raising, so call this
    before solving. Does nothing when ``gamma < 1 - 1e-9``, where the system is solvable and
    well enough conditioned (its condition number is at most ``(1 + gamma) / (1 - gamma)``);
    closer to 1, a never-ending policy's values are finite but too large to solve for.

    Args:
        mdp: a :class:`TabularMDP` or :class:`SparseMDP`.
        pi: ``(n_states, n_actions)`` action probabilities, or ``(n_states,)`` actions.

    Raises:
        ValueError: naming how many states never reach a terminal state, and one of them.
    """
    if mdp.gamma < 1.0 - 1e-9:
        return
    if isinstance(mdp, SparseMDP):
        support = mdp.policy_matrix(pi)
    else:
        pi = np.asarray(pi)
        if pi.shape == (mdp.n_states,) and np.issubdtype(pi.dtype, np.integer):
            pi = np.eye(mdp.n_actions)[pi]
        support = np.einsum("sa,sat->st", np.asarray(pi, dtype=np.float64) > 0, mdp.P > 0)
    never = _never_ending(mdp, support)
    if never.size:
        raise ValueError(_improper_message(mdp, never))


def _transient_system(mdp: TabularMDP, pi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``I - gamma P_pi`` on the non-terminal states, and their indices."""
    require_proper(mdp, pi)
    live = np.flatnonzero(~mdp.terminal)
    p_pi = np.einsum("sa,sat->st", pi, mdp.P)[np.ix_(live, live)]
    system = np.eye(len(live)) - mdp.gamma * p_pi
    if np.linalg.cond(system) > 1e12:
        raise ValueError(
            f"the linear system for the policy's values on {mdp.name} is ill-conditioned "
            f"(condition number above 1e12 at gamma = {mdp.gamma}): some episodes almost never "
            "reach a terminal state, so the values are huge and a solve would not be accurate. "
            "Use a smaller gamma, or a policy under which every episode ends")
    return system, live


def evaluate_policy(mdp: TabularMDP, pi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``V^pi`` and ``Q^pi`` of a policy table, by a linear solve.

    ``V = r_pi + gamma P_pi V`` on non-terminal states, ``V = 0`` on terminal ones, and
    ``Q[s, a] = r[s, a] + gamma sum_s' P[s, a, s'] V[s']`` (lecture 05's Bellman equation).

    Args:
        mdp: the MDP.
        pi: ``(n_states, n_actions)`` action probabilities per state, or ``(n_states,)`` the
            action of a deterministic policy.

    Returns:
        ``(v, q)``: ``(n_states,)`` and ``(n_states, n_actions)``.

    Raises:
        ValueError: where the values are infinite (with ``gamma = 1``, a policy under which
            some episodes never end).

    A :class:`SparseMDP` is evaluated by its sparse solve, :meth:`SparseMDP.evaluate`.
    """
    if isinstance(mdp, SparseMDP):
        return mdp.evaluate(pi)
    pi = np.asarray(pi)
    if pi.shape == (mdp.n_states,) and np.issubdtype(pi.dtype, np.integer):
        pi = np.eye(mdp.n_actions)[pi]
    if pi.shape != (mdp.n_states, mdp.n_actions):
        raise ValueError(f"pi should have shape ({mdp.n_states}, {mdp.n_actions}) (action "
                         f"probabilities) or ({mdp.n_states},) (actions), got {pi.shape}")
    system, live = _transient_system(mdp, pi)
    r_pi = (pi * mdp.expected_reward()).sum(axis=1)
    v = np.zeros(mdp.n_states)
    v[live] = np.linalg.solve(system, r_pi[live])
    q = mdp.expected_reward() + mdp.gamma * mdp.P @ v
    q[mdp.terminal] = 0.0
    return v, q


def optimal_q(mdp: TabularMDP, tol: float = 1e-12, max_iterations: int = 100_000) -> np.ndarray:
    """``Q*`` ``(n_states, n_actions)``: value iteration ``Q <- r + gamma P max Q`` from 0,
    until no entry moves by ``tol``. Lab 05 builds it; checks and lectures use this one.
    A :class:`SparseMDP` runs its own sparse :meth:`SparseMDP.value_iteration`."""
    if isinstance(mdp, SparseMDP):
        return mdp.value_iteration(tol, max_iterations)[0]
    reward = mdp.expected_reward()
    q = np.zeros((mdp.n_states, mdp.n_actions))
    for _ in range(max_iterations):
        q_next = reward + mdp.gamma * mdp.P @ q.max(axis=1)
        if np.max(np.abs(q_next - q)) < tol:
            return q_next
        q = q_next
    return q


def policy_values(mdp: TabularMDP, logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``V^pi`` and ``Q^pi`` of the softmax policy ``softmax(logits)``
    (:func:`evaluate_policy`).

    Returns:
        ``(v, q)``: ``(n_states,)`` and ``(n_states, n_actions)``.
    """
    return evaluate_policy(mdp, softmax_policy(_check_logits(mdp, logits)))


def state_visitation(mdp: TabularMDP, logits: np.ndarray) -> np.ndarray:
    """Discounted visitation ``d(s) = sum_t gamma^t Pr(s_t = s)`` from ``s_0 ~ mu``.

    Not normalized: with ``gamma = 1`` it is the expected number of visits per episode. Terminal
    states count 0, because no action is taken there.

    Returns:
        ``(n_states,)``.
    """
    pi = softmax_policy(_check_logits(mdp, logits))
    system, live = _transient_system(mdp, pi)
    d = np.zeros(mdp.n_states)
    d[live] = np.linalg.solve(system.T, mdp.initial[live])
    return d


def exact_policy_gradient(mdp: TabularMDP, logits: np.ndarray) -> tuple[float, np.ndarray]:
    """``eta(theta)`` and its exact gradient for the tabular softmax policy ``softmax(logits)``.

    The policy-gradient theorem (lecture 03):
    ``grad eta = sum_s d(s) sum_a pi(a|s) Q(s, a) grad log pi(a|s)``. With softmax logits,
    ``d log pi(a|s) / d logits[s, b] = 1[a = b] - pi(b|s)``, so the gradient is
    ``d(s) pi(a|s) A(s, a)`` at ``[s, a]``, where ``A = Q - V``.

    Args:
        mdp: the MDP; its ``gamma`` is the objective's discount (use 1 for the undiscounted
            episodic return, in an MDP where every episode terminates).
        logits: ``(n_states, n_actions)``.

    Returns:
        ``(eta, grad)``: ``eta = sum_s mu(s) V(s)``, a float, and ``grad`` of shape
        ``(n_states, n_actions)``.
    """
    logits = _check_logits(mdp, logits)
    pi = softmax_policy(logits)
    v, q = policy_values(mdp, logits)
    d = state_visitation(mdp, logits)
    eta = float(mdp.initial @ v)
    return eta, d[:, None] * pi * (q - v[:, None])


def tiny_mdp(gamma: float = 1.0) -> TabularMDP:
    """The small episodic MDP of lecture 03: three states in a line, then a terminal one.

    States 0, 1, 2 and a terminal state 3; every episode starts in 0. Action 0 ("safe")
    steps right with probability 0.8 and stays with 0.2, for a reward of -1 per step. Action 1
    ("risky") jumps straight to the terminal state with probability 0.3 for +2, or falls back
    to state 0 for -2. From state 2 action 0 reaches the terminal state for +3. Every policy
    terminates with probability 1, so ``gamma = 1`` is allowed.
    """
    n_states, n_actions = 4, 2
    P = np.zeros((n_states, n_actions, n_states))
    R = np.zeros_like(P)
    for s in range(3):
        P[s, 0, s + 1], P[s, 0, s] = 0.8, 0.2
        R[s, 0, s + 1], R[s, 0, s] = -1.0, -1.0
        P[s, 1, 3], P[s, 1, 0] = 0.3, 0.7
        R[s, 1, 3], R[s, 1, 0] = 2.0, -2.0
    R[2, 0, 3] = 3.0
    P[3, :, 3] = 1.0
    terminal = np.array([False, False, False, True])
    initial = np.array([1.0, 0.0, 0.0, 0.0])
    return TabularMDP(P, R, gamma, terminal, initial, "tiny chain")


def sample_episodes(mdp: TabularMDP, logits: np.ndarray, n_episodes: int,
                    rng: np.random.Generator, max_steps: int = 1000):
    """Run ``n_episodes`` of the softmax policy on the MDP's model, all at once.

    Each episode starts from ``mu`` and runs until it enters a terminal state
    (``terminated``) or has taken ``max_steps`` steps (``truncated``).

    Returns:
        A :class:`~rlcourse.sampling.Batch` whose ``obs`` are integer states, the episodes one
        after another in order.
    """
    from rlcourse.sampling import Batch

    logits = _check_logits(mdp, logits)
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, (int, np.integer)) \
            or n_episodes < 1:
        raise ValueError(f"n_episodes must be an int >= 1, got {n_episodes!r}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy Generator, got {type(rng).__name__}")
    pi = softmax_policy(logits)
    cum_pi = np.cumsum(pi, axis=1)
    cum_p = np.cumsum(mdp.P, axis=2)
    state = rng.choice(mdp.n_states, size=n_episodes, p=mdp.initial)
    alive = ~mdp.terminal[state]
    columns = {k: [] for k in ("episode", "obs", "actions", "rewards", "terminated",
                               "truncated", "next_obs", "timesteps")}
    for t in range(max_steps):
        if not alive.any():
            break
        idx = np.flatnonzero(alive)
        s = state[idx]
        a = np.minimum((rng.random(len(idx))[:, None] > cum_pi[s]).sum(axis=1), mdp.n_actions - 1)
        s_next = np.minimum((rng.random(len(idx))[:, None] > cum_p[s, a]).sum(axis=1),
                            mdp.n_states - 1)
        terminated = mdp.terminal[s_next]
        truncated = ~terminated & (t == max_steps - 1)
        for key, value in (("episode", idx), ("obs", s), ("actions", a),
                           ("rewards", mdp.R[s, a, s_next]), ("terminated", terminated),
                           ("truncated", truncated), ("next_obs", s_next),
                           ("timesteps", np.full(len(idx), t))):
            columns[key].append(value)
        state[idx] = s_next
        alive[idx] = ~terminated
    flat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in columns.items()}
    order = np.lexsort((flat["timesteps"], flat["episode"]))  # episode by episode, in time
    flat = {k: v[order] for k, v in flat.items()}
    ends = flat["terminated"] | flat["truncated"]
    episode_returns = np.add.reduceat(flat["rewards"], np.flatnonzero(
        np.r_[True, ends[:-1]])) if len(ends) else np.zeros(0)
    return Batch(obs=flat["obs"].astype(np.int64), actions=flat["actions"].astype(np.int64),
                 rewards=flat["rewards"].astype(np.float64),
                 terminated=flat["terminated"].astype(bool),
                 truncated=flat["truncated"].astype(bool),
                 next_obs=flat["next_obs"].astype(np.int64),
                 timesteps=flat["timesteps"].astype(np.int64),
                 episode_returns=np.asarray(episode_returns, dtype=np.float64))


# ---------------------------------------------------------------------------------------------
# Policies as tables, a gridworld, and episodes sampled from the model (labs and lectures 05-06)
# ---------------------------------------------------------------------------------------------


def one_hot(actions, n_actions: int) -> np.ndarray:
    """A deterministic policy as a table: ``pi[s, actions[s]] = 1``.

    Args:
        actions: ``(n_states,)`` integer action per state.
        n_actions: number of actions.

    Returns:
        ``(n_states, n_actions)`` float array with one 1 per row.
    """
    actions = np.asarray(actions)
    if actions.ndim != 1 or not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(f"actions must be a 1-D integer array, got {actions.dtype} "
                         f"{actions.shape}")
    if actions.size and (actions.min() < 0 or actions.max() >= n_actions):
        raise ValueError(f"actions must lie in [0, {n_actions}), got "
                         f"{actions.min()}..{actions.max()}")
    pi = np.zeros((actions.shape[0], n_actions))
    pi[np.arange(actions.shape[0]), actions] = 1.0
    return pi


def uniform_policy(mdp: TabularMDP) -> np.ndarray:
    """The policy that picks every action with probability ``1 / n_actions``."""
    return np.full((mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions)


def as_values(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a float64 array of ``shape``, or a ValueError naming ``name``."""
    array = np.asarray(value, dtype=np.float64)
    if array.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {array.shape}")
    return array


def as_policy(pi, n_states: int, n_actions: int) -> np.ndarray:
    """``pi`` as a float64 ``(n_states, n_actions)`` table of distributions, or a ValueError."""
    pi = as_values("pi", pi, (n_states, n_actions))
    if (pi < 0).any() or not np.allclose(pi.sum(axis=1), 1.0, atol=1e-8):
        bad = int(np.flatnonzero((pi < 0).any(axis=1) | ~np.isclose(pi.sum(axis=1), 1.0))[0])
        raise ValueError(f"every row pi[s] must be a distribution over actions; pi[{bad}] = "
                         f"{np.round(pi[bad], 4).tolist()}")
    return pi


ACTIONS = ("LEFT", "DOWN", "RIGHT", "UP")  # FrozenLake's numbering, used by the gridworld too
def _grid_transitions(desc: np.ndarray, slip: float) -> tuple[np.ndarray, ...]:
    """Every outcome of every move on a grid of letters, vectorized over the cells.

    Returns ``(s, a, s_next, prob)``, flat arrays with three entries per ``(s, a)`` (straight on,
    and the two perpendicular slips); duplicates of one ``(s, a, s')`` are to be summed.
    """
    if not 0.0 <= float(slip) <= 1.0:
        raise ValueError(f"slip must lie in [0, 1], got {slip}")
    n_rows, n_cols = desc.shape
    rows, cols = np.divmod(np.arange(n_rows * n_cols), n_cols)
    d_row, d_col = np.array([0, 1, 0, -1]), np.array([-1, 0, 1, 0])  # LEFT, DOWN, RIGHT, UP
    s_out, a_out, next_out, prob_out = [], [], [], []
    for a in range(4):
        for direction, prob in ((a, 1.0 - slip), ((a + 1) % 4, slip / 2), ((a + 3) % 4, slip / 2)):
            r2, c2 = rows + d_row[direction], cols + d_col[direction]
            inside = (0 <= r2) & (r2 < n_rows) & (0 <= c2) & (c2 < n_cols)
            r2, c2 = np.where(inside, r2, rows), np.where(inside, c2, cols)
            blocked = desc[r2, c2] == "#"  # a move into a wall or off the grid stays put
            r2, c2 = np.where(blocked, rows, r2), np.where(blocked, cols, c2)
            s_out.append(rows * n_cols + cols)
            a_out.append(np.full(rows.shape, a))
            next_out.append(r2 * n_cols + c2)
            prob_out.append(np.full(rows.shape, prob))
    return tuple(np.concatenate(x) for x in (s_out, a_out, next_out, prob_out))


def _grid_desc(layout) -> np.ndarray:
    desc = np.array([list(row) for row in layout]) if not isinstance(layout, np.ndarray) \
        else np.asarray(layout, dtype=str)
    if desc.ndim != 2 or desc.size == 0:
        raise ValueError("layout must be a non-empty list of equal-length strings (one per row) "
                         f"or a 2-D array of letters, got shape {desc.shape}")
    if not (desc == "S").any():
        raise ValueError("layout has no start cell 'S'")
    return desc


def make_gridworld(layout, slip: float = 0.2, step_reward: float = -0.04,
                   exit_rewards=None, gamma: float = 0.99) -> TabularMDP:
    """A gridworld MDP from a picture: one string per row, one letter per cell.

    Letters: ``S`` start, ``.`` floor, ``#`` wall, and any letter of ``exit_rewards``
    (default ``G`` +1 and ``P`` -1) a terminal cell that pays its reward on arrival. State
    ``s = row * n_cols + col``. Each action moves one cell in its direction with probability
    ``1 - slip`` and to each perpendicular side with ``slip / 2``; a move into a wall or off
    the grid stays put. Every step costs ``step_reward``. Walls are kept as states, marked
    terminal so that they hold value 0; nothing ever moves into them.

    :meth:`SparseMDP.gridworld` builds the same MDP sparsely, for grids of a million cells.

    Returns:
        A :class:`TabularMDP` with ``n_states = n_rows * n_cols`` and 4 actions (LEFT, DOWN,
        RIGHT, UP), starting at ``S``.
    """
    exit_rewards = {"G": 1.0, "P": -1.0} if exit_rewards is None else dict(exit_rewards)
    desc = _grid_desc(layout)
    n_rows, n_cols = desc.shape
    n_states = n_rows * n_cols
    s, a, s_next, prob = _grid_transitions(desc, slip)
    P = np.zeros((n_states, 4, n_states))
    np.add.at(P, (s, a, s_next), prob)
    arrival = step_reward + np.vectorize(lambda c: exit_rewards.get(c, 0.0), otypes=[float])(
        desc.ravel())
    R = np.where(P > 0, arrival, 0.0)  # the reward depends on the cell reached
    terminal = np.isin(desc, ["#", *exit_rewards]).ravel()
    initial = (desc == "S").ravel().astype(np.float64)
    return TabularMDP(P, R, gamma, terminal, initial / initial.sum(),
                      f"gridworld {n_rows}x{n_cols}")


def run_episodes(mdp: TabularMDP, pi: np.ndarray, n_episodes: int, max_steps: int,
                 seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Sample episodes of ``pi`` on the model, all at once.

    Each episode starts in ``s ~ mdp.initial`` and runs until a terminal state or
    ``max_steps`` steps (FrozenLake-v1 stops at 100).

    Returns:
        ``(returns, lengths)``, each ``(n_episodes,)``: the undiscounted total reward and the
        number of steps of every episode.
    """
    episode_rng = np.random.default_rng(seed)
    pi = as_policy(pi, mdp.n_states, mdp.n_actions)
    cum_pi, cum_P = np.cumsum(pi, axis=1), np.cumsum(mdp.P, axis=2)

    def draw(cumulative):  # inverse-CDF sampling, one draw per row; skips zero probabilities
        u = episode_rng.random(cumulative.shape[0]) * cumulative[:, -1]
        return (cumulative <= u[:, None]).sum(axis=1)

    states = episode_rng.choice(mdp.n_states, size=n_episodes, p=mdp.initial)
    returns, lengths = np.zeros(n_episodes), np.zeros(n_episodes, dtype=np.int64)
    running = ~mdp.terminal[states]
    for _ in range(max_steps):
        idx = np.flatnonzero(running)
        if idx.size == 0:
            break
        s = states[idx]
        a = draw(cum_pi[s])
        s_next = draw(cum_P[s, a])
        returns[idx] += mdp.R[s, a, s_next]
        lengths[idx] += 1
        states[idx] = s_next
        running[idx] = ~mdp.terminal[s_next]
    return returns, lengths


# --------------------------------------------------------------------------------------------
# Sparse MDPs: the same model in O(non-zeros) memory, for hundreds of thousands of states.
# A dense P holds S * A * S numbers; a gridworld's (s, a) reaches 3 of them.
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class SparseMDP:
    """A finite MDP stored sparsely: one CSR matrix of transitions and expected rewards.

    ``P[s * n_actions + a, s']`` is :class:`TabularMDP`'s ``P[s, a, s']`` with the first two
    axes merged, stored as a ``scipy.sparse.csr_array``; ``reward[s, a]`` is the expected
    reward ``r(s, a) = sum_s' P[s, a, s'] R[s, a, s']``, all that values and backups need.
    Memory is O(non-zeros): a 100 000-state gridworld takes about 20 MB, where the dense arrays
    would take 640 GB. Terminal states absorb with zero reward, as in :class:`TabularMDP`.

    Args:
        P: ``(n_states * n_actions, n_states)`` transition probabilities, any scipy sparse
            matrix or array (converted to CSR), each row a distribution.
        reward: ``(n_states, n_actions)`` expected rewards.
        gamma: discount factor in ``[0, 1]``.
        terminal: ``(n_states,)`` bool.
        initial: ``(n_states,)`` start distribution; uniform over non-terminal states if omitted.
        name: a label for plots and messages.

    Raises:
        ValueError: if shapes disagree, a row of ``P`` is not a distribution, or ``gamma`` is
            outside ``[0, 1]``.
    """

    P: object
    reward: np.ndarray
    gamma: float
    terminal: np.ndarray
    initial: np.ndarray = field(default=None)  # type: ignore[assignment]
    name: str = "sparse mdp"

    def __post_init__(self) -> None:
        from scipy import sparse

        if not sparse.issparse(self.P):
            raise TypeError(f"P must be a scipy sparse matrix of shape (n_states * n_actions, "
                            f"n_states), got {type(self.P).__name__}; TabularMDP takes dense "
                            "arrays, and SparseMDP.from_tabular converts one")
        reward = _as_float_array("reward", self.reward, 2)
        n_states, n_actions = reward.shape
        P = sparse.csr_array(self.P, dtype=np.float64)
        if P.shape != (n_states * n_actions, n_states):
            raise ValueError(f"P must have shape (n_states * n_actions, n_states) = "
                             f"({n_states * n_actions}, {n_states}) for reward of shape "
                             f"{reward.shape}, got {P.shape}")
        terminal = np.asarray(self.terminal, dtype=bool)
        if terminal.shape != (n_states,):
            raise ValueError(f"terminal must have shape ({n_states},), got {terminal.shape}")
        if not 0.0 <= float(self.gamma) <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {self.gamma}")
        P.sum_duplicates()
        sums = np.asarray(P.sum(axis=1)).ravel()
        if (P.data < 0).any() or not np.allclose(sums, 1.0, atol=1e-8):
            bad = np.flatnonzero(~np.isclose(sums, 1.0, atol=1e-8))
            row = int(bad[0]) if bad.size else int(np.flatnonzero(
                np.add.reduceat(P.data < 0, P.indptr[:-1]) if P.nnz else [0])[0])
            raise ValueError("every row of P must be a probability distribution over s' (first "
                             f"bad row: P[{row}], that is s = {row // n_actions}, "
                             f"a = {row % n_actions}, summing to {sums[row]:.6g})")
        if terminal.any():  # terminal states absorb: their rows point back to themselves
            pairs = np.repeat(terminal, n_actions)
            loops = sparse.csr_array(
                (np.ones(int(pairs.sum())), (np.flatnonzero(pairs),
                                             np.repeat(np.flatnonzero(terminal), n_actions))),
                shape=P.shape)
            P = sparse.csr_array(sparse.diags_array((~pairs).astype(np.float64)) @ P) + loops
            reward = np.where(terminal[:, None], 0.0, reward)
        P.eliminate_zeros()
        P.sort_indices()
        initial = _initial_distribution(self.initial, terminal)
        for array in (P.data, P.indices, P.indptr, reward, terminal, initial):
            array.setflags(write=False)
        for name, value in (("P", P), ("reward", reward), ("terminal", terminal),
                            ("initial", initial)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "gamma", float(self.gamma))

    # ---- shape and size --------------------------------------------------------------------

    @property
    def n_states(self) -> int:
        """Number of states ``|S|``."""
        return self.reward.shape[0]

    @property
    def n_actions(self) -> int:
        """Number of actions ``|A|``."""
        return self.reward.shape[1]

    @property
    def nbytes(self) -> int:
        """Bytes held by the model's arrays (the CSR matrix, rewards, terminal flags, mu)."""
        return int(self.P.data.nbytes + self.P.indices.nbytes + self.P.indptr.nbytes
                   + self.reward.nbytes + self.terminal.nbytes + self.initial.nbytes)

    def expected_reward(self) -> np.ndarray:
        """``r[s, a]``, shape ``(n_states, n_actions)``, as :meth:`TabularMDP.expected_reward`."""
        return self.reward

    def with_gamma(self, gamma: float) -> SparseMDP:
        """The same MDP with another discount."""
        return SparseMDP(self.P, self.reward, gamma, self.terminal, self.initial, self.name)

    # ---- building ----------------------------------------------------------------------------

    @classmethod
    def from_transitions(cls, n_states: int, n_actions: int, s, a, s_next, prob, reward,
                         gamma: float, terminal, initial=None, name: str = "sparse mdp"
                         ) -> SparseMDP:
        """Build from flat lists of outcomes: ``P[s, a, s_next] += prob``, with ``reward`` the
        reward of that outcome. Duplicates are summed, as in gymnasium's transition lists."""
        from scipy import sparse

        s, a, s_next = (np.asarray(x, dtype=np.int64) for x in (s, a, s_next))
        prob, reward = np.asarray(prob, dtype=np.float64), np.asarray(reward, dtype=np.float64)
        rows = s * n_actions + a
        P = sparse.csr_array((prob, (rows, s_next)), shape=(n_states * n_actions, n_states))
        r = np.bincount(rows, weights=prob * reward, minlength=n_states * n_actions)
        return cls(P, r.reshape(n_states, n_actions), gamma, terminal, initial, name)

    @classmethod
    def from_gym(cls, env: object, gamma: float = 0.99) -> SparseMDP:
        """Read a gymnasium toy-text env's model ``env.unwrapped.P`` straight into sparse form,
        with no dense array on the way; terminal states and mu as in
        :meth:`TabularMDP.from_gym`."""
        import gymnasium as gym

        base = getattr(env, "unwrapped", env)
        model = getattr(base, "P", None)
        obs_space, act_space = getattr(env, "observation_space", None), getattr(
            env, "action_space", None)
        if not isinstance(model, dict) or not isinstance(obs_space, gym.spaces.Discrete) \
                or not isinstance(act_space, gym.spaces.Discrete):
            raise TypeError("env must expose a tabular model env.unwrapped.P and Discrete spaces "
                            f"(FrozenLake, CliffWalking, Taxi do), got {type(base).__name__}")
        n_states, n_actions = int(obs_space.n), int(act_space.n)
        outcomes = [(s, a, prob, s2, reward, done) for s in range(n_states)
                    for a in range(n_actions) for prob, s2, reward, done in model[s][a]]
        s, a, prob, s2, reward, done = (np.array(x) for x in zip(*outcomes, strict=True))
        seen = prob > 0
        into_terminal = np.bincount(s2[seen & done.astype(bool)], minlength=n_states) > 0
        into_other = np.bincount(s2[seen & ~done.astype(bool)], minlength=n_states) > 0
        initial = getattr(base, "initial_state_distrib", None)
        if initial is not None:
            initial = np.asarray(initial, dtype=np.float64) / np.sum(initial)
        spec = getattr(env, "spec", None)
        return cls.from_transitions(n_states, n_actions, s, a, s2, prob, reward, gamma,
                                    into_terminal & ~into_other, initial,
                                    spec.id if spec is not None else type(base).__name__)

    @classmethod
    def from_tabular(cls, mdp: TabularMDP) -> SparseMDP:
        """The sparse form of a dense :class:`TabularMDP` (same values, same backups)."""
        from scipy import sparse

        P = sparse.csr_array(mdp.P.reshape(mdp.n_states * mdp.n_actions, mdp.n_states))
        return cls(P, mdp.expected_reward(), mdp.gamma, mdp.terminal, mdp.initial, mdp.name)

    def to_tabular(self, max_entries: int = 20_000_000) -> TabularMDP:
        """The dense :class:`TabularMDP`, for small MDPs and the lab's dense exercises.

        Only expected rewards are stored, so ``R[s, a, s']`` comes back as ``r(s, a)`` for
        every ``s'``: the same values and backups, not the same per-outcome rewards.

        Args:
            max_entries: refuse above this many entries per dense array (8 bytes each; the
                default is 160 MB per array, and ``P`` and ``R`` are two of them).

        Raises:
            MemoryError: above ``max_entries``.
        """
        size = self.n_states * self.n_actions * self.n_states
        if size > max_entries:
            raise MemoryError(f"{self.name} as dense arrays would hold {size:,} entries per "
                              f"array ({16 * size / 1e9:.1f} GB for P and R); keep it sparse, "
                              "or pass a larger max_entries")
        P = self.P.toarray().reshape(self.n_states, self.n_actions, self.n_states)
        R = np.broadcast_to(self.reward[:, :, None], P.shape)
        return TabularMDP(P, R, self.gamma, self.terminal, self.initial, self.name)

    @classmethod
    def gridworld(cls, layout, slip: float = 0.2, step_reward: float = -0.04,
                  exit_rewards=None, gamma: float = 0.99) -> SparseMDP:
        """:func:`make_gridworld`'s MDP, built sparsely: same letters, moves and rewards."""
        exit_rewards = {"G": 1.0, "P": -1.0} if exit_rewards is None else dict(exit_rewards)
        desc = _grid_desc(layout)
        n_rows, n_cols = desc.shape
        s, a, s_next, prob = _grid_transitions(desc, slip)
        arrival = np.full(desc.shape, float(step_reward))
        for letter, value in exit_rewards.items():
            arrival[desc == letter] += value
        terminal = np.isin(desc, ["#", *exit_rewards]).ravel()
        initial = (desc == "S").ravel().astype(np.float64)
        return cls.from_transitions(desc.size, 4, s, a, s_next, prob, arrival.ravel()[s_next],
                                    gamma, terminal, initial / initial.sum(),
                                    f"gridworld {n_rows}x{n_cols}")

    # ---- backups, evaluation, value and policy iteration ------------------------------------

    def _policy_table(self, pi) -> np.ndarray:
        pi = np.asarray(pi)
        if pi.shape == (self.n_states,) and np.issubdtype(pi.dtype, np.integer):
            if pi.min(initial=0) < 0 or pi.max(initial=0) >= self.n_actions:
                raise ValueError(f"actions must lie in [0, {self.n_actions}), got "
                                 f"{pi.min()}..{pi.max()}")
            return one_hot(pi, self.n_actions)
        return as_policy(pi, self.n_states, self.n_actions)

    def policy_matrix(self, pi):
        """``P_pi[s, s'] = sum_a pi(a|s) P[s, a, s']`` as a sparse ``(n_states, n_states)``
        matrix; ``pi`` is ``(n_states, n_actions)`` probabilities or ``(n_states,)`` actions."""
        from scipy import sparse

        table = self._policy_table(pi)
        S, A = self.n_states, self.n_actions
        weights = sparse.csr_array((table.ravel(), (np.repeat(np.arange(S), A),
                                                    np.arange(S * A))), shape=(S, S * A))
        weights.eliminate_zeros()
        return sparse.csr_array(weights @ self.P)

    def q_from_v(self, v: np.ndarray) -> np.ndarray:
        """``Q(s, a) = r(s, a) + gamma sum_s' P[s, a, s'] V(s')``, terminal ``s'`` worth 0."""
        v = as_values("v", v, (self.n_states,))
        return self.reward + self.gamma * (self.P @ np.where(self.terminal, 0.0, v)).reshape(
            self.n_states, self.n_actions)

    def backup(self, q: np.ndarray, pi=None) -> np.ndarray:
        """One synchronous backup of a ``(n_states, n_actions)`` table: ``B Q`` (the max over
        the next actions), or ``B^pi Q`` when a policy ``pi`` is given."""
        q = as_values("q", q, (self.n_states, self.n_actions))
        v = q.max(axis=1) if pi is None else (self._policy_table(pi) * q).sum(axis=1)
        return self.q_from_v(v)

    def evaluate(self, pi) -> tuple[np.ndarray, np.ndarray]:
        """Exact ``(V^pi, Q^pi)`` by one sparse linear solve over the non-terminal states.

        Raises:
            ValueError: at ``gamma = 1`` for a policy under which some episode never ends
                (:func:`require_proper`), or if the solve's residual shows it failed.
        """
        from scipy import sparse
        from scipy.sparse.linalg import spsolve

        table = self._policy_table(pi)
        require_proper(self, table)
        live = np.flatnonzero(~self.terminal)
        p_pi = self.policy_matrix(table)[live][:, live]
        system = sparse.csc_array(sparse.eye_array(live.size) - self.gamma * p_pi)
        r_pi = (table * self.reward).sum(axis=1)[live]
        v = np.zeros(self.n_states)
        with np.errstate(all="ignore"):
            v[live] = spsolve(system, r_pi)
        residual = np.abs(system @ v[live] - r_pi).max(initial=0.0)
        if not np.isfinite(v).all() or residual > 1e-8 * (1 + np.abs(r_pi).max(initial=0.0)):
            raise ValueError(f"the sparse solve for V^pi on {self.name} failed (residual "
                             f"{residual:.2g} at gamma = {self.gamma}): the system is singular "
                             "or ill-conditioned. Use a smaller gamma, or a policy under which "
                             "every episode ends")
        return v, self.q_from_v(v)

    def value_iteration(self, tol: float = 1e-10, max_iterations: int = 100_000
                        ) -> tuple[np.ndarray, np.ndarray]:
        """``Q <- B Q`` from 0 until a backup moves no entry by ``tol`` (lab 05's rule).

        Each backup is one sparse matrix-vector product, O(non-zeros).

        Returns:
            ``(q, history)``: ``(n_states, n_actions)`` the last iterate, and the max-norm
            change of every backup, in order.
        """
        from scipy import sparse

        S, A = self.n_states, self.n_actions
        # Rows reordered action-major, (a, s), so the max over actions runs along long rows;
        # terminal columns zeroed once, so a terminal s' adds nothing.
        order = (np.arange(S)[None, :] * A + np.arange(A)[:, None]).ravel()
        discounted = sparse.csr_array(self.gamma * self.P[order] @ sparse.diags_array(
            (~self.terminal).astype(np.float64)))
        r = self.reward.T.ravel()
        q = np.zeros(S * A)
        history = []
        for _ in range(int(max_iterations)):
            q_next = r + discounted @ q.reshape(A, S).max(axis=0)
            change = float(np.abs(q_next - q).max())
            history.append(change)
            q = q_next
            if change < tol:
                break
        return q.reshape(A, S).T.copy(), np.array(history)

    def policy_iteration(self, pi=None, max_iterations: int = 1000
                         ) -> tuple[np.ndarray, np.ndarray, int]:
        """Exact policy iteration: sparse evaluation, greedy improvement (lowest index among
        ties within 1e-9), until the policy is stable.

        Args:
            pi: ``(n_states,)`` starting actions; the greedy policy of ``r(s, a)`` if None. At
                ``gamma = 1`` it must be proper, or evaluation raises.
            max_iterations: the most evaluations to run.

        Returns:
            ``(actions, q, n_evaluations)``.
        """
        actions = self.reward.argmax(axis=1) if pi is None else np.asarray(pi, dtype=np.int64)
        for n in range(1, int(max_iterations) + 1):
            q = self.evaluate(actions)[1]
            best = q.max(axis=1, keepdims=True)
            improved = np.argmax(q >= best - 1e-9, axis=1)
            keep = q[np.arange(self.n_states), actions] >= best[:, 0] - 1e-9
            improved = np.where(keep, actions, improved)  # change only where strictly better
            if np.array_equal(improved, actions):
                return actions, q, n
            actions = improved
        return actions, q, int(max_iterations)


def maze_layout(n_rows: int, n_cols: int, seed: int = 0, loops: float = 0.1) -> np.ndarray:
    """A random maze as a grid of letters for :meth:`SparseMDP.gridworld`.

    A depth-first carve over ``n_rows x n_cols`` rooms gives a perfect maze (one path between
    any two rooms); then a fraction ``loops`` of the remaining inner walls is knocked down, so
    that there are shortcuts. ``S`` is the top-left room, ``G`` the bottom-right.

    Returns:
        ``(2 n_rows + 1, 2 n_cols + 1)`` array of ``'#'``, ``'.'``, ``'S'``, ``'G'``.
    """
    if n_rows < 1 or n_cols < 1:
        raise ValueError(f"a maze needs at least one room, got {n_rows} x {n_cols}")
    rng = np.random.default_rng(seed)
    grid = np.full((2 * n_rows + 1, 2 * n_cols + 1), "#")
    grid[1::2, 1::2] = "."
    seen = np.zeros((n_rows, n_cols), dtype=bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    steps = ((0, 1), (1, 0), (0, -1), (-1, 0))
    while stack:
        r, c = stack[-1]
        options = [(r + dr, c + dc) for dr, dc in steps if 0 <= r + dr < n_rows
                   and 0 <= c + dc < n_cols and not seen[r + dr, c + dc]]
        if not options:
            stack.pop()
            continue
        r2, c2 = options[rng.integers(len(options))]
        grid[r + r2 + 1, c + c2 + 1] = "."  # the wall between the two rooms
        seen[r2, c2] = True
        stack.append((r2, c2))
    inner = np.zeros(grid.shape, dtype=bool)  # walls between two rooms, still standing
    inner[1:-1:2, 2:-1:2] = True
    inner[2:-1:2, 1:-1:2] = True
    walls = np.argwhere(inner & (grid == "#"))
    knock = walls[rng.random(len(walls)) < loops]
    grid[knock[:, 0], knock[:, 1]] = "."
    grid[1, 1], grid[-2, -2] = "S", "G"
    return grid


def gridworld_path(layout, actions, max_steps: int | None = None) -> list[tuple[int, int]]:
    """The cells a gridworld policy *intends* to visit from ``S``: each state's action taken
    without slipping, until an exit letter, a wall bump, a revisited cell or ``max_steps``.

    Args:
        layout: the gridworld's letters (as for :func:`make_gridworld`).
        actions: ``(n_rows * n_cols,)`` an action per state (0 LEFT, 1 DOWN, 2 RIGHT, 3 UP).
        max_steps: the most moves to follow; the number of cells if None.

    Returns:
        ``[(row, col), ...]`` from the start cell to where the path stops.
    """
    desc = _grid_desc(layout)
    actions = np.asarray(actions).ravel()
    n_rows, n_cols = desc.shape
    if actions.shape != (desc.size,):
        raise ValueError(f"actions must have one entry per cell ({desc.size}), got {actions.shape}")
    moves = ((0, -1), (1, 0), (0, 1), (-1, 0))
    row, col = (int(x[0]) for x in np.nonzero(desc == "S"))
    path, seen = [(row, col)], {(row, col)}
    for _ in range(desc.size if max_steps is None else int(max_steps)):
        if desc[row, col] not in ".S":
            break
        d_row, d_col = moves[int(actions[row * n_cols + col])]
        r2, c2 = row + d_row, col + d_col
        if not (0 <= r2 < n_rows and 0 <= c2 < n_cols) or desc[r2, c2] == "#" or (r2, c2) in seen:
            break
        row, col = r2, c2
        path.append((row, col))
        seen.add((row, col))
    return path
