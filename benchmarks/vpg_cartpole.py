"""CartPole-v1: the course's vanilla policy gradient beside Stable-Baselines3's PPO and A2C.

Target (issue): the full-mode CartPole run reaches a mean return >= 475 within 300k
environment steps, in at most 3 minutes on 2 cores; report its sample efficiency and its
wall-clock time beside Stable-Baselines3 on the same budget and seeds, in the same run.

Run from the repository root::

    .venv/bin/python benchmarks/vpg_cartpole.py            # 5 seeds x 3 algorithms x 300k steps
    .venv/bin/python benchmarks/vpg_cartpole.py --quick    # smoke test: 1 seed, 20k steps

For each seed, one after the other in this process, it trains (in an order that rotates from
one seed to the next, so that each seed is one interleaved repetition)

1. ``rlcourse.reference.lab03_policy_gradients.vpg`` with the lab's settings (one env,
   4000 steps per batch, one policy step per batch; ``progress=False``);
2. SB3 PPO with the rl-baselines3-zoo hyperparameters for CartPole-v1 (8 envs, n_steps 32,
   batch 256, 20 epochs, gamma 0.98, GAE lambda 0.8, no entropy bonus, learning rate and clip
   range annealed linearly from 1e-3 and 0.2 to 0 over the budget);
3. SB3 A2C with the zoo's CartPole-v1 settings, which are SB3's defaults run on 8 envs.

Every environment, ours and SB3's, is wrapped in the same :class:`EpisodeRecorder`. It counts
each environment step of the run (across all of SB3's 8 envs, so the count is the run's total
env steps) and logs, whenever an episode ends by ``terminated`` or ``truncated``, the count at
that moment and the episode's undiscounted return. Episodes that never end (our batches cut the
last one short; SB3 stops mid-episode) are not logged, by either. One rule is then applied to
every log: *steps to 475* is the count at the first episode end where the mean return of the
last 10 finished episodes (``--window``) is >= 475.

Per run it also reports the time of training for the full budget, as CPU time
(``time.process_time``, the work done, with one torch thread) and wall time
(``time.perf_counter``) around building the model and training it (evaluation is outside);
the per-seed ratios SB3 / ours, with their median, min and max over seeds; and
the mean return of the final policy over 20 fresh episodes reset with seeds 10000..10019,
actions *sampled* from the policy for all three (ours: ``policy.act``; SB3:
``model.predict(obs, deterministic=False)``). torch uses the same number of threads for every
run (``--threads``, default 1). Wall times depend on the machine's load; CPU times much less.
Results are recorded in ``benchmarks/vpg_cartpole.md``.
"""

from __future__ import annotations

import os

# Small networks: one intra-op thread each; set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import stable_baselines3  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import A2C, PPO  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402

from rlcourse.reference.lab03_policy_gradients import vpg  # noqa: E402

ENV_ID = "CartPole-v1"
THRESHOLD = 475.0
TIME_TARGET_S = 180.0
EVAL_SEED = 10_000
ALGOS = ("vpg", "ppo", "a2c")
NAMES = {"vpg": "ours: vpg", "ppo": "SB3 PPO (zoo)", "a2c": "SB3 A2C (zoo)"}


@dataclass
class EpisodeLog:
    """Shared by every env of one run: its total env steps and the episodes that ended."""

    steps: int = 0
    end_steps: list[int] = field(default_factory=list)   # ``steps`` when each episode ended
    returns: list[float] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)


class EpisodeRecorder(gym.Wrapper):
    """Counts steps into a shared :class:`EpisodeLog`; logs each episode that ends."""

    def __init__(self, env: gym.Env, log: EpisodeLog):
        super().__init__(env)
        self.log = log
        self.episode_return = 0.0

    def reset(self, **kwargs):
        self.episode_return = 0.0      # an episode cut short by a reset is dropped, not logged
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.log.steps += 1
        self.episode_return += float(reward)
        if terminated or truncated:
            self.log.end_steps.append(self.log.steps)
            self.log.returns.append(self.episode_return)
            self.log.truncated.append(bool(truncated and not terminated))
            self.episode_return = 0.0
        return obs, reward, terminated, truncated, info


def steps_to_threshold(log: EpisodeLog, window: int, threshold: float = THRESHOLD) -> float:
    """The env step at the first episode end where the last ``window`` returns average >=
    ``threshold``; ``inf`` if that never happens."""
    returns = np.asarray(log.returns, dtype=np.float64)
    if len(returns) < window:
        return math.inf
    means = np.convolve(returns, np.ones(window) / window, mode="valid")  # means[k]: k..k+w-1
    hits = np.flatnonzero(means >= threshold)
    return float(log.end_steps[hits[0] + window - 1]) if len(hits) else math.inf


