"""HOCBFSafetyTransform: shield any policy's actions on their way into a TorchRL env."""

from __future__ import annotations

import dataclasses
from typing import Optional

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from safe_torchrl.safety._validation import _check_positive
from safe_torchrl.safety.keys import DIAGNOSTICS as _DIAGNOSTICS
from safe_torchrl.safety.keys import STATE, UNSET, ShieldKeys, _as_tuple, _resolve_keys, key_view
from safe_torchrl.safety.layer import HOCBFSafetyLayer

__all__ = ["HOCBFSafetyTransform", "diagnostics_specs", "quiet_diagnostics"]

#: The transform's ``*_key`` arguments, each the shorthand of a :class:`ShieldKeys` field.
_TRANSFORM_KEY_ARGS = dict(action="action_key", safe_action="safe_action_key", reward="reward_key")
#: The fields the transform shares with its layer (the layer's spelling, for refusals).
_LAYER_SHARED = (*STATE, "diagnostics")
_LAYER_NAMES = {field: f"the layer's {field}_key" for field in STATE}


def _refuse_in_env(transform, owner: str) -> None:
    """set_keys after the transform joined an env: its specs (and its parent's caches) are built on the old keys."""
    if getattr(transform, "container", None) is not None:
        raise RuntimeError(
            f"{owner}.set_keys: the transform is already part of an env, whose specs were built with its keys "
            f"(and may be cached by envs wrapping it); set the keys before appending it, or build a new transform "
            f"with keys=... and append that one")


def diagnostics_specs(keys, shape, dtype, device) -> dict:
    """Specs of the diagnostics under ``keys`` (one per :data:`DIAGNOSTICS` name), [*shape]."""
    specs = {}
    for key, name in zip(keys, _DIAGNOSTICS):
        if name == "qp_ok":
            specs[key] = Categorical(2, shape=shape, dtype=torch.bool, device=device)
        elif name == "active_rows":
            specs[key] = Unbounded(shape, dtype=torch.long, device=device)
        else:
            specs[key] = Unbounded(shape, dtype=dtype, device=device)
    return specs


def quiet_diagnostics(keys, shape, dtype, device) -> dict:
    """Diagnostics of a shield that has not acted (after a reset): zeros, and ``qp_ok`` True."""
    quiet = {key: spec.zero() for key, spec in diagnostics_specs(keys, shape, dtype, device).items()}
    quiet[keys[_DIAGNOSTICS.index("qp_ok")]] = torch.ones(shape, dtype=torch.bool, device=device)
    return quiet


