"""Fused CPU loops for the geometry-guidance losses (C, compiled on first use, loaded with ctypes).

Why: the reprojection term of ``losses.optimize_depth`` touches every pixel of every frame pair
(about 530 pairs x 12k pixels for a 90-frame window at 96x128) 80 times per guided step. As
separate torch operations each pixel-pair costs ~80 passes over memory plus gathers and a
scatter; one C loop does the same arithmetic in registers and is several times faster on one
core (likewise for the normal term's ~100 operations per pixel).

The kernels compute exactly what ``losses._ReprojectionPlan`` / ``losses._NormalPlan`` (the torch
implementations, which stay the fallback and are tested against the autograd reference) compute, in the same dtype
(``float`` or ``double``; per-pair sums in double). They are used only for contiguous CPU
tensors, and only when a C compiler is found (``$CC``, ``cc``, ``gcc`` or ``clang``); the shared
library is cached under ``$DEPTHSYNC_KERNEL_CACHE`` (default ``~/.cache/depthsync/kernels``),
keyed by the source's and the compiler's hash. ``DEPTHSYNC_NO_C_KERNELS=1`` disables them.

Loading a shared library runs its code, so a cached one is loaded only when the folder and the file
are this user's and no one else can write them, the file is no symbolic link, and its sha256 is the
one the build recorded beside it (``<name>.so.sha256``); otherwise the kernels are compiled again
(in a private temporary folder when the cache folder is open to others), with one warning.
"""
from __future__ import annotations

import ctypes
import errno
import hashlib
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import threading
import warnings
from pathlib import Path

import torch

__all__ = ["available", "reprojection", "normal"]

