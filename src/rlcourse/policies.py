"""Policies that belong to no lab.

The policy classes the labs build on (:class:`Categorical`, :class:`DiagGaussian`,
:class:`CategoricalPolicy`, :class:`GaussianPolicy`, :class:`LinearPolicy` and :func:`mlp`) are
lab 01's: they are written in its solution notebook and exported to
``rlcourse.reference.lab01_mdps``, which later labs, lectures and benchmarks import. This
module depends on no generated code.

* :class:`RandomPolicy`: uniform over any gymnasium space, seeded.
"""

from __future__ import annotations

__all__ = ["RandomPolicy"]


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
