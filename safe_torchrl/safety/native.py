"""The package's native CPU kernels: build, verify, load, call.

One library holds the exact QP backend's kernel (``qp_native.c``) and its certifier
(``qp_certify.c``), and the route's shortest way round discs (``safe_torchrl/envs/disc_graph.c``,
:func:`shortest_way`, which gives the torch path's bits; the tests compare the two). The kernels are
plain C99 with no dependency beyond libm and POSIX threads (a large batch is split
over ``torch.get_num_threads()`` threads). On first use they are compiled with the system C
compiler (``$CC``, else ``cc``, ``gcc`` or ``clang``) and loaded with :mod:`ctypes`. Where no
compiler is found, or the cache cannot be used safely, the exact backend uses its torch
implementation (same method, same certificate, slower on CPU): :func:`status` says which one is
in use, which library file, and why the kernel is off when it is.

The cache and its checks:

* **Directory.** ``$SAFE_TORCHRL_CACHE``, else ``~/.cache/safe_torchrl/native``, created with
  mode 0700. It is used only if it is a directory (not a symbolic link) owned by the current
  user with no access for group or others; otherwise it is refused with one ``RuntimeWarning``
  and the library is built in a fresh private directory from :func:`tempfile.mkdtemp` (removed
  at exit). There is no shared, predictable fallback path.
* **Name.** ``qp_native-<tag>.so``, ``tag`` a SHA-256 over the source, the compiler (its path,
  resolved path, the SHA-256 of the resolved file's bytes and its ``--version`` output), the
  flags and the platform: a changed source, flag set or compiler, a wrapper script edited in
  place included, never reuses an old file. (Only the driver's own bytes are hashed, not the
  programs it runs.)
* **Build.** Compiled to a temporary name in the cache directory; the SHA-256 and size of the
  built file go to the sidecar ``qp_native-<tag>.so.sha256``; both are renamed into place
  atomically, under an advisory lock (``.lock``) so that parallel builders do not interleave.
  The lock is polled for at most :data:`LOCK_TIMEOUT` seconds (``$SAFE_TORCHRL_LOCK_TIMEOUT``);
  if another process holds it that long, the library is built in a fresh private temporary
  directory instead, with one ``RuntimeWarning``, so a stuck process cannot hang the first solve.
* **Load.** The file is read and hashed; its size and digest must be the sidecar's, and its
  bytes a complete shared object for this platform (:func:`_well_formed`: on ELF the magic,
  class, byte order, type ET_DYN, and a file that covers its program and section header tables
  and every segment's file bytes; on macOS the Mach-O magic). A missing, truncated (even with a
  record written for the truncated bytes), corrupt or different file is rebuilt, never loaded
  or mapped. On Linux the verified bytes are loaded from a private, sealed in-memory copy
  (``memfd``), so the code in use is exactly the code that was checked, and a later change to
  the cache file (truncation included) cannot reach the process.
* **Answers and gradients.** None of this is taken as proof that the solver is right: the exact
  backend has the KKT certificate of every answer computed by other code — the certifier
  (``qp_certify.c``, built into the same library but sharing no code with the solver) on batches of
  more than 64, its torch twin on smaller ones — and re-solves the elements that fail it in torch.
  The torch twin checks the certifier on the process's whole first batch, then on one block of 64
  every 8 batches, and certifies every batch itself once the two have disagreed. The kernel's
  gradients are checked in torch on the same schedule (the residual of its implicit-gradient solve
  and the closed form of the gradients), and the failures get torch gradients
  (:mod:`safe_torchrl.safety._qp._native`). What stays with the file checks: a library that lies in
  its solver and its certifier alike, from a later batch on and only where no spot check looks,
  and the fact that a loaded library is native code in the process, hence loaded only from a
  private directory.

Set ``SAFE_TORCHRL_NATIVE=0`` to disable the kernel, or use :func:`disabled` in code (the
tests run both implementations on the same problems with it).

Example:
    >>> from safe_torchrl.safety import native
    >>> isinstance(native.available(), bool) and isinstance(native.status(), str)
    True
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import hashlib
import hmac
import os
import platform
import shutil
import stat
import struct
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path
from typing import Optional

import torch

try:
    import fcntl
except ImportError:  # not POSIX: builds are not serialised between processes (still atomic)
    fcntl = None

__all__ = ["available", "route_available", "status", "disabled", "forward", "backward", "certify", "shortest_way",
           "MAX_ROWS"]

#: QPs with more rows than this go to the torch implementation. The kernel keeps the m-row
#: scratch of an element (up to 49 bytes a row) in a heap workspace, so the limit only keeps its
#: ``int`` row indices and that workspace (per thread) small.
MAX_ROWS = 1 << 20

#: Compiler flags; they enter the library's name. -O3 changes no arithmetic against -O2: there is
#: no -ffast-math, and in ISO C mode (-std=c99) GCC does not contract a*b + c into an FMA.
FLAGS = ("-O3", "-std=c99", "-shared", "-fPIC", "-pthread")

#: Seconds a build waits for another process's cache lock (``.lock``) before building in a private
#: temporary directory instead; ``$SAFE_TORCHRL_LOCK_TIMEOUT`` overrides it.
LOCK_TIMEOUT = 60.0

_SOURCE = Path(__file__).with_name("qp_native.c")
#: The certifier (``qp_certify.c``): the KKT check of an answer, sharing no code with the solver. It is built
#: into the same library, and checked against its torch twin on a block of every call (``_qp/_native.py``).
_CERTIFIER = Path(__file__).with_name("qp_certify.c")
#: The route's shortest way round discs (``safe_torchrl/envs/disc_graph.c``), in the same library: one build, one
#: cache entry and one set of file checks for every kernel of the package.
_ROUTE = Path(__file__).resolve().parents[1] / "envs" / "disc_graph.c"
_SOURCES = (_SOURCE, _CERTIFIER, _ROUTE)
_MAX_LIB_BYTES = 64 << 20  # a file larger than this is not our library
_lock = threading.Lock()
_lib: Optional[ctypes.CDLL] = None
_reason: Optional[str] = None  # why the kernel is not in use (None: not tried yet, or loaded)
_where: Optional[str] = None  # which library is in use, for status()
_tried = False
_disabled_depth = 0
_memfds: list = []  # fds of the loaded in-memory copies: open for the process's life (unique names)

_p = ctypes.c_void_p
_i64, _int = ctypes.c_int64, ctypes.c_int


class _Refused(Exception):
    """The cache directory exists but is not private to this user."""


def _private_dir(path: Path) -> Path:
    """``path`` as a private cache directory: created with mode 0700 if missing, else checked.

    Raises :class:`_Refused` if it is a symbolic link or not a directory, belongs to another
    user, gives group or others any access, or is not writable; ``OSError`` if it cannot be
    created.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileExistsError):
        os.mkdir(path, 0o700)  # the umask can only remove bits
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        raise _Refused(f"{path} is a symbolic link")
    if not stat.S_ISDIR(st.st_mode):
        raise _Refused(f"{path} is not a directory")
    if st.st_uid != os.geteuid():
        raise _Refused(f"{path} is owned by uid {st.st_uid}, not by this user (uid {os.geteuid()})")
    if st.st_mode & 0o077:
        raise _Refused(f"{path} has mode {stat.S_IMODE(st.st_mode):04o}; it must be 0700 (chmod 700 it to use it)")
    if not os.access(path, os.W_OK | os.X_OK):
        raise _Refused(f"{path} is not writable")
    return path


