"""Contacts on VMAS with and without the HOCBF shield, and the margin that VMAS's discrete step needs.

    python benchmarks/bench_vmas.py            # full run (~4 min on one core), writes benchmarks/out/bench_vmas.json
    python benchmarks/bench_vmas.py --quick    # one seed, fewer steps (~20 s; same file)
    python benchmarks/bench_vmas.py --out benchmarks/results/bench_vmas.json   # refreshes the committed reference

Two scenes, both TorchRL ``VmasEnv`` (group "agents", continuous actions, VMAS defaults: mass 1,
u_range 1, u_multiplier 1, drag 0.25, dt 0.1):

* ``obstacles``: :class:`~safe_torchrl.integrations.vmas.ObstacleNavigationScenario`, 4 agents
  (r = 0.1) and 4 static obstacles (R = 0.15) in a 2 × 2 square, safe starts (every gap ≥ 0.05);
* ``navigation``: VMAS's own ``navigation`` scenario (4 agents, no obstacles, 2 substeps).

Three nominal policies: ``random`` (uniform in VMAS's box), ``nearest`` (full force toward the
nearest surface) and ``centre`` (full force toward the swarm's centroid). Each is run without a
shield (:class:`VmasState`, which only measures) and with :class:`VmasShield` at its defaults.

Measured per configuration, summed over seeds: agent-steps, contact-steps (agent-steps whose
centre is closer than the sum of radii to another body), the smallest clearance (m), the slack
share (agent-steps where the QP needed slack, i.e. no safe action existed and the guarantee was
given up), the intervention share (agent-steps where the executed action differs from the
nominal one by more than 1e-6) and the wall time.

The sweep runs the ``obstacles`` scene under the three policies with the shield at several
poles and margins: ``violation`` is how far a body got inside the margin band (margin − smallest
clearance, when positive) — the part of the continuous-time guarantee lost to the discrete step.
The discretisation table runs the adversarial policies at margin 0 with a finer step (dt, or
VMAS substeps) and the drag rescaled to the same 2.5/s: if the rows are right for VMAS's
continuous dynamics (see :mod:`safe_torchrl.integrations.vmas`), what is left shrinks with dt.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import warnings
from pathlib import Path

import torch

warnings.filterwarnings("ignore")

from torchrl.envs import TransformedEnv
from torchrl.envs.libs.vmas import VmasEnv

from safe_torchrl.integrations.vmas import (
    DEFAULT_MARGIN,
    DEFAULT_POLES,
    ObstacleNavigationScenario,
    VmasShield,
    VmasState,
    toward_centre_policy,
    toward_nearest_policy,
    uniform_policy,
)

POLICIES = {"random": uniform_policy, "nearest": toward_nearest_policy, "centre": toward_centre_policy}
OUT = Path(__file__).resolve().parent / "out"  # git-ignored; the committed reference is in benchmarks/results/


def make_env(scene: str, num_envs: int, seed: int, transform, scenario_kwargs=None):
    if scene == "obstacles":
        base = VmasEnv(ObstacleNavigationScenario(), num_envs=num_envs, seed=seed, n_agents=4, n_obstacles=4,
                       **(scenario_kwargs or {}))
    elif scene == "navigation":
        base = VmasEnv("navigation", num_envs=num_envs, seed=seed, n_agents=4)
    else:
        raise ValueError(scene)
    return TransformedEnv(base, transform)


def run(scene: str, policy: str, shield: bool, seed: int, num_envs: int, steps: int, scenario_kwargs=None,
        **shield_kwargs) -> dict:
    # the continuous-time rows, whose margin this sweep measures (the discrete-time ones need none:
    # tests/integrations/test_vmas_discrete.py)
    shield_kwargs = {"rows": "continuous", **shield_kwargs}
    env = make_env(scene, num_envs, seed, VmasShield(**shield_kwargs) if shield else VmasState(), scenario_kwargs)
    torch.manual_seed(seed)
    pol = uniform_policy(env, seed=seed) if policy == "random" else POLICIES[policy](env)
    start = time.perf_counter()
    with torch.no_grad():
        td = env.rollout(steps, policy=pol, break_when_any_done=False)
    wall = time.perf_counter() - start
    return {**contact_counts(td["next", "agents"], shield), "wall_s": wall}


def contact_counts(nxt, shield: bool) -> dict:
    """Contact and (when shielded) shield counts of a rollout's ``("next", "agents")`` [B, T, N, ...]."""
    out = {
        "agent_steps": nxt["contact"].numel(),
        "contact_steps": int(nxt["contact"].sum()),
        "envs_with_contact": int(nxt["contact"].flatten(1).any(-1).sum()),
        "min_clearance": float(nxt["clearance"].min()),
    }
    if shield:
        diag = nxt["shield"]
        out["slack_steps"] = int((diag["slack"] > 0).sum())
        out["intervention_steps"] = int((diag["intervention"] > 1e-6).sum())
        out["qp_not_ok_steps"] = int((~diag["qp_ok"]).sum())
    return out


def add_shares(agg: dict) -> dict:
    """Contact, slack and intervention shares of summed counts (in place)."""
    agg["contact_share"] = agg["contact_steps"] / agg["agent_steps"]
    if "slack_steps" in agg:
        agg["slack_share"] = agg["slack_steps"] / agg["agent_steps"]
        agg["intervention_share"] = agg["intervention_steps"] / agg["agent_steps"]
    return agg


