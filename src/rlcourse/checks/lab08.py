"""Visible checks for lab 08: collecting in gymnasium's SAME_STEP autoreset mode, k-step and
GAE advantages over ``(T, n_envs)``, and running normalization.

Oracles, none of them the reference solution:

* for the collector, what the envs saw: a ``SyncVectorEnv`` in ``SAME_STEP`` mode over scripted
  envs (:class:`~rlcourse.probes.ScriptedEnv`) whose episodes end at different steps in
  different sub-envs, terminated, truncated or both, one on the batch's last step, logged call
  by call (:class:`~rlcourse.probes.VectorRollout`); the batch is replayed against the log, and
  a second call that continues from ``carry`` is replayed the same way;
* for the advantages, lab 03's one-dimensional definitions applied column by column, each
  column cut at its own episode ends (in the hidden checks' oracles), with known mistakes run on
  the same input; and the closed forms that tie them (k = 1 is the TD residual, GAE's lambda = 0
  is k = 1, lambda = 1 is k = T, GAE is the (1 - lambda) lambda^(k-1) average of the k-step
  estimators);
* for normalization, ``np.mean`` and ``np.var`` over the concatenated data, for splits into
  batches of every size (an empty one and a single row included), and a merge of two summaries;
  data far from zero, where the textbook ``E[x^2] - E[x]^2`` loses every digit.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rlcourse.bridge import in_kernel
from rlcourse.checks import call, fail, register
from rlcourse.checks.lab04 import _arg, _np
from rlcourse.checks.oracles import oracle
from rlcourse.checks.toolkit import (
    as_array,
    check_adam_first_step,
    check_network_moved,
    diagnose,
    first_mismatch,
    fmt,
    is_torch,
    take_named,
)
from rlcourse.probes import (  # noqa: F401  (helpers that run in the student's kernel)
    ObjectScript,
    ScriptedEnv,
    VectorRollout,
    course_policy,
    course_value,
    recorded_count,
)


def _torch():
    import torch

    return torch


# ---------------------------------------------------------------------------------------------
# (a) collecting in SAME_STEP mode
# ---------------------------------------------------------------------------------------------

COLLECT_FIELDS = ("obs", "actions", "rewards", "terminated", "truncated", "next_obs",
                  "logp_old", "values", "next_values", "episode_returns", "episode_lengths",
                  "n_valid", "carry")


def collect_scripts(n_steps: int, seed: int) -> list:
    """Episode scripts of four sub-envs: every way an episode can end, at different steps,
    an episode of one step, and a termination on the batch's very last step."""
    shift = seed % 2
    return [
        [(3 + shift, "terminated"), (2, "truncated"), (2, "both")],
        [(5, "truncated"), (1, "terminated"), (2 + shift, "terminated")],
        [(n_steps, "terminated")],
        [(1, "terminated"), (1, "truncated"), (4, "terminated")],
    ]


def _field(batch: dict, name: str, shape: tuple, describe: str, dtype=np.float64):
    value = batch[name]
    value = value.detach().numpy() if is_torch(value) else np.asarray(value)
    if value.shape != tuple(shape):
        fail(f"{describe}: batch[{name!r}] has shape {value.shape}; expected {tuple(shape)} "
             "(time first, then the sub-env)", "wrong_shape")
    return value.astype(dtype)


def replay_steps(batch: dict, events: list, start: np.ndarray, discrete: bool,
                 describe: str) -> None:
    """Every call of ``envs.step`` in ``events`` against row ``t`` of ``batch``: the
    observation the policy saw, the action sent, ``next_obs`` (the final observation where an
    episode ended), the reward and both flags."""
    T, n = len(events), len(start)
    obs, next_obs = (_field(batch, k, (T, n, 3), describe) for k in ("obs", "next_obs"))
    actions = _field(batch, "actions", (T, n) if discrete else (T, n, 2), describe)
    rewards = _field(batch, "rewards", (T, n), describe)
    terminated = _field(batch, "terminated", (T, n), describe, bool)
    truncated = _field(batch, "truncated", (T, n), describe, bool)
    before, final_before = start, None
    for t, event in enumerate(events):
        where = f"{describe}, call {t} of envs.step"
        current = ~np.isclose(obs[t], before, atol=1e-6).all(-1)
        if current.any():
            i = int(np.flatnonzero(current)[0])
            named = final_before is not None and np.allclose(obs[t, i], final_before[i],
                                                             atol=1e-6)
            fail(f"{where}: batch['obs'][{t}, {i}] is not the observation sub-env {i} was in" +
                 (": it is the final observation of the episode that ended at the previous "
                  "call. Under SAME_STEP, envs.step already reset that sub-env and returned the "
                  "next episode's first observation: act on that one" if named else
                  " (the one envs.reset or the previous envs.step returned)"),
                 "acts_on_the_final_observation" if named else "obs_not_current")
        sent = np.asarray(event["actions"], dtype=np.float64)
        want_sent = actions[t] if discrete else np.clip(actions[t], -1.0, 1.0)
        if not np.allclose(sent, want_sent, atol=1e-6):
            fail(f"{where}: envs.step got {fmt(sent)}, but batch['actions'][{t}] is "
                 f"{fmt(actions[t])}" + ("" if discrete else ": store the sampled action and "
                                         "send it clipped to the action space"),
                 "actions_not_the_ones_sent")
        ended = np.asarray(event["terminated"], bool) | np.asarray(event["truncated"], bool)
        final = np.asarray(event["final_obs"], dtype=np.float64)
        wrong = ~np.isclose(next_obs[t], final, atol=1e-6).all(-1)
        if wrong.any():
            i = int(np.flatnonzero(wrong)[0])
            reset = ended[i] and np.allclose(next_obs[t, i], event["obs"][i], atol=1e-6)
            fail(f"{where}: batch['next_obs'][{t}, {i}] is not the observation this step led "
                 "to" + (": the episode ended here, and under SAME_STEP the observation "
                         "envs.step returns is already the next episode's first one. Take the "
                         "final observation from infos['final_obs'][i] (where "
                         "infos['_final_obs'][i] is True)" if reset else ""),
                 "next_obs_is_the_reset_observation" if reset else "next_obs_wrong")
        for name, got, want in (("rewards", rewards[t], event["rewards"]),
                                ("terminated", terminated[t], event["terminated"]),
                                ("truncated", truncated[t], event["truncated"])):
            want = np.asarray(want, dtype=got.dtype)
            bad = ~np.isclose(got, want, atol=1e-9)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                fail(f"{where}: batch[{name!r}][{t}, {i}] is {got[i]}, envs.step returned "
                     f"{want[i]}" + (": keep terminated and truncated apart, as step returns "
                                     "them" if name != "rewards" else ""), f"{name}_not_the_envs")
        before, final_before = np.asarray(event["obs"], dtype=np.float64), final