_SOURCE = r"""
#include <math.h>
#include <stdint.h>

/* Reprojection loss L_d over pairs (i, j): for every target pixel p = (x, y) of frame i with
   depth d, q = d * (M p) + b (M = K R K^-1, b = K t), z = q_z, (u, v) = (q_x, q_y) / z, s the
   bilinear sample of depth[j] at (u, v), e = s (d + c) / z - (d + c) = d_{j->i} - d_i.
   valid: 0 <= u <= W-1, 0 <= v <= H-1, z > eps, s > eps, tmask[i, p] != 0 (d > eps and the
   caller's mask). err[k] = sum |e|, cnt[k] = number of valid pixels of pair k.
   With need_grad, grad (zero-initialised, [T,H,W]) += d(err[k] / cnt[k]) / d depth for every
   pair with cnt[k] > 0 (the caller divides by the number of such pairs).
   scratch: 4 * H * W reals, sidx: H * W int64. */
#define DEFINE_REPROJ(NAME, real)                                                              \
void NAME(int64_t npairs, int64_t H, int64_t W, const real* restrict depth,                    \
          const real* restrict tmask, const int64_t* restrict ii, const int64_t* restrict jj,   \
          const real* restrict M, const real* restrict b, const real* restrict c, real eps,     \
          int need_grad, double* restrict err, double* restrict cnt, real* restrict grad,       \
          real* restrict scratch, int64_t* restrict sidx) {                                     \
    const int64_t P = H * W;                                                                    \
    const int64_t xmax = W > 1 ? W - 2 : 0, ymax = H > 1 ? H - 2 : 0;                           \
    const int64_t dx = W > 1 ? 1 : 0, dy = H > 1 ? W : 0;                                        \
    const real wmax = (real)(W - 1), hmax = (real)(H - 1);                                      \
    real* s_gt = scratch;                                                                       \
    real* s_gk = scratch + P;                                                                   \
    real* s_fx = scratch + 2 * P;                                                               \
    real* s_fy = scratch + 3 * P;                                                               \
    for (int64_t k = 0; k < npairs; ++k) {                                                      \
        const real* di = depth + ii[k] * P;                                                     \
        const real* dj = depth + jj[k] * P;                                                     \
        const real* mi = tmask + ii[k] * P;                                                     \
        const real* m = M + 9 * k;                                                              \
        const real b0 = b[3 * k], b1 = b[3 * k + 1], b2 = b[3 * k + 2], ck = c[k];              \
        double e_sum = 0.0, n = 0.0;                                                            \
        for (int64_t y = 0; y < H; ++y) {                                                       \
            const real yr = (real)y;                                                            \
            const real r0 = m[1] * yr + m[2], r1 = m[4] * yr + m[5], r2 = m[7] * yr + m[8];     \
            for (int64_t x = 0; x < W; ++x) {                                                   \
                const int64_t p = y * W + x;                                                    \
                sidx[p] = -1;                                                                   \
                const real d = di[p];                                                           \
                const real xr = (real)x;                                                        \
                const real a0 = r0 + m[0] * xr, a1 = r1 + m[3] * xr, a2 = r2 + m[6] * xr;       \
                const real q2 = a2 * d + b2;                                                    \
                if (!(q2 > eps) || mi[p] == (real)0) continue;                                  \
                const real rz = (real)1 / q2;                                                   \
                const real u = (a0 * d + b0) * rz, v = (a1 * d + b1) * rz;                      \
                if (!(u >= 0 && u <= wmax && v >= 0 && v <= hmax)) continue;                    \
                int64_t x0 = (int64_t)u, y0 = (int64_t)v; /* floor: u, v >= 0 */               \
                if (x0 > xmax) x0 = xmax;                                                       \
                if (y0 > ymax) y0 = ymax;                                                       \
                const real fx = u - (real)x0, fy = v - (real)y0;                                \
                const int64_t base = y0 * W + x0;                                               \
                const real q00 = dj[base], q01 = dj[base + dx];                                 \
                const real q10 = dj[base + dy], q11 = dj[base + dy + dx];                       \
                const real dtop = q01 - q00, dbot = q11 - q10;                                  \
                const real top = q00 + fx * dtop;                                               \
                const real s_v = (q10 + fx * dbot) - top;                                       \
                const real s = top + fy * s_v;                                                  \
                if (!(s > eps)) continue;                                                       \
                const real dc = d + ck;                                                         \
                const real kk = dc * rz;                                                        \
                const real e = s * kk - dc;                                                     \
                e_sum += (double)fabs(e);                                                       \
                n += 1.0;                                                                       \
                if (!need_grad) continue;                                                       \
                const real sg = (e > 0) ? (real)1 : ((e < 0) ? (real)-1 : (real)0);             \
                const real s_u = dtop + fy * (dbot - dtop);                                     \
                const real alpha = a0 * b2 - a2 * b0, beta = a1 * b2 - a2 * b1;                 \
                const real gamma = b2 - ck * a2;                                                \
                s_gt[p] = sg * ((s * gamma + kk * (s_u * alpha + s_v * beta)) * rz * rz - 1);   \
                s_gk[p] = sg * kk;                                                              \
                s_fx[p] = fx;                                                                   \
                s_fy[p] = fy;                                                                   \
                sidx[p] = base;                                                                 \
            }                                                                                   \
        }                                                                                       \
        err[k] = e_sum;                                                                         \
        cnt[k] = n;                                                                             \
        if (!need_grad || n == 0.0) continue;                                                   \
        const real sc = (real)(1.0 / n);                                                        \
        real* gi = grad + ii[k] * P;                                                            \
        real* gj = grad + jj[k] * P;                                                            \
        for (int64_t p = 0; p < P; ++p) {                                                       \
            const int64_t base = sidx[p];                                                       \
            if (base < 0) continue;                                                             \
            gi[p] += s_gt[p] * sc;                                                              \
            const real g = s_gk[p] * sc, fx = s_fx[p], fy = s_fy[p];                            \
            const real gy = g * fy, g1 = g - gy;                                                \
            const real c01 = g1 * fx, c11 = gy * fx;                                            \
            gj[base] += g1 - c01;                                                               \
            gj[base + dx] += c01;                                                               \
            gj[base + dy] += gy - c11;                                                          \
            gj[base + dy + dx] += c11;                                                          \
        }                                                                                       \
    }                                                                                           \
}

DEFINE_REPROJ(reproj_f32, float)
DEFINE_REPROJ(reproj_f64, double)

/* Normal loss L_n over frames: P(q) = depth[q] * ray[q] (ray = K^-1 (x, y, 1), [3,H,W]),
   du = f_x / |d| (P(x+1) - P(x-1)), dv = f_y / |d| (P(y+1) - P(y-1)) (neighbours clamped into the
   image), n = dv x du, nhat = sign n / sqrt(|n|^2 + eps) with sign = -1 where n . P > 0.
   unit [T,3,H,W]: unit estimates, zero where not valid; valid [T,H,W] 1/0.
   Returns sum over valid pixels of (1 - nhat . unit); with need_grad, grad (zero-initialised)
   += d(sum / count)/d depth. */
#define DEFINE_NORMAL(NAME, real, SQRT, FABS)                                                   \
double NAME(int64_t T, int64_t H, int64_t W, const real* restrict depth,                      \
            const real* restrict ray, const real* restrict unit, const real* restrict valid,   \
            real fxa, real fya, real tiny, real eps, double count, int need_grad,              \
            real* restrict grad) {                                                             \
    const int64_t P = H * W;                                                                    \
    const real* rx = ray;                                                                       \
    const real* ry = ray + P;                                                                   \
    const real* rzz = ray + 2 * P;                                                              \
    const real inv_count = (real)(1.0 / count);                                                 \
    double total = 0.0;                                                                         \
    for (int64_t t = 0; t < T; ++t) {                                                           \
        const real* d = depth + t * P;                                                          \
        const real* ux = unit + t * 3 * P;                                                      \
        const real* uy = ux + P;                                                                \
        const real* uz = uy + P;                                                                \
        const real* vf = valid + t * P;                                                         \
        real* g = grad ? grad + t * P : 0;                                                      \
        for (int64_t y = 0; y < H; ++y) {                                                       \
            const int64_t yp = y + 1 < H ? y + 1 : H - 1, ym = y > 0 ? y - 1 : 0;               \
            for (int64_t x = 0; x < W; ++x) {                                                   \
                const int64_t p = y * W + x;                                                    \
                if (vf[p] == (real)0) continue;                                                 \
                const int64_t xp = x + 1 < W ? x + 1 : W - 1, xm = x > 0 ? x - 1 : 0;           \
                const int64_t pe = y * W + xp, pw = y * W + xm, ps = yp * W + x, pn = ym * W + x; \
                real z = FABS(d[p]);                                                            \
                if (z < tiny) z = tiny;                                                         \
                const real su = fxa / z, sv = fya / z;                                          \
                const real dux = (d[pe] * rx[pe] - d[pw] * rx[pw]) * su;                        \
                const real duy = (d[pe] * ry[pe] - d[pw] * ry[pw]) * su;                        \
                const real duz = (d[pe] * rzz[pe] - d[pw] * rzz[pw]) * su;                      \
                const real dvx = (d[ps] * rx[ps] - d[pn] * rx[pn]) * sv;                        \
                const real dvy = (d[ps] * ry[ps] - d[pn] * ry[pn]) * sv;                        \
                const real dvz = (d[ps] * rzz[ps] - d[pn] * rzz[pn]) * sv;                      \
                const real nx = dvy * duz - dvz * duy;                                          \
                const real ny = dvz * dux - dvx * duz;                                          \
                const real nz = dvx * duy - dvy * dux;                                          \
                const real facing = nx * d[p] * rx[p] + ny * d[p] * ry[p] + nz * d[p] * rzz[p]; \
                const real l2 = nx * nx + ny * ny + nz * nz + eps;                              \
                const real il = (real)1 / SQRT(l2);                                             \
                const real sl = facing > 0 ? -il : il;                                          \
                const real tx = ux[p], ty = uy[p], tz = uz[p];                                  \
                const real tn = nx * tx + ny * ty + nz * tz;                                    \
                total += (double)(1 - sl * tn);                                                 \
                if (!need_grad) continue;                                                       \
                /* dL/dn = (n tn / |n|^2 - unit) sl / count */                                  \
                const real h = tn / l2, sc = sl * inv_count;                                    \
                const real gx = (nx * h - tx) * sc, gy = (ny * h - ty) * sc, gz = (nz * h - tz) * sc; \
                /* dL/d(raw dv) = sv (du x g), dL/d(raw du) = su (g x dv) */                    \
                const real ax = (duy * gz - duz * gy) * sv;                                     \
                const real ay = (duz * gx - dux * gz) * sv;                                     \
                const real az = (dux * gy - duy * gx) * sv;                                     \
                const real bx = (gy * dvz - gz * dvy) * su;                                     \
                const real by = (gz * dvx - gx * dvz) * su;                                     \
                const real bz = (gx * dvy - gy * dvx) * su;                                     \
                g[pe] += bx * rx[pe] + by * ry[pe] + bz * rzz[pe];                              \
                g[pw] -= bx * rx[pw] + by * ry[pw] + bz * rzz[pw];                              \
                g[ps] += ax * rx[ps] + ay * ry[ps] + az * rzz[ps];                              \
                g[pn] -= ax * rx[pn] + ay * ry[pn] + az * rzz[pn];                              \
            }                                                                                   \
        }                                                                                       \
    }                                                                                           \
    return total;                                                                               \
}

DEFINE_NORMAL(normal_f32, float, sqrtf, fabsf)
DEFINE_NORMAL(normal_f64, double, sqrt, fabs)
"""

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False
# no FMA contraction: a*b - c*d must cancel exactly where torch cancels (e.g. the zero tangent of a
# one-pixel-high image), so the results match the torch implementation to rounding
_FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fPIC", "-shared", "-fno-math-errno"]


