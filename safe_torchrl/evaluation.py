"""Deterministic evaluation of (shielded) policies on :class:`MultiDroneEnv`, with honest intervals.

Four layers, each usable on its own:

* :func:`wilson_interval`: the Wilson score interval of a success count (well behaved at 0/n and
  n/n, where the normal approximation collapses to a zero-width interval);
* :func:`episode_metrics`: pure accounting on a [E, T] rollout (one episode per env): success,
  reached-at-end, reached-ever, collisions per drone, reward, and the safety shield's
  diagnostics when the rollout carries them;
* :func:`efficiency_metrics`: how fast and how smoothly the drones get home (arrival and
  completion steps, path ratio, control effort, action rate), per episode and drone and in summary,
  from a trajectory; :func:`completion_ratio` compares two controllers on the episodes both complete;
* :func:`evaluate`: runs ``episodes`` deterministic episodes in one batched env and returns the
  metrics (and, on request, the trajectories as numpy arrays for plots).

Conventions (all counts are over the T *transitions* of an episode, i.e. the states reached
after each action, ``("next", ...)`` in the rollout; the initial state, which the policy cannot
influence, is not counted):

* an episode is a **success** when every drone is within ζ (``scenario.target_tolerance``) of its
  target at the last step *and* no drone touched a teammate or an obstacle at any step;
* **reached-at-end** drops the collision condition; **reached-ever** asks that every drone was
  within ζ at some step (not necessarily the same step, not necessarily the last);
* a **contact-step** is one (drone, step) with a physical contact; ``collisions_team_per_drone``
  is the number of team contact-steps summed over the episode, averaged over drones and
  episodes (likewise for obstacles); ``collisions_per_drone`` is their sum, so a step touching
  both a teammate and an obstacle counts twice;
* **reward per drone**: the return of each drone (sum over steps), averaged over drones; mean
  and population standard deviation (ddof = 0) over episodes;
* shield diagnostics are read from ``("next", "agents", "shield")`` when an
  :class:`~safe_torchrl.safety.HOCBFSafetyTransform` shields the env (there the root copy lags
  one step behind), else from ``("agents", "shield")`` when the policy ends in a
  :class:`~safe_torchrl.safety.HOCBFSafetyLayer`; without either they are reported as None.
"""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import Callable, Dict, Optional, Tuple

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from safe_torchrl.envs import dynamics
from safe_torchrl.envs.buildings import box_distance
from safe_torchrl.envs.multi_drone_env import MultiDroneEnv
from safe_torchrl.envs.scenario import DroneScenario
from safe_torchrl.safety.layer import DIAGNOSTICS as _DIAGNOSTICS

__all__ = ["wilson_interval", "episode_metrics", "shield_metrics", "evaluate", "failure_modes", "barrier_gaps",
           "contact_accounting", "efficiency_metrics", "completion_ratio",
           "SHIELD_METRICS", "EFFICIENCY_METRICS"]

#: Keys of the shield metrics; they are None when the rollout carries no shield diagnostics.
SHIELD_METRICS = (
    "slack_share",
    "slack_mean",
    "slack_max",
    "intervention_mean",
    "intervention_share",
    "active_rows_mean",
    "qp_fail_share",
)
#: Keys of the efficiency metrics (:func:`efficiency_metrics`); None where nothing defines them.
EFFICIENCY_METRICS = (
    "arrival_share",
    "arrival_step_mean",
    "completion_step_mean",
    "completion_time_mean_s",
    "path_ratio_mean",
    "control_effort_mean",
    "action_rate_mean",
    "action_rate_at_target_mean",
    "action_rate_at_target_per_umax",
)
#: An intervention (‖u_safe − u_nom‖) above this counts as the shield changing the action.
INTERVENTION_THRESHOLD = 1e-6

_INFO = ("agents", "info")
_SHIELD = ("agents", "shield")


# ---------------------------------------------------------------------------------------- Wilson
def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> Tuple[float, float]:
    """Wilson score interval for a binomial proportion ``successes / trials``.

    With p̂ = k/n and z the two-sided normal quantile of ``confidence``:
    centre = (p̂ + z²/2n) / (1 + z²/n), half-width = z/(1 + z²/n) · √(p̂(1 − p̂)/n + z²/4n²).
    At k = 0 the lower end is exactly 0 and at k = n the upper end is exactly 1.

    Args:
        successes: number of successes k, 0 ≤ k ≤ trials.
        trials: number of trials n ≥ 1.
        confidence: coverage in (0, 1), default 0.95.

    Returns:
        (low, high) as python floats.

    Raises:
        ValueError: trials < 1, k outside [0, n], non-integer counts, or confidence outside (0, 1).

    Examples:
        >>> tuple(round(x, 4) for x in wilson_interval(0, 10))
        (0.0, 0.2775)
        >>> tuple(round(x, 4) for x in wilson_interval(50, 100))
        (0.4038, 0.5962)
        >>> wilson_interval(1, 0)
        Traceback (most recent call last):
        ...
        ValueError: wilson_interval needs trials >= 1, got 0
    """
    for name, value in (("successes", successes), ("trials", trials)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"wilson_interval needs an integer {name}, got {value!r}")
    successes, trials = int(successes), int(trials)
    if trials < 1:
        raise ValueError(f"wilson_interval needs trials >= 1, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval needs 0 <= successes <= trials, got {successes} of {trials}")
    if not (isinstance(confidence, (int, float)) and 0.0 < confidence < 1.0):
        raise ValueError(f"wilson_interval needs 0 < confidence < 1, got {confidence!r}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    n, p = float(trials), successes / trials
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2.0 * n)) / denom
    half = (z / denom) * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n))
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return float(low), float(high)


def _rate(prefix: str, flags: torch.Tensor) -> Dict[str, float]:
    k, n = int(flags.sum()), int(flags.numel())
    low, high = wilson_interval(k, n)
    return {f"{prefix}_rate": k / n, f"{prefix}_ci_low": low, f"{prefix}_ci_high": high}


# ---------------------------------------------------------------------------------------- accounting
def _get(td: TensorDictBase, key) -> Optional[torch.Tensor]:
    return td.get(key, None)


