"""Lab 07's DQN on CartPole-v1 at 50,000 environment steps, beside Stable-Baselines3's DQN.

The peer is SB3's DQN with RL-Zoo's tuned CartPole-v1 settings (hyperparams/dqn.yml: lr 2.3e-3,
batch 64, buffer 100k, learning_starts 1000, gamma 0.99, target_update_interval 10,
train_freq 256, gradient_steps 128, exploration_fraction 0.16, final ε 0.04, net [256, 256]).
Ours is the reference ``dqn`` with the settings of ``OURS``. The runs are interleaved (ours,
then the peer, seed by seed) in one process with one torch thread; each records its wall time,
its CPU time (``time.process_time``) and the greedy return of the **final** network over 100
fresh episodes (episode ``i`` reset with seed ``10_000 + 1000 * seed + i``, the same for both).
Every finished run is appended to a JSON-lines file at once, so a cut-short session keeps what
it finished.

Usage::

    python benchmarks/dqn.py run --seeds 0 1 2 --out runs.jsonl
    python benchmarks/dqn.py report runs.jsonl

``--steps`` shortens the runs (for a smoke test). The figures printed by the full runs are in
``benchmarks/dqn.md``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

ENV = "CartPole-v1"
STEPS = 50_000
EVAL_EPISODES = 100

# Ours: RL-Zoo's schedule of bursts every 256 steps with a target re-synced every 10, but a
# quarter of the gradient steps on batches four times larger, gamma 0.995, Double DQN, and the
# learning rate decayed linearly to 0 (which keeps the final network where the run got to).
# Chosen by a sweep of 22 settings over seeds 0-7 (summarized in benchmarks/dqn.md).
OURS = dict(n_envs=1, buffer_size=100_000, batch_size=256, lr=2.3e-3, lr_end=0.0, gamma=0.995,
            learning_starts=1000, train_freq=256, gradient_steps=32, target_update=10,
            eps_start=1.0, eps_end=0.04, eps_fraction=0.16, double=True,
            hidden_sizes=(256, 256))

PEER = dict(learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1000,
            gamma=0.99, target_update_interval=10, train_freq=256, gradient_steps=128,
            exploration_fraction=0.16, exploration_final_eps=0.04,
            policy_kwargs=dict(net_arch=[256, 256]))


def eval_seed(seed: int) -> int:
    return 10_000 + 1000 * seed


def greedy_returns(act, seed: int, n: int = EVAL_EPISODES) -> np.ndarray:
    env = gym.make(ENV)
    returns = np.zeros(n)
    for i in range(n):
        obs, _ = env.reset(seed=eval_seed(seed) + i)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        returns[i] = total
    env.close()
    return returns


def run_ours(seed: int, steps: int) -> dict:
    from rlcourse.reference import lab07_dqn as lab

    wall, cpu = time.perf_counter(), time.process_time()
    result = lab.dqn(ENV, steps, seed=seed, progress=False, **OURS)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    scores = lab.evaluate_greedy(result.q_net, ENV, EVAL_EPISODES, seed=eval_seed(seed))
    return {"final_mean": float(scores.mean()), "final_min": float(scores.min()),
            "wall_s": wall, "cpu_s": cpu}


def run_peer(seed: int, steps: int) -> dict:
    from stable_baselines3 import DQN

    wall, cpu = time.perf_counter(), time.process_time()
    model = DQN("MlpPolicy", ENV, seed=seed, verbose=0, device="cpu", **PEER)
    model.learn(total_timesteps=steps)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    scores = greedy_returns(lambda obs: int(model.predict(obs, deterministic=True)[0]), seed)
    return {"final_mean": float(scores.mean()), "final_min": float(scores.min()),
            "wall_s": wall, "cpu_s": cpu}


def run(args) -> None:
    torch.set_num_threads(1)
    out = Path(args.out)
    for seed in args.seeds:
        for who, fn in (("ours", run_ours), ("sb3", run_peer)):
            record = {"who": who, "seed": seed, "steps": args.steps, **fn(seed, args.steps)}
            print(json.dumps(record), flush=True)
            with out.open("a") as f:
                f.write(json.dumps(record) + "\n")


def report(args) -> None:
    records = [json.loads(line) for line in Path(args.runs).read_text().splitlines() if line]
    by = {(r["who"], r["seed"]): r for r in records}
    seeds = sorted({r["seed"] for r in records if ("ours", r["seed"]) in by
                    and ("sb3", r["seed"]) in by})
    print("| seed | ours: final greedy mean (min) | SB3: final greedy mean (min) | ours wall s "
          "| SB3 wall s | wall ratio | CPU ratio |\n|---|---|---|---|---|---|---|")
    walls, cpus = [], []
    for seed in seeds:
        a, b = by[("ours", seed)], by[("sb3", seed)]
        walls.append(a["wall_s"] / b["wall_s"])
        cpus.append(a["cpu_s"] / b["cpu_s"])
        print(f"| {seed} | {a['final_mean']:.1f} ({a['final_min']:.0f}) | {b['final_mean']:.1f} "
              f"({b['final_min']:.0f}) | {a['wall_s']:.1f} | {b['wall_s']:.1f} | "
              f"{walls[-1]:.2f} | {cpus[-1]:.2f} |")
    if seeds:
        ours = [by[("ours", s)]["final_mean"] for s in seeds]
        print(f"\nours: {sum(m >= 475 for m in ours)} of {len(seeds)} seeds at a final greedy "
              f"mean >= 475; wall-time ratio ours/SB3 median {statistics.median(walls):.2f}, "
              f"min {min(walls):.2f}, max {max(walls):.2f}; CPU-time ratio median "
              f"{statistics.median(cpus):.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    go = sub.add_parser("run")
    go.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    go.add_argument("--steps", type=int, default=STEPS)
    go.add_argument("--out", default="dqn_runs.jsonl")
    show = sub.add_parser("report")
    show.add_argument("runs")
    args = parser.parse_args()
    run(args) if args.command == "run" else report(args)


if __name__ == "__main__":
    main()
