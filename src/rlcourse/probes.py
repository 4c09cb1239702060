"""The helpers that checks hand to student code: policies, objectives, recorders, envs.

Everything here is rebuilt in the student's kernel while a submission is graded (see
:mod:`rlcourse.portable`), so this module must import in the grading sandbox and hold no
answers: no reference solution and no definition of a mistake, only the objects an exercise
is run on. The objectives of lab 02 carry the closed-form gradients of their expectations,
which the lab itself shows beside the students' estimates.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from rlcourse.portable import Portable, fail

# ---------------------------------------------------------------------------------------------
# lab 01: rollouts, returns and the cross-entropy method
# ---------------------------------------------------------------------------------------------


# A hand-tuned linear controller that keeps CartPole's pole up for 500 steps from every start
# we tried; used where a case needs an episode that is only ever cut off, never ended.
BALANCE_WEIGHTS = np.array([0.0, 0.5, 1.0, 1.5])


# A deterministic FrozenLake-4x4 policy, one action per state (0 left, 1 down, 2 right, 3 up).
# On the slippery lake it reaches the goal in about 3 of 4 episodes.
FROZEN_LAKE_POLICY = np.array([0, 3, 3, 3, 0, 0, 0, 0, 3, 1, 0, 0, 0, 2, 1, 0])


def balancing_policy(obs: np.ndarray) -> int:
    """Push the cart towards where the pole is falling (0 left, 1 right)."""
    return int(np.asarray(obs) @ BALANCE_WEIGHTS > 0)


def push_right_policy(obs: np.ndarray) -> int:
    """Always push right: the pole falls within a few dozen steps."""
    return 1


def frozen_lake_policy(obs: int) -> int:
    """The fixed table :data:`FROZEN_LAKE_POLICY`."""
    return int(FROZEN_LAKE_POLICY[int(obs)])


class TablePolicy(Portable):
    """A deterministic tabular policy: ``action = table[obs]``."""

    def __init__(self, table):
        self.table = np.asarray(table, dtype=np.int64)

    def portable_args(self) -> dict:
        return {"table": self.table}

    def __call__(self, obs) -> int:
        return int(self.table[int(obs)])


class LinearFeedbackPolicy(Portable):
    """A continuous controller ``action = clip([obs . gains], low, high)``, shape ``(1,)``."""

    def __init__(self, gains, low: float, high: float):
        self.gains = np.asarray(gains, dtype=np.float64)
        self.low, self.high = float(low), float(high)

    def portable_args(self) -> dict:
        return {"gains": self.gains, "low": self.low, "high": self.high}

    def __call__(self, obs) -> np.ndarray:
        return np.clip(np.array([np.asarray(obs) @ self.gains]), self.low, self.high)


class ConstantPolicy(Portable):
    """Always the same discrete action."""

    def __init__(self, action: int):
        self.action = int(action)

    def portable_args(self) -> dict:
        return {"action": self.action}

    def __call__(self, obs) -> int:
        return self.action


class RecordingPolicy(Portable):
    """Wraps a policy and records every observation it is shown.

    With ``limit`` (a rollout's ``max_steps``), asking for one action more than that fails at
    once, so a rollout that ignores ``max_steps`` on an env that never ends stops with a
    message instead of running forever.
    """

    sync = ("seen",)

    def __init__(self, policy: Callable, limit: int | None = None):
        self.policy = policy
        self.limit = None if limit is None else int(limit)
        self.seen: list[np.ndarray] = []

    def portable_args(self) -> dict:
        return {"policy": self.policy, "limit": self.limit}

    def __call__(self, obs):
        if self.limit is not None and len(self.seen) >= self.limit:
            fail(f"`rollout` must stop at `truncated` too: it asked the policy for action "
                 f"{len(self.seen) + 1} with max_steps={self.limit}", "ignores_max_steps")
        self.seen.append(np.array(obs, copy=True))
        return self.policy(obs)


def make_env(env_id: str, **kwargs):
    """``gymnasium.make`` with the course's defaults."""
    return gym.make(env_id, **kwargs)


class RecordSeeds(gym.Wrapper, Portable):
    """An env that logs the seed of every ``reset``, to check which episodes were run."""

    sync = ("reset_seeds",)

    def __init__(self, env_id: str, env_kwargs: dict | None = None):
        super().__init__(make_env(env_id, **(env_kwargs or {})))
        self.env_id, self.env_kwargs = env_id, dict(env_kwargs or {})
        self.reset_seeds: list[int | None] = []

    def portable_args(self) -> dict:
        return {"env_id": self.env_id, "env_kwargs": self.env_kwargs}

    def reset(self, *, seed=None, options=None):
        self.reset_seeds.append(seed)
        return self.env.reset(seed=seed, options=options)


class CountingQuadratic(Portable):
    """f(theta) = -||theta - c||^2, with a call counter; its maximum is at c."""

    sync = ("calls",)

    def __init__(self, center: np.ndarray):
        self.center = np.asarray(center, dtype=np.float64)
        self.calls = 0

    def portable_args(self) -> dict:
        return {"center": self.center}

    def __call__(self, theta) -> float:
        self.calls += 1
        theta = np.asarray(theta, dtype=np.float64)
        if theta.shape != self.center.shape:
            fail(f"the objective was called with theta of shape {theta.shape}; expected "
                 f"{self.center.shape}, one parameter vector per call")
        return -float(np.sum((theta - self.center) ** 2))


class RecordingQuadratic(CountingQuadratic):
    """:class:`CountingQuadratic` that also keeps every ``theta`` it was called with, in order,
    so a check can replay a search iteration by iteration."""

    sync = ("calls", "seen")

    def __init__(self, center: np.ndarray):
        super().__init__(center)
        self.seen: list = []

    def __call__(self, theta) -> float:
        value = super().__call__(theta)
        self.seen.append(np.asarray(theta, dtype=np.float64).copy())
        return value


class CartPoleReturn(Portable):
    """The return of the linear policy ``a = [obs . w + b > 0]`` on one CartPole-v1 episode."""

    sync = ("calls",)

    def __init__(self, seed: int, max_steps: int = 500):
        self.env = make_env("CartPole-v1")
        self.seed = seed
        self.max_steps = max_steps
        self.calls = 0

    def portable_args(self) -> dict:
        return {"seed": self.seed, "max_steps": self.max_steps}

    def episode(self, theta: np.ndarray, seed: int) -> float:
        theta = np.asarray(theta, dtype=np.float64)
        obs, _ = self.env.reset(seed=seed)
        total = 0.0
        for _ in range(self.max_steps):
            action = int(obs @ theta[:-1] + theta[-1] > 0)
            obs, reward, terminated, truncated, _ = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return total

    def __call__(self, theta) -> float:
        self.calls += 1
        return self.episode(theta, 1_000_003 * self.seed + self.calls)

    def close(self) -> None:
        self.env.close()

# ---------------------------------------------------------------------------------------------
# lab 02: objectives with closed-form gradients of their expectations
# ---------------------------------------------------------------------------------------------


def _is_torch(x) -> bool:
    return type(x).__module__.split(".")[0] == "torch"


def _is_module(x) -> bool:
    """Whether ``x`` is a torch module, of torch's own classes or of a subclass defined
    anywhere (the course's policies, a student's network)."""
    import sys

    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.nn.Module)


def _as_float_rows(x, dim: int) -> np.ndarray:
    if _is_torch(x):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64).reshape(-1, dim)


