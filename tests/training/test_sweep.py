"""The reproduction sweep: hydra multirun on the joblib launcher, resume-in-place, summarizer, figures."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from safe_torchrl.evaluation import wilson_interval
from safe_torchrl.plots import plot_drone_signals, plot_trajectories
from safe_torchrl.sweep import find_runs, paper_claims, read_curve, summarize

ROOT = Path(__file__).resolve().parents[2]
TINY = [
    "env.num_envs=4", "env.max_steps=20", "collector.frames_per_batch=80", "collector.total_frames=160",
    "buffer.batch_size=32", "buffer.size=1000", "optim.updates_per_batch=2", "eval.episodes=4",
    "eval.interval=1", "model.hidden=[16,16]", "logger.backend=csv",
]
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def _run(run_script):
    """A recipe script (``maddpg_cbf.py``, ``summarize.py``) with arguments."""
    def go(script, *args, check=True):
        return run_script(f"recipes/{script}", *args, check=check)
    return go


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory, _run):
    """Two runs of the paper sweep (MADDPG-CBF and MADDPG, SI, seed 0) on the joblib launcher."""
    sweep = tmp_path_factory.mktemp("sweep")
    args = ["+experiment=paper_sweep", f"hydra.sweep.dir={sweep}", *TINY,
            "safety=hocbf,none", "algorithm=maddpg", "env.init=safe", "seed=0"]
    first = _run("maddpg_cbf.py", *args)
    return sweep, args, first


def test_sweep_runs_every_job_and_reruns_resume_in_place(tiny_sweep, _run):
    sweep, args, first = tiny_sweep
    assert "Joblib" in first.stdout + first.stderr  # hydra's joblib launcher ran the jobs
    runs, pending = find_runs(sweep)
    assert sorted(r["name"] for r in runs) == ["maddpg", "maddpg_cbf"] and pending == []
    stamp = {r["dir"]: Path(r["dir"], "eval.json").stat().st_mtime_ns for r in runs}
    again = _run("maddpg_cbf.py", *args)  # finished runs are found and skipped, nothing retrained
    assert again.stdout.count("nothing to do") == 2
    assert stamp == {r["dir"]: Path(r["dir"], "eval.json").stat().st_mtime_ns for r in find_runs(sweep)[0]}


def test_summarizer_writes_summary_claims_and_figures(tiny_sweep, tmp_path, _run):
    sweep, _, _ = tiny_sweep
    _run("summarize.py", f"sweep_dir={sweep}", f"out_dir={tmp_path}", "episodes=2")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary) == {"maddpg", "maddpg_cbf"}
    runs = {r["name"]: r for r in find_runs(sweep)[0]}
    for name, row in summary.items():
        ev = runs[name]
        assert row["safe"]["seeds"] == [0] and row["safe"]["episodes"] == ev["episodes"]
        assert row["safe"]["success_rate"] == pytest.approx(ev["success_rate"])
        assert row["safe"]["train_collisions_per_drone"] == ev["train_collisions_per_drone"]
        assert row["safe"]["test_collisions_per_drone"] == ev["test_collisions_per_drone"]
    assert summary["maddpg_cbf"]["safe"]["train_collisions_per_drone"] == 0.0  # shielded from step 0
    claims = json.loads((tmp_path / "claims.json").read_text())
    assert {c["claim"] for c in claims["safe"]} >= {"maddpg_cbf: no test collisions"}
    for fig in ("si_fig6_reward", "si_fig7_train_collisions", "fig8_test_collisions", "si_fig9_trajectories",
                "si_fig10_drone1"):
        assert (tmp_path / "figures" / f"{fig}.png").read_bytes()[:8] == PNG, fig
    assert (tmp_path / "policies" / "maddpg_cbf_safe_seed0.pt").is_file()
    # a second half summarised into the same folder keeps the first half's entries
    half = {name: {"unsafe": dict(per["safe"])} for name, per in summary.items()}
    (tmp_path / "summary.json").write_text(json.dumps(half))
    (tmp_path / "claims.json").write_text(json.dumps({"unsafe": []}))
    _run("summarize.py", f"sweep_dir={sweep}", f"out_dir={tmp_path}", "episodes=2", "inits=[safe]")
    merged = json.loads((tmp_path / "summary.json").read_text())
    assert {name: set(per) for name, per in merged.items()} == {name: {"safe", "unsafe"} for name in summary}
    assert merged["maddpg_cbf"]["safe"] == summary["maddpg_cbf"]["safe"]
    assert set(json.loads((tmp_path / "claims.json").read_text())) == {"safe", "unsafe"}


def test_the_summarizer_summarises_only_the_asked_initialisations(tiny_sweep, tmp_path, _run):
    sweep, _, _ = tiny_sweep  # SI runs only
    for inits, message in [("[unsafe]", "no finished run with init in ['unsafe']"),
                           ("[bogus]", "inits must be a non-empty subset"), ("[]", "inits must be a non-empty subset")]:
        proc = _run("summarize.py", f"sweep_dir={sweep}", f"out_dir={tmp_path}", f"inits={inits}", check=False)
        assert proc.returncode != 0 and message in proc.stderr, (inits, proc.stderr[-2000:])
    assert list(tmp_path.iterdir()) == []  # refused before writing anything
    # two shipped runs cannot both be the one-run experiment's policy.pt
    proc = _run("summarize.py", f"sweep_dir={sweep}", f"out_dir={tmp_path}", "ship_as=policy.pt", check=False)
    assert proc.returncode != 0 and "ship_as='policy.pt'" in proc.stderr and "2 runs" in proc.stderr
    proc = _run("summarize.py", f"sweep_dir={sweep}", f"out_dir={tmp_path}", "ship_as=../policy.pt", check=False)
    assert proc.returncode != 0 and "must be a bare file name" in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_one_run_experiment_ships_its_policy_as_policy_pt(tiny_sweep, tmp_path, _run):
    sweep, _, _ = tiny_sweep
    one = tmp_path / "runs"
    shutil.copytree(next(r["dir"] for r in find_runs(sweep)[0] if r["name"] == "maddpg_cbf"), one / "maddpg_cbf")
    out = tmp_path / "out"
    _run("summarize.py", f"sweep_dir={one}", f"out_dir={out}", "episodes=2", "ship_as=policy.pt")
    assert (out / "policy.pt").read_bytes() == (one / "maddpg_cbf" / "checkpoints" / "policy.pt").read_bytes()
    assert not (out / "policies").exists()


def test_the_slurm_launcher_config_composes():
    """The recipe's sweep on SLURM composes (in-process, as ``maddpg_cbf.py --cfg hydra`` would)."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="pip install -e '.[cluster]'")
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from safe_torchrl.training import register_schema

    register_schema()
    with initialize_config_dir(config_dir=str(ROOT / "recipes"), version_base="1.3"):
        cfg = compose(config_name="maddpg_cbf", overrides=["+experiment=paper_sweep", "launcher=slurm"],
                      return_hydra_config=True)
    assert "SlurmLauncher" in cfg.hydra.launcher._target_ and "submitit_folder" in cfg.hydra.launcher
    job = OmegaConf.to_yaml({k: v for k, v in cfg.items() if k != "hydra"})
    assert "resume: auto" in job and "group: paper_sweep" in job


