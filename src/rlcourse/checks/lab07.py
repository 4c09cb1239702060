"""Visible checks for lab 07: TD targets, the DQN loss, fitted Q iteration, the replay buffer,
the target network, ε-greedy acting and the DQN loop.

Oracles, none of them the reference solution:

* for the targets and losses, the definitions on hand-made batches (in the hidden checks'
  oracles), with known mistakes run on the same input; the gradient of the DQN loss through
  both networks, which must reach the online network only;
* for fitted Q iteration, value iteration: on a tabular MDP whose data set holds every (s, a)
  with its next states in exact proportion to ``P``, a least-squares fit on one-hot features
  (:class:`~rlcourse.probes.OneHotQ`) makes FQI's iterates value iteration's, ``Q_k = B^k 0``,
  computed from the MDP's tables;
* for the replay buffer, transitions that carry their own index, so that every sampled row
  says which transition it is: the held set after wrap-around, a frequency test of uniform
  sampling within :data:`Z_TOL` standard errors, the seed, and the arrays it allocates;
* for the target network, states of course networks (:func:`~rlcourse.probes.course_q_network`)
  before and after, and after the online network moves again;
* for ε-greedy acting, exact action probabilities against frequencies over thousands of rows;
* for the loop, what it passed to its parts (:class:`~rlcourse.probes.Spied`), replayed: a
  gymnasium vector env stepped again with its actions, ε against its schedule, every batch
  row against what was stored, the target network against the online one at the last sync.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from rlcourse.bridge import in_kernel
from rlcourse.checks import CheckFailure, call, fail, gradient, register
from rlcourse.checks.oracles import oracle
from rlcourse.checks.toolkit import Z_TOL, diagnose, first_mismatch, fmt, is_torch, take_named
from rlcourse.probes import (  # noqa: F401  (helpers that run in the student's kernel)
    BufferScript,
    FittedQRun,
    NetworkQ,
    OneHotQ,
    Spied,
    WithQNetworks,
    course_q_network,
    module_state,
)

BATCH_KEYS = ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")


def _torch():
    import torch

    return torch


def _np(x, dtype=np.float64) -> np.ndarray:
    if is_torch(x):
        x = x.detach().numpy()
    return np.asarray(x, dtype=dtype)


def as_vector(value, describe: str, n: int) -> np.ndarray:
    """A ``(n,)`` tensor answer as float64; fail naming what is off."""
    torch = _torch()
    if not isinstance(value, torch.Tensor):
        fail(f"{describe} should return a torch.Tensor of shape ({n},), got "
             f"{type(value).__name__}", "not_a_tensor")
    if tuple(value.shape) != (n,):
        fail(f"{describe} should return shape ({n},), one target per row, got "
             f"{tuple(value.shape)}", "wrong_shape")
    array = value.detach().double().numpy()
    if not np.isfinite(array).all():
        fail(f"{describe} is not finite at index {int(np.argmax(~np.isfinite(array)))}",
             "not_finite")
    return array


def as_scalar(value, describe: str) -> float:
    """A 0-d (or one-element) tensor answer as a float."""
    if not is_torch(value) or value.numel() != 1:
        fail(f"{describe} returned {type(value).__name__}"
             f"{' of shape ' + str(tuple(value.shape)) if is_torch(value) else ''}; return a "
             "0-d torch tensor, the loss to minimize", "not_a_scalar_tensor")
    return float(value.detach().reshape(()))


# ---------------------------------------------------------------------------------------------
# (a) TD targets and the Huber loss
# ---------------------------------------------------------------------------------------------


def target_case(rng: np.random.Generator, n: int, n_actions: int, dtype, flags: str = "bool"):
    """Rewards, terminated flags (some True, some False; as bool or as 0/1 floats), and two
    ``(n, n_actions)`` tables of next-state values whose argmaxes often disagree."""
    torch = _torch()
    rewards = torch.tensor(rng.normal(size=n), dtype=dtype)
    terminated = np.zeros(n, bool)
    terminated[rng.choice(n, size=max(1, n // 3), replace=False)] = True
    terminated = (torch.tensor(terminated) if flags == "bool"
                  else torch.tensor(terminated.astype(np.float64), dtype=dtype))
    online = torch.tensor(rng.normal(scale=2.0, size=(n, n_actions)), dtype=dtype)
    target = torch.tensor(rng.normal(scale=2.0, size=(n, n_actions)), dtype=dtype)
    return rewards, terminated, online, target


def judge_vector(got: np.ndarray, want, mistakes, describe: str, formula: str,
                 atol: float) -> None:
    """Pass if ``got`` is ``want``; else name the mistake it matches, or where it differs."""
    want = np.asarray(want, dtype=np.float64)
    if np.allclose(got, want, atol=atol, rtol=1e-5):
        return
    hint = diagnose(got, [(np.asarray(m, dtype=np.float64), t) for m, t in mistakes],
                    atol=atol, rtol=1e-5)
    if hint:
        fail(f"{describe}: {hint}", take_named())
    fail(f"{describe} is wrong {first_mismatch(got, want, atol, 1e-5)}. {formula}", "unnamed")


def run_td_target(fn: Callable, case, gamma: float, describe: str) -> None:
    """One case of ``td_target``: the value, the rows, and the mistakes it matches."""
    rewards, terminated, _, target = case
    n, n_actions = target.shape
    out = call(fn, rewards.clone(), terminated.clone(), target.clone(), gamma,
               describe=describe)
    if is_torch(out) and tuple(out.shape) == (n_actions,) and n_actions != n:
        fail(f"{describe} returned shape ({n_actions},): the max runs over the batch axis. "
             "Take it over the actions, next_q.max(dim=1), one value per row",
             "max_over_the_batch_axis")
    got = as_vector(out, describe, n)
    want, mistakes = oracle("lab07.td_target", rewards, terminated, target, gamma)
    atol = 1e-5 if target.dtype == _torch().float32 else 1e-10
    judge_vector(got, want, mistakes, describe, "y = r + gamma (1 - terminated) max_a' "
                 "next_q[:, a']", atol)


@register("lab07.td_target")
def check_td_target(td_target: Callable, *, seed: int = 0) -> int:
    """td_target(rewards, terminated, next_q, gamma) -> r + gamma (1 - terminated) max next_q."""
    torch = _torch()
    rng = np.random.default_rng(700 + seed)
    n = 0
    # The first batch is square, so that a max over the wrong axis still gives one number a
    # row, and the check can say which axis it took.
    for rows, n_actions, dtype, flags, gamma in ((4, 4, torch.float64, "bool", 0.9),
                                                 (7, 3, torch.float64, "bool", 0.9),
                                                 (5, 4, torch.float32, "float", 0.99)):
        case = target_case(rng, rows, n_actions, dtype, flags)
        describe = (f"td_target(rewards ({rows},), terminated ({rows},) {flags}, next_q "
                    f"({rows}, {n_actions}) {str(dtype).replace('torch.', '')}, gamma={gamma})")
        run_td_target(td_target, case, gamma, describe)
        n += 1
    return n


def run_double_td_target(fn: Callable, case, gamma: float, describe: str) -> None:
    """One case of ``double_td_target``."""
    rewards, terminated, online, target = case
    n, n_actions = target.shape
    out = call(fn, rewards.clone(), terminated.clone(), online.clone(), target.clone(), gamma,
               describe=describe)
    got = as_vector(out, describe, n)
    want, mistakes = oracle("lab07.double_td_target", rewards, terminated, online, target, gamma)
    atol = 1e-5 if target.dtype == _torch().float32 else 1e-10
    judge_vector(got, want, mistakes, describe, "y = r + gamma (1 - terminated) "
                 "next_q_target[i, argmax_a' next_q_online[i, a']]", atol)


@register("lab07.double_td_target")
def check_double_td_target(double_td_target: Callable, *, seed: int = 0) -> int:
    """double_td_target(rewards, terminated, next_q_online, next_q_target, gamma)."""
    torch = _torch()
    rng = np.random.default_rng(710 + seed)
    n = 0
    for rows, n_actions, dtype, flags, gamma in ((8, 3, torch.float64, "bool", 0.9),
                                                 (6, 2, torch.float32, "float", 0.97)):
        case = target_case(rng, rows, n_actions, dtype, flags)
        describe = (f"double_td_target(rewards ({rows},), terminated ({rows},) {flags}, "
                    f"next_q_online ({rows}, {n_actions}), next_q_target ({rows}, {n_actions}), "
                    f"gamma={gamma})")
        run_double_td_target(double_td_target, case, gamma, describe)
        n += 1
    return n


def huber_case(rng: np.random.Generator, n: int, delta: float, dtype):
    """Predictions and targets whose errors lie on both sides of ``delta``, with both signs."""
    torch = _torch()
    scale = np.where(np.arange(n) % 2 == 0, 0.4, 3.0) * delta
    errors = rng.uniform(0.2, 1.0, size=n) * scale * rng.choice([-1.0, 1.0], size=n)
    target = rng.normal(size=n)
    return (torch.tensor(target + errors, dtype=dtype), torch.tensor(target, dtype=dtype))


def run_huber(fn: Callable, pred, target, delta: float, describe: str) -> None:
    """One case of ``huber_loss``: its value, its gradient, and the mistakes they match."""
    out = call(fn, pred.clone(), target.clone(), delta, describe=describe)
    got = as_scalar(out, describe)
    want, want_grad, mistakes = oracle("lab07.huber_loss", pred, target, delta)
    atol = 1e-6 if pred.dtype == _torch().float32 else 1e-12
    if not math.isclose(got, want, rel_tol=1e-5, abs_tol=atol):
        hint = diagnose(np.array(got), [(np.array(m), t) for m, t in mistakes], atol=atol,
                        rtol=1e-5)
        fail(f"{describe} is {got:.6g}, expected {want:.6g}" +
             (f": {hint}" if hint else ". Per element, e^2 / 2 where |e| <= delta and "
              "delta (|e| - delta / 2) beyond, then the mean"), take_named() if hint
             else "unnamed")
    grads = gradient(fn, [pred, target], "sum", (), describe=describe, extra_args=(delta,))
    if grads[0] is None:
        fail(f"{describe} has no gradient path to pred; build it from pred with torch "
             "operations", "no_gradient_to_pred")
    g = np.asarray(grads[0], dtype=np.float64)
    if not np.allclose(g, want_grad, atol=atol, rtol=1e-4):
        fail(f"{describe}: d loss / d pred is wrong {first_mismatch(g, want_grad, atol, 1e-4)}; "
             "it is clamp(pred - target, -delta, delta) / n", "wrong_gradient")


@register("lab07.huber_loss")
def check_huber_loss(huber_loss: Callable, *, seed: int = 0) -> int:
    """huber_loss(pred, target, delta) -> mean Huber loss."""
    torch = _torch()
    rng = np.random.default_rng(720 + seed)
    n = 0
    for size, delta, dtype in ((8, 1.0, torch.float64), (6, 2.5, torch.float64),
                               (5, 0.5, torch.float32)):
        pred, target = huber_case(rng, size, delta, dtype)
        describe = (f"huber_loss(pred ({size},), target ({size},), delta={delta}) with errors "
                    f"{fmt((pred - target).numpy(), 2)}")
        run_huber(huber_loss, pred, target, delta, describe)
        n += 1
    # The default delta is 1.
    pred, target = huber_case(rng, 6, 1.0, torch.float64)
    describe = "huber_loss(pred (6,), target (6,)) with the default delta"
    got = as_scalar(call(huber_loss, pred.clone(), target.clone(), describe=describe), describe)
    want = oracle("lab07.huber_loss", pred, target, 1.0)[0]
    if not math.isclose(got, want, rel_tol=1e-6, abs_tol=1e-12):
        fail(f"{describe} is {got:.6g}, expected {want:.6g} with delta = 1: keep the default "
             "delta=1.0", "wrong_default_delta")
    return n + 1


# ---------------------------------------------------------------------------------------------
# (b) the DQN loss
# ---------------------------------------------------------------------------------------------


def transition_batch(rng: np.random.Generator, n: int, obs_dim: int, n_actions: int) -> dict:
    """A batch of ``n`` transitions as tensors, with rows that are terminated, truncated, both
    and neither."""
    torch = _torch()
    terminated = np.zeros(n, bool)
    truncated = np.zeros(n, bool)
    rows = rng.permutation(n)
    terminated[rows[: n // 4]] = True
    truncated[rows[n // 4: n // 2]] = True
    terminated[rows[n // 2]] = truncated[rows[n // 2]] = True
    return {"obs": torch.tensor(rng.normal(size=(n, obs_dim)), dtype=torch.float32),
            "actions": torch.tensor(rng.integers(0, n_actions, size=n)),
            "rewards": torch.tensor(rng.normal(size=n), dtype=torch.float32),
            "next_obs": torch.tensor(rng.normal(size=(n, obs_dim)), dtype=torch.float32),
            "terminated": torch.tensor(terminated), "truncated": torch.tensor(truncated)}


def run_dqn_loss(fn: Callable, specs: list, batch: dict, gamma: float, double: bool,
                 delta: float, describe: str) -> None:
    """One case of ``dqn_loss`` with two course networks built in the kernel: the loss, and
    where its gradient goes."""
    answer = call(in_kernel(WithQNetworks(fn, specs, (batch, gamma, double, delta),
                                          backward=True)).run, describe=describe)
    got = as_scalar(answer["answer"], describe)
    want, want_grads, mistakes = oracle("lab07.dqn_loss", specs, batch, gamma, double, delta)
    if not math.isclose(got, want, rel_tol=1e-5, abs_tol=1e-6):
        hint = diagnose(np.array(got), [(np.array(m), t) for m, t in mistakes], atol=1e-6,
                        rtol=1e-5)
        fail(f"{describe} is {got:.6g}, expected {want:.6g}" +
             (f": {hint}" if hint else ". The loss is huber_loss(Q(obs)[i, actions[i]], y_i, "
              "delta) with y from td_target (or double_td_target) on target_net(next_obs)"),
             take_named() if hint else "unnamed")
    if not answer["attached"]:
        fail(f"{describe} returned a tensor without a graph: the loss must be differentiable "
             "in q_net's parameters (compute Q(s, a) outside torch.no_grad)", "no_graph")
    online_grads, target_grads = answer["grads"]
    if any(g is not None and np.abs(_np(g)).max() > 0 for g in target_grads):
        fail(f"{describe}: the gradient reaches target_net's parameters. The target y is a "
             "constant of the regression: compute it under torch.no_grad() (or .detach() it), "
             "so that a step moves Q(s, a) towards y and not y towards Q(s, a)",
             "target_not_detached")
    flat = np.concatenate([np.zeros(_np(w).size) if g is None else _np(g).reshape(-1)
                           for g, w in zip(online_grads, want_grads, strict=True)])
    want_flat = np.concatenate([_np(w).reshape(-1) for w in want_grads])
    if not np.allclose(flat, want_flat, atol=1e-5, rtol=1e-3):
        fail(f"{describe}: the gradient on q_net's parameters is wrong "
             f"{first_mismatch(flat, want_flat, 1e-5, 1e-3)}. The value is right, so the "
             "target must be what carries a gradient: when Double DQN asks q_net for the "
             "argmax at next_obs, do it under torch.no_grad() too", "online_target_not_detached")


@register("lab07.dqn_loss", uses={"td_target": "lab07.td_target",
                                  "double_td_target": "lab07.double_td_target",
                                  "huber_loss": "lab07.huber_loss"})
def check_dqn_loss(dqn_loss: Callable, *, seed: int = 0) -> int:
    """dqn_loss(q_net, target_net, batch, gamma, double, delta) -> scalar tensor."""
    rng = np.random.default_rng(730 + seed)
    n = 0
    for double, gamma, delta in ((False, 0.9, 1.0), (True, 0.95, 2.0)):
        specs = [{"obs_dim": 4, "n_actions": 3, "hidden": (8,), "seed": 731 + seed + n},
                 {"obs_dim": 4, "n_actions": 3, "hidden": (8,), "seed": 1731 + seed + n}]
        batch = transition_batch(rng, 12, 4, 3)
        describe = (f"dqn_loss(q_net, target_net, batch of 12 transitions (3 terminated, 3 "
                    f"truncated, 1 both), gamma={gamma}, double={double}, delta={delta})")
        run_dqn_loss(dqn_loss, specs, batch, gamma, double, delta, describe)
        n += 1
    return n


# ---------------------------------------------------------------------------------------------
# (c) fitted Q iteration
# ---------------------------------------------------------------------------------------------


def proportional_mdp(rng: np.random.Generator, n_states: int, n_actions: int, copies: int):
    """A random MDP (its last state terminal) whose ``P`` is a multiple of ``1 / copies``, and
    a data set that holds every (s, a) of a non-terminal state ``copies`` times, with next
    states in exact proportion to ``P``; some transitions are marked truncated (a time limit
    there, not a terminal state). Rows shuffled."""
    from rlcourse.mdp import TabularMDP

    P = np.zeros((n_states, n_actions, n_states))
    R = rng.normal(size=(n_states, n_actions, n_states))
    terminal = np.zeros(n_states, bool)
    terminal[-1] = True
    rows = []
    for s in range(n_states - 1):
        for a in range(n_actions):
            nexts = rng.integers(0, n_states, size=copies)
            for s2 in nexts:
                P[s, a, s2] += 1.0 / copies
                rows.append((s, a, R[s, a, s2], s2, bool(terminal[s2])))
    P[-1, :, -1] = 1.0
    mdp = TabularMDP(P, R, 0.9, terminal, name="proportional")
    rows = [rows[i] for i in rng.permutation(len(rows))]
    truncated = np.array([not r[4] and rng.random() < 0.2 for r in rows])
    data = {"obs": np.array([r[0] for r in rows], np.int64),
            "actions": np.array([r[1] for r in rows], np.int64),
            "rewards": np.array([r[2] for r in rows]),
            "next_obs": np.array([r[3] for r in rows], np.int64),
            "terminated": np.array([r[4] for r in rows]), "truncated": truncated}
    return mdp, data


def run_fqi(fn: Callable, mdp, data: dict, n_iterations: int, gamma: float,
            describe: str) -> None:
    """FQI with a one-hot least-squares Q, from random initial values, against value
    iteration's iterates."""
    init = np.round(np.random.default_rng(len(data["rewards"])).normal(
        scale=3.0, size=(mdp.n_states, mdp.n_actions)), 3)
    q = OneHotQ(mdp.n_states, mdp.n_actions, init)
    out = call(fn, data, q, n_iterations, gamma, describe=describe)
    if not isinstance(out, (list, tuple)) or len(out) != n_iterations:
        fail(f"{describe} returned {type(out).__name__}"
             f"{' of length ' + str(len(out)) if isinstance(out, (list, tuple)) else ''}; "
             f"return the list of the {n_iterations} target vectors, one per iteration",
             "not_one_target_vector_per_iteration")
    n = len(data["rewards"])
    want, mistakes = oracle("lab07.fqi_targets", mdp, data, n_iterations, gamma, init)
    for k, (got_k, want_k) in enumerate(zip(out, want, strict=True)):
        got_k = np.asarray(got_k, dtype=np.float64) if not is_torch(got_k) else _np(got_k)
        where = f"{describe}: iteration {k + 1}'s targets"
        if got_k.shape != (n,):
            fail(f"{where} have shape {got_k.shape}; one target per transition, ({n},)",
                 "wrong_target_shape")
        if np.allclose(got_k, want_k, atol=1e-8, rtol=1e-7):
            continue
        hint = diagnose(got_k, [(m[k], t) for m, t in mistakes], atol=1e-8, rtol=1e-7)
        if hint:
            fail(f"{where} are wrong: {hint}", take_named())
        fail(f"{where} are wrong {first_mismatch(got_k, want_k, 1e-8, 1e-7)}. With one-hot "
             f"features and this data, FQI is value iteration: y_i = r_i + gamma (1 - "
             "terminated_i) max_a' Q_(k-1)(s'_i, a'), with Q_(k-1) = q.predict before this "
             "iteration's q.fit (Q_0: its prediction before any fit)", "unnamed")


