"""Value iteration: the course's vectorized reference against a Python loop and pymdptoolbox.

Run from the repository root::

    .venv/bin/python benchmarks/value_iteration.py            # the full run
    .venv/bin/python benchmarks/value_iteration.py --quick    # fewer repeats

It measures, in one process and one run:

1. ``rlcourse.reference.lab05_bellman.value_iteration`` on FrozenLake 8x8 (slippery,
   gamma = 0.99) to tolerance 1e-10: wall time per solve (median and best of many repeats);
2. a straightforward Python implementation of the same algorithm, with the same stopping
   rule, that loops over states, actions and the transition lists of ``env.unwrapped.P``;
3. pymdptoolbox (``pip install pymdptoolbox``), an independent solver, on seeded random MDPs
   and on FrozenLake 8x8: its value iteration for the speed ratio, its policy iteration for
   the exact values and policy to compare with.

Timings are wall-clock and depend on the machine and its load. On a shared machine the median
swings with whatever else runs; the best of many repeats (what ``timeit`` reports) is the
stable estimate of the cost itself, so the ratios use best times, and medians are printed
beside them. Results are recorded in ``benchmarks/value_iteration.md``.
"""

from __future__ import annotations

import os

# Small matrices: one BLAS thread is fastest, and on a shared machine extra threads only wait.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from rlcourse.mdp import TabularMDP, one_hot  # noqa: E402
from rlcourse.reference.lab05_bellman import (  # noqa: E402
    evaluate_exact,
    greedy,
    value_iteration,
)

TOL = 1e-10
GAMMA = 0.99


def loop_value_iteration(model: dict, n_states: int, n_actions: int, gamma: float, tol: float,
                         max_iterations: int = 100_000) -> tuple[list[list[float]], int]:
    """Value iteration on Q written with Python loops over gymnasium's transition lists.

    ``model[s][a]`` is a list of ``(probability, next_state, reward, terminated)``; a terminated
    transition adds no future value. Stops after the first backup whose largest change is
    below ``tol``, like the reference. Returns ``(q, n_backups)``.
    """
    q = [[0.0] * n_actions for _ in range(n_states)]
    for n in range(1, max_iterations + 1):
        v = [max(row) for row in q]
        q_next = [[0.0] * n_actions for _ in range(n_states)]
        change = 0.0
        for s in range(n_states):
            for a in range(n_actions):
                total = 0.0
                for prob, next_state, reward, terminated in model[s][a]:
                    total += prob * (reward + (0.0 if terminated else gamma * v[next_state]))
                q_next[s][a] = total
                change = max(change, abs(total - q[s][a]))
        q = q_next
        if change < tol:
            return q, n
    return q, max_iterations


def timed(fn, repeats: int) -> tuple[float, float, object]:
    """Median and best wall time of ``repeats`` calls (seconds), and the last result."""
    times = []
    result = None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), float(np.min(times)), result


def to_toolbox(mdp: TabularMDP) -> tuple[np.ndarray, np.ndarray]:
    """The arrays pymdptoolbox takes: transitions ``(A, S, S)`` and expected rewards ``(S, A)``."""
    return np.ascontiguousarray(np.transpose(mdp.P, (1, 0, 2))), mdp.expected_reward()


def toolbox_row(name: str, mdp: TabularMDP, repeats: int) -> dict:
    """Solve ``mdp`` with the reference and with pymdptoolbox; compare values, policies, time.

    pymdptoolbox's value iteration stops on the span of ``V_{n+1} - V_n`` (a test for an
    epsilon-optimal *policy*), ours on the max norm of the change in Q (a test for accurate
    *values*), so the two stop after very different numbers of backups. The speed-up is
    therefore measured at equal work: pymdptoolbox is made to run exactly as many backups as
    ours needed. Its own stopping rule is reported beside it.
    """
    import mdptoolbox.mdp as toolbox

    P, R = to_toolbox(mdp)
    ours_median, ours_best, (q, history) = timed(lambda: value_iteration(mdp, tol=TOL), repeats)
    n_backups = len(history)

    def toolbox_vi(n_iterations=None):
        # epsilon sets its stopping threshold epsilon (1 - gamma) / gamma; this one equals TOL.
        solver = toolbox.ValueIteration(P, R, mdp.gamma, epsilon=TOL * mdp.gamma / (1 - mdp.gamma))
        if n_iterations is not None:  # equal work: no early stop, exactly n_iterations backups
            solver.thresh, solver.max_iter = -1.0, n_iterations
        solver.run()
        return solver

    theirs_median, theirs_best, forced = timed(lambda: toolbox_vi(n_backups), repeats)
    _, own_best, own = timed(toolbox_vi, repeats)
    exact = toolbox.PolicyIteration(P, R, mdp.gamma, eval_type="matrix")
    exact.run()
    ours_policy = greedy(q).argmax(axis=1)
    their_policy = np.asarray(exact.policy)
    # Where actions tie exactly, either is optimal: compare the policies' exact values too.
    v_theirs = evaluate_exact(mdp, one_hot(their_policy, mdp.n_actions)).max(axis=1)
    v_ours = evaluate_exact(mdp, one_hot(ours_policy, mdp.n_actions)).max(axis=1)
    return {
        "name": name,
        "gamma": mdp.gamma,
        "backups": n_backups,
        "ours_ms": 1e3 * ours_best,
        "theirs_ms": 1e3 * theirs_best,
        "ratio": theirs_best / ours_best,
        "ratio_median": theirs_median / ours_median,
        "same_iterates": float(np.abs(q.max(axis=1) - np.asarray(forced.V)).max()),
        "own_iterations": own.iter,
        "own_ms": 1e3 * own_best,
        "value_error": float(np.abs(q.max(axis=1) - np.asarray(exact.V)).max()),
        "same_policy": bool(np.array_equal(ours_policy, their_policy)),
        "same_policy_values": bool(np.allclose(v_ours, v_theirs, atol=1e-9)),
    }


