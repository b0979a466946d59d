"""IPPO (or MAPPO) on MultiDroneEnv with the HOCBF shield as an env transform.

    python recipes/ippo_shielded.py                           # shielded IPPO (safety=filter)
    python recipes/ippo_shielded.py safety=none               # the same PPO, unshielded
    python recipes/ippo_shielded.py centralised_critic=true   # MAPPO
    python recipes/ippo_shielded.py shield.poles=[0.2,0.2]    # any HOCBFSafetyLayer keyword under shield.*
    python recipes/ippo_shielded.py intervention_penalty=0.1  # the reward pays λ·‖u_safe − u‖²/u_max² per step

The vocabulary is the DDPG recipe's (``recipes/maddpg_cbf.py``): ``safety=filter`` appends the shield to
the env, ``safety=none`` runs without it, and ``shield.*`` holds its options at the library's defaults;
``safety=hocbf`` (the differentiable layer inside the actor) is the DDPG recipe's alone, PPO's actor has no
layer. The earlier ``shield=true|false`` and ``shield_kwargs.*`` are refused with the names to write.
``intervention_penalty`` (λ ≥ 0, default 0: none; the transform's, not the layer's, so not under
``shield.*``) makes the training env's shield subtract λ·‖u_safe − u‖²/u_max² from each drone's reward
(:class:`~safe_torchrl.safety.HOCBFSafetyTransform`), so that the policy learns where the shield acts;
``train/episode_reward_per_drone`` includes it, the evaluations (their envs built without it) do not.
It is refused with ``safety=none``.

This is TorchRL's multi-agent PPO recipe (ClipPPOLoss, GAE, Collector) unchanged except for one
line, ``env.append_transform(HOCBFSafetyTransform...)`` (``make_env`` with ``safety=filter``): the policy
and its log-probabilities stay those of the nominal action, and the env executes the shielded one — the
shield as a drop-in safety filter for an algorithm it was not written around. Loop: collect → GAE → PPO
epochs → log → evaluate. The run directory gets ``eval.json``, ``checkpoints/policy.pt`` (the actor, the
config and the counters: ``recipes/evaluate.py`` evaluates it behind the shield it was trained with) and
the logs.
"""

from __future__ import annotations

import json
import sys
import time
from functools import partial
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import ClipPPOLoss, ValueEstimators
from tqdm import tqdm

from safe_torchrl.checkpoint import atomic_save
from safe_torchrl.evaluation import SHIELD_METRICS, evaluate, shield_metrics
from safe_torchrl.models import network_action_key
from safe_torchrl.training import (PPO_LOG_PROB, RunLogger, build_ppo_actor, make_env, make_scenario,
                                   refuse_renamed_overrides, register_schema, require, require_positive_ints,
                                   validate_action_chain, validate_shared)

# env.* and shield.* default to the library's own values (ippo_shielded.yaml); model.* is this recipe's own
register_schema(groups={"env": "env", "shield": "shield"})

#: The recipe's safety modes: the shield in the env, or none (no layer in PPO's actor for hocbf).
SAFETY = ("filter", "none")


def algorithm_name(centralised_critic: bool) -> str:
    """The run's name for RunLogger, eval.json and the run directory: MAPPO with the centralised critic."""
    return "mappo" if centralised_critic else "ippo"


# hydra.run.dir reads it (ippo_shielded.yaml), before the task runs
OmegaConf.register_new_resolver("ppo_algorithm", algorithm_name, replace=True)


def make_critic(scenario, cfg: DictConfig) -> TensorDictModule:
    sc = scenario
    return TensorDictModule(
        MultiAgentMLP(n_agent_inputs=sc.observation_size, n_agent_outputs=1, n_agents=sc.n_drones,
                      centralized=cfg.centralised_critic, share_params=cfg.model.share_params, device=cfg.device,
                      depth=len(cfg.model.hidden), num_cells=list(cfg.model.hidden), activation_class=nn.Tanh),
        in_keys=[("agents", "observation")], out_keys=[("agents", "state_value")],
    )


