"""Row-batched SX functions compiled to C on 4-row vectors: four rows per instruction on AVX2.

The online check evaluates one straight-line casadi graph (a few thousand scalar operations)
on a few hundred independent rows.  casadi's JIT compiles the graph for one row and its map
calls it row after row, so the machine's 4-wide double vectors sit idle and every
``sin``/``acos``/``atan2`` is a scalar libm call.  This module translates casadi's generated C
for one row, statement by statement, into the same statements on 4-row vectors (GCC vector
extensions), and compiles it once, in one of two builds (:func:`mode`) of the same C:

* ``"avx2"`` (x86-64 Linux with AVX2 and FMA): ``-mavx2 -mfma``, the transcendental functions
  from glibc's libmvec, four lanes per call;
* ``"portable"`` (any other machine with a GCC or Clang compiler, or ``DEFORMOPT_SIMD=portable``):
  no target flags; the compiler lowers the vector arithmetic to the target's own vectors or to
  scalars, and ``sqrt``, ``floor``, ``ceil``, ``sin``, ``cos``, ``acos``, ``atan2`` are libm
  calls lane by lane (``native/vec4.h``).  The check's compiled first pass (``check.c``) is the
  same in both, so the one refinement loop runs wherever a C compiler does.

* **The same arithmetic.** Every statement maps to the vector form of the same IEEE operation
  (``fmin``/``fmax`` keep C99's NaN rule; comparisons, ``!``, ``&&`` and ``||`` give 1.0/0.0 as
  in casadi; no fast-math, no contraction into FMA).  Only the AVX2 build's libmvec ``sin``,
  ``cos``, ``acos`` and ``atan2`` differ from scalar libm (the portable build's and casadi's), by
  at most 4 ulp (glibc's stated accuracy), far inside the feasibility check's rounding allowance
  (1e-7 relative).  Tests compare the builds with each other and with casadi.
* **Anything unexpected falls back.** A statement the translator does not know, a casadi
  version it was not tested on (:data:`CASADI_TESTED`), or no working C compiler (``$CC``, else
  ``gcc``): :func:`compile_rows` returns None and the caller uses casadi (JIT or interpreter;
  the checker then takes its step-by-step route).  Set ``DEFORMOPT_SIMD=0`` to switch the
  kernels off, ``DEFORMOPT_SIMD=portable`` to force the portable build; CI sets
  ``DEFORMOPT_EXPECT_SIMD=1`` where the AVX2 build must be on, and a test then fails if it is not.
* **Compiled once per machine.** The shared object is cached under ``DEFORMOPT_CACHE_DIR``
  (default ``$XDG_CACHE_HOME/deformopt`` or ``~/.cache/deformopt``), named by a hash of the
  source (the generated part and the shipped files), the flags and the compiler, and written
  atomically, so parallel processes (pytest workers, CLI calls) compile a kernel once between
  them.  An unwritable cache falls back to a temporary folder.
* **The C is in files.** ``deformopt/native/`` (package data): ``vec4.h``, ``check.c``,
  ``caller.c``.  What a kernel's C needs to know of the check's rows (the column of each part,
  the refinement plan's offsets) is generated as #defines from the Python definitions
  (:func:`deformopt.feasibility.bound.fused_layout`, :data:`REFINE_PARTS`), never written twice.

Data layout: inputs and outputs are row-major ``(rows, n_in)`` / ``(rows, n_out)`` arrays, as
casadi's mapped buffers, so callers fill and read either backend the same way; the trailing
inputs that are the same for every row (gains, limits, constants) are read once, from ``p``,
and broadcast.

Besides ``rows``, the kernels of the check graphs carry the check's whole first pass
(``check_all``: screen, flagged intervals, adaptive refinement, verdict), and a small CPython
extension (:func:`caller`) calls them without ctypes' per-call cost and holds two of the online
path's other loops (:func:`helpers`: the library query, the deformation's products), kept
because they shorten the whole accept path measurably (README, benchmark table).  Each has a
numpy counterpart that tests compare it with.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import pathlib
import platform
import re
import shutil
import subprocess
import tempfile

import casadi as ca

logger = logging.getLogger(__name__)

__all__ = ["compile_rows", "one_row_code", "RowKernel", "available", "mode", "MODES", "caller", "helpers", "casadi_tested", "LANES"]

#: Rows per vector: the kernel processes ``n`` rows rounded up to a multiple of this.
LANES = 4

_FLAGS = ("-O2", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared")

#: The builds of the same C (see the module docstring): per build, the compiler's target flags,
#: the libraries linked, and the #define that selects its vector functions in ``vec4.h``.
MODES = {
    "avx2": {"flags": ("-mavx2", "-mfma"), "libs": ("-lmvec", "-lm"), "define": "#define VEC4_AVX2 1\n"},
    "portable": {"flags": (), "libs": ("-lm",), "define": ""},
}

#: The C sources, shipped with the package and compiled at run time: ``vec4.h`` (the vector types
#: and helpers of every kernel), ``check.c`` (the check's first pass, in the check graphs'
#: kernels) and ``caller.c`` (the CPython extension).  A kernel's translation unit is generated:
#: its sizes and the check's row layout as #defines, then these files (:func:`source`).
NATIVE_DIR = pathlib.Path(__file__).with_name("native")

#: The numbers of parts a refinement round cuts a failing piece into (after the first cut into
#: ``m0``): the refinement plan (``FeasibilityChecker._refine_plan``) holds the de Casteljau
#: matrices (``4 parts`` x 4, row-major) for ``m0`` parts and for each of these, then every output
#: column's joint; ``check.c`` reads it at the offsets :func:`_plan_defines` generates from this.
REFINE_PARTS = (2, 3, 4)

#: casadi versions whose generated C the translator was tested on: from the first (included) to
#: the second (excluded).  With another version :func:`one_row_code` refuses (the caller uses
#: casadi's JIT), as it does for a statement it does not know.
CASADI_TESTED = ((3, 6, 0), (3, 9, 0))


def casadi_tested(version: str = ca.__version__) -> bool:
    """Whether ``version`` (casadi's, by default the installed one) is in :data:`CASADI_TESTED`."""
    try:
        v = tuple(int(part) for part in re.match(r"(\d+)\.(\d+)\.(\d+)", version).groups())
    except (AttributeError, TypeError, ValueError):
        return False
    return CASADI_TESTED[0] <= v < CASADI_TESTED[1]


def _tested_text() -> str:
    lo, hi = (".".join(map(str, v)) for v in CASADI_TESTED)
    return f">= {lo}, < {hi}"


def _plan_defines() -> str:
    """``PLAN_S<parts>(m0)``, ``PLAN_TJ(m0)`` and ``MAX_SPLIT`` for ``check.c`` and ``caller.c``:
    the offsets in the refinement plan (see :data:`REFINE_PARTS`)."""
    assert REFINE_PARTS == tuple(range(2, max(REFINE_PARTS) + 1)), "check.c cuts into 2 .. MAX_SPLIT parts"
    lines, at = [], 0
    for parts in REFINE_PARTS:
        lines.append(f"#define PLAN_S{parts}(m0) (16 * (m0) + {at})")
        at += 4 * 4 * parts
    lines += [f"#define PLAN_TJ(m0) (16 * (m0) + {at})", f"#define MAX_SPLIT {max(REFINE_PARTS)}"]
    return "\n".join(lines) + "\n"


def _check_defines(n_vars: int, n_out: int) -> "str | None":
    """The #defines of ``check.c`` for a kernel with ``n_vars`` varying inputs and ``n_out``
    outputs when it is one of the check graphs (varying inputs: a piece's 4 control points of
    ``dof`` joints and its duration; outputs laid out as
    :func:`deformopt.feasibility.bound.fused_layout`), else None (no ``check_all``)."""
    if n_vars < 5 or (n_vars - 1) % 4:
        return None
    from .feasibility.bound import fused_layout  # the one row layout (imported here: bound.py imports compiled, which imports this module)

    dof = (n_vars - 1) // 4
    lay = fused_layout(dof)
    if lay["size"] != n_out:
        return None
    cols = {"FAIL": lay["fail"], **{k.upper(): lay[k].start for k in ("bound", "limit", "speed", "neg_q_lo", "q_hi")}}
    return f"#define DOF {dof}\n" + "".join(f"#define COL_{k} {v}\n" for k, v in cols.items()) + _plan_defines()


@functools.lru_cache(maxsize=None)
def _sources_digest() -> str:
    """A hash of the shipped C sources (part of every shared object's cache key)."""
    h = hashlib.sha256()
    for path in sorted(NATIVE_DIR.glob("*.[ch]")):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


_A = r"(a\d+)"
# One casadi statement each (SX code generation writes one operation per statement).
_RULES = [
    (rf"{_A}=\({_A}([*+/-]){_A}\);", r"\1=(\2\3\4);"),
    (rf"{_A}=\((-?[0-9.]+(?:e[-+]?\d+)?)\*{_A}\);", r"\1=(\2*\3);"),
    (rf"{_A}=\(-{_A}\);", r"\1=(-\2);"),
    (rf"{_A}=casadi_sq\({_A}\);", r"\1=(\2*\2);"),
    (rf"{_A}=casadi_fmax\({_A},{_A}\);", r"\1=vfmax(\2,\3);"),
    (rf"{_A}=casadi_fmin\({_A},{_A}\);", r"\1=vfmin(\2,\3);"),
    (rf"{_A}=casadi_fabs\({_A}\);", r"\1=vfabs(\2);"),
    (rf"{_A}=\({_A}\?{_A}:0\);", r"\1=sel(\2!=ZERO,\3,ZERO);"),
    (rf"{_A}=\({_A}\?{_A}:{_A}\);", r"\1=sel(\2!=ZERO,\3,\4);"),
    (rf"{_A}=\({_A}(<=|<|==|!=){_A}\);", r"\1=sel(\2\3\4,ONE,ZERO);"),
    (rf"{_A}=\(!{_A}\);", r"\1=sel(\2==ZERO,ONE,ZERO);"),
    (rf"{_A}=\({_A}&&{_A}\);", r"\1=sel((\2!=ZERO)&(\3!=ZERO),ONE,ZERO);"),
    (rf"{_A}=\({_A}\|\|{_A}\);", r"\1=sel((\2!=ZERO)|(\3!=ZERO),ONE,ZERO);"),
    # vec4.h's vector functions: AVX instructions and libmvec, or libm lane by lane (the build)
    (rf"{_A}=(sqrt|floor|ceil|sin|cos|acos)\({_A}\);", r"\1=v\2(\3);"),
    (rf"{_A}=atan2\({_A},{_A}\);", r"\1=vatan2(\2,\3);"),
    (rf"{_A}=(-?[0-9.]+(?:e[-+]?\d+)?);", r"\1=B(\2);"),
    (rf"{_A}=casadi_nan;", r"\1=B(NAN);"),
    (rf"{_A}=casadi_inf;", r"\1=B(INFINITY);"),
]
_RULES = [(re.compile(p + "$"), r) for p, r in _RULES]
_LOAD = re.compile(rf"{_A}=arg\[0\]\? arg\[0\]\[(\d+)\] : 0;$")
_STORE = re.compile(rf"if \(res\[0\]!=0\) res\[0\]\[(\d+)\]={_A};$")


class Unsupported(ValueError):
    """casadi wrote a statement the translator does not know (the caller falls back)."""


def translate(body: str, n_vars: int) -> str:
    """The body of casadi's one-row ``casadi_f0`` as the body of the 4-row block (rows at
    ``x``, ``x + sx``, ... ; outputs at ``y``, ``y + sy``, ...)."""
    out = []
    for line in body.split("\n"):
        s = line.strip()
        if not s:
            continue
        if s.startswith("casadi_real "):
            out.append("v4d " + s[len("casadi_real ") :])
            continue
        m = _LOAD.match(s)
        if m:
            j = int(m.group(2))
            out.append(f"{m.group(1)}=(v4d){{x[{j}],x[sx+{j}],x[2*sx+{j}],x[3*sx+{j}]}};" if j < n_vars else f"{m.group(1)}=B(p[{j - n_vars}]);")
            continue
        m = _STORE.match(s)
        if m:
            k, a = m.group(1), m.group(2)
            out.append(f"y[{k}]={a}[0];y[sy+{k}]={a}[1];y[2*sy+{k}]={a}[2];y[3*sy+{k}]={a}[3];")
            continue
        for pattern, repl in _RULES:
            if pattern.match(s):
                out.append(pattern.sub(repl, s))
                break
        else:
            raise Unsupported(f"no vector form for casadi statement {s!r}")
    return "\n".join(out)


def _one_row_body(fun: ca.Function) -> str:
    if not casadi_tested():
        raise Unsupported(f"casadi {ca.__version__} is not a version the translator was tested on ({_tested_text()})")
    with tempfile.TemporaryDirectory(prefix="deformopt_gen_") as tmp:
        cwd = os.getcwd()
        try:
            os.chdir(tmp)  # casadi writes the file into the working directory
            fun.generate("rows_gen.c")
        finally:
            os.chdir(cwd)
        src = (pathlib.Path(tmp) / "rows_gen.c").read_text()
    start = src.index("static int casadi_f0(")
    body = src[src.index("{", start) + 1 :]
    return body[: body.index("return 0;")]


def source(fun: ca.Function, n_vars: int, code: "str | None" = None, build: str = "avx2") -> str:
    """C source of the kernel ``rows(n, x, sx, p, y, sy)`` of a one-input, one-output SX
    function whose first ``n_vars`` inputs vary per row (the rest come from ``p``); ``code``
    is casadi's one-row C (:func:`one_row_code`), generated when not given; ``build`` one of
    :data:`MODES`."""
    if fun.n_in() != 1 or fun.n_out() != 1 or not fun.is_a("SXFunction"):
        raise Unsupported("only one-input, one-output SX functions are translated")
    body = translate(_one_row_body(fun) if code is None else code, n_vars)
    n_out = int(fun.size1_out(0)) * int(fun.size2_out(0))
    # The check graphs also get the first pass's entry point (check.c).
    check = _check_defines(n_vars, n_out)
    return (
        f"/* generated by deformopt._native from casadi's C for one row of {fun.name()}; do not edit */\n"
        + f"#define NV {n_vars}\n#define NC {n_vars - 1}\n#define NOUT {n_out}\n"
        + MODES[build]["define"]
        + (check or "")
        + '#include "vec4.h"\n'
        + "static inline void block(const double* restrict x, long sx, const double* restrict p, double* restrict y, long sy)\n{\n"
        + body
        + "\n}\n"
        + "void rows(long n, const double* restrict x, long sx, const double* restrict p, double* restrict y, long sy)\n{\n"
        + "  for (long i = 0; i + 4 <= n; i += 4) block(x + i * sx, sx, p, y + i * sy, sy);\n}\n"
        + ('#include "check.c"\n' if check else "")
    )


def one_row_code(fun: ca.Function) -> "str | None":
    """casadi's C for one row of ``fun`` when :func:`compile_rows` can be tried with it on
    this machine (it is available and every statement has a vector form), else None."""
    if not available():
        return None
    try:
        code = _one_row_body(fun)
        source(fun, 0, code)
    except (Unsupported, ValueError, RuntimeError) as exc:
        logger.info("no SIMD kernel for %s: %s", fun.name(), exc)
        return None
    return code


def _cpu_ok() -> bool:
    if platform.system() != "Linux" or platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    try:
        flags = set()
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        return False
    return {"avx2", "fma"} <= flags


_AVAILABLE: "bool | None" = None
#: The build this process compiles kernels in (:func:`mode`); None before the first look.
_MODE: "str | None" = None


def mode() -> "str | None":
    """The build of the kernels on this machine: ``"avx2"`` (x86-64 Linux with AVX2 and FMA),
    ``"portable"`` (any other machine, or ``DEFORMOPT_SIMD=portable``), or None (no C compiler,
    or ``DEFORMOPT_SIMD=0``; also when :data:`_AVAILABLE` was set False)."""
    global _MODE
    if _AVAILABLE is False:
        return None
    if _MODE is None:
        env = os.environ.get("DEFORMOPT_SIMD", "1").strip().lower()
        if env == "0" or _compiler() is None:
            _MODE = ""
        else:
            _MODE = "portable" if env == "portable" or not _cpu_ok() else "avx2"
    return _MODE or None


def available() -> bool:
    """Whether this machine can compile and run the kernels (a C compiler, ``DEFORMOPT_SIMD``
    not 0), in either build (:func:`mode`)."""
    global _AVAILABLE
    if _AVAILABLE is None:
        _AVAILABLE = mode() is not None
    return _AVAILABLE


def _compiler() -> "str | None":
    cc = os.environ.get("CC", "gcc")
    return shutil.which(cc)


@functools.lru_cache(maxsize=None)  # one probe per process, not one per kernel
def _cache_dir() -> pathlib.Path:
    env = os.environ.get("DEFORMOPT_CACHE_DIR")
    if env:
        base = pathlib.Path(env)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = (pathlib.Path(xdg) if xdg else pathlib.Path.home() / ".cache") / "deformopt"
    base = base / "kernels"
    try:
        base.mkdir(parents=True, exist_ok=True)
        probe = base / f".probe{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
        return base
    except OSError:
        fallback = pathlib.Path(tempfile.gettempdir()) / f"deformopt-kernels-{os.getuid() if hasattr(os, 'getuid') else 0}"
        fallback.mkdir(parents=True, exist_ok=True)
        return fallback


@functools.lru_cache(maxsize=None)
def _openmp() -> bool:
    """Whether the compiler builds and links OpenMP code (the refinement's large rounds then
    run on several threads; without it the pragma is ignored and they run on one)."""
    cc = _compiler()
    try:
        with tempfile.TemporaryDirectory(prefix="deformopt_omp_") as tmp:
            c = pathlib.Path(tmp) / "omp.c"
            c.write_text("#include <omp.h>\nint f(void) { return omp_get_max_threads(); }\n")
            done = subprocess.run([cc, *_FLAGS, "-fopenmp", "-o", str(c.with_suffix(".so")), str(c)], capture_output=True, timeout=60)
        return done.returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


@functools.lru_cache(maxsize=None)  # one `cc --version` per process, not one per kernel
def _compiler_id(cc: str) -> str:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout.splitlines()[0]
    except (OSError, IndexError, subprocess.SubprocessError):
        return cc


class RowKernel:
    """A compiled kernel ``call(n, x, sx, p, y, sy)`` on row-major float64 arrays.

    ``n`` rows (a multiple of :data:`LANES`; rows beyond are not touched), row ``i`` of the
    varying inputs at ``x + i sx`` (its first ``n_vars`` entries are read), the fixed inputs
    at ``p`` (``n_in - n_vars`` entries), row ``i`` of the output at ``y + i sy``; the
    pointers are addresses (``array.ctypes.data``) and the strides counts of doubles.

    Piece graphs (varying inputs: control points and a duration) also have ``check_all`` (see
    native/check.c: the whole first pass of the check through this and two other kernels, given by
    their :attr:`rows_at`, with the refinement of failing intervals): :meth:`bind_check`.
    """

    def __init__(self, path: pathlib.Path, n_vars: int, n_out: int):
        self.path = path
        self.n_vars = n_vars
        self.n_out = n_out
        self._lib = ctypes.CDLL(str(path))
        fn = self._lib.rows
        fn.argtypes = [ctypes.c_long, ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long]
        fn.restype = None
        self.call = fn
        #: The address of ``rows`` (what another kernel's ``check_all`` calls).
        self.rows_at = ctypes.cast(fn, ctypes.c_void_p).value
        self._check = None
        if hasattr(self._lib, "check_all"):
            fc = self._lib.check_all
            fc.argtypes = [ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                           ctypes.c_long, ctypes.c_long, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long,
                           ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
            fc.restype = ctypes.c_int
            self._check = fc

    @property
    def has_check(self) -> bool:
        """Whether this kernel has ``check_all`` (piece graphs do)."""
        return self._check is not None

    def bind_check(self, screen, ps, screen_on, m0, max_sub, plan, p, dof, threads, lim, jl):
        """``check_all`` with everything but the motion bound once: ``run(K, ctrl, t, out,
        info) -> code``.  ``screen`` is the screen kernel's :attr:`rows_at` (used when
        ``screen_on``), ``ps`` and ``p`` the fixed inputs' addresses of the two kernels, ``plan``,
        ``lim`` (empty: a box torque limit) and ``jl`` float64 arrays (kept alive by ``run``);
        ``ctrl`` (K, 4, dim) and ``t`` (K + 1,) C-contiguous float64, ``out`` (K, n_out) and
        ``info`` (2,) writable ones."""
        fc = self._check
        if fc is None:
            raise ValueError(f"{self.path.name} has no check_all (not a piece graph)")
        screen_on, m0, max_sub, dof, threads = int(screen_on), int(m0), int(max_sub), int(dof), int(threads)
        extension = _extension()
        if extension:
            check, at, nc, n_out = extension.call_check, ctypes.cast(fc, ctypes.c_void_p).value, self.n_vars - 1, self.n_out
            return lambda K, ctrl, t, out, info: check(
                at, K, ctrl, t, out, screen, ps, screen_on, m0, max_sub, plan, p, dof, threads, lim, nc, n_out, jl, info)
        return lambda K, ctrl, t, out, info: fc(
            K, ctrl.ctypes.data, t.ctypes.data, out.ctypes.data, screen, ps, screen_on, m0, max_sub,
            plan.ctypes.data, p, dof, threads, lim.ctypes.data if lim.size else None, jl.ctypes.data, info.ctypes.data)


_EXTENSION = None  # the loaded module, False where it cannot be built, None before the first try


def _build(src: str, stem: str, extra: "tuple[str, ...]" = (), libs: "tuple[str, ...]" = ("-lm",)) -> "pathlib.Path | None":
    """Compile ``src`` to a shared object in the cache (once per source, flags and compiler)."""
    cc = _compiler()
    flags = (*_FLAGS, *extra)
    key = hashlib.sha256("\n".join([src, _sources_digest(), " ".join(flags), _compiler_id(cc)]).encode()).hexdigest()[:24]
    flags = (*flags, f"-I{NATIVE_DIR}")  # (where the package lives is not part of the key)
    folder = _cache_dir()
    so = folder / f"{stem}_{key}.so"
    if so.exists():
        return so
    fd, tmp_c = tempfile.mkstemp(suffix=".c", dir=folder)
    tmp_so = tmp_c[:-2] + ".so"
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(src)
        done = subprocess.run([cc, *flags, "-o", tmp_so, tmp_c, *libs], capture_output=True, text=True, timeout=600)
        if done.returncode != 0:
            logger.warning("%s did not compile; using casadi or ctypes (%s)", stem, done.stderr.strip()[:500])
            return None
        os.replace(tmp_so, so)  # atomic: a parallel process sees the old state or the whole file
        return so
    except (OSError, subprocess.SubprocessError) as exc:
        logger.warning("%s not built (%s)", stem, exc)
        return None
    finally:
        for leftover in (tmp_c, tmp_so):
            try:
                os.unlink(leftover)
            except OSError:
                pass


def _extension():
    """The CPython extension (``native/caller.c``), or False where it cannot be built."""
    global _EXTENSION
    if _EXTENSION is None:
        _EXTENSION = False
        import importlib.machinery
        import importlib.util
        import sysconfig

        name = "_deformopt_call_" + platform.python_version().replace(".", "_")
        include = sysconfig.get_paths().get("include")
        if include and (pathlib.Path(include) / "Python.h").exists():
            src = f"#define MODNAME {name}\n" + _plan_defines() + '#include "caller.c"\n'
            so = _build(src, name, (*MODES[mode() or "portable"]["flags"], f"-I{include}"))
            if so is not None:
                try:
                    loader = importlib.machinery.ExtensionFileLoader(name, str(so))
                    spec = importlib.util.spec_from_file_location(name, str(so), loader=loader)
                    module = importlib.util.module_from_spec(spec)
                    loader.exec_module(module)
                    _EXTENSION = module
                except (ImportError, OSError) as exc:
                    logger.info("the kernel caller did not load (%s); using ctypes", exc)
    return _EXTENSION


def caller():
    """The extension's kernel callers, or None where it cannot be built (or :func:`available`
    is False): ``call_rows(fn, n, x, sx, p, y, sy)`` (a kernel's ``rows`` on addresses) and
    ``call_check`` (:meth:`RowKernel.bind_check`); see ``native/caller.c``."""
    return (available() and _extension()) or None


#: ``DEFORMOPT_NATIVE_HELPERS=0`` keeps the library query and the deformation's products on their
#: numpy routes (``benchmarks/bench_backends.py`` times the accept path both ways).
_HELPERS = os.environ.get("DEFORMOPT_NATIVE_HELPERS", "1") != "0"


def helpers():
    """The extension's helpers for the online path, or None where it cannot be built (or
    :func:`available` is False, or ``DEFORMOPT_NATIVE_HELPERS=0``): ``nearest(table, idx, query,
    scale, k)`` (the library query) and ``deform(r, der, pos, opt_pos, dd, online, ctrl)`` (the
    one-segment deformation's products); see ``native/caller.c``.  Callers keep a numpy route
    for None."""
    return caller() if _HELPERS else None


def compile_rows(fun: ca.Function, n_vars: int, code: "str | None" = None, build: "str | None" = None) -> "RowKernel | None":
    """Compile ``fun`` (one input of ``n_in`` entries, one dense output) as a 4-row kernel
    whose first ``n_vars`` inputs vary per row, or None where that is not possible (the reason
    is logged); ``code`` as in :func:`source`; ``build`` one of :data:`MODES` (default: this
    machine's, :func:`mode`)."""
    build = build or mode()
    if not available() or build is None or (build == "avx2" and not _cpu_ok()):  # (AVX2 code would not run here)
        return None
    try:
        src = source(fun, n_vars, code, build)
    except (Unsupported, ValueError, RuntimeError) as exc:
        logger.info("no SIMD kernel for %s: %s", fun.name(), exc)
        return None
    so = _build(src, fun.name(), (*MODES[build]["flags"], *(("-fopenmp",) if _openmp() else ())), MODES[build]["libs"])
    if so is None:
        return None
    try:
        return RowKernel(so, n_vars, int(fun.size1_out(0)) * int(fun.size2_out(0)))
    except OSError as exc:
        logger.warning("SIMD kernel %s did not load (%s); using casadi", fun.name(), exc)
        return None
