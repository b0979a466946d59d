"""Recipe configuration: one set of defaults, the objects a config names, and its validation.

The ``env``, ``shield`` and ``model`` groups of a recipe config take their defaults from the
library itself — :class:`DroneScenario`'s fields, :class:`HOCBFSafetyLayer`'s keyword defaults
and :func:`make_actor`'s — through the structured configs of :data:`SCHEMA`, which a recipe's
yaml lists first in its ``defaults``; so a recipe trains exactly the system a user composes from
the components, and its yaml restates a value only where it differs on purpose. The schema also
makes hydra refuse an unknown key (``env.foo=1``) at the command line.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import typing
from functools import partial
from typing import Dict, Optional

from omegaconf import DictConfig, OmegaConf

from safe_torchrl.envs import DroneScenario
from safe_torchrl.models import ACTIONS, DEFAULT_ACTION, DEFAULT_HIDDEN, DEFAULT_ROUTE_ASSIST, ENCODERS
from safe_torchrl.safety.layer import HOCBFSafetyLayer

__all__ = ["ALGORITHMS", "SAFETY", "RETIRED", "SCHEMA", "register_schema", "make_scenario", "shield_kwargs",
           "route_assist", "target_hold", "intervention_penalty", "upgrade_config", "require", "require_positive_ints",
           "require_intervention_penalty", "validate_shared", "validate_action_chain", "validate_config",
           "unknown_keys", "refuse_unknown_keys", "refuse_renamed_overrides", "trained_with_ppo"]

ALGORITHMS = ("maddpg", "iddpg")
SAFETY = ("hocbf", "filter", "none")

#: Layer arguments a config does not set: the scene's (from ``env``: radii, margin, bounds, period), the keys (``keys``
#: and every ``*_key``: a recipe's env has the default layout), the dtype.
_NOT_SHIELD_CONFIG = {"drone_radius", "margin", "u_max", "v_max", "dt", "step_model", "k1", "k2", "differentiable",
                      "solver_dtype", "keys"}


def _shield_fields():
    params = inspect.signature(HOCBFSafetyLayer.__init__).parameters.values()
    return [(p.name, typing.Any, dataclasses.field(default=p.default)) for p in params
            if p.kind is p.KEYWORD_ONLY and p.name not in _NOT_SHIELD_CONFIG and not p.name.endswith("_key")]


#: ``env.*``: every DroneScenario field at its default, and the number of parallel scenes.
EnvConfig = dataclasses.make_dataclass(
    "EnvConfig", [(f.name, typing.Any, dataclasses.field(default=f.default)) for f in dataclasses.fields(DroneScenario)]
    + [("num_envs", int, dataclasses.field(default=32))])
#: ``shield.*``: HOCBFSafetyLayer's configurable keywords at their defaults.
ShieldConfig = dataclasses.make_dataclass("ShieldConfig", _shield_fields())


@dataclasses.dataclass
class ModelConfig:
    """``model.*``: :func:`~safe_torchrl.models.make_actor` / ``make_critic`` options."""

    hidden: typing.Any = DEFAULT_HIDDEN
    share_params: bool = False
    route_assist: typing.Any = None  # [θ0, θ1]: the route assist (DEFAULT_ROUTE_ASSIST's blend)
    encoder: typing.Any = None  # null: the observation vector (sized to the scene); swarm: any N and M
    action: str = DEFAULT_ACTION  # what the network outputs: velocity (a setpoint) | acceleration (the paper's)
    target_hold: typing.Any = None  # null, or [r_in, r_out] target tolerances: a smooth PD hold at the target


#: The library-default groups of a recipe config (see the module docstring).
SCHEMA = {"env": EnvConfig, "shield": ShieldConfig, "model": ModelConfig}


def register_schema(name: str = "library", groups: Optional[Dict[str, str]] = None) -> None:
    """Store the :data:`SCHEMA` groups in hydra's ConfigStore as ``env/library``, ``shield/library`` and
    ``model/library``, for a yaml's ``defaults: [{env: library}, {shield: library}, {model: library}, _self_]``.

    ``groups`` maps the config groups to store to the schema's (default: all three under their own
    names), e.g. ``{"env": "env", "shield": "shield"}`` for a recipe with its own ``model`` (the PPO recipe)."""
    from hydra.core.config_store import ConfigStore

    for group, schema in (groups or {g: g for g in SCHEMA}).items():
        ConfigStore.instance().store(group=group, name=name, node=SCHEMA[schema])


#: Options that earlier versions had and that were retired (docs/experiment_log.md says why), with
#: the value at which they did nothing: a checkpoint that used another value cannot be rebuilt.
RETIRED = {
    "shield.escape_mode": "add", "shield.escape_merge": False, "shield.gradient_leak": 0.0,
    "optim.intervention_coef": 0.0, "optim.saturation_coef": 0.0,
}


def refuse_renamed_overrides(overrides, safety=("filter", "none")) -> None:
    """Raise a ValueError naming today's option for every command-line override that uses a renamed one: the
    PPO recipe's ``shield=true|false`` switch and its ``shield_kwargs.*`` became the DDPG recipe's ``safety``
    and ``shield.*``.

    ``overrides``: hydra's command-line arguments (``sys.argv[1:]``; flags such as ``-m`` and ``--cfg job``
    pass). ``shield=VALUE`` (also ``+shield=``, a sweep's ``shield=true,false``) is refused for any VALUE but
    ``library``, since ``shield`` is now the group of the shield's options, and ``shield_kwargs[.KEY]=VALUE``
    always; ``shield.KEY=VALUE`` passes. ``safety``: the recipe's safety modes, for the message.

    A recipe calls this before hydra: hydra reads ``shield=false`` as a choice in the ``shield`` group and
    fails on the bool ("Config group override must be a string or a list. Got bool") before any callback
    (:class:`~safe_torchrl.training.RecipeCheck`) could say what to write instead; so nothing is written.
    """
    modes = "|".join(safety)
    bad = []
    for override in overrides:
        if override.startswith("-") or "=" not in override:
            continue
        key, value = override.lstrip("+~").split("=", 1)
        group, _, sub = key.partition(".")
        if key == "shield" and value != "library":
            # shield=true appended the shield to the env (today's filter), shield=false ran without it
            switch = [{"true": "filter", "false": "none", **{m: m for m in safety}}.get(v.strip().lower())
                      for v in value.split(",")]
            instead = f"safety={','.join(switch)}" if all(switch) else f"safety={modes}"
            bad.append(f"config {override} is a renamed option: write {instead} (safety={modes} switches the "
                       "shield, filter appending it to the env; shield.* holds its options, e.g. "
                       "shield.poles=[0.2,0.2])")
        elif group == "shield_kwargs":
            instead = f"shield.{sub}={value}" if sub else "shield.KEY=VALUE"
            bad.append(f"config {override} is a renamed option: write {instead} (shield.* holds the shield's "
                       f"options, any HOCBFSafetyLayer keyword; safety={modes} switches it)")
    if bad:
        raise ValueError("; ".join(bad))


def trained_with_ppo(cfg) -> bool:
    """Whether a run's config is ``recipes/ippo_shielded.py``'s (it has a ``ppo`` group), not the DDPG recipe's."""
    return "ppo" in cfg


def upgrade_config(cfg: DictConfig) -> DictConfig:
    """A saved run's config in today's terms: retired keys at their no-op values are dropped.

    Raises a ValueError naming the key when a run used a retired option, or an observation or
    action frame that no longer exists (the tag ``archive/pre-layout`` still builds those).
    """
    cfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))

    def refuse(what: str) -> None:
        raise ValueError(f"this run was trained with {what}, which safe_torchrl no longer has; "
                         "rebuild it with the release tagged archive/pre-layout")

    for key, inert in RETIRED.items():
        group, name = key.split(".")
        if group in cfg and name in cfg[group]:
            if cfg[group][name] != inert:
                refuse(f"{key}={cfg[group][name]!r}")
            del cfg[group][name]
    observation = cfg.env.get("observation", "paper")
    if observation not in ("paper", "route"):
        refuse(f"env.observation={observation!r}")
    # the PPO recipe's runs have their own model group; before it had model.action its actor sampled
    # accelerations in world coordinates, a network the actor of today cannot load
    if trained_with_ppo(cfg) and "action" not in cfg.model:
        raise ValueError("this PPO run's actor sampled accelerations in world coordinates, which "
                         "recipes/ippo_shielded.py's actor no longer does (it samples in the route frame and "
                         "passes the sample through model.action, model.route_assist and model.target_hold): "
                         "train it again")
    if not trained_with_ppo(cfg):
        # the frame now follows the observation; runs from before model.action_frame (and the assist)
        # existed acted in the heading frame
        if "action_frame" in cfg.model or "route_assist" not in cfg.model:
            frame = cfg.model.pop("action_frame", "heading")
            if observation == "route" and frame != "route":
                refuse(f"model.action_frame={frame!r} with the route observation")
        cfg.model.setdefault("route_assist", None)  # runs from before the assist had none
        cfg.model.setdefault("encoder", None)  # runs from before the swarm encoder
        cfg.model.setdefault("action", "acceleration")  # and before velocity setpoints
        cfg.model.setdefault("target_hold", None)  # and before the target hold
    if "env" in cfg:  # runs from before the graph planner routed by the local rule
        cfg.env.setdefault("route_planner", "local")
    if "shield" in cfg and "rows" not in cfg.shield:  # runs from before the discrete-time rows used the paper's
        cfg.shield.rows = "continuous"
    return cfg


