"""Target hold: a smooth stabilising law takes over the nominal action at the drone's target.

A learned actor trained only to get home is indifferent to how it stays there: the 3-D policy
holds its position with bang-bang thrust, ±u_max from step to step on every axis, which costs
effort and would shake a real airframe (``action_rate_at_target`` of
:func:`~safe_torchrl.evaluation.efficiency_metrics`). Near the target this module blends the
nominal action into the proportional-derivative law of the double integrator

    u_hold = clip(−k_p·(p − p*) − k_d·v, ±u_max),    k_p = ω², k_d = 2ω,  ω = ``omega_dt``/dt,

with weight w = clamp((r_out − ‖p − p*‖)/(r_out − r_in), 0, 1), r = ``radii``·ζ (ζ the target
tolerance): u ← (1 − w)·u + w·u_hold. Under the zero-order-hold step with ω·dt = 0.5 the closed
loop's poles are real, 0.18 and 0.70, so the drone settles on its target without overshoot and
its action changes ever less. w is continuous in the state, so the critic and the actor's
gradient (scaled by 1 − w) see one smooth policy. It acts on the nominal action, before the
shield, so the guarantee is untouched.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["TargetHold"]


class TargetHold(TensorDictModuleBase):
    """Blend the nominal action into a PD hold within ``radii`` target tolerances of the target.

    Args:
        u_max: the box bound per axis. dt: the control period, s. tolerance: ζ, km.
        radii: (r_in, r_out) in units of ζ, 0 ≤ r_in < r_out: the hold alone within r_in·ζ, the
            nominal alone beyond r_out·ζ, linear between.
        omega_dt: ω·dt of the hold law (0 < ω·dt ≤ 1; 0.5: poles 0.18 and 0.70).
        in_keys: nominal action, position, velocity, target. out_key: the held nominal action.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> hold = TargetHold(u_max=0.02, dt=0.5, tolerance=0.01)
        >>> td = TensorDict({("agents", "nominal_action"): torch.tensor([[0.02, -0.02], [0.02, -0.02]]),
        ...                  ("agents", "position"): torch.tensor([[0.005, 0.0], [1.0, 0.0]]),
        ...                  ("agents", "velocity"): torch.zeros(2, 2), ("agents", "target"): torch.zeros(2, 2)}, [2])
        >>> hold(td)["agents", "nominal_action"]  # at its target: the hold law; far from it: untouched
        tensor([[-0.0050,  0.0000],
                [ 0.0200, -0.0200]])
    """

    def __init__(self, u_max: float, dt: float, tolerance: float, radii: Tuple[float, float] = (1.0, 2.0),
                 omega_dt: float = 0.5,
                 in_keys: Sequence[NestedKey] = (("agents", "nominal_action"), ("agents", "position"),
                                                 ("agents", "velocity"), ("agents", "target")),
                 out_key: NestedKey = ("agents", "nominal_action")) -> None:
        super().__init__()
        low, high = (float(r) for r in radii)
        if not (0.0 <= low < high):
            raise ValueError(f"radii must be (r_in, r_out) target tolerances with 0 <= r_in < r_out, "
                             f"got {tuple(radii)}")
        if not (0.0 < float(omega_dt) <= 1.0):
            raise ValueError(f"omega_dt must be in (0, 1], got {omega_dt!r}")
        if len(in_keys) != 4:
            raise ValueError(f"in_keys must be nominal action, position, velocity, target; got {in_keys}")
        omega = float(omega_dt) / float(dt)
        self.u_max, self.k_p, self.k_d = float(u_max), omega * omega, 2.0 * omega
        self.radii, self.r_in, self.r_out = (low, high), low * float(tolerance), high * float(tolerance)
        self.in_keys, self.out_keys = list(in_keys), [out_key]

    @classmethod
    def from_scenario(cls, scenario, **kwargs) -> "TargetHold":
        return cls(scenario.u_max, scenario.dt, scenario.target_tolerance, **kwargs)

    def weight(self, offset: torch.Tensor) -> torch.Tensor:
        """w [..., N, 1] from p − p* [..., N, d]."""
        distance = offset.norm(dim=-1, keepdim=True)
        return ((self.r_out - distance) / (self.r_out - self.r_in)).clamp(0.0, 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        nominal, position, velocity, target = (tensordict.get(k) for k in self.in_keys)
        offset = (position - target).to(nominal.dtype)
        held = (-self.k_p * offset - self.k_d * velocity.to(nominal.dtype)).clamp(-self.u_max, self.u_max)
        tensordict.set(self.out_keys[0], nominal + self.weight(offset) * (held - nominal))
        return tensordict

    def extra_repr(self) -> str:
        return f"radii={self.radii}, k_p={self.k_p:g}, k_d={self.k_d:g}"
