"""recipes/ippo_shielded.py: TorchRL's PPO with the shield appended to the env, and without it."""

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TINY = [
    "env.num_envs=16", "env.max_steps=40", "collector.frames_per_batch=640", "collector.total_frames=1920",
    "ppo.minibatch_size=320", "ppo.epochs=2", "eval.episodes=8", "eval.interval=2", "model.hidden=[32,32]",
    "threads=1", "logger.backend=csv",
]


@pytest.fixture
def run(run_script):
    """The PPO recipe at TINY in ``run_dir``, with more overrides."""
    def go(run_dir, *overrides, check=True):
        return run_script("recipes/ippo_shielded.py", *TINY, f"hydra.run.dir={run_dir}", *overrides, check=check,
                          timeout=300)
    return go


@pytest.mark.parametrize("init", ["safe", "unsafe"])
def test_shielded_ppo_trains_without_a_contact(tmp_path, init, run):
    # UI starts drones inside each other's unsafe set: contacts at the start are possible there,
    # so only SI is held to zero; UI must still write everything and shield the actions.
    run(tmp_path, "shield=true", f"env.init={init}")
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["frames"] == 1920 and summary["completed"] and summary["shield"]
    assert summary["slack_share"] is not None  # the shield's accounting is reported
    if init == "safe":
        assert summary["train_collisions_per_drone"] == 0.0
        assert summary["test_collisions_per_drone"] == 0.0
    assert (tmp_path / "checkpoints" / "policy.pt").is_file()
    assert (tmp_path / "csv" / "scalars" / "train" / "collisions_per_drone_cum.csv").is_file()


def test_unshielded_ppo_and_mappo_run(tmp_path, run):
    run(tmp_path / "a", "shield=false")
    summary = json.loads((tmp_path / "a" / "eval.json").read_text())
    assert summary["shield"] is False and summary["slack_share"] is None
    run(tmp_path / "b", "centralised_critic=true", "collector.total_frames=640")
    assert json.loads((tmp_path / "b" / "eval.json").read_text())["algorithm"] == "mappo"


def test_bad_config_fails_at_start(tmp_path, run):
    proc = run(tmp_path, "ppo.minibatch_size=100000", check=False)
    assert proc.returncode != 0 and "ppo.minibatch_size" in proc.stderr