def _fake(name, init, seed, rate, coll, episodes=100):
    return dict(name=name, init=init, seed=seed, episodes=episodes, success_rate=rate,
                train_collisions_per_drone=coll, test_collisions_per_drone=0.0, reward_per_drone_mean=0.0,
                slack_share=None, frames=1, wall_time_s=1.0)


def test_summarize_pools_seeds_and_judges_the_claims():
    runs = [_fake("maddpg_cbf", "safe", s, r, 0.0) for s, r in [(0, 0.90), (1, 0.80), (2, 0.85)]]
    runs += [_fake("maddpg", "safe", s, r, c) for s, r, c in [(0, 0.5, 300.0), (1, 0.6, 500.0), (2, 0.4, 400.0)]]
    s = summarize(runs)
    row = s["maddpg_cbf"]["safe"]
    assert row["episodes"] == 300 and row["success_rate"] == pytest.approx(255 / 300)
    assert (row["success_ci_low"], row["success_ci_high"]) == pytest.approx(wilson_interval(255, 300))
    assert row["success_seed_std"] == pytest.approx(0.05)
    assert s["maddpg"]["safe"]["train_collisions_per_drone"] == pytest.approx(400.0)
    claims = {c["claim"]: c for c in paper_claims(s)}
    coll = claims["maddpg_cbf cuts training collisions per drone to ≈1/800 of maddpg"]
    assert coll["measured"] == 0.0 and coll["holds"] is True
    succ = claims["maddpg_cbf succeeds ≈43% more often than maddpg"]
    assert succ["measured"] == pytest.approx((255 / 300 - 0.5) / 0.5) and succ["holds"] is True
    assert claims["iddpg_cbf succeeds ≈35% more often than iddpg"]["holds"] is None  # not measured


def test_overlapping_intervals_do_not_count_as_a_held_claim():
    runs = [_fake("maddpg_cbf", "safe", 0, 0.55, 0.0), _fake("maddpg", "safe", 0, 0.50, 1.0)]
    claims = {c["claim"]: c for c in paper_claims(summarize(runs))}
    assert claims["maddpg_cbf succeeds ≈43% more often than maddpg"]["holds"] is False


def test_read_curve_keeps_the_last_value_logged_at_each_frame(tmp_path):
    path = tmp_path / "csv" / "scalars" / "train"
    path.mkdir(parents=True)
    # a run resumed from its frame-200 checkpoint logs frames 300.. again
    (path / "r.csv").write_text("100,1.0\n200,2.0\n300,3.0\n300,30.0\n400,40.0\n")
    frames, values = read_curve(tmp_path, "train/r")
    assert frames.tolist() == [100, 200, 300, 400] and values.tolist() == [1.0, 2.0, 30.0, 40.0]
    with pytest.raises(FileNotFoundError, match="train/missing"):
        read_curve(tmp_path, "train/missing")


def _trajectory(dim, steps=5, n=2, m=1):
    rng = np.random.default_rng(0)
    pos = np.cumsum(rng.normal(0, 0.05, (1, steps + 1, n, dim)), 1) + 1.0
    return {
        "positions": pos, "targets": pos[:, -1], "obstacles": np.full((1, m, dim), 0.5), "radii": np.full((1, m), 0.2),
        "actions": rng.normal(0, 0.01, (1, steps, n, dim)), "nominal_actions": rng.normal(0, 0.01, (1, steps, n, dim)),
        "h_team": np.where(np.eye(n, dtype=bool), np.inf, 0.3) * np.ones((1, steps + 1, n, n)),
        "h_obstacle": np.full((1, steps + 1, n, m), 0.2), "target_distance": np.full((1, steps + 1, n), 0.1),
        "success": np.array([True]),
    }


@pytest.mark.parametrize("dim", [2, 3])
def test_figures_render_without_a_display(tmp_path, dim, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    traj = _trajectory(dim)
    a = plot_trajectories({"maddpg_cbf": traj, "maddpg": traj}, tmp_path / "t.png", world_size=2.0)
    b = plot_drone_signals(traj, tmp_path / "s.png", u_max=0.02, dt=0.5)
    assert a.read_bytes()[:8] == PNG and b.read_bytes()[:8] == PNG
