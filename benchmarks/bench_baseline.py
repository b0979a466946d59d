"""The learned policy beside a greedy reference under the same shield, on the same test scenes.

    python benchmarks/bench_baseline.py        # the shipped default policy; writes benchmarks/out/bench_baseline.json

Refreshing the committed references (benchmarks/results/):

    python benchmarks/bench_baseline.py --episodes 200 --out benchmarks/results/bench_baseline.json
    python benchmarks/bench_baseline.py --seed 2000 --episodes 200 --out benchmarks/results/bench_baseline_seed2000.json
    python benchmarks/bench_baseline.py --seed 3000 --episodes 200 --out benchmarks/results/bench_baseline_seed3000.json
    python benchmarks/bench_baseline.py --seed 2718 --episodes 200 --out benchmarks/results/bench_baseline_seed2718.json
    (likewise --seed 3141, 4999, 6174, 8128, 9901, and 7213, 8461, 9337: scenes first used for the
    policies of 25 Dec)
    python benchmarks/bench_baseline.py --checkpoint results/scene_3d/policy.pt \
        --out benchmarks/results/bench_baseline_scene_3d.json
    python benchmarks/bench_baseline.py --checkpoint results/scene_large/policy.pt \
        --out benchmarks/results/bench_baseline_scene_large.json

Policies, each followed by the HOCBF layer of the run's own shield (100 deterministic test
episodes, the recipe's evaluation seed 1000): GoToTargetController (every drone flies straight at
its own target, blind to obstacles and teammates), the same with the shield's deadlock escape,
the same controller along the route round the blocking obstacles (``route_radius``, the route
observation's direction, with the scene's planner; with and without the escape; where that planner is
the graph, also along the local rule's route, without the escape),
and the trained MADDPG-CBF policy (by default the shipped one, results/default/policy.pt) as
trained and with the escape added at test time; a policy trained with the route assist also runs
with the assist removed (the learned actor alone), one trained without it with the assist added.
A ``recipes/ippo_shielded.py`` checkpoint (``--checkpoint results/shielded_ppo/ippo/policy.pt``) runs
in its own shielded env (the run's ``safety=filter`` transform, the same rows as the layer), as
trained and with the route assist removed.
For each: success with its Wilson 95 % interval, collisions, slack share, and where the drones
that did not arrive ended (failure_modes); and how fast and smoothly they got home
(evaluation.efficiency_metrics: share of drones that arrive, mean arrival and completion step,
completion time, path ratio, control effort, action rate overall and at the target, the latter
over u_max), with each policy's completion time over the route follower's ("route-following +
shield") on the episodes both solve (evaluation.completion_ratio; the learned policy's is also
written at the top level of the JSON as ``learned_completion_ratio_to_route``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tensordict.nn import TensorDictSequential

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "out"  # git-ignored; the committed references are in benchmarks/results/

from safe_torchrl.training import load_policy, make_env, shield_kwargs, trained_with_ppo
from safe_torchrl.assist import RouteAssist
from safe_torchrl.baselines import GoToTargetController
from safe_torchrl.evaluation import EFFICIENCY_METRICS, completion_ratio, evaluate, failure_modes
from safe_torchrl.safety import HOCBFSafetyLayer


ROUTE = "route-following + shield"  # the reference of the completion-time ratios
LOCAL_ROUTE = "route-following, local rule + shield"  # beside it where the scene's route is the graph's
LEARNED = "MADDPG-CBF (shipped)"


def _cell(value, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def compare(policies: dict, scenario, episodes: int, seed: int, reference: str = ROUTE, envs=None) -> dict:
    """Evaluate every policy on the same test scenes; print and return success, collisions, slack, failure
    classes, the efficiency metrics and the completion-time ratio to ``reference`` on the episodes both solve.

    ``envs``: name → the env to evaluate that policy in, for a policy whose shield is the env's (``make_env`` of
    a ``safety=filter`` run); the others run in evaluate's plain env of ``scenario``."""
    rows, solved, completion = {}, {}, {}
    for name, policy in policies.items():
        env = (envs or {}).get(name)
        m = evaluate(policy, scenario, episodes=episodes, seed=seed, env=env, record=True)
        rows[name] = {k: m[k] for k in ("success_rate", "success_ci_low", "success_ci_high",
                                         "collisions_per_drone", "slack_share", *EFFICIENCY_METRICS)}
        rows[name]["failure_modes"] = failure_modes(m["trajectories"], scenario)
        solved[name] = [bool(x) for x in m["per_episode"]["success"]]
        completion[name] = m["per_episode"]["completion_step"]
        print(f"{name}: success {m['success_rate']:.2f}", flush=True)
    for name, row in rows.items():  # on the episodes both solve (success: all home, no contact)
        both = [a and b for a, b in zip(solved[name], solved[reference])] if reference in rows else []
        ratio = completion_ratio(completion[name], completion[reference], both) if both else None
        row["completion_ratio_to_route"], row["completion_ratio_episodes"] = ratio, sum(both)
    classes = list(next(iter(rows.values()))["failure_modes"])
    print(f"\n{episodes} test episodes (seed {seed}), {scenario.n_drones} drones each; drones by where they ended:\n")
    print("| policy | success [95 % CI] | collisions / drone | slack share | " + " | ".join(classes) + " |")
    print("|---|---|---:|---:|" + "---:|" * len(classes))
    for name, r in rows.items():
        print(f"| {name} | {r['success_rate']:.2f} [{r['success_ci_low']:.2f}, {r['success_ci_high']:.2f}] | "
              f"{r['collisions_per_drone']:.3g} | {_cell(r['slack_share'], '.4%')} | "  # None: no shield
              + " | ".join(str(r["failure_modes"][c]) for c in classes) + " |")
    print(f"\nHow fast and smoothly (dt = {scenario.dt} s, u_max = {scenario.u_max} km/s²); completion over "
          f"{reference!r} on the episodes both solve (their count):\n")
    print("| policy | drones arrive | arrival step | completion step | completion s | completion / route (n) "
          "| path ratio | effort km²/s³ | action rate km/s² | at target km/s² | at target / u_max |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, r in rows.items():
        print(f"| {name} | {r['arrival_share']:.3f} | {_cell(r['arrival_step_mean'], '.1f')} | "
              f"{_cell(r['completion_step_mean'], '.1f')} | {_cell(r['completion_time_mean_s'], '.1f')} | "
              f"{_cell(r['completion_ratio_to_route'], '.3f')} ({r['completion_ratio_episodes']}) | "
              f"{_cell(r['path_ratio_mean'], '.3f')} | {_cell(r['control_effort_mean'], '.3g')} | "
              f"{_cell(r['action_rate_mean'], '.3g')} | {_cell(r['action_rate_at_target_mean'], '.3g')} | "
              f"{_cell(r['action_rate_at_target_per_umax'], '.3f')} |")
    return rows


def route_follower(scenario) -> GoToTargetController:
    """GoToTargetController along the route, with the route radii the route observation of ``scenario`` uses."""
    routed = scenario.replace(observation="route")
    return GoToTargetController.from_scenario(scenario, route_radius=routed.route_radius,
                                              route_team_radius=routed.route_team_radius)


def load_shielded_policy(path, ppo_allowed: bool = False):
    """(actor, scenario, training config) of a checkpoint whose actor ends in the safety layer or, with
    ``ppo_allowed``, of a ``recipes/ippo_shielded.py`` one trained behind the env's shield (``safety=filter``),
    whose actor has no layer: it is evaluated in the run's own shielded env."""
    actor, scenario, cfg, _ = load_policy(path)
    if ppo_allowed and trained_with_ppo(cfg):
        if cfg.safety != "filter":
            raise SystemExit(f"{path} was trained with safety={cfg.safety}: the comparison is behind the same shield")
    elif not isinstance(actor[-1], HOCBFSafetyLayer):
        raise SystemExit(f"{path} was not trained with safety=hocbf (its actor ends in {type(actor[-1]).__name__})")
    return actor, scenario, cfg


def load_hocbf_policy(path):
    """(actor, scenario, training config) of a checkpoint whose actor ends in the safety layer."""
    return load_shielded_policy(path)


def checkpoint_label(path) -> str:
    """The checkpoint's path relative to the repository when it is inside it (as JSON metadata)."""
    resolved = Path(path).resolve()
    return str(resolved.relative_to(ROOT)) if resolved.is_relative_to(ROOT) else str(path)


def write(rows: dict, path, **meta) -> None:
    out = {"date": time.strftime("%Y-%m-%d %H:%M"), **meta, "policies": rows}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(out, indent=2))
    print(f"\nwrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "results" / "default" / "policy.pt"),
                    help="a run's checkpoint whose actor ends in the HOCBF layer (default: the shipped default policy)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--assist", type=float, nargs=2, default=[15.0, 60.0],
                    help="(θ0, θ1) of the '+ route assist at test' row, for a policy trained without it")
    ap.add_argument("--escape", type=float, default=0.1, help="escape_distance of the '+ escape' rows, km")
    ap.add_argument("--out", default=str(OUT / "bench_baseline.json"),
                    help="default benchmarks/out/bench_baseline.json; the references: benchmarks/results/bench_baseline*.json")
    args = ap.parse_args()

    actor, scenario, cfg = load_shielded_policy(args.checkpoint, ppo_allowed=True)
    ppo = trained_with_ppo(cfg)

    def shielded(nominal, escape):  # the run's own shield, the escape as given
        kwargs = {**shield_kwargs(cfg), "escape_distance": escape}
        return TensorDictSequential(nominal, HOCBFSafetyLayer.from_scenario(scenario, **kwargs))

    greedy, route = GoToTargetController.from_scenario(scenario), route_follower(scenario)
    policies = {
        "greedy + shield": shielded(greedy, None),
        "greedy + shield + escape": shielded(greedy, args.escape),
        "route-following + shield": shielded(route, None),
        "route-following + shield + escape": shielded(route, args.escape),
    }
    if route.route_planner == "graph":  # the local rule beside the graph it replaced
        policies[LOCAL_ROUTE] = shielded(route_follower(scenario.replace(route_planner="local")), None)
    controllers = len(policies)
    learned_name = f"{cfg.algorithm.upper()} behind the shield (shipped)" if ppo else LEARNED
    policies[learned_name] = actor
    if not ppo:
        policies[f"{LEARNED} + escape at test"] = shielded(actor[:-1], args.escape)
    learned = [m for m in actor if not isinstance(m, RouteAssist)]
    if len(learned) < len(actor):  # what the learned actor does alone, and what the assist adds
        policies[f"{learned_name}, route assist removed at test"] = TensorDictSequential(*learned)
    elif scenario.observation == "route" and not ppo:
        policies[f"{LEARNED} + route assist at test"] = TensorDictSequential(
            *learned[:-1], RouteAssist.from_scenario(scenario, blend=tuple(args.assist)), learned[-1])
    # a PPO policy's shield is the env's, as trained (safety=filter): the same layer's rows, in a transform
    envs = {name: make_env(cfg, scenario, args.episodes, args.seed) for name in list(policies)[controllers:]} if ppo else {}
    rows = compare(policies, scenario, args.episodes, args.seed, envs=envs)
    learned = {"policy": learned_name, "reference": ROUTE, "ratio": rows[learned_name]["completion_ratio_to_route"],
               "episodes": rows[learned_name]["completion_ratio_episodes"]}
    print(f"\n{learned_name} completion time / {ROUTE}'s on the {learned['episodes']} episodes both solve: "
          f"{_cell(learned['ratio'], '.3f')}")
    write(rows, args.out, checkpoint=checkpoint_label(args.checkpoint), episodes=args.episodes, seed=args.seed,
          escape_distance=args.escape, learned_completion_ratio_to_route=learned)


if __name__ == "__main__":
    main()
