"""The course's plots: learning curves with the x-axis in environment steps, value maps of a
gridworld with the greedy action in each cell (or, for mazes of 10^5 cells, a heatmap with
the greedy path drawn on it), and the helpers the lectures and labs share to
turn per-episode logs into curves (:func:`binned_returns`, :func:`fill_gaps`, :func:`steps_to`)
and to draw a labelled grid of scores (:func:`heatmap`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from rlcourse.mdp import TabularMDP

__all__ = ["ARROWS", "binned_returns", "fill_gaps", "heatmap", "panels", "plot_learning_curve",
           "plot_maze", "plot_values", "steps_to"]


def panels(n: int = 1, width: float = 6.0, height: float = 3.8):
    """A figure with a row of ``n`` axes, each ``width`` x ``height`` inches; the axes come as
    an array even when ``n = 1``."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(width * n, height), constrained_layout=True)
    return fig, np.atleast_1d(axes)


def binned_returns(end_steps, returns, edges) -> np.ndarray:
    """The mean return of the episodes that ended in each bin of environment steps.

    Args:
        end_steps: ``(n_episodes,)`` the environment step at which each episode ended.
        returns: ``(n_episodes,)`` their returns.
        edges: ``(n_bins + 1,)`` increasing bin edges; an episode ending before the first
            inner edge counts in the first bin, one after the last in the last.

    Returns:
        ``(n_bins,)``, NaN for a bin in which no episode ended.
    """
    end_steps, returns = np.asarray(end_steps, float), np.asarray(returns, float)
    if end_steps.shape != returns.shape:
        raise ValueError(f"end_steps and returns must have the same shape, got "
                         f"{end_steps.shape} and {returns.shape}")
    which = np.digitize(end_steps, np.asarray(edges, float)[1:-1])
    counts = np.bincount(which, minlength=len(edges) - 1)
    sums = np.bincount(which, weights=returns, minlength=len(edges) - 1)
    return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def fill_gaps(curve) -> np.ndarray:
    """A binned curve with each empty bin (NaN) given the value of the last bin before it
    that had one; leading empty bins take the first value (0 if there is none)."""
    curve = np.array(curve, dtype=float)
    finite = np.flatnonzero(np.isfinite(curve))
    if finite.size == 0:
        return np.zeros_like(curve)
    last = np.maximum.accumulate(np.where(np.isfinite(curve), np.arange(curve.size), -1))
    return np.where(last >= 0, curve[np.maximum(last, 0)], curve[finite[0]])


def steps_to(end_steps, returns, threshold: float = 475.0, window: int = 10) -> int | None:
    """Sample efficiency: the environment step at the first episode end where the last
    ``window`` returns average at least ``threshold``, or None if that never happens."""
    returns = np.asarray(returns, dtype=float)
    if len(returns) < window:
        return None
    running = np.convolve(returns, np.ones(window) / window, mode="valid")
    hits = np.flatnonzero(running >= threshold)
    return None if hits.size == 0 else int(np.asarray(end_steps)[hits[0] + window - 1])


def heatmap(ax, grid, columns, rows, title: str, *, mark=None, mark_label: str = "",
            xlabel: str = "GAE λ", ylabel: str = "discount γ used in training", fmt: str = ".0f"):
    """``grid[i, j]`` drawn for row ``rows[i]`` and column ``columns[j]``, each cell labelled
    with its value (dark text on bright cells); ``mark = (column, row)`` outlines one cell in
    red, with ``mark_label`` in a legend below."""
    grid = np.asarray(grid, dtype=float)
    image = ax.imshow(grid, cmap="viridis", origin="lower", aspect="auto")
    low, high = np.nanmin(grid), np.nanmax(grid)
    for i in range(len(rows)):
        for j in range(len(columns)):
            bright = grid[i, j] > low + 0.6 * (high - low)
            ax.text(j, i, format(grid[i, j], fmt), ha="center", va="center", fontsize=10,
                    color="black" if bright else "white", fontweight="bold")
    if mark is not None and mark[0] in columns and mark[1] in rows:
        import matplotlib.pyplot as plt

        j, i = list(columns).index(mark[0]), list(rows).index(mark[1])
        ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="red",
                                   linewidth=2.5, label=mark_label or None))
        if mark_label:
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), fontsize=8)
    ax.set_xticks(range(len(columns)), [f"{x:g}" for x in columns])
    ax.set_yticks(range(len(rows)), [f"{x:g}" for x in rows])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(False)
    return image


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