class GaussianObjective(Portable):
    """A function ``f`` of points ``x`` of shape ``(n, d)`` (or one point ``(d,)``) that records
    where it was evaluated, with the closed-form gradient of ``E[f(x)]`` for a diagonal Gaussian.

    ``f(x)`` takes numpy arrays (returns numpy) or torch tensors (returns a tensor that autograd
    can differentiate with respect to ``x``). Subclasses define ``_value``, ``grad_x`` and
    ``exact_gradient``.

    Attributes:
        n_calls: how many times ``f`` was called.
        n_points: how many points (rows) it saw in all.
        n_distinct: how many different points it saw.
        point_sum, point_sq_sum: ``(d,)`` sums of the points and of their squares.
    """

    sync = ("n_calls", "n_points", "n_distinct", "point_sum", "point_sq_sum")
    name = "f"

    def __init__(self, dim: int):
        self.dim = int(dim)
        self.n_calls = 0
        self.n_points = 0
        self.n_distinct = 0
        self.point_sum = np.zeros(self.dim)
        self.point_sq_sum = np.zeros(self.dim)
        self._seen: set[bytes] = set()

    def fresh(self) -> GaussianObjective:
        """The same function with its records cleared."""
        return type(self)(**self.portable_args())

    def _record(self, x) -> None:
        rows = _as_float_rows(x, self.dim)
        self.n_calls += 1
        self.n_points += rows.shape[0]
        self._seen.update(row.tobytes() for row in rows)
        self.n_distinct = len(self._seen)
        self.point_sum = self.point_sum + rows.sum(axis=0)
        self.point_sq_sum = self.point_sq_sum + (rows**2).sum(axis=0)

    def __call__(self, x):
        if not _is_torch(x):
            x = np.asarray(x, dtype=np.float64)
        if x.shape[-1:] != (self.dim,):
            fail(f"{self.name} was called with an array of shape {tuple(x.shape)}; it takes points "
                 f"of shape (n, {self.dim}), one row per sample")
        self._record(x)
        return self._value(x)

    def value(self, x: np.ndarray) -> np.ndarray:
        """``f(x)`` for ``(n, d)`` numpy points, without recording: ``(n,)``."""
        return np.asarray(self._value(np.asarray(x, dtype=np.float64)), dtype=np.float64)

    def _value(self, x):
        raise NotImplementedError

    def grad_x(self, x: np.ndarray) -> np.ndarray:
        """``grad_x f(x)`` for ``(n, d)`` points: ``(n, d)``."""
        raise NotImplementedError

    def exact_gradient(self, mean: np.ndarray, log_std: np.ndarray) -> np.ndarray:
        """``(2d,)``: the gradient of ``E[f(x)]``, ``x ~ N(mean, diag(exp(log_std))^2)``, with
        respect to ``mean`` then ``log_std``."""
        raise NotImplementedError


def _like(x, array: np.ndarray):
    """``array`` as a tensor matching ``x`` when ``x`` is a tensor, else as is."""
    if _is_torch(x):
        import torch

        return torch.as_tensor(array, dtype=x.dtype, device=x.device)
    return array


class Linear(GaussianObjective):
    """``f(x) = weights . x + bias``; ``grad_mean E[f] = weights``, ``grad_log_std E[f] = 0``."""

    name = "linear f"

    def __init__(self, weights, bias: float = 0.0):
        self.weights = np.asarray(weights, dtype=np.float64)
        self.bias = float(bias)
        super().__init__(self.weights.shape[0])

    def portable_args(self) -> dict:
        return {"weights": self.weights, "bias": self.bias}

    def _value(self, x):
        return (x * _like(x, self.weights)).sum(-1) + self.bias

    def grad_x(self, x):
        return np.broadcast_to(self.weights, np.shape(x)).copy()

    def exact_gradient(self, mean, log_std):
        return np.concatenate([self.weights, np.zeros_like(self.weights)])


class Quadratic(GaussianObjective):
    """``f(x) = sum_i w_i (x_i - c_i)^2``.

    ``E[f] = sum_i w_i ((mu_i - c_i)^2 + sigma_i^2)``, so ``grad_mu = 2 w (mu - c)`` and
    ``grad_log_sigma = 2 w sigma^2``.
    """

    name = "quadratic f"

    def __init__(self, weights, center):
        self.weights = np.asarray(weights, dtype=np.float64)
        self.center = np.asarray(center, dtype=np.float64)
        super().__init__(self.weights.shape[0])

    def portable_args(self) -> dict:
        return {"weights": self.weights, "center": self.center}

    def _value(self, x):
        return (_like(x, self.weights) * (x - _like(x, self.center)) ** 2).sum(-1)

    def grad_x(self, x):
        return 2 * self.weights * (np.asarray(x) - self.center)

    def exact_gradient(self, mean, log_std):
        std = np.exp(log_std)
        return np.concatenate([2 * self.weights * (mean - self.center),
                               2 * self.weights * std**2])


class Cosine(GaussianObjective):
    """``f(x) = sum_i cos(omega_i x_i)``.

    ``E[cos(omega x)] = cos(omega mu) exp(-omega^2 sigma^2 / 2)``, so
    ``grad_mu = -omega sin(omega mu) e^(-omega^2 sigma^2 / 2)`` and
    ``grad_log_sigma = -omega^2 sigma^2 cos(omega mu) e^(-omega^2 sigma^2 / 2)``.
    """

    name = "cosine f"

    def __init__(self, omega):
        self.omega = np.asarray(omega, dtype=np.float64)
        super().__init__(self.omega.shape[0])

    def portable_args(self) -> dict:
        return {"omega": self.omega}

    def _value(self, x):
        if _is_torch(x):
            import torch

            return torch.cos(x * _like(x, self.omega)).sum(-1)
        return np.cos(x * self.omega).sum(-1)

    def grad_x(self, x):
        return -self.omega * np.sin(np.asarray(x) * self.omega)

    def exact_gradient(self, mean, log_std):
        var = np.exp(2 * log_std)
        damp = np.exp(-0.5 * self.omega**2 * var)
        return np.concatenate([-self.omega * np.sin(self.omega * mean) * damp,
                               -self.omega**2 * var * np.cos(self.omega * mean) * damp])


def tail_probability(threshold: float, mean: float, log_std: float) -> float:
    """``P(x > threshold)`` for ``x ~ N(mean, exp(log_std)^2)``, written with ``erfc``."""
    return 0.5 * math.erfc((threshold - mean) / (math.exp(log_std) * math.sqrt(2.0)))


class Step(GaussianObjective):
    """``f(x) = 1 if x_0 > threshold else 0``: discontinuous, and flat everywhere else.

    With torch input it returns ``(x_0 > threshold) + 0 * x_0``: the derivative of a step is 0
    wherever it exists, and keeping ``x`` in the graph makes autograd report that 0 instead of
    an error.
    """

    name = "step f"

    def __init__(self, threshold: float, dim: int = 1):
        self.threshold = float(threshold)
        super().__init__(dim)

    def portable_args(self) -> dict:
        return {"threshold": self.threshold, "dim": self.dim}

    def _value(self, x):
        first = x[..., 0]
        if _is_torch(x):
            return (first > self.threshold).to(x.dtype) + 0.0 * first
        return (first > self.threshold).astype(np.float64)

    def grad_x(self, x):
        return np.zeros(np.shape(x))

    def exact_gradient(self, mean, log_std):
        """Finite differences of :func:`tail_probability` (the first coordinate only)."""
        out = np.zeros(2 * self.dim)
        h = 1e-6
        c, mu, ls = self.threshold, float(mean[0]), float(log_std[0])
        out[0] = (tail_probability(c, mu + h, ls) - tail_probability(c, mu - h, ls)) / (2 * h)
        out[self.dim] = (tail_probability(c, mu, ls + h)
                         - tail_probability(c, mu, ls - h)) / (2 * h)
        return out


