"""Value iteration: the course's dense and sparse solvers against a Python loop and pymdptoolbox.

Run from the repository root::

    .venv/bin/python benchmarks/value_iteration.py            # the full run, about 3 minutes
    .venv/bin/python benchmarks/value_iteration.py --quick    # small mazes, 5 repetitions

It prints, in one process, three tables (recorded in ``benchmarks/value_iteration.md``):

1. **FrozenLake 8x8** (slippery, gamma = 0.99, tol = 1e-10): lab 05's reference
   (``rlcourse.reference.lab05_bellman.value_iteration``, dense numpy), the library's sparse
   solver (``rlcourse.mdp.SparseMDP.value_iteration``), a straightforward Python loop over
   ``env.unwrapped.P``, and pymdptoolbox 4.0b3's ``ValueIteration`` made to run the same
   number of backups. Time per solve and the ratio to the reference.
2. **Agreement with pymdptoolbox** on seeded random MDPs and FrozenLake 8x8: our values
   against its exact policy iteration, the same greedy policy, the speed ratio at equal work.
3. **Scaling** on random mazes of about 10^3, 3 10^3, 10^4, 10^5 and 10^6 states (4 actions,
   slip 0.2): dense against sparse against pymdptoolbox given sparse matrices (and the Python
   loop up to 10^4 states), at equal work (a fixed number of backups), with time per backup and
   the peak memory of one solve. Dense arrays above 2 GB are not built; the table says what
   they would need.

And a figure of time per backup against the number of states (``--plot``).

How it times (``benchmarks/timing.py``): one BLAS thread; every repetition runs each
program once, in an order that rotates between repetitions; a ratio is taken within each
repetition, and the tables give the median and the minimum of those ratios, in CPU time
(``time.process_time``) with wall time beside it. Peak memory is ``tracemalloc``'s peak
during one untimed solve, after the model is built (numpy and scipy report their arrays to
it). pymdptoolbox's solver objects are built once, outside the timing; each timed call resets
its value vector and runs its backups. Its constructor is not timed because at gamma < 1 it
runs ``_boundIter``, a Python loop over states that slices a column of every action's matrix
(hours on a sparse 10^5-state maze): the sparse solvers are built with discount 1, which
skips it, and given the real discount before running. Its input check is skipped too, for
sparse input only: it broadcasts an (S, 1) matrix of row sums against an (S,) vector into an
S x S array (75 GB at 10^5 states) and fails; SparseMDP has already checked every row.
"""

from __future__ import annotations

import os

# One BLAS thread: CPU time is then the work done, and on a shared machine extra threads wait.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import statistics  # noqa: E402
import tracemalloc  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
from timing import interleave, load, machine_line, per_call, ratio_text, ratios  # noqa: E402

from rlcourse.mdp import SparseMDP, TabularMDP, maze_layout, one_hot  # noqa: E402
from rlcourse.reference.lab05_bellman import (  # noqa: E402
    evaluate_exact,
    greedy,
    value_iteration,
)

TOL = 1e-10
GAMMA = 0.99
DENSE_LIMIT_BYTES = 2e9  # dense P and R above this are not built; the table says what they need
LOOP_LIMIT_STATES = 20_000  # the Python loop takes seconds per solve beyond this
HERE = Path(__file__).resolve().parent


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


def toolbox_solver(mdp: SparseMDP | TabularMDP, n_backups: int, sparse_input: bool):
    """Return pymdptoolbox's ValueIteration on ``mdp``, set to run exactly ``n_backups`` backups;
    call the returned function to run them once more from ``V = 0``."""
    import mdptoolbox.mdp as toolbox

    S, A = mdp.n_states, mdp.n_actions
    # Its matrices are P[a][s, s']. Terminal states absorb with zero reward in our models, so
    # their values stay 0 and its iterates equal ours without masking anything.
    if sparse_input:
        thin = mdp if isinstance(mdp, SparseMDP) else SparseMDP.from_tabular(mdp)
        P = [scipy.sparse.csr_matrix(thin.P[np.arange(S) * A + a]) for a in range(A)]
    else:
        P = np.ascontiguousarray(np.transpose(mdp.P, (1, 0, 2)))
    import mdptoolbox.util

    check = mdptoolbox.util.check
    if sparse_input:  # its input check broadcasts an (S, 1) matrix against (S,): S x S floats
        mdptoolbox.util.check = lambda *_: None  # (75 GB at 10^5 states); SparseMDP checked P
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its notes on discount = 1 and sparse comparisons
            solver = toolbox.ValueIteration(P, mdp.expected_reward(), 1.0, epsilon=TOL)
    finally:
        mdptoolbox.util.check = check
    solver.discount = mdp.gamma

    def run():
        solver.V, solver.iter = np.zeros(S), 0
        solver.thresh, solver.max_iter = -1.0, n_backups
        solver.run()
        return np.asarray(solver.V)

    return run