def _cpu_id() -> str:
    """What ``-march=native`` depends on (the cache may be shared between machines)."""
    try:
        with open("/proc/cpuinfo") as f:
            return "".join(line for line in f if line.startswith(("model name", "flags")))
    except OSError:
        import platform

        return platform.processor() + platform.machine()


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cache_dir() -> Path:
    root = os.environ.get("DEPTHSYNC_KERNEL_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "depthsync" / "kernels"


def _library_name(cc: str) -> str:
    """The cached library's file name: the hash of the source, the compiler, the flags and the CPU."""
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=60).stdout
    key = hashlib.sha256(
        "\0".join([_SOURCE, version, " ".join(_FLAGS), sys.platform, _cpu_id()]).encode()
    ).hexdigest()[:16]
    return f"geometry_kernels_{key}.so"


def _not_private(st: os.stat_result) -> str | None:
    """Why a file or folder with this ``stat`` is not this user's alone (None when it is)."""
    if st.st_uid != os.getuid():
        return f"owned by uid {st.st_uid}, not this user"
    if st.st_mode & 0o022:
        return f"writable by group or others (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def _read_private(path: Path) -> bytes:
    """The content of ``path``, a regular file of this user that no one else can write; else an
    ``OSError`` saying why (a symbolic link is never followed)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise OSError(errno.ELOOP, "a symbolic link") from None
        raise
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        why = "not a regular file" if not stat.S_ISREG(st.st_mode) else _not_private(st)
        if why:
            raise OSError(errno.EPERM, why)
        return f.read()


def _untrusted(target: Path) -> str | None:
    """Why the cached library ``target`` must not be loaded (None: it may): it and its sidecar
    ``<name>.sha256`` (written by the build) are this user's private regular files, and the sha256
    of the library is the one recorded."""
    side = target.with_name(target.name + ".sha256")
    try:
        data = _read_private(target)
        recorded = _read_private(side).decode("ascii", "replace").strip()
    except FileNotFoundError:
        return f"no {side.name} beside it records its hash (an older build, or not one of ours)"
    except OSError as exc:
        return exc.strerror or str(exc)
    if hashlib.sha256(data).hexdigest() != recorded:
        return "its sha256 is not the one its build recorded"
    return None


def _compile(cc: str, folder: Path) -> Path:
    """Compile the kernels into ``folder`` (private to this process); returns the library's path."""
    (folder / "kernels.c").write_text(_SOURCE)
    proc = subprocess.run([cc, *_FLAGS, "kernels.c", "-o", "kernels.so", "-lm"], capture_output=True, text=True,
                          timeout=300, cwd=folder)
    if proc.returncode != 0:
        raise RuntimeError(f"{cc} failed: {proc.stderr.strip()[:2000]}")
    return folder / "kernels.so"