class RewardTable(Portable):
    """``f(a) = rewards[a]`` for actions ``a`` in ``0..k-1``; records how often each was seen.

    For ``a ~ softmax(logits)``, ``E[f] = sum_a pi_a r_a`` and its gradient with respect to the
    logits is ``pi * (r - pi . r)``.

    Attributes:
        n_calls: how many times ``f`` was called.
        counts: ``(k,)`` how many times each action was passed in.
    """

    sync = ("n_calls", "counts")
    name = "reward table f"

    def __init__(self, rewards):
        self.rewards = np.asarray(rewards, dtype=np.float64)
        self.n_calls = 0
        self.counts = np.zeros(self.rewards.shape[0], dtype=np.int64)

    def portable_args(self) -> dict:
        return {"rewards": self.rewards}

    def fresh(self) -> RewardTable:
        return RewardTable(self.rewards)

    def __call__(self, actions):
        if _is_torch(actions):
            actions = actions.detach().cpu().numpy()
        actions = np.asarray(actions)
        if not np.issubdtype(actions.dtype, np.integer):
            fail(f"the reward table f was called with {actions.dtype} values; pass integer "
                 "actions (indices 0..k-1)")
        k = self.rewards.shape[0]
        if actions.size and (actions.min() < 0 or actions.max() >= k):
            fail(f"the reward table f was called with action {int(actions.max())}; actions run "
                 f"from 0 to {k - 1}")
        self.n_calls += 1
        self.counts = self.counts + np.bincount(actions.reshape(-1), minlength=k)
        return self.rewards[actions]

    def exact_gradient(self, logits: np.ndarray) -> np.ndarray:
        probs = softmax(logits)
        return probs * (self.rewards - probs @ self.rewards)

    def per_sample_std(self, logits: np.ndarray) -> np.ndarray:
        """``(k,)``: the exact standard deviation of one term ``r_a (onehot(a) - pi)``."""
        probs = softmax(logits)
        terms = self.rewards[:, None] * (np.eye(probs.shape[0]) - probs)  # row a: the term for a
        mean = probs @ terms
        return np.sqrt(np.maximum(probs @ terms**2 - mean**2, 0.0))


def softmax(logits: np.ndarray) -> np.ndarray:
    """``softmax`` over the last axis, with the max subtracted first."""
    shifted = np.asarray(logits, dtype=np.float64) - np.max(logits, axis=-1, keepdims=True)
    e = np.exp(shifted)
    return e / e.sum(axis=-1, keepdims=True)

# ---------------------------------------------------------------------------------------------
# lab 03: batch collection
# ---------------------------------------------------------------------------------------------


class HashPolicy(Portable):
    """A deterministic policy whose action is a pseudo-random function of the observation.

    Its answers look random, so episodes vary, yet anyone can recompute them from ``obs``.
    ``n_calls`` counts ``act`` calls.
    """

    sync = ("n_calls",)

    def __init__(self, n_actions: int = 0, low: float = -1.0, high: float = 1.0, act_dim: int = 0):
        self.n_actions, self.low, self.high, self.act_dim = int(n_actions), low, high, int(act_dim)
        self.n_calls = 0

    def portable_args(self) -> dict:
        return {"n_actions": self.n_actions, "low": self.low, "high": self.high,
                "act_dim": self.act_dim}

    def action(self, obs):
        digest = np.asarray(obs, dtype=np.float64).ravel()
        u = (np.abs(np.sin(digest @ np.arange(1, digest.size + 1) * 1000.0)))
        if self.n_actions:
            return int(u * 997) % self.n_actions
        return np.full(self.act_dim, self.low + (self.high - self.low) * u, dtype=np.float32)

    def act(self, obs):
        self.n_calls += 1
        return self.action(obs)

# ---------------------------------------------------------------------------------------------
# Probes: run student functions in the kernel, many times or in a recorded order
# ---------------------------------------------------------------------------------------------
# A check hands a probe to ``rlcourse.bridge.in_kernel`` and calls one of its methods. In a
# notebook the probe runs right there; under the grader it is rebuilt in the student's kernel,
# beside the student's functions, and only its answer (plain data) travels back. Use one
# where a check needs what a single call over the bridge cannot show: what a function changed
# in place, thousands of draws from one Generator, the order of calls across an env and a
# policy, or what a training loop passed to its parts.


class Mutates(Portable):
    """``fn(*args)``, answered with the arguments as they are after the call.

    Over the bridge the arguments are the kernel's copies, so a check that needs to see what
    the function changed in place (a table updated by ``q[s, a] += ...``) reads them here.
    """

    def __init__(self, fn: Callable, args: tuple):
        self.fn, self.args = fn, tuple(args)

    def portable_args(self) -> dict:
        return {"fn": self.fn, "args": self.args}

    def run(self) -> tuple:
        """``(fn(*args), args)``."""
        return self.fn(*self.args), self.args


_BORROWED = "_rlcourse_borrowed"  # where Borrow keeps the student's own helpers meanwhile
_ABSENT = object()


class Borrow(Portable):
    """The reference's helpers stand in for a student's broken ones while one exercise is
    graded, so that a mistake costs only its own exercise.

    ``sources`` are the reference's definitions of the helpers (and of the reference helpers
    they call, never of the exercise being graded), sent by the grader as text: the reference
    module itself is hidden from the kernel while work is graded. ``lend()`` runs them in a
    private copy of the namespace ``fn`` was defined in (the student's notebook, with its
    imports and given code), puts the helpers named in ``names`` into that namespace, and keeps
    the student's own; ``give_back()`` puts them back. Both answer ``True`` when they did.
    """

    def __init__(self, fn: Callable, names: tuple, sources: tuple):
        self.fn, self.names = fn, tuple(str(n) for n in names)
        self.sources = tuple(str(s) for s in sources)

    def portable_args(self) -> dict:
        return {"fn": self.fn, "names": self.names, "sources": self.sources}

    def _namespace(self) -> dict | None:
        namespace = getattr(self.fn, "__globals__", None)
        return namespace if isinstance(namespace, dict) else None

    def lend(self) -> bool:
        namespace = self._namespace()
        if namespace is None:
            return False
        private = {k: v for k, v in namespace.items() if k != _BORROWED}
        for source in self.sources:
            exec(compile(source, "<the reference's helper>", "exec"), private)  # noqa: S102
        saved = namespace.setdefault(_BORROWED, {})
        for name in self.names:
            if name in private:
                saved.setdefault(name, namespace.get(name, _ABSENT))
                namespace[name] = private[name]
        return True

    def give_back(self) -> bool:
        namespace = self._namespace()
        if namespace is None:
            return False
        for name, own in namespace.pop(_BORROWED, {}).items():
            if own is _ABSENT:
                namespace.pop(name, None)
            else:
                namespace[name] = own
        return True


class Aliases(Portable):
    """``fn(*args)``, answered with which arguments the answer shares memory with, and the
    arguments as the call left them.

    Over the bridge the answer and the arguments are copies, so whether a function handed back
    its input itself (``return q0`` where the contract asks for a new array), or wrote into it,
    can only be seen where it runs.
    """

    def __init__(self, fn: Callable, args: tuple):
        self.fn, self.args = fn, tuple(args)

    def portable_args(self) -> dict:
        return {"fn": self.fn, "args": self.args}

    def run(self) -> tuple:
        """``(fn(*args), [indexes of the array arguments it shares memory with], the array
        arguments after the call (None for the others))``."""
        answer = self.fn(*self.args)
        arrays = [a if isinstance(a, np.ndarray) else None for a in self.args]
        shared = [i for i, a in enumerate(arrays) if a is not None
                  and isinstance(answer, np.ndarray) and np.shares_memory(answer, a)]
        return answer, shared, arrays