def transition_lists(mdp: SparseMDP) -> dict:
    """``mdp`` as gymnasium's ``env.unwrapped.P``: ``{s: {a: [(prob, s', r(s, a), done)]}}``,
    for the Python loop (each outcome carries the pair's expected reward)."""
    P, A = mdp.P, mdp.n_actions
    model = {s: {} for s in range(mdp.n_states)}
    for row in range(P.shape[0]):
        s, a = divmod(row, A)
        lo, hi = P.indptr[row], P.indptr[row + 1]
        model[s][a] = [(float(p), int(s2), float(mdp.reward[s, a]), bool(mdp.terminal[s2]))
                       for p, s2 in zip(P.data[lo:hi], P.indices[lo:hi], strict=True)]
    return model


def peak_bytes(fn) -> int:
    """The peak that tracemalloc sees while ``fn`` runs once, above what was allocated before."""
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def fmt_bytes(n: float) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n:.0f} B"


def frozen_lake_table(repeats: int) -> None:
    env = gym.make("FrozenLake-v1", map_name="8x8")
    dense, thin = TabularMDP.from_gym(env, GAMMA), SparseMDP.from_gym(env, GAMMA)
    model = env.unwrapped.P
    env.close()
    q_ref, history = value_iteration(dense, tol=TOL)
    n = len(history)
    programs = {
        "reference": lambda: value_iteration(dense, tol=TOL),
        "sparse": lambda: thin.value_iteration(tol=TOL),
        "loop": lambda: loop_value_iteration(model, dense.n_states, dense.n_actions, GAMMA, TOL),
        "toolbox": toolbox_solver(dense, n, sparse_input=False),
    }
    t = interleave(programs, repeats)
    q_loop = np.array(t["loop"].result[0])
    q_sparse, history_sparse = t["sparse"].result
    v_toolbox = t["toolbox"].result
    print(f"\n## FrozenLake 8x8 (slippery), gamma = {GAMMA}, tol = {TOL:g}: {repeats} interleaved "
          f"repetitions ({load()})\n")
    print("| implementation | backups | CPU time per solve (wall) | slower than the reference: "
          "median of per-repetition CPU ratios (min); wall |")
    print("|---|---:|---:|---:|")
    rows = [("reference: lab 05, dense numpy", "reference", n),
            ("library: SparseMDP.value_iteration", "sparse", len(history_sparse)),
            ("Python loops over env.unwrapped.P", "loop", t["loop"].result[1]),
            ("pymdptoolbox ValueIteration, same backups", "toolbox", n)]
    for label, key, backups in rows:
        ratio = "1x" if key == "reference" else ratio_text(t[key], t["reference"])
        print(f"| {label} | {backups} | {per_call(t[key])} | {ratio} |")
    print(f"\nagreement with the reference: loop max |dQ| = {np.abs(q_loop - q_ref).max():.1e}, "
          f"sparse max |dQ| = {np.abs(q_sparse - q_ref).max():.1e}, pymdptoolbox max |dV| = "
          f"{np.abs(v_toolbox - q_ref.max(axis=1)).max():.1e}; same greedy policy (loop, sparse): "
          f"{np.array_equal(greedy(q_loop), greedy(q_ref))}, "
          f"{np.array_equal(greedy(q_sparse), greedy(q_ref))}")
    loop_cpu = ratios(t["loop"], t["reference"])
    toolbox_cpu = ratios(t["toolbox"], t["reference"])
    loop_goal = "met" if min(loop_cpu) >= 20 else "NOT met"
    toolbox_goal = "met" if min(toolbox_cpu) > 1 else "NOT met"
    print(f"goals: reference >= 20x faster than the loop: median "
          f"{statistics.median(loop_cpu):.1f}x, min {min(loop_cpu):.1f}x ({loop_goal}); ahead of "
          f"pymdptoolbox: median {statistics.median(toolbox_cpu):.2f}x, min "
          f"{min(toolbox_cpu):.2f}x ({toolbox_goal})")


