"""Parameterized policies, for labs, lectures and benchmarks.

The classes are exported from lab 01's solution notebook (``rlcourse.reference.lab01_mdps``),
their one source; this module is where later labs import them from.

* :class:`Categorical`, :class:`DiagGaussian`: the action distributions (lecture 01, S 21:56).
* :class:`CategoricalPolicy`: ``obs -> logits -> Categorical``, for ``Discrete`` actions.
* :class:`GaussianPolicy`: ``obs -> mean``, with a learned state-independent ``log_std``.
* :class:`LinearPolicy`: ``a = [obs . w + b > 0]``, the deterministic policy CEM searches over.
* :func:`mlp`: the fully connected network the policies use.
* :class:`RandomPolicy`: uniform over any gymnasium space, seeded.
"""

from __future__ import annotations

from rlcourse.reference.lab01_mdps import (
    Categorical,
    CategoricalPolicy,
    DiagGaussian,
    GaussianPolicy,
    LinearPolicy,
    mlp,
)

__all__ = [
    "Categorical",
    "CategoricalPolicy",
    "DiagGaussian",
    "GaussianPolicy",
    "LinearPolicy",
    "RandomPolicy",
    "mlp",
]


class RandomPolicy:
    """Uniformly random actions from a gymnasium space, reproducible under ``seed``.

    Args:
        action_space: the env's ``action_space`` (any gymnasium space).
        seed: seeds a copy of the space's generator, so the env's own is left alone.
    """

    def __init__(self, action_space, seed: int = 0):
        import copy

        import gymnasium as gym

        if not isinstance(action_space, gym.spaces.Space):
            raise TypeError(
                f"action_space must be a gymnasium space, got {type(action_space).__name__}"
            )
        self.space = copy.deepcopy(action_space)
        self.space.seed(seed)

    def __call__(self, obs):
        """A random action from the action space, whatever ``obs`` is."""
        return self.space.sample()