def _agent_flags(td: TensorDictBase, key, shape: torch.Size, what: str) -> torch.Tensor:
    """A per-(episode, step, drone) tensor [E, T, N] from a [E, T, N] or [E, T, N, 1] entry."""
    value = _get(td, key)
    if value is None:
        raise KeyError(f"episode_metrics needs the rollout key {key} ({what})")
    if value.dim() == len(shape) + 1 and value.shape[-1] == 1:
        value = value.squeeze(-1)
    if value.shape != shape:
        raise ValueError(f"rollout key {key} must have shape {tuple(shape)} (+ trailing 1), got {tuple(value.shape)}")
    return value


def _shield_source(rollout: TensorDictBase) -> Optional[TensorDictBase]:
    """Where the shield's diagnostics of each step's executed action live (None when absent)."""
    for prefix in (("next", *_SHIELD), _SHIELD):  # next first: the root copy of a transform lags a step
        sub = _get(rollout, prefix)
        if sub is not None and all(_get(sub, name) is not None for name in _DIAGNOSTICS):
            return sub
    return None


def _check_rollout(rollout, scenario) -> Tuple[int, int, int]:
    if not isinstance(rollout, TensorDictBase):
        raise TypeError(f"rollout must be a TensorDict, got {type(rollout).__name__}")
    if not isinstance(scenario, DroneScenario):
        raise TypeError(f"scenario must be a DroneScenario, got {type(scenario).__name__}")
    if rollout.batch_dims != 2:
        raise ValueError(
            f"rollout must have batch dims [episodes, steps] (one episode per env), got {tuple(rollout.batch_size)}"
        )
    e, t = rollout.batch_size
    if e < 1 or t < 1:
        raise ValueError(f"rollout must hold at least one episode and one step, got {tuple(rollout.batch_size)}")
    done = _get(rollout, ("next", "done"))
    if done is not None and t > 1 and bool(done.reshape(e, t, -1)[:, :-1].any()):
        raise ValueError(
            "the rollout has an episode ending before its last step: episode_metrics expects one episode "
            "per env (roll out exactly scenario.max_steps steps with break_when_any_done=False)"
        )
    return e, t, scenario.n_drones


def episode_metrics(rollout: TensorDictBase, scenario: DroneScenario) -> dict:
    """Success, collision, reward and shield accounting on a [E, T] rollout of :class:`MultiDroneEnv`.

    The rollout holds one episode per env (E episodes of T = ``scenario.max_steps`` steps, as
    ``env.rollout(scenario.max_steps, policy, break_when_any_done=False)`` returns). It must carry
    ``("next", "agents", "info", "reached"|"collision_team"|"collision_obstacle")`` and
    ``("next", "agents", "reward")`` ([E, T, N, 1] or [E, T, N]); shield diagnostics are optional
    (see the module docstring for where they are looked up and every definition).

    Returns:
        A flat JSON-serialisable dict (python ints/floats, None for absent shield metrics):
        ``episodes``, ``steps``, ``n_drones``;
        ``success_rate``, ``success_ci_low``, ``success_ci_high`` (Wilson 95 %), and the same three
        for ``reached_end``, ``reached_ever`` and ``collision_free`` (no contact in the episode);
        GCBF+'s per-drone ``safety_rate`` (share of drones never in contact in their episode) and
        ``reach_rate`` (share of drones home at the end); ``collisions_team_per_drone``, ``collisions_obstacle_per_drone``, ``collisions_per_drone``;
        ``reward_per_drone_mean``, ``reward_per_drone_std``;
        ``shield`` (bool: diagnostics found) and :data:`SHIELD_METRICS`: ``slack_share`` (agent-steps
        with slack > 0), ``slack_mean``, ``slack_max``, ``intervention_mean``,
        ``intervention_share`` (agent-steps with intervention > 1e-6), ``active_rows_mean``,
        ``qp_fail_share`` (agent-steps with ``qp_ok`` False).
        Plus one nested entry ``per_episode``: a dict of length-E lists (``success``,
        ``reached_end``, ``reached_ever`` as 0/1 ints; ``collisions_team``,
        ``collisions_obstacle`` (contact-steps per drone), ``reward_per_drone`` as floats). Pop it
        (``metrics.pop("per_episode")``) before logging the scalars.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from safe_torchrl.envs import DroneScenario
        >>> sc = DroneScenario(n_drones=2, n_obstacles=0, max_steps=4)
        >>> flags = lambda: torch.zeros(3, 4, 2, 1, dtype=torch.bool)
        >>> info = {"reached": flags(), "collision_team": flags(), "collision_obstacle": flags()}
        >>> info["reached"][0, -1] = True              # episode 0: both drones home at the end
        >>> info["reached"][1, -1] = True              # episode 1: too, but drone 0 collided once
        >>> info["collision_team"][1, 2, 0] = True
        >>> td = TensorDict({"next": {"agents": {"info": info, "reward": torch.zeros(3, 4, 2, 1)}}}, [3, 4])
        >>> m = episode_metrics(td, sc)
        >>> m["success_rate"], m["reached_end_rate"], m["collisions_team_per_drone"]
        (0.3333333333333333, 0.6666666666666666, 0.16666666666666666)
        >>> m["slack_share"] is None
        True
        >>> m["safety_rate"], m["reach_rate"]  # GCBF+'s: 5 of 6 drones never in contact, 4 of 6 home
        (0.8333333333333334, 0.6666666666666666)
    """
    e, t, n = _check_rollout(rollout, scenario)
    shape = torch.Size([e, t, n])
    reached = _agent_flags(rollout, ("next", *_INFO, "reached"), shape, "reached flags").bool()
    team = _agent_flags(rollout, ("next", *_INFO, "collision_team"), shape, "team contact flags").bool()
    obstacle = _agent_flags(rollout, ("next", *_INFO, "collision_obstacle"), shape, "obstacle contact flags").bool()
    reward = _agent_flags(rollout, ("next", "agents", "reward"), shape, "per-drone reward").double()

    reached_end = reached[:, -1].all(-1)  # [E]
    reached_ever = reached.any(1).all(-1)
    collided = (team | obstacle).any(-1).any(-1)
    success = reached_end & ~collided
    team_steps = team.sum(1).double().mean(-1)  # [E] contact-steps per drone
    obstacle_steps = obstacle.sum(1).double().mean(-1)
    episode_reward = reward.sum(1).mean(-1)  # [E] return per drone

    out: dict = {"episodes": e, "steps": t, "n_drones": n}
    out.update(_rate("success", success))
    out.update(_rate("reached_end", reached_end))
    out.update(_rate("reached_ever", reached_ever))
    out.update(_rate("collision_free", ~collided))
    # GCBF+'s two per-drone metrics (Zhang et al. 2024): drones never in contact, drones home at the end
    out["safety_rate"] = float((~(team | obstacle).any(1)).double().mean())
    out["reach_rate"] = float(reached[:, -1].double().mean())
    out["collisions_team_per_drone"] = float(team_steps.mean())
    out["collisions_obstacle_per_drone"] = float(obstacle_steps.mean())
    out["collisions_per_drone"] = float((team_steps + obstacle_steps).mean())
    out["reward_per_drone_mean"] = float(episode_reward.mean())
    out["reward_per_drone_std"] = float(episode_reward.std(correction=0))
    out.update(_shield_metrics(rollout, shape))
    out["per_episode"] = {
        "success": success.int().tolist(),
        "reached_end": reached_end.int().tolist(),
        "reached_ever": reached_ever.int().tolist(),
        "collisions_team": team_steps.tolist(),
        "collisions_obstacle": obstacle_steps.tolist(),
        "reward_per_drone": episode_reward.tolist(),
    }
    return out


