"""The city policy beside the route follower behind the same shield, on its own city and on one it never saw.

    python benchmarks/bench_city.py            # writes benchmarks/out/bench_city.json
    python benchmarks/bench_city.py --out benchmarks/results/bench_city.json   # the committed reference

For each layout (the trained one, ``recipes/experiment/city.yaml``, and ``OTHER``: nine buildings of
other sizes and places with the narrow avenue between the western columns) and each seed, 100
deterministic episodes of the shipped policy (``results/city/policy.pt``, the actor alone, as
trained) and of ``GoToTargetController`` along the route (the shortest way round the buildings)
behind the run's own shield (its options, the escape included: the shield the policy flies behind),
on the same scenes: success with its Wilson 95 % interval, collisions per
drone and the share of agent-steps with slack; then each policy pooled over the seeds.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tensordict.nn import TensorDictSequential

from safe_torchrl.evaluation import evaluate
from safe_torchrl.safety import HOCBFSafetyLayer
from safe_torchrl.training import load_policy, shield_kwargs

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "out"

#: Nine buildings the policy never saw: other block sizes and places, the 0.36 km avenue between the western columns.
OTHER = [[0.30, 0.50, 0.80, 1.10], [1.16, 0.50, 1.90, 1.00], [2.80, 0.40, 3.50, 0.90],
         [0.30, 1.90, 0.80, 2.40], [1.16, 2.00, 1.80, 2.60], [2.90, 1.80, 3.60, 2.30],
         [0.40, 3.20, 0.80, 3.70], [1.70, 3.30, 2.30, 3.60], [2.90, 3.10, 3.40, 3.60]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "results" / "city" / "policy.pt"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000, 2000, 3000, 5000, 6000])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out", default=str(OUT / "bench_city.json"))
    args = ap.parse_args()
    from bench_baseline import route_follower  # (benchmarks/ is the script's own folder)

    rows = []
    for layout, env in (("trained city", None), ("unseen city", {"buildings": OTHER})):
        actor, scenario, cfg, _ = load_policy(args.checkpoint, env=env)
        follower = TensorDictSequential(route_follower(scenario), HOCBFSafetyLayer.from_scenario(scenario, **shield_kwargs(cfg)))
        for seed in args.seeds:
            for name, policy in (("MADDPG-CBF (the actor alone)", actor), ("route follower + the run's shield", follower)):
                m = evaluate(policy, scenario, episodes=args.episodes, seed=seed)
                rows.append({"layout": layout, "seed": seed, "policy": name, "episodes": args.episodes,
                             **{k: m[k] for k in ("success_rate", "success_ci_low", "success_ci_high",
                                                  "collisions_per_drone", "slack_share")}})
                r = rows[-1]
                print(f"{layout}, seed {seed}, {name}: {r['success_rate']:.2f} [{r['success_ci_low']:.2f}, "
                      f"{r['success_ci_high']:.2f}], collisions {r['collisions_per_drone']:g}", flush=True)
    print("\n| layout | policy | " + " | ".join(f"seed {s}" for s in args.seeds) + " | pooled | collisions |")
    print("|---|---|" + "---|" * len(args.seeds) + "---:|---:|")
    pooled = {}
    for layout in ("trained city", "unseen city"):
        for name in ("MADDPG-CBF (the actor alone)", "route follower + the run's shield"):
            sel = [r for r in rows if r["layout"] == layout and r["policy"] == name]
            rate = sum(r["success_rate"] * r["episodes"] for r in sel) / sum(r["episodes"] for r in sel)
            pooled[f"{layout} / {name}"] = rate
            cells = " | ".join(f"{r['success_rate']:.2f} [{r['success_ci_low']:.2f}, {r['success_ci_high']:.2f}]" for r in sel)
            print(f"| {layout} | {name} | {cells} | {rate:.3f} | {max(r['collisions_per_drone'] for r in sel):g} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M"), "checkpoint": str(Path(args.checkpoint).resolve().relative_to(ROOT))
                                          if Path(args.checkpoint).resolve().is_relative_to(ROOT) else args.checkpoint,
                                          "unseen_buildings": OTHER, "rows": rows, "pooled": pooled}, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