class Draws(Portable):
    """``fn(*args, rng)`` called ``n_draws`` times with one Generator seeded with ``seed``.

    Answers ``(first, rest, args)``: the first answer as it came (so a check can say what is
    wrong with its type), the others as an int64 array, and the arguments after all the calls.
    When the first answer is not an integer the rest are not drawn.
    """

    def __init__(self, fn: Callable, args: tuple, n_draws: int, seed: int):
        self.fn, self.args, self.n_draws, self.seed = fn, tuple(args), int(n_draws), int(seed)

    def portable_args(self) -> dict:
        return {"fn": self.fn, "args": self.args, "n_draws": self.n_draws, "seed": self.seed}

    def run(self) -> tuple:
        rng = np.random.default_rng(self.seed)
        first = self.fn(*self.args, rng)
        if isinstance(first, (bool, np.bool_)) or not isinstance(first, (int, np.integer)):
            return first, np.zeros(0, dtype=np.int64), self.args
        rest = [int(self.fn(*self.args, rng)) for _ in range(self.n_draws - 1)]
        return first, np.asarray(rest, dtype=np.int64), self.args


class RngUse(Portable):
    """Whether ``fn(*args, rng)`` draws only from the ``rng`` it is given.

    Answers three lists of 200 actions: from two Generators seeded alike, with numpy's global
    generator reseeded differently before each (its state is put back after), and from a
    Generator with the next seed.
    """

    def __init__(self, fn: Callable, args: tuple, seed: int, n_draws: int = 200):
        self.fn, self.args, self.seed, self.n_draws = fn, tuple(args), int(seed), int(n_draws)

    def portable_args(self) -> dict:
        return {"fn": self.fn, "args": self.args, "seed": self.seed, "n_draws": self.n_draws}

    def _draws(self, rng: np.random.Generator) -> list[int]:
        return [int(self.fn(*self.args, rng)) for _ in range(self.n_draws)]

    def run(self) -> tuple[list[int], list[int], list[int]]:
        saved = np.random.get_state()
        try:
            np.random.seed(self.seed % 2**32)
            first = self._draws(np.random.default_rng(self.seed))
            np.random.seed((self.seed + 12345) % 2**32)
            second = self._draws(np.random.default_rng(self.seed))
        finally:
            np.random.set_state(saved)
        return first, second, self._draws(np.random.default_rng(self.seed + 1))


def _student_line(exc: BaseException) -> str:
    """`` (line N: `code`)`` of the last frame of ``exc`` outside this package, or ``""``."""
    import traceback

    here = __file__.rsplit("/", 1)[0]
    frames = [f for f in traceback.extract_tb(exc.__traceback__)
              if not f.filename.startswith(here)]
    if not frames:
        return ""
    last = frames[-1]
    return f" (line {last.lineno}: `{last.line.strip()}`)" if last.line else \
        f" (line {last.lineno})"


def _snapshot(value, depth: int = 0):
    """What a watched call was given or gave, as it was at that moment, in a form that crosses
    the bridge: arrays and tensors copied, a torch module deep-copied (it goes back as a handle
    the grader can evaluate), the library's own records as they are, plain containers item by
    item; anything else by its type name only, with its ``count`` when it keeps an int one (a
    running statistic: ``"<RunningMeanStd count=12>"``), so that a loop can be seen to keep
    one statistic across batches."""
    import copy

    if value is None or isinstance(value, (bool, int, float, str, np.generic)):
        return value
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, Portable):
        return copy.deepcopy(value)
    if _is_torch(value):
        import torch

        if isinstance(value, torch.Tensor):
            return value.detach().clone()
    if _is_module(value):  # a course policy or a student's own nn.Module subclass too
        return copy.deepcopy(value)
    if isinstance(value, (list, tuple)) and depth < 2:
        return [_snapshot(v, depth + 1) for v in value]
    if isinstance(value, dict) and depth < 2 and all(isinstance(k, str) for k in value):
        return {k: _snapshot(v, depth + 1) for k, v in value.items()}
    count = getattr(value, "count", None)
    if isinstance(count, (int, np.integer)) and not isinstance(count, bool):
        return f"<{type(value).__name__} count={int(count)}>"
    return f"<{type(value).__name__}>"


def recorded_count(recorded) -> int | None:
    """The ``count`` that :func:`_snapshot` recorded for a running statistic
    (``"<RunningMeanStd count=12>"``), or None when the record holds none. The grader reads
    this from what the kernel sent, so only that exact form is accepted."""
    match = re.fullmatch(r"<\w{1,100} count=(\d{1,15})>", recorded) \
        if isinstance(recorded, str) else None
    return int(match.group(1)) if match else None


class Spied(Portable):
    """``fn(*args, **kwargs)`` with the helpers it calls watched: the structure of a loop.

    A training loop is built from parts (collect a batch, compute advantages, fit a value
    function, take a step). While ``fn`` runs, each global function named in ``watch`` (looked
    up where ``fn`` was defined: the student's notebook), and each method named
    ``"Class.method"`` of a global class there, is replaced by a wrapper that records
    its first ``limit`` calls: the arguments bound to the helper's own parameter names
    (defaults filled in), and the answer, each as :func:`_snapshot` takes it; a torch module
    among the arguments is recorded again after the call (``"after"``), as the call left it.
    A method's record binds ``self`` too (recorded by its type's name). The globals and
    methods are put back when ``fn`` returns or raises.

    Answers ``{"result": fn's answer, "raised": None, or the exception fn raised as
    ``{"type", "message", "where"}``, "calls": [{"name", "arguments", "result", "after",
    "raised"}, ...] in the order they were made, "counts": {name: how many calls in all}}``. A
    check replays one iteration from this against the definitions, even when ``fn`` failed:
    a helper that raised because it was passed the wrong thing is named that way.
    """

    def __init__(self, fn: Callable, args: tuple, kwargs: dict, watch: tuple, limit: int = 1):
        self.fn, self.args, self.kwargs = fn, tuple(args), dict(kwargs)
        self.watch, self.limit = tuple(str(w) for w in watch), int(limit)

    def portable_args(self) -> dict:
        return {"fn": self.fn, "args": self.args, "kwargs": self.kwargs, "watch": self.watch,
                "limit": self.limit}

    def run(self) -> dict:
        import functools
        import inspect

        namespace = getattr(self.fn, "__globals__", {})
        calls: list = []
        counts = {name: 0 for name in self.watch}
        saved = {name: namespace[name] for name in self.watch if callable(namespace.get(name))}
        methods = {}  # "Class.method" -> (the class, what its own __dict__ held, or None)
        for name in self.watch:
            owner, _, method = name.partition(".")
            cls = namespace.get(owner)
            if method and isinstance(cls, type) and callable(getattr(cls, method, None)):
                methods[name] = (cls, cls.__dict__.get(method))

        def watched(name: str, original: Callable) -> Callable:
            try:
                signature = inspect.signature(original)
            except (TypeError, ValueError):
                signature = None

            @functools.wraps(original)
            def wrapper(*args, **kwargs):
                counts[name] += 1
                if counts[name] > self.limit:
                    return original(*args, **kwargs)
                try:
                    binding = signature.bind(*args, **kwargs) if signature else None
                except TypeError:
                    binding = None
                if binding is not None:
                    binding.apply_defaults()
                bound = binding.arguments if binding is not None else None
                if bound is None:
                    bound = {**{f"arg{i}": a for i, a in enumerate(args)}, **kwargs}
                record = {"name": name, "arguments": {k: _snapshot(v) for k, v in bound.items()},
                          "result": None, "after": {}, "raised": False}
                calls.append(record)
                try:
                    result = original(*args, **kwargs)
                except BaseException:
                    record["raised"] = True
                    raise
                record["result"] = _snapshot(result)
                record["after"] = {k: _snapshot(v) for k, v in bound.items()
                                   if _is_module(v)}
                return result

            return wrapper

        result, raised = None, None
        try:
            for name, original in saved.items():
                namespace[name] = watched(name, original)
            for name, (cls, _) in methods.items():
                method = name.partition(".")[2]
                setattr(cls, method, watched(name, getattr(cls, method)))
            result = self.fn(*self.args, **self.kwargs)
        except Exception as exc:  # answered as data, so the check still sees the calls made
            raised = {"type": type(exc).__name__, "message": str(exc)[:2000],
                      "where": _student_line(exc)}
        finally:
            namespace.update(saved)
            for name, (cls, own) in methods.items():
                method = name.partition(".")[2]
                if own is None:
                    delattr(cls, method)  # it was inherited: uncover the base's again
                else:
                    setattr(cls, method, own)
        return {"result": result, "raised": raised, "calls": calls, "counts": counts}


