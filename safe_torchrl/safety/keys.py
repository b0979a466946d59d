"""ShieldKeys: every tensordict key the safety layer, the transform and the VMAS shield read or write.

As in TorchRL's losses (``loss.tensor_keys`` / ``loss.set_keys(...)``), each component holds its keys
as one frozen dataclass, ``component.tensor_keys``, and ``component.set_keys(**kwargs)`` renames
some of them and rebuilds what is derived from them (``in_keys``/``out_keys``, ...). The rules on
keys live here, in one place: every key is a str or a tuple of str (:func:`_check_key`), and the
executed action is reported under a key that overwrites nothing the shield reads or writes
(:meth:`ShieldKeys._check_safe_action`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

from tensordict.utils import NestedKey

from safe_torchrl.safety._validation import _require

__all__ = ["ShieldKeys", "DIAGNOSTICS"]

#: Names of the shield's diagnostics, written under ``ShieldKeys.diagnostics``.
DIAGNOSTICS = ("slack", "intervention", "active_rows", "qp_ok")
#: The fields of the state the shield reads (the layer's, the transform's and VMAS's alike).
STATE = ("position", "velocity", "obstacle_position", "obstacle_radius")


class _Unset:
    """The default of a ``*_key`` shorthand argument: "not given, take it from ``keys``"."""

    def __repr__(self) -> str:
        return "<from keys>"


#: Sentinel for ``*_key`` arguments left out (None cannot be it: it is refused as a key).
UNSET = _Unset()


def _as_tuple(key: NestedKey) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


def _is_key(key) -> bool:
    """Whether ``key`` is a tensordict key: a non-empty str, or a non-empty tuple of them (a nested key)."""
    flat = (key,) if isinstance(key, str) else key
    return isinstance(flat, tuple) and len(flat) > 0 and all(isinstance(k, str) and k for k in flat)


def _check_key(owner: str, name: str, key) -> None:
    """A tensordict key: a non-empty str, or a non-empty tuple of them (a nested key)."""
    _require(_is_key(key), owner, name, "a key (a non-empty str or a tuple of them)", key)


@dataclass(frozen=True)
class ShieldKeys:
    """The tensordict keys of the shield, with their defaults; each a str or a tuple of str.

    One instance describes an env's layout; every component reads the fields it uses and carries
    the others unchanged, so the same instance can be given to the layer and to the transform.

    Attributes:
        nominal_action: the action the :class:`HOCBFSafetyLayer` projects (its ``action_key``),
            [*B, N, d]. Defaults to ``("agents", "nominal_action")``.
        action: what the layer writes (its ``out_action_key``); for the transform and
            :class:`VmasShield`, the policy's action that the env reads (their ``action_key``,
            replaced by the safe one on its way into the env). Defaults to ``("agents", "action")``.
        safe_action: where the transform and ``VmasShield`` report the executed action
            (``safe_action_key``). Defaults to ``("agents", "safe_action")``.
        position, velocity: the drones' state (``position_key``, ``velocity_key``), [*B, N, d].
            Default to ``("agents", "position")`` and ``("agents", "velocity")``.
        obstacle_position, obstacle_radius: the obstacles (``obstacle_position_key`` [*B, M, d],
            ``obstacle_radius_key`` [*B, M]). Default to ``("obstacles", "position")`` and
            ``("obstacles", "radius")``.
        diagnostics: the group the diagnostics (:data:`DIAGNOSTICS`) are written under
            (``diagnostics_key``). Defaults to ``("agents", "shield")``.
        reward: the per-drone reward the transform's intervention penalty is taken from
            (``reward_key``). Defaults to ``("agents", "reward")``.

    Raises:
        ValueError: a field that is not a key (a non-empty str or a tuple of them), naming it.

    Examples:
        >>> from safe_torchrl.safety import ShieldKeys
        >>> keys = ShieldKeys(position=("robots", "pos"))
        >>> keys.position, keys.velocity
        (('robots', 'pos'), ('agents', 'velocity'))
        >>> keys.diagnostic_keys()[0]
        ('agents', 'shield', 'slack')
    """

    nominal_action: NestedKey = ("agents", "nominal_action")
    action: NestedKey = ("agents", "action")
    safe_action: NestedKey = ("agents", "safe_action")
    position: NestedKey = ("agents", "position")
    velocity: NestedKey = ("agents", "velocity")
    obstacle_position: NestedKey = ("obstacles", "position")
    obstacle_radius: NestedKey = ("obstacles", "radius")
    diagnostics: NestedKey = ("agents", "shield")
    reward: NestedKey = ("agents", "reward")

    #: what ``safe_action`` must differ from (besides the diagnostics' entries and, with the
    #: intervention penalty, ``reward``): writing it would overwrite what the shield reads or writes
    _SAFE_ACTION_CLASHES = ("action", *STATE)

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            _check_key(type(self).__name__, field.name, getattr(self, field.name))

    # ------------------------------------------------------------------ derived
    @property
    def state(self) -> list:
        """The state keys, in :meth:`HOCBFSafetyLayer.project`'s order: position, velocity, obstacles."""
        return [getattr(self, name) for name in STATE]

    def diagnostic_keys(self) -> list:
        """The full key of each diagnostic, ``(*diagnostics, name)`` for name in :data:`DIAGNOSTICS`."""
        return [(*_as_tuple(self.diagnostics), name) for name in DIAGNOSTICS]

    # ------------------------------------------------------------------ building and checking
    def _with(self, owner: str, given: Mapping[str, object], names: Mapping[str, str] = {}) -> "ShieldKeys":
        """A copy with the fields in ``given`` replaced, each checked first under ``owner``.

        ``names`` spells a field as its owner's caller wrote it (e.g. ``position`` as
        ``position_key``), so that a refusal names the argument given.
        """
        for field, key in given.items():
            _check_key(owner, names.get(field, field), key)
        return dataclasses.replace(self, **given)

    def _set(self, owner: str, accepted: Sequence[str], kwargs: Mapping[str, object]) -> "ShieldKeys":
        """What ``owner.set_keys(**kwargs)`` gives: names among ``accepted``, None restores a default."""
        unknown = [name for name in kwargs if name not in accepted]
        if unknown:
            raise ValueError(f"{owner}.set_keys: {', '.join(map(repr, unknown))} "
                             f"{'is not an accepted key' if len(unknown) == 1 else 'are not accepted keys'}; "
                             f"the accepted keys are {', '.join(accepted)}")
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        return self._with(owner, {name: defaults[name] if key is None else key for name, key in kwargs.items()})

    def _check_safe_action(self, owner: str, *, penalty: bool = False, names: Mapping[str, str] = {}) -> None:
        """``safe_action`` overwrites nothing the shield reads or writes.

        It must differ from ``action``, the state keys (and the subclass's own, e.g. contacts), every
        diagnostic and, where the intervention penalty is on (``penalty``), ``reward``.
        """
        taken = {names.get(field, field): getattr(self, field) for field in self._SAFE_ACTION_CLASHES}
        taken.update({f"the diagnostics key {key!r}": key for key in self.diagnostic_keys()})
        if penalty:
            taken[names.get("reward", "reward")] = self.reward
        spelled = names.get("safe_action", "safe_action")
        for name, key in taken.items():
            if _as_tuple(self.safe_action) == _as_tuple(key):
                raise ValueError(f"{owner}: {spelled} must differ from {name}, got {self.safe_action!r} for both")


