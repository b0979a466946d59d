"""What the recipes share: config → scenario/env/shield, validation, logging, loading a policy."""

from __future__ import annotations

import dataclasses
import os
from functools import partial
from pathlib import Path
from typing import Optional

from omegaconf import DictConfig, OmegaConf

from safe_torchrl.checkpoint import load
from safe_torchrl.envs import DroneScenario
from safe_torchrl.factory import make_env as build_env
from safe_torchrl.models import make_actor

ALGORITHMS = ("maddpg", "iddpg")
SAFETY = ("hocbf", "filter", "none")


def base_env(env):
    """The MultiDroneEnv under any transforms."""
    return getattr(env, "base_env", env)


def make_scenario(cfg: DictConfig) -> DroneScenario:
    """DroneScenario from ``cfg.env`` (every field but ``num_envs``); bad values name the key."""
    fields = {f.name for f in dataclasses.fields(DroneScenario)}
    given = OmegaConf.to_container(cfg.env, resolve=True)
    unknown = sorted(set(given) - fields - {"num_envs"})
    if unknown:
        raise ValueError(f"unknown env.* keys {unknown}; DroneScenario fields are {sorted(fields)}")
    try:
        return DroneScenario(**{k: v for k, v in given.items() if k in fields})
    except ValueError as err:
        raise ValueError(f"bad env.* value: {err}") from None


def shield_kwargs(cfg: DictConfig) -> dict:
    """HOCBFSafetyLayer / HOCBFSafetyTransform keyword arguments from ``cfg.shield``."""
    kw = OmegaConf.to_container(cfg.shield, resolve=True)
    kw["poles"] = tuple(kw["poles"])
    return kw


def make_env(cfg: DictConfig, scenario: DroneScenario, num_envs: int, seed: int):
    """The batched env of a run; with ``safety=filter`` the shield is part of it."""
    return env_factory(cfg, scenario, num_envs, seed)()


def env_factory(cfg: DictConfig, scenario: DroneScenario, num_envs: int, seed: int):
    """A picklable zero-argument callable building :func:`make_env`'s env (for workers, Ray actors)."""
    shield = shield_kwargs(cfg) if cfg.safety == "filter" else None  # the losses never see this shield
    return partial(build_env, scenario, num_envs, seed, cfg.device, shield)


def batch_frames(cfg: DictConfig) -> int:
    """Frames in one collected batch: ``frames_per_batch``, or with ``collector.sync=false`` one worker's share."""
    return cfg.collector.frames_per_batch // (1 if cfg.collector.sync else cfg.collector.num_workers)


def make_collector(cfg: DictConfig, scenario: DroneScenario, policy, total_frames: int, seed_offset: int = 0,
                   **kwargs):
    """TorchRL's collector for ``cfg.collector``: one process, K worker processes, or K Ray actors.

    With K workers each collects ``env.num_envs / K`` parallel scenes (its own seed) per batch, so a
    batch has the same [env.num_envs, max_steps] shape as in one process; the policy's weights
    (and buffers, e.g. the annealed exploration σ) are sent to the workers after every update.
    ``collector.sync=false`` (local backend) uses TorchRL's MultiAsyncCollector instead: each
    worker keeps collecting while the learner updates, and every batch is one worker's
    [env.num_envs / K, max_steps] (``frames_per_batch / K`` frames); off-policy DDPG does not
    mind that a batch may come from weights one update old.
    ``seed_offset`` moves the workers' scene streams (a resumed multi-worker run must not replay
    the scenes of its start; a one-process run restores its env generator exactly instead).
    """
    from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    k = cfg.collector.num_workers
    common = dict(frames_per_batch=cfg.collector.frames_per_batch, total_frames=total_frames,
                  reset_at_each_iter=True, **kwargs)
    if cfg.collector.backend == "local" and k == 1:
        return Collector(make_env(cfg, scenario, cfg.env.num_envs, cfg.seed), policy, **common)
    env_fns = [env_factory(cfg, scenario, cfg.env.num_envs // k, cfg.seed + 7919 * (i + 1) + seed_offset)
               for i in range(k)]
    if cfg.collector.backend == "local":
        # atomic: a worker copies each new set of weights between two policy calls, so no call reads
        # half an optimiser step (the asynchronous workers act while the learner updates)
        common.update(num_threads=1, num_sub_threads=1,
                      weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})
        if not cfg.collector.sync:
            common["frames_per_batch"] = batch_frames(cfg)
            return MultiAsyncCollector(env_fns, policy, **common)
        return MultiSyncCollector(env_fns, policy, cat_results=0, **common)
    from torchrl.collectors.distributed import RayCollector

    ray_init = {"address": cfg.collector.ray_address} if cfg.collector.ray_address else {"num_cpus": k}
    return RayCollector(env_fns, policy, collector_class=Collector, collector_kwargs=kwargs, num_collectors=k,
                        sync=True, ray_init_config=ray_init, remote_configs={"num_cpus": 1},
                        **{key: v for key, v in common.items() if key not in kwargs})


