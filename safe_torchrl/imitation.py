"""Route imitation: teach the actor's network the route follower's action where the route turns.

The route assist (:class:`~safe_torchrl.assist.RouteAssist`) hands the nominal action to the
route follower where the route turns from the target by more than θ₀, wholly beyond θ₁. Trained
behind it, the actor's gradient there is scaled by 1 − s, so the network never learns those
states, and the actor alone (the assist removed) fails where the assist acted. Trained without
it, the network has to find the detour from a reward that pays only after it, and seldom does.

This loss distils the assist into the network. With s the assist's share at θ (the angle
between the route and the target's direction, read from the route observation) and a* the route
follower's action in the network's own action space,

    L = mean over the batch and the drones of  s · ‖(a − a*) / u_max‖²,

a being the network's action (the route frame's ``("agents", "frame_action")``). For a velocity
setpoint a* = (speed / v_max)·u_max·e₁ (e₁ the route's axis, speed = min(v_max, √(2·b·u_max·d))
the follower's, d the distance to the target): exactly the follower's desired velocity after
:class:`~safe_torchrl.models.FrameToWorld` and :class:`~safe_torchrl.models.VelocitySetpoint`. For
an acceleration it is the follower's acceleration in the route frame. Where nothing blocks the
way (θ ≤ θ₀) the loss is 0 and the actor learns from the critic alone; the recipe adds
λ·|L_actor|·L to DDPG's actor loss (the |Q| scale of TD3+BC, Fujimoto & Gu 2021, so that λ does
not depend on the reward's units).

:class:`RouteImitationDDPGLoss` is TorchRL's ``DDPGLoss`` with that term, computed on the action that
the actor loss's own forward pass writes: one pass of the network per update, not two.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import DDPGLoss

from safe_torchrl.assist import RouteAssist
from safe_torchrl.envs.frames import from_frame, heading_frame, to_frame

__all__ = ["RouteImitationLoss", "RouteImitationDDPGLoss"]


class RouteImitationLoss(nn.Module):
    """The route follower's action, taught to an actor's network where the route turns (module docstring).

    Args:
        network: the actor's weighted part, writing its action in ±u_max to ``action_key`` (for
            :func:`~safe_torchrl.models.make_actor`'s actor, its first two modules).
        u_max, v_max: the scene's bounds.
        action: "velocity" (the network's action is a setpoint) or "acceleration".
        blend: (θ₀, θ₁) degrees: the share s rises from 0 at θ₀ to 1 at θ₁ (the route assist's).
        braking, tau: the follower's (:class:`~safe_torchrl.baselines.GoToTargetController`).
        action_key: where ``network`` writes its action (the route frame's).
        observation_key, position_key, velocity_key, target_key: the state; the observation ends with
            the route in the heading frame (``observation="route"``).

    Examples:
        >>> import torch
        >>> from safe_torchrl.envs import DroneScenario, MultiDroneEnv
        >>> from safe_torchrl.models import make_actor
        >>> sc = DroneScenario()
        >>> actor, _ = make_actor(sc)
        >>> imitation = RouteImitationLoss.from_scenario(actor[:2], sc)
        >>> td = MultiDroneEnv(sc, num_envs=4, seed=0).reset()
        >>> out = imitation(td)
        >>> sorted(out.keys()), out["loss_imitation"].requires_grad
        (['imitation_share', 'loss_imitation'], True)
    """

    def __init__(self, network: TensorDictModuleBase, u_max: float, v_max: float, action: str = "velocity",
                 blend: Tuple[float, float] = (15.0, 60.0), braking: float = 0.5, tau: float = 1.0,
                 action_key: NestedKey = ("agents", "frame_action"),
                 observation_key: NestedKey = ("agents", "observation"),
                 position_key: NestedKey = ("agents", "position"), velocity_key: NestedKey = ("agents", "velocity"),
                 target_key: NestedKey = ("agents", "target")) -> None:
        super().__init__()
        if action not in ("velocity", "acceleration"):
            raise ValueError(f"action must be 'velocity' or 'acceleration', got {action!r}")
        self.network, self.action = network, action
        # the assist's share and follower, so that the loss teaches exactly what the assist would do
        self.assist = RouteAssist(u_max, v_max, blend=blend, braking=braking, tau=tau)
        self.action_key = action_key
        self.state_keys: Sequence[NestedKey] = (observation_key, position_key, velocity_key, target_key)

    @classmethod
    def from_scenario(cls, network: TensorDictModuleBase, scenario, **kwargs) -> "RouteImitationLoss":
        if scenario.observation != "route":
            raise ValueError(f"route imitation reads the route from the observation: needs observation='route', "
                             f"got {scenario.observation!r}")
        return cls(network, scenario.u_max, scenario.v_max, **kwargs)

    def target(self, observation: torch.Tensor, position: torch.Tensor, velocity: torch.Tensor,
               target: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(a* [..., N, d] in the route frame, s [..., N, 1]) for the state's tensors."""
        d = position.shape[-1]
        route = observation[..., -d:].to(position.dtype)
        share = self.assist.share(route)
        follower = self.assist.follower
        if self.action == "velocity":
            expert = torch.zeros_like(position)
            speed = follower.speed((target - position).norm(dim=-1, keepdim=True))
            expert[..., :1] = speed * (follower.u_max / follower.v_max)
        else:
            way = from_frame(heading_frame(position, target), route)
            frame = heading_frame(position, position + way)
            expert = to_frame(frame, follower.action(position, velocity, target, way=way))
        return expert, share

    def error(self, tensordict: TensorDictBase, action: torch.Tensor) -> TensorDictBase:
        """``loss_imitation`` (L) and ``imitation_share`` (the batch's mean s) for ``action``, the network's
        action on ``tensordict``'s state; the gradient reaches ``action`` only."""
        with torch.no_grad():
            expert, share = self.target(*(tensordict.get(k) for k in self.state_keys))
        error = ((action - expert.to(action.dtype)) / self.assist.follower.u_max).square().sum(-1, keepdim=True)
        return TensorDict({"loss_imitation": (share.to(action.dtype) * error).mean(),
                           "imitation_share": share.mean()}, [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.select(*self.state_keys)
        return self.error(state, self.network(state).get(self.action_key))

    def regularise(self, loss_actor: torch.Tensor, tensordict: TensorDictBase,
                   weight: float) -> Tuple[torch.Tensor, torch.Tensor]:
        """(loss_actor + weight·|loss_actor|·L, L) for a batch: the actor loss with the imitation term at TD3+BC's
        scale (|loss_actor| is the batch's mean |Q| when the values are negative), so that ``weight`` does not
        depend on the reward's units."""
        imitated = self(tensordict)["loss_imitation"]
        return loss_actor + weight * loss_actor.detach().abs() * imitated, imitated

    def action_module(self) -> TensorDictModuleBase:
        """The last of the network's modules that writes ``action_key``: where its action leaves it."""
        writers = [m for m in self.network.modules() if isinstance(m, TensorDictModuleBase)
                   and m is not self.network and self.action_key in m.out_keys]
        if not writers:
            raise ValueError(f"no module of the network writes {self.action_key!r}")
        return writers[-1]


def _ddpg_out_keys() -> list:
    """DDPGLoss's own output keys: its class list, which tensordict moves to ``_out_keys`` (leaving a property) at
    the first instance, so a module imported after one exists reads it there."""
    keys = DDPGLoss.__dict__.get("out_keys")
    return list(DDPGLoss._out_keys if isinstance(keys, property) else keys)


class RouteImitationDDPGLoss(DDPGLoss):
    """TorchRL's ``DDPGLoss`` whose actor also learns the route follower's action where the route turns.

    The output is ``DDPGLoss``'s, with ``loss_imitation`` = weight·|loss_actor|·L added (L the
    :class:`RouteImitationLoss` error of the action that the actor loss's forward pass writes, at
    TD3+BC's |Q| scale) and, as metadata, ``imitation_error`` (L) and ``imitation_share``. Minimising
    ``loss_actor + loss_value + loss_imitation`` is the recipe's ``optim.imitation``: the same objective
    as :meth:`RouteImitationLoss.regularise`, with one pass of the network per update where that
    takes two.

    The action is read by a forward hook on the network's action module (:meth:`RouteImitationLoss.action_module`,
    one of the actor's own modules), armed only inside :meth:`loss_actor`, so that the target actor's pass in
    the value loss is never read. The imitation module is held outside the loss's submodules: its network
    is the actor's, whose weights the loss already holds, so the state dict is ``DDPGLoss``'s.

    Args:
        actor_network, value_network: as ``DDPGLoss``'s; the imitation's network must be part of the actor.
        imitation: the term (its ``network`` the actor's weighted part).
        weight: λ ≥ 0.
        **kwargs: ``DDPGLoss``'s.

    Examples:
        >>> from safe_torchrl.envs import DroneScenario, MultiDroneEnv
        >>> from safe_torchrl.models import make_actor, make_critic
        >>> sc = DroneScenario()
        >>> actor, _ = make_actor(sc)
        >>> loss = RouteImitationDDPGLoss(actor, make_critic(sc), RouteImitationLoss.from_scenario(actor[:2], sc), 0.4)
        >>> "loss_imitation" in loss.out_keys
        True
    """

    def __init__(self, actor_network, value_network, imitation: RouteImitationLoss, weight: float, **kwargs) -> None:
        if not weight >= 0:
            raise ValueError(f"the imitation weight must be >= 0, got {weight!r}")
        super().__init__(actor_network, value_network, **kwargs)
        module = imitation.action_module()
        if not any(m is module for m in actor_network.modules()):
            raise ValueError("the imitation's network is not part of the actor: its action would never be read")
        # plain attributes, not submodules (see the class docstring)
        self.__dict__["_imitation"] = imitation
        self.__dict__["_action_module"] = module
        self.imitation_weight = float(weight)

    out_keys = [*_ddpg_out_keys(), "loss_imitation", "imitation_error", "imitation_share"]

    def loss_actor(self, tensordict: TensorDictBase):
        seen = []
        key = self._imitation.action_key
        handle = self._action_module.register_forward_hook(lambda _m, _args, out: seen.append(out.get(key)))
        try:
            loss_actor, metadata = super().loss_actor(tensordict)
        finally:
            handle.remove()
        if len(seen) != 1:
            raise RuntimeError(f"the actor loss's forward pass wrote the network's action {len(seen)} times, not once")
        imitation = self._imitation.error(tensordict, seen[0])
        metadata = {**metadata, "imitation_error": imitation["loss_imitation"].detach(),
                    "imitation_share": imitation["imitation_share"],
                    "loss_imitation": self.imitation_weight * loss_actor.detach().abs() * imitation["loss_imitation"]}
        return loss_actor, metadata
