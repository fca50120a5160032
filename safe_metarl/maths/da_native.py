r"""A compiled kernel for the DA's truncated product on CPU (optional, exact).

The truncated product of two batches of DA numbers is, per environment, a sum over the
pairs of monomials $(i, j)$ with $\deg i + \deg j \le K$ of $a_i b_j$ into monomial
$i + j$. In PyTorch ([`safe_metarl.maths.da`][safe_metarl.maths.da]) that is a transpose
of both factors to a batch-last layout, one gather per factor, a multiply and a row-wise
`index_add` per chunk of environments, after a scan of the whole batch for the monomials
present: five to six passes over memory per pair. This module does the same sum in one
pass of C over blocks of 8 environments: each block's coefficients are transposed into
a cache-resident buffer and the monomials present *in that block* are listed, and the
kernel visits only those: for each present left monomial $l$ (in increasing order) the
present right ones up to degree $K - \deg l$, each pair one multiply and one add over the
block's 8 lanes (vectorised by the compiler; `-ffp-contract=off` keeps them two
roundings, as in PyTorch), its product monomial read from an $(M, M)$ lookup of the pair
table ([`pair_lookup`][safe_metarl.maths.da_native.pair_lookup]; `-1` outside it). Every
sum starts at zero and takes its pairs in increasing left monomial, the table's order, as
the PyTorch path's `index_add` does, and a skipped pair would add an exact zero: for
finite coefficients the two paths agree to the last bit (tested with `torch.equal`). A
product of sparse factors (a linear model's `f_i`, a function of one angle) costs the
pairs it has, not the table's. A basis of more than `LOOKUP_MAX` monomials (the lookup
would pass 64 MiB) takes the PyTorch path. With a NaN or infinite coefficient they can differ in
which other coefficients become NaN (PyTorch keeps a pair whose partner is zero in this
block if it is non-zero elsewhere in the batch, and `inf * 0` is NaN); the margin never
feeds them non-finite states.

The kernel is plain C with no Python or PyTorch headers: it is compiled once per machine
with the system's `cc` (about 0.3 s) into a cache directory (`$SAFE_METARL_CACHE`, else
`~/.cache/safe_metarl`) and loaded with `ctypes`. Without a compiler, with
`SAFE_METARL_NATIVE=0`, on accelerators, under `torch.export` / `torch.compile`, for
tensors that take part in any autodiff (reverse or forward mode, `torch.func`,
`torch.jit.trace`), or for non-float64 data, the PyTorch path runs instead:
[`available`][safe_metarl.maths.da_native.available] says whether the kernel is loaded.
`SAFE_METARL_NATIVE` (`0`, `false`, `no` or `off` disables the kernel) is read once per process.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import torch

__all__ = ["available", "mul", "mul_compact", "pair_lookup", "reason", "usable"]

#: environments per block (one vector register pair of float64 per pair of monomials)
_BLOCK = 8

_SOURCE = r"""
#include <stdint.h>
#include <string.h>
#include <stdlib.h>

#define NB @BLOCK@

/* Transposes rows [e0, e0 + nb) of x (n, S) into the block buffer X (S, NB), zero past
   nb, and lists in idx the columns non-zero in the block whose degree is >= dmin, in
   increasing order; returns how many. */
static int64_t load_block(const double *x, int64_t S, int64_t e0, int64_t nb,
                          const int32_t *deg, int64_t dmin, double *X, int32_t *idx)
{
    int64_t count = 0;
    for (int64_t i = 0; i < S; ++i) {
        unsigned char nz = 0;
        for (int64_t k = 0; k < NB; ++k) {
            double v = k < nb ? x[(e0 + k) * S + i] : 0.0;
            X[i * NB + k] = v;
            nz |= (v != 0.0);
        }
        if (nz && deg[i] >= dmin) idx[count++] = (int32_t)i;
    }
    return count;
}

/* out[e, tab[l, r]] += a[e, l] * b[e, r] on compact coefficients: a (n, Sa), b (n, Sb),
   out (n, So) hold the columns of supports sa, sb, so (increasing monomial indices, so
   non-decreasing degrees dega, degb); out is overwritten; tab (Sa, Sb) int32 is the
   column of out of each pair's product, or -1 (outside the table, or a pair the caller's
   degree limits exclude); K: the truncation order; only left columns of degree >= lmin
   and right ones of degree >= rmin take part.
   Per block of NB rows only the columns present in the block are visited: left ones
   in increasing order, and for each the right ones up to degree K - deg(l), so every
   output's sum takes its pairs in increasing left monomial, the table's order, whatever
   the supports (dense or compact factors add the same non-zero terms in the same order).
   Returns 0, or 1 when the scratch buffers cannot be allocated. */
