"""A swarm policy on swarms of other sizes, beside the hand-written controllers, on the same scenes.

    python benchmarks/bench_swarm_transfer.py      # results/scene_large/policy.pt at N = 6, 12, 24, 48
    python benchmarks/bench_swarm_transfer.py --sizes 6 12 --episodes 50
    python benchmarks/bench_swarm_transfer.py --sizes 6 12 24 --out results/scene_large/transfer.json   # the committed report,
    python benchmarks/bench_swarm_transfer.py --sizes 48 --episodes 25 --append --out results/scene_large/transfer.json  # then N = 48

The report is written after every size (``--append`` adds to an existing one, replacing the
policies measured again at the sizes measured again), so an interrupted run keeps what it measured.

The policy (trained with ``model.encoder=swarm``, whose networks read any N and M) is evaluated
zero-shot on scenes scaled from the one it was trained on (N₀ drones, M₀ obstacles, side L₀,
T₀ steps) by one rule, which keeps the density of drones and of obstacles per km² and the time to
cross the world:

    M = round(M₀ · N / N₀),   L = L₀ · √(N / N₀),   T = 10 · round(T₀ · L / L₀ / 10)

(6 drones / 4 obstacles / 3 km / 150 steps → 12 / 8 / 4.24 km / 210 → 24 / 16 / 6 km / 300 →
48 / 32 / 8.49 km / 420). At each size, on the same test scenes (the recipe's evaluation seed):
the learned policy as trained (route assist and shield), the learned actor alone (assist removed,
shield kept), the route follower + shield and the greedy controller + shield, every shield the
run's own. For each: success (every drone home at the end and no contact, Wilson 95 %), contact-
steps per drone, the slack share, and GCBF+'s two metrics: the safety rate (share of drones never
in contact in the episode) and the reach rate (share of drones home at the end).

``--observed-neighbours k`` has the env list only each drone's k nearest obstacles and teammates in its
observation (``DroneScenario.observed_neighbours``). The swarm policy reads only the route direction from
the observation and the controllers none of it, so every policy flies the same; at 1,024 drones the
full observation would be ~7,000 values per drone per step.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from tensordict.nn import TensorDictSequential
from tqdm import tqdm

from bench_baseline import checkpoint_label
from safe_torchrl.baselines import GoToTargetController
from safe_torchrl.evaluation import evaluate
from safe_torchrl.safety import HOCBFSafetyLayer
from safe_torchrl.training import load_policy, shield_kwargs

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "out"  # git-ignored; the committed report is results/scene_large/transfer.json
KEPT = ("success_rate", "success_ci_low", "success_ci_high", "collisions_per_drone", "slack_share",
        "safety_rate", "reach_rate")


def scaled_scene(trained, n: int) -> dict:
    """The ``env.*`` overrides of the scene with ``n`` drones scaled from the trained one (module docstring)."""
    ratio = n / trained.n_drones
    side = trained.world_size * math.sqrt(ratio)
    return {"n_drones": n, "n_obstacles": round(trained.n_obstacles * ratio), "world_size": round(side, 2),
            "max_steps": 10 * round(trained.max_steps * side / trained.world_size / 10)}


def policies_at(path, env: dict) -> tuple:
    """(scenario, {name: policy}) for one scaled scene."""
    actor, scenario, cfg, _ = load_policy(path, env=env)
    alone, *_ = load_policy(path, env=env, assist=None)
    routed = GoToTargetController.from_scenario(scenario, route_radius=scenario.route_radius,
                                                route_team_radius=scenario.route_team_radius)

    def shielded(nominal):
        return TensorDictSequential(nominal, HOCBFSafetyLayer.from_scenario(scenario, **shield_kwargs(cfg)))

    return scenario, {"learned (as trained)": actor, "learned actor alone": alone,
                      "route follower + shield": shielded(routed),
                      "greedy + shield": shielded(GoToTargetController.from_scenario(scenario))}


#: ``--policies`` names of :func:`policies_at`'s policies
SHORT = {"learned": "learned (as trained)", "alone": "learned actor alone", "follower": "route follower + shield",
         "greedy": "greedy + shield"}
SHORT_OF = {long: short for short, long in SHORT.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "results" / "scene_large" / "policy.pt"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[6, 12, 24, 48])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--out", default=str(OUT / "bench_swarm_transfer.json"))
    ap.add_argument("--append", action="store_true", help="add to the report in --out (same checkpoint)")
    ap.add_argument("--observed-neighbours", type=int, default=None,
                    help="list only each drone's k nearest obstacles and teammates in the observation (DroneScenario."
                         "observed_neighbours): a swarm policy reads only the route from it, so it flies the same, "
                         "and the observation of a large swarm costs O(N·k) instead of O(N²)")
    ap.add_argument("--route-planner", choices=["local", "graph"], default=None,
                    help="the scenes' DroneScenario.route_planner (default: the trained run's): 'graph' routes every "
                         "policy, the follower's included, along a shortest way round the discs")
    ap.add_argument("--policies", nargs="+", choices=sorted(SHORT), default=sorted(SHORT),
                    help="which to evaluate (default all): at 1,024 drones one episode of one policy takes minutes")
    args = ap.parse_args()

    _, trained, _, _ = load_policy(args.checkpoint)
    label = checkpoint_label(args.checkpoint)
    out_path = Path(args.out)
    rows = []
    if args.append and out_path.exists():
        previous = json.loads(out_path.read_text())
        if previous.get("checkpoint") != label:
            raise SystemExit(f"{out_path} reports {previous.get('checkpoint')!r}, not {label!r}: drop --append")
        measured = {SHORT[p] for p in args.policies}  # replaced: the sizes and policies measured again
        rows = [r for r in previous["rows"] if r["n_drones"] not in args.sizes or r["policy"] not in measured]
    bar = tqdm(total=len(args.policies) * len(args.sizes), unit="eval", desc="swarm transfer")
    for n in args.sizes:
        env = scaled_scene(trained, n)
        if args.observed_neighbours is not None:
            env["observed_neighbours"] = args.observed_neighbours
        if args.route_planner is not None:
            env["route_planner"] = args.route_planner
        scenario, policies = policies_at(args.checkpoint, env)
        for name, policy in policies.items():
            if SHORT_OF[name] not in args.policies:
                continue
            t0 = time.perf_counter()
            m = evaluate(policy, scenario, episodes=args.episodes, seed=args.seed, progress=n >= 128)
            rows.append({"n_drones": n, **env, "policy": name, "episodes": args.episodes, "seed": args.seed,
                         **{k: m[k] for k in KEPT}, "eval_s": round(time.perf_counter() - t0, 1)})
            bar.update()
        rows.sort(key=lambda r: r["n_drones"])
        out = {"benchmark": "bench_swarm_transfer", "date": time.strftime("%Y-%m-%d %H:%M"), "checkpoint": label,
               "trained_scene": {k: getattr(trained, k) for k in ("n_drones", "n_obstacles", "world_size", "max_steps")},
               "rows": rows}
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(json.dumps(out, indent=2))  # after every size: an interrupted run keeps its sizes
    bar.close()

    print(f"\nscenes scaled from {trained.n_drones} drones / {trained.n_obstacles} obstacles / "
          f"{trained.world_size} km / {trained.max_steps} steps\n")
    print("| N | M | side km | steps | episodes | policy | success [95 % CI] | contact-steps / drone | slack share "
          "| safety rate | reach rate |\n|---:|---:|---:|---:|---:|---|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['n_drones']} | {r['n_obstacles']} | {r['world_size']} | {r['max_steps']} | {r['episodes']} | "
              f"{r['policy']} | {r['success_rate']:.2f} [{r['success_ci_low']:.2f}, {r['success_ci_high']:.2f}] | "
              f"{r['collisions_per_drone']:.3g} | {r['slack_share']:.2%} | {r['safety_rate']:.3f} | {r['reach_rate']:.3f} |")
    print(f"\nwrote {out_path}")


if __name__ == "__main__":
    main()