def _cache_dir():
    """(directory to build and load in, why the configured cache was not used or None)."""
    env = os.environ.get("SAFE_TORCHRL_CACHE")
    why = None
    try:
        want = Path(env) if env else Path.home() / ".cache" / "safe_torchrl" / "native"
        return _private_dir(want), None
    except _Refused as exc:
        why = f"cache refused: {exc}"
        warnings.warn(f"safe_torchrl native kernel: {why}; building it in a private temporary directory instead",
                      RuntimeWarning, stacklevel=4)
    except (OSError, RuntimeError) as exc:  # read-only home, no home
        why = f"cache unavailable: {type(exc).__name__}: {exc}"
    return _private_tmp(), why


def _private_tmp() -> Path:
    """A fresh private directory (mode 0700, unpredictable name), removed at exit."""
    tmp = tempfile.mkdtemp(prefix="safe_torchrl-native-")
    atexit.register(shutil.rmtree, tmp, True)
    return Path(tmp)


def _compiler():
    """(compiler path, its identity: resolved path, SHA-256 of that file, ``--version`` output)."""
    name = os.environ.get("CC") or next((c for c in ("cc", "gcc", "clang") if shutil.which(c)), None)
    cc = shutil.which(name) if name else None
    if not cc:
        raise RuntimeError(f"no C compiler found ({'CC=' + name if name else 'cc, gcc, clang'}; set CC)")
    done = subprocess.run([cc, "--version"], capture_output=True, timeout=60)
    if done.returncode != 0:
        raise RuntimeError(f"{cc} --version failed: {done.stderr.decode(errors='replace').strip()[:200]}")
    real = os.path.realpath(cc)
    h = hashlib.sha256()  # the driver's own bytes: a wrapper script edited in place has the same
    with open(real, "rb") as f:  # path and --version, but not the same bytes
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return cc, (real, h.hexdigest(), done.stdout, done.stderr)