def main() -> None:
    """Run the three measurements and print their tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    args = parser.parse_args()
    repeats = 20 if args.quick else 200

    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
          f"{os.cpu_count()} CPUs, OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}")

    env = gym.make("FrozenLake-v1", map_name="8x8")
    mdp = TabularMDP.from_gym(env, gamma=GAMMA)
    model = env.unwrapped.P
    env.close()

    # 1. The reference on FrozenLake 8x8.
    ours_median, ours_best, (q, history) = timed(lambda: value_iteration(mdp, tol=TOL), repeats)
    # 2. The Python loop, same algorithm, same stopping rule.
    loop_repeats = 3 if args.quick else 10
    loop_median, loop_best, (q_loop, n_loop) = timed(
        lambda: loop_value_iteration(model, mdp.n_states, mdp.n_actions, GAMMA, TOL), loop_repeats)
    q_loop = np.array(q_loop)

    print()
    print(f"FrozenLake 8x8 (slippery), gamma = {GAMMA}, tol = {TOL:g}")
    print("| implementation | backups | best time | median time | slower than the reference |")
    print("|---|---:|---:|---:|---:|")
    print(f"| reference (numpy, vectorized) | {len(history)} | {1e3 * ours_best:.2f} ms | "
          f"{1e3 * ours_median:.2f} ms | 1x |")
    print(f"| Python loops over env.P | {n_loop} | {1e3 * loop_best:.1f} ms | "
          f"{1e3 * loop_median:.1f} ms | {loop_best / ours_best:.0f}x (medians: "
          f"{loop_median / ours_median:.0f}x) |")
    print(f"max |Q_loop - Q_reference| = {np.abs(q_loop - q).max():.2e}; same greedy policy: "
          f"{np.array_equal(greedy(q_loop), greedy(q))}")

    # 3. pymdptoolbox on seeded random MDPs and on the lake.
    cases = [(f"random S={s} A={a} seed={seed}", TabularMDP.random(s, a, gamma=g, seed=seed))
             for s, a, g, seed in [(20, 4, 0.9, 0), (50, 5, 0.95, 1), (100, 10, 0.95, 2),
                                   (200, 8, 0.99, 3), (300, 10, 0.9, 4)]]
    cases.append(("FrozenLake 8x8", mdp))
    toolbox_repeats = 3 if args.quick else 10
    rows = [toolbox_row(name, case, toolbox_repeats) for name, case in cases]
    print()
    print(f"against pymdptoolbox, tol = {TOL:g}: best times at equal work (its value iteration "
          "run for as many backups as ours), values and policy against its exact policy iteration")
    print("| MDP | gamma | backups | ours | pymdptoolbox | speed-up (medians) | max gap between "
          "the two V_n | max error vs its PI | same policy | its own stopping rule |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|---|")
    for row in rows:
        same = "yes" if row["same_policy"] else \
            ("equal values (ties)" if row["same_policy_values"] else "NO")
        print(f"| {row['name']} | {row['gamma']:g} | {row['backups']} | {row['ours_ms']:.2f} ms | "
              f"{row['theirs_ms']:.2f} ms | {row['ratio']:.1f}x ({row['ratio_median']:.1f}x) | "
              f"{row['same_iterates']:.1e} | "
              f"{row['value_error']:.1e} | {same} | {row['own_iterations']} iterations, "
              f"{row['own_ms']:.2f} ms |")


if __name__ == "__main__":
    main()
