"""Route assist: hand the nominal action to the route follower where the way is blocked.

The learned actor's failures on the default scene are drones that fly into a pocket between two
obstacles (or an obstacle and a parked teammate) and stay there, held at a vertex of the safe
set: the route round the cluster then points far from the target — often behind the drone — and
the actor keeps pushing at the target instead (``benchmarks/probe_held.py``). A retreat costs
reward now and pays only after a detour that exploration seldom finds, so the critic does not
learn it. Deadlocks of CBF-QP controllers are a known failure mode, and the usual remedy is a
rule that breaks them; this module is that rule, kept outside the shield so the shield's
guarantee is untouched (the blended action still goes through :class:`HOCBFSafetyLayer`).

Let θ be the angle between the route (:func:`~safe_torchrl.envs.route.route_direction`) and the
direction to the target, and s = clamp((θ − θ₀) / (θ₁ − θ₀), 0, 1). The nominal action becomes

    u ← (1 − s)·u_actor + s·u_route,

u_route being :class:`~safe_torchrl.baselines.GoToTargetController` along the route. Where
nothing blocks the way (θ = 0) the actor alone acts; beyond θ₁ the follower alone does. s is a
continuous function of the state, so the actor's gradient (scaled by 1 − s) and the critic see
one smooth policy. The route is read from the observation (``observation="route"`` ends with it,
in the heading frame, whose first axis is the target's direction, so cos θ is its first entry),
not recomputed: recomputing costs ~100 small kernels per call in the loss's hot path.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from safe_torchrl.baselines import GoToTargetController
from safe_torchrl.envs.frames import from_frame, heading_frame

__all__ = ["RouteAssist"]


class RouteAssist(TensorDictModuleBase):
    """Blend the actor's nominal action with the route follower's by how far the route turns.

    Args:
        u_max, v_max: the scene's bounds.
        blend: (θ₀, θ₁) in degrees, 0 ≤ θ₀ < θ₁ ≤ 180: the actor alone below θ₀, the follower
            alone above θ₁, linear between.
        braking, tau: the follower's (:class:`~safe_torchrl.baselines.GoToTargetController`).
        in_keys: nominal action, position, velocity, target, and the route observation (whose last
            d entries are the route in the heading frame). out_key: the blended nominal action.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> assist = RouteAssist(u_max=0.02, v_max=0.1, blend=(30.0, 90.0))
        >>> td = TensorDict({("agents", "nominal_action"): torch.tensor([[0.02, 0.0], [0.02, 0.0]]),
        ...                  ("agents", "position"): torch.zeros(2, 2), ("agents", "velocity"): torch.zeros(2, 2),
        ...                  ("agents", "target"): torch.tensor([[1.0, 0.0], [1.0, 0.0]]),
        ...                  # the route: straight at the target (θ = 0), and straight back (θ = 180°)
        ...                  ("agents", "observation"): torch.tensor([[1.0, 0.0], [-1.0, 0.0]])}, [2])
        >>> assist(td)["agents", "nominal_action"]  # the actor's, then the follower's (full thrust back)
        tensor([[ 0.0200,  0.0000],
                [-0.0200,  0.0000]])
    """

    def __init__(self, u_max: float, v_max: float, blend: Tuple[float, float] = (30.0, 90.0),
                 braking: float = 0.5, tau: float = 1.0,
                 in_keys: Sequence[NestedKey] = (("agents", "nominal_action"), ("agents", "position"),
                                                 ("agents", "velocity"), ("agents", "target"),
                                                 ("agents", "observation")),
                 out_key: NestedKey = ("agents", "nominal_action")) -> None:
        super().__init__()
        low, high = (float(b) for b in blend)
        if not (0.0 <= low < high <= 180.0):
            raise ValueError(f"blend must be (θ0, θ1) degrees with 0 <= θ0 < θ1 <= 180, got {tuple(blend)}")
        if len(in_keys) != 5:
            raise ValueError(f"in_keys must be nominal action, position, velocity, target, observation; got {in_keys}")
        self.blend = (low, high)
        self.follower = GoToTargetController(u_max, v_max, braking=braking, tau=tau)
        self.in_keys, self.out_keys = list(in_keys), [out_key]

    @classmethod
    def from_scenario(cls, scenario, **kwargs) -> "RouteAssist":
        if scenario.observation != "route":
            raise ValueError(f"the route assist reads the route from the observation: needs observation='route', "
                             f"got {scenario.observation!r}")
        return cls(scenario.u_max, scenario.v_max, **kwargs)

    def share(self, route_in_heading: torch.Tensor) -> torch.Tensor:
        """s [..., N, 1] from the route in the heading frame [..., N, d] (cos θ is its first entry)."""
        theta = torch.rad2deg(torch.acos(route_in_heading[..., :1].clamp(-1.0, 1.0)))
        low, high = self.blend
        return ((theta - low) / (high - low)).clamp(0.0, 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        nominal, position, velocity, target, observation = (tensordict.get(k) for k in self.in_keys)
        route = observation[..., -position.shape[-1]:].to(nominal.dtype)
        share = self.share(route)
        way = from_frame(heading_frame(position, target).to(nominal.dtype), route)
        follow = self.follower.action(position, velocity, target, way=way)
        tensordict.set(self.out_keys[0], nominal + share * (follow - nominal))
        return tensordict

    def extra_repr(self) -> str:
        return f"blend={self.blend}"
