"""Where the return thresholds of lab 03's VPG checks come from, re-runnable.

The visible check trains on CartPole-v1 for 20,000 steps (threshold 60 on the mean return of
the last two batches), the hidden one on InvertedPendulum-v5 for 16,000 (threshold 18). This
prints, seed by seed, what the reference ends at in each run, and, with ``--mutant``, what a
catalogued mistake ends at, so that the numbers quoted in the checks' comments and in
``tests/mutants/lab03.py`` can be checked::

    python -m tests.calibrate --seeds 0-19
    python -m tests.calibrate --run hidden --seeds 0-11 --mutant "swaps the policy's"

Not a test (pytest collects ``test_*.py`` only); ``tests/test_checks_lab03.py`` runs it once
on a short budget so that it cannot rot.
"""

from __future__ import annotations

import argparse
import os
import statistics

os.environ.setdefault("OMP_NUM_THREADS", "1")

RUNS = {"visible": ("CartPole-v1", 20_000, 60.0), "hidden": ("InvertedPendulum-v5", 16_000, 18.0)}
LAB = "lab03_policy_gradients"


def seeds_of(text: str) -> list[int]:
    """``"0-19"`` or ``"0,3,5"`` as a list of seeds."""
    if "-" in text:
        low, high = (int(x) for x in text.split("-", 1))
        return list(range(low, high + 1))
    return [int(x) for x in text.split(",")]


def final_return(vpg, env_id: str, total_steps: int, seed: int) -> tuple[float, float]:
    """(first batch's, last two batches') mean return of ``vpg`` as the check runs it."""
    import gymnasium as gym
    import numpy as np

    env = gym.make(env_id)
    try:
        result = vpg(env, total_steps, steps_per_batch=2000, seed=seed, progress=False)
    finally:
        env.close()
    returns = np.asarray(result.history["mean_return"], dtype=np.float64)
    return float(returns[0]), float(np.nanmean(returns[-2:]))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", choices=sorted(RUNS), default="hidden")
    parser.add_argument("--seeds", default="0-19", help="'0-19' or '0,3,5'")
    parser.add_argument("--steps", type=int, help="a shorter budget (for a smoke test)")
    parser.add_argument("--mutant", help="the start of a lab 03 mutant's name")
    args = parser.parse_args(argv)

    import torch

    from rlcourse.reference.lab03_policy_gradients import vpg
    from tests.conftest import mutant_namespace, mutants_of

    torch.set_num_threads(1)
    env_id, total_steps, threshold = RUNS[args.run]
    total_steps = args.steps or total_steps
    programs = {"reference": vpg}
    if args.mutant:
        matches = [m for m in mutants_of(LAB) if m.name.startswith(args.mutant)]
        if len(matches) != 1:
            parser.error(f"--mutant {args.mutant!r} matches {len(matches)} mutants of {LAB}")
        programs[matches[0].name] = mutant_namespace(LAB, matches[0])["vpg"]
    print(f"{env_id}, {total_steps} steps in batches of 2000; the check's threshold is "
          f"{threshold:g} on the mean return of the last two batches\n")
    print("| seed | " + " | ".join(f"{name}: first, final" for name in programs) + " |")
    print("|---|" + "---|" * len(programs))
    finals: dict[str, list[float]] = {name: [] for name in programs}
    for seed in seeds_of(args.seeds):
        cells = []
        for name, program in programs.items():
            first, final = final_return(program, env_id, total_steps, seed)
            finals[name].append(final)
            cells.append(f"{first:.1f}, {final:.1f}")
        print(f"| {seed} | " + " | ".join(cells) + " |", flush=True)
    print()
    for name, values in finals.items():
        below = sum(v < threshold for v in values)
        print(f"{name}: final between {min(values):.1f} and {max(values):.1f} (median "
              f"{statistics.median(values):.1f}); {below} of {len(values)} seeds below "
              f"{threshold:g}")


if __name__ == "__main__":
    main()