def agreement_table(repeats: int) -> None:
    import mdptoolbox.mdp as toolbox

    env = gym.make("FrozenLake-v1", map_name="8x8")
    cases = [(f"random S={s} A={a} seed={seed}", TabularMDP.random(s, a, gamma=g, seed=seed))
             for s, a, g, seed in [(20, 4, 0.9, 0), (50, 5, 0.95, 1), (100, 10, 0.95, 2),
                                   (200, 8, 0.99, 3), (300, 10, 0.9, 4)]]
    cases.append(("FrozenLake 8x8", TabularMDP.from_gym(env, GAMMA)))
    env.close()
    print(f"\n## Agreement with pymdptoolbox, tol = {TOL:g}; speed at equal work, {repeats} "
          f"interleaved repetitions ({load()})\n")
    print("| MDP | gamma | backups | ours (lab 05 reference), CPU | pymdptoolbox / ours | max "
          "error vs its policy iteration | error bound gamma tol / (1 - gamma) | same policy | "
          "its own stopping rule stops after |")
    print("|---|---:|---:|---:|---:|---:|---:|---|---:|")
    for name, mdp in cases:
        q, history = value_iteration(mdp, tol=TOL)
        n = len(history)
        t = interleave({"ours": lambda mdp=mdp: value_iteration(mdp, tol=TOL),
                        "toolbox": toolbox_solver(mdp, n, sparse_input=False)}, repeats)
        P = np.ascontiguousarray(np.transpose(mdp.P, (1, 0, 2)))
        exact = toolbox.PolicyIteration(P, mdp.expected_reward(), mdp.gamma, eval_type="matrix")
        exact.run()
        own = toolbox.ValueIteration(P, mdp.expected_reward(), mdp.gamma,
                                     epsilon=TOL * mdp.gamma / (1 - mdp.gamma))
        own.run()
        ours_policy, their_policy = greedy(q).argmax(axis=1), np.asarray(exact.policy)
        if np.array_equal(ours_policy, their_policy):
            same = "yes"
        else:  # where actions tie exactly, either is optimal: compare the policies' values
            v_ours = evaluate_exact(mdp, one_hot(ours_policy, mdp.n_actions)).max(axis=1)
            v_theirs = evaluate_exact(mdp, one_hot(their_policy, mdp.n_actions)).max(axis=1)
            differ = np.flatnonzero(ours_policy != their_policy).tolist()
            same = (f"equal values (ties in states {differ})"
                    if np.allclose(v_ours, v_theirs, atol=1e-9) else f"NO (states {differ})")
        print(f"| {name} | {mdp.gamma:g} | {n} | {per_call(t['ours'])} | "
              f"{ratio_text(t['toolbox'], t['ours'])} | "
              f"{np.abs(q.max(axis=1) - np.asarray(exact.V)).max():.1e} | "
              f"{mdp.gamma * TOL / (1 - mdp.gamma):.1e} | {same} | {own.iter} iterations |")


def scaling_row(target: int, repeats: int, quick: bool = False) -> tuple[int, dict]:
    """Print one row of the scaling table, for a maze of about ``target`` states; return its
    size and the CPU time per backup of each program that ran (``quick``: 20 backups)."""
    rooms = max(1, round((np.sqrt(target) - 1) / 2))
    layout = maze_layout(rooms, rooms, seed=0, loops=0.1)
    thin = SparseMDP.gridworld(layout, gamma=GAMMA)
    S, A = thin.n_states, thin.n_actions
    n = 20 if quick else 200 if S <= 20_000 else (50 if S <= 200_000 else 10)
    dense_bytes = 2 * 8 * S * A * S
    dense = thin.to_tabular(max_entries=S * A * S) if dense_bytes <= DENSE_LIMIT_BYTES else None
    programs = {"sparse": lambda: thin.value_iteration(tol=0.0, max_iterations=n),
                "toolbox": toolbox_solver(thin, n, sparse_input=True)}
    if dense is not None:
        programs["dense"] = lambda: value_iteration(dense, tol=0.0, max_iterations=n)
    if S <= LOOP_LIMIT_STATES:
        model = transition_lists(thin)
        programs["loop"] = lambda: loop_value_iteration(model, S, A, GAMMA, -1.0, n)
    t = interleave(programs, repeats, min_seconds=0.2)
    peaks = {key: peak_bytes(fn) for key, fn in programs.items() if key != "loop"}
    toolbox_bytes = thin.P.nnz * 12 + (S * A + A) * 8  # its A CSR matrices and R
    v_sparse = t["sparse"].result[0].max(axis=1)
    gap_toolbox = np.abs(v_sparse - t["toolbox"].result).max()
    cpu = {key: statistics.median(t[key].cpu) / n for key in t}
    if dense is not None:
        gap_dense = f"{np.abs(t['dense'].result[0] - t['sparse'].result[0]).max():.0e}"
        dense_cost = f"{1e6 * cpu['dense']:.0f} us"
        dense_ratio = ratio_text(t["dense"], t["sparse"])
        dense_peak = fmt_bytes(peaks["dense"])
    else:
        gap_dense, dense_cost, dense_ratio = "-", "not run", "-"
        dense_peak = f"needs more than {fmt_bytes(dense_bytes)}"
    if "loop" in t:
        loop_cost = f"{1e6 * cpu['loop']:.0f} us"
        loop_ratio = ratio_text(t["loop"], t["sparse"])
        gap_loop = f"{np.abs(np.max(t['loop'].result[0], axis=1) - v_sparse).max():.0e}"
    else:
        loop_cost, loop_ratio, gap_loop = "not run", "-", "-"
    print(f"| {S:,} | {thin.P.nnz:,} | {fmt_bytes(dense_bytes)} / {fmt_bytes(thin.nbytes)} / "
          f"{fmt_bytes(toolbox_bytes)} | {n} | {dense_cost} / {1e6 * cpu['sparse']:.0f} us / "
          f"{1e6 * cpu['toolbox']:.0f} us / {loop_cost} | {dense_ratio} | "
          f"{ratio_text(t['toolbox'], t['sparse'])} | {loop_ratio} | {dense_peak} / "
          f"{fmt_bytes(peaks['sparse'])} / {fmt_bytes(peaks['toolbox'])} | {gap_dense}, "
          f"{gap_toolbox:.0e}, {gap_loop} |", flush=True)
    return S, cpu


