"""What the exact backend does not take on trust from its compiled kernel (safe_torchrl.safety.native).

* the cache directory: created private (0700, this user), refused otherwise, never a shared
  predictable fallback;
* the library file: named by a hash of source, compiler and flags, verified against the SHA-256
  recorded when it was built; truncated, corrupt or foreign files are rebuilt, never loaded;
* the answers: the KKT certificate of every kernel answer is recomputed in torch and the
  elements that fail it are solved by the torch implementation, so a wrong kernel (a planted
  library that passes the file checks, or a patched ``native.forward``) never yields a wrong
  answer reported as certified;
* the stack: many rows work from a thread with a small stack.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import torch

from safe_torchrl.safety import native, solve_qp_full
from safe_torchrl.testing.qp_problems import generic_problems, hocbf_problems

F64 = torch.float64
CC = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler")
needs_kernel = pytest.mark.skipif(not native.available(), reason=native.status())

pytestmark = pytest.mark.usefixtures("one_thread")

# A library with the kernel's entry points that lies: every action 0, "optimal", no active row.
LIAR_C = r"""
#include <stdint.h>
int sqp_forward(int64_t b, int n, int m, const double *Q, int64_t qs, const double *p, const double *G,
                const double *h, int max_iter, double *z, int64_t *rows, double *lam_s, uint8_t *found,
                int64_t *bad, int threads)
{
    for (int64_t i = 0; i < b * n; ++i) { z[i] = 0.0; rows[i] = -1; lam_s[i] = 0.0; }
    for (int64_t e = 0; e < b; ++e) found[e] = 1;
    return 0;
}
int sqp_backward(int64_t b, int n, int m, const double *Q, int64_t qs, const double *G, const int64_t *rows,
                 const double *z, const double *lam_s, const double *gz, const double *glam, double *gQ,
                 double *gp, double *gG, double *gh, int threads)
{
    return 0;
}
"""


def _torch_solve(*args, **kw):
    with native.disabled():
        return solve_qp_full(*args, **kw)


def _drone_at_obstacle(b=64):
    """u_nom points at the obstacle; the barrier row demands u_x ≤ −0.5: u = 0 is unsafe."""
    Q = torch.eye(2, dtype=F64)
    p = -torch.tensor([1.0, 0.0], dtype=F64).expand(b, 2).contiguous()
    G = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]], dtype=F64).expand(b, 3, 2).contiguous()
    h = torch.tensor([[-0.5, 1.0, 1.0]], dtype=F64).expand(b, 3).contiguous()
    return Q, p, G, h


# ---------------------------------------------------------------------------------------------
# the cache directory
# ---------------------------------------------------------------------------------------------


def test_cache_dir_is_created_private(tmp_path, monkeypatch):
    want = tmp_path / "a" / "b"
    monkeypatch.setenv("SAFE_TORCHRL_CACHE", str(want))
    base, why = native._cache_dir()
    st = base.stat()
    assert base == want and why is None
    assert stat.S_IMODE(st.st_mode) == 0o700 and st.st_uid == os.geteuid()


def test_default_cache_is_a_private_directory_under_home(tmp_path, monkeypatch):
    monkeypatch.delenv("SAFE_TORCHRL_CACHE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    base, why = native._cache_dir()
    assert base == tmp_path / ".cache" / "safe_torchrl" / "native" and why is None
    assert stat.S_IMODE(base.stat().st_mode) == 0o700


def _loose(path: Path, mode: int):
    path.mkdir()
    path.chmod(mode)


def _foreign(path: Path):
    if os.geteuid() != 0:
        pytest.skip("making a directory owned by another user needs root")
    path.mkdir(mode=0o700)
    os.chown(path, 65534, 65534)


def _symlink(path: Path):
    real = path.with_name("real")
    real.mkdir(mode=0o700)
    path.symlink_to(real)


def _file(path: Path):
    path.write_text("not a directory")


@pytest.mark.parametrize("make,reason", [
    (lambda p: _loose(p, 0o755), "mode 0755"),
    (lambda p: _loose(p, 0o770), "mode 0770"),
    (lambda p: _loose(p, 0o701), "mode 0701"),
    (_foreign, "owned by uid 65534"),
    (_symlink, "symbolic link"),
    (_file, "not a directory"),
], ids=["0755", "0770", "0701", "foreign-owner", "symlink", "file"])
def test_a_cache_dir_that_is_not_private_is_refused(tmp_path, monkeypatch, make, reason):
    bad = tmp_path / "cache"
    make(bad)
    before = sorted(os.listdir(bad)) if bad.is_dir() else None
    monkeypatch.setenv("SAFE_TORCHRL_CACHE", str(bad))
    with pytest.warns(RuntimeWarning, match="cache refused"):
        base, why = native._cache_dir()
    with pytest.warns(RuntimeWarning, match="cache refused"):
        base2, _ = native._cache_dir()
    assert reason in why and str(bad) in why
    # the fallback is a fresh private directory with an unpredictable name, never the refused one
    assert base != bad and base2 != base and base.parent == base2.parent
    for d in (base, base2):
        st = os.lstat(d)
        assert stat.S_ISDIR(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o700 and st.st_uid == os.geteuid()
    if before is not None:
        assert sorted(os.listdir(bad)) == before  # nothing written into the refused directory


@needs_cc
def test_a_refused_cache_still_gives_the_kernel_and_says_so(tmp_path):
    bad = tmp_path / "shared"
    bad.mkdir()
    bad.chmod(0o777)
    code = ("import warnings; warnings.simplefilter('always');"
            "from safe_torchrl.safety import native, solve_qp_full; import torch;"
            "s = solve_qp_full(torch.eye(2, dtype=torch.float64), torch.tensor([[-2.0, 0.0]], dtype=torch.float64),"
            " torch.tensor([[[1.0, 0.0]]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64));"
            "print(native.status()); print(s.z.tolist(), bool(s.ok.all()))")
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "SAFE_TORCHRL_CACHE": str(bad)},
                         capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr
    status, answer = out.stdout.strip().splitlines()
    assert status.startswith("native") and "cache refused" in status and "mode 0777" in status
    assert str(bad) not in status.split(",")[0]  # the library lives in the private fallback
    assert answer == "[[1.0, 0.0]] True"
    assert "RuntimeWarning" in out.stderr and out.stderr.count("cache refused") == 1  # warned once
    assert os.listdir(bad) == []


# ---------------------------------------------------------------------------------------------
# the library file
# ---------------------------------------------------------------------------------------------


def test_library_name_covers_source_compiler_and_flags(monkeypatch):
    ident = ("/usr/bin/gcc-12", b"gcc (Debian 12.2.0) 12.2.0\n", b"")
    base = native._tag(b"src", "/usr/bin/cc", ident)
    assert native._tag(b"src", "/usr/bin/cc", ident) == base
    assert native._tag(b"src2", "/usr/bin/cc", ident) != base
    assert native._tag(b"src", "/usr/local/bin/cc", ident) != base
    assert native._tag(b"src", "/usr/bin/cc", ("/usr/bin/gcc-13",) + ident[1:]) != base
    assert native._tag(b"src", "/usr/bin/cc", (ident[0], b"gcc 12.3.0\n", b"")) != base
    monkeypatch.setattr(native, "FLAGS", native.FLAGS + ("-DX",))
    assert native._tag(b"src", "/usr/bin/cc", ident) != base


def _compile_liar(tmp_path: Path) -> bytes:
    src = tmp_path / "liar.c"
    src.write_text(LIAR_C)
    out = tmp_path / "liar.so"
    subprocess.run([CC, "-O1", "-shared", "-fPIC", "-o", str(out), str(src)], check=True, capture_output=True)
    return out.read_bytes()


def _damage(kind: str, so: Path, tmp_path: Path):
    data = so.read_bytes()
    if kind == "truncated":
        with open(so, "r+b") as f:
            f.truncate(len(data) // 3)
    elif kind == "garbage":
        so.write_bytes(os.urandom(len(data)))
    elif kind == "other-library":
        so.write_bytes(_compile_liar(tmp_path))  # a valid shared object, but not the one recorded
    elif kind == "no-record":
        Path(str(so) + ".sha256").unlink()
    elif kind == "bad-record":
        Path(str(so) + ".sha256").write_text("0" * 64 + "  " + so.name + "\n")


def _with_library(monkeypatch, lib, where):
    monkeypatch.setattr(native, "_lib", lib)
    monkeypatch.setattr(native, "_where", where)
    monkeypatch.setattr(native, "_tried", True)


@pytest.fixture(scope="module")
def built_cache(tmp_path_factory):
    """A private cache holding a freshly built, recorded library: copied by each test that damages
    one, so that only the rebuild under test compiles."""
    cache = tmp_path_factory.mktemp("template") / "cache"
    with pytest.MonkeyPatch.context() as m:
        m.setenv("SAFE_TORCHRL_CACHE", str(cache))
        native._build()
    return cache


def _copy_cache(template: Path, to: Path) -> Path:
    shutil.copytree(template, to)  # (copies the 0700 mode too)
    return to


@needs_cc
@pytest.mark.parametrize("kind", ["truncated", "garbage", "other-library", "no-record", "bad-record"])
def test_a_damaged_library_is_rebuilt_never_loaded(tmp_path, monkeypatch, kind, built_cache):
    monkeypatch.setenv("SAFE_TORCHRL_CACHE", str(_copy_cache(built_cache, tmp_path / "cache")))
    (so,) = (tmp_path / "cache").glob("qp_native-*.so")
    _damage(kind, so, tmp_path)
    damaged = so.read_bytes()
    builds, loaded = [], []
    real_compile, real_dlopen = native._compile, native._dlopen
    monkeypatch.setattr(native, "_compile", lambda *a: builds.append(1) or real_compile(*a))
    monkeypatch.setattr(native, "_dlopen", lambda data, path: loaded.append(data) or real_dlopen(data, path))
    lib, where = native._build()
    assert builds == [1], "the damaged file was not rebuilt"
    recorded = Path(str(so) + ".sha256").read_text().split()[0]
    assert hashlib.sha256(so.read_bytes()).hexdigest() == recorded
    assert loaded == [so.read_bytes()] and (kind in ("no-record", "bad-record") or loaded[0] != damaged)
    assert str(so) in where and recorded[:16] in where
    _with_library(monkeypatch, lib, where)
    Q, p, G, h = hocbf_problems(300, 3, 5, seed=7)
    sol, ref = solve_qp_full(Q, p, G, h), _torch_solve(Q, p, G, h)
    assert bool(sol.ok.all()) and torch.allclose(sol.z, ref.z, atol=1e-10)


@needs_cc
def test_a_truncated_library_does_not_kill_the_process(tmp_path, built_cache):
    """The old loader mapped a truncated file and died of SIGBUS; now it is rebuilt."""
    env = {**os.environ, "SAFE_TORCHRL_CACHE": str(_copy_cache(built_cache, tmp_path / "cache"))}
    code = ("from safe_torchrl.safety import native, solve_qp_full; import torch;"
            "s = solve_qp_full(torch.eye(2, dtype=torch.float64), torch.tensor([[-2.0, 0.0]], dtype=torch.float64),"
            " torch.tensor([[[1.0, 0.0]]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64));"
            "print(native.status()); print(s.z.tolist(), bool(s.ok.all()))")
    (so,) = (tmp_path / "cache").glob("qp_native-*.so")
    size = so.stat().st_size
    with open(so, "r+b") as f:
        f.truncate(size // 2)
    again = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=240)
    assert again.returncode == 0, (again.returncode, again.stderr)
    status, answer = again.stdout.strip().splitlines()
    assert status.startswith("native") and answer == "[[1.0, 0.0]] True"
    assert so.stat().st_size == size


@needs_cc
def test_a_planted_library_that_passes_the_file_checks_cannot_certify_a_wrong_answer(tmp_path, monkeypatch):
    """Planted with a matching digest record, the liar is loaded; its answers fail the certificate,
    and the torch implementation answers instead."""
    monkeypatch.setenv("SAFE_TORCHRL_CACHE", str(tmp_path / "cache"))
    native._build()
    (so,) = (tmp_path / "cache").glob("qp_native-*.so")
    liar = _compile_liar(tmp_path)
    so.write_bytes(liar)
    Path(str(so) + ".sha256").write_text(f"{hashlib.sha256(liar).hexdigest()}  {so.name}\n")
    lib, where = native._build()
    _with_library(monkeypatch, lib, where)
    Q, p, G, h = _drone_at_obstacle(4)
    z, rows, _, found = native.forward(Q, True, p, G, h, 10)
    assert bool(found.all()) and not z.any() and bool((rows == -1).all())  # the liar is in use
    Q, p, G, h = _drone_at_obstacle()
    sol, ref = solve_qp_full(Q, p, G, h), _torch_solve(Q, p, G, h)
    assert torch.allclose(sol.z, torch.tensor([-0.5, 0.0], dtype=F64).expand_as(sol.z), atol=1e-12)
    assert bool(sol.ok.all()) and torch.equal(sol.z, ref.z) and torch.equal(sol.active, ref.active)
    Q, p, G, h = hocbf_problems(500, 3, 5, seed=3)
    sol, ref = solve_qp_full(Q, p, G, h), _torch_solve(Q, p, G, h)
    assert bool(sol.ok.all()) and torch.allclose(sol.z, ref.z, atol=1e-10)


# ---------------------------------------------------------------------------------------------
# the answers
# ---------------------------------------------------------------------------------------------


def _lie(kind: str, z, rows, lam_s, found, m: int, every: int = 2):
    """Corrupt every ``every``-th element of a kernel answer."""
    z, rows, lam_s = z.clone(), rows.clone(), lam_s.clone()
    sel = slice(None, None, every)
    occ = rows[sel] >= 0
    if kind == "zero-action":
        z[sel], rows[sel], lam_s[sel] = 0.0, -1, 0.0
    elif kind == "shifted":
        z[sel] += 1e-4
    elif kind == "negative-multiplier":
        lam_s[sel] = torch.where(occ, -lam_s[sel] - 1.0, lam_s[sel])
    elif kind == "dropped-row":
        rows[sel, 0], lam_s[sel, 0] = -1, 0.0
    elif kind == "index-out-of-range":
        rows[sel] = torch.where(occ, rows[sel] + 1000, -7)
    elif kind == "row-twice":
        rows[sel] = rows[sel, :1].expand_as(rows[sel])
        lam_s[sel] = lam_s[sel, :1].expand_as(lam_s[sel]) / rows.shape[1]
    elif kind == "nan":
        z[sel] = float("nan")
    elif kind == "multiplier-on-empty-slot":
        lam_s[sel] = torch.where(occ, lam_s[sel], 5.0)
    return z, rows, lam_s, torch.ones_like(found)  # and claims every answer optimal


LIES = ["zero-action", "shifted", "negative-multiplier", "dropped-row", "index-out-of-range", "row-twice", "nan",
        "multiplier-on-empty-slot"]


@needs_kernel
@pytest.mark.parametrize("kind", LIES)
def test_wrong_kernel_answers_are_never_reported_as_certified(monkeypatch, kind):
    Q, p, G, h = hocbf_problems(400, 3, 5, seed=12)
    m = G.shape[1]
    honest = solve_qp_full(Q, p, G, h)
    real = native.forward
    monkeypatch.setattr(native, "forward", lambda *a: _lie(kind, *real(*a), m))
    ins = [t.clone().requires_grad_() for t in (Q, p, G, h)]
    sol = solve_qp_full(*ins)
    ref = _torch_solve(Q, p, G, h)
    assert bool(sol.ok.all())  # every element certified: the lies by the torch implementation's answers
    assert torch.allclose(sol.z, ref.z, atol=1e-10) and torch.equal(sol.active, ref.active)
    assert torch.allclose(sol.lam, ref.lam, atol=1e-8)
    assert torch.isfinite(sol.kkt_residual).all() and (sol.kkt_residual <= 1e-9).all()
    # the elements the kernel answered honestly keep its answer exactly
    for a, b in zip(sol[:4], honest[:4]):
        assert torch.equal(a[1::2], b[1::2])
    # the backward pass reads the certified slots: gradients are those of the honest solve
    sol.z.sum().backward()
    ins2 = [t.clone().requires_grad_() for t in (Q, p, G, h)]
    monkeypatch.setattr(native, "forward", real)
    solve_qp_full(*ins2).z.sum().backward()
    for x, y in zip(ins, ins2):
        assert torch.isfinite(x.grad).all() and torch.allclose(x.grad, y.grad, atol=1e-8)


@needs_kernel
def test_the_drone_flying_at_an_obstacle_is_not_given_action_zero(monkeypatch):
    Q, p, G, h = _drone_at_obstacle()
    real = native.forward
    monkeypatch.setattr(native, "forward", lambda *a: _lie("zero-action", *real(*a), G.shape[1], every=1))
    sol = solve_qp_full(Q, p, G, h)
    assert bool(sol.ok.all())
    assert torch.allclose(sol.z, torch.tensor([-0.5, 0.0], dtype=F64).expand_as(sol.z), atol=1e-12)


@needs_kernel
def test_ok_is_the_recomputed_certificate_not_the_kernels_claim(monkeypatch):
    """An answer that is wrong only in the last digits of z still fails the threshold it is held to."""
    Q, p, G, h = hocbf_problems(200, 3, 5, seed=5)
    real = native.forward
    torch_calls = []
    from safe_torchrl.safety._qp import _native as bridge
    real_exact = bridge._solve_exact
    monkeypatch.setattr(bridge, "_solve_exact", lambda P, *a: torch_calls.append(P.b) or real_exact(P, *a))
    monkeypatch.setattr(native, "forward", lambda *a: _lie("shifted", *real(*a), G.shape[1], every=4))
    sol = solve_qp_full(Q, p, G, h)
    assert torch_calls == [50] and bool(sol.ok.all())
    monkeypatch.setattr(native, "forward", real)
    torch_calls.clear()
    solve_qp_full(Q, p, G, h)
    assert torch_calls == []  # an honest kernel costs no torch solve


# ---------------------------------------------------------------------------------------------
# the stack
# ---------------------------------------------------------------------------------------------


@needs_kernel
@pytest.mark.parametrize("m,n,dtype", [(4096, 4, torch.float32), (8192, 3, F64)])
def test_many_rows_from_a_thread_with_a_small_stack(monkeypatch, m, n, dtype):
    Q, p, G, h = generic_problems(6, n, m, dtype, seed=m, tight=False)
    used = []
    real = native.forward
    monkeypatch.setattr(native, "forward", lambda *a: used.append(1) or real(*a))
    out = {}

    def run():
        try:
            out["sol"] = solve_qp_full(Q, p, G, h)
        except BaseException as exc:  # noqa: BLE001 - reported below
            out["err"] = exc

    old = threading.stack_size(256 * 1024)
    try:
        worker = threading.Thread(target=run)
        worker.start()
        worker.join()
    finally:
        threading.stack_size(old)
    assert "err" not in out, out.get("err")
    assert used == [1]  # the kernel solved it
    sol, ref = out["sol"], _torch_solve(Q, p, G, h)
    assert bool(sol.ok.all()) and bool(ref.ok.all())
    assert torch.allclose(sol.z, ref.z, atol=1e-5 if dtype == torch.float32 else 1e-10)
    assert torch.equal(sol.active, ref.active)


# ---------------------------------------------------------------------------------------------
# status
# ---------------------------------------------------------------------------------------------


@needs_kernel
def test_status_says_which_library_and_why_not(monkeypatch):
    s = native.status()
    assert s.startswith("native (compiled qp_native.c: ") and ".so, sha256 " in s
    path = s[len("native (compiled qp_native.c: "):].split(",")[0]
    assert Path(path).name.startswith("qp_native-") and Path(path).is_file()
    with native.disabled():
        assert native.status() == "torch (native kernel disabled by native.disabled())"
    monkeypatch.setenv("SAFE_TORCHRL_NATIVE", "0")
    assert native.status() == "torch (native kernel disabled by SAFE_TORCHRL_NATIVE=0)" and not native.available()
    monkeypatch.delenv("SAFE_TORCHRL_NATIVE")
    monkeypatch.setattr(native, "_lib", None)
    monkeypatch.setattr(native, "_reason", "RuntimeError: no C compiler found (CC=/nonexistent/cc; set CC)")
    assert native.status() == "torch (native kernel unavailable: RuntimeError: no C compiler found " \
                              "(CC=/nonexistent/cc; set CC))"
