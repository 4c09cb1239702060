"""Finite MDPs as dense arrays, built from gymnasium's toy-text envs or drawn at random.

A :class:`TabularMDP` holds the whole model of a finite, discounted MDP (lecture 01):

* ``P[s, a, s']``: the probability of landing in ``s'`` after taking ``a`` in ``s``.
  Each ``P[s, a]`` sums to 1.
* ``R[s, a, s']``: the reward received on that transition, in the env's reward units.
* ``gamma``: the discount, in ``[0, 1]``.
* ``terminal[s]``: ``True`` where the episode ends on arrival. A terminal state absorbs: by
  convention its rows of ``P`` point back to itself with zero reward, so every backup leaves
  its value at 0 whatever the arrays say.
* ``initial[s]``: the initial-state distribution mu (S 18:21 calls it the start distribution).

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

__all__ = ["ACTIONS", "TabularMDP", "as_policy", "as_values", "evaluate_policy",
           "exact_policy_gradient", "make_gridworld", "one_hot", "optimal_q", "policy_values",
           "run_episodes", "sample_episodes", "softmax_policy", "state_visitation", "tiny_mdp",
           "uniform_policy"]


def _as_float_array(name: str, value: object, ndim: int) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {array.shape}")
    return array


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
        if self.initial is None:
            initial = (~terminal).astype(np.float64)
            initial = initial / initial.sum() if initial.sum() > 0 else \
                np.full(n_states, 1 / n_states)
        else:
            initial = _as_float_array("initial", self.initial, 1)
            if initial.shape != (n_states,) or not np.isclose(initial.sum(), 1.0):
                raise ValueError(
                    f"initial must be a distribution of shape ({n_states},), got shape "
                    f"{initial.shape} summing to {initial.sum():.4g}"
                )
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


def _transient_system(mdp: TabularMDP, pi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``I - gamma P_pi`` on the non-terminal states, and their indices."""
    live = np.flatnonzero(~mdp.terminal)
    p_pi = np.einsum("sa,sat->st", pi, mdp.P)[np.ix_(live, live)]
    system = np.eye(len(live)) - mdp.gamma * p_pi
    if np.linalg.cond(system) > 1e12:
        raise ValueError(
            f"the policy's values are infinite on {mdp.name}: with gamma = {mdp.gamma} some "
            "episodes never reach a terminal state. Use gamma < 1, or a policy and MDP in "
            "which every episode terminates")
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
    """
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
    until no entry moves by ``tol``. Lab 05 builds it; checks and lectures use this one."""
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
def make_gridworld(layout, slip: float = 0.2, step_reward: float = -0.04,
                   exit_rewards=None, gamma: float = 0.99) -> TabularMDP:
    """A gridworld MDP from a picture: one string per row, one letter per cell.

    Letters: ``S`` start, ``.`` floor, ``#`` wall, and any letter of ``exit_rewards``
    (default ``G`` +1 and ``P`` -1) a terminal cell that pays its reward on arrival. State
    ``s = row * n_cols + col``. Each action moves one cell in its direction with probability
    ``1 - slip`` and to each perpendicular side with ``slip / 2``; a move into a wall or off
    the grid stays put. Every step costs ``step_reward``. Walls are kept as states, marked
    terminal so that they hold value 0; nothing ever moves into them.

    Returns:
        A :class:`TabularMDP` with ``n_states = n_rows * n_cols`` and 4 actions (LEFT, DOWN,
        RIGHT, UP), starting at ``S``.
    """
    exit_rewards = {"G": 1.0, "P": -1.0} if exit_rewards is None else dict(exit_rewards)
    desc = np.array([list(row) for row in layout])
    n_rows, n_cols = desc.shape
    n_states = n_rows * n_cols
    moves = [(0, -1), (1, 0), (0, 1), (-1, 0)]  # (d_row, d_col) of LEFT, DOWN, RIGHT, UP
    P = np.zeros((n_states, 4, n_states))
    R = np.zeros((n_states, 4, n_states))
    for row in range(n_rows):
        for col in range(n_cols):
            s = row * n_cols + col
            for a in range(4):
                outcomes = ((a, 1 - slip), ((a + 1) % 4, slip / 2), ((a + 3) % 4, slip / 2))
                for direction, prob in outcomes:
                    r2, c2 = row + moves[direction][0], col + moves[direction][1]
                    if not (0 <= r2 < n_rows and 0 <= c2 < n_cols) or desc[r2, c2] == "#":
                        r2, c2 = row, col
                    s2 = r2 * n_cols + c2
                    P[s, a, s2] += prob
                    R[s, a, s2] = step_reward + exit_rewards.get(desc[r2, c2], 0.0)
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