def replay_networks(batch: dict, discrete: bool, seed: int, describe: str) -> None:
    """``logp_old``, ``values`` and ``next_values`` against the course networks the kernel
    built from the same seed."""
    torch = _torch()
    T, n = np.shape(batch["rewards"])
    obs = _field(batch, "obs", (T, n, 3), describe)
    next_obs = _field(batch, "next_obs", (T, n, 3), describe)
    act_shape = (T, n) if discrete else (T, n, 2)
    actions = _field(batch, "actions", act_shape, describe)
    got = {k: _field(batch, k, (T, n), describe) for k in ("logp_old", "values", "next_values")}
    policy = course_policy("categorical" if discrete else "gaussian", 3, 3 if discrete else 2,
                           (8,), seed)
    value_net = course_value(3, (8,), seed)
    with torch.no_grad():
        flat = torch.tensor(obs.reshape(T * n, 3), dtype=torch.float32)
        act = torch.tensor(actions.reshape(T * n, *act_shape[2:]),
                           dtype=torch.int64 if discrete else torch.float32)
        want = {"logp_old": policy.distribution(flat).log_prob(act),
                "values": value_net(flat),
                "next_values": value_net(torch.tensor(next_obs.reshape(T * n, 3),
                                                      dtype=torch.float32))}
    what = {"logp_old": "log pi(a_t | obs_t) of the stored action", "values": "V(obs_t)",
            "next_values": "V(next_obs_t), the observation the step led to (at an episode's "
                           "end, its final one: that is what a truncation bootstraps from)"}
    for name in ("logp_old", "values", "next_values"):
        w = want[name].double().numpy().reshape(T, n)
        bad = ~np.isclose(got[name], w, atol=1e-5, rtol=1e-5)
        if bad.any():
            t, i = (int(x) for x in np.argwhere(bad)[0])
            fail(f"{describe}: batch[{name!r}][{t}, {i}] is {got[name][t, i]:.6g}; expected "
                 f"{what[name]}, {w[t, i]:.6g}", f"{name}_wrong")


def replay_episodes(batch: dict, events: list, before: int, describe: str) -> None:
    """The episodes that ended in the answer's call (its events are ``events[before:]``), with
    the rewards of their earlier steps in the first call too."""
    n = len(events[0]["rewards"])
    want_returns, want_lengths, sub_env = [], [], []
    running, length = np.zeros(n), np.zeros(n, dtype=int)
    only_this_call = []
    since = np.zeros(n)
    for t, event in enumerate(events):
        running += event["rewards"]
        length += 1
        since = since + event["rewards"] if t >= before else since
        ended = np.asarray(event["terminated"], bool) | np.asarray(event["truncated"], bool)
        for i in np.flatnonzero(ended):
            if t >= before:
                want_returns.append(running[i])
                want_lengths.append(length[i])
                only_this_call.append(since[i])
                sub_env.append(i)
            running[i], length[i], since[i] = 0.0, 0, 0.0
    got_returns = np.asarray(batch["episode_returns"], dtype=np.float64).ravel()
    got_lengths = np.asarray(batch["episode_lengths"], dtype=np.int64).ravel()
    if got_returns.shape != (len(want_returns),) or not np.allclose(got_returns, want_returns):
        unrestarted = [sum(r for r, j in zip(want_returns[:k + 1], sub_env[:k + 1],
                                             strict=True) if j == i)
                       for k, i in enumerate(sub_env)]
        forgot = before > 0 and np.allclose(got_returns, only_this_call) if (
            got_returns.shape == (len(want_returns),)) else False
        named = (got_returns.shape == (len(want_returns),) and len(set(sub_env)) < len(sub_env)
                 and np.allclose(got_returns, unrestarted))
        fail(f"{describe}: batch['episode_returns'] is {fmt(got_returns)}; expected the "
             f"undiscounted return of each episode that ended, in order, {fmt(want_returns)}" +
             (": an episode that began in the previous call lost its earlier rewards; keep the "
              "running returns in carry" if forgot else
              ": it does not restart the sum at each episode's end, so a return includes the "
              "earlier episodes of its sub-env" if named else ""),
             "carry_drops_the_running_return" if forgot else
             "return_not_restarted_at_episode_end" if named else "episode_returns_wrong")
    if got_lengths.shape != (len(want_lengths),) or not np.array_equal(got_lengths,
                                                                        want_lengths):
        fail(f"{describe}: batch['episode_lengths'] is {got_lengths.tolist()}; expected "
             f"{[int(x) for x in want_lengths]}, counting each episode's steps in every call",
             "episode_lengths_wrong")
    T = len(events) - before
    if int(np.asarray(batch["n_valid"])) != T * n:
        fail(f"{describe}: batch['n_valid'] is {batch['n_valid']}; under SAME_STEP every one "
             f"of the {T} calls is a real step of all {n} sub-envs: {T * n}", "n_valid_wrong")


def run_collect_same_step(fn: Callable, scripts: list, discrete: bool, n_steps: int,
                          seed: int, describe: str, before: int = 0) -> None:
    """``collect_same_step`` on scripted envs, replayed call by call from what the envs saw;
    with ``before``, the answer is a second call that continues from the first's carry."""
    answer = call(in_kernel(VectorRollout(fn, scripts, discrete, n_steps, seed,
                                          mode="same_step", before=before)).run,
                  describe=describe)
    batch, events = answer["result"], answer["events"]
    if not isinstance(batch, dict):
        fail(f"{describe} returned a {type(batch).__name__}; return a dict of arrays",
             "not_a_dict")
    missing = [k for k in COLLECT_FIELDS if k not in batch]
    if missing:
        fail(f"{describe} returned a dict without {missing}", "missing_keys")
    if len(events) != before + n_steps:
        fail(f"{describe} called envs.step {len(events) - before} times; n_steps = {n_steps} "
             "calls", "wrong_number_of_steps")
    n = len(scripts)
    if before:
        start = np.asarray(events[before - 1]["obs"], dtype=np.float64)
    else:
        start = np.stack([ScriptedEnv(i, scripts[i], discrete).observe(0, 0) for i in range(n)])
    obs0 = np.asarray(batch["obs"], dtype=np.float64)
    if before and obs0.shape == (n_steps, n, 3):
        # Every sub-env at the first step of an episode (the third feature is 0.1 t).
        if not np.allclose(obs0[0], start, atol=1e-6) and np.allclose(obs0[0, :, 2], 0.0):
            fail(f"{describe}: the second call started from envs.reset's observations; with a "
                 "carry, continue the episodes from carry's observations and do not reset",
                 "resets_despite_carry")
    replay_steps(batch, events[before:], start, discrete, describe)
    replay_networks(batch, discrete, seed, describe)
    replay_episodes(batch, events, before, describe)