def scaling_table(sizes: list[int], repeats: int, plot: Path | None, quick: bool = False) -> None:
    print(f"\n## Scaling: random mazes, 4 actions, slip 0.2, gamma = {GAMMA}; equal work per "
          f"solve; {repeats} interleaved repetitions\n")
    print("| states | non-zeros of P | model: dense P and R / sparse / pymdptoolbox | backups "
          "per solve | CPU per backup: dense / sparse / pymdptoolbox sparse / Python loop | "
          "dense / sparse (median of CPU ratios, min) | pymdptoolbox / sparse | loop / sparse | "
          "peak memory of a solve: dense / sparse / pymdptoolbox | max gap of V_n, sparse vs "
          "dense, vs pymdptoolbox, vs loop |")
    print("|---:|---:|---|---:|---|---|---|---|---|---|")
    figure = {"states": [], "dense": [], "sparse": [], "toolbox": [], "loop": []}
    for target in sizes:
        states, cpu = scaling_row(target, repeats, quick)
        figure["states"].append(states)
        for key in ("dense", "sparse", "toolbox", "loop"):
            figure[key].append(cpu.get(key, np.nan))
    if plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        for key, label, style in (("dense", "dense numpy (lab 05 reference)", "o-"),
                                  ("sparse", "sparse CSR (rlcourse.mdp.SparseMDP)", "s-"),
                                  ("toolbox", "pymdptoolbox, sparse matrices", "^--"),
                                  ("loop", "Python loop over transition lists", "v:")):
            ax.loglog(figure["states"], 1e3 * np.array(figure[key]), style, label=label)
        ax.set_xlabel("states S (random mazes, 4 actions)")
        ax.set_ylabel("CPU time per backup (ms)")
        ax.set_title("Value iteration: one backup's cost against the number of states")
        ax.grid(alpha=0.3, which="both")
        ax.legend()
        fig.tight_layout()
        fig.savefig(plot, dpi=110)
        shown = plot.relative_to(HERE.parent) if plot.is_relative_to(HERE.parent) else plot
        print(f"\nfigure: {shown}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="mazes of 10^3 and 3 10^3 states, 20 backups, 5 repetitions: the "
                             "CI smoke run")
    parser.add_argument("--repeats", type=int, default=None,
                        help="repetitions (default 9; 5 with --quick)")
    parser.add_argument("--plot", type=Path, default=HERE / "value_iteration_scaling.png",
                        help="where the figure goes")
    args = parser.parse_args()
    repeats = args.repeats or (5 if args.quick else 9)
    if repeats < 5:
        parser.error("at least 5 repetitions: a median of fewer ratios says little")
    sizes = [1_000, 3_000] if args.quick else [1_000, 3_000, 10_000, 100_000, 1_000_000]
    import mdptoolbox

    print(machine_line(f"numpy {np.__version__}", f"scipy {scipy.__version__}",
                       f"pymdptoolbox {getattr(mdptoolbox, '__version__', '4.0b3')}"))
    frozen_lake_table(repeats)
    agreement_table(repeats)
    scaling_table(sizes, repeats, args.plot, args.quick)


if __name__ == "__main__":
    main()
