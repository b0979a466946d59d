"""Config → env and actor: what a recipe builds, and loading a saved run's policy."""

from __future__ import annotations

from functools import partial

from omegaconf import DictConfig, OmegaConf

from safe_torchrl.checkpoint import load
from safe_torchrl.envs import DroneScenario
from safe_torchrl.factory import make_env as build_env
from safe_torchrl.models import make_actor
from safe_torchrl.training.config import make_scenario, route_assist, shield_kwargs, target_hold, upgrade_config

__all__ = ["base_env", "make_env", "env_factory", "build_actor", "load_policy"]


def base_env(env):
    """The MultiDroneEnv under any transforms."""
    return getattr(env, "base_env", env)


def make_env(cfg: DictConfig, scenario: DroneScenario, num_envs: int, seed: int):
    """The batched env of a run; with ``safety=filter`` the shield is part of it."""
    return env_factory(cfg, scenario, num_envs, seed)()


def env_factory(cfg: DictConfig, scenario: DroneScenario, num_envs: int, seed: int):
    """A picklable zero-argument callable building :func:`make_env`'s env (for workers, Ray actors)."""
    shield = shield_kwargs(cfg) if cfg.safety == "filter" else None  # the losses never see this shield
    return partial(build_env, scenario, num_envs, seed, cfg.device, shield)


def build_actor(cfg: DictConfig, scenario: DroneScenario, assist="as_trained", hold="as_trained"):
    """The run's deterministic actor and its last module (``make_actor`` with every option the config sets).

    ``assist``: "as_trained" (the config's ``model.route_assist``), or the route assist to build it
    with instead (None: the learned actor alone; [θ0, θ1]); ``hold`` likewise for the target hold
    (``model.target_hold``; None or [r_in, r_out]). Neither has weights, so a checkpoint's actor
    loads into any of them."""
    pick = lambda given, trained: trained if given == "as_trained" else None if given is None else tuple(  # noqa: E731
        float(b) for b in given)
    return make_actor(scenario, cfg.safety, cfg.model.hidden, cfg.model.share_params, cfg.device,
                      layer_kwargs=shield_kwargs(cfg), route_assist=pick(assist, route_assist(cfg)),
                      encoder=cfg.model.get("encoder", None), action=cfg.model.get("action", "acceleration"),
                      target_hold=pick(hold, target_hold(cfg)))


def load_policy(path, device: str = "cpu", assist="as_trained", shield=None, env=None, hold="as_trained"):
    """(actor, scenario, training config, checkpoint) of a saved run, the actor shielded as trained
    (``assist``, ``hold``: see :func:`build_actor`), or with the shield options in ``shield`` (a mapping,
    e.g. ``{"rows": "discrete"}``) or the scene's fields in ``env`` (e.g. ``{"world_size": 3.0}``)
    changed; the returned config says which.

    Raises:
        ValueError: an unknown ``shield``/``env`` key, a bad value, or a scene the saved actor cannot
            fly (its networks are sized to the drones, obstacles and dimension it was trained on).
    """
    ckpt = load(path)
    cfg = upgrade_config(OmegaConf.create(ckpt["config"]))
    cfg.device = device
    trained = make_scenario(cfg)
    for group, changes in (("shield", shield), ("env", env)):
        if changes:
            unknown = sorted(set(changes) - set(cfg[group]))
            if unknown:
                raise ValueError(f"unknown {group}.* keys {unknown}; the run's {group} has {sorted(cfg[group])}")
            cfg[group] = OmegaConf.merge(cfg[group], OmegaConf.create(dict(changes)))
    scenario = make_scenario(cfg)
    if env:
        agnostic = cfg.model.get("encoder", None) == "swarm"  # its networks read any N and M
        sized = [f"{k}={getattr(trained, k)!r}" for k in ("n_drones", "n_obstacles", "dim", "observation")
                 if getattr(trained, k) != getattr(scenario, k) and not (agnostic and k in ("n_drones", "n_obstacles"))]
        if sized:
            what = ("dimension or observation" if agnostic else
                    "number of drones or obstacles, dimension or observation (model.encoder=swarm can)")
            raise ValueError(f"this policy's networks are sized to the scene it was trained on ({', '.join(sized)}), "
                             f"so it cannot fly another {what}; change only the other env.* fields "
                             "(world_size, dt, max_steps, init, ...)")
    actor, _ = build_actor(cfg, scenario, assist, hold)
    actor.load_state_dict(ckpt["actor"])
    return actor, scenario, cfg, ckpt
