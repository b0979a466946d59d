"""VMAS worlds of Boxes and Lines behind the shield: exact shapes against circumscribed circles.

    python benchmarks/probe_vmas_shapes.py              # writes benchmarks/out/probe_vmas_shapes.json
    python benchmarks/probe_vmas_shapes.py --envs 8 --steps 100

Two scenes, each unshielded (``VmasState``), behind ``VmasShield(exact_shapes=False)`` (every Box
and Line its circumscribed circle, the shield before) and behind ``VmasShield()`` (the exact shapes):

* ``passage`` (VMAS's own): 5 agents below a wall of Boxes with one gap, going to goals above it.
  The policy is a waypoint follower: full force to a point below the gap, then to one above it, then
  to the agent's goal. Reported: the share of agents above the wall at the end, and at their goal.
* ``line``: two agents at rest beside a Line of length 1 (inside its circumscribed circle, clear of
  the segment), zero actions: a safe start that a shield must leave alone.
* ``flocking`` (VMAS's own): 4 agents among 5 obstacles and a scripted target that circles at up to
  0.4 m/s (its unit force against VMAS's drag 0.25 at dt 0.1). Every agent pushes at full force at
  the target. Unshielded (``VmasState``) against ``VmasShield(mover_bounds=(0.45, 2.0))``, the
  target a mover whose declared bounds cover what its script does.

Contacts are VMAS's exact ones (``("agents", "contact")``), counted on every step; slack and
uncertified QPs from the shield's diagnostics.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def run(scene: str, variant: str, envs: int, steps: int, seed: int) -> dict:
    from torchrl.envs import TransformedEnv
    from torchrl.envs.libs.vmas import VmasEnv

    from safe_torchrl.integrations.vmas import (BesideLineScenario, VmasShield, VmasState, passage_waypoint_policy,
                                                toward_scripted_policy, zero_policy)

    transform = {"none": VmasState, "circles": lambda: VmasShield(exact_shapes=False), "exact": VmasShield,
                 "movers": lambda: VmasShield(mover_bounds=(0.45, 2.0))}[variant]()
    scenario = BesideLineScenario() if scene == "line" else scene
    env = TransformedEnv(VmasEnv(scenario, num_envs=envs, seed=seed, max_steps=steps), transform)
    policy = {"passage": passage_waypoint_policy, "line": zero_policy, "flocking": toward_scripted_policy}[scene](env)
    start = time.perf_counter()
    with torch.no_grad():
        td = env.rollout(steps, policy=policy, break_when_any_done=False)
    wall = time.perf_counter() - start
    contact = td["next", "agents", "contact"]
    row = {"scene": scene, "shield": variant, "agent_steps": contact.numel(), "contact_steps": int(contact.sum()),
           "wall_s": round(wall, 1)}
    if variant != "none":
        shield = td["next", "agents", "shield"]
        row["slack_share"] = float((shield["slack"] > 0).float().mean())
        row["uncertified_share"] = float((~shield["qp_ok"]).float().mean())
    p = td["next", "agents", "position"][:, -1]
    if scene == "passage":
        world = env.base_env._env.world
        goal = torch.stack([a.goal.state.pos for a in world.agents], dim=-2)
        row["across_share"] = float((p[..., 1] > 0.1 + 0.034).float().mean())
        row["home_share"] = float(((p - goal).norm(dim=-1) < 0.05).float().mean())
    elif scene == "line":
        row["moved_max"] = float((td["next", "agents", "position"] - td["agents", "position"][:, :1]).norm(dim=-1).max())
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "probe_vmas_shapes.json"))
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    rows = []
    for scene, steps, envs, variants in (("passage", args.steps, args.envs, ("none", "circles", "exact")),
                                         ("line", 30, 4, ("none", "circles", "exact")),
                                         ("flocking", args.steps, args.envs, ("none", "movers"))):
        for variant in variants:
            rows.append(run(scene, variant, envs, steps, args.seed))
            print(rows[-1], flush=True)
    print("\n| scene | shield | agent-steps | contact-steps | agents across | at goal | slack share | uncertified |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        cell = lambda k, f: "–" if k not in r else format(r[k], f)  # noqa: E731
        print(f"| {r['scene']} | {r['shield']} | {r['agent_steps']:,} | {r['contact_steps']:,} | {cell('across_share', '.2f')} "
              f"| {cell('home_share', '.2f')} | {cell('slack_share', '.4f')} | {cell('uncertified_share', '.4f')} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"envs": args.envs, "steps": args.steps, "seed": args.seed, "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
