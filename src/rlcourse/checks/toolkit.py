"""The shared layer under every lab's checks: reading answers, judging them, statistics, and
properties.

A lab's check module holds its cases, its own oracles and its messages; what every lab needs
is here, written once:

* **reading answers**: :func:`as_array`, :func:`as_pair` and :func:`as_tensor` turn what a
  student's function returned into an array of the expected shape, or fail with a message that
  names the call, the part of the answer, and the shape and dtype expected;
* **judging**: :func:`close`, :func:`first_mismatch`, :func:`diagnose` and :func:`judge` compare
  an answer with the expected value and, when it is wrong, with what each named mistake gives
  on the same input, so the message says which mistake was made;
* **statistics**: one tolerance for every statistical check, :data:`Z_TOL` standard errors,
  with :func:`standard_errors`, :func:`statistically_close` and the frequency test
  :func:`worst_frequency`;
* **properties**: :func:`finite_differences` and :func:`check_reproducible`.

What a check hands to student code (policies, objectives, recorders, probes) is in
:mod:`rlcourse.probes`; oracles that are course content (``V^pi`` by a linear solve, ``Q*``,
the exact policy gradient) are in :mod:`rlcourse.mdp`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence

import numpy as np

from rlcourse.portable import fail

__all__ = [
    "Z_TOL",
    "as_array",
    "as_pair",
    "as_tensor",
    "check_reproducible",
    "close",
    "diagnose",
    "finite_differences",
    "first_mismatch",
    "fmt",
    "frequencies_match",
    "is_torch",
    "judge",
    "mistake_id",
    "take_named",
    "standard_errors",
    "statistically_close",
    "worst_frequency",
]

# Statistical checks allow 5 standard errors: a correct answer fails one comparison in about
# 1.7 million (two-sided normal tail), so a check of a few dozen comparisons stays reliable.
Z_TOL = 5.0


def is_torch(x) -> bool:
    """Whether ``x`` is a torch tensor (without importing torch when it is not)."""
    return type(x).__module__.split(".")[0] == "torch"


def fmt(values, precision: int = 3) -> str:
    """An array in a message: ``[0.1, -2.35, 4.0]``."""
    return np.array2string(np.asarray(values), precision=precision, separator=", ")


# ---------------------------------------------------------------------------------------------
# Reading answers
# ---------------------------------------------------------------------------------------------


def as_array(value, describe: str, shape: Sequence[int], what: str = "",
             hints: dict[tuple[int, ...], str] | None = None, finite_hint: str = "",
             dtype=np.float64) -> np.ndarray:
    """A student's answer (array, tensor, list) as a finite array of ``shape``; fail naming
    what is off.

    Args:
        value: what the student's function returned (or a part of it).
        describe: the call, as messages show it: ``"gae(batch, values, ...)"``.
        shape: the shape expected.
        what: which part of the answer this is, appended to ``describe`` (``"[0] (q)"``).
        hints: for a wrong shape that a known mistake gives, what to say about it.
        finite_hint: what to add when an entry is not finite (``"work in log space"``).
        dtype: the dtype the answer is read as.
    """
    shape = tuple(int(n) for n in shape)
    label = f"{describe}{' ' + what if what else ''}"
    kind = np.dtype(dtype).name
    if value is None:
        fail(f"{label} is None; return a {kind} array of shape {shape} (did you forget "
             "`return`?)")
    if is_torch(value):
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        fail(f"{label} should be a {kind} array of shape {shape}, got {type(value).__name__}")
    if array.shape != shape:
        hint = (hints or {}).get(array.shape, "")
        fail(f"{label} should have shape {shape}, got {array.shape}" +
             (f": {hint}" if hint else ""))
    if np.issubdtype(array.dtype, np.inexact) and not np.isfinite(array).all():
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
        fail(f"{label} is not finite ({array[index]} at index {index})" +
             (f"; {finite_hint}" if finite_hint else ""))
    return array


def as_pair(value, describe: str, shapes: tuple[Sequence[int], Sequence[int]],
            names: tuple[str, str], finite_hint: str = "") -> tuple[np.ndarray, np.ndarray]:
    """A student's returned pair, each part read by :func:`as_array`."""
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        kind = type(value).__name__
        extra = f" of shape {tuple(np.shape(value))}" if hasattr(value, "shape") else ""
        fail(f"{describe} should return a pair ({names[0]}, {names[1]}), got a {kind}{extra}")
    return (as_array(value[0], describe, shapes[0], f"[0] ({names[0]})",
                     finite_hint=finite_hint),
            as_array(value[1], describe, shapes[1], f"[1] ({names[1]})",
                     finite_hint=finite_hint))


