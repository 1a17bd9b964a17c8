#!/usr/bin/env python3
"""A short stable-baselines3 PPO run on cosim/I80-v0 that learns something measurable in minutes
(docs/rl.md): the image+vector observation, `cosim.learn.rl.I80FeaturesExtractor` (the cpu policies' frame
encoder, its weights from a shipped policy, kept fixed), normalised actions, replayed traffic, 10 s
episodes, a reward of speed (1 per step at 30 m/s) minus PPUU's costs and 5 for a crash.  A fixed set of
evaluation egos (not trained on) is driven deterministically before and after training.

  python scripts/sb3_ppo_demo.py --minutes 8 --out runs/sb3-ppo-demo --png docs/rl-ppo-curve.png

Writes to --out: episodes.csv (every training episode: timesteps, wall seconds, return, length,
outcome), eval.csv (each evaluation ego before and after), summary.json, curve.png and model.zip.
Needs stable-baselines3 (pip install -e ".[rl]") and matplotlib.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

EVAL_MEANS = ("return", "steps", "distance_m", "mean_speed")
"""The evaluation's per-ego figures whose means the summary holds."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=8.0, help="wall-clock budget of the training [min]")
    p.add_argument("--out", default="runs/sb3-ppo-demo", help="directory of the outputs")
    p.add_argument("--png", default=None, help="also write the curve here (e.g. docs/rl-ppo-curve.png)")
    p.add_argument("--slot", default="0500-0515")
    p.add_argument("--data", default=None, help="directory of trajectories-<slot>.txt (default: bundled)")
    p.add_argument("--traffic", default="replay")
    p.add_argument("--observation", default="image+vector", choices=("image", "image+vector"))
    p.add_argument("--frames", type=int, default=4, help="rasters stacked in the image")
    p.add_argument("--max-steps", type=int, default=100, help="episode cap [steps of 0.1 s]")
    p.add_argument("--speed-reward", type=float, default=1.0, help="reward per step at 30 m/s")
    p.add_argument("--crash-penalty", type=float, default=5.0)
    p.add_argument("--eval-egos", type=int, default=8, help="egos evaluated before and after (held out)")
    p.add_argument("--pretrained", default="cfm-km-pl",
                   help="shipped policy whose frame encoder starts the extractor ('none': random init)")
    p.add_argument("--freeze", action=argparse.BooleanOptionalAction, default=True,
                   help="keep the pretrained frame encoder fixed (its backward pass is most of an update's "
                        "time on a CPU)")
    p.add_argument("--n-steps", type=int, default=256, help="PPO rollout length")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--log-std-init", type=float, default=-0.5,
                   help="initial log std of the Gaussian policy (in the normalised action space)")
    p.add_argument("--seed", type=int, default=0)
    return p


def _evaluate(model, env, egos: list[int], seed: int) -> list[dict]:
    """One deterministic episode per ego: return, steps, outcome, distance."""
    rows = []
    for k, vid in enumerate(egos):
        obs, _ = env.reset(seed=seed + k, options={"vehicle_id": vid})
        total, steps, info = 0.0, 0, {}
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            total += reward
            steps += 1
            if terminated or truncated:
                break
        result = info.get("result", {})
        rows.append({"vehicle_id": vid, "return": round(total, 3), "steps": steps,
                     "outcome": result.get("outcome", "time_limit"),
                     "distance_m": round(float(result.get("distance_m", 0.0)), 1),
                     "mean_speed": round(float(result.get("mean_speed", 0.0)), 2)})
    return rows


def _mean(rows: list[dict], key: str) -> float:
    return float(sum(r[key] for r in rows) / max(len(rows), 1))


