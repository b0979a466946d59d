"""Forward invariance of the shield at scale: contacts and slack share over >= 1e6 agent-steps.

    python benchmarks/bench_invariance.py            # writes benchmarks/out/bench_invariance.json
    python benchmarks/bench_invariance.py --quick    # 32 scenes per cell (same file)
    python benchmarks/bench_invariance.py --out benchmarks/results/bench_invariance.json   # refreshes the committed reference

Safe starts, nominal actions random (2× the box) or adversarial (5× thrust at the nearest
obstacle / at the swarm's centre), 2-D and 3-D, 3 and 8 drones: the grid of
``safe_torchrl.testing.invariance``, run with the paper's observation (the shield does not read
it, and it is the cheapest to compute). The shield is a HOCBFSafetyTransform on MultiDroneEnv,
stepped as written (ZOH, real bounds). Every shield starts from the continuous-time rows at poles
0.2 /s without the escape (``BASE``: the layer's defaults when the reference was measured) and
changes only what its row names: the discrete-time rows (today's default); the two ways of sharing a teammate pair's condition, ``velocity`` and ``reciprocal`` (the
paper's split); the deadlock escape (``+escape``, ``escape_distance=0.1``); faster poles, 0.3 and
0.4 /s (the drones may close in on a barrier faster, so the discrete step's overshoot grows), with
and without the escape. The discrete rows at poles 0.4 with the escape are the recipe's shield. Measured per cell:
agent-steps, contacts (teammate / obstacle), the share of agent-steps whose QP needed slack, the
largest slack and the QPs the solver did not certify; and the same summed per shield.
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import time
from pathlib import Path

import torch

from safe_torchrl.envs import MultiDroneEnv
from safe_torchrl.safety import HOCBFSafetyTransform
from safe_torchrl.testing.invariance import POLICIES, SCENES  # one definition of the grid

#: What every row's shield has unless it says otherwise (not written into the rows).
BASE = dict(poles=(0.2, 0.2), escape_distance=None, rows="continuous")
CONFIGS = {
    "velocity": dict(team_mode="velocity"),
    "velocity+escape": dict(team_mode="velocity", escape_distance=0.1),
    "reciprocal": dict(team_mode="reciprocal"),
    # faster barrier poles (the recipe's shield.poles): drones may close in on a barrier faster
    "velocity, poles 0.3": dict(team_mode="velocity", poles=(0.3, 0.3)),
    "velocity+escape, poles 0.3": dict(team_mode="velocity", escape_distance=0.1, poles=(0.3, 0.3)),
    "velocity, poles 0.4": dict(team_mode="velocity", poles=(0.4, 0.4)),
    "velocity+escape, poles 0.4 (the recipe's shield before the discrete rows)": dict(
        team_mode="velocity", escape_distance=0.1, poles=(0.4, 0.4)),
    "discrete rows": dict(rows="discrete"),
    "discrete rows+escape, poles 0.4 (the recipe's shield)": dict(rows="discrete", escape_distance=0.1, poles=(0.4, 0.4)),
}

OUT = Path(__file__).resolve().parent / "out"  # git-ignored; the committed reference is in benchmarks/results/


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", default=str(OUT / "bench_invariance.json"),
                        help="default benchmarks/out/bench_invariance.json; the reference: "
                             "benchmarks/results/bench_invariance.json")
    args = parser.parse_args()
    torch.set_num_threads(2)
    envs = 32 if args.quick else args.envs
    rows = []
    print("| shield | scene | nominal | agent-steps | contacts (team/obstacle) | steps with slack | max slack |")
    print("|---|---|---|---:|---:|---:|---:|")
    for mode, (scene, policy) in itertools.product(CONFIGS, itertools.product(SCENES, POLICIES)):
        sc = SCENES[scene].replace(max_steps=args.steps, observation="paper")
        env = MultiDroneEnv(sc, num_envs=envs, seed=args.seed)
        env = env.append_transform(HOCBFSafetyTransform.from_scenario(sc, **{**BASE, **CONFIGS[mode]}))
        start = time.perf_counter()
        with torch.no_grad():
            td = env.rollout(args.steps, POLICIES[policy](sc))
        info, slack = td["next", "agents", "info"], td["next", "agents", "shield", "slack"]
        row = {
            "shield": mode, **CONFIGS[mode], "scene": scene, "policy": policy, "agent_steps": slack.numel(),
            "contacts_team": int(info["collision_team"].sum()), "contacts_obstacle": int(info["collision_obstacle"].sum()),
            "slack_share": float((slack > 0).float().mean()), "max_slack": float(slack.max()),
            "qp_not_ok": int((~td["next", "agents", "shield", "qp_ok"]).sum()), "seconds": time.perf_counter() - start,
        }
        rows.append(row)
        print(f"| {mode} | {scene} | {policy} | {row['agent_steps']:,} | {row['contacts_team']}/{row['contacts_obstacle']} | "
              f"{row['slack_share']:.3%} | {row['max_slack']:.1e} |", flush=True)
    summary = {}
    for mode in CONFIGS:
        sel = [r for r in rows if r["shield"] == mode]
        summary[mode] = {
            "agent_steps": sum(r["agent_steps"] for r in sel),
            "contacts": sum(r["contacts_team"] + r["contacts_obstacle"] for r in sel),
            "slack_share": sum(r["slack_share"] * r["agent_steps"] for r in sel) / sum(r["agent_steps"] for r in sel),
            "qp_not_ok": sum(r["qp_not_ok"] for r in sel),
        }
        s = summary[mode]
        print(f"\n{mode}: {s['agent_steps']:,} agent-steps, {s['contacts']} contacts, "
              f"slack in {s['slack_share']:.3%} of agent-steps, {s['qp_not_ok']} uncertified QPs")
    out = {"benchmark": "bench_invariance", "envs": envs, "steps": args.steps, "seed": args.seed,
           "torch": torch.__version__, "cpu": platform.processor() or platform.machine(), "quick": args.quick,
           "summary": summary, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
