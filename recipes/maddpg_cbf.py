"""MADDPG-CBF: multi-agent DDPG whose actors end in a differentiable HOCBF safety layer.

    python recipes/maddpg_cbf.py                                   # the paper's MADDPG-CBF (SI)
    python recipes/maddpg_cbf.py algorithm=iddpg safety=none       # a baseline
    python recipes/maddpg_cbf.py collector.total_frames=64000 logger.backend=csv
    python recipes/maddpg_cbf.py resume=true hydra.run.dir=outputs/my_run
    python recipes/maddpg_cbf.py +experiment=paper_sweep          # the paper's comparison (multirun)

The loop reads top to bottom: collect → extend the buffer → update → soft-update → log →
evaluate → checkpoint. The run directory gets ``checkpoints/``, the wandb offline run, a CSV
log and ``eval.json``.
"""

from __future__ import annotations

import json
import shutil
import signal
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import SoftUpdate
from tqdm import tqdm

from safe_torchrl.checkpoint import RESUME_KEYS, atomic_save, export_policy, load, rng_state, set_rng_state
from safe_torchrl.evaluation import SHIELD_METRICS, evaluate, shield_metrics
from safe_torchrl.models import make_critic, make_exploration_policy
from safe_torchrl.training import (RunLogger, base_env, batch_frames, build_actor, build_imitation, make_collector,
                                  make_ddpg_loss, make_env, make_scenario, register_schema, validate_config)

register_schema()  # env.*, shield.*, model.* default to the library's own values (maddpg_cbf.yaml)


def crossed(before: int, after: int, every: int) -> bool:
    """Whether a multiple of ``every`` lies in (before, after]: an iteration count just passed it."""
    return after // every > before // every