def as_tensor(value, describe: str, shape: Sequence[int]):
    """A student's answer that must be a torch tensor of ``shape`` (autograd flows through it)."""
    import torch

    shape = tuple(int(n) for n in shape)
    if not isinstance(value, torch.Tensor):
        fail(f"{describe} should return a torch.Tensor of shape {shape}, got "
             f"{type(value).__name__}")
    if tuple(value.shape) != shape:
        fail(f"{describe} should have shape {shape}, got {tuple(value.shape)}")
    return value


# ---------------------------------------------------------------------------------------------
# Judging: the expected value, and named mistakes on the same input
# ---------------------------------------------------------------------------------------------


def close(got, expected, atol: float = 1e-8, rtol: float = 1e-6) -> bool:
    """``np.allclose`` with the checks' default tolerances."""
    return bool(np.allclose(got, expected, atol=atol, rtol=rtol))


def first_mismatch(got, expected, atol: float = 1e-8, rtol: float = 1e-6) -> str:
    """Where ``got`` first differs from ``expected``, for a message."""
    got, expected = np.asarray(got, dtype=np.float64), np.asarray(expected, dtype=np.float64)
    bad = ~np.isclose(got, expected, atol=atol, rtol=rtol)
    index = tuple(int(i) for i in np.argwhere(bad)[0])
    g, e = float(got[index]), float(expected[index])
    # Enough digits to show the difference: 0.0601482 and 0.0601482 say nothing.
    digits = next((d for d in range(6, 18) if f"{g:.{d}g}" != f"{e:.{d}g}"), 17)
    text = f"at index {index}: got {g:.{digits}g}, expected {e:.{digits}g}"
    if digits > 6 and np.isfinite(g) and np.isfinite(e):
        text += f" (off by {g - e:.2g}, more than the tolerance {atol + rtol * abs(e):.2g})"
    return text


def mistake_id(message: str) -> str:
    """A stable id for a named mistake, from the opening words of its message: its first
    clause (up to a colon, comma or stop), or more clauses while that has fewer than three
    words; at most seven. ``"it does not mask terminal states: ..."`` gives
    ``"does_not_mask_terminal_states"``."""
    words: list[str] = []
    for clause in re.split(r"[:;,.(]", message.lower()):
        words += [w for w in re.findall(r"[a-z0-9_]+", clause)
                  if w not in _FILLER and not w.isdigit()]
        if len(words) >= 3:
            break
    return "_".join(words[:7]) or "unnamed"


_FILLER = {"it", "its", "the", "a", "an", "you", "your", "that", "this", "is", "was"}


def _past_brackets(text: str, i: int, more: str | None = None) -> int:
    """The index just past the balanced brackets opening at ``text[i]`` (and past further
    groups matched by the pattern ``more``)."""
    depth = 0
    while i < len(text):
        if text[i] in "([{":
            depth += 1
        elif text[i] in ")]}":
            depth -= 1
        i += 1
        if depth == 0:
            follow = re.match(more, text[i:]) if more else None
            if follow is None:
                return i
            i += follow.end()
    return i