int da_mul_compact(const double *a, const double *b, double *out, int64_t n, int64_t Sa,
                   int64_t Sb, int64_t So, const int32_t *tab, const int32_t *dega,
                   const int32_t *degb, int64_t K, int64_t lmin, int64_t rmin)
{
    int64_t W = Sa > Sb ? Sa : Sb;
    double *A = (double *)aligned_alloc(64, sizeof(double) * NB * (Sa > 0 ? Sa : 1));
    double *B = (double *)aligned_alloc(64, sizeof(double) * NB * (Sb > 0 ? Sb : 1));
    double *C = (double *)aligned_alloc(64, sizeof(double) * NB * (So > 0 ? So : 1));
    int32_t *la = (int32_t *)malloc(sizeof(int32_t) * (W > 0 ? W : 1));
    int32_t *rb = (int32_t *)malloc(sizeof(int32_t) * (W > 0 ? W : 1));
    if (!A || !B || !C || !la || !rb) {
        free(A); free(B); free(C); free(la); free(rb);
        return 1;
    }
    for (int64_t e0 = 0; e0 < n; e0 += NB) {
        int64_t nb = n - e0 < NB ? n - e0 : NB;
        int64_t na = load_block(a, Sa, e0, nb, dega, lmin, A, la);
        int64_t nr = load_block(b, Sb, e0, nb, degb, rmin, B, rb);
        memset(C, 0, sizeof(double) * NB * (So > 0 ? So : 1));
        for (int64_t p = 0; p < na; ++p) {
            int32_t l = la[p];
            int64_t lim = K - dega[l];
            const int32_t *row = tab + (int64_t)l * Sb;
            const double *x = A + (int64_t)l * NB;
            for (int64_t q = 0; q < nr; ++q) {
                int32_t r = rb[q];
                if (degb[r] > lim) break;
                int32_t o = row[r];
                if (o < 0) continue;
                const double *y = B + (int64_t)r * NB;
                double *z = C + (int64_t)o * NB;
                for (int64_t k = 0; k < NB; ++k) z[k] += x[k] * y[k];
            }
        }
        for (int64_t k = 0; k < nb; ++k)
            for (int64_t i = 0; i < So; ++i)
                out[(e0 + k) * So + i] = C[i * NB + k];
    }
    free(A); free(B); free(C); free(la); free(rb);
    return 0;
}

/* out[e, tab[l, r]] += a[e, l] * b[e, r] for every pair (l, r) of the table and row e.
   a, b, out: (n, M) row-major float64; out is overwritten. tab: (M, M) int32, the
   product monomial of (l, r), or -1 for a pair outside the table; deg: (M,) int32, the
   monomials' degrees (non-decreasing: the graded basis); K: the truncation order.
   Only left monomials of degree >= lmin and right ones of degree >= rmin take part (the
   restricted tables of the nilpotent powers). The compact kernel with every monomial
   in both supports and the output. Returns 0, or 1 when the scratch buffers cannot be
   allocated. */
