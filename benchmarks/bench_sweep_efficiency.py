"""How fast and smoothly the paper sweep's policies get home, beside hand-written controllers behind the same shield.

    python benchmarks/bench_sweep_efficiency.py     # the shipped seed-0 policies (results/paper_sweep/policies/);
                                                    # writes benchmarks/out/bench_sweep_efficiency.json

Refreshing the committed reference (benchmarks/results/):

    python benchmarks/bench_sweep_efficiency.py --out benchmarks/results/bench_sweep_efficiency.json

For each initialisation (SI: ``*_safe_seed0.pt``, UI: ``*_unsafe_seed0.pt``, whose scene has env.init=unsafe)
the six seed-0 policies of ``python recipes/maddpg_cbf.py +experiment=paper_sweep`` ({MADDPG, IDDPG} × {CBF
layer, CBF filter, no shield}) run as ``recipes/evaluate.py`` runs them: each actor from ``load_policy`` in the
env ``make_env`` builds from its config, so a ``safety=filter`` policy has the env's shield and a ``safety=none``
one none. Beside them, GoToTargetController flying straight at its target ("greedy") and along the route round
the blocking obstacles ("route-following"), both followed by the HOCBF layer of the MADDPG-CBF policy's own
shield. All eight run the same deterministic test episodes (the recipe's evaluation seed 1000). For each:
success with its Wilson 95 % interval, collisions, slack share, where the drones that did not arrive ended
(failure_modes), the efficiency metrics (evaluation.EFFICIENCY_METRICS: share of drones that arrive, mean arrival
and completion step, completion time, path ratio, control effort, action rate overall and at the target, the
latter over u_max) and the completion time over the route follower's on the episodes both solve
(evaluation.completion_ratio). The tables are read in docs/paper_reproduction.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "out"  # git-ignored; the committed references are in benchmarks/results/

from bench_baseline import ROUTE, _cell, checkpoint_label, compare, route_follower, write
from safe_torchrl.baselines import GoToTargetController
from safe_torchrl.safety import HOCBFSafetyLayer
from safe_torchrl.training import load_policy, make_env, shield_kwargs

# file stem (before _<init>_seed0) → the row's name, in the order of the paper_reproduction.md tables
LEARNED = {"maddpg_cbf": "MADDPG-CBF", "iddpg_cbf": "IDDPG-CBF", "maddpg": "MADDPG", "iddpg": "IDDPG",
           "maddpg_filter": "MADDPG + CBF filter", "iddpg_filter": "IDDPG + CBF filter"}
INITS = {"safe": "SI", "unsafe": "UI"}


def sweep_policies(folder: Path, init: str, episodes: int, seed: int):
    """(policies, envs, scenario, checkpoints) of one initialisation: the six learned policies, each in the env its
    run builds (make_env), and the two hand-written controllers behind the MADDPG-CBF run's shield."""
    policies, envs, checkpoints, scenario, cbf_cfg = {}, {}, {}, None, None
    for stem, name in LEARNED.items():
        path = folder / f"{stem}_{init}_seed0.pt"
        actor, sc, cfg, _ = load_policy(path)
        if cfg.env.init != init:  # a misnamed file would put a policy among the other initialisation's scenes
            raise SystemExit(f"{path} was trained with env.init={cfg.env.init}, not {init}")
        if scenario is None:
            scenario, cbf_cfg = sc, cfg
        elif sc != scenario:  # the comparison needs every policy on the same test scenes
            raise SystemExit(f"{path}'s scene differs from {folder / f'maddpg_cbf_{init}_seed0.pt'}'s")
        policies[name], envs[name] = actor, make_env(cfg, sc, episodes, seed)
        checkpoints[name] = checkpoint_label(path)
    layer = lambda: HOCBFSafetyLayer.from_scenario(scenario, **shield_kwargs(cbf_cfg))  # noqa: E731
    hand_written = {"greedy + shield": TensorDictSequential(GoToTargetController.from_scenario(scenario), layer()),
                    ROUTE: TensorDictSequential(route_follower(scenario), layer())}
    return {**hand_written, **policies}, envs, scenario, checkpoints


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policies", default=str(ROOT / "results" / "paper_sweep" / "policies"),
                    help="folder of <algorithm>_<init>_seed0.pt (default: the shipped paper_sweep policies)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000, help="the runs' test seed")
    ap.add_argument("--out", default=str(OUT / "bench_sweep_efficiency.json"),
                    help="default benchmarks/out/bench_sweep_efficiency.json; the reference: "
                         "benchmarks/results/bench_sweep_efficiency.json")
    args = ap.parse_args()
    torch.set_num_threads(1)  # as the sweep's runs; the timings here are not the point

    results, checkpoints = {}, {}
    for init, label in INITS.items():
        print(f"\n## {label} ({init} initialisation)\n", flush=True)
        policies, envs, scenario, checkpoints[init] = sweep_policies(Path(args.policies), init, args.episodes,
                                                                    args.seed)
        results[init] = compare(policies, scenario, args.episodes, args.seed, envs=envs)

    # the form of the docs/paper_reproduction.md tables
    print("\n| init | policy | success [95 % CI] | drones arriving | completion / route-following (episodes) "
          "| path / straight line | control effort km²/s³ | action rate at target / u_max |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for init, rows in results.items():
        for name, r in rows.items():
            print(f"| {INITS[init]} | {name} | {r['success_rate']:.2f} [{r['success_ci_low']:.2f}, "
                  f"{r['success_ci_high']:.2f}] | {r['arrival_share']:.3f} | "
                  f"{_cell(r['completion_ratio_to_route'], '.3f')} ({r['completion_ratio_episodes']}) | "
                  f"{_cell(r['path_ratio_mean'], '.3f')} | {_cell(r['control_effort_mean'], '.3g')} | "
                  f"{_cell(r['action_rate_at_target_per_umax'], '.3f')} |")
    write(results, args.out, episodes=args.episodes, seed=args.seed, reference=ROUTE,
          shield="the MADDPG-CBF policy's (its config's shield.*) for the hand-written controllers",
          checkpoints=checkpoints)


if __name__ == "__main__":
    main()
