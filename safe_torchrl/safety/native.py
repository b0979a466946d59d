"""The exact QP backend's native CPU kernel (``qp_native.c``): build, load, call.

The kernel is plain C99 with no dependency beyond libm and POSIX threads (a large batch is split
over ``torch.get_num_threads()`` threads). On first use it is compiled with the
system C compiler (``$CC``, else ``cc``; ~0.3 s) into a per-user cache
(``$SAFE_TORCHRL_CACHE``, else ``~/.cache/safe_torchrl``), keyed by a hash of the source and
the platform, written atomically so that parallel workers never see a partial file, and loaded
with :mod:`ctypes`. Where no compiler is found the exact backend uses its torch implementation
(same method, same certificate, slower on CPU): :func:`status` says which one is in use.

Set ``SAFE_TORCHRL_NATIVE=0`` to disable the kernel, or use :func:`disabled` in code (the
tests run both implementations on the same problems with it).

Example:
    >>> from safe_torchrl.safety import native
    >>> isinstance(native.available(), bool) and isinstance(native.status(), str)
    True
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Optional

import torch

__all__ = ["available", "status", "disabled", "forward", "backward", "MAX_ROWS"]

#: The kernel keeps an element's rows in stack scratch (~50 bytes a row); QPs with more rows than
#: this go to the torch implementation.
MAX_ROWS = 4096

_SOURCE = Path(__file__).with_name("qp_native.c")
_lock = threading.Lock()
_lib: Optional[ctypes.CDLL] = None
_reason: Optional[str] = None  # why the kernel is not in use (None: not tried yet, or loaded)
_tried = False
_disabled_depth = 0

_p = ctypes.c_void_p
_i64, _int = ctypes.c_int64, ctypes.c_int


def _cache_dir() -> Path:
    env = os.environ.get("SAFE_TORCHRL_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "safe_torchrl"


def _build() -> ctypes.CDLL:
    src = _SOURCE.read_bytes()
    tag = hashlib.sha256(src + platform.machine().encode() + sys.platform.encode()).hexdigest()[:16]
    name = f"qp_native-{tag}.so"
    for base in (_cache_dir(), Path(tempfile.gettempdir()) / f"safe_torchrl-{os.getuid()}"):
        so = base / name
        if so.exists():
            return ctypes.CDLL(str(so))
        try:
            base.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(base, os.W_OK):
            break
    else:
        raise RuntimeError("no writable cache directory for the compiled kernel")
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not cc:
        raise RuntimeError("no C compiler found (set CC)")
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=base)
    os.close(fd)
    try:
        cmd = [cc, "-O2", "-std=c99", "-shared", "-fPIC", "-pthread", "-o", tmp, str(_SOURCE), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            raise RuntimeError(f"compiling {_SOURCE.name} failed: {done.stderr.strip()[:500]}")
        os.replace(tmp, so)  # atomic: concurrent builders each install a complete file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return ctypes.CDLL(str(so))


def _switched_off() -> bool:
    return bool(_disabled_depth) or os.environ.get("SAFE_TORCHRL_NATIVE", "1") == "0"


def _load() -> Optional[ctypes.CDLL]:
    global _lib, _reason, _tried
    if _switched_off():
        return None
    if _tried:
        return _lib
    with _lock:
        if not _tried:
            try:
                lib = _build()
                lib.sqp_forward.restype = _int
                lib.sqp_forward.argtypes = [_i64, _int, _int, _p, _i64, _p, _p, _p, _int, _int,
                                            _p, _p, _p, _p, _p, _p, _p, _p, _int]
                lib.sqp_backward.restype = _int
                lib.sqp_backward.argtypes = [_i64, _int, _int, _p, _i64, _p, _p, _p, _p, _p, _p,
                                             _p, _p, _p, _p, _int]
                _lib = lib
            except Exception as exc:  # no compiler, read-only home, exotic platform: torch path
                _reason = f"{type(exc).__name__}: {exc}"
            _tried = True
    return _lib


def available() -> bool:
    """True when the exact backend's CPU solves go through the compiled kernel."""
    return _load() is not None