def validate(cfg: DictConfig) -> None:
    """Fail at start, naming the key, on values that would fail (or mislead) later."""
    need = partial(require, cfg)
    need(cfg.safety != "hocbf", "safety", "filter or none: safety=hocbf is the DDPG recipe's differentiable layer "
         "inside the actor (recipes/maddpg_cbf.py), and PPO's actor has none; use safety=filter, the shield appended "
         "to the env")
    need(cfg.safety in SAFETY, "safety", "filter (the shield appended to the env) or none")
    validate_shared(cfg)  # the backends, and the intervention penalty: a finite number >= 0, 0 with safety=none
    validate_action_chain(cfg)  # model.action, model.route_assist, model.target_hold, model.scale_bounds
    need(isinstance(cfg.centralised_critic, bool), "centralised_critic", "true (MAPPO) or false (IPPO)")
    need(isinstance(cfg.ppo.normalize_advantage, bool), "ppo.normalize_advantage", "true or false")
    require_positive_ints(cfg, ("env.num_envs", "collector.frames_per_batch", "collector.total_frames", "ppo.epochs",
                                "ppo.minibatch_size", "eval.episodes", "eval.interval", "threads"))
    need(cfg.collector.frames_per_batch % cfg.env.num_envs == 0, "collector.frames_per_batch",
         f"a multiple of env.num_envs={cfg.env.num_envs}")
    need(cfg.ppo.minibatch_size <= cfg.collector.frames_per_batch, "ppo.minibatch_size",
         "<= collector.frames_per_batch")
    need(0 < cfg.ppo.gamma <= 1 and 0 <= cfg.ppo.lmbda <= 1, "ppo.gamma", "in (0, 1] (and ppo.lmbda in [0, 1])")