def key_view(field: str, as_tuple: bool = False, doc: str = "") -> property:
    """A read-only property of a component holding its keys in ``self._keys``: ``tensor_keys.<field>`` (a
    :class:`ShieldKeys` field or ``state``), as a tuple with ``as_tuple``. It keeps a constructor's ``*_key``
    names readable as attributes with one source of truth, the dataclass."""
    if as_tuple:
        def get(self):
            return _as_tuple(getattr(self._keys, field))
    else:
        def get(self):
            return getattr(self._keys, field)
    return property(get, doc=doc or f"``tensor_keys.{field}``{', as a tuple' if as_tuple else ''} (read-only).")


def _resolve_keys(owner: str, keys: Optional[ShieldKeys], shorthand: Mapping[str, object], names: Mapping[str, str],
                  cls: type = ShieldKeys) -> ShieldKeys:
    """``keys`` (default: ``cls()``) with the ``*_key`` shorthand arguments given (not :data:`UNSET`) applied.

    ``shorthand`` maps each field to its argument's value and ``names`` each field to the argument's
    name, so that a bad key is refused naming the argument as the caller wrote it.
    """
    if keys is None:
        keys = cls()
    elif not isinstance(keys, ShieldKeys):
        raise TypeError(f"{owner}: keys must be a {cls.__name__}, got {type(keys).__name__}")
    elif not isinstance(keys, cls):  # e.g. plain ShieldKeys for VmasShield: the extra fields take their defaults
        keys = cls(**dataclasses.asdict(keys))
    return keys._with(owner, {f: v for f, v in shorthand.items() if v is not UNSET}, names)