int da_mul(const double *a, const double *b, double *out, int64_t n, int64_t M,
           const int32_t *tab, const int32_t *deg, int64_t K, int64_t lmin, int64_t rmin)
{
    return da_mul_compact(a, b, out, n, M, M, M, tab, deg, deg, K, lmin, rmin);
}
""".replace("@BLOCK@", str(_BLOCK))

_lock = threading.Lock()
_lib = None  # the loaded library, or False after a failed attempt
_reason = "not loaded yet"


def _cache_dir() -> Path:
    root = os.environ.get("SAFE_METARL_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "safe_metarl"


def _flags() -> list[str]:
    # -march=native: the library is cached per machine (the key names the host and CPU)
    return ["-O3", "-march=native", "-ffp-contract=off", "-fPIC", "-shared", "-std=c11"]


def _compiler() -> list[str]:
    cc = os.environ.get("CC")
    if cc:
        return shlex.split(cc)  # e.g. "ccache gcc"
    found = shutil.which("cc") or shutil.which("gcc")
    if found is None:
        raise OSError("no C compiler (cc / gcc) on PATH")
    return [found]


def _key(cc: list[str]) -> str:
    cpu = ""
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((line for line in fh if line.startswith("flags")), "")
    except OSError:
        pass
    try:
        version = subprocess.run(
            [*cc, "--version"], capture_output=True, text=True, timeout=30
        ).stdout
    except (OSError, subprocess.SubprocessError):
        version = ""
    parts = [_SOURCE, " ".join(_flags()), " ".join(cc), version, platform.machine()]
    text = "\n".join([*parts, platform.node(), cpu])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _build() -> ctypes.CDLL:
    cc = _compiler()
    out_dir = _cache_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    so = out_dir / f"da_mul_{_key(cc)}.so"
    if not so.exists():
        with tempfile.TemporaryDirectory(dir=out_dir) as tmp:
            src = Path(tmp) / "da_mul.c"
            src.write_text(_SOURCE)
            tmp_so = Path(tmp) / "da_mul.so"
            proc = subprocess.run(
                [*cc, *_flags(), str(src), "-o", str(tmp_so)],
                capture_output=True,
                text=True,
                timeout=120,
            )
            if proc.returncode != 0:
                raise OSError(f"{' '.join(cc)} failed: {proc.stderr.strip()[:500]}")
            os.replace(tmp_so, so)  # atomic: concurrent builders leave one good file
    lib = ctypes.CDLL(str(so))
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    lib.da_mul.argtypes = [ptr, ptr, ptr, i64, i64, ptr, ptr, i64, i64, i64]
    lib.da_mul.restype = ctypes.c_int
    lib.da_mul_compact.argtypes = [ptr, ptr, ptr, i64, i64, i64, i64, ptr, ptr, ptr, i64, i64, i64]
    lib.da_mul_compact.restype = ctypes.c_int
    return lib


def _load():
    global _lib, _reason
    if _lib is None:
        with _lock:
            if _lib is None:
                raw = os.environ.get("SAFE_METARL_NATIVE", "1")
                if raw.strip().lower() in ("0", "false", "no", "off"):
                    _lib, _reason = False, f"disabled by SAFE_METARL_NATIVE={raw}"
                else:
                    try:
                        _lib, _reason = _build(), "compiled kernel loaded"
                    except Exception as exc:  # any failure to build or load: PyTorch path
                        _lib, _reason = False, f"PyTorch path: {type(exc).__name__}: {exc}"
    return _lib


def available() -> bool:
    """Whether the compiled product kernel is loaded (building it on first call)."""
    return bool(_load())


def reason() -> str:
    """Why the kernel is or is not in use (for logs and `bench`)."""
    _load()
    return _reason


def _plain(t: torch.Tensor) -> bool:
    """A plain CPU float64 tensor outside every autodiff and tracing mechanism."""
    return (
        type(t) is torch.Tensor  # no FakeTensor / functional wrapper of a traced graph
        and t.device.type == "cpu"
        and t.dtype == torch.float64
        and not t.requires_grad
        and not torch._C._functorch.is_functorch_wrapped_tensor(t)  # vmap, jacfwd, grad
    )


def usable(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Whether `mul` may take these factors: plain CPU float64 tensors, eager mode, no
    autodiff of any kind (reverse, forward-mode dual numbers, `torch.func`, JIT tracing)."""
    return (
        _plain(a)
        and _plain(b)
        and not torch.compiler.is_compiling()
        and not torch.compiler.is_exporting()
        and not torch.jit.is_tracing()
        and getattr(torch.autograd.forward_ad, "_current_level", -1) < 0
        and available()
    )


#: the largest basis given an `(M, M)` int32 lookup (4096 monomials: 64 MiB); larger bases
#: take the PyTorch path
LOOKUP_MAX = 4096


def pair_lookup(
    left: torch.Tensor, right: torch.Tensor, out_index: torch.Tensor, degrees: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, int] | None:
    """A basis's full pair table (`DABasis.mul_left`, `mul_right`, `mul_out`) in the
    kernel's form: the `(M, M)` int32 lookup of the product monomial (`-1` outside the
    table), the monomials' degrees (int32) and the truncation order; `None` above
    `LOOKUP_MAX` monomials. Build it once per basis (`DABasis` caches it)."""
    m = degrees.numel()
    if m > LOOKUP_MAX:
        return None
    if bool((degrees[1:] < degrees[:-1]).any()):
        raise ValueError("pair_lookup: the degrees must not decrease (a graded basis)")
    tab = torch.full((m * m,), -1, dtype=torch.int32)
    tab[left.to("cpu", torch.int64) * m + right.to("cpu", torch.int64)] = out_index.to(
        "cpu", torch.int32
    )
    deg = degrees.to("cpu", torch.int32).contiguous()
    return tab, deg, int(deg.max()) if m else 0