# ---------------------------------------------------------------------------------------------
# lab 06: behaviour policies, step sizes and recorded learning loops
# ---------------------------------------------------------------------------------------------


class UniformBehaviour(Portable):
    """``policy(q_values, rng)``: a uniformly random action."""

    def portable_args(self) -> dict:
        return {}

    def __call__(self, q_values, rng: np.random.Generator) -> int:
        return int(rng.integers(np.shape(q_values)[0]))


class ExploringPolicy(Portable):
    """``policy(q_values, rng)`` of the checks' own, so that the loop checks of lab 06 do not
    depend on the student's exploration exercise.

    ``kind="epsilon"``: with probability ``param`` a uniform action, else the first argmax.
    ``kind="boltzmann"``: an action drawn with probabilities ``exp(q / param)``, normalized.
    """

    def __init__(self, kind: str, param: float):
        if kind not in ("epsilon", "boltzmann"):
            raise ValueError(f"kind must be 'epsilon' or 'boltzmann', got {kind!r}")
        self.kind, self.param = kind, float(param)

    def portable_args(self) -> dict:
        return {"kind": self.kind, "param": self.param}

    def __call__(self, q_values, rng: np.random.Generator) -> int:
        q_values = np.asarray(q_values, dtype=np.float64)
        if self.kind == "epsilon":
            if rng.random() < self.param:
                return int(rng.integers(q_values.shape[0]))
            return int(np.argmax(q_values))
        weights = np.exp((q_values - q_values.max()) / self.param)
        return int(rng.choice(q_values.shape[0], p=weights / weights.sum()))


class PowerStepSize(Portable):
    """``step_size(n) = alpha / n**omega``; ``omega = 0`` is the constant ``alpha``."""

    def __init__(self, omega: float, alpha: float = 1.0):
        self.omega, self.alpha = float(omega), float(alpha)

    def portable_args(self) -> dict:
        return {"omega": self.omega, "alpha": self.alpha}

    def __call__(self, n) -> float:
        return self.alpha * float(n) ** -self.omega


class RecordEvents(gym.Wrapper):
    """Appends ``("reset", seed, obs)`` and ``("step", action, next_obs, reward, terminated,
    truncated)`` to ``events`` for each reset and step of a discrete env."""

    def __init__(self, env: gym.Env, events: list):
        super().__init__(env)
        self.events = events

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.events.append(("reset", seed, int(obs)))
        return obs, info

    def step(self, action):
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        self.events.append(("step", action, int(next_obs), float(reward), bool(terminated),
                            bool(truncated)))
        return next_obs, reward, terminated, truncated, info


class RandomTermination(gym.Wrapper):
    """Ends each step with ``terminated=True`` with ``probability``, in any state.

    Toy-text terminal states keep ``Q = 0`` forever, so there bootstrapping through
    ``terminated`` changes nothing; here a terminated step can land on a state with a
    non-zero ``Q``, so the mistake shows. Seeded by ``reset(seed=...)``.
    """

    def __init__(self, env: gym.Env, probability: float):
        super().__init__(env)
        self.probability = probability
        self._end_rng = np.random.default_rng(0)

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._end_rng = np.random.default_rng(10_007 + seed)
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        if not terminated and self._end_rng.random() < self.probability:
            terminated, truncated = True, False
        return next_obs, reward, terminated, truncated, info


class StateReward(gym.Wrapper):
    """Adds a fixed reward in ``[-0.2, 0.2]`` for each state arrived in.

    FrozenLake pays only at the goal, which a short time limit puts out of reach; with all
    rewards 0 every Q-table is 0 and a replay could not tell right from wrong.
    """

    def __init__(self, env: gym.Env, seed: int = 0):
        super().__init__(env)
        self.bonus = np.random.default_rng(seed).uniform(-0.2, 0.2,
                                                          size=int(env.observation_space.n))

    def step(self, action):
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        reward = float(reward) + float(self.bonus[int(next_obs)])
        return next_obs, reward, terminated, truncated, info


class RecordingTabularPolicy:
    """Wraps ``policy(q_values, rng)``; appends ``("policy", q_values shown, action)``."""

    def __init__(self, policy: Callable, events: list, n_actions: int, name: str):
        self.policy, self.events, self.n_actions, self.name = policy, events, n_actions, name

    def __call__(self, q_values, rng):
        shown = np.array(q_values, dtype=np.float64, copy=True)
        if shown.shape != (self.n_actions,):
            fail(f"{self.name} was called with q_values of shape {shown.shape}; pass the row "
                 f"q[obs] of shape ({self.n_actions},)")
        if not isinstance(rng, np.random.Generator):
            fail(f"{self.name} was called with rng={rng!r}; pass the numpy Generator "
                 "rng = np.random.default_rng(seed)")
        action = self.policy(shown.copy(), rng)
        self.events.append(("policy", shown, int(action)))
        return action


class RecordedLoop(Portable):
    """Runs a learning loop ``loop(env, n_steps, gamma, step_size, policy, seed)`` on a recorded
    env with a recorded policy, and answers ``{"result": ..., "events": [...]}``: what the
    loop returned, and every reset, step and policy call, in the order they happened."""

    def __init__(self, loop: Callable, env_id: str, env_kwargs: dict, n_steps: int,
                 gamma: float, omega: float, policy: Callable, role: str, seed: int,
                 end_probability: float = 0.0, state_rewards: bool = False):
        self.loop, self.env_id, self.env_kwargs = loop, env_id, dict(env_kwargs)
        self.n_steps, self.gamma, self.omega = int(n_steps), float(gamma), float(omega)
        self.policy, self.role, self.seed = policy, role, int(seed)
        self.end_probability, self.state_rewards = float(end_probability), bool(state_rewards)

    def portable_args(self) -> dict:
        return {"loop": self.loop, "env_id": self.env_id, "env_kwargs": self.env_kwargs,
                "n_steps": self.n_steps, "gamma": self.gamma, "omega": self.omega,
                "policy": self.policy, "role": self.role, "seed": self.seed,
                "end_probability": self.end_probability, "state_rewards": self.state_rewards}

    def run(self) -> dict:
        events: list = []
        env = make_env(self.env_id, **self.env_kwargs)
        if self.end_probability:
            env = RandomTermination(env, self.end_probability)
        if self.state_rewards:
            env = StateReward(env, self.seed)
        env = RecordEvents(env, events)
        policy = RecordingTabularPolicy(self.policy, events, int(env.action_space.n), self.role)
        try:
            result = self.loop(env, self.n_steps, self.gamma, PowerStepSize(self.omega), policy,
                               self.seed)
        finally:
            env.close()
        return {"result": result, "events": events}


# ---------------------------------------------------------------------------------------------
# Lab 04: the course's policies built in the kernel, a linear operator and a trust-region
# problem that record what they were asked, and vector envs whose episodes end on a script
# ---------------------------------------------------------------------------------------------


def course_policy(kind: str, obs_dim: int, out_dim: int, hidden: tuple = (8,), seed: int = 0,
                  init_log_std: float = -0.5):
    """Lab 01's ``CategoricalPolicy`` (``kind="categorical"``) or ``GaussianPolicy``
    (``"gaussian"``), seeded: the grader and the kernel build the very same network."""
    from rlcourse.reference.lab01_mdps import CategoricalPolicy, GaussianPolicy

    if kind == "categorical":
        return CategoricalPolicy(int(obs_dim), int(out_dim), tuple(hidden), seed=int(seed))
    return GaussianPolicy(int(obs_dim), int(out_dim), tuple(hidden),
                          init_log_std=float(init_log_std), seed=int(seed))