@register("lab08.collect_same_step")
def check_collect_same_step(collect_same_step: Callable, *, seed: int = 0) -> int:
    """collect_same_step(envs, policy, value_net, n_steps, obs_normalizer, carry, seed)."""
    n = 0
    for discrete, n_steps, before in ((True, 9, 0), (False, 8, 0), (True, 6, 5)):
        scripts = collect_scripts(n_steps + before, seed)
        describe = (f"collect_same_step(SAME_STEP SyncVectorEnv of 4 scripted envs "
                    f"({'Discrete(3)' if discrete else 'Box(-1, 1, (2,))'} actions), policy, "
                    f"value_net, n_steps={n_steps}, " +
                    (f"carry=the answer's carry after {before} steps)" if before else
                     f"seed={800 + seed})"))
        run_collect_same_step(collect_same_step, scripts, discrete, n_steps, 800 + seed,
                              describe, before)
        n += 1
    return n


# ---------------------------------------------------------------------------------------------
# (b) k-step and GAE advantages over (T, n_envs)
# ---------------------------------------------------------------------------------------------


def grid_case(rng: np.random.Generator, T: int, n: int, end_rate: float = 0.2) -> dict:
    """A ``(T, n)`` rollout as a collector gives it: episodes that end terminated, truncated
    or both at their own steps in each column (a termination on the last row of column 0,
    none at all in the last column), and ``next_values[t] = values[t + 1]`` within an
    episode."""
    ends = rng.random((T, n)) < end_rate
    ends[:, -1] = False
    ends[-1, 0] = True
    kind = rng.integers(0, 3, size=(T, n))          # 0 terminated, 1 truncated, 2 both
    kind[-1, 0] = 0
    terminated = ends & (kind != 1)
    truncated = ends & (kind != 0)
    values = rng.normal(size=(T, n))
    next_values = np.where(ends, rng.normal(size=(T, n)), np.roll(values, -1, axis=0))
    next_values[-1] = np.where(ends[-1], next_values[-1], rng.normal(size=n))
    return {"rewards": rng.normal(size=(T, n)), "values": values, "next_values": next_values,
            "terminated": terminated, "truncated": truncated}


def _grid_args(case: dict) -> tuple:
    return tuple(np.array(case[k]) for k in ("rewards", "values", "next_values", "terminated",
                                             "truncated"))


def judge_grid(got, want, mistakes, describe: str, formula: str) -> None:
    """Pass if ``got`` is ``want``; else name the mistake, or the first cell that differs."""
    want = np.asarray(want, dtype=np.float64)
    got = as_array(got, describe, want.shape,
                   hints={want.shape[::-1]: "time first, then the sub-env, as the inputs"})
    if np.allclose(got, want, atol=1e-9, rtol=1e-7):
        return
    hint = diagnose(got, [(np.asarray(m, np.float64), text) for m, text in mistakes],
                    atol=1e-9, rtol=1e-7)
    if hint:
        fail(f"{describe}: {hint}", take_named())
    fail(f"{describe} is wrong {first_mismatch(got, want, 1e-9, 1e-7)}. {formula}", "unnamed")


def _describe_grid(name: str, case: dict, **params) -> str:
    T, n = np.shape(case["rewards"])
    ends = [f"column {i}: {', '.join(str(t) for t in np.flatnonzero(col)) or 'none'}"
            for i, col in enumerate((case["terminated"] | case["truncated"]).T)]
    extra = ", ".join(f"{k}={v}" for k, v in params.items())
    return f"{name}({T}x{n} rollout, {extra}; episodes end at rows {'; '.join(ends)})"


def run_kstep(fn: Callable, case: dict, gamma: float, k: int, describe: str) -> np.ndarray:
    """One case of ``kstep_vector`` against lab 03's k-step estimator, column by column."""
    got = call(fn, *_grid_args(case), gamma, k, describe=describe)
    want, mistakes = oracle("lab08.kstep", *_grid_args(case), gamma, k)
    judge_grid(got, want, mistakes, describe,
               "A_t = r_t + ... + gamma^(m-1) r_(t+m-1) + gamma^m V - V(s_t), with m = k steps "
               "or fewer where the column's episode or the batch ends first; no bootstrap "
               "past a termination")
    return np.asarray(got, dtype=np.float64)


def run_gae(fn: Callable, case: dict, gamma: float, lam: float, describe: str) -> np.ndarray:
    """One case of ``gae_vector`` against lab 03's GAE, column by column."""
    got = call(fn, *_grid_args(case), gamma, lam, describe=describe)
    want, mistakes = oracle("lab08.gae", *_grid_args(case), gamma, lam)
    judge_grid(got, want, mistakes, describe,
               "delta_t = r_t + gamma (1 - terminated_t) next_values_t - values_t and "
               "A_t = delta_t + gamma lam A_(t+1), restarting at every episode end")
    return np.asarray(got, dtype=np.float64)


@register("lab08.kstep_vector")
def check_kstep_vector(kstep_vector: Callable, *, seed: int = 0) -> int:
    """kstep_vector(rewards, values, next_values, terminated, truncated, gamma, k)."""
    rng = np.random.default_rng(810 + seed)
    n = 0
    for T, n_envs, gamma, k in ((8, 3, 0.9, 1), (10, 4, 0.95, 3), (7, 2, 1.0, 5),
                                (6, 3, 0.8, 20)):
        case = grid_case(rng, T, n_envs)
        run_kstep(kstep_vector, case, gamma, k,
                  _describe_grid("kstep_vector", case, gamma=gamma, k=k))
        n += 1
    return n


@register("lab08.gae_vector")
def check_gae_vector(gae_vector: Callable, *, seed: int = 0) -> int:
    """gae_vector(rewards, values, next_values, terminated, truncated, gamma, lam)."""
    rng = np.random.default_rng(820 + seed)
    n = 0
    for T, n_envs, gamma, lam in ((9, 3, 0.99, 0.95), (8, 4, 0.9, 0.0), (7, 3, 0.97, 1.0),
                                  (12, 2, 0.98, 0.9)):
        case = grid_case(rng, T, n_envs)
        run_gae(gae_vector, case, gamma, lam,
                _describe_grid("gae_vector", case, gamma=gamma, lam=lam))
        n += 1
    return n


def run_agree(kstep_vector: Callable, gae_vector: Callable, case: dict, gamma: float,
              lam: float) -> int:
    """The closed forms that tie the two functions on one rollout."""
    T, n_envs = np.shape(case["rewards"])
    args = _grid_args(case)
    kstep = [np.asarray(call(kstep_vector, *args, gamma, k, describe=_describe_grid(
        "kstep_vector", case, gamma=gamma, k=k)), np.float64) for k in range(1, T + 1)]
    pairs = [("gae_vector(..., lam=0)", "kstep_vector(..., k=1)", 0.0, kstep[0]),
             ("gae_vector(..., lam=1)", f"kstep_vector(..., k={T})", 1.0, kstep[-1])]
    weights = [(1 - lam) * lam ** (k - 1) for k in range(1, T)] + [lam ** (T - 1)]
    average = sum(w * a for w, a in zip(weights, kstep, strict=True))
    pairs.append((f"gae_vector(..., lam={lam})", f"the (1 - lam) lam^(k-1) average of "
                  f"kstep_vector(..., k) for k = 1..{T}", lam, average))
    for left, right, value, expected in pairs:
        got = as_array(call(gae_vector, *args, gamma, value, describe=left), left,
                       (T, n_envs))
        if not np.allclose(got, expected, atol=1e-9, rtol=1e-7):
            fail(f"{left} and {right} should be equal on the same {T}x{n_envs} rollout, but "
                 f"differ {first_mismatch(got, expected, 1e-9, 1e-7)}; check both against "
                 "their definitions", "gae_and_kstep_disagree")
    return len(pairs)


