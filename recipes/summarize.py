"""Summarise a sweep into the paper's comparison: summary.json, claims.json, summary.md, figures.

    python recipes/maddpg_cbf.py +experiment=paper_sweep     # train (resumable)
    python recipes/summarize.py                              # -> results/paper_sweep/

Writes to ``out_dir`` (one folder per experiment): ``summary.json`` ({alg: {init: {...}}}, see
:func:`safe_torchrl.sweep.summarize`), ``claims.json`` ({init: the paper's claims beside our
numbers}), ``summary.md`` (the tables), ``figures/`` — per initialisation (``si_``, ``ui_``)
``fig6_reward.png``, ``fig7_train_collisions.png``, ``fig9_trajectories.png`` (one test round
per algorithm, seed-0 policies) and ``fig10_drone1.png`` (MADDPG-CBF's drone 1 in it), and
``fig8_test_collisions.png`` for all — and the small policies of ``ship_seeds`` under
``policies/<alg>_<init>_seed<s>.pt``, or, for a one-run experiment, ``ship_as=policy.pt`` writes its
one shipped policy to ``out_dir/policy.pt`` instead. Unfinished runs are listed, not summarised.
``inits=[unsafe]`` summarises one half of a sweep (e.g. when the halves ran on different
machines): its entries replace that half's in an existing ``summary.json``/``claims.json`` of
``out_dir`` and the other half's are kept.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from safe_torchrl.evaluation import evaluate
from safe_torchrl.plots import LABELS, plot_curves, plot_drone_signals, plot_test_collisions, plot_trajectories
from safe_torchrl.sweep import INITS, find_runs, paper_claims, read_curve, summarize

from safe_torchrl.training import load_policy, make_env


def table(summary: dict) -> str:
    head = ("| algorithm | init | seeds | success (pooled, Wilson 95 %) | per seed | train collisions / drone "
            "| test collisions / drone | test slack share |\n|---|---|---|---|---|---|---|---|")
    rows = []
    for name in [n for n in LABELS if n in summary]:
        for init in ("safe", "unsafe"):
            r = summary[name].get(init)
            if r is None:
                continue
            slack = "–" if r["slack_share"] is None else f"{r['slack_share']:.2%}"
            rows.append(
                f"| {LABELS[name]} | {'SI' if init == 'safe' else 'UI'} | {len(r['seeds'])} "
                f"| {r['success_rate']:.2f} [{r['success_ci_low']:.2f}, {r['success_ci_high']:.2f}] "
                f"| {', '.join(f'{s:.2f}' for s in r['success_per_seed'])} "
                f"| {r['train_collisions_per_drone']:.1f} | {r['test_collisions_per_drone']:.2f} | {slack} |")
    return "\n".join([head, *rows])


def claims_table(claims: dict) -> str:
    def fmt(c):
        m = c["measured"]
        if m is None:
            return "not measured"
        if "cuts training collisions" in c["claim"]:
            return "0 (none at all)" if m == 0 else f"1/{1 / m:.0f}" if m > 0 else "–"
        if "more often" in c["claim"]:
            a, b = c["measured_absolute"]
            return f"{b:.2f} vs {a:.2f} ({m:+.0%})" if m != float("inf") else f"{b:.2f} vs {a:.2f}"
        return f"{m:.2f}"

    # success claims: "holds" = better, with the pooled Wilson intervals apart (the size may differ)
    verdict = {True: "holds", False: "does not hold", None: "–"}
    rows = ["| claim (paper §5.2) | init | ours | verdict |", "|---|---|---|---|"]
    for init, cs in claims.items():
        for c in cs:
            rows.append(f"| {c['claim']} | {'SI' if init == 'safe' else 'UI'} | {fmt(c)} | {verdict[c['holds']]} |")
    return "\n".join(rows)


def record(run: dict, cfg: DictConfig) -> dict:
    actor, scenario, train_cfg, _ = load_policy(Path(run["dir"]) / "checkpoints" / "policy.pt")
    env = make_env(train_cfg, scenario, cfg.episodes, cfg.eval_seed)
    traj = evaluate(actor, scenario, episodes=cfg.episodes, seed=cfg.eval_seed, env=env, record=True)["trajectories"]
    traj["drone_radius"] = scenario.drone_radius
    return traj, scenario


def curves(runs, key):
    """{algorithm: {init: [(frames, values) per seed]}} of a logged scalar."""
    per: dict = {}
    for r in runs:
        per.setdefault(r["name"], {}).setdefault(r["init"], []).append(read_curve(r["dir"], key))
    return per


def keep_other_inits(out: Path, summary: dict, claims: dict, inits) -> tuple:
    """The new half's summary and claims, with the other initialisations' entries of ``out`` kept."""
    if not (out / "summary.json").exists():
        return summary, claims
    old_summary = json.loads((out / "summary.json").read_text())
    old_claims = json.loads((out / "claims.json").read_text()) if (out / "claims.json").exists() else {}
    merged = {name: {i: v for i, v in per.items() if i not in inits} for name, per in old_summary.items()}
    for name, per in summary.items():
        merged.setdefault(name, {}).update(per)
    kept = {i: c for i, c in old_claims.items() if i not in inits}
    return {n: per for n, per in merged.items() if per}, {**kept, **claims}


@hydra.main(config_path=".", config_name="summarize", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    inits = list(cfg.inits)
    if not inits or set(inits) - set(INITS):
        raise SystemExit(f"inits must be a non-empty subset of {list(INITS)}, got {inits}")
    out = Path(cfg.out_dir)
    runs, pending = find_runs(cfg.sweep_dir)
    runs = [r for r in runs if r["init"] in inits]
    if not runs:
        raise SystemExit(f"no finished run with init in {inits} under {cfg.sweep_dir} ({len(pending)} unfinished)")
    shipped = [r for r in runs if r["seed"] in cfg.ship_seeds]
    ship_as = cfg.get("ship_as")
    if ship_as is not None:
        if not isinstance(ship_as, str) or Path(ship_as).name != ship_as or not ship_as.endswith(".pt"):
            raise SystemExit(f"ship_as={ship_as!r} must be a bare file name ending in .pt, "
                             "e.g. ship_as=policy.pt")
        if len(shipped) != 1:
            raise SystemExit(f"ship_as={ship_as!r} ships a one-run experiment's policy, but {len(shipped)} runs have "
                             f"a seed in ship_seeds={list(cfg.ship_seeds)}; leave ship_as out to ship them to policies/")
    summary = summarize(runs)
    claims = {init: paper_claims(summary, init) for init in inits}
    summary, claims = keep_other_inits(out, summary, claims, inits)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "claims.json").write_text(json.dumps(claims, indent=2))
    (out / "summary.md").write_text(table(summary) + "\n\n" + claims_table(claims) + "\n")

    # per initialisation: training curves (Figs. 6, 7), one test round per algorithm of the seed-0
    # policies (Fig. 9) and drone 1 of MADDPG-CBF in it (Fig. 10); test collisions of all (Fig. 8)
    for init in [i for i in inits if any(r["init"] == i for r in runs)]:
        tag = "si_" if init == "safe" else "ui_"
        these = [r for r in runs if r["init"] == init]
        plot_curves(curves(these, "train/episode_reward_per_drone"), "episode reward per drone",
                    figures / f"{tag}fig6_reward.png", title="Average reward per drone during training")
        plot_curves(curves(these, "train/collisions_per_drone_cum"), "cumulative collisions per drone",
                    figures / f"{tag}fig7_train_collisions.png", title="Collisions during training (contact-steps)",
                    log=True)
        first = {}
        for r in sorted(these, key=lambda r: r["seed"]):
            first.setdefault(r["name"], r)
        trajectories, scenario = {}, None
        for name in [n for n in LABELS if n in first]:
            trajectories[name], scenario = record(first[name], cfg)
        plot_trajectories(trajectories, figures / f"{tag}fig9_trajectories.png", episode=cfg.episode,
                          world_size=scenario.world_size,
                          title=f"Test episode {cfg.episode} (seed {cfg.eval_seed}), {'SI' if init == 'safe' else 'UI'}")
        name = "maddpg_cbf" if "maddpg_cbf" in trajectories else next(iter(trajectories))
        plot_drone_signals(trajectories[name], figures / f"{tag}fig10_drone1.png", episode=cfg.episode, drone=0,
                           u_max=scenario.u_max, dt=scenario.dt, title=f"{LABELS.get(name, name)}: drone 1")
    plot_test_collisions(summary, figures / "fig8_test_collisions.png")

    # ship the small policies
    for r in shipped:
        dest = out / ship_as if ship_as else out / "policies" / f"{r['name']}_{r['init']}_seed{r['seed']}.pt"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(Path(r["dir"]) / "checkpoints" / "policy.pt", dest)
    print(table(summary))
    print(f"{len(runs)} finished runs, {len(pending)} unfinished: {[str(d) for d in pending]}")
    print(f"wrote {out}/summary.json, claims.json, summary.md, figures/ and {ship_as or 'policies/'}")


if __name__ == "__main__":
    main()