def course_value(obs_dim: int, hidden: tuple = (8,), seed: int = 0):
    """A value network ``obs_dim -> hidden -> 1`` (lab 01's ``mlp``), seeded the same way."""
    import torch

    from rlcourse.reference.lab01_mdps import mlp

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed) + 10_000)
        return mlp([int(obs_dim), *tuple(hidden), 1])


OLD_DISTRIBUTION = "<the policy's distribution on obs, before the call>"


class WithPolicy(Portable):
    """``fn(policy, *args)`` for each ``args`` in ``calls``, one course policy built in the
    kernel from ``spec`` (:func:`course_policy`'s arguments) and kept across the calls; with
    ``value`` (:func:`course_value`'s arguments), ``fn(policy, value_net, *args)``.

    An argument equal to :data:`OLD_DISTRIBUTION` is replaced by ``policy.distribution(obs)``
    under ``no_grad``, with ``obs`` the call's first argument. Answers ``{"results": each
    answer (tensors detached), "attached": whether each tensor answer (or the first item of a
    tuple answer) still had a graph, "reaches": for such a 0-d loss, whether its gradient
    reaches each network, "params": the flat parameters after each call, "grads": whether any
    parameter's .grad was set}``.
    """

    def __init__(self, fn: Callable, spec: dict, calls: list, value: dict | None = None):
        self.fn, self.spec, self.calls = fn, dict(spec), [tuple(c) for c in calls]
        self.value = None if value is None else dict(value)

    def portable_args(self) -> dict:
        return {"fn": self.fn, "spec": self.spec, "calls": self.calls, "value": self.value}

    def run(self) -> dict:
        import torch

        policy = course_policy(**self.spec)
        value_net = None if self.value is None else course_value(**self.value)
        nets = (policy,) if value_net is None else (policy, value_net)
        results, attached, params, reaches = [], [], [], []
        for args in self.calls:
            if OLD_DISTRIBUTION in [a for a in args if isinstance(a, str)]:
                with torch.no_grad():
                    old = policy.distribution(args[0])
                args = tuple(old if isinstance(a, str) and a == OLD_DISTRIBUTION else a
                             for a in args)
            answer = self.fn(*nets, *args)
            loss = answer[0] if isinstance(answer, (tuple, list)) and answer else answer
            attached.append(isinstance(loss, torch.Tensor) and loss.requires_grad)
            # Which networks a returned loss reaches, by autograd.
            reach = []
            if isinstance(loss, torch.Tensor) and loss.requires_grad and loss.numel() == 1:
                for net in nets:
                    grads = torch.autograd.grad(loss, list(net.parameters()), retain_graph=True,
                                                allow_unused=True)
                    reach.append(any(g is not None and bool(g.abs().sum() > 0) for g in grads))
            reaches.append(reach)
            if isinstance(answer, (tuple, list)):
                answer = type(answer)(a.detach() if isinstance(a, torch.Tensor) else a
                                      for a in answer)
            results.append(answer.detach() if isinstance(answer, torch.Tensor) else answer)
            params.append(torch.cat([p.detach().reshape(-1) for p in policy.parameters()]))
        grads = any(p.grad is not None for p in policy.parameters())
        return {"results": results, "attached": attached, "params": params, "grads": grads,
                "reaches": reaches}


class MatrixProduct(Portable):
    """``v -> A v`` for a fixed matrix ``A``, in ``v``'s dtype, counting the products."""

    sync = ("n_calls",)

    def __init__(self, matrix):
        self.matrix = np.asarray(matrix, dtype=np.float64).tolist()
        self.n_calls = 0

    def portable_args(self) -> dict:
        return {"matrix": self.matrix}

    def __call__(self, v):
        import torch

        self.n_calls += 1
        if not isinstance(v, torch.Tensor) or v.ndim != 1 or v.shape[0] != len(self.matrix):
            fail(f"Avp(v) takes a 1-D tensor of shape ({len(self.matrix)},), got "
                 f"{getattr(v, 'shape', type(v).__name__)}")
        return torch.as_tensor(self.matrix, dtype=v.dtype) @ v.detach()


class QuadraticTrustProblem(Portable):
    """``evaluate(theta) -> (improvement, kl)`` of a problem with known answers:
    ``improvement = g.d - d.H d / 2`` and ``kl = d.F d / 2`` with ``d = theta - theta0``.
    Every ``theta`` it is asked about is kept in ``tried``."""

    sync = ("tried",)

    def __init__(self, theta0, g, h, f):
        self.theta0 = np.asarray(theta0, dtype=np.float64).tolist()
        self.g = np.asarray(g, dtype=np.float64).tolist()
        self.h = np.asarray(h, dtype=np.float64).tolist()
        self.f = np.asarray(f, dtype=np.float64).tolist()
        self.tried: list = []

    def portable_args(self) -> dict:
        return {"theta0": self.theta0, "g": self.g, "h": self.h, "f": self.f}

    def values(self, theta) -> tuple[float, float]:
        d = np.asarray(theta, dtype=np.float64) - np.asarray(self.theta0)
        g, h, f = (np.asarray(x) for x in (self.g, self.h, self.f))
        return float(g @ d - 0.5 * d @ h @ d), float(0.5 * d @ f @ d)

    def __call__(self, theta):
        if _is_torch(theta):
            theta = theta.detach().cpu().numpy()
        theta = np.asarray(theta, dtype=np.float64)
        self.tried.append(theta.ravel().tolist())
        return self.values(theta)