def _open_kernels(cc: str) -> ctypes.CDLL:
    """The kernels' library: the cached one when it can be trusted (see :func:`_untrusted`; the
    cache folder too must be this user's alone), else freshly compiled in a private temporary
    folder and loaded from there, saying why in one warning; into a private cache folder the new
    build is then published (library, then its sha256 sidecar, each renamed into place)."""
    folder = _cache_dir()
    target = folder / _library_name(cc)
    if not folder.exists():
        folder.mkdir(parents=True, mode=0o700, exist_ok=True)  # created here: private
    folder_problem = _not_private(os.stat(folder))
    if folder_problem is None and (target.exists() or target.is_symlink()):
        why = _untrusted(target)
        if why is None:
            return ctypes.CDLL(str(target))
        warnings.warn(f"depthsync: {target} not loaded ({why}); compiled the geometry kernels again",
                      RuntimeWarning, stacklevel=4)
    elif folder_problem is not None:
        warnings.warn(f"depthsync: kernel cache {folder} is {folder_problem}: nothing in it is loaded; the geometry "
                      "kernels are compiled for this process in a private temporary folder", RuntimeWarning,
                      stacklevel=4)
    with tempfile.TemporaryDirectory(dir=folder if folder_problem is None else None) as tmp:  # mode 0700
        built = _compile(cc, Path(tmp))
        lib = ctypes.CDLL(str(built))  # what this process compiled, loaded before anyone else can see it
        if folder_problem is None:
            side = Path(tmp) / "kernels.so.sha256"
            side.write_text(hashlib.sha256(built.read_bytes()).hexdigest() + "\n")
            os.replace(built, target)  # atomic: concurrent builders all end with complete files
            os.replace(side, target.with_name(target.name + ".sha256"))
    return lib


