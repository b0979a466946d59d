"""A trained policy and the greedy reference behind the same shield with faster barrier poles.

    python benchmarks/probe_poles.py       # writes benchmarks/results/probe_poles.json

Re-evaluates a saved policy's *nominal* action (everything before its safety layer) behind
HOCBFSafetyLayers that differ from the run's own only in their poles, beside
GoToTargetController behind the same shields (no escape, as in bench_baseline's first row), on
the recipe's 100 test scenes. The default checkpoint is the heading-frame policy trained with
poles 0.2 (results/checkpoints/heading_poles02_seed0.pt): it is how the slow approach behind
poles 0.2 was found, before any run was trained with faster ones.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tensordict.nn import TensorDictSequential

ROOT = Path(__file__).resolve().parents[1]

from bench_baseline import checkpoint_label, compare, load_hocbf_policy, write
from safe_torchrl.training import shield_kwargs
from safe_torchrl.baselines import GoToTargetController
from safe_torchrl.safety import HOCBFSafetyLayer


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=str(ROOT / "results" / "checkpoints" / "heading_poles02_seed0.pt"))
    ap.add_argument("--poles", type=float, nargs="+", default=[0.2, 0.3, 0.4], help="both poles, 1/s")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "probe_poles.json"))
    args = ap.parse_args()

    actor, scenario, cfg = load_hocbf_policy(args.checkpoint)
    greedy = GoToTargetController.from_scenario(scenario)
    policies = {}
    for pole in args.poles:
        kwargs = {**shield_kwargs(cfg), "poles": (pole, pole)}
        policies[f"greedy, poles {pole}"] = TensorDictSequential(
            greedy, HOCBFSafetyLayer.from_scenario(scenario, **{**kwargs, "escape_distance": None}))
        policies[f"trained policy, poles {pole}"] = TensorDictSequential(
            actor[:-1], HOCBFSafetyLayer.from_scenario(scenario, **kwargs))
    rows = compare(policies, scenario, args.episodes, args.seed)
    write(rows, args.out, checkpoint=checkpoint_label(args.checkpoint), episodes=args.episodes, seed=args.seed,
          poles=args.poles)


if __name__ == "__main__":
    main()
