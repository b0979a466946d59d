"""Forward invariance of the shield at scale: contacts and slack share over >= 1e6 agent-steps.

    python benchmarks/bench_invariance.py            # writes benchmarks/results/bench_invariance.json
    python benchmarks/bench_invariance.py --quick

Safe starts, nominal actions random (2× the box) or adversarial (5× thrust at the nearest
obstacle / at the swarm's centre), 2-D and 3-D, 3 and 8 drones; the shield as a
HOCBFSafetyTransform on MultiDroneEnv, stepped as written (ZOH, real bounds). Both ways of
sharing a teammate pair's condition are measured side by side: ``velocity`` (the default) and
``reciprocal`` (the paper's split), and the default with the optional deadlock escape on
(``velocity+escape``, ``escape_distance=0.1``), and the default with faster barrier poles
(0.3 and 0.4 /s instead of 0.2: the drones may close in on a barrier faster, so the discrete
step's overshoot grows), and at 0.4 the escape that slides round close obstacle pairs as capsules
(``escape_mode="slide", escape_merge=True``).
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

CONFIGS = {
    "velocity": dict(team_mode="velocity"),
    "velocity+escape": dict(team_mode="velocity", escape_distance=0.1),
    "reciprocal": dict(team_mode="reciprocal"),
    # faster barrier poles (the recipe's shield.poles): drones may close in on a barrier faster
    "velocity, poles 0.3": dict(team_mode="velocity", poles=(0.3, 0.3)),
    "velocity+escape, poles 0.3": dict(team_mode="velocity", escape_distance=0.1, poles=(0.3, 0.3)),
    "velocity, poles 0.4": dict(team_mode="velocity", poles=(0.4, 0.4)),
    "velocity+escape, poles 0.4 (the recipe's shield)": dict(team_mode="velocity", escape_distance=0.1, poles=(0.4, 0.4)),
    # the escape's other forms: inward push replaced, close obstacle pairs as one capsule
    "velocity+capsule slide, poles 0.4": dict(team_mode="velocity", escape_distance=0.1, escape_mode="slide",
                                              escape_merge=True, poles=(0.4, 0.4)),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", default="benchmarks/results/bench_invariance.json")
    args = parser.parse_args()
    torch.set_num_threads(2)
    envs = 32 if args.quick else args.envs
    rows = []
    print("| shield | scene | nominal | agent-steps | contacts (team/obstacle) | steps with slack | max slack |")
    print("|---|---|---|---:|---:|---:|---:|")
    for mode, (scene, policy) in itertools.product(CONFIGS, itertools.product(SCENES, POLICIES)):
        sc = SCENES[scene].replace(max_steps=args.steps)
        env = MultiDroneEnv(sc, num_envs=envs, seed=args.seed)
        env = env.append_transform(HOCBFSafetyTransform.from_scenario(sc, **CONFIGS[mode]))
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
