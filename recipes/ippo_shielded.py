"""IPPO (or MAPPO) on MultiDroneEnv with the HOCBF shield as an env transform.

    python recipes/ippo_shielded.py                  # shielded
    python recipes/ippo_shielded.py shield=false     # the same PPO, unshielded

This is TorchRL's multi-agent PPO recipe (ClipPPOLoss, GAE, Collector) unchanged except for one
line, ``env.append_transform(HOCBFSafetyTransform...)``: the policy and its log-probabilities stay
those of the nominal action, and the env executes the shielded one — the shield as a drop-in
safety filter for an algorithm it was not written around. Loop: collect → GAE → PPO epochs → log
→ evaluate. The run directory gets ``eval.json``, ``checkpoints/policy.pt`` and the logs.
"""

from __future__ import annotations

import json
import time
from functools import partial
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators
from tqdm import tqdm

from safe_torchrl.checkpoint import atomic_save
from safe_torchrl.envs import MultiDroneEnv
from safe_torchrl.evaluation import evaluate, shield_metrics
from safe_torchrl.safety import HOCBFSafetyTransform

from safe_torchrl.training import RunLogger, make_scenario, register_schema, require, require_positive_ints

# env.* and shield_kwargs.* default to the library's own values (ippo_shielded.yaml)
register_schema(groups={"env": "env", "shield_kwargs": "shield"})

LOG_PROB = ("agents", "action_log_prob")


def make_env(cfg: DictConfig, scenario, num_envs: int, seed: int):
    env = MultiDroneEnv(scenario, num_envs=num_envs, seed=seed, device=cfg.device)
    if cfg.shield:
        kw = OmegaConf.to_container(cfg.shield_kwargs, resolve=True)
        env = env.append_transform(HOCBFSafetyTransform.from_scenario(scenario, **{**kw, "poles": tuple(kw["poles"])}))
    return env


def make_policy(scenario, cfg: DictConfig) -> ProbabilisticActor:
    sc = scenario
    net = nn.Sequential(
        MultiAgentMLP(n_agent_inputs=sc.observation_size, n_agent_outputs=2 * sc.dim, n_agents=sc.n_drones,
                      centralized=False, share_params=cfg.model.share_params, device=cfg.device,
                      depth=len(cfg.model.hidden), num_cells=list(cfg.model.hidden), activation_class=nn.Tanh),
        NormalParamExtractor(),
    )
    module = TensorDictModule(net, in_keys=[("agents", "observation")], out_keys=[("agents", "loc"), ("agents", "scale")])
    return ProbabilisticActor(
        module, in_keys=[("agents", "loc"), ("agents", "scale")], out_keys=[("agents", "action")],
        distribution_class=TanhNormal, distribution_kwargs={"low": -sc.u_max, "high": sc.u_max},
        return_log_prob=True, log_prob_key=LOG_PROB,
    )


def make_critic(scenario, cfg: DictConfig) -> TensorDictModule:
    sc = scenario
    return TensorDictModule(
        MultiAgentMLP(n_agent_inputs=sc.observation_size, n_agent_outputs=1, n_agents=sc.n_drones,
                      centralized=cfg.centralised_critic, share_params=cfg.model.share_params, device=cfg.device,
                      depth=len(cfg.model.hidden), num_cells=list(cfg.model.hidden), activation_class=nn.Tanh),
        in_keys=[("agents", "observation")], out_keys=[("agents", "state_value")],
    )


def validate(cfg: DictConfig) -> None:
    need = partial(require, cfg)
    need(isinstance(cfg.shield, bool), "shield", "true or false")
    require_positive_ints(cfg, ("env.num_envs", "collector.frames_per_batch", "collector.total_frames", "ppo.epochs",
                                "ppo.minibatch_size", "eval.episodes", "eval.interval", "threads"))
    need(cfg.collector.frames_per_batch % cfg.env.num_envs == 0, "collector.frames_per_batch",
         f"a multiple of env.num_envs={cfg.env.num_envs}")
    need(cfg.ppo.minibatch_size <= cfg.collector.frames_per_batch, "ppo.minibatch_size",
         "<= collector.frames_per_batch")
    need(0 < cfg.ppo.gamma <= 1 and 0 <= cfg.ppo.lmbda <= 1, "ppo.gamma", "in (0, 1] (and ppo.lmbda in [0, 1])")