def aggregate(runs: list) -> dict:
    keys = [k for k in runs[0] if k not in ("min_clearance",)]
    agg = {k: sum(r[k] for r in runs) for k in keys}
    agg["min_clearance"] = min(r["min_clearance"] for r in runs)
    return add_shares(agg)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=str(OUT / "bench_vmas.json"),
                        help="default benchmarks/out/bench_vmas.json; the reference: benchmarks/results/bench_vmas.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.quick:
        args.seeds, args.steps = 1, 100
    seeds = list(range(args.seeds))
    common = dict(num_envs=args.envs, steps=args.steps)

    print(f"VMAS, {args.envs} envs x {args.steps} steps x {len(seeds)} seeds; shield margin={DEFAULT_MARGIN}, poles={DEFAULT_POLES}")
    header = f"{'scene':<11}{'policy':<9}{'shield':<7}{'agent-steps':>12}{'contacts':>10}{'envs hit':>9}" \
             f"{'min clear':>11}{'slack':>9}{'interv.':>9}{'wall s':>8}"
    print(header)
    main_rows = []
    for scene in ("obstacles", "navigation"):
        for policy in POLICIES:
            for shield in (False, True):
                agg = aggregate([run(scene, policy, shield, s, **common) for s in seeds])
                main_rows.append({"scene": scene, "policy": policy, "shield": shield, **agg})
                slack = f"{agg['slack_share']:.2%}" if shield else "-"
                interv = f"{agg['intervention_share']:.1%}" if shield else "-"
                print(f"{scene:<11}{policy:<9}{'on' if shield else 'off':<7}{agg['agent_steps']:>12,}"
                      f"{agg['contact_steps']:>10,}{agg['envs_with_contact']:>9}{agg['min_clearance']:>11.4f}"
                      f"{slack:>9}{interv:>9}{agg['wall_s']:>8.1f}", flush=True)

    print("\nsweep (obstacles scene, shield on): violation = max(0, margin - min clearance)")
    print(f"{'policy':<9}{'poles':<8}{'margin':>8}{'contacts':>10}{'min clear':>11}{'violation':>11}{'slack':>9}{'interv.':>9}")
    sweep_rows = []
    pole_set = [(2.0, 2.0), (3.0, 3.0), (5.0, 5.0)]
    margins = [0.0, 0.002, 0.005, 0.01] if not args.quick else [0.0, 0.01]
    for policy in POLICIES:
        for poles in pole_set:
            for margin in margins:
                agg = aggregate([run("obstacles", policy, True, s, poles=poles, margin=margin, **common) for s in seeds])
                agg["violation"] = max(0.0, margin - agg["min_clearance"])
                sweep_rows.append({"policy": policy, "poles": list(poles), "margin": margin, **agg})
                print(f"{policy:<9}{poles[0]:<8g}{margin:>8g}{agg['contact_steps']:>10,}{agg['min_clearance']:>11.4f}"
                      f"{agg['violation']:>11.4f}{agg['slack_share']:>9.2%}{agg['intervention_share']:>9.1%}", flush=True)

    print(f"\ndiscretisation (obstacles scene, shield on, margin 0, default poles; drag = 2.5/s x dt, same {5 if args.quick else 10} s horizon)")
    print(f"{'policy':<9}{'dt':>7}{'substeps':>9}{'steps':>7}{'contacts':>10}{'min clear':>11}{'slack':>9}")
    disc_rows = []
    for policy in ("nearest", "centre"):
        for dt, substeps in ((0.1, 1), (0.1, 4), (0.05, 1), (0.025, 1)):
            n_steps = round(10.0 / dt) if not args.quick else round(5.0 / dt)
            sc = dict(dt=dt, substeps=substeps, drag=2.5 * dt)
            agg = aggregate([run("obstacles", policy, True, s, margin=0.0, scenario_kwargs=sc,
                                 num_envs=args.envs, steps=n_steps) for s in seeds])
            agg["violation"] = max(0.0, -agg["min_clearance"])
            disc_rows.append({"policy": policy, "dt": dt, "substeps": substeps, "steps": n_steps, **agg})
            print(f"{policy:<9}{dt:>7g}{substeps:>9}{n_steps:>7}{agg['contact_steps']:>10,}{agg['min_clearance']:>11.5f}"
                  f"{agg['slack_share']:>9.2%}", flush=True)

    import vmas

    result = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "command": "python benchmarks/bench_vmas.py" + (" --quick" if args.quick else ""),
        "torch": torch.__version__,
        "vmas": vmas.__version__,
        "cpu": platform.processor() or platform.machine(),
        "threads": args.threads,
        "envs": args.envs,
        "steps": args.steps,
        "seeds": seeds,
        "shield_defaults": {"margin": DEFAULT_MARGIN, "poles": list(DEFAULT_POLES), "team_mode": "velocity"},
        "contact_definition": "centre distance < sum of radii (agent-agent, agent-static obstacle), from the VMAS state after each step",
        "main": main_rows,
        "sweep": sweep_rows,
        "discretisation": disc_rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
