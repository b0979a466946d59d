"""Actor and critic builders for (MA/I)DDPG with or without the HOCBF safety layer.

The actor is a chain of TensorDict modules talking through named keys (group ``"agents"``):

    ("agents", "observation") ─ MultiAgentMLP ─ tanh to ±u_max ─▶ ("agents", "nominal_action")
        ─ [exploration noise, collection only] ─ HOCBFSafetyLayer | identity ─▶ ("agents", "action")

so the nominal and the executed actions are both in the data, exploration noise acts on the
nominal action *before* the shield (every executed action is shielded), and in ``safety="hocbf"``
MADDPG's losses see — and backpropagate through — the safe action (paper eq. 36–38).

With the route observation (the default) the network acts in each drone's *route frame*, the
heading frame turned so that its first axis lies along the route round what blocks the way:
``tanh → ("agents", "frame_action") ─ FrameToWorld ─▶ ("agents", "nominal_action")``, and the
critic reads each drone's safe action turned into that drone's heading frame (WorldToFrame), like
its observation. With the paper's observation the network acts in world coordinates.
``encoder="swarm"`` replaces the observation MLP by ``SwarmEncoder ─ MLP`` (one network for
every drone, of any swarm size, acting in the route frame, or the heading frame with the paper's
observation) and the critic by a :class:`~safe_torchrl.critics.SwarmCritic`.
``make_actor(route_assist=(θ₀, θ₁))`` (e.g. :data:`DEFAULT_ROUTE_ASSIST`; default None, the learned
actor alone) adds a :class:`~safe_torchrl.assist.RouteAssist` last in the nominal chain, so the noise
and the shield act on the blended nominal action.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, AdditiveGaussianModule, MultiAgentMLP, TanhModule

from safe_torchrl.assist import RouteAssist
from safe_torchrl.hold import TargetHold
from safe_torchrl.critics import SwarmCritic
from safe_torchrl.encoders import SwarmEncoder
from safe_torchrl.envs.frames import from_frame, heading_frame, to_frame
from safe_torchrl.envs.scenario import DroneScenario
from safe_torchrl.safety._validation import _check_positive
from safe_torchrl.safety.layer import HOCBFSafetyLayer

__all__ = ["SAFETY_MODES", "ENCODERS", "ACTIONS", "VelocitySetpoint", "DEFAULT_HIDDEN", "DEFAULT_ROUTE_ASSIST",
           "make_actor", "make_nominal_chain", "BoundedNormalParams", "network_action_key", "make_exploration_policy", "make_critic", "KEYS",
           "FrameToWorld", "WorldToFrame"]

SAFETY_MODES = ("hocbf", "filter", "none")
#: ``encoder=``: None, the observation vector (sized to N and M) into per-drone MLPs; "swarm", a
#: :class:`~safe_torchrl.encoders.SwarmEncoder` whose parameters do not depend on N or M, one
#: network for every drone, and a :class:`~safe_torchrl.critics.SwarmCritic`.
ENCODERS = (None, "swarm")
#: ``action=``: what the network's output means. "acceleration": the acceleration itself (the
#: paper); "velocity": a velocity setpoint that a fixed proportional law turns into the
#: acceleration (:class:`VelocitySetpoint`), so that holding still is an output of zero.
ACTIONS = ("acceleration", "velocity")
#: The default ``action=``: velocity setpoints (the paper's form, ``+experiment=paper``, keeps "acceleration").
DEFAULT_ACTION = "velocity"
#: Hidden layers of the actor's and the critic's per-drone MLPs (the paper: 128 × 64).
DEFAULT_HIDDEN = (256, 128)
#: (θ₀, θ₁) degrees of the route assist where one is used (the route follower takes over as the route turns
#: from the target), and of route imitation's weight (``safe_torchrl.imitation``). The default actor has none.
DEFAULT_ROUTE_ASSIST = (15.0, 60.0)

KEYS = {
    "observation": ("agents", "observation"),
    "nominal_action": ("agents", "nominal_action"),
    "action": ("agents", "action"),
    "value": ("agents", "state_action_value"),
}


_FRAME_KEYS = [("agents", "position"), ("agents", "target")]


class FrameToWorld(TensorDictModuleBase):
    """An action in each drone's heading frame → world coordinates, inside the box ±u_max.

    u = Rᵀ a, then scaled by 1 / max(1, ‖u‖_∞ / u_max): a heading-frame box corner turned by 45°
    would leave the world box, and scaling (unlike clipping) keeps the direction and the gradient.
    R is :func:`~safe_torchrl.envs.heading_frame` of ``("agents", "position")`` and
    ``("agents", "target")``, so nothing beyond the state keys the shield reads is needed. With
    ``route_key`` (an ``observation="route"`` observation) it is the *route frame* instead, whose
    first axis points along the route the observation ends with
    (:func:`~safe_torchrl.envs.route.route_direction`, in the heading frame there): "full thrust
    along axis 1" then follows the route round what blocks the way, and is the heading frame
    wherever nothing does. Read, not recomputed: the route costs ~100 small kernels per call.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "frame_action"): torch.tensor([[0.02, 0.0]]),  # full thrust at the target
        ...                  ("agents", "position"): torch.zeros(1, 2),
        ...                  ("agents", "target"): torch.tensor([[1.0, 1.0]])}, [])
        >>> FrameToWorld(u_max=0.02)(td)["agents", "nominal_action"]
        tensor([[0.0141, 0.0141]])
    """

    def __init__(self, u_max: float, in_key: NestedKey = ("agents", "frame_action"),
                 out_key: NestedKey = KEYS["nominal_action"], frame_keys: Sequence[NestedKey] = _FRAME_KEYS,
                 route_key: Optional[NestedKey] = None) -> None:
        super().__init__()
        self.u_max = float(u_max)
        self.in_keys, self.out_keys = [in_key, *frame_keys], [out_key]
        self.route = route_key is not None
        if self.route:
            self.in_keys.append(route_key)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action, position, target, *observation = (tensordict.get(k) for k in self.in_keys)
        if self.route:  # the route frame: first axis along the route the observation ends with
            heading = heading_frame(position, target)
            way = from_frame(heading, observation[0][..., -position.shape[-1]:].to(heading.dtype))
            target = position + way
        world = from_frame(heading_frame(position, target).to(action.dtype), action)
        tensordict.set(self.out_keys[0], _into_box(world, self.u_max))
        return tensordict


class VelocitySetpoint(TensorDictModuleBase):
    """The network's output read as a velocity setpoint: u = (v_des − v) / τ, inside the box ±u_max.

    v_des = (v_max / u_max)·a, a being the world-frame action :class:`FrameToWorld` wrote (±u_max
    per axis, so ‖v_des‖_∞ ≤ v_max), and u is scaled by 1 / max(1, ‖u‖_∞ / u_max) like
    FrameToWorld's output. The law is fixed (no weights) and smooth in a, so the actor's gradient
    passes through it; what it changes is the learning problem: stopping at a target is the output
    0 there, and flying at v_max a saturated output, where with accelerations the actor has to
    learn the braking curve itself.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "nominal_action"): torch.zeros(1, 2),  # "hold still"
        ...                  ("agents", "velocity"): torch.tensor([[0.01, 0.0]])}, [])
        >>> VelocitySetpoint(u_max=0.02, v_max=0.1, tau=1.0)(td)["agents", "nominal_action"]  # brakes
        tensor([[-0.0100,  0.0000]])
    """

    def __init__(self, u_max: float, v_max: float, tau: float = 1.0, in_key: NestedKey = KEYS["nominal_action"],
                 velocity_key: NestedKey = ("agents", "velocity"), out_key: NestedKey = KEYS["nominal_action"]) -> None:
        super().__init__()
        for name, value in dict(u_max=u_max, v_max=v_max, tau=tau).items():
            _check_positive("VelocitySetpoint", name, value)
        self.u_max, self.v_max, self.tau = float(u_max), float(v_max), float(tau)
        self.in_keys, self.out_keys = [in_key, velocity_key], [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action, velocity = (tensordict.get(k) for k in self.in_keys)
        u = (action * (self.v_max / self.u_max) - velocity.to(action.dtype)) / self.tau
        tensordict.set(self.out_keys[0], _into_box(u, self.u_max))
        return tensordict


class WorldToFrame(TensorDictModuleBase):
    """A world-frame action → each drone's heading frame (what a heading-frame critic reads)."""

    def __init__(self, in_key: NestedKey = KEYS["action"], out_key: NestedKey = ("agents", "action_in_frame"),
                 frame_keys: Sequence[NestedKey] = _FRAME_KEYS) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [in_key, *frame_keys], [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action, position, target = (tensordict.get(k) for k in self.in_keys)
        tensordict.set(self.out_keys[0], to_frame(heading_frame(position, target).to(action.dtype), action))
        return tensordict


class BoundedNormalParams(nn.Module):
    """A network's output → (loc, scale) of a normal, the scale inside [low, high]: the last dimension's first
    half is the location, the second half x gives scale = low + (high − low)·sigmoid(x).

    An unbounded scale lets a policy-gradient method widen a TanhNormal until its samples sit at the box's
    corners (bang-bang exploration that a shield must then rewrite at almost every step); the bound keeps the
    exploration a perturbation of the mean action. At x = 0 the scale is (low + high)/2.

    Examples:
        >>> import torch
        >>> loc, scale = BoundedNormalParams(0.1, 1.0)(torch.tensor([[0.5, -2.0, 0.0, 100.0]]))
        >>> loc, scale
        (tensor([[ 0.5000, -2.0000]]), tensor([[0.5500, 1.0000]]))
    """

    def __init__(self, low: float, high: float) -> None:
        super().__init__()
        if not 0 < low < high < float("inf"):
            raise ValueError(f"the scale's bounds must satisfy 0 < low < high < inf, got low={low!r}, high={high!r}")
        self.low, self.high = float(low), float(high)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        loc, raw = x.chunk(2, dim=-1)
        return loc, self.low + (self.high - self.low) * torch.sigmoid(raw)


def _into_box(u: torch.Tensor, u_max: float) -> torch.Tensor:
    """u scaled by 1 / max(1, ‖u‖_∞ / u_max): into the box ±u_max with its direction kept."""
    return u / (u.abs().amax(-1, keepdim=True) / u_max).clamp_min(1.0)


def _identity(x: torch.Tensor) -> torch.Tensor:
    return x


def executes_nominal() -> TensorDictModule:
    """``("agents", "nominal_action")`` copied to ``("agents", "action")``: the end of an actor with no layer
    (``safety="filter"``/``"none"``, and PPO's), whose shield, if any, is the env's."""
    return TensorDictModule(_identity, in_keys=[KEYS["nominal_action"]], out_keys=[KEYS["action"]])


def _concat(observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    return torch.cat([observation, action], dim=-1)


def network_action_key(scenario: DroneScenario, encoder: Optional[str] = None) -> NestedKey:
    """Where an actor's network writes its action in ±u_max: ``("agents", "frame_action")`` when it acts in the
    route (heading) frame — the route observation, or the swarm encoder — else ``("agents", "nominal_action")``."""
    heading = scenario.heading_observation or encoder == "swarm"
    return ("agents", "frame_action") if heading else KEYS["nominal_action"]


def make_nominal_chain(
    scenario: DroneScenario,
    action: str = DEFAULT_ACTION,
    route_assist: Optional[Tuple[float, float]] = None,
    target_hold: Optional[Tuple[float, float]] = None,
    encoder: Optional[str] = None,
) -> list:
    """The weightless modules from the network's action (at :func:`network_action_key`) to
    ``("agents", "nominal_action")``: :class:`FrameToWorld` when the network acts in the route frame, then a
    :class:`VelocitySetpoint` (``action="velocity"``), a :class:`~safe_torchrl.assist.RouteAssist`
    (``route_assist``) and a :class:`~safe_torchrl.hold.TargetHold` (``target_hold``), each optional.

    Every module is a deterministic function of the network's action and the state, so a stochastic policy
    (PPO's, ``safe_torchrl.training.build_ppo_actor``) may sample the network's action and pass the sample
    through this chain: its log-probability is the sample's, and the chain is part of what the env does
    with it, as far as the policy gradient is concerned. Arguments as in :func:`make_actor`.
    """
    sc = scenario
    if action not in ACTIONS:
        raise ValueError(f"action must be one of {ACTIONS}, got {action!r}")
    if route_assist is not None and sc.observation != "route":
        raise ValueError(f"route_assist needs the route observation (observation='route'), got observation="
                         f"{sc.observation!r}: pass route_assist=None")
    chain = []
    if network_action_key(sc, encoder) != KEYS["nominal_action"]:
        chain.append(FrameToWorld(sc.u_max, route_key=KEYS["observation"] if sc.observation == "route" else None))
    if action == "velocity":
        chain.append(VelocitySetpoint(sc.u_max, sc.v_max))
    if route_assist is not None:
        chain.append(RouteAssist.from_scenario(sc, blend=tuple(route_assist)))
    if target_hold is not None:
        chain.append(TargetHold.from_scenario(sc, radii=tuple(target_hold)))
    return chain


def make_actor(
    scenario: DroneScenario,
    safety: str = "hocbf",
    hidden: Sequence[int] = DEFAULT_HIDDEN,
    share_params: bool = False,
    device: torch.device | str = "cpu",
    layer_kwargs: Optional[dict] = None,
    route_assist: Optional[Tuple[float, float]] = None,
    encoder: Optional[str] = None,
    action: str = DEFAULT_ACTION,
    target_hold: Optional[Tuple[float, float]] = None,
) -> Tuple[TensorDictSequential, TensorDictModule]:
    """The deterministic actor, and its last module (the safety layer or the identity).

    ``safety``: "hocbf" ends the actor in a differentiable :class:`HOCBFSafetyLayer`; "filter" and
    "none" end it in the identity (for "filter" the shield sits in the env as a
    :class:`HOCBFSafetyTransform`, the naive combination the paper argues against: the losses
    see the unsafe nominal action). The network acts in the route frame with the route
    observation, in world coordinates with the paper's (see the module docstring).
    ``route_assist``: None (the learned actor alone), or (θ₀, θ₁) degrees: a
    :class:`~safe_torchrl.assist.RouteAssist` after the network hands the nominal action to the route
    follower where the route turns from the target by more than θ₀ (wholly beyond θ₁); it reads the
    route, so it needs ``observation="route"``. The recipe trains without it and teaches the network
    the follower's action there instead (:class:`~safe_torchrl.imitation.RouteImitationLoss`).
    ``encoder``: one of :data:`ENCODERS` (``share_params`` is then moot: the one network is shared).
    ``action``: one of :data:`ACTIONS`; "velocity" adds a :class:`VelocitySetpoint` after the frame
    (τ = 1 s), before the route assist.
    ``target_hold``: (r_in, r_out) target tolerances, or None: a :class:`~safe_torchrl.hold.TargetHold`
    last in the nominal chain blends the action into a smooth PD hold at the target.

    Examples:
        >>> from safe_torchrl.envs import DroneScenario, MultiDroneEnv
        >>> actor, layer = make_actor(DroneScenario())
        >>> [type(m).__name__ for m in actor]
        ['TensorDictModule', 'TanhModule', 'FrameToWorld', 'VelocitySetpoint', 'HOCBFSafetyLayer']
        >>> td = actor(MultiDroneEnv(DroneScenario(), num_envs=2, seed=0).reset())
        >>> td["agents", "action"].shape, td["agents", "nominal_action"].shape
        (torch.Size([2, 3, 2]), torch.Size([2, 3, 2]))
    """
    if safety not in SAFETY_MODES:
        raise ValueError(f"safety must be one of {SAFETY_MODES}, got {safety!r}")
    sc = scenario
    _check_encoder(encoder, sc)
    chain = make_nominal_chain(sc, action, route_assist, target_hold, encoder)  # checks its arguments first
    if encoder == "swarm":
        enc = SwarmEncoder.from_scenario(sc).to(device)
        head = MLP(in_features=enc.embedding_size, out_features=sc.dim, num_cells=list(hidden),
                   activation_class=nn.ReLU, device=device)
        net = TensorDictSequential(enc, TensorDictModule(head, in_keys=[enc.out_keys[0]],
                                                         out_keys=[("agents", "action_param")]))
    else:
        net = TensorDictModule(
            MultiAgentMLP(
                n_agent_inputs=sc.observation_size, n_agent_outputs=sc.dim, n_agents=sc.n_drones,
                centralized=False, share_params=share_params, device=device,
                depth=len(hidden), num_cells=list(hidden), activation_class=nn.ReLU,
            ),
            in_keys=[KEYS["observation"]],
            out_keys=[("agents", "action_param")],
        )
    squash = TanhModule(
        in_keys=[("agents", "action_param")], out_keys=[network_action_key(sc, encoder)],
        low=-sc.u_max, high=sc.u_max,
    )
    nominal = [net, squash, *chain]
    if safety == "hocbf":
        last = HOCBFSafetyLayer.from_scenario(sc, **(layer_kwargs or {}))
    else:
        last = executes_nominal()
    return TensorDictSequential(*nominal, last), last


def make_exploration_policy(
    actor: TensorDictSequential,
    scenario: DroneScenario,
    sigma_init: float = 1.0,
    sigma_end: float = 0.1,
    annealing_num_steps: int = 100,
    device: torch.device | str = "cpu",
) -> Tuple[TensorDictSequential, AdditiveGaussianModule]:
    """Actor with Gaussian noise (std σ·u_max, σ annealed linearly) on the nominal action, before the shield.

    Call ``noise.step()`` once per collection batch; σ reaches ``sigma_end`` after
    ``annealing_num_steps`` calls.
    """
    sc = scenario
    spec = Bounded(-sc.u_max, sc.u_max, shape=(sc.n_drones, sc.dim), device=device)
    noise = AdditiveGaussianModule(
        spec=spec, sigma_init=sigma_init, sigma_end=sigma_end, annealing_num_steps=annealing_num_steps,
        std=sc.u_max, action_key=KEYS["nominal_action"], safe=False, device=device,
    )
    *nominal, last = actor.module
    return TensorDictSequential(*nominal, noise, last), noise


def _check_encoder(encoder, scenario: "DroneScenario | None" = None) -> None:
    if encoder not in ENCODERS:
        raise ValueError(f"encoder must be one of {ENCODERS}, got {encoder!r}")
    if encoder == "swarm" and scenario is not None and scenario.buildings:
        raise ValueError("encoder='swarm' reads the disc obstacles and teammates from the state keys and does not "
                         "see buildings; use encoder=None (the observation vector, which has them) in a scene with buildings")


def make_critic(
    scenario: DroneScenario,
    centralized: bool = True,
    hidden: Sequence[int] = DEFAULT_HIDDEN,
    share_params: bool = False,
    device: torch.device | str = "cpu",
    encoder: Optional[str] = None,
) -> TensorDictModuleBase:
    """Q(o, a) per drone. ``centralized=True`` (MADDPG): every drone's critic sees all drones'
    observations and actions; ``False`` (IDDPG): only its own. With the route observation each
    drone's action enters in its own heading frame, like its observation. ``encoder="swarm"``: a
    :class:`~safe_torchrl.critics.SwarmCritic` (attention over the teammates when centralised)."""
    sc = scenario
    _check_encoder(encoder, sc)
    if encoder == "swarm":
        return SwarmCritic.from_scenario(sc, centralized=centralized, hidden=hidden).to(device)
    heading = sc.heading_observation
    cat = TensorDictModule(
        _concat,
        in_keys=[KEYS["observation"], ("agents", "action_in_frame") if heading else KEYS["action"]],
        out_keys=[("agents", "observation_action")],
    )
    q = TensorDictModule(
        MultiAgentMLP(
            n_agent_inputs=sc.observation_size + sc.dim, n_agent_outputs=1, n_agents=sc.n_drones,
            centralized=centralized, share_params=share_params, device=device,
            depth=len(hidden), num_cells=list(hidden), activation_class=nn.ReLU,
        ),
        in_keys=[("agents", "observation_action")],
        out_keys=[KEYS["value"]],
    )
    return TensorDictSequential(WorldToFrame(), cat, q) if heading else TensorDictSequential(cat, q)
