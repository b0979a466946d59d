"""The HOCBF shield on VMAS (the Vectorized Multi-Agent Simulator), through TorchRL's ``VmasEnv``.

Two TorchRL transforms and one scenario:

* :class:`VmasState` — on every reset and step, reads the VMAS world and writes the shield's state
  keys: ``("agents", "position")``, ``("agents", "velocity")`` [B, N, 2], ``("obstacles",
  "position")`` [B, M, 2], ``("obstacles", "radius")`` [B, M], and the exact count,
  ``("agents", "contact")`` [B, N, 1] and ``("agents", "clearance")`` (see *Counting contacts*
  below). It changes no action, so it is the unshielded baseline with the same measurements; it
  also runs on scenarios with scripted agents (an ``action_script``), which it counts as bodies.
* :class:`VmasShield` — the same, plus the shield on the inverse path: VMAS's action is turned
  into an acceleration, projected by :meth:`HOCBFSafetyLayer.project`, and turned back; the
  executed action goes to ``("next", "agents", "safe_action")`` and the diagnostics (``slack``,
  ``intervention``, ``active_rows``, ``qp_ok``) to ``("next", "agents", "shield", ...)``.
* :class:`ObstacleNavigationScenario` — agents going to goals among static circular obstacles
  (VMAS's own ``navigation`` has none); the shield works on any VMAS scenario with holonomic
  agents, see :class:`VmasShield`.

The rows on VMAS's update
-------------------------
VMAS (``World.step`` / ``_integrate_state``) turns the action ``x`` into a force ``F = x·μ``
(μ = ``u_multiplier``, ``|x_c| ≤ u_range``) and integrates, per step of ``dt`` with ``S``
substeps, ``v ← (1 − c)·v`` once (c = ``drag``), then S times ``v ← v + (F/m)·dt/S`` (then the
``max_speed`` / ``v_range`` clamps), ``p ← p + v·dt/S``, and clamps positions into ±``x_semidim``,
±``y_semidim``. The shield works in ``a = F/m`` with the box ``|a_c| ≤ u_range·μ/m``.

* ``rows="discrete"`` (default): with a held, the substeps add up to the action-affine step
  v⁺ = (1 − c)·v + dt·a, p⁺ = p + dt(1 − c)·v + dt²(S + 1)/(2S)·a
  (:meth:`~safe_torchrl.safety.discrete.StepModel.semi_implicit`), for which the discrete-time
  rows are exact: no sampled contact for any dt, S, drag and margin ≥ 0. The world bounds are
  walls (barrier rows on the stopping segment), so no agent reaches VMAS's position clamp.
  Gravity, linear friction, a per-axis ``v_range`` clamp, a ``max_speed`` clamp inside several
  substeps and unequal drags are outside that step and refused by name.
* ``rows="continuous"``: the double-integrator HOCBF rows in ``a``, valid for the braked dynamics
  ṗ = v, v̇ = a − β(t)·v for every β ≥ 0 (drag, friction and the speed clamps only shrink v:
  ψ̇ + (p₂ + β)ψ ≥ β·p₁·h ≥ 0); the ``margin`` absorbs the step (measured in
  ``docs/design/vmas.md``, ``benchmarks/bench_vmas.py``); world bounds are not modelled, and a
  bounded world gets a ``RuntimeWarning`` when the shield is built.

Agents with ``collide=False`` get no rows and are left out of the contact count; agents moved by an
``action_script`` are refused by :class:`VmasShield` (no row bounds a script). Not covered: action
noise (``u_noise``), movable landmarks (ignored), non-holonomic agents (rejected). Agents of
different radii keep their own (r_i + r_j + margin apart; the continuous rows give every agent the largest);
the box is the smallest over agents. With the discrete
rows (``exact_shapes=True``, the default) the shield's rows see each landmark as its own shape: a
Sphere as a disc, a Box as a rotated :class:`~safe_torchrl.safety.bodies.Boxes` body and a Line (and
each side of a hollow Box) as a :class:`~safe_torchrl.safety.bodies.Segments` body, both with VMAS's
``LINE_MIN_DIST`` skin as their radius; ``exact_shapes=False`` and the continuous rows enclose a Box
or Line by its circumscribed circle (``("obstacles", "radius")``), which is conservative and closes
gaps narrower than those circles (VMAS's ``passage``).

Counting contacts
-----------------
The count (:func:`clearance`, :func:`contacts`, the ``contact`` and ``clearance`` keys) is exact
for VMAS's shapes and never uses a circumscribed circle. A contact is an overlap on which VMAS's
collision step (``World._apply_vectorized_enviornment_force``) pushes the two bodies apart. With
d the distance from an agent's centre (agent radius r) to the other body:

* another agent (a Sphere, radius r'): d = ‖p − p'‖ − r', contact when d < r;
* a Sphere landmark (radius R): d = ‖p − c‖ − R, contact when d < r;
* a Box landmark (``length`` along its rotation ``state.rot``, ``width`` across, centred at
  ``state.pos``): d = ‖max(|q| − (length/2, width/2), 0)‖ with q = R(−rot)·(p − c), 0 when the
  centre is inside; a ``Box(hollow=True)`` is only its outline (inside, d is the distance to the
  nearest side); contact when d < r + ``LINE_MIN_DIST``;
* a Line landmark (a segment of ``length`` along ``state.rot`` through ``state.pos``): the same
  with width 0; contact when d < r + ``LINE_MIN_DIST``.

``LINE_MIN_DIST`` (VMAS's ``vmas.simulator.utils.LINE_MIN_DIST``, 4/600 m) is the skin VMAS gives
Boxes and Lines: its collision force and its own ``World.is_overlapping`` start there. The clearance
is d − r (− ``LINE_MIN_DIST`` for a Box or Line), the smallest over the bodies. Pairs that VMAS
does not collide are not counted, as in ``World.collides``: a body with ``collide=False`` or whose
``collision_filter`` refuses the other, a shape pair outside the world's collidable pairs, two
bodies that can neither move nor rotate, or a joint of length 0. Scripted agents are bodies like
any other agent. Counted agents must be Spheres (a Box or Line agent is refused by name).

Examples:
    >>> import pytest; _ = pytest.importorskip("vmas", reason="vmas is an optional extra")
    >>> import torch
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl.envs.libs.vmas import VmasEnv
    >>> from safe_torchrl.integrations.vmas import ObstacleNavigationScenario, VmasShield
    >>> env = TransformedEnv(VmasEnv(ObstacleNavigationScenario(), num_envs=8, seed=0, n_agents=3),
    ...                      VmasShield())
    >>> td = env.rollout(20)  # uniformly random actions, shielded
    >>> bool(td["next", "agents", "contact"].any())
    False
    >>> td["next", "agents", "shield", "slack"].shape
    torch.Size([8, 20, 3, 1])
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Optional, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from safe_torchrl.safety._validation import (
    _TEAM_MODES,
    _check_choice,
    _check_poles,
    _check_positive,
    _is_finite,
    _require,
)
from safe_torchrl.safety.bodies import Boxes, Movers, Segments
from safe_torchrl.safety.discrete import StepModel
from safe_torchrl.safety.keys import DIAGNOSTICS as _DIAGNOSTICS
from safe_torchrl.safety.keys import STATE, UNSET, ShieldKeys, _as_tuple, _resolve_keys, key_view
from safe_torchrl.safety.layer import HOCBFSafetyLayer
from safe_torchrl.safety.transform import _refuse_in_env
from safe_torchrl.safety.transform import HOCBFSafetyTransform, quiet_diagnostics

try:  # vmas is an optional extra: the module imports without it, its classes then say so
    from vmas.simulator import core as _vmas_core
    from vmas.simulator.core import Agent, Box, Landmark, Line, Sphere, World
    from vmas.simulator.dynamics.holonomic import Holonomic
    from vmas.simulator.dynamics.holonomic_with_rot import HolonomicWithRotation
    from vmas.simulator.scenario import BaseScenario
    from vmas.simulator.utils import ScenarioUtils

    _VMAS_IMPORT_ERROR: Optional[ImportError] = None
except ImportError as err:  # pragma: no cover - exercised only where vmas is absent
    BaseScenario = object
    _VMAS_IMPORT_ERROR = err

__all__ = [
    "ObstacleNavigationScenario",
    "VmasKeys",
    "VmasState",
    "VmasShield",
    "world_state",
    "clearance",
    "contacts",
    "uniform_policy",
    "toward_nearest_policy",
    "toward_centre_policy",
    "BesideLineScenario",
    "passage_waypoint_policy",
    "toward_scripted_policy",
    "zero_policy",
    "DEFAULT_MARGIN",
    "DEFAULT_POLES",
]

#: Added to every contact distance, in metres of VMAS's world (agents r = 0.1): a buffer for the
#: discrete-time rows (exact at 0); what the continuous-time rows need to cover the step
#: (benchmarks/bench_vmas.py sweeps it).
DEFAULT_MARGIN = 0.01
#: Poles (1/s) of the rows in a = F/m, chosen on VMAS's defaults (a_max = 1 m/s², drag 0.25, dt 0.1):
#: faster poles intervene less but need slack in crowds and give up more of the margin
#: (docs/design/vmas.md). Slower dynamics (heavier agents, smaller u_multiplier) want slower poles.
DEFAULT_POLES = (2.0, 2.0)



def _require_vmas() -> None:
    if _VMAS_IMPORT_ERROR is not None:
        raise ImportError("safe_torchrl.integrations.vmas needs vmas: pip install 'safe_torchrl[vmas]'") from _VMAS_IMPORT_ERROR


# ---------------------------------------------------------------------------------------------- scenario
class ObstacleNavigationScenario(BaseScenario):
    """N holonomic agents going to their goals among M static circular obstacles.

    Every entity (agent, obstacle, goal) spawns at least ``agent_radius + obstacle_radius +
    spawn_clearance`` from every other one, at rest, in ``[-spawn_half_width, spawn_half_width]²``:
    a safe start for a shield whose ``margin`` is at most ``spawn_clearance``. Obstacles are
    ``Landmark(shape=Sphere(R), collide=True, movable=False)``; goals do not collide.

    Scenario kwargs (pass them to ``VmasEnv``): ``n_agents`` (4), ``n_obstacles`` (4),
    ``agent_radius`` (0.1), ``obstacle_radius`` (0.15), ``spawn_half_width`` (1.0),
    ``spawn_clearance`` (0.05), ``mass`` (1.0), ``u_multiplier`` (1.0), ``u_range`` (1.0),
    ``drag`` (VMAS's 0.25), ``dt`` (0.1), ``substeps`` (1), ``world_semidim`` (None: unbounded;
    a number bounds the world to ±it, where VMAS clamps positions), ``pos_shaping`` (1.0),
    ``contact_penalty`` (-1.0).

    Observation per agent: own position and velocity, goal offset, obstacle offsets (2M),
    teammate offsets (2(N − 1)). Reward: progress to the goal (× ``pos_shaping``) plus
    ``contact_penalty`` on every step in contact. Never done by itself (use ``max_steps``).
    """

    def make_world(self, batch_dim: int, device: torch.device, **kwargs) -> "World":
        _require_vmas()
        self.n_agents = int(kwargs.pop("n_agents", 4))
        self.n_obstacles = int(kwargs.pop("n_obstacles", 4))
        self.agent_radius = float(kwargs.pop("agent_radius", 0.1))
        self.obstacle_radius = float(kwargs.pop("obstacle_radius", 0.15))
        self.spawn_half_width = float(kwargs.pop("spawn_half_width", 1.0))
        self.spawn_clearance = float(kwargs.pop("spawn_clearance", 0.05))
        mass = float(kwargs.pop("mass", 1.0))
        u_multiplier = float(kwargs.pop("u_multiplier", 1.0))
        u_range = float(kwargs.pop("u_range", 1.0))
        drag = kwargs.pop("drag", None)
        dt = float(kwargs.pop("dt", 0.1))
        substeps = int(kwargs.pop("substeps", 1))
        semidim = kwargs.pop("world_semidim", None)
        self.pos_shaping = float(kwargs.pop("pos_shaping", 1.0))
        self.contact_penalty = float(kwargs.pop("contact_penalty", -1.0))
        ScenarioUtils.check_kwargs_consumed(kwargs)

        world_kwargs = dict(dt=dt, substeps=substeps)
        if semidim is not None:  # VMAS clamps positions at ±semidim
            world_kwargs.update(x_semidim=float(semidim), y_semidim=float(semidim))
        if drag is not None:
            world_kwargs["drag"] = float(drag)
        world = World(batch_dim, device, **world_kwargs)
        for i in range(self.n_agents):
            agent = Agent(name=f"agent_{i}", shape=Sphere(self.agent_radius), collide=True,
                          mass=mass, u_multiplier=u_multiplier, u_range=u_range)
            world.add_agent(agent)
            agent.goal = Landmark(name=f"goal_{i}", collide=False, shape=Sphere(0.03))
            world.add_landmark(agent.goal)
            agent.goal_distance = torch.zeros(batch_dim, device=device)
        self.obstacles = []
        for k in range(self.n_obstacles):
            obstacle = Landmark(name=f"obstacle_{k}", shape=Sphere(self.obstacle_radius), collide=True, movable=False)
            world.add_landmark(obstacle)
            self.obstacles.append(obstacle)
        return world

    def reset_world_at(self, env_index: Optional[int] = None) -> None:
        entities = list(self.world.agents) + self.obstacles + [a.goal for a in self.world.agents]
        w = self.spawn_half_width
        ScenarioUtils.spawn_entities_randomly(
            entities, self.world, env_index,
            min_dist_between_entities=self.agent_radius + self.obstacle_radius + self.spawn_clearance,
            x_bounds=(-w, w), y_bounds=(-w, w),
        )
        for agent in self.world.agents:
            distance = torch.linalg.vector_norm(agent.state.pos - agent.goal.state.pos, dim=-1)
            if env_index is None:
                agent.goal_distance = distance
            else:
                agent.goal_distance[env_index] = distance[env_index]

    def observation(self, agent: "Agent") -> torch.Tensor:
        parts = [agent.state.pos, agent.state.vel, agent.goal.state.pos - agent.state.pos]
        parts += [o.state.pos - agent.state.pos for o in self.obstacles]
        parts += [a.state.pos - agent.state.pos for a in self.world.agents if a is not agent]
        return torch.cat(parts, dim=-1)

    def reward(self, agent: "Agent") -> torch.Tensor:
        distance = torch.linalg.vector_norm(agent.state.pos - agent.goal.state.pos, dim=-1)
        progress = agent.goal_distance - distance
        agent.goal_distance = distance
        index = self.world.agents.index(agent)
        contact = contacts(self.world)[:, index]
        return self.pos_shaping * progress + self.contact_penalty * contact.to(distance.dtype)

    def done(self) -> torch.Tensor:
        return torch.zeros(self.world.batch_dim, dtype=torch.bool, device=self.world.device)


# ---------------------------------------------------------------------------------------------- state
def _obstacles(world) -> list:
    """The static collidable landmarks of a VMAS world (the shield's obstacles)."""
    return [lm for lm in world.landmarks if lm.collide and not lm.movable]


def _scripted(agent) -> bool:
    """Whether VMAS moves the agent by its ``action_script`` instead of the policy."""
    return getattr(agent, "action_script", None) is not None


def _policy_agents(world) -> list:
    """The agents without an ``action_script``: VMAS's ``env.agents``, TorchRL's groups."""
    return [a for a in world.agents if not _scripted(a)]


def _radius(entity) -> float:
    """A Sphere's radius, or the circumscribed one of another shape: the shield's enclosing circle,
    never the count's (see :func:`_geometry`)."""
    shape = entity.shape
    return float(shape.radius) if isinstance(shape, Sphere) else float(shape.circumscribed_radius())


def _geometry(landmark) -> tuple:
    """(half length, half width, sphere radius, skin, hollow) of a static landmark, in VMAS's frame.

    VMAS's Box and Line lie along their ``state.rot`` (``physics._get_all_lines_box`` and
    ``_get_closest_point_line`` put ``length`` on (cos rot, sin rot)); its collision force on a
    Sphere starts at ``radius + LINE_MIN_DIST`` from a Box or Line, and at ``radius + R`` from a
    Sphere of radius R (``World._sphere_line_vectorized_collision``,
    ``_box_sphere_vectorized_collision``, ``_sphere_sphere_vectorized_collision``).
    """
    shape = landmark.shape
    skin = float(_vmas_core.LINE_MIN_DIST)  # the constant VMAS's core collides with
    if isinstance(shape, Sphere):
        return 0.0, 0.0, float(shape.radius), 0.0, False
    if isinstance(shape, Box):
        return float(shape.length) / 2, float(shape.width) / 2, 0.0, skin, bool(shape.hollow)
    if isinstance(shape, Line):
        return float(shape.length) / 2, 0.0, 0.0, skin, False
    raise ValueError(f"landmark {landmark.name} has a {type(shape).__name__} shape; the contact count knows "
                     "VMAS's Sphere, Box and Line (VMAS itself collides no other shape)")


def _pair_collides(world, agents: list, bodies: list) -> list:
    """[N][N + M] bools: whether VMAS's collision step can push agent i and body j apart
    (``World.collides`` and the joint test of ``_apply_vectorized_enviornment_force``, without the
    broad phase: that one only skips pairs whose circumscribed circles are apart, which then do not
    overlap either)."""
    pairs = getattr(world, "_collidable_pairs", None)
    joints = getattr(world, "_joints", None) or {}

    def collides(a, b) -> bool:
        if a is b or not (bool(a.collides(b)) and bool(b.collides(a))):
            return False
        if not (a.movable or a.rotatable or b.movable or b.rotatable):
            return False
        if pairs is not None and {type(a.shape), type(b.shape)} not in pairs:
            return False
        joint = joints.get(frozenset({a.name, b.name})) if joints else None
        return joint is None or joint.dist != 0

    return [[collides(a, b) for b in bodies] for a in agents]


def world_state(world) -> dict:
    """The shield's view of a VMAS world, and what the exact count needs: plain tensors, agents in
    ``world.agents`` order (scripted agents included), obstacles the static collidable landmarks.

    Returns a dict with

    * ``position``, ``velocity`` [B, N, 2]; ``agent_radius`` [N] (a Sphere's radius; the
      circumscribed one for another shape, which :func:`clearance` refuses to count);
      ``agent_shape`` (N shape class names); ``collide`` [N] (bool: the agent collides; VMAS lets
      the others pass through everything); ``scripted`` [N] (bool: it moves by an ``action_script``);
    * ``obstacle_position`` [B, M, 2] and ``obstacle_radius`` [B, M]: the centre and the
      *enclosing* circle (a Sphere's radius, a Box's or Line's circumscribed circle): the shield's disc
      rows for a Sphere (and for a Box or Line with ``exact_shapes=False``); not used for counting;
    * the obstacles' exact shapes: ``obstacle_shape`` (M class names), ``obstacle_rotation``
      [B, M] (``state.rot``), ``obstacle_half_size`` [M, 2] (half ``length`` along the rotation, half
      ``width`` across; a Line's width and a Sphere's both are 0), ``obstacle_sphere_radius`` [M] (0
      for a Box or Line), ``obstacle_skin`` [M] (VMAS's ``LINE_MIN_DIST`` for a Box or Line, 0 for a
      Sphere) and ``obstacle_hollow`` [M] (bool: a ``Box(hollow=True)``);
    * ``pair_collides`` [N, N + M] (bool): agent i and body j (agents, then obstacles) are a pair
      VMAS collides (``collide``, ``collision_filter``, collidable shape pairs, joints), never i with
      itself.

    Raises:
        ValueError: a static collidable landmark whose shape is not a Sphere, Box or Line.
    """
    agents, obstacles = world.agents, _obstacles(world)
    b, dev = world.batch_dim, world.device
    position = torch.stack([a.state.pos for a in agents], dim=-2)
    velocity = torch.stack([a.state.vel for a in agents], dim=-2)
    dtype = position.dtype
    if obstacles:
        obstacle_position = torch.stack([o.state.pos for o in obstacles], dim=-2)
        obstacle_rotation = torch.cat([o.state.rot for o in obstacles], dim=-1).to(dtype)  # state.rot is [B, 1]
    else:
        obstacle_position = position.new_zeros(b, 0, 2)
        obstacle_rotation = position.new_zeros(b, 0)
    geometry = [_geometry(o) for o in obstacles]
    sizes = torch.tensor([g[:4] for g in geometry], dtype=dtype, device=dev).view(-1, 4)  # one tensor, sliced below
    obstacle_radius = torch.tensor([_radius(o) for o in obstacles], dtype=dtype, device=dev).expand(b, -1)
    agent_radius = torch.tensor([_radius(a) for a in agents], dtype=dtype, device=dev)
    collide = torch.tensor([bool(a.collide) for a in agents], device=dev)
    scripted = torch.tensor([_scripted(a) for a in agents], device=dev)
    bodies = [*agents, *obstacles]
    pair = torch.tensor(_pair_collides(world, agents, bodies), dtype=torch.bool, device=dev)
    pair = pair.view(len(agents), len(bodies))
    return dict(position=position, velocity=velocity, agent_radius=agent_radius, collide=collide,
                obstacle_position=obstacle_position, obstacle_radius=obstacle_radius,
                agent_shape=tuple(type(a.shape).__name__ for a in agents), scripted=scripted,
                obstacle_shape=tuple(type(o.shape).__name__ for o in obstacles),
                obstacle_rotation=obstacle_rotation,
                obstacle_half_size=sizes[:, :2], obstacle_sphere_radius=sizes[:, 2], obstacle_skin=sizes[:, 3],
                obstacle_hollow=torch.tensor([g[4] for g in geometry], dtype=torch.bool, device=dev),
                pair_collides=pair)


def _surface_distance(p: torch.Tensor, s: dict) -> torch.Tensor:
    """[B, N, M]: each agent centre's distance to each obstacle, less its skin (see :func:`clearance`).

    In the obstacle's frame q = R(−θ)(p − c), e = |q| − h (h the half size): outside, the distance
    to the rectangle [−h, h] is ‖max(e, 0)‖ (a Line has h_y = 0, a Sphere h = 0 and then subtracts
    its radius); inside it is 0, or −max(e) (the nearest side) for a hollow Box.
    """
    d = p.unsqueeze(-2) - s["obstacle_position"].unsqueeze(-3)  # [B, N, M, 2]
    rot = s["obstacle_rotation"].unsqueeze(-2)  # [B, 1, M]
    cos, sin = rot.cos(), rot.sin()
    q = torch.stack([d[..., 0] * cos + d[..., 1] * sin, -d[..., 0] * sin + d[..., 1] * cos], dim=-1)
    e = q.abs() - s["obstacle_half_size"]
    outside = torch.linalg.vector_norm(e.clamp_min(0), dim=-1)
    inner = -e.amax(-1)  # > 0 strictly inside: the distance to the nearest side
    distance = torch.where(s["obstacle_hollow"] & (inner > 0), inner, outside)
    return distance - s["obstacle_sphere_radius"] - s["obstacle_skin"]


def clearance(world, state: Optional[dict] = None) -> torch.Tensor:
    """[B, N]: each agent's gap to the nearest body it can collide with, in VMAS's exact geometry.

    For agent i (radius r) and body j the gap is d_ij − r, where d_ij is the centre's distance to
    j's surface (less VMAS's ``LINE_MIN_DIST`` skin for a Box or Line; the module docstring's
    *Counting contacts* gives it per shape): another agent's centre distance minus its radius; a
    Sphere landmark's the same; the distance to a Box landmark's rotated rectangle (0 inside; to
    its outline when hollow) or to a Line landmark's segment. Negative means contact, exactly where
    VMAS's collision force acts. ``inf`` where there is no such body, and for an agent that does not
    collide (nor does any body count it). Pairs VMAS does not collide are left out (see
    :func:`world_state`'s ``pair_collides``). Circumscribed circles are never used.

    Args:
        world: the VMAS world.
        state: a :func:`world_state` dict (read from ``world`` when None). A hand-made dict may leave
            out everything but ``position``, ``agent_radius``, ``obstacle_position`` and
            ``obstacle_radius``: without ``obstacle_half_size`` its obstacles are discs of
            ``obstacle_radius``, without ``pair_collides`` the pairs follow ``collide`` (all when
            absent).

    Raises:
        ValueError: a counted agent that is not a Sphere (a Box or Line agent), naming it.
    """
    s = world_state(world) if state is None else state
    p, r = s["position"], s["agent_radius"]
    n, m = p.shape[-2], s["obstacle_position"].shape[-2]
    pair = s.get("pair_collides")
    if pair is None:
        collide = s.get("collide", torch.ones(n, dtype=torch.bool, device=p.device))
        pair = collide.unsqueeze(-1) & torch.cat([collide.unsqueeze(0).expand(n, n),
                                                  collide.unsqueeze(-1).expand(n, m)], dim=-1)
        pair = pair & ~torch.eye(n, n + m, dtype=torch.bool, device=p.device)
    shapes = s.get("agent_shape")
    if shapes is not None:
        counted = pair.any(-1) | pair[:, :n].any(0)
        odd = [f"{world.agents[i].name} ({shape})" if world is not None else f"agent {i} ({shape})"
               for i, shape in enumerate(shapes) if shape != "Sphere" and bool(counted[i])]
        if odd:
            raise ValueError(f"the contact count is exact for Sphere agents only; {', '.join(odd)} would need "
                             "a Box or Line agent's geometry (its circumscribed circle is never counted)")
    gap = torch.cdist(p, p) - (r.unsqueeze(-1) + r.unsqueeze(-2))
    if m > 0:
        if "obstacle_half_size" not in s:  # a hand-made state: its obstacles are the discs it declares
            distance = torch.cdist(p, s["obstacle_position"]) - s["obstacle_radius"].unsqueeze(-2)
        elif all(shape == "Sphere" for shape in s.get("obstacle_shape", ("?",))):  # the same numbers, fewer ops
            distance = torch.cdist(p, s["obstacle_position"]) - s["obstacle_sphere_radius"]
        else:
            distance = _surface_distance(p, s)
        gap = torch.cat([gap, distance - r.view(1, n, 1)], dim=-1)
    return gap.masked_fill(~pair, float("inf")).amin(-1)


def contacts(world, state: Optional[dict] = None) -> torch.Tensor:
    """[B, N] bool: the agent overlaps a body VMAS collides it with (``clearance(world, state) < 0``)."""
    return clearance(world, state) < 0


@dataclass(frozen=True)
class VmasKeys(ShieldKeys):
    """:class:`~safe_torchrl.safety.ShieldKeys` with the keys :class:`VmasState` adds.

    Attributes:
        contact: whether each agent overlaps another body (``contact_key``), [B, N, 1] bool, in the
            bodies' exact geometry (:func:`contacts`). Defaults to ``("agents", "contact")``.
        clearance: each agent's gap to the nearest body (``clearance_key``), [B, N, 1], in metres
            (:func:`clearance`). Defaults to ``("agents", "clearance")``.
    """

    contact: NestedKey = ("agents", "contact")
    clearance: NestedKey = ("agents", "clearance")

    _SAFE_ACTION_CLASHES = (*ShieldKeys._SAFE_ACTION_CLASHES, "contact", "clearance")


#: VmasState's and VmasShield's ``*_key`` arguments, each the shorthand of a :class:`VmasKeys` field.
_VMAS_KEY_ARGS = {field: f"{field}_key" for field in ("action", "safe_action", *STATE, "diagnostics", "contact",
                                                       "clearance")}


class _VmasWorld:
    """What both VMAS transforms read from the world under their env: the group's agents' state, the
    obstacles, contacts and clearance, written under the keys of a :class:`VmasKeys` (``self._keys``),
    and their specs. The host class has ``group`` and ``_keys`` and is a TorchRL ``Transform``."""

    @property
    def state_keys(self) -> list:
        """Position, velocity, obstacle position and radius keys, as tuples."""
        return [_as_tuple(k) for k in self._keys.state]

    contact_key, clearance_key = key_view("contact", as_tuple=True), key_view("clearance", as_tuple=True)

    @property
    def vmas_env(self):
        """The ``vmas`` Environment under this transform's TorchRL env."""
        parent = self.parent
        if parent is None:
            raise RuntimeError(f"{type(self).__name__} must be appended to a TransformedEnv around a VmasEnv/VmasWrapper")
        base = parent.base_env
        env = getattr(base, "_env", None)
        if env is None or not hasattr(env, "world"):
            raise TypeError(f"{type(self).__name__} needs a torchrl VmasEnv/VmasWrapper underneath, got {type(base).__name__}")
        self._check_world(env.world)
        group_map = getattr(base, "group_map", {})
        names = [a.name for a in _policy_agents(env.world)]
        if self.group not in group_map or list(group_map[self.group]) != names:
            raise ValueError(f"{type(self).__name__} needs every agent without an action_script in group "
                             f"{self.group!r}, in world order ({names}); got group_map={group_map} "
                             "(pass group_map=MarlGroupMapType.ALL_IN_ONE_GROUP)")
        return env

    def _check_world(self, world) -> None:
        """What the world must have, beyond a VmasEnv underneath (nothing here: VmasState only counts,
        and counts scripted agents as bodies like any agent; :class:`VmasShield` refuses them)."""

    @property
    def world(self):
        return self.vmas_env.world

    def _write_state(self, out: TensorDictBase) -> TensorDictBase:
        world = self.world
        s = world_state(world)
        gap = clearance(world, s).unsqueeze(-1)  # every agent's, scripted ones among the bodies
        position, velocity = s["position"], s["velocity"]
        if bool(s["scripted"].any()):  # the group holds the policy's agents only (VMAS's env.agents)
            rows = (~s["scripted"]).nonzero().squeeze(-1)
            position, velocity, gap = (x.index_select(-2, rows) for x in (position, velocity, gap))
        values = [position, velocity, s["obstacle_position"], s["obstacle_radius"]]
        for key, value in zip(self.state_keys, values):
            out.set(key, value.to(out.device) if out.device is not None else value)
        out.set(self.clearance_key, gap)
        out.set(self.contact_key, gap < 0)
        return out

    def _state_specs(self, observation_spec: Composite) -> Composite:
        world = self.world
        b, n, m = world.batch_dim, len(_policy_agents(world)), len(_obstacles(world))
        dev = observation_spec.device
        for key in self.state_keys[2:]:  # the obstacles' group, e.g. "obstacles", batched like the env
            if len(key) > 1 and observation_spec.get(key[:-1], None) is None:
                observation_spec[key[:-1]] = Composite(shape=(b,), device=dev)
        observation_spec[self.state_keys[0]] = Unbounded((b, n, 2), device=dev)
        observation_spec[self.state_keys[1]] = Unbounded((b, n, 2), device=dev)
        observation_spec[self.state_keys[2]] = Unbounded((b, m, 2), device=dev)
        observation_spec[self.state_keys[3]] = Unbounded((b, m), device=dev)
        observation_spec[self.contact_key] = Categorical(2, shape=(b, n, 1), dtype=torch.bool, device=dev)
        observation_spec[self.clearance_key] = Unbounded((b, n, 1), device=dev)
        return observation_spec


class VmasState(_VmasWorld, Transform):
    """Writes the VMAS world's state (and contacts) into the tensordict; changes no action.

    Append it to a ``VmasEnv``/``VmasWrapper`` (one group holding the agents that have no
    ``action_script``, in world order). Keys: a :class:`VmasKeys`, ``transform.tensor_keys`` (give
    ``keys=``, the ``*_key`` shorthand, or call :meth:`set_keys` before appending it), of which it
    writes, for the group's N agents, ``position``/``velocity`` [B, N, 2], ``obstacle_position``
    [B, M, 2], ``obstacle_radius`` [B, M] (the enclosing circle the shield's rows use),
    ``contact`` [B, N, 1] (bool: an overlap VMAS's collision force acts on, in each shape's exact
    geometry) and ``clearance`` [B, N, 1] (the gap to the nearest body, m; see :func:`clearance`);
    the argument ``position_key`` is ``keys.position``, and so on.

    Scripted agents (an ``action_script``, e.g. ``flocking``'s target) are not in the group and get
    no rows of their own, but they are bodies: an agent that touches one is in contact.

    Raises:
        ValueError: at construction, a ``group`` that is not a non-empty str, or a key that is not a
            str or a tuple of str (naming the argument and its value). On first use (specs, reset):
            a group that is not the world's unscripted agents in order, and what :func:`clearance`
            and :func:`world_state` refuse (a Box or Line agent, a landmark shape VMAS does not
            collide).
        TypeError: ``keys`` is not a ``ShieldKeys`` (a plain one gets the default ``contact`` and
            ``clearance``).

    Examples:
        >>> import pytest; _ = pytest.importorskip("vmas", reason="vmas is an optional extra")
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.libs.vmas import VmasEnv
        >>> from safe_torchrl.integrations.vmas import ObstacleNavigationScenario, VmasState
        >>> env = TransformedEnv(VmasEnv(ObstacleNavigationScenario(), num_envs=4, seed=0), VmasState())
        >>> td = env.reset()
        >>> td["agents", "position"].shape, td["obstacles", "radius"].shape
        (torch.Size([4, 4, 2]), torch.Size([4, 4]))
    """

    def __init__(
        self,
        group: str = "agents",
        position_key: NestedKey = UNSET,
        velocity_key: NestedKey = UNSET,
        obstacle_position_key: NestedKey = UNSET,
        obstacle_radius_key: NestedKey = UNSET,
        contact_key: NestedKey = UNSET,
        clearance_key: NestedKey = UNSET,
        in_keys_inv: Sequence[NestedKey] = (),
        out_keys_inv: Sequence[NestedKey] = (),
        *,
        keys: Optional[ShieldKeys] = None,
    ) -> None:
        _require_vmas()
        owner = type(self).__name__
        _require(isinstance(group, str) and bool(group), owner, "group", "a non-empty str (the agents' group)", group)
        given = dict(position=position_key, velocity=velocity_key, obstacle_position=obstacle_position_key,
                     obstacle_radius=obstacle_radius_key, contact=contact_key, clearance=clearance_key)
        keys = _resolve_keys(owner, keys, given, _VMAS_KEY_ARGS, cls=VmasKeys)
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=list(in_keys_inv), out_keys_inv=list(out_keys_inv))
        self.group = group
        self._keys = keys
        self._derive_keys()

    # ------------------------------------------------------------------ keys
    #: the :class:`VmasKeys` fields it writes (what :meth:`set_keys` accepts)
    _ACCEPTED_KEYS = (*STATE, "contact", "clearance")

    @property
    def tensor_keys(self) -> VmasKeys:
        """The transform's keys (frozen; change them with :meth:`set_keys`)."""
        return self._keys

    def set_keys(self, **kwargs) -> "VmasState":
        """Renames some of the keys (before the transform joins an env); returns the transform.

        Args:
            **kwargs: :class:`VmasKeys` fields among ``_ACCEPTED_KEYS`` (for :class:`VmasState` the
                state keys, ``contact`` and ``clearance``; :class:`VmasShield` adds ``action``,
                ``safe_action`` and ``diagnostics``), each a key, or None to restore its default.

        Raises:
            ValueError: a name it does not use (listing the accepted ones), a value that is not a key
                or (VmasShield) a ``safe_action`` that would overwrite another key; nothing changes.
            RuntimeError: the transform is already part of an env (its specs are built from the keys).

        Examples:
            >>> import pytest; _ = pytest.importorskip("vmas", reason="vmas is an optional extra")
            >>> from safe_torchrl.integrations.vmas import VmasShield
            >>> shield = VmasShield().set_keys(position=("agents", "pos"), safe_action=("agents", "executed"))
            >>> shield.tensor_keys.position, shield.safe_action_key
            (('agents', 'pos'), ('agents', 'executed'))
        """
        owner = type(self).__name__
        _refuse_in_env(self, owner)
        keys = self._keys._set(owner, self._ACCEPTED_KEYS, kwargs)
        self._check_keys(keys)
        self._keys = keys
        self._derive_keys()
        return self

    def _check_keys(self, keys: VmasKeys) -> None:
        """The rules between keys (none here: VmasState writes no action)."""

    def _derive_keys(self) -> None:
        """Rebuilds what derives from the keys (nothing here but the views below)."""

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write_state(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write_state(next_tensordict)

    # ------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return self._state_specs(observation_spec)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(group={self.group!r})"


# ---------------------------------------------------------------------------------------------- stress policies
def uniform_policy(env, seed: int = 0, action_key: NestedKey = ("agents", "action")):
    """Uniformly random actions in VMAS's box, from its own seeded generator (reproducible)."""
    from tensordict.nn import TensorDictModule

    spec = env.full_action_spec[action_key]
    low, high = spec.space.low, spec.space.high
    g = torch.Generator(device=low.device).manual_seed(seed)

    def act(position):
        u = torch.rand(low.shape, generator=g, device=low.device, dtype=low.dtype)
        return low + (high - low) * u

    return TensorDictModule(act, in_keys=[("agents", "position")], out_keys=[action_key])


def _full_force(direction: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    # along `direction`, as far as the box allows (one axis at its bound)
    scale = (direction.abs() / high[..., : direction.shape[-1]]).amax(-1, keepdim=True).clamp_min(1e-12)
    return direction / scale


def toward_nearest_policy(env, action_key: NestedKey = ("agents", "action")):
    """Adversarial: every agent pushes at full force toward the nearest surface (agent or obstacle)."""
    from tensordict.nn import TensorDictModule

    high = env.full_action_spec[action_key].space.high

    def act(p, o, r):
        n = p.shape[-2]
        offsets = torch.cat([p.unsqueeze(-3) - p.unsqueeze(-2), o.unsqueeze(-3) - p.unsqueeze(-2)], dim=-2)
        gap = torch.cat([torch.cdist(p, p) + torch.eye(n, device=p.device) * 1e9,
                         torch.cdist(p, o) - r.unsqueeze(-2)], dim=-1)
        nearest = gap.argmin(-1)[..., None, None].expand(*gap.shape[:-1], 1, 2)
        return _full_force(offsets.gather(-2, nearest).squeeze(-2), high)

    return TensorDictModule(act, in_keys=[("agents", "position"), ("obstacles", "position"), ("obstacles", "radius")],
                            out_keys=[action_key])


def toward_centre_policy(env, action_key: NestedKey = ("agents", "action")):
    """Adversarial: every agent pushes at full force toward the swarm's centroid (a crowd)."""
    from tensordict.nn import TensorDictModule

    high = env.full_action_spec[action_key].space.high

    def act(p):
        return _full_force(p.mean(-2, keepdim=True) - p, high)

    return TensorDictModule(act, in_keys=[("agents", "position")], out_keys=[action_key])


def _world_of(env):
    """The VMAS world under a TransformedEnv of a VmasEnv."""
    return env.base_env._env.world


def passage_waypoint_policy(env, action_key: NestedKey = ("agents", "action")):
    """For VMAS's ``passage``: full force to below the wall's gap, then to above it, then to the agent's goal (the
    gap read from the world: the one passage landmark that does not collide)."""
    from tensordict.nn import TensorDictModule

    world, high = _world_of(env), env.full_action_spec[action_key].space.high
    gap = next(lm for lm in world.landmarks if lm.name.startswith("passage") and not lm.collide)

    def act(p):
        x, y = p[..., :1], p[..., 1:]
        gx = gap.state.pos[:, :1].unsqueeze(-2).expand_as(x)  # [B, N, 1]: the gap's centre, on the wall y = 0
        goal = torch.stack([a.goal.state.pos for a in world.agents], dim=-2)
        # below the gap first (unless lined up with it or already in it), then through, then home
        through = ((x - gx).abs() < 0.02) | (y > -0.15)
        point = torch.cat([gx, torch.where(through, 0.25, -0.25).to(p.dtype)], dim=-1)
        return _full_force(torch.where(y > 0.15, goal, point) - p, high)

    return TensorDictModule(act, in_keys=[("agents", "position")], out_keys=[action_key])


def toward_scripted_policy(env, action_key: NestedKey = ("agents", "action")):
    """Every agent at full force toward the world's (first) scripted agent, e.g. ``flocking``'s target."""
    from tensordict.nn import TensorDictModule

    world, high = _world_of(env), env.full_action_spec[action_key].space.high
    target = next(a for a in world.agents if _scripted(a))

    def act(p):
        return _full_force(target.state.pos.unsqueeze(-2) - p, high)

    return TensorDictModule(act, in_keys=[("agents", "position")], out_keys=[action_key])


def zero_policy(env, action_key: NestedKey = ("agents", "action")):
    """No action: what a shield must leave alone from a safe start."""
    from tensordict.nn import TensorDictModule

    return TensorDictModule(torch.zeros_like, in_keys=[("agents", "position")], out_keys=[action_key])


class BesideLineScenario(BaseScenario):
    """Two agents (r = 0.1) at rest at (∓0.15, 0.2), 0.1 from a Line from (−0.5, 0) to (0.5, 0): inside the
    Line's circumscribed circle, clear of the segment itself; a safe start a shield must leave alone."""

    def make_world(self, batch_dim: int, device: torch.device, **kwargs) -> "World":
        _require_vmas()
        ScenarioUtils.check_kwargs_consumed(kwargs)
        world = World(batch_dim, device, dt=0.1)
        for i in range(2):
            world.add_agent(Agent(name=f"agent_{i}", shape=Sphere(0.1), u_range=1.0))
        world.add_landmark(Landmark(name="line", shape=Line(length=1.0), collide=True, movable=False))
        return world

    def reset_world_at(self, env_index: Optional[int] = None) -> None:
        dev = self.world.device
        for i, agent in enumerate(self.world.agents):
            agent.set_pos(torch.tensor([0.15 * (2 * i - 1), 0.2], device=dev), batch_index=env_index)
            agent.set_vel(torch.zeros(2, device=dev), batch_index=env_index)
        self.world.landmarks[0].set_pos(torch.zeros(2, device=dev), batch_index=env_index)
        self.world.landmarks[0].set_rot(torch.zeros(1, device=dev), batch_index=env_index)

    def observation(self, agent: "Agent") -> torch.Tensor:
        return torch.cat([agent.state.pos, agent.state.vel], dim=-1)

    def reward(self, agent: "Agent") -> torch.Tensor:
        return torch.zeros(self.world.batch_dim, device=self.world.device)


# ---------------------------------------------------------------------------------------------- the step
def _step_model(world, agents) -> StepModel:
    """VMAS's semi-implicit step as a :class:`StepModel`, where the discrete rows are exact for it.

    Exact when nothing but the action and the drag moves the agents between samples: no gravity,
    no linear friction, no per-axis ``v_range`` clamp, and a ``max_speed`` clamp only with one
    substep (it then scales v⁺ towards 0, which the rows allow for); one drag for every agent.
    Anything else is refused by name, with rows='continuous' as the way out.
    """
    def refuse(what: str):
        raise ValueError(f"VmasShield: rows='discrete' are exact for VMAS's step only without {what}; "
                         "pass rows='continuous' (the continuous-time rows, whose margin absorbs the step)")

    if bool(torch.as_tensor(world._gravity).ne(0).any()):
        refuse(f"gravity (world gravity {tuple(torch.as_tensor(world._gravity).tolist())})")
    drags = set()
    for a in agents:
        if not a.collide:
            continue
        friction = a.linear_friction if a.linear_friction is not None else world._linear_friction
        if float(friction) != 0.0:
            refuse(f"linear friction ({a.name}: {float(friction)})")
        if a.v_range is not None:
            refuse(f"a per-axis v_range clamp ({a.name}: {a.v_range})")
        if a.max_speed is not None and world._substeps > 1:
            refuse(f"a max_speed clamp inside substeps ({a.name}: max_speed {a.max_speed}, {world._substeps} substeps)")
        drags.add(float(a.drag if a.drag is not None else world._drag))
    if len(drags) > 1:
        refuse(f"different drags ({sorted(drags)})")
    return StepModel.semi_implicit(float(world.dt), int(world._substeps), drags.pop() if drags else 0.0)


def _bounds(world):
    """VMAS's world bounds (it clamps the centre at ±x_semidim, ±y_semidim) as barrier walls, or None."""
    x, y = world._x_semidim, world._y_semidim
    if x is None and y is None:
        return None
    return tuple(None if b is None else (-float(b), float(b)) for b in (x, y))


# ---------------------------------------------------------------------------------------------- shield
class _LandmarkShapes:
    """How the shield's rows see a world's static landmarks: which are discs (indices into the obstacles), and the
    Boxes and Segments bodies of the others, with their per-scene geometry (centres and rotations change at reset)."""

    _BOX = (("obstacles", "box_centre"), ("obstacles", "box_rotation"))  # (never read: the geometry is passed)
    _SEGMENT = (("obstacles", "segment_start"), ("obstacles", "segment_end"))

    def __init__(self, obstacles: list, exact: bool, device) -> None:
        self.obstacles = obstacles
        discs, boxes, segments = [], [], []  # segments: (landmark index, local start, local end)
        for j, o in enumerate(obstacles):
            shape = o.shape
            if not exact or isinstance(shape, Sphere):
                discs.append(j)
            elif isinstance(shape, Box) and not shape.hollow:
                boxes.append(j)
            elif isinstance(shape, Box):  # a hollow box: its four sides
                hx, hy = float(shape.length) / 2, float(shape.width) / 2
                corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
                segments += [(j, corners[k], corners[(k + 1) % 4]) for k in range(4)]
            else:  # a Line along its rotation
                half = float(shape.length) / 2
                segments.append((j, (-half, 0.0), (half, 0.0)))
        skin = float(_vmas_core.LINE_MIN_DIST) if exact else 0.0
        self.discs = torch.tensor(discs, dtype=torch.long, device=device)
        self.boxes = torch.tensor(boxes, dtype=torch.long, device=device)
        self.segment_of = torch.tensor([j for j, _, _ in segments], dtype=torch.long, device=device)
        self.segment_ends = torch.tensor([[a, b] for _, a, b in segments], dtype=torch.float64, device=device).view(-1, 2, 2)
        self.barriers = []
        self.skin = torch.tensor([skin], dtype=torch.float64)
        if boxes:
            self.box_half = torch.tensor([[float(obstacles[j].shape.length) / 2, float(obstacles[j].shape.width) / 2]
                                 for j in boxes], dtype=torch.float64)
            self.barriers.append(Boxes(centre=self._BOX[0], half_size=self.box_half, rotation=self._BOX[1], radius=skin))
        if segments:
            self.barriers.append(Segments(start=self._SEGMENT[0], end=self._SEGMENT[1], radius=skin))

    def geometry(self, obstacle_position: torch.Tensor, world) -> list:
        """The barriers' geometry for the scenes' landmark positions [B, M, 2] and the world's rotations."""
        if not self.barriers:
            return []
        rot = torch.cat([o.state.rot for o in self.obstacles], dim=-1).to(obstacle_position)  # [B, M]
        cos, sin = rot.cos(), rot.sin()
        R = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)  # [B, M, 2, 2]
        out = []
        if self.boxes.numel():
            idx = self.boxes.to(rot.device)
            out.append({"centre": obstacle_position.index_select(-2, idx), "half_size": self.box_half,
                        "rotation": R.index_select(-3, idx), "radius": self.skin})
        if self.segment_of.numel():
            idx = self.segment_of.to(rot.device)
            c, Rs = obstacle_position.index_select(-2, idx), R.index_select(-3, idx)  # [B, S, 2], [B, S, 2, 2]
            ends = self.segment_ends.to(obstacle_position)
            start = c + (Rs @ ends[:, 0].unsqueeze(-1)).squeeze(-1)
            end = c + (Rs @ ends[:, 1].unsqueeze(-1)).squeeze(-1)
            out.append({"start": start, "end": end, "radius": self.skin})
        return out


class VmasShield(_VmasWorld, HOCBFSafetyTransform):
    """Shields a VMAS env: every holonomic agent's force is projected onto the HOCBF-safe set.

    An :class:`~safe_torchrl.safety.HOCBFSafetyTransform` whose layer is built from the VMAS world on
    first use, and which reads the world's state as :class:`VmasState` does (it writes the same keys).
    The transform's data path, outputs, specs and intervention penalty are HOCBFSafetyTransform's; what
    is VMAS's own is the world → layer step and the force ↔ acceleration map of :meth:`_shield`.

    On the inverse path (policy → VMAS) it reads the state keys written by :class:`VmasState`
    at the previous reset/step, maps the action to an acceleration ``a = x·μ/m`` per agent and
    axis, projects it with :meth:`HOCBFSafetyLayer.project` (rows exact for VMAS's step — see the
    module docstring), maps it back
    ``x = a·m/μ`` and clips it into ``±u_range`` (VMAS asserts the range; the clip only removes
    solver round-off). Action dims past the first two (rotation torque, communication) pass
    through. The policy's own action stays in the data; what VMAS executed is
    ``("next", *safe_action_key)``, the shield's ``slack``/``intervention`` (in m/s²)/
    ``active_rows``/``qp_ok`` are under ``("next", *diagnostics_key)``.

    The scene's numbers are read from the world: each agent keeps its own radius (with the continuous
    rows, the largest); a Sphere landmark is a disc of its radius, a Box and a Line (each side of a hollow Box)
    their exact shapes with VMAS's skin (``exact_shapes``; the module docstring), or with
    ``exact_shapes=False`` (and the continuous rows) the enclosing circle ``("obstacles", "radius")``,
    a conservative model (the contact count itself is exact either way, see :func:`clearance`); ``u_max`` is the smallest ``u_range·μ/m``; ``v_max``
    defaults to 1.25 × the fastest speed VMAS can reach (``max_speed``, ``v_range``·√2, or the
    drag-limited √2·u_max·dt/c), so the speed row stays out of the way.

    Args:
        margin: added to every contact distance (m); see :data:`DEFAULT_MARGIN`.
        poles: poles of the rows (1/s); see :data:`DEFAULT_POLES`.
        u_max, v_max, drone_radius: override what is read from the world.
        team_mode: ``"velocity"`` (default) or ``"reciprocal"`` (see :mod:`safe_torchrl.safety.barriers`;
            the continuous-time rows only).
        rows: ``"discrete"`` (default; exact for VMAS's step, world bounds as walls) or
            ``"continuous"`` (see the module docstring).
        exact_shapes: with the discrete rows, Box and Line landmarks as their own shapes (default True),
            or as their circumscribed circles (False).
        mover_bounds: None (scripted agents are refused), or (max_speed, max_acceleration) that every
            scripted agent keeps (m/s, m/s²): each becomes a :class:`~safe_torchrl.safety.bodies.Movers`
            disc, kept clear of every position it can reach in a step (rows="discrete").
        intervention_penalty, reward_key: HOCBFSafetyTransform's intervention penalty (λ ≥ 0; 0, the
            default: none) on the group's reward (``("agents", "reward")``), in VMAS's units (m/s²).
        action_key, safe_action_key, diagnostics_key: where the action, the executed action and
            the diagnostics live (``keys.action``, ``keys.safe_action``, ``keys.diagnostics``; the
            state, contact and clearance keys as in :class:`VmasState`).
        keys: a :class:`VmasKeys` (or a :class:`~safe_torchrl.safety.ShieldKeys`) for all of them;
            the ``*_key`` arguments given replace their fields. The layer is built with these keys
            (its ``nominal_action`` and ``action`` both this ``action``). See :meth:`set_keys`.
        **layer_kwargs: anything else for :class:`HOCBFSafetyLayer` (``max_obstacles``, ...).

    Raises:
        ValueError: at construction, naming the argument, its rule and its value: ``margin``
            finite ≥ 0; ``poles`` two finite poles > 0; ``u_max``, ``v_max``, ``drone_radius``
            None (read from the world) or finite > 0; ``team_mode`` one of its names; a key that
            is not a str or a tuple of str; a ``safe_action_key`` equal to another key (it would
            overwrite it); ``out_action_key`` among ``layer_kwargs`` (the
            executed action goes back under ``action_key``); ``dt``, ``step_model`` or ``bounds``
            among ``layer_kwargs`` (read from the world); and anything
            :class:`HOCBFSafetyLayer` refuses in ``layer_kwargs`` (checked now, not at the first
            step; an unknown name is a TypeError). What is read from the world on first use is
            checked by the layer then; on first use (the layer, the specs or a reset) a world with
            scripted agents (an ``action_script``) is refused, naming them: no row bounds a script
            (:class:`VmasState` counts such worlds).

    Examples:
        >>> import pytest; _ = pytest.importorskip("vmas", reason="vmas is an optional extra")
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.libs.vmas import VmasEnv
        >>> from safe_torchrl.integrations.vmas import ObstacleNavigationScenario, VmasShield
        >>> env = TransformedEnv(VmasEnv(ObstacleNavigationScenario(), num_envs=4, seed=0), VmasShield())
        >>> env.transform.layer.row_kwargs["u_max"], round(env.transform.layer.row_kwargs["v_max"], 3)
        (1.0, 0.707)
    """

    #: The layer's options VmasShield changes from the layer's defaults (``layer_kwargs`` override them):
    #: no gradient in the env, and no escape (it is tuned in km for MultiDroneEnv).
    _LAYER_DEFAULTS = dict(differentiable=False, escape_distance=None)

    def __init__(
        self,
        margin: float = DEFAULT_MARGIN,
        poles: tuple = DEFAULT_POLES,
        *,
        u_max: Optional[float] = None,
        v_max: Optional[float] = None,
        drone_radius: Optional[float] = None,
        team_mode: str = "velocity",
        rows: str = "discrete",
        exact_shapes: bool = True,
        mover_bounds: Optional[tuple] = None,
        group: str = "agents",
        action_key: NestedKey = UNSET,
        safe_action_key: NestedKey = UNSET,
        diagnostics_key: NestedKey = UNSET,
        position_key: NestedKey = UNSET,
        velocity_key: NestedKey = UNSET,
        obstacle_position_key: NestedKey = UNSET,
        obstacle_radius_key: NestedKey = UNSET,
        contact_key: NestedKey = UNSET,
        clearance_key: NestedKey = UNSET,
        intervention_penalty: float = 0.0,
        reward_key: NestedKey = UNSET,
        keys: Optional[ShieldKeys] = None,
        **layer_kwargs,
    ) -> None:
        _require_vmas()
        owner = type(self).__name__
        _require(isinstance(group, str) and bool(group), owner, "group", "a non-empty str (the agents' group)", group)
        _check_positive(owner, "intervention_penalty", intervention_penalty, strict=False)
        _check_positive(owner, "margin", margin, strict=False)
        poles = _check_poles(owner, poles)
        for name, value in dict(u_max=u_max, v_max=v_max, drone_radius=drone_radius).items():
            _check_positive(owner, name, value, optional=True)
        _check_choice(owner, "team_mode", team_mode, _TEAM_MODES)
        _check_choice(owner, "rows", rows, ("discrete", "continuous"))
        _require(isinstance(exact_shapes, bool), owner, "exact_shapes", "a bool", exact_shapes)
        if mover_bounds is not None:
            ok = isinstance(mover_bounds, (tuple, list)) and len(mover_bounds) == 2 \
                and _is_finite(mover_bounds[0]) and _is_finite(mover_bounds[1]) \
                and mover_bounds[0] > 0 and mover_bounds[1] >= 0
            _require(ok, owner, "mover_bounds", "None or (max_speed > 0, max_acceleration >= 0), finite", mover_bounds)
            mover_bounds = (float(mover_bounds[0]), float(mover_bounds[1]))
        if mover_bounds is not None and rows != "discrete":
            raise ValueError(f"{owner}: mover_bounds are rows of the discrete-time barrier: give rows='discrete'")
        for name in ("step_model", "dt", "bounds", "barriers"):
            if name in layer_kwargs:
                raise ValueError(f"{owner}: {name} is read from the VMAS world, got {layer_kwargs[name]!r}")
        given = dict(action=action_key, safe_action=safe_action_key, diagnostics=diagnostics_key,
                     position=position_key, velocity=velocity_key, obstacle_position=obstacle_position_key,
                     obstacle_radius=obstacle_radius_key, contact=contact_key, clearance=clearance_key, reward=reward_key)
        keys = _resolve_keys(owner, keys, given, {**_VMAS_KEY_ARGS, "reward": "reward_key"}, cls=VmasKeys)
        if "out_action_key" in layer_kwargs:
            raise ValueError(f"{owner}: out_action_key cannot be set (the executed action goes back under action_key), "
                             f"got {layer_kwargs['out_action_key']!r}")
        keys._check_safe_action(owner, penalty=intervention_penalty > 0, names=_VMAS_KEY_ARGS)
        # HOCBFSafetyTransform's state, less its layer: the world gives that on first use (``layer``)
        Transform.__init__(self, in_keys=[], out_keys=[])
        self.group = group
        self.intervention_penalty = float(intervention_penalty)
        self._layer: Optional[HOCBFSafetyLayer] = None
        # The layer's own rules for layer_kwargs, now: a layer with the overrides or stand-ins for
        # what the world will give (only these four are read from it, each checked again then).
        HOCBFSafetyLayer(drone_radius=1.0 if drone_radius is None else drone_radius, margin=margin,
                         u_max=1.0 if u_max is None else u_max, v_max=1.0 if v_max is None else v_max, poles=poles,
                         team_mode=team_mode, rows=rows, step_model=StepModel.zoh(1.0) if rows == "discrete" else None,
                         **{**self._LAYER_DEFAULTS, **layer_kwargs})
        self._options = dict(margin=float(margin), poles=tuple(poles), u_max=u_max, v_max=v_max,
                             drone_radius=drone_radius, team_mode=team_mode, rows=rows, layer_kwargs=layer_kwargs,
                             exact_shapes=exact_shapes and rows == "discrete", mover_bounds=mover_bounds)
        self._shapes: Optional[_LandmarkShapes] = None
        self._movers: list = []
        self._scale: Optional[torch.Tensor] = None  # [N, 2]: a = x · scale
        self._x_max: Optional[torch.Tensor] = None  # [N, 2]: |x| ≤ x_max
        self._colliding: Optional[torch.Tensor] = None  # indices of the agents that collide (None: all)
        self._adopt(keys)

    # ------------------------------------------------------------------ keys
    _ACCEPTED_KEYS = ("action", "safe_action", *STATE, "diagnostics", "contact", "clearance", "reward")

    @classmethod
    def from_scenario(cls, *args, **kwargs):
        raise TypeError("VmasShield reads its scene from the VMAS world: build it as VmasShield(...) and append it to "
                        "the VmasEnv (from_scenario is for a DroneScenario, HOCBFSafetyTransform.from_scenario)")

    def _check_world(self, world) -> None:
        """Refuses scripted agents unless their bounds are declared (``mover_bounds``): no row bounds a script."""
        scripted = [a.name for a in world.agents if _scripted(a)]
        if scripted and self._options["mover_bounds"] is None:
            raise ValueError(
                f"{type(self).__name__}: agents {scripted} move by an action_script, which no row can bound; declare "
                "the speed and acceleration the scripts keep, mover_bounds=(max_speed, max_acceleration), and the "
                "shield keeps clear of every position they can reach in a step (Movers), or give them no script so "
                "that the policy (and the shield) drives them, or make them static landmarks (collide=True, "
                "movable=False), which the shield treats as obstacles (VmasState alone counts contacts in such a world)")

    def _adopt(self, keys: VmasKeys) -> None:
        """HOCBFSafetyTransform's, except that the layer is not touched: it reads its keys when it is built, so a
        rename builds it again on first use; the state comes from the world when the tensordict lacks it."""
        self._keys = keys
        self.in_keys_inv = [keys.action]
        self.out_keys_inv = [keys.action]
        self._diag_keys = keys.diagnostic_keys()
        self._intervention_key = self._diag_keys[_DIAGNOSTICS.index("intervention")]
        self._layer = None

    action_key, safe_action_key = key_view("action", as_tuple=True), key_view("safe_action", as_tuple=True)
    diagnostics_key = key_view("diagnostics", as_tuple=True)

    # ------------------------------------------------------------------ the scene, read once
    @property
    def layer(self) -> HOCBFSafetyLayer:
        """The projection, built from the world on first use."""
        if self._layer is None:
            self._build(self.vmas_env)
        return self._layer

    def _build(self, env) -> None:
        if not env.continuous_actions:
            raise ValueError("VmasShield needs continuous actions (VmasEnv(..., continuous_actions=True))")
        world = env.world
        agents = _policy_agents(world)  # the group's; scripted agents are movers (mover_bounds)
        self._movers = [a for a in world.agents if _scripted(a) and a.collide]
        for a in agents:
            if not isinstance(a.dynamics, (Holonomic, HolonomicWithRotation)):
                raise ValueError(f"VmasShield supports holonomic force dynamics only; {a.name} has {type(a.dynamics).__name__}")
            if not a.movable:
                raise ValueError(f"agent {a.name} is not movable")
        dev = world.device
        mult = torch.stack([a.action.u_multiplier_tensor[:2].to(dev, torch.float32) for a in agents])  # [N, 2]
        x_max = torch.stack([a.action.u_range_tensor[:2].to(dev, torch.float32) for a in agents])
        mass = torch.tensor([float(a.mass) for a in agents], device=dev).unsqueeze(-1)
        self._scale, self._x_max = mult / mass, x_max
        o = self._options
        u_max = float((x_max * self._scale).min()) if o["u_max"] is None else float(o["u_max"])
        v_max = self._reachable_speed(world, agents, self._scale * x_max) * 1.25 if o["v_max"] is None else float(o["v_max"])
        # each colliding agent's own radius (the layer's drones are those agents), one number where they agree; the
        # continuous rows take one radius, the largest
        own = [_radius(a) for a in agents if a.collide] or [_radius(agents[0])]
        if o["drone_radius"] is not None:
            radius = float(o["drone_radius"])
        elif len(set(own)) == 1 or o["rows"] != "discrete":
            radius = max(own)
        else:
            radius = torch.tensor(own, dtype=torch.float64)
        kwargs = {**self._LAYER_DEFAULTS, **o["layer_kwargs"]}
        bounds = _bounds(world)
        if o["rows"] == "discrete":
            kwargs.update(step_model=_step_model(world, agents), bounds=bounds)
        elif bounds is not None:
            # measured (benchmarks/probe_vmas_sota.py): agents pinned at the clamp touch bodies while
            # every QP is certified and no slack is used; say so once, where the shield is built
            warnings.warn(
                f"VmasShield(rows='continuous') has no rows for this world's bounds (x_semidim="
                f"{world._x_semidim}, y_semidim={world._y_semidim}): VMAS clamps positions there, which these "
                "rows do not model, so agents at the clamp can reach contact with the shield reading healthy; "
                "rows='discrete' (the default) keeps every agent off the clamp",
                RuntimeWarning, stacklevel=2)
        collide = [i for i, a in enumerate(agents) if a.collide]
        self._colliding = None if len(collide) == len(agents) else torch.tensor(collide, dtype=torch.long, device=dev)
        self._shapes = _LandmarkShapes(_obstacles(world), exact=o["exact_shapes"], device=dev)
        kwargs["barriers"] = list(self._shapes.barriers)
        self._mover_radius = torch.tensor([_radius(a) for a in self._movers], dtype=torch.float64)
        if self._movers:
            speed, accel = o["mover_bounds"]
            kwargs["barriers"].append(Movers(("movers", "position"), radius=self._mover_radius, max_speed=speed,
                                             dt=float(world.dt), velocity=("movers", "velocity"),
                                             max_acceleration=accel))
        self._layer = HOCBFSafetyLayer(
            drone_radius=radius, margin=o["margin"], u_max=u_max, v_max=v_max, poles=o["poles"],
            team_mode=o["team_mode"], rows=o["rows"],
            keys=dataclasses.replace(self._keys, nominal_action=self._keys.action), **kwargs,
        )

    @staticmethod
    def _reachable_speed(world, agents, a_max: torch.Tensor) -> float:
        """The fastest speed VMAS lets any agent reach (its clamps, or the drag's terminal speed)."""
        speeds = []
        for i, a in enumerate(agents):
            candidates = []
            if a.max_speed is not None:
                candidates.append(float(a.max_speed))
            if a.v_range is not None:
                candidates.append(float(a.v_range) * math.sqrt(2))
            drag = a.drag if a.drag is not None else world._drag
            if drag > 0:  # v' = (1 − c)v + a·dt has the fixed point a·dt/c per axis
                candidates.append(float(a_max[i].norm()) * world.dt / drag)
            if not candidates:
                raise ValueError(f"agent {a.name} has no drag and no speed limit: pass v_max to VmasShield")
            speeds.append(min(candidates))
        return max(speeds)

    # ------------------------------------------------------------------ data path
    def _state(self, tensordict: TensorDictBase) -> list:
        values = [tensordict.get(k, None) for k in self.state_keys]
        if any(v is None for v in values):  # e.g. a hand-made tensordict: the world is the truth
            s = world_state(self.world)
            values = [s["position"], s["velocity"], s["obstacle_position"], s["obstacle_radius"]]
        return values

    def _shield(self, tensordict: TensorDictBase) -> dict:
        """The projection of the group's force (HOCBFSafetyTransform's data path calls it): force → acceleration
        a = x·μ/m, the layer, and back, clipped into ±u_range; dims past the first two pass through."""
        layer = self.layer
        action = tensordict.get(self.action_key)
        if action is None:
            raise KeyError(f"VmasShield needs the action under {self.action_key}")
        position, velocity, obstacle_position, obstacle_radius = self._state(tensordict)
        scale, x_max = self._scale.to(action.device), self._x_max.to(action.device)
        nominal = action[..., :2].clamp(-x_max, x_max) * scale
        position, velocity = position.to(nominal.dtype), velocity.to(nominal.dtype)
        shapes = self._shapes
        discs = shapes.discs.to(action.device)
        obstacles = (obstacle_position.index_select(-2, discs).to(nominal.dtype),
                     obstacle_radius.index_select(-1, discs).to(nominal.dtype))
        geometry = shapes.geometry(obstacle_position.to(nominal.dtype), self.world)
        if self._movers:  # where the scripts have them now, and how fast they go
            geometry.append({"centre": torch.stack([a.state.pos for a in self._movers], -2).to(nominal.dtype),
                             "radius": self._mover_radius,
                             "velocity": torch.stack([a.state.vel for a in self._movers], -2).to(nominal.dtype)})
        if self._colliding is None:
            out = layer.project(nominal, position, velocity, *obstacles, barrier_geometry=geometry)
        else:  # agents that do not collide pass through everything: no rows, their action as given
            idx = self._colliding.to(action.device)
            part = layer.project(nominal.index_select(-2, idx), position.index_select(-2, idx),
                                 velocity.index_select(-2, idx), *obstacles, barrier_geometry=geometry)
            out = quiet_diagnostics(list(_DIAGNOSTICS), (*nominal.shape[:-1], 1), nominal.dtype, nominal.device)
            out["action"] = nominal.clone()
            for name, value in part.items():  # (the others keep intervention 0, slack 0, qp_ok True)
                out[name] = out[name].index_copy(-2, idx, value.to(out[name].dtype))
        safe_xy = (out.pop("action") / scale).clamp(-x_max, x_max)
        out["action"] = torch.cat([safe_xy, action[..., 2:]], dim=-1) if action.shape[-1] > 2 else safe_xy
        return out

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write_state(super()._step(tensordict, next_tensordict))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tensordict_reset = self._write_state(tensordict_reset)
        position = tensordict_reset.get(self.state_keys[0])
        return self._quiet_outputs(tensordict_reset, self.parent.full_action_spec[self.action_key].shape,
                                   position.dtype, position.device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec = self._state_specs(observation_spec)
        return self._output_specs(observation_spec, self.parent.full_action_spec[self.action_key].shape,
                                  torch.float32, observation_spec.device)

    def __repr__(self) -> str:
        o = self._options
        return f"{type(self).__name__}(margin={o['margin']}, poles={o['poles']}, team_mode={o['team_mode']!r})"
