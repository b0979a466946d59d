"""The shield on swarms: contacts, slack and its cost per agent-step from 3 to 64 drones.

    python benchmarks/bench_swarm_shield.py            # writes benchmarks/out/bench_swarm_shield.json
    python benchmarks/bench_swarm_shield.py --quick    # N up to 16
    python benchmarks/bench_swarm_shield.py --out benchmarks/results/bench_swarm_shield.json
    python benchmarks/bench_swarm_shield.py --sizes 64 128 256 512 1024 --bounds 8 --envs 2 --steps 30 \
        --out benchmarks/results/bench_swarm_shield_1024.json      # the floor's rows up to 1,024 drones

The default shield (discrete-time rows; every teammate and obstacle in the rows, or
``max_neighbours = max_obstacles = 8`` as a floor) on MultiDroneEnv at N = 3 … 256 drones, with M = round(0.625·N) obstacles (40 at 64) and
the world's side scaled with √N (10 km at 64 drones, 20 km at 256), so that the density stays that of the
64-drone, 40-obstacle, 10 km scene; margin 0; safe starts; nominal actions random (2× the box)
or adversarial (5× thrust at the nearest obstacle / at the swarm's centre); 8 scenes × 60 steps
per cell, one thread. Reports contact-steps, the share of agent-steps with slack, uncertified
QPs, and the shield's wall time per agent-step (``HOCBFSafetyLayer.solve_seconds``, medians
over the three nominals) with its ratio to the smallest N measured (``--sizes``; ``--bounds`` picks the row
sets, ``none`` for every body).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
from pathlib import Path

import torch
from tqdm import tqdm

from safe_torchrl.envs import DroneScenario, MultiDroneEnv
from safe_torchrl.safety import HOCBFSafetyTransform
from safe_torchrl.testing.invariance import POLICIES

OUT = Path(__file__).resolve().parent / "out"
#: max_neighbours = max_obstacles: None (every body) or a floor (the rows keep every body that could matter)
BOUNDS = (None, 8)


def swarm_scene(n: int, **fields) -> DroneScenario:
    """N drones at the density of the 64-drone / 40-obstacle / 10 km scene (M = round(0.625 N), side
    10·√(N/64) km), with any other DroneScenario ``fields``; bench_env and bench_qp use it too."""
    return DroneScenario(n_drones=n, n_obstacles=round(0.625 * n), world_size=10.0 * math.sqrt(n / 64), **fields)


def scene(n: int) -> DroneScenario:
    return swarm_scene(n, barrier_margin=0.0, max_steps=60, observation="paper")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="swarm sizes (default 3 … 256; --quick 3 … 16)")
    parser.add_argument("--bounds", nargs="+", default=None, help="row sets: none (every body) and/or floors k (default none 8)")
    parser.add_argument("--out", default=str(OUT / "bench_swarm_shield.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    sizes = tuple(args.sizes) if args.sizes else (3, 8, 16) if args.quick else (3, 8, 16, 32, 64, 128, 256)
    bounds = BOUNDS if args.bounds is None else tuple(None if b == "none" else int(b) for b in args.bounds)
    rows = []
    cells = [(n, p, k) for k in bounds for n in sizes for p in POLICIES]
    for n, policy, k in tqdm(cells, desc="cells"):
        sc = scene(n).replace(max_steps=args.steps)
        shield = HOCBFSafetyTransform.from_scenario(sc, escape_distance=None, differentiable=False,
                                                    max_neighbours=k, max_obstacles=k)
        env = MultiDroneEnv(sc, num_envs=args.envs, seed=3).append_transform(shield)
        with torch.no_grad():
            td = env.rollout(args.steps, POLICIES[policy](sc))
        info, diag = td["next", "agents", "info"], td["next", "agents", "shield"]
        contact = info["collision_team"] | info["collision_obstacle"]
        steps = contact.numel()
        rows.append({"rows_bound": k, "n_drones": n, "n_obstacles": sc.n_obstacles, "world_size": sc.world_size, "policy": policy,
                     "agent_steps": steps, "contact_steps": int(contact.sum()),
                     "slack_share": float((diag["slack"] > 0).float().mean()), "qp_not_ok": int((~diag["qp_ok"]).sum()),
                     "shield_us_per_agent_step": shield.layer.solve_seconds / steps * 1e6})
    print(f"\n| rows | N | M | world (km) | agent-steps | contact-steps | slack | uncertified | shield µs / agent-step | "
          f"vs N = {sizes[0]} |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    summary = []
    for k in bounds:
        cost = {n: statistics.median(r["shield_us_per_agent_step"] for r in rows if r["n_drones"] == n
                                     and r["rows_bound"] == k) for n in sizes}
        for n in sizes:
            sel = [r for r in rows if r["n_drones"] == n and r["rows_bound"] == k]
            s = {"rows_bound": k, "n_drones": n, "n_obstacles": sel[0]["n_obstacles"], "world_size": sel[0]["world_size"],
                 "agent_steps": sum(r["agent_steps"] for r in sel), "contact_steps": sum(r["contact_steps"] for r in sel),
                 "slack_share": statistics.mean(r["slack_share"] for r in sel),
                 "qp_not_ok": sum(r["qp_not_ok"] for r in sel), "shield_us_per_agent_step": cost[n],
                 "vs_smallest": cost[n] / cost[sizes[0]]}
            summary.append(s)
            name = "every body" if k is None else f"k = {k} (floor)"
            print(f"| {name} | {n} | {s['n_obstacles']} | {s['world_size']:.2f} | {s['agent_steps']:,} | "
                  f"{s['contact_steps']} | {s['slack_share']:.3%} | {s['qp_not_ok']} | "
                  f"{s['shield_us_per_agent_step']:.1f} | {s['vs_smallest']:.2f}× |")
    out = {"benchmark": "bench_swarm_shield", "envs": args.envs, "steps": args.steps, "quick": args.quick,
           "torch": torch.__version__, "cpu": platform.processor() or platform.machine(), "summary": summary,
           "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
