"""recipes/maddpg_cbf.py end to end: artifacts, variants, exact resume, signals, bad config."""

import json
import re
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from safe_torchrl.checkpoint import RESUME_KEYS, load

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "maddpg_cbf.py"
TINY = [
    "env.num_envs=4", "env.max_steps=20", "collector.frames_per_batch=80", "collector.total_frames=160",
    "buffer.batch_size=32", "buffer.size=1000", "optim.updates_per_batch=2", "eval.episodes=4",
    "eval.interval=1", "model.hidden=[16,16]", "threads=1", "logger.backend=csv",
]


@pytest.fixture
def run(run_script):
    """The recipe at TINY in ``run_dir``, with more overrides."""
    def go(run_dir: Path, *overrides: str, check: bool = True) -> subprocess.CompletedProcess:
        return run_script("recipes/maddpg_cbf.py", *TINY, f"hydra.run.dir={run_dir}", *overrides, check=check,
                          timeout=300)
    return go


@pytest.mark.parametrize("algorithm", ["maddpg", "iddpg"])
@pytest.mark.parametrize("safety", ["hocbf", "filter", "none"])
def test_every_variant_writes_all_artifacts(tmp_path, algorithm, safety, run):
    run(tmp_path, f"algorithm={algorithm}", f"safety={safety}")
    summary = json.loads((tmp_path / "eval.json").read_text())
    for key in ("success_rate", "success_ci_low", "success_ci_high", "frames", "train_collisions_per_drone",
                "test_collisions_per_drone", "reward_per_drone_mean", "slack_share", "wall_time_s"):
        assert key in summary, key
    assert summary["frames"] == 160 and summary["completed"]
    assert 0 <= summary["success_ci_low"] <= summary["success_rate"] <= summary["success_ci_high"] <= 1
    assert (tmp_path / "checkpoints" / "last.pt").is_file()
    assert any((tmp_path / "csv" / "scalars").rglob("*.csv"))
    if safety != "none":  # the shield's accounting is reported, not hidden
        assert summary["slack_share"] is not None
        assert summary["train_collisions_per_drone"] == 0.0


def test_wandb_offline_run_is_written(tmp_path, run):
    run(tmp_path, "logger.backend=wandb")
    assert list((tmp_path / "wandb").glob("offline-run-*"))


def test_resume_continues_exactly(tmp_path, run):
    a, b = tmp_path / "a", tmp_path / "b"
    common = ["collector.total_frames=240", "checkpoint.interval=1", "checkpoint.keep=true"]
    run(a, *common)
    (b / "checkpoints").mkdir(parents=True)
    shutil.copyfile(a / "checkpoints" / "iter_00002.pt", b / "checkpoints" / "last.pt")
    run(b, *common, "resume=true")
    final_a = load(a / "checkpoints" / "iter_00003.pt", RESUME_KEYS)  # (also: what the recipe writes loads as data)
    final_b = load(b / "checkpoints" / "last.pt", RESUME_KEYS)
    assert final_b["state"]["frames"] == final_a["state"]["frames"] == 240
    for key, value in final_a["loss"].items():
        assert torch.equal(value, final_b["loss"][key]), key  # networks and targets, bit for bit
    assert final_a["state"]["collisions_team"] == final_b["state"]["collisions_team"]