def make_scenario(cfg: DictConfig) -> DroneScenario:
    """DroneScenario from ``cfg.env`` (every field but ``num_envs``); bad values name the key."""
    fields = {f.name for f in dataclasses.fields(DroneScenario)}
    given = OmegaConf.to_container(cfg.env, resolve=True)
    unknown = sorted(set(given) - fields - {"num_envs"})
    if unknown:
        raise ValueError(f"unknown env.* keys {unknown}; DroneScenario fields are {sorted(fields)}")
    try:
        return DroneScenario(**{k: v for k, v in given.items() if k in fields})
    except (TypeError, ValueError) as err:
        raise ValueError(f"bad env.* value: {err}") from None


def shield_kwargs(cfg: DictConfig) -> dict:
    """HOCBFSafetyLayer / HOCBFSafetyTransform keyword arguments from ``cfg.shield``."""
    kw = OmegaConf.to_container(cfg.shield, resolve=True)
    kw["poles"] = tuple(kw["poles"])
    return kw


def intervention_penalty(cfg: DictConfig) -> float:
    """λ of the env shield's intervention penalty (``HOCBFSafetyTransform(intervention_penalty=...)``), the
    config's top-level ``intervention_penalty``; 0.0 (none) for a config without it, e.g. an older run's."""
    return float(cfg.get("intervention_penalty", 0.0))