def _shield_metrics(rollout: TensorDictBase, shape: torch.Size) -> dict:
    source = _shield_source(rollout)
    if source is None:
        return {"shield": False, **{k: None for k in SHIELD_METRICS}}
    slack, intervention, active, ok = (
        _agent_flags(source, name, shape, f"shield {name}") for name in _DIAGNOSTICS
    )
    slack, intervention = slack.double(), intervention.double()
    return {
        "shield": True,
        "slack_share": float((slack > 0).double().mean()),
        "slack_mean": float(slack.mean()),
        "slack_max": float(slack.max()),
        "intervention_mean": float(intervention.mean()),
        "intervention_share": float((intervention > INTERVENTION_THRESHOLD).double().mean()),
        "active_rows_mean": float(active.double().mean()),
        "qp_fail_share": float((~ok.bool()).double().mean()),
    }


def shield_metrics(rollout: TensorDictBase) -> dict:
    """The shield's diagnostics (:data:`SHIELD_METRICS`, None when absent) of any batch of
    transitions with batch dims ``rollout.batch_size`` — e.g. a collector's batch in training."""
    source = _shield_source(rollout)
    if source is None:
        return _shield_metrics(rollout, torch.Size())
    return _shield_metrics(rollout, source.get(_DIAGNOSTICS[0]).shape[: rollout.batch_dims + 1])


# ---------------------------------------------------------------------------------------- trajectories
def _motion(rollout: TensorDictBase, scenario: DroneScenario) -> Dict[str, Optional[torch.Tensor]]:
    """Positions [E, T+1, N, d] (index 0: the initial state), targets [E, N, d], executed and
    nominal actions [E, T, N, d] (nominal None when absent) of a [E, T] rollout."""
    first = rollout[:, 0]
    position = torch.cat(
        [first.get(("agents", "position")).unsqueeze(1), rollout.get(("next", "agents", "position"))], 1
    )
    # Executed action: the transform's safe action when the env is shielded, else the policy's.
    safe = _get(rollout, ("next", "agents", "safe_action"))
    policy_action = rollout.get(("agents", "action"))
    executed = (policy_action if safe is None else safe).clamp(-scenario.u_max, scenario.u_max)
    nominal = _get(rollout, ("agents", "nominal_action"))
    if nominal is None and safe is not None:
        nominal = policy_action  # under a transform the policy's own action is the nominal one
    return {"position": position, "target": first.get(("agents", "target")),  # targets are static
            "executed": executed, "nominal": nominal}


def _trajectories(rollout: TensorDictBase, scenario: DroneScenario, success: list,
                  motion: dict) -> Dict[str, np.ndarray]:
    """Numpy arrays for plots; see :func:`evaluate` for the list (``motion``: :func:`_motion` of the rollout)."""
    a = lambda x: x.detach().cpu().numpy()  # noqa: E731
    first = rollout[:, 0]
    position, target, executed, nominal = (motion[k] for k in ("position", "target", "executed", "nominal"))
    obstacles = first.get(("obstacles", "position"))
    radius = first.get(("obstacles", "radius"))
    # Barriers h = ‖Δp‖² − δ², δ_t = 2 r_d + margin and δ_k = r_d + R_k + margin (the safety layer's).
    delta_t = scenario.team_safety_distance
    diff = position.unsqueeze(-2) - position.unsqueeze(-3)  # [E, T+1, N, N, d]
    h_team = diff.square().sum(-1) - delta_t**2
    eye = torch.eye(scenario.n_drones, dtype=torch.bool, device=h_team.device)
    h_team = h_team.masked_fill(eye, float("inf"))
    delta_o = scenario.drone_radius + radius + scenario.barrier_margin  # [E, M]
    offset = position.unsqueeze(-2) - obstacles.unsqueeze(1).unsqueeze(1)  # [E, T+1, N, M, d]
    h_obstacle = offset.square().sum(-1) - delta_o[:, None, None, :].square()
    flag = lambda name: a(rollout.get(("next", *_INFO, name)).squeeze(-1).bool())  # noqa: E731
    out = {
        "positions": a(position),
        "velocities": a(torch.cat([first.get(("agents", "velocity")).unsqueeze(1),
                                   rollout.get(("next", "agents", "velocity"))], 1)),
        "targets": a(target),
        "obstacles": a(obstacles),
        "radii": a(radius),
        "actions": a(executed),
        "h_team": a(h_team),
        "h_obstacle": a(h_obstacle),
        "h_team_min": a(h_team.amin(-1) if scenario.n_drones > 1
                        else h_team.new_full(h_team.shape[:-1], float("inf"))),
        "h_obstacle_min": a(h_obstacle.amin(-1) if scenario.n_obstacles > 0
                            else h_obstacle.new_full(h_obstacle.shape[:-1], float("inf"))),
        "target_distance": a((target.unsqueeze(1) - position).norm(dim=-1)),
        "reached": flag("reached"),
        "collision_team": flag("collision_team"),
        "collision_obstacle": flag("collision_obstacle"),
        "success": np.asarray(success, dtype=bool),
    }
    if scenario.buildings:  # h = dist(p, box)² − δ_b² per building, and the boxes (the same in every episode)
        low, high = scenario.building_bounds(position.dtype, position.device)
        h_building = box_distance(position, low, high).square() - scenario.building_safety_distance ** 2
        out["h_building"] = a(h_building)
        out["h_building_min"] = a(h_building.amin(-1))
        out["buildings"] = np.stack([a(low), a(high)], 1)  # [K, 2, d]
    if nominal is not None:
        out["nominal_actions"] = a(nominal)
    source = _shield_source(rollout)
    if source is not None:
        out["slack"] = a(source.get("slack").squeeze(-1))
        out["intervention"] = a(source.get("intervention").squeeze(-1))
    return out


