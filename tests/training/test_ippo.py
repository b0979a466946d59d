"""recipes/ippo_shielded.py: TorchRL's PPO with the shield appended to the env, and without it; the DDPG
recipe's vocabulary (safety, shield.*); its checkpoint evaluated by recipes/evaluate.py."""

import json
import re
from pathlib import Path

import pytest
import torch

from safe_torchrl.evaluation import SHIELD_METRICS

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
    run(tmp_path, "safety=filter", f"env.init={init}")
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["frames"] == 1920 and summary["completed"] and summary["safety"] == "filter" and summary["shield"]
    assert summary["slack_share"] is not None  # the shield's accounting is reported
    if init == "safe":
        assert summary["train_collisions_per_drone"] == 0.0
        assert summary["test_collisions_per_drone"] == 0.0
    assert (tmp_path / "checkpoints" / "policy.pt").is_file()
    assert (tmp_path / "csv" / "scalars" / "train" / "collisions_per_drone_cum.csv").is_file()


def test_unshielded_ppo_and_mappo_run(tmp_path, run):
    run(tmp_path / "a", "safety=none")
    summary = json.loads((tmp_path / "a" / "eval.json").read_text())
    assert summary["safety"] == "none" and summary["shield"] is False and summary["slack_share"] is None
    run(tmp_path / "b", "centralised_critic=true", "collector.total_frames=640")
    assert json.loads((tmp_path / "b" / "eval.json").read_text())["algorithm"] == "mappo"


def test_bad_config_fails_at_start(tmp_path, run):
    proc = run(tmp_path, "ppo.minibatch_size=100000", check=False)
    assert proc.returncode != 0 and "ppo.minibatch_size" in proc.stderr


def test_the_old_names_are_refused_naming_the_new_ones_before_anything_is_written(tmp_path, run):
    proc = run(tmp_path / "run", "shield=false", "shield_kwargs.poles=[0.2,0.2]", check=False)
    assert proc.returncode != 0
    assert "config shield=false is a renamed option: write safety=none" in proc.stderr, proc.stderr[-2000:]
    assert "config shield_kwargs.poles=[0.2,0.2] is a renamed option: write shield.poles=[0.2,0.2]" in proc.stderr
    assert "Got bool" not in proc.stderr  # not hydra's own failure on shield=false
    assert not (tmp_path / "run").exists()  # refused before hydra wrote .hydra/


def test_refuse_renamed_overrides_maps_each_old_name_and_passes_the_new_ones():
    from safe_torchrl.training import refuse_renamed_overrides

    refuse_renamed_overrides(["-m", "--cfg", "job", "shield=library", "shield.poles=[0.3,0.3]", "safety=none",
                              "+env.world_size=3", "hydra.run.dir=out/shield=false"])  # today's names pass
    for override, instead in [("shield=true", "safety=filter"), ("+shield=false", "safety=none"),
                              ("shield=true,false", "safety=filter,none"), ("shield=filter", "safety=filter"),
                              ("shield=on", "safety=filter|none"),
                              ("shield_kwargs.rows=discrete", "shield.rows=discrete"),
                              ("++shield_kwargs.poles=[1,1]", "shield.poles=[1,1]"),
                              ("shield_kwargs={}", "shield.KEY=VALUE")]:
        with pytest.raises(ValueError) as err:
            refuse_renamed_overrides([override])
        assert f"config {override} is a renamed option: write {instead} (" in str(err.value)


