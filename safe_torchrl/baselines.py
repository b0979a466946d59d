"""A hand-written reference policy: each drone flies straight at its own target (or along the
route round the obstacles that block the way).

What a learned policy has to beat. Under the same HOCBF shield, it shows how much of the task a
purely greedy, uncoordinated controller already solves, and which failures are left (drones
parked on a barrier with their target behind it, pairs blocking each other): those are the ones
that need planning, i.e. what the learner has to discover.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from safe_torchrl.envs.route import check_planner, route_direction

__all__ = ["GoToTargetController"]


class GoToTargetController(TensorDictModuleBase):
    """Velocity-field controller toward each drone's own target, within the acceleration box.

    The desired velocity points at the target with speed min(v_max, √(2·a·d)), d the distance and
    a = ``braking`` · u_max, the speed from which braking at a stops the drone at the target; the
    action tracks it, u = clamp((v_des − v) / ``tau``, ±u_max) per axis. It knows nothing of
    obstacles or teammates unless given ``route_radius`` (and ``route_team_radius``): then v_des
    points along :func:`~safe_torchrl.envs.route.route_direction`, round the cluster of obstacle
    (and teammate) discs that blocks the way, instead of at the target. Put an
    :class:`~safe_torchrl.safety.HOCBFSafetyLayer` after it (its default ``out_key`` is the
    layer's input) for a safe reference policy.

    Args:
        u_max, v_max: the scene's bounds (see :class:`~safe_torchrl.envs.DroneScenario`).
        braking: share of u_max planned for braking, in (0, 1] (margin for the box and the shield).
        tau: velocity-tracking time constant, s (> 0).
        route_radius: None (straight at the target) or the route's obstacle disc radius, km (> 0;
            :attr:`DroneScenario.route_radius <safe_torchrl.envs.DroneScenario.route_radius>` is the
            observation's).
        route_team_radius: with ``route_radius``, the route goes round teammates' discs of this
            radius too (:attr:`DroneScenario.route_team_radius`).
        route_graph: with ``route_radius``, the :class:`~safe_torchrl.envs.buildings.BuildingGraph` of a scene's
            buildings (:meth:`DroneScenario.building_graph`, which ``from_scenario`` passes): the route goes round them.
        route_planner: with ``route_radius``, "local" or "graph" (the route's ``planner``;
            ``from_scenario`` passes the scene's, :attr:`DroneScenario.planner`).
        in_keys: position, velocity, target keys (and the obstacle positions', read with
            ``route_radius``). out_key: where the action goes.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictSequential
        >>> from safe_torchrl.envs import DroneScenario
        >>> from safe_torchrl.evaluation import evaluate
        >>> from safe_torchrl.safety import HOCBFSafetyLayer
        >>> sc = DroneScenario(n_obstacles=0, n_drones=1)
        >>> greedy = GoToTargetController.from_scenario(sc, out_key=("agents", "action"))
        >>> evaluate(greedy, sc, episodes=16, seed=0)["success_rate"]  # alone in free space: always home
        1.0
        >>> shielded = TensorDictSequential(GoToTargetController.from_scenario(DroneScenario()),
        ...                                 HOCBFSafetyLayer.from_scenario(DroneScenario()))
    """

    def __init__(
        self,
        u_max: float,
        v_max: float,
        braking: float = 0.5,
        tau: float = 1.0,
        route_radius: Optional[float] = None,
        route_team_radius: Optional[float] = None,
        route_graph=None,
        route_planner: str = "local",
        in_keys: Sequence[NestedKey] = (("agents", "position"), ("agents", "velocity"), ("agents", "target"),
                                        ("obstacles", "position")),
        out_key: NestedKey = ("agents", "nominal_action"),
    ) -> None:
        super().__init__()
        if not (u_max > 0 and v_max > 0):
            raise ValueError(f"u_max and v_max must be > 0, got {u_max}, {v_max}")
        if not (0 < braking <= 1):
            raise ValueError(f"braking must be in (0, 1], got {braking}")
        if not (tau > 0):
            raise ValueError(f"tau must be > 0, got {tau}")
        if route_radius is not None and not route_radius > 0:
            raise ValueError(f"route_radius must be None or > 0, got {route_radius}")
        self.u_max, self.v_max, self.braking, self.tau = float(u_max), float(v_max), float(braking), float(tau)
        self.route_radius = None if route_radius is None else float(route_radius)
        if route_team_radius is not None and self.route_radius is None:
            raise ValueError("route_team_radius needs route_radius")
        self.route_team_radius = None if route_team_radius is None else float(route_team_radius)
        if route_graph is not None and self.route_radius is None:
            raise ValueError("route_graph needs route_radius")
        self.route_graph = route_graph
        self.route_planner = check_planner(route_planner, "route_planner")
        self.in_keys = list(in_keys) if self.route_radius is not None else list(in_keys)[:3]
        if len(self.in_keys) != (3 if self.route_radius is None else 4):
            raise ValueError(f"in_keys must be position, velocity, target (and obstacle position with route_radius), got {in_keys}")
        self.out_keys = [out_key]

    @classmethod
    def from_scenario(cls, scenario, **kwargs) -> "GoToTargetController":
        """The controller at the scene's bounds; a routed one (``route_radius`` given) goes round its buildings,
        with the scene's route planner."""
        if kwargs.get("route_radius") is not None and getattr(scenario, "buildings", ()):
            kwargs.setdefault("route_graph", scenario.building_graph())
        if kwargs.get("route_radius") is not None:
            kwargs.setdefault("route_planner", getattr(scenario, "planner", "local"))
        return cls(scenario.u_max, scenario.v_max, **kwargs)

    def speed(self, distance: torch.Tensor) -> torch.Tensor:
        """The desired speed at ``distance`` from the target: min(v_max, √(2·braking·u_max·distance))."""
        return torch.minimum((2 * self.braking * self.u_max * distance).sqrt(), distance.new_tensor(self.v_max))

    def action(self, position: torch.Tensor, velocity: torch.Tensor, target: torch.Tensor,
               obstacle_position: Optional[torch.Tensor] = None, way: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The action [..., N, d]; ``way`` (unit [..., N, d]), when given, is the direction to fly instead of
        the target's or the route's (a caller that already has the route)."""
        offset = target - position
        distance = offset.norm(dim=-1, keepdim=True)
        speed = self.speed(distance)
        if way is None and self.route_radius is None:
            way = offset / distance.clamp_min(1e-12)
        elif way is None:
            way = route_direction(position, target, obstacle_position, self.route_radius,
                                  team_radius=self.route_team_radius, graph=self.route_graph,
                                  planner=self.route_planner)
        desired = way * speed
        return ((desired - velocity) / self.tau).clamp(-self.u_max, self.u_max)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.action(*(tensordict.get(k) for k in self.in_keys)))
        return tensordict