@register("lab07.fitted_q_iteration")
def check_fitted_q_iteration(fitted_q_iteration: Callable, *, seed: int = 0) -> int:
    """fitted_q_iteration(data, q, n_iterations, gamma) -> the list of target vectors."""
    rng = np.random.default_rng(740 + seed)
    n = 0
    for n_states, n_actions, copies, iterations, gamma in ((5, 2, 4, 6, 0.9),
                                                           (4, 3, 2, 3, 1.0)):
        mdp, data = proportional_mdp(rng, n_states, n_actions, copies)
        describe = (f"fitted_q_iteration(data of {len(data['rewards'])} transitions on a "
                    f"{n_states}-state MDP, q=OneHotQ({n_states}, {n_actions}) starting from "
                    "random values, "
                    f"n_iterations={iterations}, gamma={gamma})")
        run_fqi(fitted_q_iteration, mdp, data, iterations, gamma, describe)
        n += 1
    return n


# ---------------------------------------------------------------------------------------------
# (d) the replay buffer
# ---------------------------------------------------------------------------------------------


def vector_stream(n_steps: int, n_envs: int, obs_shape: tuple, dtype) -> tuple[list, dict]:
    """``n_steps`` calls of ``envs.step`` on ``n_envs`` sub-envs, as a real NEXT_STEP loop makes
    them, with numbered observations.

    Step ``t`` of sub-env ``e`` is entry ``k = t * n_envs + e``: its observation's entries are
    ``k % 200`` (so its ``next_obs``, the next step's observation, holds ``(k + n_envs) % 200``),
    its action ``k % 3``, its reward ``k / 10``. Episodes end every few steps, each sub-env at
    its own steps, terminated, truncated or both in turn, and the call after an end is that
    sub-env's autoreset step (reward 0, both flags False).

    Returns:
        ``(script, truth)``: the ``["add", obs, actions, rewards, next_obs, terminated,
        truncated, autoreset]`` steps, and ``truth`` with the ``(n_steps, n_envs)`` arrays
        ``actions``, ``rewards``, ``terminated``, ``truncated``, ``autoreset``.
    """
    def observation(t):
        k = t * n_envs + np.arange(n_envs)
        return (k % 200).reshape(n_envs, *([1] * len(obs_shape))) * np.ones(
            (n_envs, *obs_shape))

    truth = {name: np.zeros((n_steps, n_envs), kind) for name, kind in (
        ("actions", np.int64), ("rewards", np.float64), ("terminated", bool),
        ("truncated", bool), ("autoreset", bool))}
    script, autoreset = [], np.zeros(n_envs, bool)
    for t in range(n_steps):
        k = t * n_envs + np.arange(n_envs)
        phase = t + np.arange(n_envs)
        ends = (phase % 4 == 3) & ~autoreset
        kind = (phase // 4) % 3  # 0: terminated, 1: truncated, 2: both
        terminated, truncated = ends & (kind != 1), ends & (kind != 0)
        rewards = np.where(autoreset, 0.0, k / 10)
        for name, value in (("actions", k % 3), ("rewards", rewards),
                            ("terminated", terminated), ("truncated", truncated),
                            ("autoreset", autoreset)):
            truth[name][t] = value
        script.append(["add", observation(t).astype(dtype), k % 3, rewards.astype(np.float32),
                       observation(t + 1).astype(dtype), terminated, truncated,
                       autoreset.copy()])
        autoreset = terminated | truncated
    return script, truth


def script_buffer(cls: Callable, capacity: int, n_envs: int, obs_shape: tuple, dtype,
                  seed: int, script: list, describe: str) -> dict:
    """Run ``cls`` through ``script`` in the kernel (:class:`BufferScript`)."""
    args = {"capacity": capacity, "n_envs": n_envs, "obs_shape": obs_shape,
            "obs_dtype": np.dtype(dtype).name, "seed": seed}
    answer = call(in_kernel(BufferScript(cls, args, script)).run, describe=describe)
    if not isinstance(answer, dict) or "results" not in answer:
        fail(f"{describe}: the script came back malformed; run the notebook from the top",
             "malformed_record")
    return answer


def sampled_ids(sample, describe: str, batch_size: int, obs_shape: tuple, dtype,
                n_envs: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """The entry numbers (mod 200) of every sampled row's obs and next_obs, and the sample as
    numpy arrays, after checking its keys, shapes and dtypes."""
    if not isinstance(sample, dict):
        fail(f"{describe}: sample(...) returned {type(sample).__name__}; return a dict with the "
             f"keys {list(BATCH_KEYS)}", "sample_not_a_dict")
    missing = [k for k in BATCH_KEYS if k not in sample]
    if missing:
        fail(f"{describe}: sample(...) has no {missing}; it needs {list(BATCH_KEYS)}",
             "sample_missing_keys")
    arrays = {k: _np(sample[k], None) if is_torch(sample[k]) else np.asarray(sample[k])
              for k in BATCH_KEYS}
    for key in ("obs", "next_obs"):
        if arrays[key].shape != (batch_size, *obs_shape):
            fail(f"{describe}: sample({batch_size})[{key!r}] has shape {arrays[key].shape}, "
                 f"expected {(batch_size, *obs_shape)}: one row per transition, each a "
                 "sub-env's observation", "wrong_sample_shape")
        if arrays[key].dtype != np.dtype(dtype):
            fail(f"{describe}: sample({batch_size})[{key!r}] is {arrays[key].dtype}; the "
                 f"buffer was made with obs_dtype={np.dtype(dtype).name}. Store and return "
                 "observations in their own dtype (a uint8 frame is 1 byte a pixel; as float32 "
                 "it is 4)", "observations_not_in_their_dtype")
    for key in ("actions", "rewards", "terminated", "truncated"):
        if arrays[key].shape != (batch_size,):
            fail(f"{describe}: sample({batch_size})[{key!r}] has shape {arrays[key].shape}, "
                 f"expected ({batch_size},)", "wrong_sample_shape")
    ids = arrays["obs"].reshape(batch_size, -1)[:, 0].astype(np.int64) if obs_shape else \
        arrays["obs"].astype(np.int64)
    nexts = arrays["next_obs"].reshape(batch_size, -1)[:, 0].astype(np.int64) if obs_shape \
        else arrays["next_obs"].astype(np.int64)
    return ids, nexts, arrays


def check_rows(ids: np.ndarray, nexts: np.ndarray, arrays: dict, describe: str, truth: dict,
               held: np.ndarray, n_envs: int) -> np.ndarray:
    """Each row is an entry the buffer still holds, that is a transition, and whose fields
    (next_obs included) are that entry's. Returns the entry number of every row."""
    n_steps = truth["actions"].shape[0]
    # Observations repeat every 200 entries: map each row to the newest entry with that number
    # (the scripts here keep fewer than 200 entries, so it is unique).
    newest = {k % 200: k for k in range((n_steps + 1) * n_envs)}
    entry = np.array([newest.get(int(i) % 200, -1) for i in ids])
    steps, envs = np.divmod(entry, n_envs)
    after = [r for r in range(len(ids)) if steps[r] == n_steps]
    if after:
        r = after[0]
        fail(f"{describe}: sampled row {r} has as its obs sub-env {envs[r]}'s next_obs at the "
             f"newest call ({n_steps}): the row after the newest holds only that observation, "
             "not a transition (its action, reward and flags are an overwritten step's)",
             "samples_the_row_after_the_newest")
    gone = [r for r in range(len(ids)) if entry[r] < 0 or steps[r] not in held]
    if gone:
        r = gone[0]
        fail(f"{describe}: sampled row {r} is the step of sub-env {envs[r]} at call "
             f"{steps[r] + 1}, which the buffer no longer holds (it holds calls "
             f"{held.min() + 1} to {held.max() + 1}). When full, each add overwrites the "
             "oldest call", "samples_overwritten_transitions")
    # A transition's next_obs is its sub-env's next observation: n_envs entries on.
    if not np.array_equal((nexts - ids) % 200, np.full(len(ids), n_envs % 200)):
        r = int(np.argmax((nexts - ids) % 200 != n_envs % 200))
        fail(f"{describe}: sampled row {r} has the obs of sub-env {envs[r]}'s step at call "
             f"{steps[r] + 1} and a next_obs that is not that sub-env's next observation; "
             "next_obs of (row i, sub-env e) is obs of (row i + 1, sub-env e)",
             "fields_of_different_transitions")
    auto = truth["autoreset"][steps, envs]
    if auto.any():
        r = int(np.argmax(auto))
        fail(f"{describe}: sampled row {r} is sub-env {envs[r]}'s autoreset step at call "
             f"{steps[r] + 1}: that call only reset the sub-env (it ignored the action, its "
             "reward is 0), so it is not a transition. Mark it when it is added (autoreset[i] "
             "is True) and never sample it", "stores_the_autoreset_step")
    for key in ("actions", "rewards", "terminated", "truncated"):
        want = truth[key][steps, envs].astype(np.float64)
        got = arrays[key].astype(np.float64)
        if np.allclose(got, want, atol=1e-5, rtol=1e-6):
            continue
        r = int(np.argmax(~np.isclose(got, want, atol=1e-5, rtol=1e-6)))
        other = "terminated" if key == "truncated" else "truncated"
        swapped = key in ("terminated", "truncated") and np.array_equal(
            arrays[other].astype(bool), truth[key][steps, envs])
        merged = key == "terminated" and np.array_equal(
            arrays[key].astype(bool), (truth["terminated"] | truth["truncated"])[steps, envs])
        fail(f"{describe}: sampled row {r} (sub-env {envs[r]} at call {steps[r] + 1}) has "
             f"{key} = {arrays[key][r]}, but that step was added with {key} = "
             f"{truth[key][steps[r], envs[r]]}" +
             (": terminated and truncated are swapped" if swapped else
              ": it stores terminated | truncated as terminated; keep them apart, a time "
              "limit is not a terminal state" if merged else ""),
             "flags_swapped" if swapped else
             "truncation_stored_as_termination" if merged else f"wrong_{key}")
    return entry


def held_transitions(truth: dict, capacity: int, n_calls: int) -> tuple[np.ndarray, np.ndarray]:
    """The calls a buffer holds after ``n_calls`` adds, and the entries among them that are
    transitions (as ``t * n_envs + e``)."""
    n_envs = truth["actions"].shape[1]
    held = np.arange(max(0, n_calls - capacity), n_calls)
    entries = np.array([t * n_envs + e for t in held for e in range(n_envs)
                        if not truth["autoreset"][t, e]], np.int64)
    return held, entries


# What a sample can show of a wrong length: a more precise name for the same mistake.
_SAMPLED_EVIDENCE = ("stores_the_autoreset_step", "samples_the_row_after_the_newest",
                     "samples_overwritten_transitions")


def run_buffer_wraparound(cls: Callable, seed: int, capacity: int, n_envs: int, n_calls: int,
                          obs_shape: tuple, dtype, describe: str) -> int:
    """Add ``n_calls`` numbered vector steps (checking what add returns and len after each),
    then sample and test which transitions come back, and how often."""
    script, truth = vector_stream(n_calls, n_envs, obs_shape, dtype)
    steps = []
    for s in script:
        steps += [s, ["len"]]
    # The adds and lengths first, on their own: a wrong length can make sampling crash.
    results = script_buffer(cls, capacity, n_envs, obs_shape, dtype, seed, steps,
                            describe)["results"]
    wrong_len = None
    for t in range(n_calls):
        added, length = results[2 * t], results[2 * t + 1]
        want_added = int((~truth["autoreset"][t]).sum())
        if isinstance(added, bool) or not isinstance(added, (int, np.integer)) or \
                int(added) != want_added:
            fail(f"{describe}: add returned {added!r} at call {t + 1} (autoreset = "
                 f"{truth['autoreset'][t].astype(int).tolist()}); return the number of "
                 f"transitions it added, {want_added}: the sub-envs not at their autoreset "
                 "step", "wrong_count_returned")
        held, entries = held_transitions(truth, capacity, t + 1)
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or \
                int(length) != entries.size:
            wrong_len = (f"{describe}: len(buffer) is {length!r} after {t + 1} adds, expected "
                         f"{entries.size}: it counts the transitions held, the sub-envs' steps "
                         f"in the last capacity={capacity} calls that are not autoreset steps",
                         "wrong_len")
            break
    batch, n_batches = 500, 8
    steps += [["sample", batch] for _ in range(n_batches)]
    try:
        results = script_buffer(cls, capacity, n_envs, obs_shape, dtype, seed, steps,
                                describe)["results"]
        held, entries = held_transitions(truth, capacity, n_calls)
        seen = []
        for sample in results[2 * n_calls:]:
            ids, nexts, arrays = sampled_ids(sample, describe, batch, obs_shape, dtype, n_envs)
            seen.append(check_rows(ids, nexts, arrays, describe, truth, held, n_envs))
    except CheckFailure as failure:
        if wrong_len is None or failure.mistake in _SAMPLED_EVIDENCE:
            raise
        fail(*wrong_len)
    if wrong_len is not None:
        fail(*wrong_len)
    seen = np.concatenate(seen)
    counts = np.array([(seen == k).sum() for k in entries])
    freq = counts / seen.size
    p = 1.0 / entries.size
    se = math.sqrt(p * (1 - p) / seen.size)
    worst = int(np.argmax(np.abs(freq - p)))
    if abs(freq[worst] - p) > Z_TOL * se:
        t, e = divmod(int(entries[worst]), n_envs)
        newest = freq[entries // n_envs == held.max()].mean()
        fail(f"{describe}: over {seen.size} sampled rows, sub-env {e}'s step at call {t + 1} "
             f"came back with frequency {freq[worst]:.3f}, but each of the {entries.size} "
             f"transitions held should come back with 1/{entries.size} = {p:.3f} (within "
             f"{Z_TOL:g} standard errors, {Z_TOL * se:.3f}). Draw uniformly from all the "
             "transitions held, for example np.flatnonzero of the mask of whole transitions "
             "and rng.integers(0, that many, size=batch_size)" +
             (", not only the newest" if newest > 1.3 * p or (counts == 0).any() else ""),
             "sampling_not_uniform")
    return 1


def run_buffer_seed(cls: Callable, seed: int, describe: str) -> int:
    """Same seed, same samples; another seed, other samples."""
    script, _ = vector_stream(12, 2, (2,), np.float32)
    script += [["sample", 16], ["sample", 16]]
    runs = [script_buffer(cls, 16, 2, (2,), np.float32, s, script, describe)["results"][-2:]
            for s in (seed, seed, seed + 1)]

    def ids(run):
        return np.concatenate([np.asarray(_np(r["obs"]) if is_torch(r["obs"]) else r["obs"])
                               .reshape(16, -1)[:, 0] for r in run])

    first, again, other = (ids(r) for r in runs)
    if not np.array_equal(first, again):
        fail(f"{describe}: two buffers made with seed={seed} and given the same steps sampled "
             "different rows; draw from a Generator made from the seed "
             "(np.random.default_rng(seed)), kept on the buffer", "not_seeded")
    if np.array_equal(first, other):
        fail(f"{describe}: buffers made with seed={seed} and seed={seed + 1} sampled the same "
             "rows; the seed must choose the draws", "ignores_seed")
    return 1


def run_buffer_memory(cls: Callable, seed: int, capacity: int, n_envs: int, obs_shape: tuple,
                      describe: str) -> int:
    """uint8 frames stay uint8, each stored once, in arrays allocated once."""
    script, _ = vector_stream(capacity + 5, n_envs, obs_shape, np.uint8)
    script.append(["sample", 8])
    answer = script_buffer(cls, capacity, n_envs, obs_shape, np.uint8, seed, script, describe)
    sampled_ids(answer["results"][-1], describe, 8, obs_shape, np.uint8, n_envs)
    before, after = answer["footprint"]
    obs_bytes = int(np.prod(obs_shape))
    grown = [name for name, info in after.items()
             if info["kind"] != "array" and info.get("length", 0) >
             before.get(name, {}).get("length", 0)]
    if grown:
        fail(f"{describe}: `{grown[0]}` grows as steps are added "
             f"({before.get(grown[0], {}).get('length', 0)} items before the first add, "
             f"{after[grown[0]]['length']} after {capacity + 5}). Allocate every field once, in "
             "__init__, as an array, and write into it", "grows_a_python_list")
    changed = [name for name, info in after.items() if info["kind"] == "array"
               and info != before.get(name)]
    if changed:
        fail(f"{describe}: the array `{changed[0]}` changed as steps were added; allocate each "
             "field once, at construction", "arrays_reallocated")
    n_dims = len(obs_shape)
    frames = [name for name, info in after.items() if info["kind"] == "array"
              and tuple(info["shape"][len(info["shape"]) - n_dims:]) == tuple(obs_shape)
              and len(info["shape"]) > n_dims
              and int(np.prod(info["shape"][: len(info["shape"]) - n_dims])) >= capacity * n_envs]
    if not frames:
        fail(f"{describe}: no attribute is an array of observations, shape "
             f"{(capacity + 1, n_envs, *obs_shape)}; store them in one array allocated in "
             "__init__", "observations_not_preallocated")
    wide = [name for name in frames if after[name]["dtype"] != "uint8"]
    if wide:
        fail(f"{describe}: `{wide[0]}` holds the uint8 frames as {after[wide[0]]['dtype']}, "
             f"{np.dtype(after[wide[0]]['dtype']).itemsize} times the memory they need; "
             "allocate it with dtype=obs_dtype", "observations_not_in_their_dtype")
    frame_bytes = sum(after[name]["nbytes"] for name in frames)
    once = (capacity + 1) * n_envs * obs_bytes
    if frame_bytes > (capacity + 2) * n_envs * obs_bytes:
        fail(f"{describe}: the arrays of observations ({', '.join(f'`{n}`' for n in frames)}) "
             f"take {frame_bytes} bytes, {frame_bytes / once:.1f} times the {once} that "
             f"capacity + 1 = {capacity + 1} rows of {n_envs} observations need. A "
             "transition's next_obs is the next row's obs: store each observation once",
             "observations_stored_twice")
    total = sum(info["nbytes"] for info in after.values() if info["kind"] == "array")
    limit = (capacity + 2) * n_envs * (obs_bytes + 64)
    if total > limit:
        fail(f"{describe}: the buffer's arrays take {total} bytes for {capacity} calls of "
             f"{n_envs} sub-envs with {obs_bytes}-byte observations; the observations once "
             f"plus the scalars need at most {limit}", "too_much_memory")
    return 1


@register("lab07.replay_buffer")
def check_replay_buffer(replay_buffer: Callable, *, seed: int = 0) -> int:
    """ReplayBuffer(capacity, n_envs, obs_shape, obs_dtype, seed): add, sample, len."""
    n = 0
    for capacity, n_envs, n_calls in ((6, 2, 4), (6, 2, 15), (5, 1, 13)):
        describe = (f"ReplayBuffer(capacity={capacity}, n_envs={n_envs}, obs_shape=(3,), "
                    f"obs_dtype=float32, seed={seed}) after {n_calls} calls of add, with "
                    "episodes ending (terminated, truncated or both) and autoreset steps")
        n += run_buffer_wraparound(replay_buffer, seed, capacity, n_envs, n_calls, (3,),
                                   np.float32, describe)
    n += run_buffer_seed(replay_buffer, seed, f"ReplayBuffer(capacity=16, n_envs=2, "
                                              f"obs_shape=(2,), seed={seed})")
    n += run_buffer_memory(replay_buffer, seed, 40, 2, (4, 21, 21),
                           "ReplayBuffer(capacity=40, n_envs=2, obs_shape=(4, 21, 21), "
                           "obs_dtype=uint8)")
    return n


# ---------------------------------------------------------------------------------------------
# (e) the target network, the ε schedule and acting
# ---------------------------------------------------------------------------------------------


def _states_equal(a: dict, b: dict, atol: float = 0.0) -> list:
    """The names at which two states differ."""
    return [k for k in a if not np.allclose(_np(a[k]), _np(b[k]), atol=atol, rtol=0)]


def run_hard_update(fn: Callable, specs: list, describe: str) -> None:
    """``hard_update`` on two course networks: a copy, in place, of parameters and buffers."""
    answer = call(in_kernel(WithQNetworks(fn, specs, (), perturb=True)).run, describe=describe)
    (target0, online0), (target1, online1) = answer["before"], answer["after"]
    if _states_equal(online0, online1):
        fail(f"{describe} changed the online network; copy from it into the target, "
             "hard_update(target, online)", "writes_into_online")
    if not _states_equal(target0, target1):
        fail(f"{describe} left the target network as it was; copy every parameter and buffer "
             "of online into target in place (target.load_state_dict(online.state_dict()), or "
             "copy_ under no_grad). Rebinding a name (target = online) changes nothing "
             "outside the function", "target_not_updated")
    off = _states_equal(target1, online0)
    if off:
        buffers = [k for k in off if "running" in k or "num_batches" in k]
        fail(f"{describe}: after the call the target's {off[0]} differs from the online "
             "network's" + ("; the buffers (BatchNorm's running statistics) must be copied "
                            "too: use state_dict(), which holds parameters and buffers"
                            if buffers else ""),
             "buffers_not_copied" if buffers else "not_a_copy")
    moved = _states_equal(target1, answer["perturbed"][0])
    if moved:
        fail(f"{describe}: when the online network's parameters move afterwards, the target's "
             f"{moved[0]} moves with them: the two share tensors. Copy the values "
             "(t.copy_(o)), don't assign o or o.data", "shares_tensors")


def run_polyak_update(fn: Callable, specs: list, tau: float, describe: str) -> None:
    """``polyak_update`` on two course networks, against the averaged state."""
    answer = call(in_kernel(WithQNetworks(fn, specs, (tau,), perturb=True)).run,
                  describe=describe)
    (_, online0), (target1, online1) = answer["before"], answer["after"]
    if _states_equal(online0, online1):
        fail(f"{describe} changed the online network; only the target moves",
             "writes_into_online")
    want, mistakes = oracle("lab07.polyak", specs, tau)
    off = _states_equal(target1, want, atol=1e-6)
    if off:
        named = next((t for m, t in mistakes if not _states_equal(target1, m, atol=1e-6)), None)
        if named:
            fail(f"{describe}: {named}", take_named_id(named))
        buffers = [k for k in off if "running" in k or "num_batches" in k]
        fail(f"{describe}: after the call the target's {off[0]} is wrong" +
             ("; average the float buffers (BatchNorm's running statistics) the same way "
              "and copy the integer ones: state_dict() holds both" if buffers else
              ": theta_target <- tau theta_online + (1 - tau) theta_target"),
             "buffers_not_averaged" if buffers else "unnamed")
    moved = _states_equal(target1, answer["perturbed"][0])
    if moved:
        fail(f"{describe}: when the online network moves afterwards, the target's {moved[0]} "
             "moves with it: update the target's own tensors in place", "shares_tensors")


def take_named_id(message: str) -> str:
    """The id of a mistake named by its message."""
    from rlcourse.checks.toolkit import mistake_id

    return mistake_id(message)


def update_specs(seed: int, norm: bool) -> list:
    """Two course networks, target and online, with or without BatchNorm buffers."""
    return [{"obs_dim": 3, "n_actions": 2, "hidden": (5,), "seed": 760 + seed, "norm": norm},
            {"obs_dim": 3, "n_actions": 2, "hidden": (5,), "seed": 1760 + seed, "norm": norm}]


@register("lab07.hard_update")
def check_hard_update(hard_update: Callable, *, seed: int = 0) -> int:
    """hard_update(target, online): copy online into target, in place."""
    for norm in (False, True):
        what = "with BatchNorm buffers" if norm else "of Linear layers"
        run_hard_update(hard_update, update_specs(seed, norm),
                        f"hard_update(target, online), two networks {what}")
    return 2


@register("lab07.polyak_update")
def check_polyak_update(polyak_update: Callable, *, seed: int = 0) -> int:
    """polyak_update(target, online, tau): target <- tau online + (1 - tau) target."""
    n = 0
    for norm, tau in ((False, 0.1), (True, 0.75)):
        what = "with BatchNorm buffers" if norm else "of Linear layers"
        run_polyak_update(polyak_update, update_specs(seed, norm), tau,
                          f"polyak_update(target, online, tau={tau}), two networks {what}")
        n += 1
    return n


@register("lab07.linear_epsilon")
def check_linear_epsilon(linear_epsilon: Callable, *, seed: int = 0) -> int:
    """linear_epsilon(step, start, end, duration) -> float."""
    rng = np.random.default_rng(770 + seed)
    n = 0
    for start, end, duration in ((1.0, 0.05, 1000), (float(rng.uniform(0.5, 1)),
                                                     float(rng.uniform(0, 0.2)),
                                                     int(rng.integers(50, 500)))):
        steps = [0, 1, duration // 3, duration // 2, duration - 1, duration, duration + 7,
                 10 * duration]
        describe = f"linear_epsilon(step, start={start:.4g}, end={end:.4g}, duration={duration})"
        got = []
        for step in steps:
            value = call(linear_epsilon, step, start, end, duration,
                         describe=describe.replace("step,", f"step={step},"))
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
                fail(f"{describe.replace('step,', f'step={step},')} returned "
                     f"{type(value).__name__}; return a float", "not_a_float")
            got.append(float(value))
        want, mistakes = oracle("lab07.linear_epsilon", steps, start, end, duration)
        judge_vector(np.array(got), want, mistakes, f"{describe} at steps {steps}",
                     f"expected {fmt(np.array(want), 4)}: from start at step 0 to end at "
                     "duration, linearly, then end", 1e-9)
        n += 1
    describe = "linear_epsilon(step=5, start=1.0, end=0.1, duration=0)"
    value = call(linear_epsilon, 5, 1.0, 0.1, 0, describe=describe)
    if not math.isclose(float(value), 0.1):
        fail(f"{describe} returned {value!r}; with duration 0 the schedule is already at its "
             "end", "zero_duration")
    return n + 1


def run_act(fn: Callable, spec: dict, obs: np.ndarray, epsilon: float, seed: int,
            describe: str) -> None:
    """ε-greedy frequencies per state against the exact probabilities, and the seed."""
    torch = _torch()
    net = course_q_network(**spec)
    with torch.no_grad():
        q = net(torch.as_tensor(obs)).numpy()
    greedy = q.argmax(axis=1)
    n_actions = q.shape[1]
    runs = []
    for s in (seed, seed, seed + 1):
        answer = call(in_kernel(WithQNetworks(fn, [spec], (obs, epsilon,
                                                           np.random.default_rng(s)))).run,
                      describe=describe)
        actions = answer["answer"]
        actions = _np(actions, None) if is_torch(actions) else np.asarray(actions)
        if actions.shape != (len(obs),) or not np.issubdtype(actions.dtype, np.integer):
            fail(f"{describe} returned {actions.dtype} of shape {actions.shape}; return one "
                 f"int action per row, shape ({len(obs)},)", "wrong_actions_shape")
        if actions.min() < 0 or actions.max() >= n_actions:
            fail(f"{describe} returned action {int(actions.max())}, outside 0..{n_actions - 1}",
                 "action_out_of_range")
        runs.append(actions)
    first, again, other = runs
    if epsilon == 0.0:
        if not np.array_equal(first, greedy):
            row = int(np.argmax(first != greedy))
            argmin = np.array_equal(first, q.argmin(axis=1))
            fail(f"{describe}: with epsilon 0 row {row} got action {first[row]}, but "
                 f"argmax_a Q = {greedy[row]} (Q = {fmt(q[row], 3)})" +
                 (": that is the argmin" if argmin else ""), "argmin" if argmin else
                 "not_greedy")
        return
    if not np.array_equal(first, again):
        fail(f"{describe}: two Generators seeded alike gave different actions; draw every "
             "random number from rng", "not_seeded_by_rng")
    # One coin for the whole batch: every row greedy, or every row uniformly random.
    # (Only where the right share of greedy rows is far from 1 / n_actions, the share when
    # every row explored.)
    share = float((first == greedy).mean())
    expected = 1 - epsilon + epsilon / n_actions
    se_random = math.sqrt((1 / n_actions) * (1 - 1 / n_actions) / len(obs))
    if 0 < epsilon < 1 and (share == 1.0 or abs(share - 1 / n_actions) <= Z_TOL * se_random
                            < abs(expected - 1 / n_actions) / 2):
        fail(f"{describe}: {share:.0%} of the rows got their greedy action, where each row "
             f"explores on its own with probability {epsilon} "
             f"({expected:.0%} greedy): every row explored or none "
             "did. Flip one coin per row, rng.random(len(obs)) < epsilon",
             "one_coin_for_the_batch")
    for index, state in enumerate(np.unique(obs[:, 0])):
        rows = obs[:, 0] == state
        probs = np.full(n_actions, epsilon / n_actions)
        probs[greedy[rows][0]] += 1 - epsilon
        counts = np.bincount(first[rows], minlength=n_actions)
        freq = counts / rows.sum()
        se = np.sqrt(probs * (1 - probs) / rows.sum())
        z = np.abs(freq - probs) / np.maximum(se, 1e-12)
        if (z > Z_TOL).any():
            a = int(np.argmax(z))
            excluded = math.isclose(freq[greedy[rows][0]], 1 - epsilon, abs_tol=Z_TOL * se[a])
            fail(f"{describe}: in the {int(rows.sum())} rows of state {index} action {a} "
                 f"came with frequency {freq[a]:.3f}, expected {probs[a]:.3f} (greedy action "
                 f"{greedy[rows][0]}; within {Z_TOL:g} standard errors)" +
                 (": the random action leaves out the greedy one; draw it uniformly from all "
                  "n_actions" if excluded else ""),
                 "random_action_excludes_greedy" if excluded else "wrong_frequencies")
    if np.array_equal(first, other):
        fail(f"{describe}: Generators with seeds {seed} and {seed + 1} gave the same actions; "
             "draw the coin flips and the random actions from rng", "ignores_rng")


@register("lab07.act")
def check_act(act: Callable, *, seed: int = 0) -> int:
    """act(q_net, obs, epsilon, rng) -> (B,) ε-greedy actions."""
    rng = np.random.default_rng(780 + seed)
    spec = {"obs_dim": 3, "n_actions": 4, "hidden": (), "seed": 781 + seed}
    states = rng.normal(size=(3, 3)).astype(np.float32)
    obs = np.repeat(states, 1000, axis=0)
    obs[:, 0] = np.repeat(states[:, 0], 1000)
    n = 0
    for epsilon in (0.0, 0.3, 1.0):
        describe = f"act(q_net, obs (3000, 3): 3 states 1000 times each, epsilon={epsilon}, rng)"
        run_act(act, spec, obs, epsilon, seed, describe)
        n += 1
    return n


# ---------------------------------------------------------------------------------------------
# (f) the DQN loop
# ---------------------------------------------------------------------------------------------

DQN_PARTS = ("linear_epsilon", "act", "ReplayBuffer.add", "dqn_loss", "hard_update",
             "polyak_update")


def _arg(record: dict, name: str, position: int):
    arguments = record["arguments"]
    if name in arguments:
        return arguments[name]
    values = list(arguments.values())
    return values[position] if position < len(values) else None


def _forward(net, x: np.ndarray) -> np.ndarray:
    """A network (or its handle in the kernel) evaluated on ``x``."""
    torch = _torch()
    out = net.forward(torch.as_tensor(x, dtype=torch.float32))
    return _np(out)


def reraise(answer: dict, describe: str) -> None:
    """Fail with the exception the loop raised, if it raised one."""
    raised = answer.get("raised")
    if raised is None:
        return
    if raised["type"] == "NotImplementedError":
        fail(f"{describe} raised NotImplementedError: the exercise is not done yet. Replace "
             "`raise NotImplementedError()` with your code", "not_done")
    fail(f"{describe} raised {raised['type']}: {raised['message']}{raised['where']}",
         f"raised_{raised['type'].lower()}")


def spy_dqn(dqn: Callable, env_id: str, settings: dict, limit: int) -> tuple:
    """Run the student's loop with its parts watched; return (answer, describe)."""
    shown = ", ".join(f"{k}={v}" for k, v in settings.items())
    describe = f"dqn({env_id!r}, {shown}, progress=False)"
    spied = Spied(dqn, (env_id,), dict(settings, progress=False), DQN_PARTS, limit=limit)
    answer = call(in_kernel(spied).run, describe=describe)
    if not isinstance(answer, dict) or not isinstance(answer.get("calls"), list):
        fail(f"{describe}: the record of what dqn passed its parts came back malformed; run the "
             "notebook from the top in a fresh kernel", "malformed_record")
    return answer, describe


def replay_env(env_id: str, env_kwargs: dict, n_envs: int, seed: int, actions: list):
    """A gymnasium vector env stepped with ``actions`` from ``reset(seed=seed)``: the first
    observations, then what each call returned."""
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode

    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id, **env_kwargs)
                                     for _ in range(n_envs)],
                                    autoreset_mode=AutoresetMode.NEXT_STEP)
    obs, _ = envs.reset(seed=seed)
    out = []
    for a in actions:
        next_obs, rewards, terminated, truncated, _ = envs.step(np.asarray(a))
        out.append((next_obs, rewards, terminated, truncated))
    envs.close()
    return obs, out