# ---------------------------------------------------------------------------------------- efficiency
def _mean_or_none(values: np.ndarray) -> Optional[float]:
    """The mean of the finite entries of ``values`` (NaN marks an undefined one), None when there are none."""
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else None


def efficiency_metrics(trajectories: Dict[str, np.ndarray], scenario: DroneScenario) -> dict:
    """How fast and how smoothly each drone gets home, from a recorded trajectory.

    ``trajectories`` holds, as :func:`evaluate` records them (E episodes, T steps, N drones, d dims):
    ``positions`` [E, T+1, N, d] (index s is the state after s actions, s = 0 the initial state),
    ``targets`` [E, N, d] and ``actions`` [E, T, N, d], the executed ones (u_t is applied at state
    t and leads to state t+1). Optional: ``reached`` [E, T, N], the env's flags of states 1..T;
    when present they decide "within ζ" there, so that the arrivals agree with the accounting of
    :func:`episode_metrics` to the last bit (the initial state always uses the positions). Other
    keys are ignored. With ζ = ``scenario.target_tolerance``, Δt = ``scenario.dt``, d_s = ‖target −
    p_s‖ and w_s = [d_s ≤ ζ] (per episode and drone):

    * **arrival step** k = min{s ∈ 0..T : w_s = w_{s+1} = … = w_T = 1}, the first state from which
      the drone stays within ζ until the end; undefined (NaN) when w_T = 0. A drone that is home
      and leaves again has not arrived until it is back for good. A drone arrives exactly when it is
      home at the last step, so the share of drones that arrive equals ``reach_rate``;
    * **completion step** of an episode: max over its drones of k, defined only when every drone
      arrives (those are the reached-at-end episodes); its **time** is k·Δt seconds;
    * **path length** L = Σ_{s<k} ‖p_{s+1} − p_s‖ (up to the arrival step) over the **straight-line
      distance** D = d_0 from start to target: **path ratio** L / D, for drones that arrive and start
      farther than ζ from their target (NaN otherwise). It is ≥ (D − ζ)/D, so it can dip just below 1;
    * **control effort** Σ_{t<T} ‖u_t‖²·Δt (km²/s³) over the whole episode, every drone;
    * **action rate**: the mean of ‖u_t − u_{t−1}‖ over t = 1..T−1 (km/s², NaN when T = 1); **at
      target**: the same mean over the steps t ≥ k+1, i.e. the pairs of actions both applied at
      states ≥ k, inside ζ for good (NaN when the drone does not arrive or arrives at k ≥ T − 1).
      A drone hovering under bang-bang thrust ±u_max on one axis has an action rate of 2·u_max
      there, a smooth hover 0; ``action_rate_at_target_per_umax`` is the summary over u_max.

    Returns:
        Per episode and drone, numpy float64 [E, N] with NaN where undefined: ``arrival_step``,
        ``path_length``, ``straight_distance``, ``path_ratio``, ``control_effort``, ``action_rate``,
        ``action_rate_at_target``; ``arrived`` [E, N] (bool); per episode [E]: ``completion_step``,
        ``completion_time_s`` (NaN where a drone does not arrive). And ``summary``, a dict of
        :data:`EFFICIENCY_METRICS` (python floats, None when nothing defines them):
        ``arrival_share`` (arrived drones / E·N), ``arrival_step_mean`` (over arrived drones),
        ``completion_step_mean`` and ``completion_time_mean_s`` (over completed episodes),
        ``path_ratio_mean`` (over the drones with a path ratio), ``control_effort_mean`` and
        ``action_rate_mean`` (over all drones), ``action_rate_at_target_mean`` (over the drones with
        one) and ``action_rate_at_target_per_umax`` (that over ``scenario.u_max``).

    Raises:
        KeyError: a required array is missing. ValueError: shapes that do not fit together or the
        scenario's drone count.

    Examples:
        >>> import numpy as np
        >>> from safe_torchrl.envs import DroneScenario
        >>> sc = DroneScenario(n_drones=1, n_obstacles=0, dt=0.5, u_max=0.02)
        >>> x = np.array([0.0, 0.1, 0.2, 0.3, 0.3, 0.3])          # flies 0.3 km in 3 steps, then holds
        >>> traj = {"positions": np.stack([x, 0 * x], -1)[None, :, None], "targets": np.array([[[0.3, 0.0]]]),
        ...         "actions": np.zeros((1, 5, 1, 2))}
        >>> eff = efficiency_metrics(traj, sc)
        >>> eff["arrival_step"], eff["completion_time_s"], eff["path_ratio"]
        (array([[3.]]), array([1.5]), array([[1.]]))
        >>> eff["summary"]["control_effort_mean"], eff["summary"]["action_rate_at_target_mean"]
        (0.0, 0.0)
    """
    for key in ("positions", "targets", "actions"):
        if key not in trajectories:
            raise KeyError(f"efficiency_metrics needs the trajectory array {key!r}")
    position = np.asarray(trajectories["positions"], dtype=np.float64)
    target = np.asarray(trajectories["targets"], dtype=np.float64)
    action = np.asarray(trajectories["actions"], dtype=np.float64)
    if position.ndim != 4 or position.shape[1] < 2:
        raise ValueError(f"positions must be [E, T+1, N, d] with T >= 1, got {position.shape}")
    e, t1, n, d = position.shape
    t = t1 - 1
    if target.shape != (e, n, d) or action.shape != (e, t, n, d):
        raise ValueError(f"targets must be [E, N, d] = {(e, n, d)} and actions [E, T, N, d] = {(e, t, n, d)}, "
                         f"got {target.shape} and {action.shape}")
    if n != scenario.n_drones:
        raise ValueError(f"the trajectories have {n} drones, the scenario {scenario.n_drones}")
    zeta, dt = scenario.target_tolerance, scenario.dt

    distance = np.linalg.norm(target[:, None] - position, axis=-1)  # [E, T+1, N]
    within = distance <= zeta
    reached = trajectories.get("reached")
    if reached is not None:
        reached = np.asarray(reached, dtype=bool)
        if reached.shape != (e, t, n):
            raise ValueError(f"reached must be [E, T, N] = {(e, t, n)}, got {reached.shape}")
        within = np.concatenate([within[:, :1], reached], axis=1)
    # stays[s]: within ζ at every state s..T (non-decreasing in s, so its first True is the arrival)
    stays = np.flip(np.logical_and.accumulate(np.flip(within, 1), axis=1), 1)
    arrived = stays[:, -1]  # [E, N]
    first = np.argmax(stays, axis=1)  # [E, N]; 0 where the drone never arrives (masked below)
    arrival = np.where(arrived, first, np.nan).astype(np.float64)
    complete = arrived.all(-1)  # [E]
    completion = np.where(complete, np.where(arrived, first, 0).max(-1, initial=0), np.nan).astype(np.float64)

    step_length = np.linalg.norm(np.diff(position, axis=1), axis=-1)  # [E, T, N]
    travelled = np.concatenate([np.zeros((e, 1, n)), np.cumsum(step_length, axis=1)], axis=1)  # [E, T+1, N]
    path_length = np.where(arrived, np.take_along_axis(travelled, first[:, None], axis=1)[:, 0], np.nan)
    straight = distance[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        path_ratio = np.where(arrived & (straight > zeta), path_length / straight, np.nan)

    effort = (action**2).sum(-1).sum(1) * dt  # [E, N]
    change = np.linalg.norm(np.diff(action, axis=1), axis=-1)  # [E, T-1, N]; entry j is ‖u_{j+1} − u_j‖
    if t > 1:
        rate = change.mean(1)
        steps = np.arange(1, t)[None, :, None]  # the t of each entry
        hover = arrived[:, None] & (steps >= first[:, None] + 1)  # both actions applied at states >= k
        count = hover.sum(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            rate_at_target = np.where(count > 0, (change * hover).sum(1) / count, np.nan)
    else:
        rate = rate_at_target = np.full((e, n), np.nan)

    at_target = _mean_or_none(rate_at_target)
    summary = {
        "arrival_share": float(arrived.mean()),
        "arrival_step_mean": _mean_or_none(arrival),
        "completion_step_mean": _mean_or_none(completion),
        "completion_time_mean_s": _mean_or_none(completion * dt),
        "path_ratio_mean": _mean_or_none(path_ratio),
        "control_effort_mean": _mean_or_none(effort),
        "action_rate_mean": _mean_or_none(rate),
        "action_rate_at_target_mean": at_target,
        "action_rate_at_target_per_umax": None if at_target is None else at_target / scenario.u_max,
    }
    return {
        "arrived": arrived,
        "arrival_step": arrival,
        "completion_step": completion,
        "completion_time_s": completion * dt,
        "path_length": path_length,
        "straight_distance": straight,
        "path_ratio": path_ratio,
        "control_effort": effort,
        "action_rate": rate,
        "action_rate_at_target": rate_at_target,
        "summary": summary,
    }


def _completion_array(x) -> np.ndarray:
    if isinstance(x, dict):
        if "completion_step" in x:
            x = x["completion_step"]
        elif isinstance(x.get("per_episode"), dict) and "completion_step" in x["per_episode"]:
            x = x["per_episode"]["completion_step"]
        else:
            raise KeyError("completion_ratio needs per-episode completion steps: an efficiency_metrics result, "
                           "an evaluate result (per_episode) or an array")
    return np.array([np.nan if v is None else v for v in np.asarray(x, dtype=object).ravel()], dtype=np.float64)


def completion_ratio(a, b, episodes=None) -> Optional[float]:
    """Mean completion time of controller ``a`` over that of ``b`` on the episodes both complete.

    With c_a, c_b the per-episode completion steps (NaN or None where not every drone arrives) of
    the same E episodes (same scenario and seed) and S = {e : both defined} (∩ ``episodes`` when
    given, a boolean mask [E], e.g. the episodes both solve): ratio = (Σ_{e∈S} c_a[e]) /
    (Σ_{e∈S} c_b[e]), a ratio of means (so it is the same in steps or seconds). Below 1: ``a``
    gets everyone home faster on the episodes both manage.

    Args:
        a, b: per-episode completion steps or times [E] (array-like), or the dict returned by
            :func:`efficiency_metrics` or :func:`evaluate` (its ``per_episode["completion_step"]``).
        episodes: optional boolean mask [E] restricting S further.

    Returns:
        The ratio as a python float, None when S is empty (or b's sum is 0).

    Examples:
        >>> completion_ratio([10, 20, None, 40], [5, 10, 10, float("nan")])   # episodes 0 and 1: 15 / 7.5
        2.0
        >>> completion_ratio([10, 20], [5, 10], episodes=[False, True])
        2.0
        >>> completion_ratio([None, 3], [4, None]) is None
        True
    """
    ca, cb = _completion_array(a), _completion_array(b)
    if ca.shape != cb.shape:
        raise ValueError(f"completion_ratio needs the same episodes for a and b, got {ca.size} and {cb.size}")
    both = np.isfinite(ca) & np.isfinite(cb)
    if episodes is not None:
        mask = np.asarray(episodes, dtype=bool).ravel()
        if mask.shape != ca.shape:
            raise ValueError(f"episodes must be a boolean mask of {ca.size} episodes, got {mask.size}")
        both &= mask
    if not both.any() or cb[both].sum() == 0:
        return None
    return float(ca[both].sum() / cb[both].sum())


# ---------------------------------------------------------------------------------------- evaluate
def _base_scenario(env: EnvBase) -> Optional[DroneScenario]:
    base = getattr(env, "base_env", env)
    return getattr(base, "scenario", None)


def evaluate(
    policy: Callable,
    scenario: DroneScenario,
    episodes: int = 100,
    seed: Optional[int] = 0,
    device: torch.device | str = "cpu",
    record: bool = False,
    env: Optional[EnvBase] = None,
    env_transform: Optional[Callable[[EnvBase], EnvBase]] = None,
    progress: bool = False,
) -> dict:
    """Run ``episodes`` deterministic episodes in one batched env and return :func:`episode_metrics`.

    The episodes run at once in ``MultiDroneEnv(scenario, num_envs=episodes, seed=seed)`` for
    exactly ``scenario.max_steps`` steps, under ``torch.no_grad()``, with TorchRL's exploration
    type set to ``DETERMINISTIC`` and any ``nn.Module`` policy temporarily in ``eval()`` mode
    (its train/eval flags are restored afterwards). The same seed gives the same scenes, so two
    calls with the same deterministic policy and seed return identical metrics. No progress bar
    is printed unless ``progress`` (this runs inside training loops that have their own).

    Args:
        policy: a callable that reads the rollout's tensordict and writes ``("agents", "action")``
            (a TensorDictModule, a TensorDictSequential ending in an HOCBFSafetyLayer, ...).
        scenario: the scene.
        episodes: number of episodes E ≥ 1 (= the env's batch size).
        seed: scene seed; with a caller-supplied ``env`` the env is re-seeded with it, unless None.
        device: device of the default env.
        record: also return ``"trajectories"`` (numpy arrays, not JSON-serialisable; pop them).
        env: an env to use instead of the default one, e.g. a ``MultiDroneEnv`` with an
            ``HOCBFSafetyTransform`` appended; its batch size must be ``[episodes]``.
        env_transform: a callable applied to the default env (``lambda env:
            env.append_transform(HOCBFSafetyTransform.from_scenario(sc))``); not with ``env``.
        progress: a tqdm bar over the episode's steps (for long ones: a 1,024-drone episode takes minutes).

    Returns:
        The dict of :func:`episode_metrics`, plus the summary of :func:`efficiency_metrics` on the
        executed trajectory (:data:`EFFICIENCY_METRICS`: ``arrival_share``, ``arrival_step_mean``,
        ``completion_step_mean``, ``completion_time_mean_s``, ``path_ratio_mean``,
        ``control_effort_mean``, ``action_rate_mean``, ``action_rate_at_target_mean``,
        ``action_rate_at_target_per_umax``; None where undefined, e.g. when no drone arrives) and
        ``per_episode["completion_step"]`` (int, None where not every drone arrives; for
        :func:`completion_ratio`); plus with ``record=True`` ``"trajectories"``, a dict of
        numpy arrays (E episodes, T steps, N drones, M obstacles, d dims):
        ``positions``, ``velocities`` [E, T+1, N, d] (index 0 is the initial state); ``targets``
        [E, N, d]; ``obstacles`` [E, M, d]; ``radii`` [E, M]; ``actions`` [E, T, N, d] (executed:
        the transform's safe action if present, else the policy's, saturated at ±u_max as the env
        does); ``nominal_actions`` [E, T, N, d] (only when the policy writes
        ``("agents", "nominal_action")``, or the policy's raw action under a transform);
        ``h_team`` [E, T+1, N, N] (h = ‖p_i − p_j‖² − δ_t², +inf on the diagonal);
        ``h_obstacle`` [E, T+1, N, M] (h = ‖p_i − o_k‖² − δ_k², δ_k = r_d + R_k + margin, i.e.
        ``scenario.obstacle_safety_distance`` for the scenario's obstacles); ``h_team_min``,
        ``h_obstacle_min`` [E, T+1, N] (+inf without teammates/obstacles); ``target_distance``
        [E, T+1, N]; ``reached``, ``collision_team``, ``collision_obstacle`` [E, T, N] (bool);
        ``success`` [E] (bool); with shield diagnostics, ``slack``, ``intervention`` [E, T, N]; and in a scene
        with buildings ``h_building`` [E, T+1, N, K] (h = dist(p_i, box_k)² − δ_b²), ``h_building_min``
        [E, T+1, N] and ``buildings`` [K, 2, d] (each box's low and high corners).

    Raises:
        TypeError: policy not callable, scenario not a DroneScenario, env not an EnvBase.
        ValueError: episodes < 1, env of the wrong batch size or scenario, env and env_transform both given.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from safe_torchrl.envs import DroneScenario
        >>> sc = DroneScenario(max_steps=20)
        >>> still = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 2),
        ...                          in_keys=[("agents", "observation")], out_keys=[("agents", "action")])
        >>> metrics = evaluate(still, sc, episodes=8, seed=0, record=True)
        >>> traj = metrics.pop("trajectories"); per_episode = metrics.pop("per_episode")
        >>> metrics["success_rate"], metrics["episodes"], metrics["slack_share"] is None
        (0.0, 8, True)
        >>> traj["positions"].shape, traj["actions"].shape, traj["h_obstacle"].shape
        ((8, 21, 3, 2), (8, 20, 3, 2), (8, 21, 3, 2))
    """
    if not callable(policy):
        raise TypeError(f"policy must be callable (a TensorDictModule or similar), got {type(policy).__name__}")
    if not isinstance(scenario, DroneScenario):
        raise TypeError(f"scenario must be a DroneScenario, got {type(scenario).__name__}")
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be an int >= 1, got {episodes!r}")
    episodes = int(episodes)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
        raise ValueError(f"seed must be an int or None, got {seed!r}")
    if env is not None and env_transform is not None:
        raise ValueError("give either env or env_transform, not both")
    if env_transform is not None and not callable(env_transform):
        raise TypeError(f"env_transform must be callable, got {type(env_transform).__name__}")

    if env is None:
        env = MultiDroneEnv(scenario, num_envs=episodes, seed=seed, device=device)
        if env_transform is not None:
            env = env_transform(env)
            if not isinstance(env, EnvBase):
                raise TypeError(f"env_transform must return a TorchRL env, got {type(env).__name__}")
    else:
        if not isinstance(env, EnvBase):
            raise TypeError(f"env must be a TorchRL EnvBase, got {type(env).__name__}")
        if seed is not None:
            env.set_seed(int(seed))
    if tuple(env.batch_size) != (episodes,):
        raise ValueError(f"the env's batch size must be [episodes] = [{episodes}], got {list(env.batch_size)}")
    env_scenario = _base_scenario(env)
    if env_scenario is not None and env_scenario != scenario:
        raise ValueError("the env was built for a different scenario than the one passed to evaluate")

    modules = list(policy.modules()) if isinstance(policy, torch.nn.Module) else []
    modes = [m.training for m in modules]
    try:
        for m in modules:
            m.train(False)
        bar = tqdm(total=scenario.max_steps, unit="step", desc="evaluate", leave=False) if progress else None

        def after_step(env, tensordict):  # (not called after the last step)
            _forget_observations(env, tensordict)
            if bar is not None:
                bar.update()

        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(scenario.max_steps, policy, callback=after_step, break_when_any_done=False)
        if bar is not None:
            bar.update()
            bar.close()
        rollout = rollout.exclude(*_OBSERVATIONS)
    finally:
        for m, mode in zip(modules, modes):
            m.training = mode
    if tuple(rollout.batch_size) != (episodes, scenario.max_steps):
        raise RuntimeError(
            f"the rollout has batch size {list(rollout.batch_size)}, expected [{episodes}, {scenario.max_steps}]"
        )
    metrics = episode_metrics(rollout, scenario)
    per_episode = metrics.pop("per_episode")
    motion = _motion(rollout, scenario)
    numpy = lambda key: motion[key].detach().cpu().numpy()  # noqa: E731
    efficiency = efficiency_metrics(
        {"positions": numpy("position"), "targets": numpy("target"), "actions": numpy("executed"),
         "reached": rollout.get(("next", *_INFO, "reached")).squeeze(-1).bool().cpu().numpy()},
        scenario,
    )
    metrics.update(efficiency["summary"])
    per_episode["completion_step"] = [None if math.isnan(c) else int(c) for c in efficiency["completion_step"]]
    metrics["per_episode"] = per_episode
    if record:
        metrics["trajectories"] = _trajectories(rollout, scenario, metrics["per_episode"]["success"], motion)
    return metrics


#: The policy's input, never a metric: [B, N, obs] with obs growing as N (route layout), so a swarm episode's worth
#: of them (1,024 drones × 1,960 steps: about 150 GB) would not fit in memory. evaluate keeps none past its step.
_OBSERVATIONS = (("agents", "observation"), ("next", "agents", "observation"))


def _forget_observations(env, tensordict: TensorDictBase) -> None:
    """``env.rollout``'s callback: the step just stored keeps everything but its observations. New sub-tensordicts
    replace the stored ones (the next step's input shares them, and still needs its observation)."""
    for group in (("agents",), ("next", "agents")):
        sub = tensordict.get(group, None)
        if sub is not None and "observation" in sub.keys():
            tensordict.set(group, sub.exclude("observation"))


def barrier_gaps(trajectories: Dict[str, np.ndarray], scenario: DroneScenario) -> Tuple[np.ndarray, np.ndarray]:
    """Each drone's distance (km) to every obstacle's and teammate's safety distance at the last step.

    From :func:`evaluate`'s recorded ``trajectories`` (h = ‖r‖² − δ², so the gap is √(h + δ²) − δ):
    obstacles [E, N, M] (then the buildings', [E, N, M + K], where the scene has some); teammates [E, N, N],
    +inf on the diagonal.
    """
    delta_k = scenario.drone_radius + np.asarray(trajectories["radii"]) + scenario.barrier_margin  # [E, M]
    h_obs = np.asarray(trajectories["h_obstacle"])[:, -1]  # [E, N, M]
    gaps_obs = np.sqrt(np.maximum(h_obs + delta_k[:, None, :] ** 2, 0.0)) - delta_k[:, None, :]
    if trajectories.get("h_building") is not None:  # buildings are obstacles here: [E, N, M + K]
        delta_b = scenario.building_safety_distance
        h_building = np.asarray(trajectories["h_building"])[:, -1]
        gaps_obs = np.concatenate([gaps_obs, np.sqrt(np.maximum(h_building + delta_b**2, 0.0)) - delta_b], -1)
    delta_t = scenario.team_safety_distance
    h_team = np.asarray(trajectories["h_team"])[:, -1]  # [E, N, N], +inf on the diagonal
    gaps_team = np.sqrt(np.maximum(h_team + delta_t**2, 0.0)) - delta_t
    return gaps_obs, gaps_team


def failure_modes(trajectories: Dict[str, np.ndarray], scenario: DroneScenario, near: float = 0.05,
                  short: float = 0.05) -> Dict[str, int]:
    """Where each drone ended, from :func:`evaluate`'s recorded ``trajectories``.

    Every drone of every episode is counted once, by its state at the last step, in the first
    class that applies: ``home`` (within ζ of its target); ``wedged`` (within ``near`` km —
    default: the barrier margin — of two or more safety distances at once, obstacles or
    teammates: a concave corner, e.g. the gap between two obstacles whose safety discs overlap,
    out of which only backing away leads); ``obstacle_barrier`` (within ``near`` of one
    obstacle's safety distance δ_k — the CBF-QP's boundary equilibrium when its target is behind
    the obstacle); ``teammate_barrier`` (within ``near`` of one teammate's δ_t); ``short``
    (within ``short`` km of its target, in free space); ``other``.

    Examples:
        >>> import numpy as np
        >>> from safe_torchrl.envs import DroneScenario
        >>> sc = DroneScenario(n_drones=3, n_obstacles=1)
        >>> dist = np.array([[[0.9, 0.9, 0.9], [0.005, 0.04, 0.5]]])   # [E=1, T+1=2, N=3]
        >>> h_obs = np.ones((1, 2, 3, 1)); h_obs[0, -1, 2, 0] = 0.001  # drone 2 on the obstacle's barrier
        >>> h_team = np.ones((1, 2, 3, 3)); h_team[..., [0, 1, 2], [0, 1, 2]] = np.inf
        >>> traj = {"target_distance": dist, "h_obstacle": h_obs, "h_team": h_team, "radii": np.array([[0.2]])}
        >>> failure_modes(traj, sc)
        {'home': 1, 'wedged': 0, 'obstacle_barrier': 1, 'teammate_barrier': 0, 'short': 1, 'other': 0}
    """
    dist = np.asarray(trajectories["target_distance"])[:, -1]  # [E, N]
    gaps_obs, gaps_team = barrier_gaps(trajectories, scenario)
    near_obs, near_team = (gaps_obs <= near).sum(-1), (gaps_team <= near).sum(-1)
    home = dist <= scenario.target_tolerance
    wedged = ~home & (near_obs + near_team >= 2)
    on_obstacle = ~home & ~wedged & (near_obs >= 1)
    on_team = ~home & ~wedged & ~on_obstacle & (near_team >= 1)
    is_short = ~home & ~wedged & ~on_obstacle & ~on_team & (dist <= short)
    other = ~(home | wedged | on_obstacle | on_team | is_short)
    return {"home": int(home.sum()), "wedged": int(wedged.sum()), "obstacle_barrier": int(on_obstacle.sum()),
            "teammate_barrier": int(on_team.sum()), "short": int(is_short.sum()), "other": int(other.sum())}


def _last_step(flags: np.ndarray) -> list:
    """Per episode of ``flags`` [E, T], the 1-based step of its last flagged step (0 for none)."""
    return [int(np.nonzero(row)[0].max()) + 1 if row.any() else 0 for row in flags]


def contact_accounting(trajectories: dict, drone_radius: float) -> dict:
    """Split the contact-steps of recorded ``trajectories`` (see :func:`safe_torchrl.evaluation.evaluate`).

    A state's contacts use the env's rule (:func:`safe_torchrl.envs.dynamics.contacts`); the
    flags ``collision_team|obstacle`` [E, T, N] are those of the states after each step, and the
    start state [E, N] is evaluated here from the recorded positions. ``episodes_with_contact``
    counts the episodes with a contact-step as the evaluation counts them (after a step, so a start
    contact parted by the first step is not one); a success needs none, so ``1 - episodes_with_contact
    / episodes`` bounds the success rate.

    With shield diagnostics in the record (``slack`` [E, T, N], the slack of the action taken at
    state t), the agent-steps where no safe action existed are split the same way: in episodes
    that start with a contact or not, and those of a drone in contact with nothing at that state
    (``slack_steps_while_free``; a drone inside a safety distance it does not touch, as a UI start
    may place it, can still need slack there), with the step of the last one.
    """
    tr = trajectories
    geo = dynamics.geometry(torch.as_tensor(tr["positions"][:, 0]), torch.as_tensor(tr["targets"]),
                            torch.as_tensor(tr["obstacles"]))
    team0, obstacle0 = dynamics.contacts(geo, torch.as_tensor(tr["radii"]), drone_radius)
    start = (team0 | obstacle0).numpy()  # [E, N]
    # contact-steps as the evaluation counts them: a teammate contact and an obstacle contact are two
    counts = tr["collision_team"].astype(np.int64) + tr["collision_obstacle"].astype(np.int64)  # [E, T, N]
    contact = np.concatenate([start[:, None], counts > 0], axis=1)  # [E, T+1, N], in contact at state t
    free = np.cumsum(~contact, axis=1) > 0  # contact-free at some state <= t
    after_free = counts * free[:, :-1]  # contacts at state t+1 of a drone that was free at some state <= t
    steps = counts.sum(axis=(1, 2))  # per episode
    starts = start.any(-1)
    last = _last_step(counts.sum(-1) > 0)
    out = {}
    if tr.get("slack") is not None:
        needed = np.asarray(tr["slack"]) > 0  # [E, T, N]: the action at state t needed slack
        per_episode = needed.sum(axis=(1, 2))
        out = {
            "slack_steps": int(needed.sum()),
            "slack_steps_in_episodes_starting_in_contact": int(per_episode[starts].sum()),
            "slack_steps_in_other_episodes": int(per_episode[~starts].sum()),
            "slack_steps_while_free": int((needed & ~contact[:, :-1]).sum()),
            "last_slack_step_max": int(max(_last_step(needed.any(-1)))),
        }
    return {
        "episodes": int(len(counts)),
        "contact_steps_per_drone_per_episode": float(counts.sum() / (counts.shape[0] * counts.shape[2])),
        "episodes_starting_in_contact": int(starts.sum()),
        "drones_starting_in_contact": int(start.sum()),
        "contact_steps": int(steps.sum()),
        "episodes_with_contact": int((steps > 0).sum()),
        "contact_steps_in_episodes_starting_in_contact": int(steps[starts].sum()),
        "contact_steps_in_other_episodes": int(steps[~starts].sum()),
        "contact_steps_after_free": int(after_free.sum()),
        "episodes_with_contact_after_free": int((after_free.sum(axis=(1, 2)) > 0).sum()),
        "last_contact_step_max": int(max(last)),
        "last_contact_step_median": float(np.median([s for s in last if s > 0])) if any(last) else 0.0,
        **out,
    }