def test_sigterm_leaves_a_loadable_checkpoint(tmp_path):
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    overrides = [o for o in TINY if not o.startswith("collector.total_frames")] + ["collector.total_frames=800000"]
    proc = subprocess.Popen([sys.executable, str(RECIPE), *overrides, f"hydra.run.dir={tmp_path}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
    csv_dir = tmp_path / "csv" / "scalars"
    deadline = time.time() + 120
    while time.time() < deadline and not (csv_dir.exists() and any(csv_dir.rglob("*.csv"))):
        time.sleep(0.5)  # training has started once the first scalars are logged
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out[-2000:]
    ckpt = load(tmp_path / "checkpoints" / "last.pt", RESUME_KEYS)
    assert 0 < ckpt["state"]["frames"] < 800000
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["completed"] is False and summary["frames"] == ckpt["state"]["frames"]


BAD_CONFIGS = [
    ("algorithm=ppo", "algorithm"), ("safety=cbf", "safety"), ("env.n_drones=0", "n_drones"),
    ("collector.frames_per_batch=81", "multiple of env.num_envs"), ("optim.gamma=1.5", "optim.gamma"),
    ("env.flying=true", "flying"), ("+env.flying=true", "flying"), ("collector.num_workers=3", "collector.num_workers"),
    ("collector.backend=slurm", "collector.backend"), ("resume=maybe", "resume"),
    ("env.observation=heading", "env.observation"), ("model.action_frame=route", "action_frame"),
    ("shield.gradient_leak=0.2", "gradient_leak"), ("optim.intervention_coef=0.3", "intervention_coef"),
    ("env.observation=paper", "add optim.imitation=0"),
    ("env.observation=paper optim.imitation=0 model.route_assist=[15,60]", "add model.route_assist=null"),
    ("model.route_assist=[60,15]", "model.route_assist"), ("model.route_assist=[30]", "model.route_assist"),
    ("model.route_assist=[false,true]", "model.route_assist"),
    ("model.encoder=graph", "model.encoder"), ("model.action=jerk", "model.action"),
    ("model.target_hold=[2,1]", "model.target_hold"), ("model.target_hold=[1]", "model.target_hold"),
    ("intervention_penalty=0.1", "intervention_penalty=0.1 is invalid: must be 0 with safety=hocbf"),
    ("safety=none intervention_penalty=0.1", "must be 0 with safety=none: there is no shield to intervene"),
    ("safety=filter intervention_penalty=-0.1", "intervention_penalty=-0.1 is invalid: must be a finite number"),
    ("safety=filter intervention_penalty=nan", "intervention_penalty=nan is invalid"),
    ("optim.imitation=-1", "optim.imitation"), ("optim.imitation=nan", "optim.imitation"),
    ("optim.imitation=0.4 optim.imitation_blend=[60,15]", "optim.imitation_blend"),
    ("optim.imitation=0.4 env.observation=paper model.route_assist=null", "imitation reads the route"),
]


@pytest.fixture(scope="module")
def compose_recipe():
    """The recipe's config as ``maddpg_cbf.py`` composes it (its yaml on the library's schema), in-process."""
    from hydra import compose, initialize_config_dir

    from safe_torchrl.training import register_schema

    register_schema()

    def go(*overrides):
        with initialize_config_dir(config_dir=str(ROOT / "recipes"), version_base="1.3"):
            return compose(config_name="maddpg_cbf", overrides=[*TINY, *overrides])

    return go


@pytest.mark.parametrize("override, message", BAD_CONFIGS)
def test_bad_config_is_refused_with_a_clear_message(override, message, compose_recipe):
    from safe_torchrl.training import validate_config

    with pytest.raises(Exception) as err:  # hydra refuses unknown keys, validate_config the rest
        validate_config(compose_recipe(*override.split()))
    assert message in str(err.value) + str(err.value.__cause__ or "")


def test_the_intervention_penalty_reaches_the_training_collectors_env_only(compose_recipe):
    from safe_torchrl.training import build_actor, make_collector, make_env, make_scenario, validate_config

    cfg = compose_recipe("safety=filter", "intervention_penalty=0.2")
    validate_config(cfg)
    sc = make_scenario(cfg)
    collector = make_collector(cfg, sc, build_actor(cfg, sc)[0], cfg.collector.frames_per_batch,
                               auto_register_policy_transforms=False)
    try:
        assert collector.env.transform.intervention_penalty == 0.2
    finally:
        collector.shutdown()
    assert make_env(cfg, sc, 2, 0).transform.intervention_penalty == 0.0  # what the evaluations use


@pytest.mark.parametrize("override, message", [BAD_CONFIGS[0], BAD_CONFIGS[5], BAD_CONFIGS[14]])
def test_the_recipe_refuses_a_bad_config_before_writing_anything(tmp_path, override, message, run):
    proc = run(tmp_path, *override.split(), check=False)
    assert proc.returncode != 0
    assert message in proc.stderr + proc.stdout
    assert not (tmp_path / "checkpoints").exists()


def test_an_added_unknown_key_is_refused_before_anything_is_written(tmp_path, compose_recipe, run):
    from safe_torchrl.training.config import unknown_keys

    base = compose_recipe()
    assert unknown_keys(compose_recipe("+nonexistent_key=3", "++collector.foo=1"), base) == [
        "collector.foo", "nonexistent_key"]
    assert unknown_keys(compose_recipe("+experiment=scene_large", "seed=3"), base) == []  # a group adds no key
    for override in ("+nonexistent_key=3", "++optim.lr_typo=1"):
        proc = run(tmp_path / "run", override, check=False)
        assert proc.returncode != 0 and override.lstrip("+").split("=")[0] in proc.stderr + proc.stdout
        assert not (tmp_path / "run").exists()  # hydra wrote nothing: the check ran first


@pytest.mark.parametrize("damage", ["truncate", "empty", "foreign"])
def test_a_failed_resume_leaves_the_run_directory_exactly_as_it_was(tmp_path, damage, run):
    run(tmp_path)
    last = tmp_path / "checkpoints" / "last.pt"
    data = last.read_bytes()
    last.write_bytes({"truncate": data[: len(data) // 2], "empty": b"", "foreign": b"\x89PNG\r\n\x1a\n" + data[:64]}[damage])
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.rglob("*") if p.is_file()}
    proc = run(tmp_path, "resume=true", "seed=7", check=False)
    assert proc.returncode != 0 and str(last) in proc.stderr + proc.stdout  # the error names the file
    after = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before  # .hydra/ and the log included


def test_two_collector_workers_train_and_evaluate(tmp_path, run):
    run(tmp_path, "collector.num_workers=2", "safety=filter")
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["frames"] == 160 and summary["completed"] and summary["train_collisions_per_drone"] == 0.0


def test_asynchronous_workers_train_with_the_same_updates_per_frame(tmp_path, run):
    # collector.sync=false: 4 batches of one worker's 40 frames, one update each (2 per 80 frames,
    # as in one process); iterations, evaluations and checkpoints still count frames_per_batch
    run(tmp_path, "collector.num_workers=2", "collector.sync=false")
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["frames"] == 160 and summary["completed"] and summary["train_collisions_per_drone"] == 0.0
    ckpt = load(tmp_path / "checkpoints" / "last.pt", RESUME_KEYS)
    assert ckpt["state"]["iteration"] == 2
    assert ckpt["opt_actor"]["state"][0]["step"] == 4  # 4 batches × 1 update
    rows = (tmp_path / "csv").rglob("*.csv")
    evals = [r for r in rows if "success_rate" in r.name]
    assert evals and len(evals[0].read_text().strip().splitlines()) == 2  # evaluated at 80 and 160 frames


@pytest.mark.parametrize("overrides, message", [
    (["collector.sync=maybe"], "collector.sync"),
    (["collector.sync=false", "collector.num_workers=2", "collector.backend=ray"], "collector.sync"),
    (["collector.sync=false", "collector.num_workers=2", "optim.updates_per_batch=3"], "optim.updates_per_batch"),
])
def test_bad_asynchronous_collector_config_fails_at_start(tmp_path, overrides, message, run):
    proc = run(tmp_path, *overrides, check=False)
    assert proc.returncode != 0 and message in proc.stderr + proc.stdout
    assert not (tmp_path / "checkpoints").exists()


def test_evaluate_recipe_reproduces_the_training_evaluation(tmp_path, run):
    train = tmp_path / "train"
    run(train)
    env = {**os.environ, "WANDB_MODE": "offline"}
    out = tmp_path / "eval"
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "evaluate.py"),
                           f"checkpoint={train / 'checkpoints' / 'policy.pt'}", "episodes=4", "seed=1000",
                           f"hydra.run.dir={out}", "record=true"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    a = json.loads((train / "eval.json").read_text())
    b = json.loads((out / "eval.json").read_text())
    for key in ("success_rate", "reward_per_drone_mean", "collisions_per_drone", "slack_share"):
        assert a[key] == b[key], key  # same seed and policy: same episodes
    assert (out / "trajectories.npz").is_file()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine (run where one is lent)")
@pytest.mark.parametrize("safety", ["hocbf", "filter"])
def test_recipe_runs_unchanged_on_cuda(tmp_path, safety, run):
    run(tmp_path, "device=cuda", f"safety={safety}")
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["completed"] and summary["train_collisions_per_drone"] == 0.0


def test_saved_configs_are_upgraded_or_refused_by_name():
    from omegaconf import OmegaConf

    from safe_torchrl.training import upgrade_config

    today = OmegaConf.create({"env": {"observation": "route", "route_planner": "auto"}, "shield": {"poles": [0.4, 0.4], "rows": "discrete"},
                              "model": {"hidden": [256, 128], "route_assist": [15, 60], "encoder": None,
                                        "action": "acceleration", "target_hold": None},
                              "optim": {"gamma": 0.95}})
    assert upgrade_config(today) == today  # a run of today's recipe is read as it is
    # runs from before the graph planner routed by the local rule, whatever today's default
    assert upgrade_config(OmegaConf.create({**today, "env": {"observation": "route"}})).env.route_planner == "local"
    # runs from before the discrete-time rows were shielded by the paper's continuous-time rows
    assert upgrade_config(OmegaConf.create({**today, "shield": {"poles": [0.4, 0.4]}})).shield.rows == "continuous"
    before = OmegaConf.merge(today, {"model": {"action_frame": "route"}, "shield": {"escape_mode": "add",
                                     "escape_merge": False, "gradient_leak": 0.0},
                                     "optim": {"intervention_coef": 0.0, "saturation_coef": 0.0}})
    assert upgrade_config(before) == today  # retired keys at the values where they did nothing are dropped
    for change, named in [({"shield": {"gradient_leak": 0.2}}, "shield.gradient_leak=0.2"),
                          ({"optim": {"intervention_coef": 0.3}}, "optim.intervention_coef=0.3"),
                          ({"env": {"observation": "heading"}}, "env.observation='heading'"),
                          ({"model": {"action_frame": "heading"}}, "model.action_frame='heading'")]:
        with pytest.raises(ValueError, match=re.escape(named)):
            upgrade_config(OmegaConf.merge(before, change))
    # runs from before model.action_frame and the assist existed acted in the heading frame
    oldest = OmegaConf.create({"env": {"observation": "route"}, "model": {"hidden": [256, 128]}})
    with pytest.raises(ValueError, match="action_frame='heading'"):
        upgrade_config(oldest)
    paper = upgrade_config(OmegaConf.create({"env": {"observation": "paper"}, "model": {"hidden": [128, 64]}}))
    assert paper.model.route_assist is None


def test_a_saved_policy_loads_on_another_scene_or_says_why_not(repo_root):
    from safe_torchrl.training import load_policy

    path = repo_root / "results" / "default" / "policy.pt"
    actor, scenario, cfg, _ = load_policy(path, env={"world_size": 2.5, "max_steps": 150}, shield={"poles": [0.3, 0.3]})
    assert (scenario.world_size, scenario.max_steps, tuple(cfg.shield.poles)) == (2.5, 150, (0.3, 0.3))
    with pytest.raises(ValueError, match=r"sized to the scene it was trained on \(n_drones=3\)"):
        load_policy(path, env={"n_drones": 6})
    with pytest.raises(ValueError, match=r"sized to the scene it was trained on \(observed_neighbours=None\)"):
        load_policy(path, env={"observed_neighbours": 1})  # a scene field added after the run was saved: known
    with pytest.raises(ValueError, match=r"unknown env\.\* keys \['bogus'\]"):
        load_policy(path, env={"bogus": 1})
    with pytest.raises(ValueError, match="bad env.* value"):
        load_policy(path, env={"dt": -1.0})