def target_hold(cfg: DictConfig):
    """The target hold's (r_in, r_out) in target tolerances, or None."""
    radii = cfg.model.get("target_hold", None)
    return None if radii is None else tuple(float(r) for r in radii)


def route_assist(cfg: DictConfig):
    """The route assist's (θ0, θ1) in degrees, or None."""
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


def require_intervention_penalty(cfg: DictConfig) -> None:
    """``intervention_penalty``: a finite number >= 0, and 0 unless ``safety=filter`` (the penalty is the env
    shield's, :class:`~safe_torchrl.safety.HOCBFSafetyTransform`'s). A config without the key passes."""
    value = cfg.get("intervention_penalty", 0.0)
    require(cfg, type(value) in (int, float) and math.isfinite(value) and value >= 0, "intervention_penalty",
            "a finite number >= 0 (λ of the env shield's intervention penalty; 0: none)")
    why = {"none": "there is no shield to intervene",
           "hocbf": "the penalty is the env's shield's (safety=filter); with hocbf the layer inside the actor makes "
                    "the actor's action the safe one"}
    require(cfg, value == 0 or cfg.safety == "filter", "intervention_penalty",
            f"0 with safety={cfg.safety}: {why.get(cfg.safety, 'the penalty is the shield of safety=filter')}")


def validate_shared(cfg: DictConfig) -> None:
    """The checks of the keys both recipes have (after their own ``safety`` check): the logger and QP backends
    and the intervention penalty."""
    need = partial(require, cfg)
    need(cfg.logger.backend in ("wandb", "csv"), "logger.backend", "wandb or csv")
    need(cfg.shield.backend in ("exact", "qpth"), "shield.backend", "exact or qpth")
    require_intervention_penalty(cfg)


def _increasing_pair(value, high: float = float("inf")) -> bool:
    """Whether ``value`` is a list [a, b] of numbers (not bools, which are ints) with 0 <= a < b <= high."""
    numbers = OmegaConf.is_list(value) and all(type(v) in (int, float) for v in value)
    return numbers and len(value) == 2 and 0 <= value[0] < value[1] <= high


