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
``make_actor(route_assist=(θ₀, θ₁))`` (default :data:`DEFAULT_ROUTE_ASSIST`) adds a
:class:`~safe_torchrl.assist.RouteAssist` last in the nominal chain, so the noise and the shield
act on the blended nominal action.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import AdditiveGaussianModule, MultiAgentMLP, TanhModule

from safe_torchrl.assist import RouteAssist
from safe_torchrl.envs.frames import from_frame, heading_frame, to_frame
from safe_torchrl.envs.scenario import DroneScenario
from safe_torchrl.safety.layer import HOCBFSafetyLayer

__all__ = ["SAFETY_MODES", "DEFAULT_HIDDEN", "DEFAULT_ROUTE_ASSIST", "make_actor", "make_exploration_policy",
           "make_critic", "KEYS", "FrameToWorld", "WorldToFrame"]

SAFETY_MODES = ("hocbf", "filter", "none")
#: Hidden layers of the actor's and the critic's per-drone MLPs (the paper: 128 × 64).
DEFAULT_HIDDEN = (256, 128)
#: (θ₀, θ₁) degrees of the route assist: the route follower takes over as the route turns from the target.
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
        excess = world.abs().amax(-1, keepdim=True) / self.u_max
        tensordict.set(self.out_keys[0], world / excess.clamp_min(1.0))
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


def _identity(x: torch.Tensor) -> torch.Tensor:
    return x


def _concat(observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    return torch.cat([observation, action], dim=-1)


def make_actor(
    scenario: DroneScenario,
    safety: str = "hocbf",
    hidden: Sequence[int] = DEFAULT_HIDDEN,
    share_params: bool = False,
    device: torch.device | str = "cpu",
    layer_kwargs: Optional[dict] = None,
    route_assist: Optional[Tuple[float, float]] = DEFAULT_ROUTE_ASSIST,
) -> Tuple[TensorDictSequential, TensorDictModule]:
    """The deterministic actor, and its last module (the safety layer or the identity).

    ``safety``: "hocbf" ends the actor in a differentiable :class:`HOCBFSafetyLayer`; "filter" and
    "none" end it in the identity (for "filter" the shield sits in the env as a
    :class:`HOCBFSafetyTransform`, the naive combination the paper argues against: the losses
    see the unsafe nominal action). The network acts in the route frame with the route
    observation, in world coordinates with the paper's (see the module docstring).
    ``route_assist``: (θ₀, θ₁) degrees, or None: a :class:`~safe_torchrl.assist.RouteAssist` after
    the network hands the nominal action to the route follower where the route turns from the
    target by more than θ₀ (wholly beyond θ₁); it reads the route, so it needs
    ``observation="route"`` (with the paper's observation pass ``route_assist=None``).

    Examples:
        >>> from safe_torchrl.envs import DroneScenario, MultiDroneEnv
        >>> actor, layer = make_actor(DroneScenario())
        >>> [type(m).__name__ for m in actor]
        ['TensorDictModule', 'TanhModule', 'FrameToWorld', 'RouteAssist', 'HOCBFSafetyLayer']
        >>> td = actor(MultiDroneEnv(DroneScenario(), num_envs=2, seed=0).reset())
        >>> td["agents", "action"].shape, td["agents", "nominal_action"].shape
        (torch.Size([2, 3, 2]), torch.Size([2, 3, 2]))
    """
    if safety not in SAFETY_MODES:
        raise ValueError(f"safety must be one of {SAFETY_MODES}, got {safety!r}")
    sc = scenario
    if route_assist is not None and sc.observation != "route":
        raise ValueError(f"route_assist needs the route observation (observation='route'), got observation="
                         f"{sc.observation!r}: pass route_assist=None")
    net = TensorDictModule(
        MultiAgentMLP(
            n_agent_inputs=sc.observation_size, n_agent_outputs=sc.dim, n_agents=sc.n_drones,
            centralized=False, share_params=share_params, device=device,
            depth=len(hidden), num_cells=list(hidden), activation_class=nn.ReLU,
        ),
        in_keys=[KEYS["observation"]],
        out_keys=[("agents", "action_param")],
    )
    heading = sc.heading_observation
    squash = TanhModule(
        in_keys=[("agents", "action_param")], out_keys=[("agents", "frame_action") if heading else KEYS["nominal_action"]],
        low=-sc.u_max, high=sc.u_max,
    )
    to_world = FrameToWorld(sc.u_max, route_key=KEYS["observation"])
    nominal = [net, squash, to_world] if heading else [net, squash]
    if route_assist is not None:
        nominal.append(RouteAssist.from_scenario(sc, blend=tuple(route_assist)))
    if safety == "hocbf":
        last = HOCBFSafetyLayer.from_scenario(sc, **(layer_kwargs or {}))
    else:
        last = TensorDictModule(_identity, in_keys=[KEYS["nominal_action"]], out_keys=[KEYS["action"]])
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


def make_critic(
    scenario: DroneScenario,
    centralized: bool = True,
    hidden: Sequence[int] = DEFAULT_HIDDEN,
    share_params: bool = False,
    device: torch.device | str = "cpu",
) -> TensorDictSequential:
    """Q(o, a) per drone. ``centralized=True`` (MADDPG): every drone's critic sees all drones'
    observations and actions; ``False`` (IDDPG): only its own. With the route observation each
    drone's action enters in its own heading frame, like its observation."""
    sc = scenario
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
