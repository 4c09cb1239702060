"""Learning curves with the x-axis in environment steps, as the course's plots all use."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["plot_learning_curve"]


def plot_learning_curve(
    steps: Sequence[float] | np.ndarray,
    returns: Sequence[float] | np.ndarray,
    *,
    ax=None,
    label: str | None = None,
    target: float | None = None,
    title: str = "Learning curve",
    ylabel: str = "mean episode return",
):
    """Plot return against environment steps; several runs give a mean with a ±1 std band.

    Args:
        steps: ``(n_points,)`` cumulative environment steps at each point.
        returns: ``(n_points,)`` for one run, or ``(n_runs, n_points)`` for several seeds
            measured at the same steps.
        ax: a matplotlib Axes to draw on; a new figure is made if omitted.
        label: legend label for this curve.
        target: draw a dashed horizontal line at this return (for example 475 on CartPole).
        title: the title; say what the reader should see.
        ylabel: the y-axis label, with units.

    Returns:
        The Axes drawn on.

    Raises:
        ValueError: if ``steps`` and ``returns`` disagree in length.
    """
    import matplotlib.pyplot as plt

    steps = np.asarray(steps, dtype=float)
    returns = np.asarray(returns, dtype=float)
    if steps.ndim != 1:
        raise ValueError(f"steps must be 1-D (n_points,), got shape {steps.shape}")
    if returns.ndim == 1:
        returns = returns[None]
    if returns.ndim != 2 or returns.shape[1] != steps.shape[0]:
        raise ValueError(
            f"returns must have shape ({steps.shape[0]},) or (n_runs, {steps.shape[0]}) "
            f"to match steps, got {returns.shape}"
        )
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.5))
    mean = returns.mean(axis=0)
    (line,) = ax.plot(steps, mean, label=label)
    if returns.shape[0] > 1:
        std = returns.std(axis=0)
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    if target is not None:
        ax.axhline(target, color="gray", linestyle="--", linewidth=1, label=f"target {target:g}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if label is not None or target is not None:
        ax.legend()
    return ax
