"""The paper's per-drone observation (eq. 20–24) as one TensorDict module.

Layout for drone i of N drones, M obstacles, dimension d (L = world size, D = world diagonal).
Other drones and targets are listed in the rolled order i, i+1, …, i+N−1 (mod N), so the own
target always comes first and the same network weights can serve every drone:

====  =====================================  ==============  =========================
part  content                                size            paper
====  =====================================  ==============  =========================
own   p_i / L, v_i / v_max                   2d              eq. 20
team  (p_i − p_j) / L for each teammate j    d(N−1)          eq. 21
dist  ‖t_k − p_i‖ / D for every target k     N               eq. 22 (distance)
bear  bearing to every target k, / π         N (2-D), 2N     eq. 22 (atan2; 3-D: azimuth,
                                             (3-D)           elevation / (π/2))
obs   ‖o_k − p_i‖ / D for every obstacle k   M               eq. 23
bld   ‖q_k − p_i‖ / D for every building k   K               (not in the paper)
====  =====================================  ==============  =========================

q_k is the point of building k nearest to the drone (:mod:`safe_torchrl.envs.buildings`); scenes
without buildings have no ``bld`` part.

``layout="route"`` (``observation="route"``, the default; not in the paper) is a different,
rotation-equivariant layout: every vector is expressed in the drone's heading frame R_i
(:mod:`safe_torchrl.envs.frames`, first axis towards its own target), and the actor acts in a
frame built from it (:class:`safe_torchrl.models.FrameToWorld`), so what it learns about one
geometry holds for every rotation of it:

====  ========================================================  =============
part  content                                                   size
====  ========================================================  =============
goal  ‖t_i − p_i‖ / D, min(‖t_i − p_i‖ / (10ζ), 1)               2
own   R_i v_i / v_max, R_i (p_i − centre) / L                   2d
obs   R_i (o_k − p_i) / L, ‖o_k − p_i‖ / D per obstacle         M(d+1)
bld   R_i (q_k − p_i) / L, ‖q_k − p_i‖ / D per building         K(d+1)
team  R_i (p_j − p_i) / L, ‖p_j − p_i‖ / D, R_i v_j / v_max,    (N−1)(3d+1)
      R_i (t_j − p_i) / L per teammate (rolled order)
route R_i w_i                                                   d
====  ========================================================  =============

With ``observed_neighbours`` k (``DroneScenario(observed_neighbours=k)``) the obs and team parts list
only each drone's k nearest obstacles and k nearest teammates by centre distance, nearest first:
min(k, M)(d+1) and min(k, N−1)(3d+1) values, so the observation of a swarm costs O(N·k) features
and its length does not depend on N once N > k.

w_i is the unit direction of a route round the cluster of safety discs that blocks the way to
the target (:func:`safe_torchrl.envs.route.route_direction`: obstacles as discs of radius
``route_radius``, teammates of ``route_team_radius``, towards the next corner of the way round the
buildings ``route_graph``); e1 when nothing blocks.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Sequence, Tuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from safe_torchrl.envs.buildings import box_offset
from safe_torchrl.envs.dynamics import geometry, rolled
from safe_torchrl.envs.frames import heading_frame, to_frame
from safe_torchrl.envs.route import check_planner, route_direction

__all__ = ["LAYOUTS", "observation_size", "encode_observation", "DroneObservationEncoder"]


LAYOUTS = ("paper", "route")


def _check_layout(layout: str, route_radius) -> None:
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if layout == "route" and route_radius is None:
        raise ValueError("layout='route' needs route_radius (the obstacle discs the route goes round)")
    if layout == "paper" and route_radius is not None:
        raise ValueError("route_radius is part of the route layout: pass layout='route'")


def _check_observed(layout: str, observed_neighbours) -> None:
    k = observed_neighbours
    if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 0):
        raise ValueError(f"observed_neighbours must be None or an int >= 0, got {k!r}")
    if k is not None and layout != "route":
        raise ValueError("observed_neighbours is part of the route layout: pass layout='route'")


def observation_size(n_drones: int, n_obstacles: int, dim: int, layout: str = "paper", n_buildings: int = 0,
                     observed_neighbours: Optional[int] = None) -> int:
    """Length of one drone's observation vector (see the module docstring for the layout; with
    ``observed_neighbours`` k the route layout lists min(k, M) obstacles and min(k, N − 1) teammates)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    _check_observed(layout, observed_neighbours)
    if layout == "route":
        k = observed_neighbours
        teammates = n_drones - 1 if k is None else min(k, n_drones - 1)
        obstacles = n_obstacles if k is None else min(k, n_obstacles)
        return 2 + 2 * dim + (obstacles + n_buildings) * (dim + 1) + teammates * (3 * dim + 1) + dim
    return 2 * dim + dim * (n_drones - 1) + n_drones * dim + n_obstacles + n_buildings