def failure_id(message: str) -> str:
    """An id for a failure the check did not name by hand: the opening words of what the
    message says is wrong, after the call it describes.

    ``"rollout(CartPole-v1, ..., seed=3): obs has 50 rows for 50 steps; ..."`` gives
    ``"obs_has_rows_for_steps"``. Numbers are left out, so the same mistake gets the same id
    at every seed and on every input; so is the call's text, which changes with its inputs.
    """
    text = message.strip()
    head = re.match(r"[A-Za-z_][\w]*", text)
    if head and text[head.end():head.end() + 1] in ("(", "["):
        text = text[_past_brackets(text, head.end(), r"\.[A-Za-z_]\w*(?=[(\[])|(?=[(\[])"):]
    text = re.sub(r"^\s*(,\s*step\s+\d+)?\s*", "", text)
    # The setting the call ran in: "on FrozenLake-v1 (max_episode_steps=4, ...)", or a
    # clause "with f(theta) = ...:" or "at theta = theta_old:" before what went wrong.
    setting = re.match(r"on [\w.-]+ ?", text)
    if setting:
        start = setting.end()
        text = text[_past_brackets(text, start) if text[start:start + 1] == "(" else start:]
    elif re.match(r"(with|at) ", text) and ": " in text.split(";")[0]:
        text = text.split(": ", 1)[1]
    text = re.sub(r"^\s*:?\s*", "", text)
    text = re.sub(r"`[^`]*`|'[^']*'|\[[^\]]*\]|\d+(\.\d+)?(e-?\d+)?", " ", text)
    return mistake_id(text)
_PENDING: list[str] = []  # the mistake the last diagnose named, for the verdict's id


def diagnose(got, candidates: list[tuple[np.ndarray, str]], atol: float = 1e-8,
             rtol: float = 1e-6) -> str | None:
    """The message of the first known mistake whose answer ``got`` matches, or None.

    The match is also remembered (:func:`take_named`), so that the check's failure carries
    the mistake's id even when the message is woven into a longer one."""
    for answer, message in candidates:
        if np.shape(answer) == np.shape(got) and close(got, answer, atol, rtol):
            _PENDING[:] = [mistake_id(message)]
            return message
    return None


def take_named() -> str | None:
    """The id of the mistake :func:`diagnose` last named, and forget it."""
    return _PENDING.pop() if _PENDING else None


def judge(got, expected, describe: str, mistakes: list[tuple[np.ndarray, str]] = (),
          formula: str = "", atol: float = 1e-8, rtol: float = 1e-6) -> None:
    """Pass if ``got`` matches ``expected``; else fail naming the first mistake it matches,
    or where it differs and the formula to follow."""
    if close(got, expected, atol, rtol):
        return
    named = diagnose(got, list(mistakes), atol, rtol)
    if named:
        fail(f"{describe}: {named}", take_named())
    fail(f"{describe} is wrong {first_mismatch(got, expected, atol, rtol)}" +
         (f". {formula}" if formula else ""), "unnamed")


# ---------------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------------


def standard_errors(terms: np.ndarray, n: int) -> np.ndarray:
    """``(m,)`` standard errors of the mean of ``n`` draws of per-sample ``terms (N, m)``."""
    return terms.std(axis=0) / math.sqrt(n) + 1e-12


def statistically_close(got, expected, se) -> bool:
    """Every component within :data:`Z_TOL` standard errors.

    A floor of ``1e-6 (1 + |expected|)`` leaves room for float32 rounding where an estimator
    has no spread at all (the pathwise gradient of a linear f).
    """
    return bool((np.abs(got - expected) <= Z_TOL * se + 1e-6 * (1 + np.abs(expected))).all())


def worst_frequency(counts: np.ndarray, probs: np.ndarray) -> tuple[int, float]:
    """The outcome whose observed frequency lies most standard errors from ``probs``, and by
    how many (binomial standard errors; where p is 0 or 1 the frequency must match exactly)."""
    counts, probs = np.asarray(counts), np.asarray(probs, dtype=np.float64)
    n = counts.sum()
    freq = counts / n
    se = np.sqrt(probs * (1 - probs) / n)
    off = np.abs(freq - probs)
    z = np.where(se > 0, off / np.maximum(se, 1e-300), np.where(off > 1e-12, np.inf, 0.0))
    worst = int(np.argmax(z))
    return worst, float(z[worst])


def frequencies_match(samples, probs: np.ndarray) -> tuple[bool, int, np.ndarray]:
    """Whether the frequency of every outcome in ``samples`` is within :data:`Z_TOL` standard
    errors of ``probs``; also the worst outcome and the frequencies."""
    counts = np.bincount(np.asarray(samples).reshape(-1), minlength=probs.shape[-1])
    freq = counts / counts.sum()
    se = np.sqrt(probs * (1 - probs) / counts.sum()) + 1e-12
    z = np.abs(freq - probs) / se
    return bool((z <= Z_TOL).all()), int(np.argmax(z)), freq