class ScriptedEnv(gym.Env):
    """An env whose episodes last and end as a script says, with observations and rewards
    anyone can recompute: episode ``k`` of sub-env ``index`` lasts ``script[k][0]`` steps and
    ends ``"terminated"``, ``"truncated"`` or ``"both"`` (past the script, 1000 steps then
    truncated). The observation at step ``t`` is ``[sin(0.7 t + i), cos(0.3 k + i), 0.1 t]``
    (``i`` the index) and the reward ``obs[0] + 0.25 * sum(action)``, paid on arrival."""

    metadata = {"render_modes": []}

    def __init__(self, index: int, script: list, discrete: bool):
        self.index, self.script, self.discrete = int(index), [tuple(s) for s in script], discrete
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = (gym.spaces.Discrete(3) if discrete
                             else gym.spaces.Box(-1.0, 1.0, (2,), np.float32))
        self.episode, self.t = -1, 0

    def observe(self, episode: int, t: int) -> np.ndarray:
        i = self.index
        return np.array([math.sin(0.7 * t + i), math.cos(0.3 * episode + i), 0.1 * t],
                        dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return self.observe(self.episode, 0), {}

    def step(self, action):
        length, ending = (self.script[self.episode] if self.episode < len(self.script)
                          else (1000, "truncated"))
        self.t += 1
        obs = self.observe(self.episode, self.t)
        reward = float(obs[0]) + 0.25 * float(np.sum(action))
        done = self.t >= length
        return (obs, reward, done and ending in ("terminated", "both"),
                done and ending in ("truncated", "both"), {})


class VectorRollout(Portable):
    """``fn(envs, policy, value_net, n_steps, None, None, seed)`` on a ``SyncVectorEnv`` of
    :class:`ScriptedEnv` (gymnasium's default ``NEXT_STEP`` autoreset, or ``SAME_STEP`` with
    ``mode="same_step"``), with a course policy and value network built in the kernel
    (:func:`course_policy`, :func:`course_value`).

    With ``before > 0`` the first call collects ``before`` steps, and the answer is a second
    call that continues from its ``"carry"``: ``fn(envs, policy, value_net, n_steps, None,
    first["carry"], None)``.

    Answers ``{"result": fn's (last) answer, "events": one entry per call of envs.step, over
    both calls: the actions it was given, which sub-envs it reset instead of stepping, what it
    returned, and the final observations of the episodes that ended there (``SAME_STEP``'s
    ``infos["final_obs"]``; else the returned observation)}``.
    """

    def __init__(self, fn: Callable, scripts: list, discrete: bool, n_steps: int, seed: int,
                 hidden: tuple = (8,), mode: str = "next_step", before: int = 0):
        self.fn, self.scripts = fn, [[tuple(s) for s in script] for script in scripts]
        self.discrete, self.n_steps, self.seed = bool(discrete), int(n_steps), int(seed)
        self.hidden = tuple(int(h) for h in hidden)
        if mode not in ("next_step", "same_step"):
            fail(f"mode must be 'next_step' or 'same_step', got {mode!r}")
        self.mode, self.before = mode, int(before)

    def portable_args(self) -> dict:
        return {"fn": self.fn, "scripts": self.scripts, "discrete": self.discrete,
                "n_steps": self.n_steps, "seed": self.seed, "hidden": self.hidden,
                "mode": self.mode, "before": self.before}

    def run(self) -> dict:
        from gymnasium.vector import AutoresetMode, SyncVectorEnv

        events: list = []

        class Logged(SyncVectorEnv):
            def step(self, actions):
                resetting = np.asarray(self._autoreset_envs, dtype=bool).copy()
                obs, rewards, terminated, truncated, info = super().step(actions)
                final = np.array(obs, dtype=np.float64, copy=True)
                for i in np.flatnonzero(np.asarray(info.get("_final_obs", []), dtype=bool)):
                    final[i] = info["final_obs"][i]
                events.append({"actions": np.array(actions, copy=True),
                               "resetting": resetting, "obs": np.array(obs, copy=True),
                               "rewards": np.array(rewards, dtype=np.float64),
                               "terminated": np.array(terminated), "truncated":
                               np.array(truncated), "final_obs": final})
                return obs, rewards, terminated, truncated, info

        def maker(i):
            return lambda: ScriptedEnv(i, self.scripts[i], self.discrete)

        mode = (AutoresetMode.SAME_STEP if self.mode == "same_step"
                else AutoresetMode.NEXT_STEP)
        envs = Logged([maker(i) for i in range(len(self.scripts))], autoreset_mode=mode)
        out = 3 if self.discrete else 2
        policy = course_policy("categorical" if self.discrete else "gaussian", 3, out,
                               self.hidden, self.seed)
        value_net = course_value(3, self.hidden, self.seed)
        try:
            if self.before > 0:
                first = self.fn(envs, policy, value_net, self.before, None, None, self.seed)
                carry = first.get("carry") if isinstance(first, dict) else None
                result = self.fn(envs, policy, value_net, self.n_steps, None, carry, None)
            else:
                result = self.fn(envs, policy, value_net, self.n_steps, None, None, self.seed)
        finally:
            envs.close()
        return {"result": result, "events": events}


# ---------------------------------------------------------------------------------------------
# lab 07: Q-networks, fitted Q iteration and replay
# ---------------------------------------------------------------------------------------------


def course_q_network(obs_dim: int, n_actions: int, hidden: tuple = (8,), seed: int = 0,
                     norm: bool = False):
    """A Q-network ``obs_dim -> hidden (ReLU) -> n_actions`` seeded the same way in the grader
    and the kernel. With ``norm`` a ``BatchNorm1d`` follows the first layer, its running
    statistics moved off their defaults, so the network has float and integer buffers."""
    import torch
    from torch import nn

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed) + 20_000)
        sizes = [int(obs_dim), *(int(h) for h in hidden), int(n_actions)]
        layers: list = []
        for i in range(len(sizes) - 1):
            layers.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i < len(sizes) - 2:
                if norm and i == 0:
                    layers.append(nn.BatchNorm1d(sizes[i + 1]))
                layers.append(nn.ReLU())
        net = nn.Sequential(*layers)  # float32, as the students' networks are
        if norm:
            net.train()
            with torch.no_grad():
                for _ in range(2):
                    net(torch.randn(16, int(obs_dim)) * 2 + 1)
            net.eval()
    return net


def module_state(net) -> dict:
    """A module's parameters and buffers by name, copied."""
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


class WithQNetworks(Portable):
    """``fn(*nets, *args)`` with course Q-networks (:func:`course_q_network`) built in the
    kernel from ``specs``.

    Answers ``{"answer": fn's answer (a tensor detached), "attached": whether that tensor had
    a graph, "before"/"after": each network's state before and after the call, "grads": with
    ``backward``, each network's parameter gradients (None where none arrived) after
    ``answer.backward()``, "perturbed": with ``perturb``, each network's state after the
    second network's parameters were all moved by +1 under no_grad}``: whether the first still
    moves with it shows an update that shares tensors instead of copying them.
    """

    def __init__(self, fn: Callable, specs: list, args: tuple, backward: bool = False,
                 perturb: bool = False):
        self.fn, self.specs, self.args = fn, [dict(s) for s in specs], tuple(args)
        self.backward, self.perturb = bool(backward), bool(perturb)

    def portable_args(self) -> dict:
        return {"fn": self.fn, "specs": self.specs, "args": self.args,
                "backward": self.backward, "perturb": self.perturb}

    def run(self) -> dict:
        import torch

        nets = [course_q_network(**spec) for spec in self.specs]
        before = [module_state(net) for net in nets]
        answer = self.fn(*nets, *self.args)
        out = {"answer": answer, "attached": False, "before": before, "grads": None,
               "perturbed": None}
        if isinstance(answer, torch.Tensor):
            out["answer"] = answer.detach().clone()
            out["attached"] = answer.grad_fn is not None
            if self.backward and answer.grad_fn is not None and answer.numel() == 1:
                answer.reshape(()).backward()
                out["grads"] = [[None if p.grad is None else p.grad.detach().clone()
                                 for p in net.parameters()] for net in nets]
        out["after"] = [module_state(net) for net in nets]
        if self.perturb and len(nets) > 1:
            with torch.no_grad():
                for p in nets[1].parameters():
                    p.add_(1.0)
            out["perturbed"] = [module_state(net) for net in nets]
        return out


class OneHotQ(Portable):
    """A tabular Q fitted by least squares on one-hot features of (s, a), for fitted Q
    iteration: ``fit(obs, actions, targets)`` gives every (s, a) in the data the mean of its
    targets (the least-squares solution; one not in the data gets 0), ``predict(obs)`` answers
    ``(len(obs), n_actions)``. Before the first fit it predicts ``init`` (zeros if not given).
    It counts its fits and predictions."""

    sync = ("table", "n_fits", "n_predicts")

    def __init__(self, n_states: int, n_actions: int, init=None):
        self.n_states, self.n_actions = int(n_states), int(n_actions)
        self.init = (np.zeros((self.n_states, self.n_actions)) if init is None
                     else np.array(init, dtype=np.float64).reshape(self.n_states,
                                                                   self.n_actions))
        self.table = self.init.copy()
        self.n_fits = self.n_predicts = 0

    def portable_args(self) -> dict:
        return {"n_states": self.n_states, "n_actions": self.n_actions, "init": self.init}

    def _states(self, obs, what: str) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.ndim != 1 or not np.issubdtype(obs.dtype, np.integer) or \
                (obs.size and (obs.min() < 0 or obs.max() >= self.n_states)):
            fail(f"{what} was given {obs.dtype} of shape {obs.shape}; pass the data's (N,) int "
                 f"states in [0, {self.n_states})", "wrong_states_to_q")
        return obs.astype(np.int64)

    def fit(self, obs, actions, targets) -> None:
        obs = self._states(obs, "q.fit(obs, actions, targets)")
        actions = np.asarray(actions).astype(np.int64)
        targets = np.asarray(targets, dtype=np.float64)
        if actions.shape != obs.shape or targets.shape != obs.shape:
            fail(f"q.fit(obs, actions, targets) was given shapes {obs.shape}, {actions.shape} "
                 f"and {targets.shape}; pass one target per transition", "wrong_fit_shapes")
        # The least-squares solution on one-hot features, in closed form: the mean target of
        # each (s, a) in the data, and 0 (the minimum norm) for one that is not.
        size = self.n_states * self.n_actions
        pairs = obs * self.n_actions + actions
        sums = np.bincount(pairs, weights=targets, minlength=size)
        counts = np.bincount(pairs, minlength=size)
        self.table = np.divide(sums, counts, out=np.zeros(size), where=counts > 0).reshape(
            self.n_states, self.n_actions)
        self.n_fits += 1

    def predict(self, obs) -> np.ndarray:
        obs = self._states(obs, "q.predict(obs)")
        self.n_predicts += 1
        return self.table[obs].copy()