@hydra.main(config_path=".", config_name="maddpg_cbf", version_base="1.3")
def main(cfg: DictConfig) -> None:
    # (unknown +keys and a bad resume were refused before this, by the yaml's RecipeCheck callback)
    validate_config(cfg)
    run_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    ckpt_path = run_dir / "checkpoints" / "last.pt"
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    scenario = make_scenario(cfg)

    # ---------------------------------------------------------------- components
    actor, _ = build_actor(cfg, scenario)
    iterations = cfg.collector.total_frames // cfg.collector.frames_per_batch
    policy, noise = make_exploration_policy(
        actor, scenario, cfg.exploration.sigma_init, cfg.exploration.sigma_end,
        max(1, int(cfg.exploration.anneal_fraction * iterations)), cfg.device,
    )
    critic = make_critic(scenario, centralized=cfg.algorithm == "maddpg", hidden=cfg.model.hidden,
                         share_params=cfg.model.share_params, device=cfg.device, encoder=cfg.model.encoder)
    # with safety=hocbf the actor ends in the layer, so the actor loss is Q(o, u_safe(u_nom(o))) and its
    # gradient passes through the QP (paper eq. 36-38); DDPGLoss needs nothing else for that
    # optim.imitation > 0: the network also learns the route follower's action where the route turns
    # (safe_torchrl/imitation.py), so that the actor alone does what the route assist would
    imitation = build_imitation(cfg, scenario, actor)
    loss = make_ddpg_loss(actor, critic, cfg.optim.gamma, imitation, float(cfg.optim.get("imitation", 0.0)))
    target_updater = SoftUpdate(loss, tau=cfg.optim.tau)
    opt_actor = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=cfg.optim.lr_actor)
    opt_critic = torch.optim.Adam(loss.value_network_params.flatten_keys().values(), lr=cfg.optim.lr_critic)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer.size, device=cfg.device),
                                    batch_size=cfg.buffer.batch_size)

    # ---------------------------------------------------------------- resume
    state = {"frames": 0, "iteration": 0, "collisions_team": 0.0, "collisions_obstacle": 0.0,
             "wandb_id": None, "wall": 0.0, "train_episodes": 0}
    checkpoint = None
    resume = ckpt_path.exists() if cfg.resume == "auto" else cfg.resume  # "auto": sweeps re-run in place
    if resume:
        checkpoint = load(ckpt_path, RESUME_KEYS)
        loss.load_state_dict(checkpoint["loss"])
        opt_actor.load_state_dict(checkpoint["opt_actor"])
        opt_critic.load_state_dict(checkpoint["opt_critic"])
        noise.load_state_dict(checkpoint["noise"])
        buffer.load_state_dict(checkpoint["buffer"])
        state.update(checkpoint["state"])
    logger = RunLogger(cfg, run_dir, wandb_id=state["wandb_id"])
    state["wandb_id"] = logger.wandb_id

    fpb = cfg.collector.frames_per_batch
    remaining = cfg.collector.total_frames - state["frames"]
    if remaining < batch_frames(cfg):
        print(f"nothing to do: {state['frames']} of {cfg.collector.total_frames} frames already trained")
        return
    collector = make_collector(cfg, scenario, policy, remaining, seed_offset=104729 * state["iteration"],
                               exploration_type=ExplorationType.RANDOM, auto_register_policy_transforms=False)
    env = getattr(collector, "env", None)  # in this process only with one worker: exact resume
    if checkpoint is not None:  # after the collector's own initial reset, so the next batch matches
        set_rng_state(checkpoint["rng"])
        if env is not None and checkpoint.get("env_generator") is not None:
            base_env(env).sim.generator.set_state(checkpoint["env_generator"])
    # the QP time of this process (the actor's layer, and the env's transform when it runs here)
    shields = [m for m in (*actor.modules(), *(env.modules() if env is not None else ())) if hasattr(m, "solve_seconds")]

    def save_checkpoint() -> None:
        full = {"loss": loss.state_dict(), "opt_actor": opt_actor.state_dict(),
                "opt_critic": opt_critic.state_dict(), "noise": noise.state_dict(),
                "buffer": buffer.state_dict(), "state": dict(state), "rng": rng_state(),
                "env_generator": None if env is None else base_env(env).sim.generator.get_state(),
                "actor": actor.state_dict(), "config": OmegaConf.to_container(cfg, resolve=True)}
        atomic_save(full, ckpt_path)
        export_policy(full, ckpt_path.with_name("policy.pt"))  # small: what evaluate.py needs

    stop = {"signal": None}

    def request_stop(signum, _frame):
        stop["signal"] = signum  # finish the current iteration, checkpoint, exit cleanly

    previous_handlers = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}

    # ---------------------------------------------------------------- train
    bar = tqdm(total=cfg.collector.total_frames, initial=state["frames"], unit="frame", dynamic_ncols=True,
               desc=f"{cfg.algorithm}-{cfg.safety}")
    start = time.perf_counter() - state["wall"]
    last_eval = None
    t_prev, qp_prev = time.perf_counter(), 0.0  # the QP's share of each whole iteration
    for data in collector:
        data = data.reshape(-1, data.shape[-1])  # [scenes, steps] (the Ray backend stacks its collectors)
        frames = data.numel()
        done_before = state["iteration"]
        state["frames"] += frames
        state["iteration"] = state["frames"] // fpb  # iterations are counted in frames_per_batch
        state["train_episodes"] += data.shape[0]

        # extend the buffer: every transition, with the safe and the nominal action and the state
        buffer.extend(data.reshape(-1))

        # update
        actor_losses, critic_losses, imitation_losses = [], [], []
        for _ in range(cfg.optim.updates_per_batch * frames // fpb):  # the same updates per frame either way
            batch = buffer.sample()
            out = loss(batch)
            if imitation is not None:
                imitation_losses.append(float(out["imitation_error"]))
            opt_critic.zero_grad()
            opt_actor.zero_grad()
            # one backward: the actor loss sees detached critic weights, the critic loss the targets
            sum(out[k] for k in ("loss_value", "loss_actor", "loss_imitation") if k in out.keys()).backward()
            torch.nn.utils.clip_grad_norm_(loss.value_network_params.flatten_keys().values(), cfg.optim.max_grad_norm)
            torch.nn.utils.clip_grad_norm_(loss.actor_network_params.flatten_keys().values(), cfg.optim.max_grad_norm)
            opt_critic.step()
            opt_actor.step()
            # soft-update the targets
            target_updater.step()
            actor_losses.append(float(out["loss_actor"].detach()))
            critic_losses.append(float(out["loss_value"].detach()))
        collector.update_policy_weights_()
        for _ in range(state["iteration"] - done_before):
            noise.step()

        # log
        info = data["next", "agents", "info"]
        n = scenario.n_drones
        state["collisions_team"] += float(info["collision_team"].sum()) / n
        state["collisions_obstacle"] += float(info["collision_obstacle"].sum()) / n
        wall = time.perf_counter() - start
        state["wall"] = wall
        qp_now, t_now = sum(m.solve_seconds for m in shields), time.perf_counter()
        qp_share, t_prev, qp_prev = (qp_now - qp_prev) / max(t_now - t_prev, 1e-9), t_now, qp_now
        metrics = {
            "train/episode_reward_per_drone": float(data["next", "agents", "reward"].sum(dim=1).mean()),
            "train/collisions_team_per_drone_cum": state["collisions_team"],
            "train/collisions_obstacle_per_drone_cum": state["collisions_obstacle"],
            "train/collisions_per_drone_cum": state["collisions_team"] + state["collisions_obstacle"],
            "train/reached_end": float(info["reached"][:, -1].all(dim=-2).float().mean()),
            "train/episodes": state["train_episodes"],
            "loss/actor": sum(actor_losses) / len(actor_losses),
            "loss/critic": sum(critic_losses) / len(critic_losses),
            **({"loss/imitation": sum(imitation_losses) / len(imitation_losses)} if imitation_losses else {}),
            "perf/frames_per_s": state["frames"] / max(wall, 1e-9),
            "perf/qp_time_share": qp_share,
            "exploration/sigma": float(noise.sigma),
            **{f"shield/{k}": v for k, v in shield_metrics(data).items() if k in SHIELD_METRICS and v is not None},
        }

        # evaluate
        final = state["frames"] + frames > cfg.collector.total_frames
        if crossed(done_before, state["iteration"], cfg.eval.interval) or final or stop["signal"] is not None:
            last_eval = evaluate(actor, scenario, episodes=cfg.eval.episodes, seed=cfg.eval.seed,
                                 env=make_env(cfg, scenario, cfg.eval.episodes, cfg.eval.seed))
            metrics.update({f"eval/{k}": v for k, v in last_eval.items()
                            if isinstance(v, (int, float)) and not isinstance(v, bool)})
        logger.log(metrics, step=state["frames"])
        bar.update(frames)
        bar.set_postfix(R=f"{metrics['train/episode_reward_per_drone']:.1f}",
                        coll=f"{metrics['train/collisions_per_drone_cum']:.1f}",
                        slack=f"{metrics.get('shield/slack_share', 0):.3f}",
                        succ="-" if last_eval is None else f"{last_eval['success_rate']:.2f}")

        # checkpoint
        if crossed(done_before, state["iteration"], cfg.checkpoint.interval) or final or stop["signal"] is not None:
            save_checkpoint()
            if cfg.checkpoint.keep:
                shutil.copyfile(ckpt_path, ckpt_path.with_name(f"iter_{state['iteration']:05d}.pt"))
        if stop["signal"] is not None:
            print(f"\nstopped by signal {stop['signal']} after {state['frames']} frames; checkpoint at {ckpt_path}")
            break
    bar.close()
    collector.shutdown()
    for s, h in previous_handlers.items():
        signal.signal(s, h)
    if stop["signal"] is None:
        save_checkpoint()

    # ---------------------------------------------------------------- final evaluation
    if last_eval is None:
        last_eval = evaluate(actor, scenario, episodes=cfg.eval.episodes, seed=cfg.eval.seed,
                             env=make_env(cfg, scenario, cfg.eval.episodes, cfg.eval.seed))
    summary = {
        **{k: v for k, v in last_eval.items() if isinstance(v, (int, float, str)) or v is None},
        "frames": state["frames"],
        "train_collisions_per_drone": state["collisions_team"] + state["collisions_obstacle"],
        "train_collisions_team_per_drone": state["collisions_team"],
        "train_collisions_obstacle_per_drone": state["collisions_obstacle"],
        "test_collisions_per_drone": last_eval["collisions_per_drone"],
        "wall_time_s": state["wall"],
        "algorithm": cfg.algorithm, "safety": cfg.safety, "init": cfg.env.init, "seed": cfg.seed,
        "completed": stop["signal"] is None,
    }
    (run_dir / "eval.json").write_text(json.dumps(summary, indent=2))
    logger.finish()
    print(json.dumps({k: summary[k] for k in ("success_rate", "success_ci_low", "success_ci_high", "frames",
                                              "train_collisions_per_drone", "test_collisions_per_drone",
                                              "wall_time_s")}, indent=2))
    print(f"run directory: {run_dir}")


if __name__ == "__main__":
    main()