class Linear:
    """The zoo's ``lin_<x>``: ``x`` times SB3's progress_remaining (1 at first, 0 at the end)."""

    def __init__(self, start: float):
        self.start = start

    def __call__(self, progress_remaining: float) -> float:
        return progress_remaining * self.start


def evaluate(act, n_episodes: int) -> list[float]:
    """Undiscounted returns of ``n_episodes`` fresh episodes reset with seeds 10000, 10001, ..."""
    env = gym.make(ENV_ID)
    returns = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=EVAL_SEED + i)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns


def run_one(algo: str, seed: int, steps: int, threads: int, eval_episodes: int) -> dict:
    """Train ``algo`` for ``steps`` env steps from ``seed``; time it; evaluate the result."""
    torch.set_num_threads(threads)
    log = EpisodeLog()
    extra = {}
    start, cpu_start = time.perf_counter(), time.process_time()
    if algo == "vpg":
        env = EpisodeRecorder(gym.make(ENV_ID), log)
        result = vpg(env, steps, steps_per_batch=4000, seed=seed, progress=False)
        train_s, train_cpu = time.perf_counter() - start, time.process_time() - cpu_start
        history = result.history
        first = [s for s, r in zip(history["steps"], history["mean_return"], strict=True)
                 if r >= THRESHOLD]
        extra["batch_rule"] = float(first[0]) if first else math.inf
        policy = result.policy
        act = policy.act
        env.close()
    else:
        venv = make_vec_env(ENV_ID, n_envs=8, seed=seed, env_kwargs={"render_mode": None},
                            wrapper_class=EpisodeRecorder, wrapper_kwargs={"log": log})
        if algo == "ppo":
            model = PPO("MlpPolicy", venv, n_steps=32, batch_size=256, gae_lambda=0.8,
                        gamma=0.98, n_epochs=20, ent_coef=0.0, learning_rate=Linear(1e-3),
                        clip_range=Linear(0.2), seed=seed, device="cpu", verbose=0)
        else:
            model = A2C("MlpPolicy", venv, ent_coef=0.0, seed=seed, device="cpu", verbose=0)
        model.learn(total_timesteps=steps)
        train_s, train_cpu = time.perf_counter() - start, time.process_time() - cpu_start
        venv.close()
        torch.manual_seed(EVAL_SEED + seed)   # predict samples from torch's global generator

        def act(obs):
            action, _ = model.predict(obs, deterministic=False)
            return int(action)

    returns = evaluate(act, eval_episodes)
    return {"algo": algo, "seed": seed, "log": log, "train_s": train_s, "train_cpu": train_cpu,
            "eval_mean": float(np.mean(returns)), "eval_std": float(np.std(returns)),
            "eval_min": float(np.min(returns)), **extra}


def fmt_steps(x: float) -> str:
    return "not reached" if math.isinf(x) else f"{x / 1000:.1f}k"


def fmt_ratio(num: float, den: float) -> str:
    if math.isinf(num) and math.isinf(den):
        return "n/a (neither reached)"
    if math.isinf(num) or math.isinf(den):
        return "n/a (" + ("SB3" if math.isinf(num) else "ours") + " not reached)"
    return f"{num / den:.2f}x"


