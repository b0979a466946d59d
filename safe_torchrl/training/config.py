"""Recipe configuration: the DroneScenario and shield arguments a config names, and its validation."""

from __future__ import annotations

import dataclasses
from functools import partial

from omegaconf import DictConfig, OmegaConf

from safe_torchrl.envs import DroneScenario

__all__ = ["ALGORITHMS", "SAFETY", "make_scenario", "shield_kwargs", "action_frame", "route_assist", "require",
           "require_positive_ints", "validate_config"]

ALGORITHMS = ("maddpg", "iddpg")
SAFETY = ("hocbf", "filter", "none")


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
