"""SafeDDPGLoss: TorchRL's DDPGLoss with optional penalties on the shield's intervention and on
the actor's pre-squash output."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import DDPGLoss

__all__ = ["SafeDDPGLoss"]


class SafeDDPGLoss(DDPGLoss):
    """:class:`~torchrl.objectives.DDPGLoss` whose actor loss may also penalise ‖u_safe − u_nom‖².

    With the safety layer inside the actor, the actor's gradient reaches the nominal action only
    through the QP's Jacobian, which is the projection onto the active rows' null space: the
    component of the nominal action that pushes *into* an active barrier gets no gradient. A
    tanh-squashed nominal action that drifts to the box corners while pressed against an obstacle
    then stays saturated (zero tanh gradient) and the drone parks on the barrier. The penalty

        loss_actor += intervention_coef · mean(‖u_safe − u_nom‖² / u_scale²)

    pulls the nominal action back to the safe set, out of saturation, where the critic's gradient
    along the barrier can steer it around. A milder remedy for the saturation alone is

        loss_actor += saturation_coef · mean(‖a_pre‖²)

    on the actor's pre-tanh output ``a_pre`` (``action_param_key``): it keeps tanh's gradient
    alive without pulling the action anywhere in particular. With both coefficients 0 (default)
    this is exactly ``DDPGLoss``; the penalties are reported as ``loss_intervention`` and
    ``loss_saturation``.

    Args:
        actor_network, value_network, and every keyword of :class:`DDPGLoss`.
        intervention_coef: weight of the intervention penalty (≥ 0).
        u_scale: the action scale that normalises the penalty (e.g. ``u_max``).
        saturation_coef: weight of the pre-tanh penalty (≥ 0).
        nominal_action_key / safe_action_key / action_param_key: the actor's output keys.

    Examples:
        >>> from safe_torchrl.envs import DroneScenario, MultiDroneEnv
        >>> from safe_torchrl.models import make_actor, make_critic
        >>> sc = DroneScenario()
        >>> actor, _ = make_actor(sc, "hocbf")
        >>> loss = SafeDDPGLoss(actor, make_critic(sc), intervention_coef=1.0, u_scale=sc.u_max)
        >>> loss.set_keys(state_action_value=("agents", "state_action_value"), reward=("agents", "reward"),
        ...               done=("agents", "done"), terminated=("agents", "terminated"))
        >>> env = MultiDroneEnv(sc, num_envs=4, seed=0)
        >>> data = env.rollout(3, actor, break_when_any_done=False).reshape(-1)
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss"))
        ['loss_actor', 'loss_intervention', 'loss_saturation', 'loss_value']
    """

    def __init__(
        self,
        actor_network,
        value_network,
        *,
        intervention_coef: float = 0.0,
        u_scale: float = 1.0,
        saturation_coef: float = 0.0,
        nominal_action_key: NestedKey = ("agents", "nominal_action"),
        safe_action_key: NestedKey = ("agents", "action"),
        action_param_key: NestedKey = ("agents", "action_param"),
        **kwargs,
    ) -> None:
        if not intervention_coef >= 0:
            raise ValueError(f"intervention_coef must be >= 0, got {intervention_coef}")
        if not saturation_coef >= 0:
            raise ValueError(f"saturation_coef must be >= 0, got {saturation_coef}")
        if not u_scale > 0:
            raise ValueError(f"u_scale must be > 0, got {u_scale}")
        super().__init__(actor_network, value_network, **kwargs)
        self.intervention_coef, self.u_scale = float(intervention_coef), float(u_scale)
        self.saturation_coef = float(saturation_coef)
        self.nominal_action_key, self.safe_action_key = nominal_action_key, safe_action_key
        self.action_param_key = action_param_key

    def loss_actor(self, tensordict: TensorDictBase):
        if self.intervention_coef == 0 and self.saturation_coef == 0:
            return super().loss_actor(tensordict)
        # DDPGLoss.loss_actor, keeping the actor's outputs to read the nominal and safe actions
        weights = self._maybe_get_priority_weight(tensordict)
        td = tensordict.select(*self.actor_in_keys, *self.value_exclusive_keys, strict=False).detach()
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td = self.actor_network(td)
        with self._cached_detached_value_params.to_module(self.value_network, preserve_module_state=False):
            td = self.value_network(td)
        loss_q = self._reduce_loss(-td.get(self.tensor_keys.state_action_value).squeeze(-1),
                                   tensordict=tensordict, weights=weights)
        zero = loss_q.new_zeros(())
        penalty = saturation = zero
        if self.intervention_coef:
            gap = (td.get(self.safe_action_key) - td.get(self.nominal_action_key)) / self.u_scale
            penalty = self.intervention_coef * gap.square().sum(-1).mean()
        if self.saturation_coef:
            saturation = self.saturation_coef * td.get(self.action_param_key).square().sum(-1).mean()
        return loss_q + penalty + saturation, {"loss_intervention": penalty.detach(),
                                               "loss_saturation": saturation.detach()}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super().forward(tensordict)
        for key in ("loss_intervention", "loss_saturation"):
            if key not in out.keys():
                out.set(key, torch.zeros((), device=out.device))
        return out
