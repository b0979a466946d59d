"""Training throughput for safety=none|filter|hocbf, side by side in one run.

    python benchmarks/bench_train.py              # writes benchmarks/out/bench_train.json
    python benchmarks/bench_train.py --quick      # 2 iterations of 8 updates (same file)
    python benchmarks/bench_train.py --out benchmarks/results/bench_train.json   # refreshes the committed reference

Each variant runs the recipe's own components (MultiDroneEnv, the actor/critic builders,
DDPGLoss, SoftUpdate, TensorDictReplayBuffer, Collector) for a few iterations with the
default config's shapes: 32 envs, 3200 frames and 48 updates of batch 1024 per iteration, and
the scene, networks and shield of the recipe's default config (``recipes/maddpg_cbf.yaml`` on
the library's defaults, composed by hydra as ``recipes/maddpg_cbf.py`` composes it: the route
observation and frame, the route assist, 256 × 128, poles 0.4 with the escape).
Variants: no shield, the shield in the env (``filter``), the shield ending the actor (``hocbf``,
the default discrete-time rows) and the same with the paper's continuous-time rows.
The variants' iterations are interleaved (one of each in turn) so that all of them see the same
load on a shared machine. Reports frames/s and updates/s (medians over iterations after a
warm-up) and the ratio of each variant's wall time to ``none``'s for the same frames.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import warnings
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from safe_torchrl.training import build_actor, make_ddpg_loss, make_scenario, register_schema, shield_kwargs

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.models import make_critic, make_exploration_policy
from safe_torchrl.safety import HOCBFSafetyTransform

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
OUT = Path(__file__).resolve().parent / "out"  # git-ignored; the committed reference is in benchmarks/results/


def recipe_config(*overrides: str) -> DictConfig:
    """The config ``recipes/maddpg_cbf.py`` runs with (the library's defaults, then ``maddpg_cbf.yaml``)
    and hydra command-line ``overrides`` such as ``"safety=filter"``; the recipe's yaml is read, not imported."""
    register_schema()
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        return compose(config_name="maddpg_cbf", overrides=list(overrides))


#: variant → the recipe's command-line overrides
VARIANTS = {
    "none": ["safety=none"],
    "filter": ["safety=filter"],
    "hocbf": ["safety=hocbf"],
    "hocbf, continuous rows": ["safety=hocbf", "shield.rows=continuous"],
}


def variant_iterations(variant: str, iterations: int, updates: int, num_envs: int, batch: int):
    """Yields (collect seconds, update seconds) of each training iteration of one variant."""
    torch.manual_seed(0)
    cfg = recipe_config(*VARIANTS[variant])
    safety = cfg.safety
    sc, hidden, shield = make_scenario(cfg), tuple(cfg.model.hidden), shield_kwargs(cfg)
    env = MultiDroneEnv(sc, num_envs=num_envs, seed=0)
    if safety == "filter":
        env = env.append_transform(HOCBFSafetyTransform.from_scenario(sc, **shield))
    actor, _ = build_actor(cfg, sc)  # the recipe's actor: its networks, frame, route assist and shield
    policy, noise = make_exploration_policy(actor, sc)
    loss = make_ddpg_loss(actor, make_critic(sc, hidden=hidden), gamma=0.95)
    updater = SoftUpdate(loss, tau=0.01)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(200_000), batch_size=batch)
    frames_per_batch = num_envs * sc.max_steps
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=frames_per_batch * (iterations + 1),
                          reset_at_each_iter=True, auto_register_policy_transforms=False)
    t0 = time.perf_counter()
    try:
        for data in collector:
            t1 = time.perf_counter()
            buffer.extend(data.reshape(-1))
            for _ in range(updates):
                out = loss(buffer.sample())
                opt.zero_grad()
                (out["loss_actor"] + out["loss_value"]).backward()
                opt.step()
                updater.step()
            noise.step()
            t2 = time.perf_counter()
            yield t1 - t0, t2 - t1
            t0 = time.perf_counter()
    finally:  # also when the caller closes the generator early
        collector.shutdown()


def run_interleaved(variants, iterations: int, updates: int, num_envs: int, batch: int) -> list:
    """Every variant's iterations, taken in turn (the order rotating each round), so that all are
    timed over the same stretch of a shared machine's load; medians after a warm-up iteration."""
    gens = {s: variant_iterations(s, iterations, updates, num_envs, batch) for s in variants}
    times = {s: [] for s in variants}
    for rnd in range(iterations + 1):
        order = variants[rnd % len(variants):] + variants[: rnd % len(variants)]
        for s in order:
            times[s].append(next(gens[s]))
    for g in gens.values():
        g.close()
    frames = num_envs * DroneScenario().max_steps
    rows = []
    for s in variants:
        collect_t, update_t = zip(*times[s][1:])  # drop the warm-up iteration
        it = statistics.median([c + u for c, u in zip(collect_t, update_t)])
        rows.append({
            "safety": s,
            "iteration_s": it,
            "collect_s": statistics.median(collect_t),
            "update_s": statistics.median(update_t),
            "frames_per_s": frames / it,
            "collect_frames_per_s": frames / statistics.median(collect_t),
            "updates_per_s": updates / statistics.median(update_t),
        })
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", default=str(OUT / "bench_train.json"),
                        help="default benchmarks/out/bench_train.json; the reference: benchmarks/results/bench_train.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    iterations, updates = (2, 8) if args.quick else (8, 48)
    rows = run_interleaved(list(VARIANTS), iterations, updates, 32, 1024)
    base = rows[0]["iteration_s"]
    print("| safety | frames/s | collect frames/s | updates/s | wall time vs none |\n|---|---:|---:|---:|---:|")
    for r in rows:
        r["wall_vs_none"] = r["iteration_s"] / base
        print(f"| {r['safety']} | {r['frames_per_s']:,.0f} | {r['collect_frames_per_s']:,.0f} | "
              f"{r['updates_per_s']:.1f} | {r['wall_vs_none']:.2f}× |")
    result = {"benchmark": "bench_train", "torch": torch.__version__, "threads": args.threads,
              "cpu": platform.processor() or platform.machine(), "iterations": iterations,
              "updates_per_iteration": updates, "quick": args.quick, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