def status() -> str:
    """Which implementation the exact backend uses on CPU, and why."""
    if _switched_off():
        return "torch (native kernel disabled)"
    if _load() is not None:
        return "native (compiled qp_native.c)"
    return f"torch (native kernel unavailable: {_reason})"


@contextlib.contextmanager
def disabled():
    """Within this block the exact backend uses its torch implementation on CPU too."""
    global _disabled_depth
    _disabled_depth += 1
    try:
        yield
    finally:
        _disabled_depth -= 1


def _ptr(t: Optional[torch.Tensor]):
    return None if t is None else ctypes.c_void_p(t.data_ptr())


def forward(Q: torch.Tensor, shared: bool, p: torch.Tensor, G: torch.Tensor, h: torch.Tensor,
            max_iter: int, round32: bool):
    """Solve b QPs. Q [n, n] (shared) or [b, n, n]; p [b, n]; G [b, m, n]; h [b, m]; float64.

    Returns (z [b, n], lam [b, m], rows [b, n] (−1: empty slot), lam_s [b, n], res [b],
    found [b] bool, active [b, m] bool). Raises ValueError for NaN/inf inputs or a Q that is not positive definite.
    """
    lib = _load()
    b, n = p.shape
    m = h.shape[1]
    Q, p, G, h = (t.contiguous() for t in (Q, p, G, h))  # the kernel reads raw row-major memory
    f64 = dict(dtype=torch.float64)
    z, lam_s, lam = torch.empty(b, n, **f64), torch.empty(b, n, **f64), torch.empty(b, m, **f64)
    rows = torch.empty(b, n, dtype=torch.int64)
    res, bad = torch.empty(b, **f64), torch.zeros(1, dtype=torch.int64)
    # bool tensors are one byte of 0/1 per element: the kernel writes them directly
    found, active = torch.empty(b, dtype=torch.bool), torch.empty(b, m, dtype=torch.bool)
    rc = lib.sqp_forward(b, n, m, _ptr(Q), 0 if shared else n * n, _ptr(p), _ptr(G), _ptr(h), int(max_iter),
                         int(round32), _ptr(z), _ptr(lam), _ptr(rows), _ptr(lam_s), _ptr(res), _ptr(found),
                         _ptr(active), _ptr(bad), torch.get_num_threads())
    if rc == 1:
        raise ValueError("QP inputs contain NaN or inf (in Q, p, G or h)")
    if rc == 2:
        raise ValueError("Q must be symmetric positive definite (Cholesky factorisation failed)")
    if rc != 0:
        raise RuntimeError(f"qp_native.sqp_forward returned {rc}")
    return z, lam, rows, lam_s, res, found, active


def backward(Q: torch.Tensor, shared: bool, G: torch.Tensor, rows: torch.Tensor, z: torch.Tensor,
             lam_s: torch.Tensor, gz: Optional[torch.Tensor], glam: Optional[torch.Tensor], need):
    """Gradients (gQ [b, n, n], gp [b, n], gG [b, m, n], gh [b, m]; None where not needed)."""
    lib = _load()
    b, m, n = G.shape
    f64 = dict(dtype=torch.float64)
    # the kernel reads raw row-major memory: views (a strided Q, say) are copied first
    Q, G, rows, z, lam_s = (t.contiguous() for t in (Q, G, rows, z, lam_s))
    gz = None if gz is None else gz.to(torch.float64).contiguous()
    glam = None if glam is None else glam.to(torch.float64).contiguous()
    gQ = torch.empty(b, n, n, **f64) if need[0] else None
    gp = torch.empty(b, n, **f64) if need[1] else None
    gG = torch.empty(b, m, n, **f64) if need[2] else None
    gh = torch.empty(b, m, **f64) if need[3] else None
    rc = lib.sqp_backward(b, n, m, _ptr(Q), 0 if shared else n * n, _ptr(G), _ptr(rows), _ptr(z), _ptr(lam_s),
                          _ptr(gz), _ptr(glam), _ptr(gQ), _ptr(gp), _ptr(gG), _ptr(gh), torch.get_num_threads())
    if rc != 0:
        raise RuntimeError(f"qp_native.sqp_backward returned {rc}")
    return gQ, gp, gG, gh