def encode_observation(
    position: torch.Tensor,
    velocity: torch.Tensor,
    target: torch.Tensor,
    obstacle_position: torch.Tensor,
    world_size: float,
    v_max: float,
    layout: str = "paper",
    geo: Optional[Dict[str, torch.Tensor]] = None,
    target_tolerance: float = 0.01,
    route_radius: Optional[float] = None,
    route_team_radius: Optional[float] = None,
    buildings: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
    route_graph=None,
    observed_neighbours: Optional[int] = None,
    route_planner: str = "local",
) -> torch.Tensor:
    """Observation of every drone: [..., N, observation_size].

    Inputs: positions, velocities and targets [..., N, d], obstacle centres [..., M, d].
    ``geo`` is :func:`safe_torchrl.envs.dynamics.geometry` of the same state, when the caller
    already has it (the simulator does, with the buildings' ``building_offset`` of
    :func:`~safe_torchrl.envs.buildings.box_offset` where there are some), to avoid computing the offsets twice. The route layout
    needs ``route_radius`` (the obstacle discs the route goes round) and takes
    ``route_team_radius`` (teammate discs; None: teammates do not block the route). ``buildings``:
    (low, high) [K, d] boxes (:func:`~safe_torchrl.envs.buildings.building_bounds`), and for the route
    layout ``route_graph``, their :class:`~safe_torchrl.envs.buildings.BuildingGraph`.
    ``observed_neighbours``: None (every obstacle and teammate), or k: the route layout's obstacle and
    team parts list each drone's k nearest of each by centre distance, nearest first. ``route_planner``:
    the route's ``planner`` (:func:`~safe_torchrl.envs.route.route_direction`).
    """
    _check_layout(layout, route_radius)
    _check_observed(layout, observed_neighbours)
    if geo is None:
        geo = geometry(position, target, obstacle_position)
    building = geo.get("building_offset")  # q_k − p_i [..., N, K, d], where the caller has it (the simulator)
    if building is None and buildings is not None and buildings[0].numel():
        building = box_offset(position, *(x.to(position) for x in buildings))
    if layout == "route":
        frame = heading_frame(position, target)  # [..., N, d, d]
        obs = _heading_observation(position, velocity, frame, geo, world_size, v_max, target_tolerance, building,
                                   observed_neighbours)
        route = route_direction(position, target, obstacle_position, route_radius, frame=frame,
                                team_radius=route_team_radius, graph=route_graph, planner=route_planner)
        return torch.cat([obs, to_frame(frame, route)], dim=-1)
    n, d = position.shape[-2], position.shape[-1]
    batch = position.shape[:-2]
    diag = world_size * math.sqrt(d)
    to_target = geo["target_offset"]  # coordinate-major [d, ..., N, N]
    interleave = lambda x: x.movedim(0, -1).reshape(*batch, n, -1)  # noqa: E731  [d, ..., N, K] -> [..., N, K*d]
    parts = [
        position / world_size,
        velocity / v_max,
        interleave(geo["team_offset"] / world_size),
        geo["target_distance"] / diag,
        torch.atan2(to_target[1], to_target[0]) / math.pi,
    ]
    if d == 3:
        horizontal = to_target[:2].square().sum(0).sqrt()
        parts.append(torch.atan2(to_target[2], horizontal) / (math.pi / 2))
    parts.append(geo["obstacle_distance"] / diag)
    if building is not None:
        parts.append(building.norm(dim=-1) / diag)
    return torch.cat(parts, dim=-1)