@hydra.main(config_path=".", config_name="ippo_shielded", version_base="1.3")
def main(cfg: DictConfig) -> None:
    validate(cfg)  # (renamed options and unknown +keys were refused before hydra wrote anything)
    run_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    with open_dict(cfg):  # the name RunLogger, eval.json and the checkpoint's config use
        cfg.algorithm = algorithm_name(cfg.centralised_critic)
    scenario = make_scenario(cfg)

    # with safety=filter the shield is part of it, and subtracts the intervention penalty from the reward
    env = make_env(cfg, scenario, cfg.env.num_envs, cfg.seed, training=True)
    # the policy samples the network's action, then its weightless chain (velocity setpoint, route assist) makes
    # the env's action of it: the loss's ratio is the sample's, policy[0]
    policy, critic = build_ppo_actor(cfg, scenario), make_critic(scenario, cfg)
    loss = ClipPPOLoss(policy[0], critic, clip_epsilon=cfg.ppo.clip_epsilon, entropy_coeff=cfg.ppo.entropy_coef,
                       normalize_advantage=cfg.ppo.normalize_advantage)
    loss.set_keys(reward=("agents", "reward"), action=network_action_key(scenario), sample_log_prob=PPO_LOG_PROB,
                  value=("agents", "state_value"), done=("agents", "done"), terminated=("agents", "terminated"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.ppo.gamma, lmbda=cfg.ppo.lmbda)
    optim = torch.optim.Adam(loss.parameters(), lr=cfg.ppo.lr)
    collector = Collector(env, policy, frames_per_batch=cfg.collector.frames_per_batch,
                          total_frames=cfg.collector.total_frames, reset_at_each_iter=True)
    buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.collector.frames_per_batch, device=cfg.device),
                          sampler=SamplerWithoutReplacement(), batch_size=cfg.ppo.minibatch_size)
    logger = RunLogger(cfg, run_dir)

    n = scenario.n_drones
    # the DDPG recipe's counters, so that a PPO checkpoint evaluates into the same eval.json
    state = {"frames": 0, "iteration": 0, "collisions_team": 0.0, "collisions_obstacle": 0.0, "wall": 0.0,
             "train_episodes": 0}
    start, last_eval = time.perf_counter(), None
    bar = tqdm(total=cfg.collector.total_frames, unit="frame", desc=f"{cfg.algorithm}-{cfg.safety}")
    for data in collector:
        state["frames"] += data.numel()
        state["iteration"] += 1
        state["train_episodes"] += data.shape[0]
        with torch.no_grad():
            loss.value_estimator(data, params=loss.critic_network_params,
                                 target_params=loss.target_critic_network_params)
        buffer.extend(data.reshape(-1))
        for _ in range(cfg.ppo.epochs * (cfg.collector.frames_per_batch // cfg.ppo.minibatch_size)):
            out = loss(buffer.sample())
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            optim.zero_grad()
            total.backward()
            torch.nn.utils.clip_grad_norm_(loss.parameters(), cfg.ppo.max_grad_norm)
            optim.step()
        collector.update_policy_weights_()

        info = data["next", "agents", "info"]
        state["collisions_team"] += float(info["collision_team"].sum()) / n
        state["collisions_obstacle"] += float(info["collision_obstacle"].sum()) / n
        collisions = state["collisions_team"] + state["collisions_obstacle"]
        state["wall"] = time.perf_counter() - start
        metrics = {
            "train/episode_reward_per_drone": float(data["next", "agents", "reward"].sum(dim=1).mean()),
            "train/collisions_per_drone_cum": collisions,
            "train/reached_end": float(info["reached"][:, -1].all(dim=-2).float().mean()),
            "loss/objective": float(out["loss_objective"].detach()), "loss/critic": float(out["loss_critic"].detach()),
            "perf/frames_per_s": state["frames"] / state["wall"],
            **{f"shield/{k}": v for k, v in shield_metrics(data).items() if k in SHIELD_METRICS and v is not None},
        }
        final = state["frames"] + cfg.collector.frames_per_batch > cfg.collector.total_frames
        if state["iteration"] % cfg.eval.interval == 0 or final:
            last_eval = evaluate(policy, scenario, episodes=cfg.eval.episodes, seed=cfg.eval.seed,
                                 env=make_env(cfg, scenario, cfg.eval.episodes, cfg.eval.seed))
            metrics.update({f"eval/{k}": v for k, v in last_eval.items()
                            if isinstance(v, (int, float)) and not isinstance(v, bool)})
        logger.log(metrics, step=state["frames"])
        bar.update(data.numel())
        bar.set_postfix(R=f"{metrics['train/episode_reward_per_drone']:.1f}", coll=f"{collisions:.1f}",
                        succ="-" if last_eval is None else f"{last_eval['success_rate']:.2f}")
    bar.close()
    collector.shutdown()

    # what recipes/evaluate.py (safe_torchrl.training.load_policy) rebuilds the policy from: the
    # checkpoint keys of the DDPG recipe's policy.pt, the config telling it which actor and shield
    atomic_save({"actor": policy.state_dict(), "config": OmegaConf.to_container(cfg, resolve=True),
                 "state": dict(state)}, run_dir / "checkpoints" / "policy.pt")
    summary = {
        **{k: v for k, v in last_eval.items() if isinstance(v, (int, float, str)) or v is None},
        "frames": state["frames"],
        "train_collisions_per_drone": state["collisions_team"] + state["collisions_obstacle"],
        "train_collisions_team_per_drone": state["collisions_team"],
        "train_collisions_obstacle_per_drone": state["collisions_obstacle"],
        "test_collisions_per_drone": last_eval["collisions_per_drone"],
        "wall_time_s": state["wall"], "algorithm": cfg.algorithm, "safety": cfg.safety,
        "init": cfg.env.init, "seed": cfg.seed, "completed": True,
    }
    (run_dir / "eval.json").write_text(json.dumps(summary, indent=2))
    logger.finish()
    print(json.dumps({k: summary[k] for k in ("success_rate", "success_ci_low", "success_ci_high", "frames",
                                              "train_collisions_per_drone", "test_collisions_per_drone")}, indent=2))
    print(f"run directory: {run_dir}")


if __name__ == "__main__":
    try:  # shield=false would fail inside hydra's parser with a message about bools, before any check of ours
        refuse_renamed_overrides(sys.argv[1:], SAFETY)
    except ValueError as err:
        raise SystemExit(f"ValueError: {err}") from None
    main()