def build_actor(cfg: DictConfig, scenario: DroneScenario, assist="as_trained"):
    """The run's deterministic actor and its last module (``make_actor`` with every option the config sets).

    ``assist``: "as_trained" (the config's ``model.route_assist``), or the route assist to build it
    with instead (None: the learned actor alone; [θ0, θ1]); it has no weights, so a checkpoint's
    actor loads into either."""
    blend = route_assist(cfg) if assist == "as_trained" else None if assist is None else tuple(float(b) for b in assist)
    return make_actor(scenario, cfg.safety, cfg.model.hidden, cfg.model.share_params, cfg.device,
                      layer_kwargs=shield_kwargs(cfg), action_frame=action_frame(cfg), route_assist=blend)


def load_policy(path, device: str = "cpu", assist="as_trained"):
    """(actor, scenario, training config, checkpoint) of a saved run, the actor shielded as trained
    (``assist``: see :func:`build_actor`)."""
    ckpt = load(path)
    cfg = OmegaConf.create(ckpt["config"])
    cfg.device = device
    scenario = make_scenario(cfg)
    actor, _ = build_actor(cfg, scenario, assist)
    actor.load_state_dict(ckpt["actor"])
    return actor, scenario, cfg, ckpt


def action_frame(cfg: DictConfig) -> str:
    """The frame the actor acts in (runs from before ``model.action_frame`` existed: heading)."""
    return cfg.model.get("action_frame", "heading")


def route_assist(cfg: DictConfig):
    """The route assist's (θ0, θ1) in degrees, or None (runs from before ``model.route_assist``: None)."""
    blend = cfg.model.get("route_assist", None)
    return None if blend is None else tuple(float(b) for b in blend)


def require(cfg: DictConfig, ok: bool, key: str, rule: str) -> None:
    """Raise a ValueError naming the config key, its value and the rule it breaks."""
    if not ok:
        raise ValueError(f"config {key}={OmegaConf.select(cfg, key)!r} is invalid: must be {rule}")


def require_positive_ints(cfg: DictConfig, keys) -> None:
    for key in keys:
        value = OmegaConf.select(cfg, key)
        require(cfg, isinstance(value, int) and not isinstance(value, bool) and value > 0, key, "a positive int")