@register("lab08.advantages_agree")
def check_advantages_agree(kstep_vector: Callable, gae_vector: Callable, *,
                           seed: int = 0) -> int:
    """The closed forms that tie the two: GAE is the (1 - lam) lam^(k-1) average of the k-step
    estimators, so lam = 0 is k = 1 and lam = 1 is k = T."""
    rng = np.random.default_rng(830 + seed)
    return run_agree(kstep_vector, gae_vector, grid_case(rng, 8, 3), 0.95, 0.7)


# ---------------------------------------------------------------------------------------------
# (c) running normalization
# ---------------------------------------------------------------------------------------------

STATE = ["mean", "var", "count", "frozen"]


def _split(rng: np.random.Generator, data: np.ndarray, n_parts: int) -> list:
    """``data`` in ``n_parts`` consecutive batches of random sizes: a single row first, then
    the rest of the first part, then an empty batch."""
    m = len(data)
    cuts = np.sort(rng.choice(np.arange(2, m - 1), size=n_parts - 3, replace=False))
    parts = np.split(data, cuts)
    return [parts[0][:1], parts[0][1:], data[:0], *parts[1:]]


def _state(answer: dict, describe: str, shape: tuple) -> tuple[np.ndarray, np.ndarray, int]:
    for name in ("mean", "var", "count"):
        if answer.get(name) is None:
            fail(f"{describe}: the object has no attribute {name!r}", "missing_attribute")
    mean = as_array(answer["mean"], describe, shape, ".mean")
    var = as_array(answer["var"], describe, shape, ".var")
    return mean, var, int(np.asarray(answer["count"]))


def judge_statistics(answer: dict, data: np.ndarray, describe: str, mistakes: list) -> None:
    """``mean``, ``var`` and ``count`` against ``np.mean``, ``np.var`` and ``len`` of ``data``."""
    shape = data.shape[1:]
    mean, var, count = _state(answer, describe, shape)
    want_mean, want_var = data.mean(axis=0), data.var(axis=0)
    scale = np.abs(data).max() + 1.0
    for name, got, want, tol in (("mean", mean, want_mean, 1e-12 * scale),
                                 ("var", var, want_var, 1e-9 * max(1.0, want_var.max()))):
        if not np.allclose(got, want, atol=tol, rtol=1e-9):
            hint = diagnose(got, [(np.asarray(m[name]), m["text"]) for m in mistakes
                                  if m.get(name) is not None], atol=tol, rtol=1e-9)
            fail(f"{describe}: .{name} is wrong {first_mismatch(got, want, tol, 1e-9)}; "
                 f"expected np.{name}(all the data, axis=0)" + (f": {hint}" if hint else ""),
                 take_named() if hint else "unnamed")
    if count != len(data):
        fail(f"{describe}: .count is {count}; {len(data)} samples were merged",
             "count_wrong")


def run_rms_batches(cls, data: np.ndarray, parts: list, describe: str) -> None:
    """Batch after batch into one summary, checked after every batch."""
    shape = data.shape[1:]
    script = [["new", "r", [list(shape)]]]
    for part in parts:
        script += [["call", "r", "update", [part]], ["state", "r", STATE]]
    answers = call(in_kernel(ObjectScript(cls, script)).run, describe=describe)
    seen = 0
    for k, part in enumerate(parts):
        seen += len(part)
        if seen == 0:
            continue
        sizes = [len(p) for p in parts[:k + 1]]
        mistakes = oracle("lab08.rms_mistakes", data[:seen], sizes)
        judge_statistics(answers[2 + 2 * k], data[:seen],
                         f"{describe}, after update() with batches of {sizes} rows", mistakes)


def run_rms_merge(cls, left: np.ndarray, right: np.ndarray, describe: str) -> None:
    """Two summaries of disjoint data merged, with the other one left unchanged."""
    shape = left.shape[1:]
    script = [["new", "a", [list(shape)]], ["new", "b", [list(shape)]],
              ["call", "a", "update", [left]], ["call", "b", "update", [right]],
              ["call", "a", "merge", [{"object": "b"}]], ["state", "a", STATE],
              ["state", "b", STATE]]
    answers = call(in_kernel(ObjectScript(cls, script)).run, describe=describe)
    both = np.concatenate([left, right])
    mistakes = oracle("lab08.rms_mistakes", both, [len(left), len(right)])
    judge_statistics(answers[5], both, f"{describe}: a after a.merge(b)", mistakes)
    judge_statistics(answers[6], right, f"{describe}: b after a.merge(b) (merge must leave "
                                        "the other summary as it was)", [])


def run_rms_frozen(cls, data: np.ndarray, probe: np.ndarray, describe: str) -> None:
    """``frozen_copy`` for evaluation: frozen, independent of the original, and unchanged by
    ``update`` and ``merge``; ``normalize`` against its formula."""
    shape = data.shape[1:]
    half = len(data) // 2
    script = [["new", "r", [list(shape)]], ["call", "r", "update", [data[:half]]],
              ["call", "r", "frozen_copy", []],
              ["call", "r.frozen_copy", "update", [data[half:]]],
              ["state", "r.frozen_copy", STATE],
              ["call", "r.frozen_copy", "normalize", [probe]],
              ["new", "x", [list(shape)]], ["call", "x", "update", [data[half:]]],
              ["call", "r.frozen_copy", "merge", [{"object": "x"}]],
              ["state", "r.frozen_copy", STATE],
              ["call", "r", "update", [data[half:]]], ["state", "r.frozen_copy", STATE],
              ["state", "r", STATE]]
    answers = call(in_kernel(ObjectScript(cls, script)).run, describe=describe)
    copied = answers[2]
    if not (isinstance(copied, dict) and "object" in copied):
        fail(f"{describe}: frozen_copy() returned a {type(copied).__name__}; return a "
             "RunningMeanStd", "frozen_copy_not_an_instance")
    if answers[4].get("frozen") is not True:
        fail(f"{describe}: frozen_copy().frozen is {answers[4].get('frozen')!r}; it must be "
             "True", "copy_not_frozen")
    merged = [{"mean": data.mean(0), "var": data.var(0),
               "text": "it merged new data although it is frozen"}]
    judge_statistics(answers[4], data[:half], f"{describe}: the frozen copy after its own "
                     "update() (a frozen summary must not change)", merged)
    judge_statistics(answers[9], data[:half], f"{describe}: the frozen copy after its own "
                     "merge() (a frozen summary must not change)", merged)
    judge_statistics(answers[11], data[:half], f"{describe}: the frozen copy after the "
                     "original's update() (the copy must be independent: copy.deepcopy, "
                     "not a reference to the same arrays)",
                     [{"mean": data.mean(0), "var": data.var(0),
                       "text": "the copy shares its statistics with the original"}])
    judge_statistics(answers[12], data, f"{describe}: the original after its update() (it "
                     "must keep learning while its copy is frozen)", [])
    mean, var = data[:half].mean(0), data[:half].var(0)
    got = as_array(answers[5], f"{describe}: the frozen copy's normalize(x)", probe.shape)
    want, mistakes = oracle("lab08.normalize", probe, mean, var, 1e-8, 10.0)
    judge_grid_like(got, want, mistakes, f"{describe}: normalize(x) with x = {fmt(probe)}")