class NetworkQ(Portable):
    """A Q-network fitted to targets with Adam on the Huber loss, for fitted Q iteration on
    continuous observations: each ``fit`` continues from the current weights (warm start) for
    ``epochs`` shuffled passes; ``predict(obs)`` answers float64 ``(len(obs), n_actions)``."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple = (64, 64), epochs: int = 4,
                 batch_size: int = 128, lr: float = 1e-3, seed: int = 0):
        import torch

        self.spec = {"obs_dim": int(obs_dim), "n_actions": int(n_actions),
                     "hidden": tuple(int(h) for h in hidden), "epochs": int(epochs),
                     "batch_size": int(batch_size), "lr": float(lr), "seed": int(seed)}
        self.net = course_q_network(obs_dim, n_actions, hidden, seed)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.generator = torch.Generator().manual_seed(int(seed))

    def portable_args(self) -> dict:
        return dict(self.spec)

    def fit(self, obs, actions, targets) -> None:
        import torch

        obs = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        actions = torch.as_tensor(np.asarray(actions).astype(np.int64))
        targets = torch.as_tensor(np.asarray(targets), dtype=torch.float32)
        for _ in range(self.spec["epochs"]):
            order = torch.randperm(len(obs), generator=self.generator)
            for rows in order.split(self.spec["batch_size"]):
                q = self.net(obs[rows]).gather(1, actions[rows, None]).squeeze(1)
                loss = torch.nn.functional.smooth_l1_loss(q, targets[rows])
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()

    def predict(self, obs) -> np.ndarray:
        import torch

        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
            return self.net(x).double().numpy()


def greedy_returns(q, env_id: str, seeds: list) -> np.ndarray:
    """Undiscounted returns of one greedy episode of ``q.predict`` per seed."""
    env = gym.make(env_id)
    returns = []
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        done, total = False, 0.0
        while not done:
            action = int(np.argmax(q.predict(np.asarray(obs)[None])[0]))
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return np.asarray(returns)


class FittedQRun(Portable):
    """``fn(data, q, n_iterations, gamma)`` with a :class:`NetworkQ` built in the kernel from
    ``q_spec``, then the greedy policy of the fitted ``q`` run on ``env_id`` from each of
    ``eval_seeds``. Answers ``{"result": fn's answer, "returns": the greedy returns}``."""

    def __init__(self, fn: Callable, data: dict, q_spec: dict, n_iterations: int, gamma: float,
                 env_id: str, eval_seeds: list):
        self.fn, self.data, self.q_spec = fn, dict(data), dict(q_spec)
        self.n_iterations, self.gamma = int(n_iterations), float(gamma)
        self.env_id, self.eval_seeds = str(env_id), [int(s) for s in eval_seeds]

    def portable_args(self) -> dict:
        return {"fn": self.fn, "data": self.data, "q_spec": self.q_spec,
                "n_iterations": self.n_iterations, "gamma": self.gamma, "env_id": self.env_id,
                "eval_seeds": self.eval_seeds}

    def run(self) -> dict:
        q = NetworkQ(**self.q_spec)
        result = self.fn(self.data, q, self.n_iterations, self.gamma)
        return {"result": result, "returns": greedy_returns(q, self.env_id, self.eval_seeds)}


def buffer_footprint(buffer) -> dict:
    """What a replay buffer holds, by attribute: numpy arrays and tensors by dtype, shape and
    bytes; lists, deques and dicts by length. Nested one level (a dict of arrays)."""
    out: dict = {}

    def describe(name, value, depth):
        if isinstance(value, np.ndarray):
            out[name] = {"kind": "array", "dtype": str(value.dtype), "shape": list(value.shape),
                         "nbytes": int(value.nbytes)}
        elif type(value).__module__.split(".")[0] == "torch" and hasattr(value, "element_size"):
            out[name] = {"kind": "array", "dtype": str(value.dtype).replace("torch.", ""),
                         "shape": list(value.shape),
                         "nbytes": int(value.element_size() * value.numel())}
        elif isinstance(value, dict) and depth == 0:
            for key, item in value.items():
                describe(f"{name}[{key!r}]", item, 1)
        elif hasattr(value, "__len__") and not isinstance(value, (str, bytes)):
            try:
                out[name] = {"kind": type(value).__name__, "length": len(value)}
            except TypeError:
                pass

    for name, value in vars(buffer).items():
        describe(name, value, 0)
    return out


class BufferScript(Portable):
    """A replay buffer class run through a script in the kernel.

    ``cls(**args)``, then each step of ``script``: ``["add", *arguments]``,
    ``["sample", batch_size]`` or ``["len"]``. Answers ``{"results": what each step returned
    (the add's answer, the sampled dict or the length), "footprint": buffer_footprint before
    the first step and after the last}``.
    """

    def __init__(self, cls: Callable, args: dict, script: list):
        self.cls, self.args, self.script = cls, dict(args), [list(s) for s in script]

    def portable_args(self) -> dict:
        return {"cls": self.cls, "args": self.args, "script": self.script}

    def run(self) -> dict:
        buffer = self.cls(**self.args)
        footprint = [buffer_footprint(buffer)]
        results = []
        for step in self.script:
            if step[0] == "add":
                results.append(buffer.add(*step[1:]))
            elif step[0] == "sample":
                results.append(buffer.sample(int(step[1])))
            else:
                results.append(len(buffer))
        footprint.append(buffer_footprint(buffer))
        return {"results": results, "footprint": footprint}


class ObjectScript(Portable):
    """Instances of a student's class driven through a script in the kernel.

    Each step is a list: ``["new", name, args]`` builds ``cls(*args)`` under ``name``;
    ``["call", name, method, args]`` calls ``getattr(objects[name], method)(*args)``, where an
    argument ``{"object": other}`` stands for the object named ``other`` and an answer that is
    an instance of ``cls`` is kept under ``"<name>.<method>"``; ``["state", name, attrs]``
    reads attributes (arrays copied). Answers the list of what each step gave (None for
    "new"; a call's answer, or ``{"object": key}`` for a kept instance; a dict of attributes).
    """

    def __init__(self, cls: Callable, script: list):
        self.cls, self.script = cls, [list(step) for step in script]

    def portable_args(self) -> dict:
        return {"cls": self.cls, "script": self.script}

    def run(self) -> list:
        objects: dict = {}

        def resolve(arg):
            if isinstance(arg, dict) and set(arg) == {"object"}:
                return objects[arg["object"]]
            return arg

        results: list = []
        for step in self.script:
            kind, name = step[0], step[1]
            if kind == "new":
                objects[name] = self.cls(*[resolve(a) for a in step[2]])
                results.append(None)
            elif kind == "call":
                answer = getattr(objects[name], step[2])(*[resolve(a) for a in step[3]])
                if isinstance(answer, self.cls):
                    key = f"{name}.{step[2]}"
                    objects[key] = answer
                    answer = {"object": key}
                results.append(answer)
            else:
                state = {}
                for attr in step[2]:
                    value = getattr(objects[name], attr)
                    state[attr] = np.array(value, copy=True) if isinstance(
                        value, np.ndarray) else value
                results.append(state)
        return results
