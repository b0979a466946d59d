"""Summarise a sweep into the paper's comparison: summary.json, claims.json, summary.md, figures.

    python recipes/maddpg_cbf.py +experiment=paper_sweep     # train (resumable)
    python recipes/summarize.py                              # results/summary.json, results/*.png

Writes to ``out_dir``: ``summary.json`` ({alg: {init: {...}}}, see
:func:`safe_torchrl.sweep.summarize`), ``claims.json`` (the paper's claims beside our numbers),
``summary.md`` (the README table), ``fig6_reward.png``, ``fig7_train_collisions.png``,
``fig8_test_collisions.png``, ``fig9_trajectories.png``, ``fig10_drone1.png``, and the small
policies of ``ship_seeds`` under ``checkpoints/``. Unfinished runs are listed, not summarised.
``inits=[unsafe]`` summarises one half of a sweep on its own (with its own ``prefix``), e.g. when
the two halves ran in different sittings or on different machines.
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
    summary = summarize(runs)
    out.mkdir(parents=True, exist_ok=True)
    p = cfg.prefix
    (out / f"{p}summary.json").write_text(json.dumps(summary, indent=2))
    claims = {init: paper_claims(summary, init) for init in inits}
    (out / f"{p}claims.json").write_text(json.dumps(claims, indent=2))
    (out / f"{p}summary.md").write_text(table(summary) + "\n\n" + claims_table(claims) + "\n")

    # training curves (Figs. 6, 7) and test collisions (Fig. 8)
    def curves(key):
        per: dict = {}
        for r in runs:
            per.setdefault(r["name"], {}).setdefault(r["init"], []).append(read_curve(r["dir"], key))
        return per

    plot_curves(curves("train/episode_reward_per_drone"), "episode reward per drone", out / f"{p}fig6_reward.png",
                title="Average reward per drone during training")
    plot_curves(curves("train/collisions_per_drone_cum"), "cumulative collisions per drone",
                out / f"{p}fig7_train_collisions.png", title="Collisions during training (contact-steps)", log=True)
    plot_test_collisions(summary, out / f"{p}fig8_test_collisions.png")

    # one test round per algorithm (Fig. 9) and drone 1 of MADDPG-CBF (Fig. 10), seed-0 policies of
    # SI as in the paper (UI where only UI is summarised)
    first = {}
    for r in sorted(runs, key=lambda r: r["seed"]):
        first.setdefault((r["name"], r["init"]), r)
    init = "safe" if any(r["init"] == "safe" for r in runs) else "unsafe"
    trajectories, scenario = {}, None
    for name in [n for n in LABELS if (n, init) in first]:
        trajectories[name], scenario = record(first[(name, init)], cfg)
    if trajectories:
        plot_trajectories(trajectories, out / f"{p}fig9_trajectories.png", episode=cfg.episode,
                          world_size=scenario.world_size,
                          title=f"Test episode {cfg.episode} (seed {cfg.eval_seed}), {'SI' if init == 'safe' else 'UI'}")
        name = "maddpg_cbf" if "maddpg_cbf" in trajectories else next(iter(trajectories))
        plot_drone_signals(trajectories[name], out / f"{p}fig10_drone1.png", episode=cfg.episode, drone=0,
                           u_max=scenario.u_max, dt=scenario.dt, title=f"{LABELS.get(name, name)}: drone 1")

    # ship the small policies
    ship = out / "checkpoints"
    for r in runs:
        if r["seed"] in cfg.ship_seeds:
            ship.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(Path(r["dir"]) / "checkpoints" / "policy.pt",
                            ship / f"{cfg.ship_prefix}{p}{r['name']}_{r['init']}_seed{r['seed']}.pt")
    print(table(summary))
    print(f"{len(runs)} finished runs, {len(pending)} unfinished: {[str(d) for d in pending]}")
    print(f"wrote {out}/{p}summary.json, {p}claims.json, {p}summary.md and figures")


if __name__ == "__main__":
    main()
