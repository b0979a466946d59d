"""Evaluate a trained policy, deterministically and shielded as it was trained.

    python recipes/evaluate.py checkpoint=results/default/policy.pt episodes=100 seed=1000
    python recipes/evaluate.py checkpoint=outputs/.../checkpoints/policy.pt      # a recipes/ippo_shielded.py run
    python recipes/evaluate.py checkpoint=... route_assist=null      # the learned actor alone, without the route assist
    python recipes/evaluate.py checkpoint=... target_hold=[1,2]      # with a smooth hold at the target (null: without)
    python recipes/evaluate.py checkpoint=... +shield.rows=discrete  # behind another shield (any shield.* key)
    python recipes/evaluate.py checkpoint=... ++env.world_size=3.0   # on another scene (any DroneScenario field
                                                                     # the policy's networks are not sized to)

Either recipe's checkpoint evaluates (``safe_torchrl.training.load_policy`` reads which from its config):
the DDPG actor, with its layer under ``safety=hocbf``; or the PPO actor acting with its TanhNormal's
deterministic sample. Under ``safety=filter`` the env has the shield appended, as in training, and under
``none`` it has none. A PPO policy has no route assist or target hold to change.

Writes ``eval.json`` (the same keys as the training run's, and the same for either recipe) to the hydra run
directory.
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from safe_torchrl.assist import RouteAssist
from safe_torchrl.hold import TargetHold
from safe_torchrl.evaluation import evaluate, failure_modes

from safe_torchrl.training import load_policy, make_env


@hydra.main(config_path=".", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if not isinstance(cfg.episodes, int) or cfg.episodes < 1:
        raise ValueError(f"config episodes={cfg.episodes!r} is invalid: must be a positive int")
    run_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    assist, hold = (cfg.get(key, "as_trained") for key in ("route_assist", "target_hold"))
    for key, value, pair in (("route_assist", assist, "[θ0, θ1] degrees"), ("target_hold", hold, "[r_in, r_out]")):
        if not (value in ("as_trained", None) or (OmegaConf.is_list(value) and len(value) == 2)):
            raise ValueError(f"config {key}={value!r} is invalid: must be as_trained, null or {pair}")
    overrides, env_overrides = ({} if not cfg.get(g, None) else OmegaConf.to_container(cfg[g], resolve=True)
                                for g in ("shield", "env"))
    actor, scenario, train_cfg, ckpt = load_policy(cfg.checkpoint, cfg.device, assist=assist, shield=overrides,
                                                   env=env_overrides, hold=hold)
    env = make_env(train_cfg, scenario, cfg.episodes, cfg.seed)
    metrics = evaluate(actor, scenario, episodes=cfg.episodes, seed=cfg.seed, env=env, record=cfg.record)
    trajectories = metrics.pop("trajectories", None)
    state = ckpt["state"]
    summary = {
        **{k: v for k, v in metrics.items() if isinstance(v, (int, float, str)) or v is None},
        "frames": state["frames"],
        "train_collisions_per_drone": state["collisions_team"] + state["collisions_obstacle"],
        "test_collisions_per_drone": metrics["collisions_per_drone"],
        "algorithm": train_cfg.algorithm, "safety": train_cfg.safety, "init": train_cfg.env.init,
        "train_seed": train_cfg.seed, "eval_seed": cfg.seed, "checkpoint": str(cfg.checkpoint),
        "route_assist": next((list(m.blend) for m in actor if isinstance(m, RouteAssist)), None),
        "target_hold": next((list(m.radii) for m in actor if isinstance(m, TargetHold)), None),
        "shield_overrides": overrides, "env_overrides": env_overrides,
    }
    if trajectories is not None:  # where the drones that did not get home ended (evaluation.failure_modes)
        summary["failure_modes"] = failure_modes(trajectories, scenario)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "eval.json").write_text(json.dumps(summary, indent=2))
    if trajectories is not None:
        np.savez_compressed(run_dir / "trajectories.npz", **trajectories)
    print(json.dumps({k: summary[k] for k in ("success_rate", "success_ci_low", "success_ci_high",
                                              "test_collisions_per_drone")}, indent=2))
    print(f"wrote {run_dir / 'eval.json'}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