def _entities(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x [..., N, K, d] at idx [..., N, k] → [..., N, k, d]."""
    return x.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, x.shape[-1]))


def _heading_observation(position, velocity, frame, geo, world_size, v_max, target_tolerance, building=None,
                         observed=None):
    n, d = position.shape[-2], position.shape[-1]
    batch = position.shape[:-2]
    diag = world_size * math.sqrt(d)
    per_entity = lambda x: x.movedim(0, -1)  # noqa: E731  coordinate-major [d, ..., N, K] -> [..., N, K, d]
    goal = geo["target_distance"][..., :1]  # [..., N, 1]
    o_offset, o_distance = per_entity(geo["obstacle_offset"]), geo["obstacle_distance"]  # [..., N, M, d], [..., N, M]
    t_offset, t_distance = -per_entity(geo["team_offset"]), geo["team_distance"]  # p_j − p_i, rolled order j
    if observed is None:
        t_velocity, t_target = rolled(velocity)[..., 1:, :], per_entity(geo["target_offset"])[..., 1:, :]
    else:  # each drone's k nearest of each kind, nearest first (chosen before any per-pair feature is built)
        near_o = o_distance.topk(min(observed, o_distance.shape[-1]), dim=-1, largest=False).indices
        o_offset, o_distance = _entities(o_offset, near_o), o_distance.gather(-1, near_o)
        near_t = t_distance.topk(min(observed, n - 1), dim=-1, largest=False).indices  # rolled j: drone i + 1 + j
        mate = (torch.arange(n, device=position.device).unsqueeze(-1) + 1 + near_t) % n
        t_offset, t_distance = _entities(t_offset, near_t), t_distance.gather(-1, near_t)
        t_velocity = _entities(velocity.unsqueeze(-3).expand(*batch, n, n, d), mate)
        t_target = _entities(per_entity(geo["target_offset"])[..., 1:, :], near_t)
    obstacle_offset = to_frame(frame, o_offset) / world_size  # [..., N, M, d]
    team_offset = to_frame(frame, t_offset) / world_size  # [..., N, N−1, d]
    team_velocity = to_frame(frame, t_velocity) / v_max
    team_target = to_frame(frame, t_target) / world_size
    team = torch.cat([team_offset, (t_distance / diag).unsqueeze(-1), team_velocity, team_target], -1)
    obstacles = torch.cat([obstacle_offset, (o_distance / diag).unsqueeze(-1)], -1)
    parts = [
        goal / diag,
        (goal / (10 * target_tolerance)).clamp(max=1.0),
        to_frame(frame, velocity) / v_max,
        to_frame(frame, position - 0.5 * world_size) / world_size,
        obstacles.reshape(*batch, n, obstacles.shape[-2] * (d + 1)),  # explicit sizes: M or N−1 may be 0
    ]
    if building is not None:
        near = torch.cat([to_frame(frame, building) / world_size, (building.norm(dim=-1) / diag).unsqueeze(-1)], -1)
        parts.append(near.reshape(*batch, n, near.shape[-2] * (d + 1)))
    parts.append(team.reshape(*batch, n, team.shape[-2] * (3 * d + 1)))
    return torch.cat(parts, dim=-1)


class DroneObservationEncoder(TensorDictModuleBase):
    """Writes each drone's observation (paper eq. 20–24, or the route layout) from the physical state keys.

    Shared by :class:`~safe_torchrl.envs.MultiDroneEnv`, the PettingZoo twin, and usable inside a
    policy that wants to re-encode the state (e.g. after a model-based rollout).

    Args:
        world_size, v_max: normalisation constants (see :class:`DroneScenario`).
        layout: "paper" or "route" (see the module docstring).
        target_tolerance: ζ, the fine-resolution scale of the route layout's distance to the target.
        route_radius, route_team_radius: the route layout's obstacle and teammate disc radii.
        buildings, route_graph: the scene's buildings and their ways round (see :func:`encode_observation`;
            ``from_scenario`` takes the scenario's).
        observed_neighbours: None, or the route layout lists each drone's k nearest obstacles and teammates
            (see :func:`encode_observation`).
        route_planner: "local" or "graph", how the route layout's direction is found (see :func:`encode_observation`).
        in_keys: position, velocity, target, obstacle position keys.
        out_key: where the observation goes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from safe_torchrl.envs import DroneScenario, DroneObservationEncoder
        >>> td = TensorDict({("agents", "position"): torch.rand(5, 3, 2),
        ...                  ("agents", "velocity"): torch.zeros(5, 3, 2),
        ...                  ("agents", "target"): torch.rand(5, 3, 2),
        ...                  ("obstacles", "position"): torch.rand(5, 2, 2)}, batch_size=[5])
        >>> DroneObservationEncoder.from_scenario(DroneScenario(observation="paper"))(td)["agents", "observation"].shape
        torch.Size([5, 3, 16])
        >>> DroneObservationEncoder.from_scenario(DroneScenario())(td)["agents", "observation"].shape  # route
        torch.Size([5, 3, 28])
    """

    def __init__(
        self,
        world_size: float,
        v_max: float,
        layout: str = "paper",
        target_tolerance: float = 0.01,
        route_radius: Optional[float] = None,
        route_team_radius: Optional[float] = None,
        buildings: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
        route_graph=None,
        observed_neighbours: Optional[int] = None,
        route_planner: str = "local",
        in_keys: Sequence[NestedKey] = (
            ("agents", "position"),
            ("agents", "velocity"),
            ("agents", "target"),
            ("obstacles", "position"),
        ),
        out_key: NestedKey = ("agents", "observation"),
    ) -> None:
        super().__init__()
        _check_layout(layout, route_radius)
        self.world_size, self.v_max, self.layout = float(world_size), float(v_max), layout
        self.target_tolerance = float(target_tolerance)
        self.route_radius = None if route_radius is None else float(route_radius)
        self.route_team_radius = None if route_team_radius is None else float(route_team_radius)
        self.buildings, self.route_graph = buildings, route_graph
        _check_observed(layout, observed_neighbours)
        self.observed_neighbours = observed_neighbours
        self.route_planner = check_planner(route_planner, "route_planner")
        self.in_keys = list(in_keys)
        self.out_keys = [out_key]

    @classmethod
    def from_scenario(cls, scenario, **kwargs) -> "DroneObservationEncoder":
        kwargs.setdefault("buildings", scenario.building_bounds() if scenario.buildings else None)
        kwargs.setdefault("route_graph", scenario.route_graph)
        kwargs.setdefault("observed_neighbours", scenario.observed_neighbours)
        kwargs.setdefault("route_planner", scenario.planner)
        return cls(scenario.world_size, scenario.v_max, scenario.observation, scenario.target_tolerance,
                   scenario.route_radius, scenario.route_team_radius, **kwargs)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        p, v, t, o = (tensordict.get(k) for k in self.in_keys)
        obs = encode_observation(p, v, t, o, self.world_size, self.v_max, self.layout,
                                 target_tolerance=self.target_tolerance, route_radius=self.route_radius,
                                 route_team_radius=self.route_team_radius, buildings=self.buildings,
                                 route_graph=self.route_graph, observed_neighbours=self.observed_neighbours,
                                 route_planner=self.route_planner)
        tensordict.set(self.out_keys[0], obs)
        return tensordict
