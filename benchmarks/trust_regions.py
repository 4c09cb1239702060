"""Lab 04's PPO and TRPO on MuJoCo at 1M environment steps, beside Stable-Baselines3.

PPO runs on HalfCheetah-v5 against SB3's PPO with RL-Zoo's tuned HalfCheetah settings;
TRPO runs on Hopper-v5 against sb3-contrib's TRPO with RL-Zoo's MuJoCo settings. The runs are
interleaved (ours, then the peer, seed by seed) in one process with one torch thread, and
each records its wall time, its CPU time (``time.process_time``), the mean return of its last
ten training episodes and the return of the deterministic policy over ten evaluation episodes
(observation statistics frozen, episode ``i`` reset with seed ``1000 + i``). Every finished run
is appended to a JSON-lines file at once, so a long session that is cut short keeps what it
finished.

Usage::

    python benchmarks/trust_regions.py run ppo --seeds 0 1 2 --peer-seeds 0 1 --out runs.jsonl
    python benchmarks/trust_regions.py run trpo --seeds 0 1 2 --peer-seeds 0 1 --out runs.jsonl
    python benchmarks/trust_regions.py report runs.jsonl

``--steps`` shortens the runs (for a smoke test). The figures printed by the full runs are in
``benchmarks/trust_regions.md``.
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

ENVS = {"ppo": "HalfCheetah-v5", "trpo": "Hopper-v5"}

# Ours: the reference's ppo with more, shorter rollouts per batch and a narrow initial policy
# (log-std -2, as RL-Zoo's tuned MuJoCo settings start theirs); trpo with its defaults.
OURS = {
    "ppo": dict(n_envs=16, n_steps=128, init_log_std=-2.0),
    "trpo": dict(),
}

# The peers, with RL-Zoo's tuned settings (hyperparams/ppo.yml, HalfCheetah-v3; and
# hyperparams/trpo.yml, Hopper-v4, which inherits the MuJoCo defaults there).
PEERS = {
    "ppo": dict(n_envs=1, kwargs=dict(batch_size=64, n_steps=512, gamma=0.98,
                                      learning_rate=2.0633e-05, ent_coef=0.000401762,
                                      clip_range=0.1, n_epochs=20, gae_lambda=0.92,
                                      max_grad_norm=0.8, vf_coef=0.58096),
                policy_kwargs=dict(log_std_init=-2, ortho_init=False, activation="relu",
                                   net_arch=dict(pi=[256, 256], vf=[256, 256])),
                gamma=0.98),
    "trpo": dict(n_envs=2, kwargs=dict(batch_size=128, n_steps=1024, gamma=0.99,
                                       gae_lambda=0.95, sub_sampling_factor=1, cg_max_steps=25,
                                       cg_damping=0.1, n_critic_updates=20, learning_rate=1e-3),
                 policy_kwargs=None, gamma=0.99),
}

EVAL_EPISODES = 10


def run_ours(algo: str, env_id: str, steps: int, seed: int) -> dict:
    from rlcourse.reference import lab04_trust_regions as lab

    train = lab.ppo if algo == "ppo" else lab.trpo
    wall, cpu = time.perf_counter(), time.process_time()
    result = train(env_id, steps, seed=seed, progress=False, **OURS[algo])
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    episodes = [r for batch in result.history["episode_returns"] for r in batch]
    scores = lab.evaluate(result.policy, env_id, EVAL_EPISODES, result.obs_rms, seed=1000)
    return {"train_last10": float(np.mean(episodes[-10:])), "eval": float(scores.mean()),
            "eval_std": float(scores.std()), "wall_s": wall, "cpu_s": cpu,
            "steps": int(result.history["steps"][-1])}


def run_peer(algo: str, env_id: str, steps: int, seed: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.monitor import Monitor  # noqa: F401  (make_vec_env wraps)
    from stable_baselines3.common.vec_env import VecNormalize

    spec = PEERS[algo]
    envs = VecNormalize(make_vec_env(env_id, n_envs=spec["n_envs"], seed=seed),
                        gamma=spec["gamma"])
    policy_kwargs = None
    if spec["policy_kwargs"]:
        policy_kwargs = dict(spec["policy_kwargs"])
        policy_kwargs["activation_fn"] = {"relu": torch.nn.ReLU}[policy_kwargs.pop("activation")]
    if algo == "ppo":
        model = PPO("MlpPolicy", envs, seed=seed, device="cpu", verbose=0,
                    policy_kwargs=policy_kwargs, **spec["kwargs"])
    else:
        from sb3_contrib import TRPO

        model = TRPO("MlpPolicy", envs, seed=seed, device="cpu", verbose=0,
                     policy_kwargs=policy_kwargs, **spec["kwargs"])
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(steps)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    # The Monitor wrappers of make_vec_env kept every training episode's return.
    episodes = [r for monitor in envs.venv.envs for r in monitor.get_episode_rewards()]
    rms = envs.obs_rms
    env = gym.make(env_id)
    scores = []
    for i in range(EVAL_EPISODES):
        obs, _ = env.reset(seed=1000 + i)
        done, total = False, 0.0
        while not done:
            x = np.clip((obs - rms.mean) / np.sqrt(rms.var + envs.epsilon), -envs.clip_obs,
                        envs.clip_obs)
            action, _ = model.predict(x.astype(np.float32), deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        scores.append(total)
    env.close()
    envs.close()
    return {"train_last10": float(np.mean(episodes[-10:])), "eval": float(np.mean(scores)),
            "eval_std": float(np.std(scores)), "wall_s": wall, "cpu_s": cpu, "steps": steps}


def run(args) -> None:
    torch.set_num_threads(1)
    env_id = ENVS[args.algo]
    out = Path(args.out)
    for seed in args.seeds:
        jobs = [("ours", run_ours)]
        if seed in args.peer_seeds:
            jobs.append(("sb3", run_peer))
        for impl, job in jobs:
            if impl not in args.impls:
                continue
            load = os.getloadavg()[0]
            record = {"algo": args.algo, "env": env_id, "impl": impl, "seed": seed,
                      "load_at_start": load, **job(args.algo, env_id, args.steps, seed)}
            print(json.dumps(record), flush=True)
            with out.open("a") as f:
                f.write(json.dumps(record) + "\n")


def report(args) -> None:
    records = [json.loads(line) for line in Path(args.file).read_text().splitlines() if line]
    for algo in ("ppo", "trpo"):
        rows = [r for r in records if r["algo"] == algo]
        if not rows:
            continue
        print(f"\n{algo.upper()} on {rows[0]['env']}, {rows[0]['steps']} steps\n")
        print("| impl | seed | eval return | last 10 training episodes | wall s | CPU s |")
        print("|---|---|---|---|---|---|")
        for r in sorted(rows, key=lambda r: (r["impl"], r["seed"])):
            print(f"| {r['impl']} | {r['seed']} | {r['eval']:.0f} ± {r['eval_std']:.0f} | "
                  f"{r['train_last10']:.0f} | {r['wall_s']:.0f} | {r['cpu_s']:.0f} |")
        ours = [r for r in rows if r["impl"] == "ours"]
        print(f"\nours, mean over {len(ours)} seeds: eval {np.mean([r['eval'] for r in ours]):.0f}"
              f", wall {np.mean([r['wall_s'] for r in ours]):.0f} s")
        pairs = [(o, p) for o in ours for p in rows
                 if p["impl"] == "sb3" and p["seed"] == o["seed"]]
        if pairs:
            for key, label in (("eval", "eval return"), ("wall_s", "wall time"),
                               ("cpu_s", "CPU time")):
                ratios = [o[key] / p[key] for o, p in pairs]
                print(f"ours / sb3, {label}: median {statistics.median(ratios):.2f}, "
                      f"min {min(ratios):.2f} over {len(ratios)} paired seeds")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run")
    p.add_argument("algo", choices=sorted(ENVS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--peer-seeds", type=int, nargs="*", default=[0, 1])
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--out", default="trust_regions_runs.jsonl")
    p.add_argument("--impls", nargs="+", default=["ours", "sb3"], choices=["ours", "sb3"],
                   help="run only these (to spread one comparison over several processes)")
    p.set_defaults(fn=run)
    r = sub.add_parser("report")
    r.add_argument("file")
    r.set_defaults(fn=report)
    args = parser.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