def mul(
    a: torch.Tensor,
    b: torch.Tensor,
    lookup: tuple[torch.Tensor, torch.Tensor, int],
    min_left: int = 0,
    min_right: int = 0,
) -> torch.Tensor:
    """Truncated product of coefficient tensors `a`, `b` of one shape `(*batch, M)`.

    `lookup`: the basis's pair table as [`pair_lookup`][safe_metarl.maths.da_native.pair_lookup]
    builds it; `min_left` / `min_right`: only the pairs with `deg_left >= min_left` and
    `deg_right >= min_right` (`DABasis._mul_table`'s restriction). The result has the
    shape of `a`. Call only where [`usable`][safe_metarl.maths.da_native.usable] holds.
    """
    lib = _load()
    if a.shape != b.shape:
        raise ValueError(f"da_native.mul: factors of one shape needed, got {a.shape}, {b.shape}")
    shape = a.shape
    m = shape[-1]
    # resolve_neg: a negated view's bits are read as stored (the sign is lazy)
    a2 = a.reshape(-1, m).resolve_neg().contiguous()
    b2 = b.reshape(-1, m).resolve_neg().contiguous()
    n = a2.shape[0]
    out = torch.empty_like(a2)
    if n == 0 or m == 0:
        return out.zero_().reshape(shape)
    tab, deg, order = lookup
    if tab.numel() != m * m:
        raise ValueError(f"da_native.mul: a lookup of {tab.numel()} pairs, factors of {m}")
    rc = lib.da_mul(
        a2.data_ptr(), b2.data_ptr(), out.data_ptr(), n, m,
        tab.data_ptr(), deg.data_ptr(), order, int(min_left), int(min_right),
    )  # fmt: skip
    if rc != 0:
        raise MemoryError("da_native: could not allocate the kernel's scratch buffers")
    return out.reshape(shape)


def mul_compact(
    a: torch.Tensor,
    b: torch.Tensor,
    plan: tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, int],
    min_left: int = 0,
    min_right: int = 0,
) -> torch.Tensor:
    """Truncated product of compact coefficients `a (*batch, Sa)`, `b (*batch, Sb)` (one
    batch shape) into `(*batch, So)`.

    `plan`: `(tab, deg_a, deg_b, So, K)` from the DA's product plan (`tab (Sa, Sb)` int32,
    the output column of each pair or `-1`; the degrees of the two supports). The same
    non-zero terms in the same order as [`mul`][safe_metarl.maths.da_native.mul] on the
    dense coefficients, so the results agree to the last bit. Call only where
    [`usable`][safe_metarl.maths.da_native.usable] holds.
    """
    lib = _load()
    tab, deg_a, deg_b, so, order = plan
    sa, sb = a.shape[-1], b.shape[-1]
    if a.shape[:-1] != b.shape[:-1] or tab.numel() != sa * sb:
        raise ValueError(
            f"da_native.mul_compact: factors {tuple(a.shape)}, {tuple(b.shape)} do not match "
            f"a plan of {tab.numel()} pairs"
        )
    a2 = a.reshape(-1, sa).resolve_neg().contiguous()
    b2 = b.reshape(-1, sb).resolve_neg().contiguous()
    n = a2.shape[0]
    out = torch.empty(n, so, dtype=torch.float64)
    if n == 0 or so == 0:
        return out.zero_().reshape(*a.shape[:-1], so)
    rc = lib.da_mul_compact(
        a2.data_ptr(), b2.data_ptr(), out.data_ptr(), n, sa, sb, so,
        tab.data_ptr(), deg_a.data_ptr(), deg_b.data_ptr(), order, int(min_left), int(min_right),
    )  # fmt: skip
    if rc != 0:
        raise MemoryError("da_native: could not allocate the kernel's scratch buffers")
    return out.reshape(*a.shape[:-1], so)