def validate_config(cfg: DictConfig) -> None:
    """Fail at start, with the config key, on values that would fail (or mislead) later."""
    need = partial(require, cfg)
    need(cfg.resume in (True, False, "auto"), "resume", "true, false or auto")
    need(cfg.algorithm in ALGORITHMS, "algorithm", f"one of {ALGORITHMS}")
    need(cfg.safety in SAFETY, "safety", f"one of {SAFETY}")
    need(cfg.logger.backend in ("wandb", "csv"), "logger.backend", "wandb or csv")
    need(cfg.shield.backend in ("exact", "qpth"), "shield.backend", "exact or qpth")
    need(action_frame(cfg) in ("heading", "route"), "model.action_frame", "heading or route")
    if action_frame(cfg) == "route":
        need(cfg.env.observation == "route", "model.action_frame",
             f"heading unless env.observation=route (the route frame needs the route): with "
             f"env.observation={cfg.env.observation} add model.action_frame=heading")
    blend = cfg.model.get("route_assist", None)
    if blend is not None:
        angles = OmegaConf.is_list(blend) and all(type(b) in (int, float) for b in blend)  # bools are ints
        need(angles and len(blend) == 2 and 0 <= blend[0] < blend[1] <= 180, "model.route_assist",
             "null or [θ0, θ1] degrees with 0 <= θ0 < θ1 <= 180")
        need(cfg.env.observation == "route", "model.route_assist",
             f"null unless env.observation=route (the assist reads the route from the observation): with "
             f"env.observation={cfg.env.observation} add model.route_assist=null")
    require_positive_ints(cfg, ("env.num_envs", "collector.frames_per_batch", "collector.total_frames", "buffer.size",
                                "buffer.batch_size", "optim.updates_per_batch", "eval.episodes", "eval.interval",
                                "checkpoint.interval", "threads"))
    need(cfg.collector.backend in ("local", "ray"), "collector.backend", "local or ray")
    need(isinstance(cfg.collector.num_workers, int) and cfg.collector.num_workers >= 1
         and cfg.env.num_envs % cfg.collector.num_workers == 0, "collector.num_workers",
         f"a positive int dividing env.num_envs={cfg.env.num_envs}")
    need(cfg.collector.frames_per_batch % cfg.env.num_envs == 0, "collector.frames_per_batch",
         f"a multiple of env.num_envs={cfg.env.num_envs}")
    need(cfg.collector.sync in (True, False), "collector.sync", "true or false")
    if not cfg.collector.sync:
        need(cfg.collector.backend == "local", "collector.sync",
             "true with collector.backend=ray (the asynchronous collector is the local multi-process one)")
        # every batch is one worker's share: the updates per batch are shared out the same way
        need(cfg.optim.updates_per_batch % cfg.collector.num_workers == 0, "optim.updates_per_batch",
             f"a multiple of collector.num_workers={cfg.collector.num_workers} with collector.sync=false")
    need(cfg.collector.total_frames >= cfg.collector.frames_per_batch, "collector.total_frames",
         f">= collector.frames_per_batch={cfg.collector.frames_per_batch}")
    need(cfg.buffer.batch_size <= cfg.buffer.size, "buffer.batch_size", f"<= buffer.size={cfg.buffer.size}")
    for key in ("optim.lr_actor", "optim.lr_critic", "optim.max_grad_norm", "optim.tau"):
        need(float(OmegaConf.select(cfg, key)) > 0, key, "> 0")
    need(float(cfg.optim.intervention_coef) >= 0, "optim.intervention_coef", ">= 0")
    need(float(cfg.optim.saturation_coef) >= 0, "optim.saturation_coef", ">= 0")
    need(0 < float(cfg.optim.gamma) < 1, "optim.gamma", "in (0, 1)")
    need(0 < float(cfg.optim.tau) <= 1, "optim.tau", "in (0, 1]")
    need(0 < float(cfg.exploration.anneal_fraction) <= 1, "exploration.anneal_fraction", "in (0, 1]")
    make_scenario(cfg)


class RunLogger:
    """Scalars to a CSV log (always) and to wandb offline (``logger.backend=wandb``)."""

    def __init__(self, cfg: DictConfig, run_dir: Path, wandb_id: Optional[str] = None) -> None:
        from torchrl.record.loggers.csv import CSVLogger

        name = f"{cfg.algorithm}_{cfg.safety}_{cfg.env.init}_s{cfg.seed}"
        self.loggers = [CSVLogger(exp_name="csv", log_dir=str(run_dir))]
        self.wandb_id = wandb_id
        if cfg.logger.backend == "wandb":
            from torchrl.record.loggers.wandb import WandbLogger

            os.environ.setdefault("WANDB_SILENT", "true")
            wandb = WandbLogger(
                exp_name=name, offline=True, save_dir=str(run_dir), id=wandb_id, project=cfg.logger.project,
                group=cfg.logger.group, config=OmegaConf.to_container(cfg, resolve=True), resume="allow",
            )
            self.wandb_id = wandb.experiment.id
            self.loggers.append(wandb)

    def log(self, metrics: dict, step: int) -> None:
        for logger in self.loggers:
            for key, value in metrics.items():
                logger.log_scalar(key, value, step=step)

    def finish(self) -> None:
        for logger in self.loggers:
            experiment = getattr(logger, "experiment", None)
            if hasattr(experiment, "finish"):
                experiment.finish()