def check_dqn_structure(answer: dict, describe: str, env_id: str, s: dict) -> None:
    """Replay what the loop passed its parts against the definitions (see the module doc)."""
    calls = answer["calls"]
    if not calls:
        reraise(answer, describe)
        fail(f"{describe} never called linear_epsilon, act or ReplayBuffer.add. Build dqn from "
             "this notebook's parts: the check watches what it passes them", "loop_skips_a_part")
    n_envs, total = s["n_envs"], s["total_steps"]
    stores = [i for i, r in enumerate(calls) if r["name"] == "ReplayBuffer.add"]
    if not stores:
        reraise(answer, describe)
        fail(f"{describe} never called the add of a ReplayBuffer: every call of envs.step goes "
             "into the notebook's ReplayBuffer through buffer.add", "loop_skips_a_part")
    # Iterations: the records from one add to the next.
    bounds = stores + [len(calls)]
    starts = [0] + [b + 1 for b in stores[:-1]]
    iterations = [calls[a: b + 1] for a, b in zip(starts, stores, strict=True)]
    after_store = [calls[b + 1: bounds[k + 1]] for k, b in enumerate(stores)]

    # 1. The env: replayed with the actions add was given.
    store_records = [calls[i] for i in stores]
    actions = [_np(_arg(r, "actions", 2), np.int64) for r in store_records]
    first_obs, replay = replay_env(env_id, s.get("env_kwargs") or {}, n_envs, s["seed"],
                                   actions)
    obs0 = _np(_arg(store_records[0], "obs", 1))
    if obs0.shape != first_obs.shape or not np.allclose(obs0, first_obs, atol=1e-6):
        fail(f"{describe}: the first buffer.add got obs that are not the envs' first "
             f"observations after envs.reset(seed={s['seed']}). Make the envs with lab 04's "
             "make_vector_env(env_id, n_envs, **env_kwargs) and reset them with the seed",
             "not_reset_with_the_seed")
    steps, autoreset = 0, np.zeros(n_envs, bool)
    steps_before = []
    for k, (record, (next_obs, rewards, term, trunc)) in enumerate(
            zip(store_records, replay, strict=True)):
        where = f"{describe}: call {k + 1} of buffer.add"
        if k > 0:
            prev = _np(_arg(store_records[k - 1], "next_obs", 4))
            if not np.allclose(_np(_arg(record, "obs", 1)), prev, atol=1e-6):
                fail(f"{where} got obs that are not the previous call's next_obs; the "
                     "observation the envs returned is the one to act on next, including at an "
                     "episode's end (the envs reset at the next call)", "obs_not_carried")
        for name, position, want in (("next_obs", 4, next_obs), ("rewards", 3, rewards),
                                     ("terminated", 5, term), ("truncated", 6, trunc)):
            got = _np(_arg(record, name, position))
            if got.shape != np.shape(want) or not np.allclose(got, _np(want), atol=1e-6):
                fail(f"{where} got {name} that are not what envs.step returned for its "
                     "actions; pass what the step returned, as it came", f"{name}_not_the_envs")
        got_auto = _np(_arg(record, "autoreset", 7), bool)
        if got_auto.shape != (n_envs,) or not np.array_equal(got_auto, autoreset):
            fail(f"{where} got autoreset = {got_auto.astype(int).tolist()}, expected "
                 f"{autoreset.astype(int).tolist()}: a sub-env is at its autoreset step "
                 "exactly when the previous call ended its episode (terminated | truncated)",
                 "wrong_autoreset_mask")
        steps_before.append(steps)
        steps += int((~autoreset).sum())
        autoreset = _np(term, bool) | _np(trunc, bool)
    if steps < total:
        fail(f"{describe} stopped after {steps} environment steps; it runs until "
             f"total_steps={total} (autoreset steps are not environment steps)",
             "stops_early")
    if steps - total >= n_envs:
        fail(f"{describe} went on to {steps} environment steps; stop once total_steps={total} "
             "is reached", "runs_too_long")

    # 2. How it acts: ε from linear_epsilon at the steps so far, the online network.
    duration = int(s["eps_fraction"] * total)
    first_q = None
    for k, iteration in enumerate(iterations):
        eps_calls = [r for r in iteration if r["name"] == "linear_epsilon"]
        act_calls = [r for r in iteration if r["name"] == "act"]
        where = f"{describe}: before call {k + 1} of buffer.add"
        if len(act_calls) != 1:
            fail(f"{where} act was called {len(act_calls)} times; call it once per call of "
                 "envs.step, on the observations of every sub-env", "act_not_once_per_step")
        if len(eps_calls) != 1:
            fail(f"{where} linear_epsilon was called {len(eps_calls)} times; call it once per "
                 "call of envs.step, with the environment steps so far", "epsilon_not_scheduled")
        e = eps_calls[0]
        got = [_arg(e, "step", 0), _arg(e, "start", 1), _arg(e, "end", 2), _arg(e, "duration", 3)]
        want = [steps_before[k], s["eps_start"], s["eps_end"], duration]
        if any(g is None or not math.isclose(float(g), float(w)) for g, w in
               zip(got, want, strict=True)):
            never = got[0] is not None and k > 0 and float(got[0]) == 0.0
            fail(f"{where} linear_epsilon got (step, start, end, duration) = "
                 f"{tuple(got)}, expected {tuple(want)}: step counts the environment steps so "
                 "far and duration is int(eps_fraction * total_steps)" +
                 (", so ε never decays" if never else ""),
                 "epsilon_never_decays" if never else "wrong_schedule_arguments")
        a = act_calls[0]
        if not math.isclose(float(_arg(a, "epsilon", 2)), float(e["result"])):
            fail(f"{where} act got epsilon={_arg(a, 'epsilon', 2)}, but linear_epsilon had "
                 f"just returned {e['result']}: act with the scheduled ε",
                 "acts_with_the_wrong_epsilon")
        if not np.array_equal(_np(a["result"], np.int64), actions[k]):
            fail(f"{where} the actions buffer.add got are not the ones act returned",
                 "stores_other_actions")
        if not np.allclose(_np(_arg(a, "obs", 1)), _np(_arg(store_records[k], "obs", 1)),
                           atol=1e-6):
            fail(f"{where} act got other observations than buffer.add", "acts_on_other_obs")
        if first_q is None:
            first_q = _arg(a, "q_net", 0)

    # 3. Training: when, how many steps, on what.
    probe = np.random.default_rng(0).normal(size=(6, 4)).astype(np.float32)
    stored = set()
    initial = _forward(first_q, probe)
    synced = initial           # the online network's outputs at the last sync
    last_online = None
    sync_steps = []
    checked = 0
    for k in range(len(stores)):
        r = calls[stores[k]]
        args = {n: _np(_arg(r, n, p)) for n, p in (("obs", 1), ("actions", 2), ("rewards", 3),
                                                   ("next_obs", 4), ("terminated", 5),
                                                   ("truncated", 6))}
        for i in np.flatnonzero(~_np(_arg(r, "autoreset", 7), bool)):
            stored.add(_row_key(args["obs"][i], args["actions"][i], args["rewards"][i],
                                args["next_obs"][i], args["terminated"][i],
                                args["truncated"][i]))
        steps_after = steps_before[k + 1] if k + 1 < len(steps_before) else steps
        trains = steps_after >= s["learning_starts"] and (k + 1) % s["train_freq"] == 0
        losses = [r for r in after_store[k] if r["name"] == "dqn_loss"]
        updates = [r for r in after_store[k] if r["name"] in ("hard_update", "polyak_update")]
        where = f"{describe}: after call {k + 1} of buffer.add ({steps_after} environment steps)"
        want_n = s["gradient_steps"] if trains else 0
        if len(losses) != want_n:
            fail(f"{where} dqn_loss was called {len(losses)} times, expected {want_n}: after "
                 f"every train_freq={s['train_freq']} calls of envs.step, once the steps reach "
                 f"learning_starts={s['learning_starts']}, take gradient_steps="
                 f"{s['gradient_steps']} steps, each on a fresh batch",
                 "learns_before_learning_starts" if len(losses) and steps_after <
                 s["learning_starts"] else "wrong_number_of_gradient_steps")
        for loss in losses:
            for name, want in (("gamma", s["gamma"]), ("double", s["double"]),
                               ("delta", s["delta"])):
                got = _arg(loss, name, {"gamma": 3, "double": 4, "delta": 5}[name])
                if got is None or (float(got) != float(want)):
                    fail(f"{where} dqn_loss got {name}={got}; the loop was called with "
                         f"{name}={want}", f"ignores_{name}")
            batch = _arg(loss, "batch", 2)
            if not isinstance(batch, dict) or any(key not in batch for key in BATCH_KEYS):
                fail(f"{where} dqn_loss got a batch that is not buffer.sample's dict",
                     "batch_not_sampled")
            size = len(_np(batch["rewards"]))
            if size != s["batch_size"]:
                fail(f"{where} dqn_loss got a batch of {size} rows; sample batch_size="
                     f"{s['batch_size']}", "wrong_batch_size")
            for i in range(size):
                key = _row_key(*(_np(batch[name])[i] for name in BATCH_KEYS))
                if key not in stored:
                    fail(f"{where} dqn_loss got batch row {i}, which is not a transition that "
                         "buffer.add stored so far; sample the batch from the buffer it fills",
                         "batch_not_from_the_buffer")
            if checked < 12:
                online = _forward(_arg(loss, "q_net", 0), probe)
                target = _forward(_arg(loss, "target_net", 1), probe)
                if last_online is not None and np.allclose(online, last_online, atol=0):
                    fail(f"{where} q_net is the same as at the previous dqn_loss call: take an "
                         "optimizer step (zero_grad, backward, step) after each loss",
                         "no_optimizer_step")
                if not np.allclose(target, synced, atol=1e-5):
                    same = np.allclose(target, online, atol=1e-6)
                    fail(f"{where} the target_net dqn_loss got is not the online network as it "
                         f"was at the last target update (step {sync_steps[-1] if sync_steps else 0})"  # noqa: E501
                         + (": it is the online network itself. Keep a separate copy "
                            "(copy.deepcopy(q_net)) and pass that" if same else ""),
                         "no_target_network" if same else "wrong_target_network")
                last_online = online
                checked += 1
        crossed = steps_after // s["target_update"] > steps_before[k] // s["target_update"]
        if len(updates) != int(crossed):
            every = len(updates) and not crossed
            fail(f"{where} the target network was updated {len(updates)} times; update it "
                 f"(once) each time the environment steps cross a multiple of target_update="
                 f"{s['target_update']}" + (": here it is synced too often" if every else
                                            ", which they just did"),
                 "synced_too_often" if every else "not_synced_on_schedule")
        for update in updates:
            hard = s["tau"] >= 1.0
            if update["name"] != ("hard_update" if hard else "polyak_update"):
                fail(f"{where} the loop called {update['name']}; with tau={s['tau']} it uses "
                     f"{'hard_update' if hard else 'polyak_update'}", "wrong_update")
            if not hard and not math.isclose(float(_arg(update, "tau", 2)), s["tau"]):
                fail(f"{where} polyak_update got tau={_arg(update, 'tau', 2)}; the loop was "
                     f"called with tau={s['tau']}", "ignores_tau")
            # What the target holds from now on: the update's own answer, as the call left
            # the target (hard_update and polyak_update have checks of their own).
            target = (update.get("after") or {}).get("target")
            if target is None:
                fail(f"{where} {update['name']} was not given the target network as its first "
                     "argument, target", "update_without_the_target")
            before = _forward(_arg(update, "target", 0), probe)
            if not np.allclose(before, synced, atol=1e-5):
                fail(f"{where} {update['name']} was given as its first argument a network that "
                     "is not the target network: the call is "
                     f"{update['name']}(target, online{', tau' if not hard else ''}), and the "
                     "target is the copy the losses use", "update_arguments_swapped")
            synced = _forward(target, probe)
            sync_steps.append(steps_after)