@pytest.fixture(scope="module")
def recipe():
    """recipes/ippo_shielded.py as a module, and its config composed in-process (its yaml on the library's schema)."""
    import importlib.util

    from hydra import compose, initialize_config_dir

    spec = importlib.util.spec_from_file_location("ippo_shielded", ROOT / "recipes" / "ippo_shielded.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # registers the schema and the run directory's resolver

    def go(*overrides):
        with initialize_config_dir(config_dir=str(ROOT / "recipes"), version_base="1.3"):
            return compose(config_name="ippo_shielded", overrides=list(overrides), return_hydra_config=True)

    module.compose = go
    return module


def test_the_config_takes_the_ddpg_recipes_vocabulary(recipe):
    from omegaconf import OmegaConf

    from safe_torchrl.training import SCHEMA

    cfg = recipe.compose()
    assert cfg.safety == "filter" and not cfg.centralised_critic and "shield_kwargs" not in cfg
    assert cfg.shield == OmegaConf.structured(SCHEMA["shield"])  # the library's defaults, as in the DDPG recipe
    recipe.validate(cfg)
    recipe.validate(recipe.compose("safety=none", "shield.poles=[0.2,0.2]"))
    assert cfg.hydra.run.dir.endswith("_ippo_filter_s0")
    assert recipe.compose("centralised_critic=true", "safety=none", "seed=3").hydra.run.dir.endswith("_mappo_none_s3")
    with pytest.raises(ValueError, match=r"safety='hocbf' is invalid: must be filter or none: .* use safety=filter"):
        recipe.validate(recipe.compose("safety=hocbf"))
    with pytest.raises(ValueError, match=r"safety='shielded' is invalid: must be filter .* or none"):
        recipe.validate(recipe.compose("safety=shielded"))


def test_the_actors_scale_is_bounded_and_bad_bounds_fail_at_start(recipe):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from safe_torchrl.envs import MultiDroneEnv
    from safe_torchrl.models import BoundedNormalParams
    from safe_torchrl.training import build_ppo_actor, make_scenario

    cfg = recipe.compose("model.scale_bounds=[0.1,0.3]")
    recipe.validate(cfg)
    sc = make_scenario(cfg)
    policy = build_ppo_actor(cfg, sc)
    with torch.no_grad():  # however far the network is pushed, the scale stays inside the bounds
        for p in policy.parameters():
            p.mul_(100.0)
        with set_exploration_type(ExplorationType.RANDOM):
            out = policy(MultiDroneEnv(sc, num_envs=8, seed=0).reset())
    scale = out["agents", "scale"]
    assert bool((scale >= 0.1).all()) and bool((scale <= 0.3).all()) and bool(torch.isfinite(out["agents", "action"]).all())
    # null: TorchRL's unbounded softplus head
    assert not any(isinstance(m, BoundedNormalParams) for m in build_ppo_actor(recipe.compose(
        "model.scale_bounds=null"), sc).modules())
    for bad in ("[0,1]", "[1,0.5]", "[0.1]", "[a,b]"):
        with pytest.raises(ValueError, match=re.escape("model.scale_bounds")):
            recipe.validate(recipe.compose(f"model.scale_bounds={bad}"))
    with pytest.raises(ValueError, match="0 < low < high"):
        BoundedNormalParams(0.5, 0.5)


def test_the_intervention_penalty_is_the_training_envs_and_needs_the_shield(recipe):
    from safe_torchrl.training import make_env, make_scenario

    cfg = recipe.compose("intervention_penalty=0.5")
    recipe.validate(cfg)
    recipe.validate(recipe.compose("safety=none", "intervention_penalty=0"))
    assert recipe.compose().intervention_penalty == 0.0  # the default: none
    # the transform's option, not the layer's: not under shield.*
    assert "intervention_penalty" not in cfg.shield
    for overrides, message in [
        (("safety=none", "intervention_penalty=0.5"),
         "config intervention_penalty=0.5 is invalid: must be 0 with safety=none: there is no shield to intervene"),
        (("intervention_penalty=-1",), "config intervention_penalty=-1 is invalid: must be a finite number >= 0"),
        (("intervention_penalty=nan",), "config intervention_penalty=nan is invalid"),
        (("intervention_penalty=inf",), "config intervention_penalty=inf is invalid"),
        (("intervention_penalty=true",), "config intervention_penalty=True is invalid"),
    ]:
        with pytest.raises(ValueError, match=re.escape(message)):
            recipe.validate(recipe.compose(*overrides))
    # the training env's shield subtracts it; an evaluation env (make_env's default) reports the task reward
    sc = make_scenario(cfg)
    assert make_env(cfg, sc, 2, 0, training=True).transform.intervention_penalty == 0.5
    assert make_env(cfg, sc, 2, 0).transform.intervention_penalty == 0.0
    assert make_env(recipe.compose(), sc, 2, 0, training=True).transform.intervention_penalty == 0.0


def test_a_ppo_checkpoint_evaluates_as_trained_into_the_ddpg_keys(tmp_path, run_script):
    """Both safeties trained in one multirun, evaluated with the shipped DDPG policy in another."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from safe_torchrl.envs import MultiDroneEnv
    from safe_torchrl.training import load_policy

    train, out = tmp_path / "train", tmp_path / "eval"
    run_script("recipes/ippo_shielded.py", "-m", "safety=filter,none", "env.num_envs=4", "env.max_steps=20",
               "collector.frames_per_batch=80", "collector.total_frames=80", "ppo.minibatch_size=40", "ppo.epochs=1",
               "eval.episodes=4", "model.hidden=[16,16]", "threads=1", "logger.backend=csv",
               f"hydra.sweep.dir={train}", "hydra.sweep.subdir=${safety}")
    ckpts = [train / s / "checkpoints" / "policy.pt" for s in ("filter", "none")]
    run_script("recipes/evaluate.py", "-m", f"checkpoint={','.join(map(str, ckpts))},results/default/policy.pt",
               "episodes=4", "seed=1000", f"hydra.sweep.dir={out}")  # jobs 0, 1, 2 in that order
    ddpg = json.loads((out / "2" / "eval.json").read_text())
    assert ddpg["algorithm"] == "maddpg"
    for job, (safety, ckpt) in enumerate(zip(("filter", "none"), ckpts)):
        trained, evaluated = (json.loads((d / "eval.json").read_text()) for d in (train / safety, out / str(job)))
        assert set(evaluated) == set(ddpg)
        assert (evaluated["algorithm"], evaluated["safety"], evaluated["frames"]) == ("ippo", safety, 80)
        # = the training's last evaluation (same seed, 4 episodes): the same deterministic policy, the same shield
        for key in ("success_rate", "reward_per_drone_mean", "collisions_per_drone", "slack_share",
                    "intervention_mean"):
            assert evaluated[key] == trained[key], (safety, key)
        # the shield's diagnostics are there exactly when the shield is
        assert evaluated["shield"] is (safety == "filter")
        assert all((evaluated[k] is not None) is (safety == "filter") for k in SHIELD_METRICS), safety

    # the loader alone: the network's deterministic action is the TanhNormal's squashed location, not a
    # sample, and the env's action is the DDPG actor's weightless chain of it (route frame, velocity setpoint,
    # route assist), the same modules as make_nominal_chain builds
    from safe_torchrl.models import make_nominal_chain

    actor, scenario, cfg, _ = load_policy(ckpts[0])
    assert [type(m).__name__ for m in actor[1:]] == ["FrameToWorld", "VelocitySetpoint", "RouteAssist",
                                                      "TensorDictModule"]
    td = MultiDroneEnv(scenario, num_envs=2, seed=0).reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        acted = actor(td)
        assert torch.equal(acted["agents", "frame_action"], scenario.u_max * torch.tanh(acted["agents", "loc"]))
        expected = acted.clone()
        for module in make_nominal_chain(scenario, "velocity", (15.0, 60.0)):
            expected = module(expected)
        assert torch.equal(acted["agents", "action"], expected["agents", "nominal_action"])
        # the learned network alone: the same sample through the chain without the assist
        alone, *_ = load_policy(ckpts[0], assist=None)
        assert "RouteAssist" not in [type(m).__name__ for m in alone]
        assert torch.equal(alone(td.clone())["agents", "frame_action"], acted["agents", "frame_action"])


def test_the_ppo_ratio_is_the_samples_and_the_chain_makes_the_envs_action(recipe):
    """ClipPPOLoss's actor is policy[0]: the log-probability the collector stores is the sampled network
    action's under the distribution the loss rebuilds, and the executed action is a deterministic function
    of that sample and the state (so the chain is part of the env for the policy gradient)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from safe_torchrl.envs import MultiDroneEnv
    from safe_torchrl.models import network_action_key
    from safe_torchrl.training import PPO_LOG_PROB, build_ppo_actor, make_scenario

    cfg = recipe.compose()
    sc = make_scenario(cfg)
    policy = build_ppo_actor(cfg, sc)
    key = network_action_key(sc)
    assert key == ("agents", "frame_action")
    torch.manual_seed(0)
    td = MultiDroneEnv(sc, num_envs=4, seed=0).reset()
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        out = policy(td)
        log_prob = policy[0].get_dist(out).log_prob(out[key])
        assert torch.allclose(log_prob, out[PPO_LOG_PROB], atol=1e-5)
        # the same sample, the same state: the same executed action, whatever else the network would sample
        again = out.clone()
        for module in policy[1:]:
            again = module(again)
        assert torch.equal(again["agents", "action"], out["agents", "action"])
    assert bool((out["agents", "action"].abs() <= sc.u_max + 1e-7).all())


def test_a_ppo_checkpoint_from_before_the_action_chain_is_refused_with_what_to_do():
    from omegaconf import OmegaConf

    from safe_torchrl.training import upgrade_config

    old = OmegaConf.create({"ppo": {"epochs": 4}, "model": {"hidden": [8], "share_params": True},
                            "env": {"observation": "route"}, "shield": {"rows": "discrete"}})
    with pytest.raises(ValueError, match="sampled accelerations in world coordinates.*train it again"):
        upgrade_config(old)