def machine_line(threads: int) -> str:
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"python {platform.python_version()}, torch {torch.__version__}, "
            f"stable-baselines3 {stable_baselines3.__version__}, gymnasium {gym.__version__}, "
            f"{os.cpu_count()} CPUs ({cpu}), torch threads {threads}")


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--steps", type=int, default=300_000, help="env steps per run")
    parser.add_argument("--window", type=int, default=10,
                        help="episodes in the running mean that must reach 475")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1, help="torch threads, every run")
    parser.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS))
    parser.add_argument("--quick", action="store_true", help="1 seed, 20k steps: a smoke test")
    args = parser.parse_args()
    if args.quick:
        args.seeds, args.steps = args.seeds[:1], 20_000
    algos = [a for a in ALGOS if a in args.algos]

    print(time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()) + ", " + machine_line(args.threads))
    print(f"{ENV_ID}, budget {args.steps} env steps, seeds {args.seeds}; steps to 475 = first "
          f"episode end where the mean of the last {args.window} finished episodes >= 475; "
          f"eval = {args.eval_episodes} episodes, seeds {EVAL_SEED}.., sampled actions")
    print(f"{load()} at the start", flush=True)

    results: dict[tuple[str, int], dict] = {}
    for i, seed in enumerate(args.seeds):
        # Interleaved: the order of the algorithms rotates from one seed to the next, so that
        # a burst of load on the shared machine does not always land on the same one.
        for algo in algos[i % len(algos):] + algos[:i % len(algos)]:
            print(f"[seed {seed}] training {NAMES[algo]} ...", file=sys.stderr, flush=True)
            r = run_one(algo, seed, args.steps, args.threads, args.eval_episodes)
            results[algo, seed] = r
            print(f"[seed {seed}] {NAMES[algo]}: {r['train_s']:.1f} s", file=sys.stderr,
                  flush=True)
        print(f"\nseed {seed} ({load()})\n")
        print("| algorithm | env steps | steps to 475 | train time, CPU (wall) | final eval "
              f"(mean +- std, min) | last {args.window} training episodes | episodes "
              "(truncated at 500) |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for algo in algos:
            r = results[algo, seed]
            log = r["log"]
            last = np.mean(log.returns[-args.window:]) if log.returns else float("nan")
            to475 = fmt_steps(steps_to_threshold(log, args.window))
            print(f"| {NAMES[algo]} | {log.steps} | {to475} | {r['train_cpu']:.1f} s "
                  f"({r['train_s']:.1f} s) | "
                  f"{r['eval_mean']:.1f} +- {r['eval_std']:.1f}, {r['eval_min']:.0f} | "
                  f"{last:.1f} | {len(log.returns)} ({sum(log.truncated)}) |")
        if "vpg" in algos:
            ours = results["vpg", seed]
            ours_steps = steps_to_threshold(ours["log"], args.window)
            print(f"\nours, by vpg's own history (first 4000-step batch whose mean >= 475): "
                  f"{fmt_steps(ours['batch_rule'])}")
            print("ratios SB3 / ours (below 1: SB3 needs less)")
            for algo in algos[1:]:
                r = results[algo, seed]
                print(f"{NAMES[algo]} / ours: CPU time {r['train_cpu'] / ours['train_cpu']:.2f}x "
                      f"(wall {r['train_s'] / ours['train_s']:.2f}x), "
                      f"steps to 475 "
                      f"{fmt_ratio(steps_to_threshold(r['log'], args.window), ours_steps)}")
        print(flush=True)

    print(f"summary over seeds {args.seeds}: medians ({load()})\n")
    print("| algorithm | median steps to 475 | reached | median train time, CPU (wall) | "
          "median final eval | SB3 / ours, ratio of medians |")
    print("|---|---:|---:|---:|---:|---:|")
    med = {}
    for algo in algos:
        to475 = [steps_to_threshold(results[algo, s]["log"], args.window) for s in args.seeds]
        times = [results[algo, s]["train_cpu"] for s in args.seeds]
        walls = [results[algo, s]["train_s"] for s in args.seeds]
        evals = [results[algo, s]["eval_mean"] for s in args.seeds]
        med[algo] = (statistics.median(to475), statistics.median(times))
        reached = sum(not math.isinf(x) for x in to475)
        ratio = ""
        if "vpg" in algos and algo != "vpg":
            ratio = (f"steps to 475 {fmt_ratio(med[algo][0], med['vpg'][0])}, "
                     f"CPU time {med[algo][1] / med['vpg'][1]:.2f}x")
        print(f"| {NAMES[algo]} | {fmt_steps(med[algo][0])} | {reached}/{len(args.seeds)} | "
              f"{med[algo][1]:.1f} s ({statistics.median(walls):.1f} s) | "
              f"{statistics.median(evals):.1f} | {ratio} |")
    if "vpg" in algos and len(algos) > 1:
        print("\nper-seed ratios SB3 / ours (each seed is one repetition; median, min, max):\n")
        print("| algorithm | CPU time | wall time | steps to 475 |")
        print("|---|---:|---:|---:|")
        for algo in algos[1:]:
            cells = []
            for key in ("train_cpu", "train_s"):
                r = [results[algo, s][key] / results["vpg", s][key] for s in args.seeds]
                cells.append(f"{statistics.median(r):.2f}x, {min(r):.2f}x, {max(r):.2f}x")
            pairs = [(steps_to_threshold(results[algo, s]["log"], args.window),
                      steps_to_threshold(results["vpg", s]["log"], args.window))
                     for s in args.seeds]
            steps = [theirs / ours for theirs, ours in pairs]
            finite = [theirs / ours for theirs, ours in pairs  # seeds where both reached 475
                      if not math.isinf(theirs) and not math.isinf(ours)]
            cells.append(f"{statistics.median(finite):.2f}x, {min(finite):.2f}x, "
                         f"{max(finite):.2f}x ({len(finite)} of {len(steps)} seeds)"
                         if finite else "n/a")
            print(f"| {NAMES[algo]} | " + " | ".join(cells) + " |")
    if "vpg" in algos:
        ok = [not math.isinf(steps_to_threshold(results["vpg", s]["log"], args.window))
              and results["vpg", s]["train_s"] <= TIME_TARGET_S for s in args.seeds]
        print(f"\ntarget (ours reaches 475 within {args.steps} steps in <= {TIME_TARGET_S:.0f} s):"
              f" met on {sum(ok)}/{len(ok)} seeds")


if __name__ == "__main__":
    main()