def _row_key(obs, action, reward, next_obs, terminated, truncated) -> tuple:
    """A transition as a hashable key, rounded so float32 and float64 copies agree."""
    return (tuple(np.round(np.asarray(obs, dtype=np.float64).reshape(-1), 4)), int(action),
            round(float(reward), 4), tuple(np.round(np.asarray(next_obs, dtype=np.float64)
                                                    .reshape(-1), 4)),
            bool(terminated), bool(truncated))


def check_dqn_result(answer: dict, describe: str, threshold: float | None) -> None:
    """The loop's answer: a q_net and a history; with ``threshold``, that it learned."""
    reraise(answer, describe)
    result = answer["result"]
    history = getattr(result, "history", None)
    if history is None and isinstance(result, dict):
        history = result.get("history")
    if not isinstance(history, dict) or "episode_return" not in history:
        fail(f"{describe} returned {type(result).__name__}; return a DQNResult whose history "
             "is a dict with 'episode_return' (one entry per finished episode)", "no_history")
    if threshold is None:
        return
    returns = np.asarray(history["episode_return"], dtype=np.float64)
    tail = returns[-10:]
    score = float(tail.mean()) if tail.size else float("nan")
    if not score >= threshold:
        fail(f"{describe}: the mean return of the last 10 training episodes is {score:.1f}; the "
             f"course's DQN reaches {threshold:g} and more on this budget. The structure "
             "checked out, so look at the update itself: the optimizer, the learning rate, "
             "and the sign of the loss", "does_not_learn")


