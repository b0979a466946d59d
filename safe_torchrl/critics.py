"""SwarmCritic: Q(s, a) per drone for any number of drones, on the SwarmEncoder.

Drone i's value reads its own embedding e_i (a :class:`~safe_torchrl.encoders.SwarmEncoder` of its
own, not the actor's) and its executed action in its heading frame, ã_i = R_i a_i / u_max. The
decentralised critic (IDDPG) is Q_i = ψ(e_i, ã_i). The centralised one (MADDPG) also reads every
teammate j through one head of scaled dot-product attention:

    r_ij = [R_i a_j / u_max, R_i (p_j − p_i) / L, ‖p_j − p_i‖ / L]
    k_ij = K_e e_j + K_r r_ij,   v_ij = relu(V_e e_j + V_r r_ij),   q_i = Q (e_i, ã_i)
    α_ij = softmax_j≠i(q_i · k_ij / √h),   c_i = Σ_j α_ij v_ij,   Q_i = ψ(e_i, ã_i, c_i)

(keys and values are affine in the member's features, so the embeddings are projected once per
drone and only the 2d + 1 relative features per pair: the pairs cost O(N² d h), not O(N² e h)),

so its parameters do not depend on N, teammates enter as a set (their order does not matter),
and permuting the drones permutes the values. A drone without teammates gets c_i = 0.

Examples:
    >>> import torch
    >>> from safe_torchrl.envs import DroneScenario, MultiDroneEnv
    >>> critic = SwarmCritic.from_scenario(DroneScenario())
    >>> for n in (3, 8):
    ...     td = MultiDroneEnv(DroneScenario(n_drones=n, world_size=3.0), num_envs=2, seed=0).reset()
    ...     td["agents", "action"] = torch.zeros(2, n, 2)
    ...     print(tuple(critic(td)["agents", "state_action_value"].shape))
    (2, 3, 1)
    (2, 8, 1)
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from safe_torchrl.encoders import SwarmEncoder, _mlp
from safe_torchrl.envs.frames import to_frame
from safe_torchrl.safety._validation import _check_positive

__all__ = ["SwarmCritic"]


def _head(sizes: Sequence[int]) -> nn.Sequential:
    """An MLP with ReLU between its layers and a linear last layer."""
    return nn.Sequential(*list(_mlp(sizes))[:-1])


class SwarmCritic(TensorDictModuleBase):
    """Per-drone Q-values from a size-agnostic encoding and (centralised) attention over teammates.

    Args:
        encoder: the critic's own :class:`SwarmEncoder`.
        u_max: the action scale.
        centralized: attend over the teammates' embeddings and actions (MADDPG), or not (IDDPG).
        hidden: the value head ψ's hidden layers.
        attention_size: h, the width of the query, keys and values.
        action_key, out_key: the executed action read and the value written; the state keys are
            the encoder's.
    """

    def __init__(self, encoder: SwarmEncoder, u_max: float, centralized: bool = True,
                 hidden: Sequence[int] = (256, 128), attention_size: int = 64,
                 action_key: NestedKey = ("agents", "action"),
                 out_key: NestedKey = ("agents", "state_action_value")) -> None:
        super().__init__()
        _check_positive("SwarmCritic", "u_max", u_max)
        self.encoder, self.u_max, self.centralized = encoder, float(u_max), bool(centralized)
        d, e = encoder.dim, encoder.embedding_size
        own = e + d
        if self.centralized:
            self.query = nn.Linear(own, attention_size)
            self.embedding_kv = nn.Linear(e, 2 * attention_size)  # K_e, V_e (and the biases)
            self.relative_kv = nn.Linear(2 * d + 1, 2 * attention_size, bias=False)  # K_r, V_r
            own += attention_size
        self.psi = _head([own, *hidden, 1])
        self.in_keys = [*encoder.in_keys, action_key]
        self.out_keys = [out_key]

    @classmethod
    def from_scenario(cls, scenario, centralized: bool = True, hidden: Sequence[int] = (256, 128),
                      **encoder_kwargs) -> "SwarmCritic":
        """The critic for a :class:`~safe_torchrl.envs.DroneScenario` (its encoder from
        :meth:`SwarmEncoder.from_scenario` with ``encoder_kwargs``)."""
        return cls(SwarmEncoder.from_scenario(scenario, **encoder_kwargs), scenario.u_max, centralized, hidden)

    def values(self, position, velocity, target, obstacle_position, obstacle_radius, *rest) -> torch.Tensor:
        """Q [*B, N, 1] for plain tensors (the encoder's inputs, then the action [*B, N, d])."""
        *route, action = rest
        emb, frame, offset = self.encoder.embed_with_geometry(position, velocity, target, obstacle_position,
                                                              obstacle_radius, *route)
        frame, action = frame.to(emb.dtype), action.to(emb.dtype)
        own = torch.cat([emb, to_frame(frame, action) / self.u_max], -1)
        if not self.centralized:
            return self.psi(own)
        n, L = position.shape[-2], self.encoder.length_scale
        offset = offset.to(emb.dtype)  # [*B, i, j, d]: p_j − p_i
        relative = torch.cat([
            to_frame(frame, action.unsqueeze(-3).expand(*offset.shape)) / self.u_max,
            to_frame(frame, offset) / L,
            offset.norm(dim=-1, keepdim=True) / L,
        ], -1)  # [*B, i, j, 2d + 1]
        kv = self.embedding_kv(emb).unsqueeze(-3) + self.relative_kv(relative)  # [*B, i, j, 2h]
        key, value = kv.chunk(2, dim=-1)
        logits = (key @ self.query(own).unsqueeze(-1)).squeeze(-1) / math.sqrt(self.query.out_features)
        itself = torch.eye(n, dtype=torch.bool, device=position.device)
        weights = torch.softmax(logits.masked_fill(itself, float("-inf")), dim=-1) if n > 1 else logits * 0
        context = (weights.unsqueeze(-1) * torch.relu(value)).sum(-2)
        return self.psi(torch.cat([own, context], -1))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.values(*(tensordict.get(k) for k in self.in_keys)))
        return tensordict