ARROWS = ("\u2190", "\u2193", "\u2192", "\u2191")
TILE_COLOURS = {"H": "#2b3a55", "#": "#7f7f7f", "G": "#f5c542", "P": "#c0392b"}


def plot_values(ax, mdp: TabularMDP, v: np.ndarray, pi: np.ndarray, desc, title: str = ""):
    """Draw ``v`` as a heatmap on the grid ``desc`` with the action of ``pi`` as an arrow.

    Args:
        ax: a matplotlib Axes.
        mdp: the MDP (for its terminal states).
        v: ``(n_states,)`` state values.
        pi: ``(n_states, n_actions)`` policy; the arrow shows its most likely action.
        desc: ``(n_rows, n_cols)`` letters of the map (``env.unwrapped.desc`` for FrozenLake).
        title: the title; say what to see.

    Returns:
        The image, for a colorbar.
    """
    from matplotlib.patches import Rectangle

    desc = np.asarray(desc).astype(str)
    n_rows, n_cols = desc.shape
    grid = np.asarray(v, dtype=np.float64).reshape(n_rows, n_cols)
    shown = np.ma.masked_array(grid, mask=mdp.terminal.reshape(n_rows, n_cols))
    image = ax.imshow(shown, cmap="viridis")
    small = n_rows * n_cols > 30
    for row in range(n_rows):
        for col in range(n_cols):
            s = row * n_cols + col
            letter = desc[row, col]
            if mdp.terminal[s]:
                ax.add_patch(Rectangle((col - 0.5, row - 0.5), 1, 1,
                                       color=TILE_COLOURS.get(letter, "#444444")))
                ax.text(col, row, letter, ha="center", va="center", fontsize=9 if small else 12,
                        color="black" if letter == "G" else "white", fontweight="bold")
                continue
            light = grid[row, col] < shown.min() + 0.6 * (shown.max() - shown.min())
            colour = "white" if light else "black"
            ax.text(col, row - (0.0 if small else 0.18), ARROWS[int(np.argmax(pi[s]))],
                    ha="center", va="center", fontsize=11 if small else 16, color=colour)
            if not small:
                ax.text(col, row + 0.28, f"{grid[row, col]:.2f}", ha="center", va="center",
                        fontsize=8, color=colour)
    ax.set_xticks(range(n_cols))
    ax.set_yticks(range(n_rows))
    ax.set_xlabel("column")
    ax.set_ylabel("row")
    ax.set_title(title)
    return image


def plot_maze(ax, layout, values, path=None, title: str = "", label: str = "value",
              cmap: str = "magma"):
    """A large gridworld's values as one image: walls black, ``values`` in colour, and a path
    (a list of ``(row, col)``, e.g. from :func:`rlcourse.mdp.gridworld_path`) drawn on top.

    Args:
        ax: a matplotlib Axes.
        layout: ``(n_rows, n_cols)`` letters (``#`` walls), as for
            :meth:`rlcourse.mdp.SparseMDP.gridworld`.
        values: ``(n_rows * n_cols,)`` one number per cell; walls are not drawn.
        path: cells to join with a line, or None.
        title: the title; say what to see.
        label: the colour bar's label.
        cmap: a matplotlib colour map's name.

    Returns:
        The image, whose colour bar is already drawn.
    """
    layout = np.asarray(layout).astype(str)
    grid = np.asarray(values, dtype=np.float64).reshape(layout.shape)
    shown = np.ma.masked_array(grid, mask=layout == "#")
    colours = __import__("matplotlib").colormaps[cmap].copy()
    colours.set_bad("black")
    image = ax.imshow(shown, cmap=colours, interpolation="nearest")
    if path is not None and len(path):
        rows, cols = np.asarray(path).T
        ax.plot(cols, rows, color="#00e5ff", linewidth=1.2, label="greedy path")
        ax.plot(cols[:1], rows[:1], "o", color="#00e5ff", markersize=5)
        ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.grid(False)
    if title:
        ax.set_title(title)
    ax.figure.colorbar(image, ax=ax, shrink=0.8, label=label)
    return image
