"""Why the drones that fail do not get home: held at a vertex of the safe set, or still on their way.

    python benchmarks/probe_held.py       # the shipped default policy, test (1000) and validation (2000) scenes;
                                          # writes benchmarks/out/probe_held.json
    python benchmarks/probe_held.py --checkpoint runs/X/checkpoints/last.pt   # any run's policy (HOCBF layer)
    python benchmarks/probe_held.py --out benchmarks/results/probe_held.json  # refreshes the committed reference

For every drone not within ζ of its target at the last step of a deterministic test episode, its
last nominal action (the actor's, before the shield) and executed safe action, in units of u_max,
and its gap to the nearest obstacle and teammate safety distances. A drone is *held* when the
actor still pushes (‖u_nom‖ > 0.5 u_max) and the shield lets nothing through (‖u_safe‖ < 0.05
u_max): two barriers meet at its position, the QP's solution is their vertex, and its Jacobian
there is zero for a whole cone of nominal actions — the actor pushes at its target and nothing
moves. Per seed: success, the drones not home, how many of them are held and by what (two
obstacles, an obstacle and a teammate, teammates only, one obstacle, no barrier), and one row per
drone.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "out"  # git-ignored; the committed reference is in benchmarks/results/

from bench_baseline import checkpoint_label, load_hocbf_policy, write
from safe_torchrl.evaluation import barrier_gaps, evaluate


def failing_drones(trajectories: dict, scenario, touch: float = 0.01) -> list:
    """One row per drone away from its target at the last step (``touch``: km from a barrier that counts as on it)."""
    tr, sc = trajectories, scenario
    rows = []
    final = tr["target_distance"][:, -1]  # [E, N]
    gaps_obs, gaps_team = barrier_gaps(tr, sc)
    for e, i in zip(*np.nonzero(final > sc.target_tolerance)):
        p = tr["positions"][e, -1]
        obstacle_gap, team_gap = gaps_obs[e, i], gaps_team[e, i]  # (its own entry is +inf)
        nominal = float(np.linalg.norm(tr["nominal_actions"][e, -1, i])) / sc.u_max
        to_target = (tr["targets"][e, i] - p[i]) / final[e, i]
        cos = float(tr["nominal_actions"][e, -1, i] @ to_target) / max(nominal * sc.u_max, 1e-12)
        safe = float(np.linalg.norm(tr["actions"][e, -1, i])) / sc.u_max
        rows.append({"episode": int(e), "drone": int(i), "distance": float(final[e, i]), "nominal": nominal, "safe": safe,
                     "nominal_angle_to_target_deg": float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))),
                     "speed": float(np.linalg.norm(tr["velocities"][e, -1, i])),
                     "obstacle_gap": float(obstacle_gap.min(initial=np.inf)), "team_gap": float(team_gap.min(initial=np.inf)),
                     "touching_obstacles": int((obstacle_gap < touch).sum()), "touching_teammates": int((team_gap < touch).sum()),
                     "held": nominal > 0.5 and safe < 0.05})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "results" / "default" / "policy.pt"),
                    help="a run's checkpoint whose actor ends in the HOCBF layer (default: the shipped default policy)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000, 2000])
    ap.add_argument("--out", default=str(OUT / "probe_held.json"),
                    help="default benchmarks/out/probe_held.json; the reference: benchmarks/results/probe_held.json")
    args = ap.parse_args()
    torch.set_num_threads(2)
    actor, scenario, _ = load_hocbf_policy(args.checkpoint)
    results = {}
    for seed in args.seeds:
        m = evaluate(actor, scenario, episodes=args.episodes, seed=seed, record=True)
        rows = failing_drones(m["trajectories"], scenario)
        held = [r for r in rows if r["held"]]
        by = {"two obstacles": sum(r["touching_obstacles"] >= 2 for r in held),
              "obstacle and teammate": sum(r["touching_obstacles"] == 1 and r["touching_teammates"] >= 1 for r in held),
              "teammates only": sum(r["touching_obstacles"] == 0 and r["touching_teammates"] >= 1 for r in held),
              "one obstacle only": sum(r["touching_obstacles"] == 1 and r["touching_teammates"] == 0 for r in held),
              "no barrier": sum(r["touching_obstacles"] + r["touching_teammates"] == 0 for r in held)}
        results[str(seed)] = {"success_rate": m["success_rate"], "failing_drones": len(rows), "held": len(held),
                              "held_by": by, "drones": rows}
        print(f"\nseed {seed}: success {m['success_rate']:.2f}; {len(rows)} drones not home, {len(held)} of them held "
              f"({', '.join(f'{k}: {v}' for k, v in by.items())})")
        print("| episode | drone | distance (km) | ‖u_nom‖/u_max | u_nom's angle to the target | ‖u_safe‖/u_max | speed (km/s) | obstacle gap | teammate gap | held |")
        print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
        for r in rows:
            print(f"| {r['episode']} | {r['drone'] + 1} | {r['distance']:.2f} | {r['nominal']:.2f} | "
                  f"{r['nominal_angle_to_target_deg']:.0f}° | {r['safe']:.2f} | {r['speed']:.3f} | "
                  f"{r['obstacle_gap']:.2f} | {r['team_gap']:.2f} | {'yes' if r['held'] else ''} |")
    write(results, args.out, checkpoint=checkpoint_label(args.checkpoint), episodes=args.episodes)


if __name__ == "__main__":
    main()