class HOCBFSafetyTransform(Transform):
    """Replaces the policy's action by its HOCBF-safe projection before the env steps.

    The policy's own action stays under ``action_key`` in the collected data (so on-policy
    losses such as PPO's see the log-probability of what the policy actually sampled); the
    executed action is written to ``("next", *safe_action_key)`` together with the shield's
    diagnostics (``slack``, ``intervention``, ``active_rows``, ``qp_ok`` under
    ``("next", *diagnostics_key)``), and declared in the observation spec. The safety math is a
    :class:`HOCBFSafetyLayer`; every key is configurable, so any env that exposes positions,
    velocities and obstacles (under whatever names) can be shielded.

    Intervention penalty (opt-in): a policy behind the shield never sees that an action was
    changed, so nothing tells it where the safe set is. With ``intervention_penalty`` λ > 0 every
    step's reward of each drone i, at ``("next", *reward_key)``, becomes

        r_i ← r_i − λ · ‖u_safe,i − u_i‖² / u_max²

    with u_i the policy's action (as given, under ``action_key``), u_safe,i the executed one and
    u_max the layer's box bound, so the term is dimensionless. It is the layer's ``intervention``
    diagnostic squared (‖u_safe − u‖, reported as before; the term itself is not reported
    separately): ``term = λ · intervention² / u_max²``, subtracted. The reward's change is thus
    ≤ 0: exactly 0 where the executed action is the policy's (neither the escape nor the QP
    changed it), < 0 wherever the shield changed it (down to the reward's rounding: a change of
    the solver's round-off may vanish in it). Both QP stages keep the box ±u_max per axis as hard
    rows, so for a policy action inside the box (the env's action spec; e.g. a TanhNormal in
    ±u_max) each coordinate differs by at most 2·u_max and the term is at most 4d·λ per drone and
    step (8λ in 2-D, 12λ in 3-D: the box's squared diagonal over u_max²; up to the QP's tolerance
    where ``qp_ok`` is False). An action outside the box also pays for its distance to the box
    (the layer clips it into the box before projecting it), without bound.
    The reward spec (shape, dtype) is unchanged; the reward must have the diagnostics' shape
    [*B, N, 1] or [*B, N]. The term acts in the env's step only (not in :meth:`forward`, the
    offline use, nor at a reset, which has no reward). λ = 0, the default, changes nothing,
    bit for bit. An evaluation meant to report the env's task reward wants λ = 0.

    Keys: a :class:`~safe_torchrl.safety.ShieldKeys`, ``transform.tensor_keys``, of which the
    transform uses ``action``, ``safe_action``, ``reward`` (its own) and the state keys and
    ``diagnostics``, which it shares with its layer: they are taken from the layer, or, given in
    ``keys`` or to :meth:`set_keys`, set on the layer too, so that ``transform.layer.tensor_keys``
    always agrees with the transform on them. (The layer's ``nominal_action``/``action`` are not
    used: the transform reads the policy's action under its own ``action``.)

    Args:
        layer: the projection (build one with :meth:`HOCBFSafetyLayer.from_scenario` or by hand);
            its ``action_key`` is replaced by this transform's ``action_key``.
        action_key: the action the policy writes and the env reads (``keys.action``).
        safe_action_key: where the executed (safe) action is reported (``keys.safe_action``).
        intervention_penalty: λ ≥ 0 of the intervention penalty above (0: none, the default).
        reward_key: the per-drone reward the penalty is subtracted from, read only when λ > 0
            (``keys.reward``).
        keys: a :class:`~safe_torchrl.safety.ShieldKeys` (default: ``ShieldKeys()`` for the
            transform's own keys, the layer's for the shared ones); its state and diagnostics keys
            are set on ``layer`` too. The ``*_key`` arguments given replace their fields of it.

    Raises:
        TypeError: ``layer`` is not an :class:`HOCBFSafetyLayer`, ``keys`` not a ``ShieldKeys``.
        ValueError: a key that is not a str or a tuple of str, or a ``safe_action_key`` equal to
            ``action_key`` or to one of the layer's state or diagnostics keys (it would overwrite
            them), or (λ > 0) to ``reward_key``; an ``intervention_penalty`` that is not a finite
            number ≥ 0 (NaN, inf, negative, a bool). Every other option is the layer's, validated
            when it is built. At the first step with λ > 0: a reward of another shape.
        KeyError: at the first step with λ > 0, no reward under ``("next", *reward_key)``.

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> from safe_torchrl.envs import DroneScenario, MultiDroneEnv
        >>> from safe_torchrl.safety import HOCBFSafetyTransform
        >>> sc = DroneScenario()
        >>> env = MultiDroneEnv(sc, num_envs=16, seed=0)
        >>> env = env.append_transform(HOCBFSafetyTransform.from_scenario(sc))
        >>> rollout = env.rollout(50)  # random actions, shielded
        >>> bool(rollout["next", "agents", "info", "collision_obstacle"].any())
        False
        >>> rollout["next", "agents", "shield", "slack"].shape
        torch.Size([16, 50, 3, 1])

        The intervention penalty (λ = 1): the same scenes and actions, rewards lower by exactly
        λ·intervention²/u_max² (0 where the shield did not act):

        >>> def shielded_rollout(penalty):
        ...     env = MultiDroneEnv(sc, num_envs=8, seed=0)
        ...     env = env.append_transform(HOCBFSafetyTransform.from_scenario(sc, intervention_penalty=penalty))
        ...     _ = torch.manual_seed(0)  # the same random actions
        ...     return env.rollout(30)
        >>> plain, taught = shielded_rollout(0.0), shielded_rollout(1.0)
        >>> term = (1.0 / sc.u_max**2) * plain["next", "agents", "shield", "intervention"].square()
        >>> reward = ("next", "agents", "reward")
        >>> torch.equal(taught[reward], plain[reward] - term), bool((term > 0).any())
        (True, True)
    """

    def __init__(
        self,
        layer: HOCBFSafetyLayer,
        action_key: NestedKey = UNSET,
        safe_action_key: NestedKey = UNSET,
        intervention_penalty: float = 0.0,
        reward_key: NestedKey = UNSET,
        *,
        keys: Optional[ShieldKeys] = None,
    ) -> None:
        owner = type(self).__name__
        if not isinstance(layer, HOCBFSafetyLayer):
            raise TypeError(f"{owner}: layer must be an HOCBFSafetyLayer (e.g. HOCBFSafetyLayer.from_scenario(sc)), "
                            f"got {type(layer).__name__}")
        if keys is None:  # the transform's own keys take their defaults, the shared ones are the layer's
            keys = ShieldKeys(**{field: getattr(layer.tensor_keys, field) for field in _LAYER_SHARED})
        keys = _resolve_keys(owner, keys, dict(action=action_key, safe_action=safe_action_key, reward=reward_key),
                             _TRANSFORM_KEY_ARGS)
        _check_positive(owner, "intervention_penalty", intervention_penalty, strict=False)
        keys._check_safe_action(owner, penalty=intervention_penalty > 0, names={**_TRANSFORM_KEY_ARGS, **_LAYER_NAMES})
        super().__init__(in_keys=[], out_keys=[])
        self.layer = layer
        #: λ of the intervention penalty (0: the reward passes untouched)
        self.intervention_penalty = float(intervention_penalty)
        self._adopt(keys)

    @classmethod
    def from_scenario(cls, scenario, action_key: NestedKey = UNSET, safe_action_key: NestedKey = UNSET,
                      intervention_penalty: float = 0.0, reward_key: NestedKey = UNSET, *,
                      keys: Optional[ShieldKeys] = None, **layer_kwargs) -> "HOCBFSafetyTransform":
        """Shield for a :class:`DroneScenario`; ``layer_kwargs`` go to :class:`HOCBFSafetyLayer`, the
        intervention penalty and its ``reward_key`` to the transform.

        ``keys`` go to both (the layer's ``*_key`` arguments among ``layer_kwargs`` replace its
        fields for the state and diagnostics); the layer projects the transform's ``action_key``.
        """
        layer_kwargs.setdefault("differentiable", False)  # in the env, nothing backpropagates
        owner = cls.__name__
        own = _resolve_keys(owner, keys, dict(action=action_key, safe_action=safe_action_key, reward=reward_key),
                            _TRANSFORM_KEY_ARGS)
        layer_kwargs["action_key"] = own.action  # (a named argument here: never among layer_kwargs)
        layer = HOCBFSafetyLayer.from_scenario(scenario, keys=keys, **layer_kwargs)
        shared = {field: getattr(layer.tensor_keys, field) for field in _LAYER_SHARED}
        return cls(layer, intervention_penalty=intervention_penalty, keys=dataclasses.replace(own, **shared))

    # ------------------------------------------------------------------ keys
    #: the :class:`ShieldKeys` fields the transform reads or writes (what :meth:`set_keys` accepts)
    _ACCEPTED_KEYS = ("action", "safe_action", *STATE, "diagnostics", "reward")

    @property
    def tensor_keys(self) -> ShieldKeys:
        """The transform's keys (frozen; change them with :meth:`set_keys`)."""
        return self._keys

    def set_keys(self, **kwargs) -> "HOCBFSafetyTransform":
        """Renames some of the transform's keys, forwards the shared ones to its layer; returns the transform.

        Call it before the transform joins an env: the env's specs are built from the keys.

        Args:
            **kwargs: :class:`ShieldKeys` fields the transform uses (``action``, ``safe_action``,
                ``position``, ``velocity``, ``obstacle_position``, ``obstacle_radius``,
                ``diagnostics``, ``reward``), each a key, or None to restore its default. The state
                keys and ``diagnostics`` are set on the layer too.

        Raises:
            ValueError: a name the transform does not use (listing the accepted ones), a value that
                is not a key, or a ``safe_action`` that would overwrite another key (see the class);
                the transform and its layer are left unchanged.
            RuntimeError: the transform is already part of an env (append it after set_keys).

        Examples:
            >>> from safe_torchrl.envs import DroneScenario
            >>> from safe_torchrl.safety import HOCBFSafetyTransform
            >>> t = HOCBFSafetyTransform.from_scenario(DroneScenario())
            >>> t = t.set_keys(safe_action=("agents", "executed"), position=("agents", "pos"))
            >>> t.tensor_keys.safe_action, t.layer.tensor_keys.position, t.in_keys_inv[1]
            (('agents', 'executed'), ('agents', 'pos'), ('agents', 'pos'))
        """
        owner = type(self).__name__
        _refuse_in_env(self, owner)
        keys = self._keys._set(owner, self._ACCEPTED_KEYS, kwargs)
        keys._check_safe_action(owner, penalty=self.intervention_penalty > 0)
        self._adopt(keys)
        return self

    def _adopt(self, keys: ShieldKeys) -> None:
        """Takes ``keys`` (checked), sets the shared ones on the layer and rebuilds what derives from them."""
        shared = {field: getattr(keys, field) for field in _LAYER_SHARED}
        if any(getattr(self.layer.tensor_keys, f) != k for f, k in shared.items()):
            self.layer.set_keys(**shared)
        self._keys = keys
        self.in_keys_inv = [keys.action, *keys.state, *self.layer.barrier_keys]
        self.out_keys_inv = [keys.action]
        self._diag_keys = keys.diagnostic_keys()
        self._intervention_key = self._diag_keys[_DIAGNOSTICS.index("intervention")]

    # Read-only views of :attr:`tensor_keys` under the constructor's names (one source of truth).
    action_key, safe_action_key, reward_key = key_view("action"), key_view("safe_action"), key_view("reward")
    diagnostics_key = key_view("diagnostics", as_tuple=True)

    # ------------------------------------------------------------------ data path
    # What the transform writes around the projection (a subclass that reads its scene elsewhere, such as
    # VmasShield, reuses them): the executed action and the diagnostics on the inverse path, the same carried
    # into "next", a zero action and a quiet shield at reset, and their specs.
    def _write_outputs(self, tensordict: TensorDictBase, out: dict) -> TensorDictBase:
        safe = out.pop("action")
        tensordict.set(self.action_key, safe)  # a shallow copy: the caller keeps its own action
        tensordict.set(self.safe_action_key, safe)
        for key, name in zip(self._diag_keys, _DIAGNOSTICS):
            tensordict.set(key, out[name])
        return tensordict

    def _carry_outputs(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in (self.safe_action_key, *self._diag_keys):
            next_tensordict.set(key, tensordict.get(key))
        return next_tensordict

    def _quiet_outputs(self, tensordict_reset: TensorDictBase, action_shape, dtype, device) -> TensorDictBase:
        # Nothing was executed yet: report a zero action and a quiet shield.
        tensordict_reset.set(self.safe_action_key, torch.zeros(action_shape, dtype=dtype, device=device))
        for key, value in quiet_diagnostics(self._diag_keys, (*action_shape[:-1], 1), dtype, device).items():
            tensordict_reset.set(key, value)
        return tensordict_reset

    def _output_specs(self, observation_spec: Composite, action_shape, dtype, device) -> Composite:
        observation_spec[self.safe_action_key] = Unbounded(action_shape, device=device, dtype=dtype)
        for key, spec in diagnostics_specs(self._diag_keys, (*action_shape[:-1], 1), dtype, device).items():
            observation_spec[key] = spec
        return observation_spec

    def _shield(self, tensordict: TensorDictBase) -> dict:
        missing = [k for k in [self.action_key, *self._keys.state] if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"HOCBFSafetyTransform needs the keys {missing}, missing from the tensordict")
        return self.layer.project(tensordict.get(self.action_key), *(tensordict.get(k) for k in self._keys.state),
                                  barrier_geometry=self.layer.barrier_geometry(tensordict))

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._write_outputs(tensordict, self._shield(tensordict))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._carry_outputs(tensordict, next_tensordict)
        if self.intervention_penalty > 0:
            self._penalise(next_tensordict)
        return next_tensordict

    def _penalise(self, next_tensordict: TensorDictBase) -> None:
        """r ← r − λ·intervention²/u_max² at ``reward_key`` (the class docstring's intervention penalty)."""
        owner = type(self).__name__
        reward = next_tensordict.get(self.reward_key, None)
        if reward is None:
            raise KeyError(f"{owner}: intervention_penalty={self.intervention_penalty} needs the env's reward at "
                           f"{('next', *_as_tuple(self.reward_key))!r}, which the env's step did not write; set "
                           f"reward_key to the env's per-drone reward key")
        intervention = next_tensordict.get(self._intervention_key)
        term = (self.intervention_penalty / self.layer.row_kwargs["u_max"] ** 2) * intervention.square()
        if reward.shape != term.shape:
            if reward.shape != term.shape[:-1]:
                raise ValueError(f"{owner}: intervention_penalty needs a per-drone reward at "
                                 f"{('next', *_as_tuple(self.reward_key))!r} of shape {tuple(term.shape)} or "
                                 f"{tuple(term.shape[:-1])}, got {tuple(reward.shape)}")
            term = term.squeeze(-1)
        next_tensordict.set(self.reward_key, reward - term.to(reward.dtype))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        position = tensordict_reset.get(self._keys.position)
        return self._quiet_outputs(tensordict_reset, position.shape, position.dtype, position.device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use (e.g. on replay data): write the safe action and diagnostics in place."""
        out = self._shield(tensordict)
        tensordict.set(self.safe_action_key, out.pop("action"))
        for key, name in zip(self._diag_keys, _DIAGNOSTICS):
            tensordict.set(key, out[name])
        return tensordict

    # ------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        position = observation_spec[self._keys.position]
        return self._output_specs(observation_spec, position.shape, position.dtype, position.device)

    def __repr__(self) -> str:
        penalty = f", intervention_penalty={self.intervention_penalty}" if self.intervention_penalty > 0 else ""
        return f"{type(self).__name__}(action_key={self.action_key}, backend={self.layer.backend!r}{penalty})"