@hydra.main(config_path=".", config_name="ippo_shielded", version_base="1.3")
def main(cfg: DictConfig) -> None:
    validate(cfg)  # (unknown +keys were refused before this, by the yaml's RecipeCheck callback)
    run_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    with open_dict(cfg):  # the names RunLogger and eval.json use
        cfg.algorithm = "mappo" if cfg.centralised_critic else "ippo"
        cfg.safety = "filter" if cfg.shield else "none"
    scenario = make_scenario(cfg)

    env = make_env(cfg, scenario, cfg.env.num_envs, cfg.seed)
    policy, critic = make_policy(scenario, cfg), make_critic(scenario, cfg)
    loss = ClipPPOLoss(policy, critic, clip_epsilon=cfg.ppo.clip_epsilon, entropy_coeff=cfg.ppo.entropy_coef,
                       normalize_advantage=False)
    loss.set_keys(reward=("agents", "reward"), action=("agents", "action"), sample_log_prob=LOG_PROB,
                  value=("agents", "state_value"), done=("agents", "done"), terminated=("agents", "terminated"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.ppo.gamma, lmbda=cfg.ppo.lmbda)
    optim = torch.optim.Adam(loss.parameters(), lr=cfg.ppo.lr)
    collector = Collector(env, policy, frames_per_batch=cfg.collector.frames_per_batch,
                          total_frames=cfg.collector.total_frames, reset_at_each_iter=True)
    buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.collector.frames_per_batch, device=cfg.device),
                          sampler=SamplerWithoutReplacement(), batch_size=cfg.ppo.minibatch_size)
    logger = RunLogger(cfg, run_dir)

    n = scenario.n_drones
    frames, collisions, start, last_eval = 0, 0.0, time.perf_counter(), None
    bar = tqdm(total=cfg.collector.total_frames, unit="frame", desc=f"{cfg.algorithm}-shield={cfg.shield}")
    for iteration, data in enumerate(collector, 1):
        frames += data.numel()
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
        collisions += float((info["collision_team"].sum() + info["collision_obstacle"].sum())) / n
        metrics = {
            "train/episode_reward_per_drone": float(data["next", "agents", "reward"].sum(dim=1).mean()),
            "train/collisions_per_drone_cum": collisions,
            "train/reached_end": float(info["reached"][:, -1].all(dim=-2).float().mean()),
            "loss/objective": float(out["loss_objective"].detach()), "loss/critic": float(out["loss_critic"].detach()),
            "perf/frames_per_s": frames / (time.perf_counter() - start),
            **{f"shield/{k}": v for k, v in shield_metrics(data).items() if isinstance(v, float)},
        }
        final = frames + cfg.collector.frames_per_batch > cfg.collector.total_frames
        if iteration % cfg.eval.interval == 0 or final:
            last_eval = evaluate(policy, scenario, episodes=cfg.eval.episodes, seed=cfg.eval.seed,
                                 env=make_env(cfg, scenario, cfg.eval.episodes, cfg.eval.seed))
            metrics.update({f"eval/{k}": v for k, v in last_eval.items()
                            if isinstance(v, (int, float)) and not isinstance(v, bool)})
        logger.log(metrics, step=frames)
        bar.update(data.numel())
        bar.set_postfix(R=f"{metrics['train/episode_reward_per_drone']:.1f}", coll=f"{collisions:.1f}",
                        succ="-" if last_eval is None else f"{last_eval['success_rate']:.2f}")
    bar.close()
    collector.shutdown()

    atomic_save({"policy": policy.state_dict(), "config": OmegaConf.to_container(cfg, resolve=True)},
                run_dir / "checkpoints" / "policy.pt")
    summary = {
        **{k: v for k, v in last_eval.items() if isinstance(v, (int, float, str)) or v is None},
        "frames": frames, "train_collisions_per_drone": collisions,
        "test_collisions_per_drone": last_eval["collisions_per_drone"],
        "wall_time_s": time.perf_counter() - start, "algorithm": cfg.algorithm, "shield": cfg.shield,
        "init": cfg.env.init, "seed": cfg.seed, "completed": True,
    }
    (run_dir / "eval.json").write_text(json.dumps(summary, indent=2))
    logger.finish()
    print(json.dumps({k: summary[k] for k in ("success_rate", "success_ci_low", "success_ci_high", "frames",
                                              "train_collisions_per_drone", "test_collisions_per_drone")}, indent=2))
    print(f"run directory: {run_dir}")


if __name__ == "__main__":
    main()