def _plot(episodes: list[dict], before: list[dict], after: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t = np.array([e["timesteps"] for e in episodes], dtype=float)
    r = np.array([e["return"] for e in episodes], dtype=float)
    fig, ax = plt.subplots(figsize=(7.0, 3.6), dpi=100)
    ax.scatter(t, r, s=4, color="0.7", label="training episode (stochastic policy)")
    if len(r) >= 5:
        w = max(5, len(r) // 20)
        smooth = np.convolve(r, np.ones(w) / w, mode="valid")
        ax.plot(t[w - 1 :], smooth, color="tab:blue", lw=1.8, label=f"mean of {w} episodes")
    end = float(t[-1]) if len(t) else 1.0
    ax.axhline(_mean(before, "return"), color="tab:red", ls="--", lw=1.2,
               label=f"held-out egos before: {_mean(before, 'return'):.1f}")
    ax.axhline(_mean(after, "return"), color="tab:green", ls="--", lw=1.2,
               label=f"held-out egos after: {_mean(after, 'return'):.1f}")
    ax.set_xlim(0, end)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        import stable_baselines3 as sb3
    except ImportError:
        print("error: needs stable-baselines3: pip install -e '.[rl]'", file=sys.stderr)
        return 2
    import gymnasium as gym
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor

    import cosim.runtime.env  # noqa: F401  (registers cosim/I80-v0)
    from cosim.learn import rl
    from cosim.runtime.world import get_world

    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    world = get_world(args.data)
    egos = world.pick_vehicles(args.slot, args.eval_egos)
    train = [int(v) for v in world.episode_vehicles(args.slot) if int(v) not in set(egos)]
    config = {"slot": args.slot, "traffic": args.traffic, "max_steps": args.max_steps,
              "normalise_actions": True, "observation": {"type": args.observation, "frames": args.frames},
              "reward": {"speed": args.speed_reward, "crash": args.crash_penalty}}
    env = Monitor(gym.make("cosim/I80-v0", data_dir=args.data, config={**config, "vehicles": train}))
    eval_env = gym.make("cosim/I80-v0", data_dir=args.data, config={**config, "vehicles": egos})
    pretrained = None if args.pretrained == "none" else args.pretrained
    policy = "CnnPolicy" if args.observation == "image" else "MultiInputPolicy"
    model = sb3.PPO(policy, env, n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.epochs,
                    learning_rate=args.lr, seed=args.seed, device="cpu", verbose=0,
                    policy_kwargs={**rl.policy_kwargs(pretrained=pretrained, freeze=args.freeze),
                                   "log_std_init": args.log_std_init})
    n_params = sum(p.numel() for p in model.policy.parameters())
    print(f"PPO {policy} with cosim.learn.rl.I80FeaturesExtractor: {n_params} parameters; "
          f"{len(train)} training egos, {len(egos)} held out", flush=True)

    t0 = time.perf_counter()
    before = _evaluate(model, eval_env, egos, args.seed)
    t_eval = time.perf_counter() - t0
    print(f"before: mean return {_mean(before, 'return'):.2f}, mean steps {_mean(before, 'steps'):.1f} "
          f"({t_eval:.0f} s)", flush=True)

    episodes: list[dict] = []
    budget = 60.0 * args.minutes

    class Budget(BaseCallback):
        def _on_training_start(self) -> None:
            self.start = time.perf_counter()

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    ep = info["episode"]
                    outcome = info.get("result", {}).get("outcome", "time_limit")
                    episodes.append({"timesteps": self.num_timesteps,
                                     "wall_s": round(time.perf_counter() - self.start, 2),
                                     "return": round(float(ep["r"]), 3), "length": int(ep["l"]),
                                     "outcome": outcome})
                    if len(episodes) % 50 == 0:
                        recent = episodes[-50:]
                        print(f"  {self.num_timesteps} steps, {episodes[-1]['wall_s']:.0f} s: mean return of "
                              f"the last 50 episodes {_mean(recent, 'return'):.2f}, length "
                              f"{_mean(recent, 'length'):.1f}", flush=True)
            return time.perf_counter() - self.start < budget

    t1 = time.perf_counter()
    model.learn(total_timesteps=10**8, callback=Budget())
    t_train = time.perf_counter() - t1
    t2 = time.perf_counter()
    after = _evaluate(model, eval_env, egos, args.seed)
    print(f"after {model.num_timesteps} steps ({t_train:.0f} s): mean return {_mean(after, 'return'):.2f}, "
          f"mean steps {_mean(after, 'steps'):.1f} ({time.perf_counter() - t2:.0f} s)", flush=True)
    env.close()
    eval_env.close()

    with open(out / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["timesteps", "wall_s", "return", "length", "outcome"])
        w.writeheader()
        w.writerows(episodes)
    with open(out / "eval.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["when", *before[0]])
        w.writeheader()
        w.writerows([{"when": "before", **r} for r in before] + [{"when": "after", **r} for r in after])
    first, last = episodes[: max(1, len(episodes) // 10)], episodes[-max(1, len(episodes) // 10) :]
    summary = {
        "config": config, "policy": policy, "parameters": n_params, "pretrained": pretrained,
        "freeze": args.freeze,
        "ppo": {"n_steps": args.n_steps, "batch_size": args.batch_size, "n_epochs": args.epochs,
                "lr": args.lr, "log_std_init": args.log_std_init, "seed": args.seed},
        "timesteps": model.num_timesteps, "train_s": round(t_train, 1), "episodes": len(episodes),
        "steps_per_s": round(model.num_timesteps / t_train, 1),
        "train_return_first_10pct": round(_mean(first, "return"), 3),
        "train_return_last_10pct": round(_mean(last, "return"), 3),
        "train_length_first_10pct": round(_mean(first, "length"), 1),
        "train_length_last_10pct": round(_mean(last, "length"), 1),
        "eval_egos": egos,
        "eval_before": {k: round(_mean(before, k), 3) for k in EVAL_MEANS},
        "eval_after": {k: round(_mean(after, k), 3) for k in EVAL_MEANS},
        "eval_outcomes_before": [r["outcome"] for r in before],
        "eval_outcomes_after": [r["outcome"] for r in after],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    title = (f"SB3 PPO on cosim/I80-v0 ({args.observation}, {args.traffic} traffic, {args.max_steps}-step "
             f"episodes): {model.num_timesteps} steps in {t_train / 60:.1f} min")
    for path in [out / "curve.png"] + ([Path(args.png)] if args.png else []):
        _plot(episodes, before, after, path, title)
    model.save(out / "model.zip")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
