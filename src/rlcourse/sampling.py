"""The trajectory record, seeding, and the fast-mode switch that tests and grading use.

The episodic setting (lecture 01, S 18:24–20:57): an episode starts from ``s_0 ~ mu`` and runs until
it reaches a terminal state (``terminated``) or is cut off by a time limit (``truncated``).
The two are different facts about the world, and later labs treat them differently: a
value estimate bootstraps through a truncation, never through a termination.
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass

import numpy as np

from rlcourse.portable import Portable

__all__ = ["Batch", "Trajectory", "fast_mode", "seed_everything"]


def fast_mode() -> bool:
    """True when ``RLCOURSE_FAST=1``: tests and grading shrink the budgets of heavy cells.

    Notebooks read this in their ``parameters`` cell, so papermill can override it too.
    """
    return os.environ.get("RLCOURSE_FAST", "0").strip().lower() in {"1", "true", "yes"}


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python's, numpy's and torch's global generators; return a fresh numpy Generator.

    Call it in the first code cell of a notebook. Code that needs randomness should still
    take a ``seed`` or a ``Generator`` argument rather than lean on global state.
    """
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
        raise TypeError(f"seed must be an int, got {type(seed).__name__} {seed!r}")
    random.seed(int(seed))
    np.random.seed(int(seed) % 2**32)
    try:
        import torch
    except ImportError:  # torch is optional for the tabular labs
        pass
    else:
        torch.manual_seed(int(seed))
    return np.random.default_rng(int(seed))


@dataclass
class Trajectory:
    """One episode, as ``rollout`` records it.

    With ``T`` the number of steps taken:

    Attributes:
        obs: ``(T + 1, *obs_shape)``. ``obs[t]`` is the observation the policy saw before
            ``actions[t]``; ``obs[T]`` is the observation after the last step.
        actions: ``(T, *action_shape)``. ``actions[t]`` was taken in ``obs[t]``.
        rewards: ``(T,)`` float. ``rewards[t]`` came with the step that took ``actions[t]``.
        terminated: ``(T,)`` bool. ``terminated[t]`` is ``True`` when step ``t`` reached a
            terminal state. At most the last entry is ``True``.
        truncated: ``(T,)`` bool. ``truncated[t]`` is ``True`` when the episode was cut off
            after step ``t`` by a time limit (the env's or ``max_steps``) without
            terminating. At most the last entry is ``True``, never together with
            ``terminated``.
        total_reward: ``sum(rewards)``, the undiscounted return ``R(tau)``.
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    total_reward: float

    def __len__(self) -> int:
        return int(np.shape(self.rewards)[0])

    @property
    def length(self) -> int:
        """Number of steps ``T``."""
        return len(self)


@dataclass
class Batch(Portable):
    """Steps from several episodes, one after another, as policy-gradient methods collect them.

    With ``T`` the number of steps in the batch, every field is indexed by step ``t``. An
    episode ends at step ``t`` when ``terminated[t]`` or ``truncated[t]`` is ``True``, and the
    next step (if any) starts a new episode. The last step of a batch always ends an episode:
    a batch cut short in the middle of an episode marks that step ``truncated``, because the
    episode did not reach a terminal state.

    Attributes:
        obs: ``(T, *obs_shape)``; integer states for a tabular MDP.
        actions: ``(T, *action_shape)``; ``actions[t]`` was taken in ``obs[t]``.
        rewards: ``(T,)`` float.
        terminated: ``(T,)`` bool, ``True`` where step ``t`` entered a terminal state.
        truncated: ``(T,)`` bool, ``True`` where the episode was cut off after step ``t``.
        next_obs: ``(T, *obs_shape)``, the observation step ``t`` returned, before any reset:
            at an episode's last step it is that episode's final observation.
        timesteps: ``(T,)`` int, the step's index within its episode (0 at each start).
        episode_returns: ``(n,)`` the undiscounted return of each episode that ended by itself
            (terminated, or truncated by the env's time limit), in order. An episode the
            batch cut short is not in it.
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    next_obs: np.ndarray
    timesteps: np.ndarray
    episode_returns: np.ndarray

    def __len__(self) -> int:
        return int(np.shape(self.rewards)[0])

    def portable_args(self) -> dict:
        """Rebuilds the same batch on the other side of the grader's bridge."""
        return {name: getattr(self, name) for name in (
            "obs", "actions", "rewards", "terminated", "truncated", "next_obs", "timesteps",
            "episode_returns")}

    @property
    def ends(self) -> np.ndarray:
        """``(T,)`` bool: ``terminated | truncated``, where each episode in the batch ends."""
        return np.asarray(self.terminated, dtype=bool) | np.asarray(self.truncated, dtype=bool)

    @property
    def n_episodes(self) -> int:
        """How many episodes (whole or cut short) the batch holds."""
        return int(self.ends.sum())


def _one_task(fn, kwargs: dict):
    import time

    import torch

    torch.set_num_threads(1)
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    result = fn(**kwargs)
    return result, time.perf_counter() - start_wall, time.process_time() - start_cpu


def run_many(fn, tasks: list[dict], workers: int | None = None, desc: str = "runs") -> list:
    """``fn(**task)`` for every task, in ``workers`` processes at once; the answers in order.

    Each run gets a process of its own with one torch thread, so runs on different cores do
    not slow each other, and a run's answer is what it would be alone: seeded runs give the
    same numbers whatever ``workers`` is. ``fn`` must be importable by name (a function of a
    module, such as lab 04's ``ppo``), since the workers start fresh ("spawn", the default on
    macOS and Windows, used everywhere here so that a notebook behaves the same on each).

    Args:
        fn: the function to run.
        tasks: keyword arguments of each call.
        workers: processes at once; default ``min(len(tasks), os.cpu_count())``. ``1`` runs
            in this process, with no pool.
        desc: the progress bar's label.

    Returns:
        ``[(answer, wall seconds, CPU seconds), ...]``, one per task, in the order of
        ``tasks``.
    """
    from tqdm.auto import tqdm

    tasks = [dict(t) for t in tasks]
    workers = max(1, min(len(tasks), os.cpu_count() or 1) if workers is None else int(workers))
    if workers == 1 or len(tasks) <= 1:
        return [_one_task(fn, t) for t in tqdm(tasks, desc=desc)]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = [pool.submit(_one_task, fn, t) for t in tasks]
        for future in tqdm(futures, desc=desc):
            future.result()
        return [f.result() for f in futures]
