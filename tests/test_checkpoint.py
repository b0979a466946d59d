"""Checkpoints are data: loading one runs nothing from the file, and every bad file is named."""

import json
import os
import random
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from safe_torchrl.checkpoint import (POLICY_KEYS, CheckpointError, atomic_save, export_policy, load, rng_state,
                                     set_rng_state)
from safe_torchrl.training import load_policy

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "results").rglob("*.pt"))


class _Plant:
    """Unpickling this calls ``open(marker, "w")`` (pickled as io.open): code the file, not the library, chose."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _policy_like(**extra):
    return {"actor": {"w": torch.zeros(3)}, "config": {"seed": 0}, "state": {"frames": 0}, **extra}


@pytest.mark.parametrize("where", ["actor", "config", "nested"])
def test_a_malicious_pickle_is_refused_without_running_it(tmp_path, where):
    marker, path = tmp_path / "marker", tmp_path / "evil.pt"
    ckpt = _policy_like()
    if where == "nested":
        ckpt["state"] = {"frames": [0, {"x": _Plant(marker)}]}
    else:
        ckpt[where] = _Plant(marker)
    torch.save(ckpt, path)
    for loader in (load, load_policy):
        with pytest.raises(CheckpointError) as err:
            loader(path)
        assert str(path) in str(err.value) and "io.open" in str(err.value)
        assert not marker.exists()  # nothing in the file ran
    torch.load(path, weights_only=False)  # (and the plant is real: loading it unsafely does run it)
    assert marker.exists()


def _foreign_files(tmp_path):
    real = tmp_path / "real.pt"
    atomic_save(_policy_like(), real)
    data = real.read_bytes()
    other_zip = tmp_path / "other.zip"
    with zipfile.ZipFile(other_zip, "w") as z:
        z.writestr("readme.txt", "hello")
    tensor = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor)
    files = {
        "empty": (b"", "empty"),
        "truncated": (data[: len(data) // 2], "truncated or corrupt"),
        "one byte short": (data[:-1], "truncated or corrupt"),
        "json": (json.dumps({"actor": 1}).encode(), "not a torch checkpoint"),
        "png": (b"\x89PNG\r\n\x1a\n" + bytes(100), "not a torch checkpoint"),
    }
    for name, (content, _) in files.items():
        (tmp_path / name).write_bytes(content)
    return [(tmp_path / name, why) for name, (_, why) in files.items()] + [
        (other_zip, "not a torch checkpoint"), (tensor, "holds a Tensor")]


def test_every_bad_file_is_refused_naming_the_file_and_what_is_wrong(tmp_path):
    for path, why in _foreign_files(tmp_path):
        with pytest.raises(CheckpointError) as err:
            load(path)
        assert str(path) in str(err.value) and why in str(err.value), (path.name, str(err.value))
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        load(tmp_path / "missing.pt")


def test_a_checkpoint_without_the_keys_its_use_needs_is_refused(tmp_path):
    path = tmp_path / "ippo.pt"
    atomic_save({"policy": {"w": torch.zeros(1)}, "config": {}}, path)
    with pytest.raises(CheckpointError, match=r"lacks \['actor', 'state'\]"):
        load(path)
    assert set(load(path, required=None)) == {"policy", "config"}


def test_atomic_save_refuses_what_load_would_refuse_and_keeps_the_old_file(tmp_path):
    path = tmp_path / "ckpt.pt"
    atomic_save(_policy_like(), path)
    before = path.read_bytes()
    with pytest.raises(TypeError, match="io.open"):
        atomic_save(_policy_like(extra=_Plant(tmp_path / "m")), path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt"]


def test_the_random_state_round_trips_through_a_safe_load(tmp_path):
    torch.manual_seed(3), np.random.seed(4), random.seed(5)
    np.random.normal()  # a cached gaussian in numpy's state
    path = tmp_path / "rng.pt"
    atomic_save({"rng": rng_state()}, path)
    expected = (torch.rand(3), np.random.rand(3), np.random.normal(), random.random())
    torch.manual_seed(0), np.random.seed(0), random.seed(0)
    set_rng_state(load(path, required=["rng"])["rng"])
    got = (torch.rand(3), np.random.rand(3), np.random.normal(), random.random())
    assert torch.equal(got[0], expected[0]) and np.array_equal(got[1], expected[1]) and got[2:] == expected[2:]


def test_a_checkpoint_from_before_the_safe_format_still_loads(tmp_path):
    # training checkpoints used to hold numpy's own state array: that one array type is allowed
    path = tmp_path / "old.pt"
    torch.save({**_policy_like(), "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
                                          "python": random.getstate()}}, path)
    old = load(path)
    set_rng_state(old["rng"])
    assert np.array_equal(np.random.get_state()[1], old["rng"]["numpy"][1])
    # but numpy's reconstructor is no door for anything else in the same file
    torch.save({**_policy_like(), "rng": np.random.get_state(), "x": _Plant(tmp_path / "m")}, path)
    with pytest.raises(CheckpointError, match="io.open"):
        load(path)
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_shipped_policy_loads_as_data(path):
    ckpt = load(path, POLICY_KEYS)
    assert ckpt["actor"] and isinstance(ckpt["config"], dict)


def test_export_policy_keeps_only_what_a_policy_needs(tmp_path):
    full = {**_policy_like(), "buffer": {"big": torch.zeros(1000)}}
    small = load(export_policy(full, tmp_path / "policy.pt"))
    assert set(small) == set(POLICY_KEYS)
    os.remove(tmp_path / "policy.pt")