def judge_grid_like(got, want, mistakes, describe: str) -> None:
    """Pass if ``got`` is ``want`` within float32; else name the mistake."""
    want = np.asarray(want, np.float64)
    if np.allclose(got, want, atol=1e-5, rtol=1e-5):
        return
    hint = diagnose(got, [(np.asarray(m, np.float64), t) for m, t in mistakes], atol=1e-5,
                    rtol=1e-5)
    if hint:
        fail(f"{describe}: {hint}", take_named())
    fail(f"{describe} is wrong {first_mismatch(got, want, 1e-5, 1e-5)}; it is clip((x - mean) "
         "/ sqrt(var + epsilon), -clip, clip)", "unnamed")


@register("lab08.running_mean_std")
def check_running_mean_std(RunningMeanStd, *, seed: int = 0) -> int:  # noqa: N803
    """RunningMeanStd(shape): update, merge, frozen_copy and normalize."""
    rng = np.random.default_rng(840 + seed)
    n = 0
    # Observations of three features on very different scales, far from zero.
    data = rng.normal(size=(40, 3)) * np.array([1.0, 30.0, 0.01]) + np.array([1e6, -5.0, 2.0])
    run_rms_batches(RunningMeanStd, data, _split(rng, data, 6),
                    "RunningMeanStd((3,)) fed 40 rows of mean [1e6, -5, 2]")
    n += 1
    scalars = rng.exponential(3.0, size=(25,))
    run_rms_batches(RunningMeanStd, scalars, _split(rng, scalars, 5),
                    "RunningMeanStd(()) fed 25 scalars")
    n += 1
    run_rms_merge(RunningMeanStd, data[:13], data[13:],
                  "a = RunningMeanStd((3,)) fed 13 rows, b fed 27 others")
    n += 1
    probe = np.array([[1e6 + 3.0, 100.0, 2.0], [1e6 - 1.0, -5.0, 2.5]])
    run_rms_frozen(RunningMeanStd, data, probe, "RunningMeanStd((3,)) fed 20 rows, then "
                   "frozen_copy()")
    return n + 1


def run_reward_scaler(cls, batches: list, n_envs: int, gamma: float, describe: str) -> None:
    """A scaler fed batch after batch, each answer against the definition."""
    script = [["new", "s", [n_envs, gamma]]]
    for rewards, terminated, truncated in batches:
        script.append(["call", "s", "__call__", [rewards, terminated, truncated]])
    answers = call(in_kernel(ObjectScript(cls, script)).run, describe=describe)
    expected = oracle("lab08.reward_scaler", batches, n_envs, gamma)
    for k, ((want, mistakes), (rewards, _, _)) in enumerate(zip(expected, batches,
                                                                strict=True)):
        where = f"{describe}, batch {k}"
        got = as_array(answers[1 + k], where, rewards.shape)
        if np.allclose(got, want, atol=1e-9, rtol=1e-7):
            continue
        hint = diagnose(got, [(np.asarray(m, np.float64), t) for m, t in mistakes],
                        atol=1e-9, rtol=1e-7)
        if hint:
            fail(f"{where}: {hint}", take_named())
        fail(f"{where} is wrong {first_mismatch(got, want, 1e-9, 1e-7)}; keep G <- gamma G + r "
             "per sub-env (0 after an episode ends), merge every G into the running variance, "
             "and return clip(r / sqrt(var(G) + 1e-8), -clip, clip)", "unnamed")


def scaler_batches(rng: np.random.Generator, n_batches: int, T: int, n_envs: int) -> list:
    """Batches of rewards with an offset, and episode ends of both kinds."""
    out = []
    for _ in range(n_batches):
        ends = rng.random((T, n_envs)) < 0.2
        kind = rng.integers(0, 2, size=(T, n_envs))
        out.append((rng.normal(2.0, 1.5, size=(T, n_envs)), ends & (kind == 0),
                    ends & (kind == 1)))
    return out


@register("lab08.reward_scaler")
def check_reward_scaler(RewardScaler, *, seed: int = 0) -> int:  # noqa: N803
    """RewardScaler(n_envs, gamma)(rewards, terminated, truncated) -> scaled rewards."""
    rng = np.random.default_rng(850 + seed)
    run_reward_scaler(RewardScaler, scaler_batches(rng, 3, 6, 3), 3, 0.9,
                      "RewardScaler(3, gamma=0.9) fed three 6x3 batches")
    return 1


# ---------------------------------------------------------------------------------------------
# (d) the A2C loss and loop
# ---------------------------------------------------------------------------------------------

A2C_SPECS = {
    "categorical": {"kind": "categorical", "obs_dim": 3, "out_dim": 4, "hidden": (5,)},
    "gaussian": {"kind": "gaussian", "obs_dim": 3, "out_dim": 2, "hidden": (4,),
                 "init_log_std": -0.3},
}
LOSS_INFO = ("policy_loss", "value_loss", "entropy")


def a2c_batch(spec: dict, rng: np.random.Generator, size: int) -> dict:
    """A batch for ``a2c_loss``: actions drawn from the policy, advantages whose mean and scale
    are far from 0 and 1, and returns unrelated to the values."""
    torch = _torch()
    policy = course_policy(**spec)
    obs = torch.tensor(rng.normal(size=(size, spec["obs_dim"])), dtype=torch.float32)
    with torch.no_grad():
        actions = policy.distribution(obs).sample(
            torch.Generator().manual_seed(int(rng.integers(1 << 30))))
    return {"obs": obs, "actions": actions,
            "advantages": torch.tensor(1.5 + 2.0 * rng.normal(size=size), dtype=torch.float32),
            "returns": torch.tensor(rng.normal(2.0, 3.0, size=size), dtype=torch.float32)}


def _scalar(x) -> float:
    return float(x.reshape(())) if is_torch(x) else float(x)