def validate_action_chain(cfg: DictConfig) -> None:
    """The checks of what both recipes' actors put after their network (``make_nominal_chain``): ``model.action``,
    ``model.route_assist`` and ``model.target_hold``; and the PPO actor's ``model.scale_bounds`` where set."""
    need = partial(require, cfg)
    need(cfg.model.get("action", "acceleration") in ACTIONS, "model.action", f"one of {ACTIONS}")
    blend = cfg.model.get("route_assist", None)
    if blend is not None:
        need(_increasing_pair(blend, 180.0), "model.route_assist",
             "null or [θ0, θ1] degrees with 0 <= θ0 < θ1 <= 180")
        need(cfg.env.observation == "route", "model.route_assist",
             f"null unless env.observation=route (the assist reads the route from the observation): with "
             f"env.observation={cfg.env.observation} add model.route_assist=null")
    radii = cfg.model.get("target_hold", None)
    if radii is not None:
        need(_increasing_pair(radii), "model.target_hold",
             "null or [r_in, r_out] target tolerances with 0 <= r_in < r_out")
    bounds = cfg.model.get("scale_bounds", None)
    if bounds is not None:
        need(_increasing_pair(bounds) and bounds[0] > 0, "model.scale_bounds", "null or [low, high] with 0 < low < high")


def validate_config(cfg: DictConfig) -> None:
    """Fail at start, with the config key, on values that would fail (or mislead) later."""
    need = partial(require, cfg)
    need(cfg.resume in (True, False, "auto"), "resume", "true, false or auto")
    need(cfg.algorithm in ALGORITHMS, "algorithm", f"one of {ALGORITHMS}")
    need(cfg.safety in SAFETY, "safety", f"one of {SAFETY}")
    validate_shared(cfg)
    need(cfg.model.get("encoder", None) in ENCODERS, "model.encoder", "null or swarm")
    validate_action_chain(cfg)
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
    need(0 < float(cfg.optim.gamma) < 1, "optim.gamma", "in (0, 1)")
    need(0 < float(cfg.optim.tau) <= 1, "optim.tau", "in (0, 1]")
    need(0 < float(cfg.exploration.anneal_fraction) <= 1, "exploration.anneal_fraction", "in (0, 1]")
    imitation = cfg.optim.get("imitation", 0.0)
    need(type(imitation) in (int, float) and 0 <= imitation < float("inf"), "optim.imitation", "a number >= 0 (0: off)")
    if imitation:
        need(_increasing_pair(cfg.optim.get("imitation_blend", None), 180.0), "optim.imitation_blend",
             "[θ0, θ1] degrees with 0 <= θ0 < θ1 <= 180")
        need(cfg.env.observation == "route", "optim.imitation",
             f"0 unless env.observation=route (imitation reads the route from the observation): with "
             f"env.observation={cfg.env.observation} add optim.imitation=0")
    make_scenario(cfg)


def unknown_keys(cfg: DictConfig, base: DictConfig, open_keys=()) -> list:
    """Dotted keys of ``cfg`` that ``base`` lacks (``hydra`` and the subtrees in ``open_keys`` aside)."""
    def walk(node: dict, ref: dict, prefix: str):
        for key, value in node.items():
            path = f"{prefix}{key}"
            if path in open_keys or (not prefix and key == "hydra"):
                continue
            if key not in ref:
                yield path
            elif isinstance(value, dict) and isinstance(ref[key], dict):
                yield from walk(value, ref[key], path + ".")

    tree = lambda c: OmegaConf.to_container(c, resolve=False, throw_on_missing=False)  # noqa: E731
    return sorted(walk(tree(cfg), tree(base), ""))


def refuse_unknown_keys(cfg: DictConfig, open_keys=(), config_name: Optional[str] = None) -> None:
    """Refuse keys the running recipe's yaml does not have, however they were added.

    Hydra refuses ``foo=1`` for an unknown ``foo`` but lets ``+foo=1`` and ``++foo=1`` add it,
    where a typo would then be silently ignored. This composes the recipe's own config without
    overrides and compares: ``+experiment=...`` (a config group, adding no key) passes; a key
    under ``open_keys`` (e.g. evaluate's ``shield``, checked against the saved run) passes.
    Call it inside a ``hydra.main`` task or callback (``config_name``: the recipe's, default the
    running job's).
    """
    from hydra import compose
    from hydra.core.hydra_config import HydraConfig

    base = compose(config_name=config_name or HydraConfig.get().job.config_name)
    extra = unknown_keys(cfg, base, open_keys)
    if extra:
        raise ValueError(f"unknown config keys {extra} (added with + or ++): the recipe has no such option; "
                         f"its options are {sorted(k for k in base if k != 'hydra')} and their subkeys "
                         "(python recipes/<recipe>.py --cfg job lists them)")
