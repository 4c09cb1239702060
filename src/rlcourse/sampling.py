"""The trajectory record, seeding, and the fast-mode switch that tests and grading use.

The episodic setting (lecture 01, S 18:21): an episode starts from ``s_0 ~ mu`` and runs until
it reaches a terminal state (``terminated``) or is cut off by a time limit (``truncated``).
The two are different facts about the world, and later labs treat them differently: a
value estimate bootstraps through a truncation, never through a termination.
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass

import numpy as np

__all__ = ["Trajectory", "fast_mode", "seed_everything"]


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
