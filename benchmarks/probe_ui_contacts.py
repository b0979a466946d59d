"""Where the test contacts of unsafe-initialisation (UI) policies come from: the starts, or the flight.

    python benchmarks/probe_ui_contacts.py      # the shipped UI seed-0 policies of paper_sweep
                                                # (results/paper_sweep/policies/*_unsafe_seed0.pt);
                                                # writes benchmarks/out/probe_ui_contacts.json
    python benchmarks/probe_ui_contacts.py --out benchmarks/out/probe_ui_contacts_all.json \
        --checkpoint runs/paper_sweep/*_{hocbf,filter}_unsafe_s*/checkpoints/policy.pt   # every shielded UI run

Refreshing the committed references: the same two commands with ``--out
benchmarks/results/probe_ui_contacts.json`` and ``--out benchmarks/results/probe_ui_contacts_all.json``
(the second needs the runs of ``python recipes/maddpg_cbf.py +experiment=paper_sweep`` in
runs/paper_sweep/).

Under UI, drones may start inside each other's safety distance, touching. No shield can undo a
contact that is there at t = 0. It can keep a drone that has once been free from touching again.
For each policy this runs deterministic test episodes on its own training scenes (the env as the
run built it, so a ``filter`` policy's env shield is there) and splits the contact-steps (the
env's own flags, counted as the evaluation counts them: a drone touching a teammate and an
obstacle in one step is two) into:

- those in episodes that start with a contact and those in episodes that do not;
- those of a drone *after* its first contact-free state ("after free"): contacts the policy and
  shield could have avoided. For a CBF policy these are the number to read.

It also gives the episodes with a contact-step (a success needs none, so these bound the success
rate), the step of the last contact in each episode, and each policy's test success and
collisions; and for a shielded policy the agent-steps where the QP needed slack (no safe action
existed), split the same way, with those of a drone touching nothing at that state.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "out"  # git-ignored; the committed references are in benchmarks/results/

from bench_baseline import checkpoint_label, write
from safe_torchrl.training import load_policy, make_env
from safe_torchrl.evaluation import contact_accounting, evaluate

SHIPPED = [ROOT / "results" / "paper_sweep" / "policies" / f"{name}_unsafe_seed0.pt"
           for name in ("maddpg_cbf", "iddpg_cbf", "maddpg_filter", "iddpg_filter", "maddpg", "iddpg")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", nargs="+", default=[str(p) for p in SHIPPED],
                    help="UI checkpoints (default: the shipped seed-0 UI policies of paper_sweep)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000, help="the runs' test seed")
    ap.add_argument("--out", default=str(OUT / "probe_ui_contacts.json"),
                    help="default benchmarks/out/probe_ui_contacts.json; the references: "
                         "benchmarks/results/probe_ui_contacts{,_all}.json")
    args = ap.parse_args()
    torch.set_num_threads(2)
    rows = {}
    print("| policy | success | contact-steps / drone / episode | episodes starting in contact "
          "| episodes with a contact-step | contact-steps: in those / in the others | after free "
          "| last contact step (median, max) "
          "| slack agent-steps: in those / in the others / touching nothing | last slack step |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for path in args.checkpoint:
        actor, scenario, cfg, _ = load_policy(path)
        if cfg.env.init != "unsafe":
            raise SystemExit(f"{path} was trained with env.init={cfg.env.init}; this probe is for UI policies")
        env = make_env(cfg, scenario, args.episodes, args.seed)
        m = evaluate(actor, scenario, episodes=args.episodes, seed=args.seed, env=env, record=True)
        row = {"success_rate": m["success_rate"], "test_collisions_per_drone": m.get("collisions_per_drone"),
               **contact_accounting(m["trajectories"], scenario.drone_radius)}
        name = Path(path).stem  # a run's own checkpoint (runs/X/checkpoints/policy.pt) is named by its run directory
        if name in ("policy", "last"):
            folder = Path(path).parent
            name = (folder.parent if folder.name == "checkpoints" else folder).name
        rows[name] = {"checkpoint": checkpoint_label(path), "algorithm": cfg.algorithm, "safety": cfg.safety, **row}
        slack = "– | –"  # an unshielded policy has no slack
        if "slack_steps" in row:
            slack = (f"{row['slack_steps_in_episodes_starting_in_contact']} / {row['slack_steps_in_other_episodes']} "
                     f"/ {row['slack_steps_while_free']} | {row['last_slack_step_max']}")
        print(f"| {name} | {row['success_rate']:.2f} | {row['contact_steps_per_drone_per_episode']:.2f} "
              f"| {row['episodes_starting_in_contact']} | {row['episodes_with_contact']} "
              f"| {row['contact_steps_in_episodes_starting_in_contact']} / "
              f"{row['contact_steps_in_other_episodes']} | {row['contact_steps_after_free']} "
              f"| {row['last_contact_step_median']:.0f}, {row['last_contact_step_max']} | {slack} |")
    write(rows, args.out, episodes=args.episodes, seed=args.seed)


if __name__ == "__main__":
    main()