# ---------------------------------------------------------------------------------------------
# Properties
# ---------------------------------------------------------------------------------------------


def finite_differences(fn: Callable, x, eps: float = 1e-6):
    """Central differences of a scalar function of an array or a float64 tensor, same shape."""
    if is_torch(x):
        import torch

        grad = torch.zeros_like(x)
        flat = x.detach().clone().reshape(-1)
        for i in range(flat.numel()):
            plus, minus = flat.clone(), flat.clone()
            plus[i] += eps
            minus[i] -= eps
            grad.reshape(-1)[i] = (float(fn(plus.reshape(x.shape))) -
                                   float(fn(minus.reshape(x.shape)))) / (2 * eps)
        return grad
    x = np.asarray(x, dtype=np.float64)
    grad = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        plus, minus = x.copy(), x.copy()
        plus[i] += eps
        minus[i] -= eps
        grad[i] = (float(fn(plus)) - float(fn(minus))) / (2 * eps)
    return grad


def check_reproducible(run: Callable[[int], np.ndarray], describe: str, seed: int,
                       source: str, what: str = "estimate") -> None:
    """Same seed, same answer; the next seed, another answer.

    Args:
        run: ``run(seed)`` calls the student's code with a source of randomness made from
            ``seed`` and returns its answer as an array.
        describe: the call, for the message.
        seed: the seed.
        source: where every random number must come from, for the message (``"rng"``).
        what: what the answer is called in the message.
    """
    first, again, other = run(seed), run(seed), run(seed + 1)
    if not np.array_equal(first, again):
        fail(f"{describe} gave different {what}s for two {source}s with the same seed; draw "
             f"every sample from the {source} you are given")
    if np.array_equal(first, other):
        fail(f"{describe} gave the same {what} for seeds {seed} and {seed + 1}; draw every "
             f"sample from the {source} you are given, not from a fixed or global one")


def net_state(net) -> np.ndarray:
    """A network's parameters and buffers, flat, in the order of their names (the network,
    or its handle in the student's kernel: ``state_dict`` crosses the bridge as tensors)."""
    state = net.state_dict()
    if not state:
        return np.zeros(0)
    return np.concatenate([np.asarray(state[k].detach().numpy() if is_torch(state[k])
                                      else state[k], dtype=np.float64).reshape(-1)
                           for k in sorted(state)])


def check_network_moved(before, after, where: str, what: str) -> np.ndarray:
    """At least half of the network's numbers changed from ``before`` to ``after``; returns
    how far each moved."""
    delta = np.abs(net_state(after) - net_state(before))
    if delta.size == 0 or (delta > 0).mean() < 0.5:
        fail(f"{where}: after the step, {what} is where it was before it"
             f" ({int((delta > 0).sum())} of {delta.size} numbers moved): put its parameters "
             "in the optimizer, and call zero_grad, backward and step once per batch",
             "network_not_trained")
    return delta


def check_adam_first_step(before, after, lr: float, where: str, what: str,
                          mistake: str = "not_one_adam_step") -> None:
    """The network ``after`` is one Adam step with step size ``lr`` from ``before``, its first.

    Adam's first step moves each parameter by ``lr * g / (|g| + eps)``: never more than ``lr``,
    and close to ``lr`` wherever the gradient is well above ``eps``. So the largest move is at
    most ``lr`` (1% slack) and the 90th percentile at least half of it. A step size ten times
    off, two steps, or no step fails; so does plain SGD, whose moves scale with the gradient.
    """
    delta = check_network_moved(before, after, where, what)
    top, high = float(delta.max()) / lr, float(np.quantile(delta, 0.9)) / lr
    if not (top <= 1.01 and high >= 0.5):
        fail(f"{where}: the first step moved {what}'s parameters by up to {top:.3g} x lr "
             f"(and 90% of them by less than {high:.3g} x lr). Adam's first step moves "
             f"each parameter by lr * g / (|g| + eps): at most lr, and about lr where "
             f"the gradient is not tiny. So this is not one Adam step with lr={lr:g}: "
             "use torch.optim.Adam with the loop's own step size, one step per batch", mistake)