def run_a2c_loss(fn: Callable, spec: dict, value: dict, batch: dict, value_coef: float,
                 entropy_coef: float, describe: str) -> None:
    """``a2c_loss`` on one batch with a course policy and value net built in the kernel:
    the total against the definition, both networks reached, and ``info``."""
    import math

    from rlcourse.probes import WithPolicy

    want, parts, mistakes = oracle("lab08.a2c_loss", spec, value, batch, value_coef,
                                   entropy_coef)
    answer = call(in_kernel(WithPolicy(fn, spec, [(batch, value_coef, entropy_coef)],
                                       value)).run, describe=describe)
    out = answer["results"][0]
    if not isinstance(out, (tuple, list)) or len(out) != 2 or not isinstance(out[1], dict):
        fail(f"{describe} returned a {type(out).__name__}; return (total, info) with info a "
             "dict of floats", "not_a_pair")
    total, info = out
    if not is_torch(total) or total.numel() != 1:
        fail(f"{describe}: total should be a 0-d tensor, got {type(total).__name__}",
             "not_a_scalar_tensor")
    if not answer["attached"][0]:
        fail(f"{describe}: total has no graph (it was detached, or built from floats): "
             "backward() on it would train nothing. Keep it a tensor built from the networks' "
             "outputs", "loss_detached")
    got = _scalar(total)
    if not math.isclose(got, want, rel_tol=1e-5, abs_tol=1e-6):
        hint = diagnose(np.array(got), [(np.array(m), t) for m, t in mistakes], atol=1e-6,
                        rtol=1e-5)
        fail(f"{describe}: total is {got:.6g}, expected {want:.6g}" +
             (f": {hint}" if hint else ". total = -mean(log pi(a|s) * A) + value_coef * "
              "mean((V(s) - R)^2) - entropy_coef * mean entropy"), take_named() if hint
             else "unnamed")
    reach = answer["reaches"][0]
    if reach and not all(reach):
        which = "the policy" if not reach[0] else "the value network"
        fail(f"{describe}: total has no gradient path to {which}; one loss trains both",
             "loss_misses_a_network")
    missing = [k for k in LOSS_INFO if k not in info]
    if missing:
        fail(f"{describe}: info has no {missing}; the loop logs them", "info_missing_keys")
    for key in LOSS_INFO:
        value_got = _scalar(info[key])
        if not math.isclose(value_got, parts[key], rel_tol=1e-4, abs_tol=1e-6):
            fail(f"{describe}: info[{key!r}] is {value_got:.6g}, expected {parts[key]:.6g} "
                 "(the unweighted term, a float)", "info_wrong")


@register("lab08.a2c_loss")
def check_a2c_loss(a2c_loss: Callable, *, seed: int = 0) -> int:
    """a2c_loss(policy, value_net, batch, value_coef, entropy_coef) -> (total, info)."""
    rng = np.random.default_rng(860 + seed)
    n = 0
    for kind, size, value_coef, entropy_coef in (("categorical", 24, 0.5, 0.01),
                                                 ("gaussian", 16, 0.7, 0.05)):
        spec = A2C_SPECS[kind] | {"seed": 860 + seed + n}
        value = {"obs_dim": spec["obs_dim"], "hidden": (6,), "seed": 861 + seed + n}
        run_a2c_loss(a2c_loss, spec, value, a2c_batch(spec, rng, size), value_coef,
                     entropy_coef, f"a2c_loss({kind} policy, value_net, batch of {size} rows, "
                     f"value_coef={value_coef}, entropy_coef={entropy_coef})")
        n += 1
    return n


A2C_PARTS = ("collect_same_step", "gae_vector", "a2c_loss")


def _value_outputs(net, obs: np.ndarray) -> np.ndarray:
    torch = _torch()
    return _np(net.forward(torch.as_tensor(obs, dtype=torch.float32))).reshape(-1)


def _same_carry(got, want) -> bool:
    if not isinstance(got, dict) or not isinstance(want, dict) or got.keys() != want.keys():
        return False
    for key in want:
        a, b = got[key], want[key]
        try:
            if not np.allclose(_np(a), _np(b), atol=1e-9, equal_nan=True):
                return False
        except (TypeError, ValueError):
            if a != b:
                return False
    return True


def _rows(batch: dict, key: str, T: int, n: int) -> np.ndarray:
    x = _np(batch[key])
    return x.reshape(T * n, *x.shape[2:])


def check_a2c_gae(gae: dict, batch: dict, where: str, s: dict) -> None:
    """What one iteration's ``gae_vector`` call got: the batch's arrays as collected (the
    rewards scaled by one positive number with ``normalize_reward``), gamma and lambda."""
    gae_where = f"{where}: gae_vector(...)"
    raw = _np(batch["rewards"])
    got = _np(_arg(gae, "rewards", 0))
    if got.shape != raw.shape:
        fail(f"{gae_where} got rewards of shape {got.shape}; pass the batch's (T, n_envs) "
             "arrays", "gae_rewards_not_the_batchs")
    if s["normalize_reward"]:
        inside = np.abs(got) < 9.99      # RewardScaler clips at 10
        ratio = got[inside & (raw != 0)] / raw[inside & (raw != 0)]
        if ratio.size == 0 or np.allclose(ratio, 1.0, rtol=1e-9) or ratio.min() <= 0 or \
                not np.allclose(ratio, ratio.mean(), rtol=1e-5):
            fail(f"{gae_where} got rewards that are not the batch's scaled by the "
                 "RewardScaler (with normalize_reward=True, every reward is divided by the same "
                 "positive number)", "rewards_not_scaled")
    elif not np.allclose(got, raw, atol=1e-9):
        fail(f"{gae_where} got rewards that are not the batch's: with normalize_reward=False "
             "pass batch['rewards'] as collected", "gae_rewards_not_the_batchs")
    for key, position in (("values", 1), ("next_values", 2)):
        value = _np(_arg(gae, key, position))
        if value.shape != _np(batch[key]).shape or not np.allclose(value, _np(batch[key])):
            swapped = key == "next_values" and value.shape == raw.shape and \
                np.allclose(value, _np(batch["values"]))
            fail(f"{gae_where} got {key} that are not batch[{key!r}]" +
                 (": they are the values of obs, V(s_t). The bootstrap needs V of the state "
                  "each step led to, next_values (V of final_obs where an episode ended)"
                  if swapped else ""), f"gae_{key}_not_the_batchs")
    terminated, truncated = _np(batch["terminated"], bool), _np(batch["truncated"], bool)
    got_term = _np(_arg(gae, "terminated", 3), bool)
    if not np.array_equal(got_term, terminated):
        merged = np.array_equal(got_term, terminated | truncated) and truncated.any()
        fail(f"{gae_where} " + ("treats truncation as termination (it got terminated | "
                                "truncated): a time limit is not a terminal state, so GAE "
                                "must bootstrap there" if merged else
                                "got a terminated mask that is not the batch's"),
             "truncation_treated_as_termination" if merged else "gae_terminated_not_the_batchs")
    if not np.array_equal(_np(_arg(gae, "truncated", 4), bool), truncated):
        fail(f"{gae_where} got a truncated mask that is not the batch's: without it GAE flows "
             "across a time limit into the next episode", "gae_truncated_wrong")
    import math

    for key, position in (("gamma", 5), ("lam", 6)):
        value = _arg(gae, key, position)
        if value is None or not math.isclose(float(value), s[key]):
            fail(f"{gae_where} got {key}={value}; the loop was called with {key}={s[key]}",
                 f"ignores_{key}")