def _tag(src: bytes, cc: str, ident) -> str:
    h = hashlib.sha256()
    for part in (src, cc, *ident, "\0".join(FLAGS), platform.machine(), sys.platform):
        b = part if isinstance(part, bytes) else str(part).encode()
        h.update(len(b).to_bytes(8, "little") + b)
    return h.hexdigest()[:24]


def _sidecar(so: Path) -> Path:
    return so.with_name(so.name + ".sha256")


def _read_verified(so: Path):
    """(bytes, digest) of ``so`` if it is a regular file of this user whose SHA-256 and size are the
    ones its sidecar records and which is a well-formed shared object (:func:`_well_formed`);
    None if it is missing, truncated, corrupt, replaced or unrecorded."""
    try:
        fd = os.open(_sidecar(so), os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "rb") as f:
            recorded, size = f.read(256).decode("ascii").split()[:2]  # "<sha256> <size>  <name>"
            size = int(size)
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    try:
        fd = os.open(so, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if (not stat.S_ISREG(st.st_mode) or st.st_uid != os.geteuid() or not 0 < st.st_size <= _MAX_LIB_BYTES
                or st.st_size != size):
            return None
        data = f.read(_MAX_LIB_BYTES + 1)
    digest = hashlib.sha256(data).hexdigest()
    if len(data) != size or not hmac.compare_digest(digest, recorded) or not _well_formed(data):
        return None
    return data, digest


def _well_formed(data: bytes) -> bool:
    """Whether ``data`` is a complete shared object for this platform, checked before it is mapped.

    A digest only says the bytes are the recorded ones; a record written for a truncated file
    matches it, and the dynamic loader maps a segment that ends past the end of the file and then
    dies of SIGBUS on touching it. ELF: magic, this platform's class and byte order, type ET_DYN,
    and the file covers the program and section header tables and every segment's file bytes.
    Mach-O (macOS): the magic of a thin or fat binary (dyld checks segment bounds itself).
    """
    if sys.platform == "darwin":
        return data[:4] in (b"\xcf\xfa\xed\xfe", b"\xce\xfa\xed\xfe", b"\xca\xfe\xba\xbe")
    if sys.platform == "win32":
        return data[:2] == b"MZ"  # PE (a MinGW build, say): the magic only
    size, wide = len(data), sys.maxsize > 2**32
    if size < 64 or data[:4] != b"\x7fELF" or data[4] != (2 if wide else 1) \
            or data[5] != (1 if sys.byteorder == "little" else 2):  # EI_CLASS, EI_DATA
        return False
    e, w = ("<" if sys.byteorder == "little" else ">"), ("Q" if wide else "I")
    # Elf64_Ehdr: e_type at 16, e_phoff and e_shoff at 32, e_phentsize … e_shnum at 54 (Elf32: 28, 42)
    (e_type,) = struct.unpack_from(e + "H", data, 16)
    phoff, shoff = struct.unpack_from(e + 2 * w, data, 32 if wide else 28)
    phentsize, phnum, shentsize, shnum = struct.unpack_from(e + "4H", data, 54 if wide else 42)
    if e_type != 3 or phnum == 0 or phentsize < (56 if wide else 32):  # ET_DYN, with segments
        return False
    if phoff + phnum * phentsize > size or shoff + shnum * shentsize > size:
        return False
    at_offset, at_filesz = (8, 32) if wide else (4, 16)  # p_offset, p_filesz in Elf64/32_Phdr
    for ph in range(phoff, phoff + phnum * phentsize, phentsize):
        (offset,), (filesz,) = (struct.unpack_from(e + w, data, ph + at) for at in (at_offset, at_filesz))
        if offset + filesz > size:
            return False
    return True


@contextlib.contextmanager
def _dir_lock(base: Path, timeout: float):
    """Advisory lock on the cache directory: one builder at a time, across processes.

    Yields True once the lock is held, False if another process held it for all of ``timeout``
    seconds: a stuck or stopped process holding it must not hang the first solve.
    """
    if fcntl is None:
        yield True
        return
    fd = os.open(base / ".lock", os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        held, deadline = False, time.monotonic() + timeout
        while True:  # poll: a blocking flock cannot time out
            with contextlib.suppress(BlockingIOError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                held = True
            if held or time.monotonic() >= deadline:
                break
            time.sleep(0.05)
        yield held
    finally:
        os.close(fd)  # releases the lock


def _compile(cc: str, so: Path) -> None:
    """Build ``so`` and its sidecar: compile to a temporary name, hash, rename both into place."""
    base = so.parent
    fd, tmp = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=base)
    os.close(fd)
    side_tmp = tmp + ".sha256"
    try:
        cmd = [cc, *FLAGS, "-o", tmp, *map(str, _SOURCES), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            names = " and ".join(src.name for src in _SOURCES)
            raise RuntimeError(f"compiling {names} failed: {done.stderr.strip()[:500]}")
        data = Path(tmp).read_bytes()
        with open(os.open(side_tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "w") as f:
            f.write(f"{hashlib.sha256(data).hexdigest()} {len(data)}  {so.name}\n")
        os.replace(side_tmp, _sidecar(so))  # atomic: a reader sees the old or the new record,
        os.replace(tmp, so)                 # and a record that does not match is rebuilt
    finally:
        for path in (tmp, side_tmp):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)


def _dlopen(data: bytes, so: Path) -> ctypes.CDLL:
    """Load the verified bytes: from a sealed private memfd on Linux, else from the file."""
    if hasattr(os, "memfd_create") and os.path.isdir("/proc/self/fd"):
        fd = os.memfd_create("qp_native", os.MFD_CLOEXEC | getattr(os, "MFD_ALLOW_SEALING", 0))
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            if fcntl is not None and hasattr(fcntl, "F_ADD_SEALS"):
                with contextlib.suppress(OSError):
                    fcntl.fcntl(fd, fcntl.F_ADD_SEALS, fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW
                                | fcntl.F_SEAL_WRITE | fcntl.F_SEAL_SEAL)
            lib = ctypes.CDLL(f"/proc/self/fd/{fd}")
        except BaseException:
            os.close(fd)
            raise
        _memfds.append(fd)
        return lib
    return ctypes.CDLL(str(so))


def _build():
    """The verified kernel library: (CDLL, description for status())."""
    src = b"".join(len(data).to_bytes(8, "little") + data for data in (f.read_bytes() for f in _SOURCES))
    cc, ident = _compiler()
    base, why = _cache_dir()
    so = base / f"qp_native-{_tag(src, cc, ident)}.so"
    found = _read_verified(so)
    if found is None:
        timeout = float(os.environ.get("SAFE_TORCHRL_LOCK_TIMEOUT", LOCK_TIMEOUT))
        with _dir_lock(base, timeout) as held:
            if held:
                found = _read_verified(so) or _compile_verified(cc, so)  # another process may have built it
        if found is None:  # the lock stayed held elsewhere: build privately rather than wait on
            so = _private_tmp() / so.name
            why = f"cache lock {base / '.lock'} held by another process for {timeout:g} s; built in {so.parent}"
            warnings.warn(f"safe_torchrl native kernel: {why}", RuntimeWarning, stacklevel=4)
            found = _compile_verified(cc, so)
    data, digest = found
    lib = _bind(_dlopen(data, so))
    where = f"{so}, sha256 {digest[:16]}"
    return lib, where + (f"; {why}" if why else "")


def _compile_verified(cc: str, so: Path):
    _compile(cc, so)
    found = _read_verified(so)
    if found is None:
        raise RuntimeError(f"{so} failed its checks right after being built")
    return found


def _bind(lib: ctypes.CDLL) -> ctypes.CDLL:
    """Declare the library's entry points: the QP's three (a library without them raises AttributeError) and
    the route's, where it has it (:func:`route_available`)."""
    lib.sqp_forward.restype = _int
    lib.sqp_forward.argtypes = [_i64, _int, _int, _p, _i64, _p, _p, _p, _int, _p, _p, _p, _p, _p, _int]
    lib.sqp_backward.restype = _int
    lib.sqp_backward.argtypes = [_i64, _int, _int, _p, _i64, _p, _p, _p, _p, _p, _p, _p, _p, _p, _p, _int]
    lib.sqp_certify.restype = _int
    lib.sqp_certify.argtypes = [_i64, _int, _int, _p, _i64, _p, _p, _p, _p, _p, _p, _int, _p, _p, _p, _p, _int]
    if hasattr(lib, "dg_shortest_way"):  # the route's kernel; a library without it serves the QP alone
        lib.dg_shortest_way.restype = _int
        lib.dg_shortest_way.argtypes = [_i64, _int, _int, _p, _p, _p, _p, _p, *[ctypes.c_float] * 7, _p, _p, _int]
    return lib


def _switched_off() -> Optional[str]:
    if _disabled_depth:
        return "native.disabled()"
    if os.environ.get("SAFE_TORCHRL_NATIVE", "1") == "0":
        return "SAFE_TORCHRL_NATIVE=0"
    return None


def _load() -> Optional[ctypes.CDLL]:
    global _lib, _reason, _tried, _where
    if _switched_off():
        return None
    if _tried:
        return _lib
    with _lock:
        if not _tried:
            try:
                _lib, _where = _build()
            except Exception as exc:  # no compiler, exotic platform, failed build: torch path
                _reason = f"{type(exc).__name__}: {exc}"
            _tried = True
    return _lib


def available() -> bool:
    """True when the exact backend's CPU solves go through the compiled kernel."""
    return _load() is not None


def route_available() -> bool:
    """True when :func:`safe_torchrl.envs.disc_graph.shortest_way` can use the compiled kernel (float32 on CPU)."""
    lib = _load()
    return lib is not None and hasattr(lib, "dg_shortest_way")


def status() -> str:
    """Which implementation the exact backend uses on CPU: the library file in use, or why not.

    ``"native (compiled qp_native.c: <file>, sha256 <digest>…)"``, ``"torch (native kernel
    disabled by …)"`` or ``"torch (native kernel unavailable: <reason>)"``.
    """
    off = _switched_off()
    if off:
        return f"torch (native kernel disabled by {off})"
    if _load() is not None:
        return f"native (compiled qp_native.c: {_where})"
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


def forward(Q: torch.Tensor, shared: bool, p: torch.Tensor, G: torch.Tensor, h: torch.Tensor, max_iter: int):
    """Solve b QPs. Q [n, n] (shared) or [b, n, n]; p [b, n]; G [b, m, n]; h [b, m]; float64.

    Returns the kernel's answer, unverified: (z [b, n], rows [b, n] (row held by each active
    slot, −1: empty), lam_s [b, n] (slot multipliers), found [b] bool (the method ended at an
    optimal active set)); the caller certifies it. Raises ValueError for NaN/inf inputs or a Q
    that is not positive definite, MemoryError if the kernel's row workspace cannot be allocated.
    """
    lib = _load()
    b, n = p.shape
    m = h.shape[1]
    Q, p, G, h = (t.contiguous() for t in (Q, p, G, h))  # the kernel reads raw row-major memory
    f64 = dict(dtype=torch.float64)
    z, lam_s = torch.empty(b, n, **f64), torch.empty(b, n, **f64)
    rows, bad = torch.empty(b, n, dtype=torch.int64), torch.zeros(1, dtype=torch.int64)
    found = torch.empty(b, dtype=torch.bool)  # one byte of 0/1 per element: the kernel writes it
    rc = lib.sqp_forward(b, n, m, _ptr(Q), 0 if shared else n * n, _ptr(p), _ptr(G), _ptr(h), int(max_iter),
                         _ptr(z), _ptr(rows), _ptr(lam_s), _ptr(found), _ptr(bad), torch.get_num_threads())
    if rc == 1:
        raise ValueError("QP inputs contain NaN or inf (in Q, p, G or h)")
    if rc == 2:
        raise ValueError("Q must be symmetric positive definite (Cholesky factorisation failed)")
    if rc == 4:
        raise MemoryError(f"qp_native.sqp_forward: no memory for the workspace of {m} rows")
    if rc != 0:
        raise RuntimeError(f"qp_native.sqp_forward returned {rc}")
    return z, rows, lam_s, found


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


def certify(Q: torch.Tensor, shared: bool, p: torch.Tensor, G: torch.Tensor, h: torch.Tensor, z: torch.Tensor,
            rows: torch.Tensor, lam_s: torch.Tensor, round32: bool):
    """The KKT certificate of b answers, by the certifier (``qp_certify.c``), not the solver.

    Q [n, n] (shared) or [b, n, n]; p, z, lam_s [b, n]; G [b, m, n]; h [b, m]; rows [b, n] (int64, −1: empty
    slot); float64. ``round32``: measure the answer rounded to float32. Returns (res [b], lam [b, m],
    active [b, m] bool, rows [b, n] clamped into [−1, m)): the values of ``_qp._native._recheck``'s torch twin.
    """
    lib = _load()
    b, n = p.shape
    m = h.shape[1]
    Q, p, G, h, z, rows, lam_s = (t.contiguous() for t in (Q, p, G, h, z, rows, lam_s))
    res, lam = torch.empty(b, dtype=torch.float64), torch.empty(b, m, dtype=torch.float64)
    active, rows_out = torch.empty(b, m, dtype=torch.bool), torch.empty(b, n, dtype=torch.int64)
    rc = lib.sqp_certify(b, n, m, _ptr(Q), 0 if shared else n * n, _ptr(p), _ptr(G), _ptr(h), _ptr(z), _ptr(rows),
                         _ptr(lam_s), int(bool(round32)), _ptr(res), _ptr(lam), _ptr(active), _ptr(rows_out),
                         torch.get_num_threads())
    if rc != 0:
        raise RuntimeError(f"qp_certify.sqp_certify returned {rc}")
    return res, lam, active, rows_out


def shortest_way(p: torch.Tensor, t: torch.Tensor, c: torch.Tensor, r: torch.Tensor, corner: torch.Tensor,
                 scalars) -> "tuple[torch.Tensor, torch.Tensor]":
    """:func:`safe_torchrl.envs.disc_graph.shortest_way` for E drones in ``disc_graph.c``, bit for bit.

    p, t [E, 2]; c [E, K, 2]; r [E, K]; corner [s, 2] (the polygon's unit corners); float32, finite.
    ``scalars``: (cos π/s, sin π/s + SUPPORT_EPS, KEEP, TINY, TINY_SQ, ON_NODE, LEG_EPS), disc_graph's
    tolerances, which the kernel takes as float32, as torch takes a Python scalar beside a float32 tensor. Returns (direction [E, 2],
    found [E] bool). Raises MemoryError if a thread's workspace cannot be allocated.
    """
    lib = _load()
    e, k = c.shape[:2]
    p, t, c, r, corner = (x.contiguous() for x in (p, t, c, r, corner))
    direction, found = torch.empty(e, 2, dtype=torch.float32), torch.empty(e, dtype=torch.bool)
    rc = lib.dg_shortest_way(e, k, corner.shape[0], _ptr(p), _ptr(t), _ptr(c), _ptr(r), _ptr(corner), *scalars,
                             _ptr(direction), _ptr(found), torch.get_num_threads())
    if rc == 4:
        raise MemoryError(f"disc_graph.dg_shortest_way: no memory for a graph of {2 + k * corner.shape[0]} nodes")
    if rc != 0:
        raise RuntimeError(f"disc_graph.dg_shortest_way returned {rc}")
    return direction, found
