"""The scene of the paper as one validated dataclass.

Every physical and reward parameter of the multi-drone task lives here, so the TorchRL env, the
PettingZoo twin, the safety layer and the recipes read the same numbers. Distances are in km,
times in s (the paper's units). Defaults are ours (the paper's Table 1 is unavailable);
``docs/defaults.md`` says why each was chosen.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Optional, Tuple

import torch

__all__ = ["DroneScenario"]

_INITS = ("safe", "unsafe")
_PLANNERS = ("auto", "graph", "local")
from safe_torchrl.envs.observation import LAYOUTS as _OBSERVATIONS, observation_size

# The simulator, the reward and the shield compute in float32: every number they derive from the
# scene must be a normal float32 (finite, and not so small that it rounds to 0 or loses its digits).
_F32 = torch.finfo(torch.float32)
_F32_RANGE = f"[{_F32.tiny:.3g}, {_F32.max:.3g}] (float32's normal range, the simulator's dtype)"
_MAX_COUNT = 2**31 - 1  # no memory holds more drones; 10**400 would overflow the floats the checks use


def _is_number(value) -> bool:
    """A real number, not a bool (True would otherwise pass for 1)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _is_finite(value) -> bool:
    return _is_number(value) and math.isfinite(value)


@dataclass(frozen=True)
class DroneScenario:
    """Parameters of an N-drone, M-obstacle navigation scene (paper §3.1, §4.2, §5.1).

    Args:
        n_drones: number of drones N (≥ 1).
        n_obstacles: number of static circular (2-D) or spherical (3-D) obstacles M (≥ 0).
        dim: 2 (the paper) or 3 (its future work).
        world_size: side of the square/cubic world [0, world_size]^dim, km.
        drone_radius: physical radius of a drone, km.
        obstacle_radius: physical radius of every obstacle, km.
        barrier_margin: extra distance the safety layer keeps beyond physical contact, km; it
            absorbs the gap between the continuous-time barrier condition and the discrete step.
        dt: control period, s (zero-order hold).
        v_max: speed limit, km/s (the env clamps ‖v‖; the shield keeps a speed row).
        u_max: acceleration bound per axis, km/s² (box |u_c| ≤ u_max).
        max_steps: episode length; episodes only truncate, never terminate (paper §5.1).
        target_tolerance: ζ, a drone has reached its target within this distance, km.
        init: "safe" (SI: every initial distance beyond its safety distance) or "unsafe"
            (UI: drone–drone distances are not checked, drones may start inside each other).
        reward_weights: β1..β5 of eq. 31 (distance, reach, team collision, team bonus,
            obstacle collision); all 1 in the paper.
        team_bonus: value of r_team (eq. 29) when every target is covered.
        observation: "route" (default: everything in each drone's heading frame, for a
            rotation-equivariant actor, plus the direction of a route round the obstacles and
            teammates that block the way; :mod:`safe_torchrl.envs.observation`,
            :mod:`safe_torchrl.envs.route`) or "paper" (eq. 20–24).
        max_sampling_rounds: bound on rejection-sampling rounds before an impossible scene
            raises instead of hanging.
        buildings: axis-aligned boxes fixed in the world, the same in every scene
            (:mod:`safe_torchrl.envs.buildings`): each (low_1, …, low_d, high_1, …, high_d), km, inside
            [0, world_size]^d. Starts and targets keep ``building_safety_distance`` from them, disc
            obstacles stay off them, and every drone's target is reachable from its start; a drone
            touching one counts as an obstacle collision. Default: none.
        observed_neighbours: None (default: the route observation lists every obstacle and every
            teammate), or k ≥ 0: it lists each drone's k nearest obstacles and k nearest teammates, nearest
            first (fewer where the scene has fewer), so that its length and its cost per drone do not
            grow with the swarm (O(N·k) features per scene instead of O(N²)). Route layout only.
        route_planner: how the route's direction is found (the route observation's and the route
            follower's): "graph" (2-D: the first leg of a shortest way round the discs,
            :mod:`safe_torchrl.envs.disc_graph`), "local" (the turn at the nearer edge of the blocking
            cluster, :mod:`safe_torchrl.envs.route`), or "auto" (default: "graph" in 2-D where a drone has
            at most :data:`~safe_torchrl.envs.route.GRAPH_DISCS` obstacles and teammates to go round, "local"
            in 3-D and in larger swarms, whose routes the graph's cost per drone does not suit;
            :attr:`planner` says which).

    Raises:
        ValueError: a field out of its range, naming it, its rule and its value: the counts
            ``n_drones`` (≥ 1), ``n_obstacles`` (≥ 0), ``max_steps``, ``max_sampling_rounds``
            (≥ 1) and ``dim`` (2 or 3) are ints, not bools; the lengths, times and bounds
            ``world_size``, ``drone_radius``, ``obstacle_radius``, ``dt``, ``v_max``, ``u_max``,
            ``target_tolerance`` are finite numbers > 0 and ``barrier_margin`` a finite number
            ≥ 0 (numbers, not bools); ``reward_weights`` five finite weights ≥ 0;
            ``team_bonus`` finite; ``init`` and ``observation`` one of their names; an obstacle's
            safety disc fits in the world and the safety discs fit in its volume. The simulator
            computes in float32, so the counts are at most 2³¹ − 1, every length, time and bound
            lies in float32's normal range [1.18e-38, 3.4e38] (``barrier_margin`` may be 0; the
            weights and ``team_bonus`` are at most 3.4e38 in size), and so do the quantities derived
            from them: 0.5·dt², u_max·dt, 0.5·u_max·dt², v_max·dt, v_max/u_max, the
            stopping distance v_max²/u_max, dim·world_size², the world's volume per drone, δ_t² and
            δ_o², and (from 0) the largest return max_steps·(β1·diagonal + β2 + β3 + β4·|bonus| + β5);
            such a refusal names every field the quantity comes from. Each building is 2·dim finite
            numbers with 0 ≤ low < high ≤ world_size per coordinate.

    Examples:
        >>> sc = DroneScenario(n_drones=4, dim=3)
        >>> round(sc.obstacle_safety_distance, 3)
        0.35
        >>> DroneScenario(dt=-1.0)
        Traceback (most recent call last):
        ...
        ValueError: DroneScenario.dt must be a finite number > 0, got -1.0
    """

    n_drones: int = 3
    n_obstacles: int = 2
    dim: int = 2
    world_size: float = 2.0
    drone_radius: float = 0.1
    obstacle_radius: float = 0.2
    barrier_margin: float = 0.05
    dt: float = 0.5
    v_max: float = 0.1
    u_max: float = 0.02
    max_steps: int = 100
    target_tolerance: float = 0.01
    init: str = "safe"
    reward_weights: Tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0)
    team_bonus: float = 5.0
    observation: str = "route"
    max_sampling_rounds: int = 200
    buildings: Tuple[Tuple[float, ...], ...] = ()
    observed_neighbours: Optional[int] = None
    route_planner: str = "auto"

    def __post_init__(self) -> None:
        # Frozen dataclasses still accept lists from hydra/omegaconf: normalise to a tuple (anything
        # but a sequence of numbers is left as given, for _validate to name).
        try:
            weights = tuple(self.reward_weights)
        except TypeError:
            weights = None
        if weights is not None and all(_is_number(w) for w in weights):
            object.__setattr__(self, "reward_weights", tuple(float(w) for w in weights))
        try:
            boxes = tuple(tuple(b) for b in self.buildings)
        except TypeError:
            boxes = None
        if boxes is not None and all(_is_number(x) for b in boxes for x in b):
            object.__setattr__(self, "buildings", tuple(tuple(float(x) for x in b) for b in boxes))
        self._validate()

    # ------------------------------------------------------------------ validation
    def _validate(self) -> None:
        def need(ok: bool, name: str, rule: str) -> None:
            if not ok:
                raise ValueError(f"DroneScenario.{name} must be {rule}, got {getattr(self, name)!r}")

        for name in ("n_drones", "n_obstacles", "dim", "max_steps", "max_sampling_rounds"):
            value = getattr(self, name)
            need(isinstance(value, int) and not isinstance(value, bool), name, "an int")
        need(self.n_drones >= 1, "n_drones", ">= 1")
        need(self.n_obstacles >= 0, "n_obstacles", ">= 0")
        need(self.dim in (2, 3), "dim", "2 or 3")
        need(self.max_steps >= 1, "max_steps", ">= 1")
        need(self.max_sampling_rounds >= 1, "max_sampling_rounds", ">= 1")
        for name in ("n_drones", "n_obstacles", "max_steps"):
            need(getattr(self, name) <= _MAX_COUNT, name, f"<= {_MAX_COUNT}")
        for name in ("world_size", "drone_radius", "obstacle_radius", "dt", "v_max", "u_max",
                     "target_tolerance"):
            need(_is_finite(getattr(self, name)) and getattr(self, name) > 0, name, "a finite number > 0")
            need(_F32.tiny <= getattr(self, name) <= _F32.max, name, f"in {_F32_RANGE}")
        need(_is_finite(self.barrier_margin) and self.barrier_margin >= 0, "barrier_margin", "a finite number >= 0")
        need(self.barrier_margin == 0 or _F32.tiny <= self.barrier_margin <= _F32.max, "barrier_margin",
             f"0 or in {_F32_RANGE}")
        need(isinstance(self.init, str) and self.init in _INITS, "init", f"one of {_INITS}")
        need(isinstance(self.observation, str) and self.observation in _OBSERVATIONS, "observation",
             f"one of {_OBSERVATIONS}")
        k = self.observed_neighbours
        need(k is None or (isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= _MAX_COUNT),
             "observed_neighbours", f"None or an int in [0, {_MAX_COUNT}]")
        need(k is None or self.observation == "route", "observed_neighbours",
             "None unless observation='route' (the paper's layout lists every body)")
        need(isinstance(self.route_planner, str) and self.route_planner in _PLANNERS, "route_planner",
             f"one of {_PLANNERS}")
        need(self.route_planner != "graph" or self.dim == 2, "route_planner",
             "'local' or 'auto' in 3-D (the graph plans round discs in the plane)")
        weights = self.reward_weights
        need(isinstance(weights, tuple) and len(weights) == 5 and all(_is_finite(w) and w >= 0 for w in weights),
             "reward_weights", "five finite weights >= 0 (β1..β5)")
        need(all(w <= _F32.max for w in weights), "reward_weights", f"five weights in [0, {_F32.max:.3g}] (float32)")
        need(_is_finite(self.team_bonus), "team_bonus", "a finite number")
        need(abs(self.team_bonus) <= _F32.max, "team_bonus", f"in [-{_F32.max:.3g}, {_F32.max:.3g}] (float32)")
        boxes = self.buildings
        need(isinstance(boxes, tuple) and all(isinstance(b, tuple) and len(b) == 2 * self.dim
                                              and all(_is_finite(x) for x in b) for b in boxes),
             "buildings", f"a sequence of boxes, each {2 * self.dim} finite numbers (low_1..low_{self.dim}, "
             f"high_1..high_{self.dim})")
        for b in boxes:
            need(all(0 <= b[j] < b[j + self.dim] <= self.world_size for j in range(self.dim)), "buildings",
                 f"boxes with 0 <= low < high <= world_size ({self.world_size}) per coordinate, e.g. {b} is not")
        need(len(boxes) <= _MAX_COUNT, "buildings", f"at most {_MAX_COUNT} boxes")
        self._check_derived()
        need(self.obstacle_safety_distance < self.world_size / 2, "obstacle_radius",
             f"small enough that an obstacle's safety disc fits in the world (< {self.world_size / 2})")
        self._check_packable()

    def _check_derived(self) -> None:
        """Each quantity the simulator, the reward or the shield derives from several fields must be a
        normal float32 too (Python floats overflow to inf here, never raise, so every product can be
        formed and compared)."""
        dt, v, u, side, n = self.dt, self.v_max, self.u_max, self.world_size, self.n_drones
        b1, b2, b3, b4, b5 = self.reward_weights
        reward = b1 * self.world_diagonal + b2 + b3 + b4 * abs(self.team_bonus) + b5
        # (max_steps·dt needs no row: max_steps < 2³¹ and 0.5·dt² ≤ 3.4e38 keep it below 6e28)
        derived = (  # (fields, quantity, its value, whether it must be > 0)
            (("dt",), "0.5·dt² (the step's position term)", 0.5 * dt * dt, True),
            (("dt", "u_max"), "u_max·dt (the speed one step adds)", u * dt, True),
            (("dt", "u_max"), "0.5·u_max·dt² (the distance one step's push adds)", 0.5 * u * dt * dt, True),
            (("dt", "v_max"), "v_max·dt (the distance flown in a step)", v * dt, True),
            (("v_max", "u_max"), "v_max/u_max (the time to stop)", v / u, True),
            (("v_max", "u_max"), "v_max²/u_max (the stopping distance)", v * v / u, True),
            (("world_size",), "dim·world_size² (the squared world diagonal)", self.dim * side * side, True),
            (("world_size", "n_drones"), "world_size^dim/n_drones (the world's volume per drone)",
             side * side * (side if self.dim == 3 else 1.0) / n, True),
            (("drone_radius", "barrier_margin"), "δ_t² (the shield's squared team safety distance)",
             self.team_safety_distance * self.team_safety_distance, True),
            (("drone_radius", "obstacle_radius", "barrier_margin"),
             "δ_o² (the shield's squared obstacle safety distance)",
             self.obstacle_safety_distance * self.obstacle_safety_distance, True),
            (("reward_weights", "team_bonus", "world_size", "max_steps"),
             "max_steps·(β1·world diagonal + β2 + β3 + β4·|team_bonus| + β5) (the largest |return|)",
             self.max_steps * reward, False),
        )
        for names, what, value, positive in derived:
            if not (_F32.tiny if positive else 0.0) <= value <= _F32.max:
                got = ", ".join(f"{name}={getattr(self, name)!r}" for name in names)
                allowed = _F32_RANGE if positive else f"[0, {_F32.max:.3g}] (float32, the simulator's dtype)"
                fields = names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"
                raise ValueError(f"DroneScenario.{fields} must keep {what} in {allowed}, "
                                 f"got {got} ({what.split(' (')[0]} = {value:.3g})")

    def _check_packable(self) -> None:
        """Reject scenes whose safety discs cannot fit: a necessary area condition.

        Drones and targets each need a disc of radius δ_t/2 that overlaps no other of its kind,
        and must stay outside every obstacle's safety disc. If those discs alone cover more than
        the world's volume, no sampling can succeed, so we fail now with the numbers.
        """
        ball = math.pi if self.dim == 2 else 4.0 / 3.0 * math.pi
        vol = lambda r: ball * r**self.dim  # noqa: E731
        drones = self.n_drones * vol(self.team_safety_distance / 2)
        need = self.n_obstacles * vol(self.obstacle_safety_distance) + drones
        if self.buildings:  # the obstacles' safety discs may overlap buildings; their bodies, the drones' discs may not
            built = sum(math.prod(b[j + self.dim] - b[j] for j in range(self.dim)) for b in self.buildings)
            need = max(need, built + self.n_obstacles * vol(self.obstacle_radius) + drones)
        have = self.world_size**self.dim
        if need >= have:
            raise ValueError(
                f"DroneScenario cannot be sampled: {self.n_drones} drones, {self.n_obstacles} obstacles"
                + (f" and {len(self.buildings)} buildings" if self.buildings else "")
                + f" need {need:.3g} km^{self.dim} of safety volume but the world has {have:.3g}; "
                "lower n_drones/n_obstacles/radii or raise world_size"
            )

    # ------------------------------------------------------------------ derived distances
    @property
    def team_contact_distance(self) -> float:
        """Centre distance below which two drones touch."""
        return 2.0 * self.drone_radius

    @property
    def obstacle_contact_distance(self) -> float:
        """Centre distance below which a drone touches an obstacle."""
        return self.drone_radius + self.obstacle_radius

    @property
    def team_safety_distance(self) -> float:
        """δ_t used by the barrier: contact plus margin."""
        return self.team_contact_distance + self.barrier_margin

    @property
    def obstacle_safety_distance(self) -> float:
        """δ_o used by the barrier: contact plus margin."""
        return self.obstacle_contact_distance + self.barrier_margin

    @property
    def building_safety_distance(self) -> float:
        """δ_b: the distance a drone's centre keeps from a building's surface (its radius plus the margin)."""
        return self.drone_radius + self.barrier_margin

    @property
    def n_buildings(self) -> int:
        return len(self.buildings)

    def building_bounds(self, dtype=torch.float32, device="cpu") -> "Tuple[torch.Tensor, torch.Tensor]":
        """(low [K, d], high [K, d]) of the buildings."""
        from safe_torchrl.envs.buildings import building_bounds

        return building_bounds(self.buildings, self.dim, dtype, device)

    def building_graph(self):
        """The :class:`~safe_torchrl.envs.buildings.BuildingGraph` of the buildings at δ_b (the ways round them
        that the route and the sampler use); None without buildings."""
        if not self.buildings:
            return None
        from safe_torchrl.envs.buildings import building_graph

        return building_graph(self.buildings, self.dim, self.building_safety_distance)

    @property
    def planner(self) -> str:
        """The route's planner: :attr:`route_planner`, with "auto" resolved ("graph" in 2-D with at most
        :data:`~safe_torchrl.envs.route.GRAPH_DISCS` discs per drone, else "local")."""
        if self.route_planner == "auto":
            from safe_torchrl.envs.route import GRAPH_DISCS

            small = self.n_drones - 1 + self.n_obstacles <= GRAPH_DISCS
            return "graph" if self.dim == 2 and small else "local"
        return self.route_planner

    @property
    def route_graph(self):
        """:meth:`building_graph` where the observation has a route (``observation="route"``), else None."""
        return self.building_graph() if self.observation == "route" else None

    @property
    def world_diagonal(self) -> float:
        return self.world_size * math.sqrt(self.dim)

    @property
    def observation_size(self) -> int:
        """Length of one drone's observation; see :mod:`safe_torchrl.envs.observation`."""
        return observation_size(self.n_drones, self.n_obstacles, self.dim, self.observation, self.n_buildings,
                                self.observed_neighbours)

    @property
    def heading_observation(self) -> bool:
        """Whether the observation (and the actor's action) is in each drone's heading frame (the route layout)."""
        return self.observation == "route"

    @property
    def route_radius(self) -> "float | None":
        """Radius of the obstacle discs the route goes round: their safety distance δ_o (None
        unless ``observation="route"``)."""
        return self.obstacle_safety_distance if self.observation == "route" else None

    @property
    def route_team_radius(self) -> "float | None":
        """Radius of the teammate discs the route goes round: the safety distance δ_t (None
        unless ``observation="route"``)."""
        return self.team_safety_distance if self.observation == "route" else None

    def replace(self, **changes) -> "DroneScenario":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