STRUCTURE = {"n_envs": 2, "buffer_size": 1000, "batch_size": 16, "lr": 1e-3, "gamma": 0.95,
             "learning_starts": 100, "train_freq": 2, "gradient_steps": 2, "target_update": 60,
             "tau": 1.0, "eps_start": 1.0, "eps_end": 0.1, "eps_fraction": 0.5, "double": False,
             "delta": 1.0, "hidden_sizes": (16,), "env_kwargs": {"max_episode_steps": 30}}
STRUCTURE["double"] = True

LEARNING = {"n_envs": 1, "buffer_size": 10_000, "batch_size": 64, "lr": 2e-3, "gamma": 0.99,
            "learning_starts": 500, "train_freq": 2, "gradient_steps": 1, "target_update": 200,
            "tau": 1.0, "eps_start": 1.0, "eps_end": 0.02, "eps_fraction": 0.3, "double": True,
            "delta": 1.0, "hidden_sizes": (64, 64)}
LEARNING_STEPS = 6_000


# The mean return of the last 10 training episodes after LEARNING's 6,000 steps: the
# reference's lowest over seeds 0-19 was 99 (mean 178; a random policy gets about 22).
THRESHOLD = 50.0


def run_dqn(dqn: Callable, env_id: str, total_steps: int, seed: int, settings: dict,
            threshold: float | None, structure: bool = True) -> None:
    """Run ``dqn`` with its parts watched; check its structure (unless ``structure`` is
    False), its answer and (unless ``threshold`` is None) that it learns."""
    s = dict(settings, total_steps=total_steps, seed=seed)
    shown = {k: v for k, v in s.items() if k != "total_steps"}
    answer, describe = spy_dqn(dqn, env_id, dict(total_steps=total_steps, **shown),
                               limit=5000 if structure else 1)
    if structure:
        check_dqn_structure(answer, describe, env_id, s)
    check_dqn_result(answer, describe, threshold)


@register("lab07.dqn", uses={"linear_epsilon": "lab07.linear_epsilon", "act": "lab07.act",
                             "dqn_loss": "lab07.dqn_loss",
                             "hard_update": "lab07.hard_update",
                             "polyak_update": "lab07.polyak_update",
                             "ReplayBuffer": "lab07.replay_buffer"})
def check_dqn(dqn: Callable, *, seed: int = 0) -> int:
    """dqn(env_id, total_steps, ...) -> DQNResult, built from the notebook's parts."""
    run_dqn(dqn, "CartPole-v1", 400, seed, STRUCTURE, None)
    run_dqn(dqn, "CartPole-v1", LEARNING_STEPS, seed, LEARNING, THRESHOLD, structure=False)
    return 2
