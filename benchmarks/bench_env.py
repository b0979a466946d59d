"""Env-steps per second (steps × envs) of MultiDroneEnv vs the PettingZoo twin, in one run.

    python benchmarks/bench_env.py            # full table, writes benchmarks/out/bench_env.json
    python benchmarks/bench_env.py --quick    # a few seconds (same file)
    python benchmarks/bench_env.py --out benchmarks/results/bench_env.json   # refreshes the committed reference

Scene: 3 drones, 2 obstacles, 2-D (``DroneScenario()``), with its default route observation (on the
graph route), the same on the local rule, and the paper's (``--observations``), each beside the
PettingZoo twin of the same scene.
Then ``MultiDroneEnv`` alone at swarm sizes N = 3 … 256 (``--sizes``; 8 scenes each, the density
of the 64-drone / 40-obstacle / 10 km scene: M = round(0.625 N), side 10·√(N/64) km), with the
paper's and the default route observation (the route only up to ``--route-max`` drones), in
agent-steps per second (steps × scenes × N). Where a drone sees more than
``route.SQUARING_MAX`` discs, the route is also timed with the blocking cluster found by squaring
the link matrix (the small-scene method, O(K³ log K) per drone) beside the default growth from the
nearest disc (the same directions).
Both paths are driven the way a TorchRL collector drives them (``step_and_maybe_reset``), with a
fixed random action so the policy costs nothing. Medians over repeats; this machine is shared
and noisy, so read the ratios, measured side by side, rather than the absolute numbers.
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

from bench_swarm_shield import swarm_scene  # the swarm benchmarks' one density rule
from safe_torchrl.envs import DroneScenario, MultiDroneEnv, MultiDroneParallelEnv
from safe_torchrl.envs import route

OUT = Path(__file__).resolve().parent / "out"  # git-ignored; the committed reference is in benchmarks/results/


#: The first table's scenes: the default one (its route observation on the graph route), the same on the local
#: rule, and with the paper's observation.
FIRST_TABLE = {"route": {}, "route-local": {"route_planner": "local"}, "paper": {"observation": "paper"}}


def steps_per_second(env, steps: int, repeats: int) -> float:
    td = env.reset()
    action = env.full_action_spec.rand()
    td.update(action)
    for _ in range(10):  # warm-up
        _, td = env.step_and_maybe_reset(td)
        td.update(action)
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            _, td = env.step_and_maybe_reset(td)
            td.update(action)
        rates.append(steps * env.batch_size.numel() / (time.perf_counter() - start))
    return statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--sizes", type=int, nargs="*", default=[3, 8, 16, 32, 64, 128, 256],
                        help="swarm sizes of the second table (none: skip it)")
    parser.add_argument("--route-max", type=int, default=64, help="largest N measured with the route observation")
    parser.add_argument("--no-squaring", action="store_true", help="skip the squaring-closure comparison")
    parser.add_argument("--no-pettingzoo", action="store_true", help="skip the first table (3 drones, PettingZoo twin)")
    parser.add_argument("--observations", nargs="+", choices=list(FIRST_TABLE), default=list(FIRST_TABLE),
                        help="the first table's observations (route: the default scene's, on its graph route; "
                             "route-local: the same on the local rule)")
    parser.add_argument("--out", default=str(OUT / "bench_env.json"),
                        help="default benchmarks/out/bench_env.json; the reference: benchmarks/results/bench_env.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    batches = [1, 64, 1024] if args.quick else [1, 64, 1024, 8192]
    repeats = 3 if args.quick else 5
    rows = []
    for observation in ([] if args.no_pettingzoo else args.observations):
        sc = DroneScenario(**FIRST_TABLE[observation])  # 3 drones, 2 obstacles, 2-D
        for b in batches:
            steps = max(20, min(2000, 200_000 // b)) // (4 if args.quick else 1)
            rate = steps_per_second(MultiDroneEnv(sc, num_envs=b, seed=0), steps, repeats)
            rows.append({"path": "MultiDroneEnv", "observation": observation, "batch": b, "env_steps_per_s": rate})
            print(f"MultiDroneEnv {observation:<11s} B={b:<5d} {rate:>12,.0f} env-steps/s", flush=True)

        from torchrl.envs import PettingZooWrapper

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pz = PettingZooWrapper(MultiDroneParallelEnv(sc, seed=0), use_mask=False)
            pz_rate = steps_per_second(pz, 100 if args.quick else 400, repeats)
        rows.append({"path": "PettingZooWrapper(MultiDroneParallelEnv)", "observation": observation, "batch": 1,
                     "env_steps_per_s": pz_rate})
        print(f"PettingZoo twin {observation:<11s} B=1 {pz_rate:>12,.0f} env-steps/s", flush=True)
    if rows:
        print("\n| observation | path | batch | env-steps/s | × PettingZoo path |\n|---|---|---:|---:|---:|")
        for r in rows:
            pz_rate = next(x["env_steps_per_s"] for x in rows if x["observation"] == r["observation"]
                           and x["path"].startswith("PettingZoo"))
            print(f"| {r['observation']} | {r['path']} | {r['batch']} | {r['env_steps_per_s']:,.0f} | "
                  f"{r['env_steps_per_s'] / pz_rate:,.0f}× |")
    swarm = []
    for n in args.sizes:
        variants = [("paper", None)]
        if n <= args.route_max:
            variants.append(("route", None))
            if swarm_scene(n).n_obstacles + n - 1 > route.SQUARING_MAX and not args.no_squaring:  # side by side
                variants.append(("route", "squaring"))
        for observation, closure in variants:
            scene = swarm_scene(n, max_steps=10_000, observation=observation)
            steps = max(5, 2000 // n) // (4 if args.quick else 1) + 1
            default_max = route.SQUARING_MAX
            route.SQUARING_MAX = 10**9 if closure == "squaring" else default_max
            try:
                rate = steps_per_second(MultiDroneEnv(scene, num_envs=8, seed=0), steps, repeats) * n
            finally:
                route.SQUARING_MAX = default_max
            reset_s = None
            if closure is None:  # building one scene and its first reset, as a user does (median of 3)
                times = []
                for _ in range(3):
                    start = time.perf_counter()
                    MultiDroneEnv(scene, num_envs=1, seed=1).reset()
                    times.append(time.perf_counter() - start)
                reset_s = statistics.median(times)
            swarm.append({"n_drones": n, "n_obstacles": scene.n_obstacles, "world_size": scene.world_size,
                          "observation": observation if closure is None else f"{observation} ({closure} closure)",
                          "agent_steps_per_s": rate, "reset_s": reset_s})
            print(f"MultiDroneEnv N={n:<4d} {swarm[-1]['observation']:<26s} {rate:>12,.0f} agent-steps/s", flush=True)
    if swarm:
        print("\n| N | M | side km | observation | agent-steps/s | µs per agent-step | one scene: build + reset (s) |\n"
              "|---:|---:|---:|---|---:|---:|---:|")
        for r in swarm:
            reset = "" if r["reset_s"] is None else f"{r['reset_s']:.2f}"
            print(f"| {r['n_drones']} | {r['n_obstacles']} | {r['world_size']:.1f} | {r['observation']} | "
                  f"{r['agent_steps_per_s']:,.0f} | {1e6 / r['agent_steps_per_s']:.1f} | {reset} |")
    result = {
        "benchmark": "bench_env",
        "scenario": DroneScenario().to_dict(),
        "torch": torch.__version__,
        "threads": args.threads,
        "cpu": platform.processor() or platform.machine(),
        "quick": args.quick,
        "rows": rows,
        "swarm": swarm,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