def check_a2c_rows(loss: dict, batch: dict, advantages: np.ndarray, where: str,
                   s: dict) -> None:
    """What one iteration's ``a2c_loss`` call got: every step of the batch once, with its
    action, its GAE advantage as computed and the target ``A + V``, and the loop's weights."""
    import math

    loss_where = f"{where}: a2c_loss(...)"
    for key, position in (("value_coef", 3), ("entropy_coef", 4)):
        value = _arg(loss, key, position)
        if value is None or not math.isclose(float(value), s[key]):
            fail(f"{loss_where} got {key}={value}; the loop was called with {key}={s[key]}",
                 f"ignores_{key}")
    rows = _arg(loss, "batch", 2)
    if not isinstance(rows, dict) or any(k not in rows for k in ("obs", "actions",
                                                                 "advantages", "returns")):
        fail(f"{loss_where} got a batch that is not a dict of obs, actions, advantages and "
             "returns", "malformed_batch")
    T, n = _np(batch["rewards"]).shape
    obs = _rows(batch, "obs", T, n)
    got_obs = _np(rows["obs"])
    got_obs = got_obs.reshape(got_obs.shape[0], -1) if got_obs.ndim else got_obs
    if got_obs.shape[0] != T * n:
        fail(f"{loss_where} got {got_obs.shape[0]} rows; the batch has T * n_envs = {T * n} "
             "steps, and under SAME_STEP every one of them is a real transition (there is no "
             "autoreset step to drop): pass them all", "not_every_row")
    index: dict = {}
    for i, row in enumerate(np.round(obs.reshape(T * n, -1), 5)):
        index.setdefault(row.tobytes(), []).append(i)
    order = []
    for row in np.round(got_obs, 5):
        hits = index.get(row.tobytes())
        if not hits:
            fail(f"{loss_where} got an observation that is none of the batch's obs (what the "
                 "policy saw at each step): flatten batch['obs'] to (T * n_envs, obs_dim)",
                 "rows_not_the_batchs")
        order.append(hits.pop(0) if len(hits) > 1 else hits[0])
    order = np.asarray(order)
    actions = _rows(batch, "actions", T, n)[order]
    got_actions = _np(rows["actions"]).reshape(actions.shape)
    if not np.allclose(got_actions, actions, atol=1e-6):
        fail(f"{loss_where} got actions that are not the batch's, row for row with obs",
             "actions_not_the_batchs")
    adv = advantages.reshape(T * n)[order]
    values = _rows(batch, "values", T, n)[order]
    got_adv = _np(rows["advantages"]).reshape(-1)
    if got_adv.shape != adv.shape or not np.allclose(got_adv, adv, atol=1e-4, rtol=1e-4):
        standardized = got_adv.shape == adv.shape and adv.size > 1 and np.allclose(
            got_adv, (adv - adv.mean()) / (adv.std() + 1e-8), atol=1e-3)
        fail(f"{loss_where} got advantages that are not gae_vector's, row for row" +
             (": they are standardized. The course's A2C uses the advantages as computed "
              "(a batch of n_steps * n_envs rows is small, and its mean and std are noisy)"
              if standardized else ""),
             "advantages_standardized" if standardized else "advantages_not_gaes")
    got_ret = _np(rows["returns"]).reshape(-1)
    want_ret = adv + values
    if got_ret.shape != want_ret.shape or not np.allclose(got_ret, want_ret, atol=1e-4,
                                                          rtol=1e-4):
        rewards = _rows(batch, "rewards", T, n)[order]
        next_values = _rows(batch, "next_values", T, n)[order]
        named = [(adv, "they are the advantages. V(s) estimates a return, so regress it on "
                       "A + V(s), the lambda-return", "value_fit_to_the_advantages"),
                 (adv + next_values, "they add the advantages to next_values; the "
                                     "lambda-return is A_t + V(s_t), with the values of obs",
                  "returns_from_next_values"),
                 (rewards, "they are the one-step rewards; the target is A_t + V(s_t)",
                  "returns_are_the_rewards")]
        hit = next(((text, name) for want, text, name in named
                    if got_ret.shape == want.shape and np.allclose(got_ret, want, atol=1e-4,
                                                                   rtol=1e-4)), None)
        fail(f"{loss_where} got value targets that are not advantages + values" +
             (f": {hit[0]}" if hit else ""), hit[1] if hit else "value_targets_wrong")


def check_a2c_step(loss: dict, next_collect: dict, batch: dict, advantages: np.ndarray,
                   where: str, lr: float, first: bool) -> None:
    """The networks the next collection used against the ones the loss got: both moved; on
    the first step by Adam's first step, about ``lr`` per parameter; the value loss on the
    batch went down."""
    for name, position in (("policy", 0), ("value_net", 1)):
        before, after = _arg(loss, name, position), _arg(next_collect, name, 1 + (name ==
                                                                                "value_net"))
        if isinstance(before, str) or isinstance(after, str) or before is None or after is None:
            fail(f"{where}: a2c_loss and the next collect_same_step call did not both get "
                 f"{name} as a network", "networks_not_passed")
        what = "the policy" if name == "policy" else "the value network"
        if first:
            check_adam_first_step(before, after, lr, where, what)
        else:
            check_network_moved(before, after, where, what)
    if first:
        # To first order, a descent step on the value loss moves every V(s_t) towards its
        # target on the whole: sum_t (V_after - V_before)(R_t - V_before) > 0. (The loss itself
        # may rise, when Adam's step of about lr per parameter overshoots a small loss.)
        T, n = _np(batch["rewards"]).shape
        obs = _rows(batch, "obs", T, n)
        targets = (advantages + _np(batch["values"])).reshape(-1)
        before = _value_outputs(_arg(loss, "value_net", 1), obs)
        after = _value_outputs(_arg(next_collect, "value_net", 2), obs)
        if not float(np.dot(after - before, targets - before)) > 0:
            fail(f"{where}: the first step moved the values V(s_t) of its own batch away from "
                 "their targets A_t + V(s_t): the step must descend the loss (minimize it, "
                 "with loss.backward() and optimizer.step())", "step_ascends")


