"""Checkpoints as data: atomic writes, loads that run no code from the file, the full random state.

A checkpoint is a ``torch.save`` zip archive of plain containers (dicts, lists, tuples, numbers,
strings), tensors and TorchRL/tensordict state dicts of those. :func:`load` reads it with
``torch.load(weights_only=True)``, PyTorch's restricted unpickler, which builds only those types
and calls no function the file names; so loading a file from someone else cannot run their code.
Before that it lists the globals the file's pickle refers to (without unpickling it) and refuses,
naming the file and the types, anything outside that set. The one exception is the numpy array
of Python's Mersenne-Twister state that checkpoints written before this format hold: numpy's
array reconstructor is allowed for those and nothing else (it rebuilds an array from its bytes).

:func:`atomic_save` applies the same check to what it writes, so a checkpoint that could not be
loaded safely is never written.

Example:
    >>> import tempfile, os, torch
    >>> path = os.path.join(tempfile.mkdtemp(), "ckpt.pt")
    >>> _ = atomic_save({"actor": {"w": torch.zeros(2)}, "config": {"seed": 0}, "state": {"frames": 0}}, path)
    >>> sorted(load(path))
    ['actor', 'config', 'state']
    >>> _ = open(path, "wb").write(b"not a checkpoint")
    >>> load(path)
    Traceback (most recent call last):
    ...
    safe_torchrl.checkpoint.CheckpointError: ...ckpt.pt is not a torch checkpoint: ... starts with b'not a ch'
"""

from __future__ import annotations

import contextlib
import importlib
import os
import random
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Dict, Iterable, Optional

import numpy as np
import torch

__all__ = ["CheckpointError", "atomic_save", "load", "rng_state", "set_rng_state", "export_policy", "POLICY_KEYS",
           "RESUME_KEYS"]

#: What a policy file holds (what ``load_policy`` and ``recipes/evaluate.py`` need).
POLICY_KEYS = ("actor", "config", "state")
#: What a training checkpoint holds on top (what ``resume=true`` needs).
RESUME_KEYS = POLICY_KEYS + ("loss", "opt_actor", "opt_critic", "noise", "buffer", "rng")


class CheckpointError(ValueError):
    """A file that is not a loadable safe_torchrl checkpoint; the message names it and what is wrong."""


def _legacy_numpy_globals() -> Dict[str, Any]:
    """The globals numpy's ndarray pickles through, by the name a pickle gives them (for the old
    numpy random state only)."""
    module = "numpy._core.multiarray" if int(np.__version__.split(".")[0]) >= 2 else "numpy.core.multiarray"
    reconstruct = importlib.import_module(module)._reconstruct
    return {f"{module}._reconstruct": reconstruct, "numpy.ndarray": np.ndarray, "numpy.dtype": np.dtype}


def _unsafe_globals(path: Path) -> list:
    """Globals the file's pickle names that ``weights_only`` would refuse (read, never executed)."""
    return list(torch.serialization.get_unsafe_globals_in_checkpoint(str(path)))


def _check_container(path: Path) -> None:
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"{path} is empty (0 bytes): not a checkpoint (an interrupted copy?)")
    with open(path, "rb") as f:
        head = f.read(8)
    if head[:4] != b"PK\x03\x04":
        raise CheckpointError(f"{path} is not a torch checkpoint: a torch.save file is a zip archive, this one "
                              f"starts with {head!r}")
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise CheckpointError(f"{path} is truncated or corrupt ({size} bytes; the zip archive cannot be read: "
                              f"{err})") from None
    if not any(n.endswith("/data.pkl") for n in names):
        raise CheckpointError(f"{path} is a zip archive but not a torch checkpoint (no data.pkl among "
                              f"{len(names)} entries)")


def load(path: str | os.PathLike, required: Optional[Iterable[str]] = POLICY_KEYS, *, mmap: bool = False
         ) -> Dict[str, Any]:
    """The checkpoint at ``path``, loaded as data (see the module docstring).

    ``required``: keys the checkpoint must have (default :data:`POLICY_KEYS`; None: any dict).
    ``mmap``: map tensor storages instead of reading them (a cheap check of a large file).

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: an empty, truncated, corrupt or foreign file, one whose pickle names a type
            a checkpoint does not hold (named in the message; nothing in it is run), or one without
            the ``required`` keys.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    _check_container(path)
    try:
        unsafe = _unsafe_globals(path)
    except Exception as err:  # the scanner's own failure: the pickle cannot even be read
        raise CheckpointError(f"{path} is corrupt: its pickle cannot be read ({type(err).__name__}: {err})") from None
    legacy = _legacy_numpy_globals()
    refused = sorted(set(unsafe) - set(legacy))
    if refused:
        raise CheckpointError(f"{path} refers to {', '.join(refused)}, which a safe_torchrl checkpoint never holds; "
                              "it was not loaded (loading would run code named in the file). If you trust its "
                              "author, inspect it with torch.load(path, weights_only=False) yourself")
    # (the uint32 dtype class is built, not named, by the old state's array: allowed with it)
    allowed = [legacy[name] for name in unsafe] + ([type(np.dtype(np.uint32))] if unsafe else [])
    try:
        with torch.serialization.safe_globals(list(allowed)):
            obj = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as err:
        raise CheckpointError(f"{path} is truncated or corrupt ({type(err).__name__}: {str(err).splitlines()[0]})"
                              ) from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path} holds a {type(obj).__name__}, not a safe_torchrl checkpoint (a dict with "
                              f"{', '.join(required or ('keys',))})")
    missing = [k for k in (required or ()) if k not in obj]
    if missing:
        raise CheckpointError(f"{path} is not a safe_torchrl checkpoint of this kind: it lacks {missing} "
                              f"(it has {sorted(map(str, obj))})")
    return obj


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temporary file beside ``path``, check, fsync, then rename over it.

    A crash or a signal at any point leaves either the previous checkpoint or the new one,
    never a truncated file; an ``obj`` holding a type :func:`load` would refuse raises a
    TypeError and leaves the previous file in place.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        unsafe = _unsafe_globals(Path(tmp))
        if unsafe:
            raise TypeError(f"refusing to write {path}: it would hold {', '.join(unsafe)}, which a checkpoint "
                            "loaded as data cannot (convert it to tensors and plain containers)")
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    return path


def rng_state() -> Dict[str, Any]:
    """Global random states of torch, numpy and Python, as tensors and plain containers."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(gauss)),
            "python": random.getstate()}


def set_rng_state(state: Dict[str, Any]) -> None:
    """Restore :func:`rng_state` (also from checkpoints that hold numpy's own array)."""
    torch.set_rng_state(state["torch"])
    kind, keys, *rest = state["numpy"]
    keys = keys.numpy() if isinstance(keys, torch.Tensor) else np.asarray(keys)
    np.random.set_state((kind, keys.astype(np.uint32), *rest))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def export_policy(checkpoint: Dict[str, Any], path: str | os.PathLike) -> Path:
    """Write the small part of a training checkpoint a policy needs (actor weights, config,
    counters): kilobytes instead of the replay buffer's hundreds of megabytes."""
    small = {k: checkpoint[k] for k in POLICY_KEYS}
    return atomic_save(small, path)