def _load() -> ctypes.CDLL | None:
    global _lib, _tried
    if _tried:
        return _lib
    with _lock:
        if _tried:
            return _lib
        try:
            cc = _compiler()
            if cc is None:
                raise RuntimeError("no C compiler found ($CC, cc, gcc, clang)")
            lib = _open_kernels(cc)
            p, i64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
            for name, real in (("reproj_f32", ctypes.c_float), ("reproj_f64", ctypes.c_double)):
                fn = getattr(lib, name)
                fn.argtypes = [i64, i64, i64, p, p, p, p, p, p, p, real, i32, p, p, p, p, p]
                fn.restype = None
            for name, real in (("normal_f32", ctypes.c_float), ("normal_f64", ctypes.c_double)):
                fn = getattr(lib, name)
                fn.argtypes = [i64, i64, i64, p, p, p, p, real, real, real, real, ctypes.c_double, i32, p]
                fn.restype = ctypes.c_double
            _lib = lib
        except Exception as exc:  # the torch implementation takes over
            warnings.warn(f"depthsync: C geometry kernels unavailable ({exc}); using the torch implementation",
                          RuntimeWarning, stacklevel=3)
            _lib = None
        _tried = True
    return _lib


def available(*tensors: torch.Tensor) -> bool:
    """Whether the C kernels can run on these tensors (CPU, float32/float64, not disabled)."""
    if os.environ.get("DEPTHSYNC_NO_C_KERNELS", "") not in ("", "0"):
        return False
    if any(t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64) for t in tensors):
        return False
    return _load() is not None


def reprojection(depth: torch.Tensor, tmask: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, M: torch.Tensor,
                 b: torch.Tensor, c: torch.Tensor, eps: float, need_grad: bool
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Per-pair ``(err [n] float64, cnt [n] float64, grad [T,H,W] or None)``; see the C source.

    ``depth``, ``tmask`` (1/0) ``[T,H,W]``, ``M [n,3,3]``, ``b [n,3]``, ``c [n]`` in the depth's
    dtype; ``ii``, ``jj`` int64 ``[n]``. ``grad`` sums ``d(err[k]/cnt[k])/d depth`` over pairs with
    ``cnt[k] > 0``.
    """
    lib = _load()
    assert lib is not None
    T, H, W = depth.shape
    n = int(ii.shape[0])
    dt = depth.dtype
    args = [x.contiguous() for x in (depth, tmask.to(dt), ii.to(torch.int64), jj.to(torch.int64),
                                     M.to(dt), b.to(dt), c.to(dt))]
    err = torch.zeros(n, dtype=torch.float64)
    cnt = torch.zeros(n, dtype=torch.float64)
    grad = torch.zeros(T, H, W, dtype=dt) if need_grad else None
    scratch = torch.empty(4 * H * W, dtype=dt)
    sidx = torch.empty(H * W, dtype=torch.int64)
    fn = lib.reproj_f32 if dt == torch.float32 else lib.reproj_f64
    fn(n, H, W, *(a.data_ptr() for a in args), float(eps), int(bool(need_grad)), err.data_ptr(), cnt.data_ptr(),
       grad.data_ptr() if grad is not None else None, scratch.data_ptr(), sidx.data_ptr())
    return err, cnt, grad


def normal(depth: torch.Tensor, rays: torch.Tensor, unit: torch.Tensor, valid: torch.Tensor, fx: float, fy: float,
           count: int, eps: float, need_grad: bool) -> tuple[float, torch.Tensor | None]:
    """``(sum over valid pixels of 1 - cos, grad [T,H,W] of sum / count or None)``; see the C source.

    ``depth [T,H,W]``, ``rays [3,H,W]``, ``unit [T,3,H,W]`` (zero where not valid), ``valid
    [T,H,W]`` (1/0), all in the depth's dtype; ``fx``, ``fy`` the focal lengths' absolute values.
    """
    lib = _load()
    assert lib is not None
    T, H, W = depth.shape
    dt = depth.dtype
    args = [x.to(dt).contiguous() for x in (depth, rays, unit, valid)]
    grad = torch.zeros(T, H, W, dtype=dt) if need_grad else None
    fn = lib.normal_f32 if dt == torch.float32 else lib.normal_f64
    total = fn(T, H, W, *(a.data_ptr() for a in args), float(fx), float(fy), float(torch.finfo(dt).tiny), float(eps),
               float(count), int(bool(need_grad)), grad.data_ptr() if grad is not None else None)
    return float(total), grad