def check_a2c_iterations(answer: dict, describe: str, s: dict, n_check: int) -> None:
    """The first ``n_check`` iterations, replayed from what the loop passed its parts."""
    from rlcourse.checks.lab04 import reraise

    calls = answer["calls"]
    collects = [i for i, r in enumerate(calls) if r["name"] == "collect_same_step"]
    if not collects:
        reraise(answer, describe)
        fail(f"{describe} never called collect_same_step", "loop_skips_a_part")
    previous, previous_count = None, None
    for k in range(min(n_check, len(collects))):
        lo = collects[k]
        hi = collects[k + 1] if k + 1 < len(collects) else len(calls)
        collect, segment = calls[lo], calls[lo + 1:hi]
        where = f"{describe}, iteration {k}"
        if collect["raised"]:
            reraise(answer, describe)
        if int(_arg(collect, "n_steps", 3) or -1) != s["n_steps"]:
            fail(f"{where}: collect_same_step got n_steps={_arg(collect, 'n_steps', 3)}; the "
                 f"loop's n_steps is {s['n_steps']}", "wrong_n_steps")
        carry = _arg(collect, "carry", 5)
        if k == 0 and (carry is not None or _arg(collect, "seed", 6) != s["seed"]):
            fail(f"{where}: the first collect_same_step call must reset the envs with the loop's "
                 f"seed (carry=None, seed={s['seed']}); got carry="
                 f"{'a dict' if carry else carry}, seed={_arg(collect, 'seed', 6)}",
                 "first_reset_not_seeded")
        if k > 0 and not _same_carry(carry, previous["carry"]):
            fail(f"{where}: collect_same_step did not get the previous batch's carry" +
                 (": with carry=None every batch resets the envs, so no episode lasts longer "
                  "than n_steps and none reaches the time limit. Pass batch['carry'] on"
                  if carry is None else ""), "carry_not_passed")
        normalizer = _arg(collect, "obs_normalizer", 4)
        if s["normalize_obs"] and normalizer is None:
            fail(f"{where}: collect_same_step got obs_normalizer=None although normalize_obs "
                 "is True", "observations_not_normalized")
        if not s["normalize_obs"] and normalizer is not None:
            fail(f"{where}: collect_same_step got an obs_normalizer although normalize_obs is "
                 "False", "observations_normalized")
        count = recorded_count(normalizer)
        if k > 0 and s["normalize_obs"] and count is not None and previous_count is not None \
                and count <= previous_count:
            fail(f"{where}: collect_same_step got an obs_normalizer that has seen {count} "
                 f"observations, no more than the one the previous batch began with "
                 f"({previous_count}): build it once, before the loop, so that its statistics "
                 "run over every batch (a new one each batch normalizes each batch by itself)",
                 "normalizer_restarted")
        previous_count = count
        batch = collect["result"]
        if not isinstance(batch, dict) or any(key not in batch for key in (
                "rewards", "values", "next_values", "terminated", "truncated", "carry")):
            fail(f"{where}: collect_same_step returned a {type(batch).__name__}, not its dict "
                 "of arrays", "malformed_record")
        gaes = [r for r in segment if r["name"] == "gae_vector"]
        losses = [r for r in segment if r["name"] == "a2c_loss"]
        ends_here = k + 1 == len(collects) and answer.get("raised") is not None
        if not gaes:
            reraise(answer, describe)
            fail(f"{where} never called gae_vector", "loop_skips_a_part")
        check_a2c_gae(gaes[0], batch, where, s)
        if gaes[0]["raised"]:
            reraise(answer, describe)
        if len(gaes) > 1:
            fail(f"{where} called gae_vector {len(gaes)} times; once per batch",
                 "gae_more_than_once")
        if not losses:
            reraise(answer, describe)
            fail(f"{where} never called a2c_loss", "loop_skips_a_part")
        if len(losses) > 1 and not ends_here:
            fail(f"{where} called a2c_loss {len(losses)} times on one batch; A2C takes one "
                 "gradient step per batch and then collects afresh (several epochs over a "
                 "batch are PPO's, and they need its clipped ratio)", "not_one_step_per_batch")
        advantages = _np(gaes[0]["result"])
        check_a2c_rows(losses[0], batch, advantages, where, s)
        if losses[0]["raised"]:
            reraise(answer, describe)
        if k + 1 < len(collects):
            check_a2c_step(losses[0], calls[collects[k + 1]], batch, advantages,
                           f"{where} -> iteration {k + 1}", s["lr"], first=k == 0)
        previous = batch
    reraise(answer, describe)


def learns_a2c(history: dict, describe: str, threshold: float) -> None:
    """The mean undiscounted return of the last 10 training episodes reaches ``threshold``."""
    episodes = [float(x) for per in history.get("episode_returns", []) for x in per]
    score = float(np.mean(episodes[-10:])) if episodes else float("nan")
    if not score >= threshold:
        fail(f"{describe}: the last 10 training episodes averaged {score:.1f}; the course's A2C "
             f"reaches {threshold:g} and more on this budget. The structure above checked "
             "out, so look at the update itself: the sign of the loss, the optimizer step, and "
             "the learning rate", "does_not_learn")


A2C_DEFAULTS = {"n_envs": 8, "n_steps": 5, "gamma": 0.99, "lam": 1.0, "lr": 7e-4,
                "value_coef": 0.5, "entropy_coef": 0.01, "normalize_obs": False,
                "normalize_reward": False}


def run_a2c(a2c: Callable, env_id: str, total_steps: int, seed: int, threshold: float | None,
            n_check: int, **kwargs) -> None:
    """Run ``a2c`` with its parts watched; replay its first ``n_check`` iterations, check its
    history and (unless ``threshold`` is None) that it learns."""
    from rlcourse.checks.lab04 import check_history, spy

    s = {**A2C_DEFAULTS, **kwargs, "seed": seed}
    answer, describe = spy(a2c, "a2c", env_id, A2C_PARTS, n_check + 1,
                           total_steps=total_steps, seed=seed, **kwargs)
    check_a2c_iterations(answer, describe, s, n_check)
    history = check_history(answer["result"], describe, ("steps", "mean_return",
                                                         "episode_returns", "policy_loss",
                                                         "value_loss", "entropy"), total_steps)
    if threshold is not None:
        learns_a2c(history, describe, threshold)


@register("lab08.a2c", uses={"collect_same_step": "lab08.collect_same_step",
                             "gae_vector": "lab08.gae_vector", "a2c_loss": "lab08.a2c_loss"})
def check_a2c(a2c: Callable, *, seed: int = 0) -> int:
    """a2c(env_id, total_steps, ...) -> TrainResult, built from the notebook's parts."""
    # Pendulum's time limit truncates every episode at step 200: in the second batch here.
    run_a2c(a2c, "Pendulum-v1", 512, seed, None, 3, n_envs=2, n_steps=128, gamma=0.97,
            lam=0.9, lr=2e-3, value_coef=0.4, entropy_coef=0.02)
    run_a2c(a2c, "Pendulum-v1", 256, seed, None, 1, n_envs=2, n_steps=128,
            normalize_obs=True, normalize_reward=True)
    run_a2c(a2c, "CartPole-v1", 12_000, seed, 50.0, 2)
    return 3
