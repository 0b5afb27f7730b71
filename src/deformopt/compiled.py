"""Batched evaluation of a one-input casadi function on rows: the online path's compiled calls.

:class:`RowEvaluator` evaluates ``f: (n_in,) -> (n_out,)`` on a batch of rows ``(N, n_in) ->
(N, n_out)``.  The online check calls the model at a few hundred joint boxes per motion, and
casadi's generic call spends most of its time converting numpy <-> DM, so the evaluator binds
preallocated numpy buffers of a fixed batch size to compiled code once and then only copies rows
in and out.

Backends, in order of preference with ``jit=True``: :mod:`deformopt._native` (the graph compiled
for 4 rows per vector, where a C compiler and the casadi version allow: ``"simd"``, its AVX2
build, 4 rows per instruction on x86-64 with AVX2 and FMA, else ``"portable"``, the same C for
any GCC or Clang target), casadi's JIT (the mapped function compiled with the system C
compiler, buffers bound zero-copy with :meth:`casadi.Function.buffer`), and casadi's virtual
machine; :attr:`RowEvaluator.backend` names the one in use.  All give the same numbers up to
libm rounding (``tests/test_native.py``).  Only the translated kernels carry the check's
compiled first pass (:meth:`RowEvaluator.bind_check`).

Threads, processes and asyncio
------------------------------
An evaluator is safe to share between threads.  Everything a call writes (the input and output
buffers bound to the compiled code) is per thread (:class:`threading.local`); what is shared is
immutable after construction (the casadi functions, the fixed inputs, which are read-only
arrays) or filled once under a lock (the compiled kernels).  The views that :meth:`batch` and
:meth:`rows` return are the calling thread's buffers: valid until that thread's next call with
the same batch size, never written by another thread.  A process started by ``fork`` inherits
the parent's evaluators with copies of their buffers (nothing is shared across processes; the
kernels' shared objects stay mapped), so a forked worker may use them; it runs the check's
refinement rounds on one thread, because GNU OpenMP's thread pool does not survive ``fork``
(a child entering a parallel region its parent used would hang).  With ``spawn`` or
``forkserver`` each worker builds its own (and may use threads).  Do not fork while another
thread is compiling a kernel (its lock would stay held in the child).  asyncio runs coroutines on one thread, and executors run calls on worker
threads, so both are covered by the thread rule.
"""

from __future__ import annotations

import atexit
import copy
import logging
import os
import shutil
import tempfile
import threading

import casadi as ca
import numpy as np

from . import _native

__all__ = ["RowEvaluator", "THREADS", "JIT_FLAGS"]

logger = logging.getLogger(__name__)

#: Threads over which a large batch of rows is evaluated (DEFORMOPT_THREADS; default: up to 2 of
#: the machine's cores; 1 evaluates serially).  The result does not depend on it.
THREADS = max(1, int(os.environ.get("DEFORMOPT_THREADS", min(2, os.cpu_count() or 1))))

#: True in a process forked from the one that imported this module: GNU OpenMP's thread pool
#: does not survive ``fork`` (a child that enters a parallel region the parent used hangs), so
#: a forked child runs the check's refinement rounds on one thread.
_FORKED = False


def _after_fork_in_child() -> None:
    global _FORKED
    _FORKED = True


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)

#: C compiler flags of casadi's JIT, the backend when the translated kernels are not (a casadi
#: version or a statement the translator does not know)
#: (DEFORMOPT_JIT_FLAGS, space-separated; ``benchmarks/bench_backends.py`` compares levels).
JIT_FLAGS = tuple(os.environ.get("DEFORMOPT_JIT_FLAGS", "-O1").split())


class RowEvaluator:
    """Batched evaluation of a one-input SX function on rows ``q`` (N, n_in) -> (N, n_out).

    Parameters
    ----------
    fun : casadi.Function
        One input of shape (n_in,) (or any shape; it is read as a flat vector), one output of
        any shape, returned flattened row-major per row (as numpy reshapes it).
    jit : bool
        Compile the function (a translated kernel, AVX2 or portable, else casadi's JIT); False
        uses casadi's virtual machine.

    Notes
    -----
    :meth:`with_fixed` makes a copy whose trailing inputs are the same for every row.  Copies
    share the compiled code and nothing that a call writes; see the module docstring for what
    is safe under threads, ``fork`` and asyncio.
    """

    #: Rows per call of a mapped function: larger inputs run in chunks (a map's set-up grows
    #: with its size, so a new large size would be a latency spike).
    CHUNK = 256

    def __init__(self, fun: ca.Function, *, jit: bool = False):
        x = fun.sx_in()
        out = ca.densify(fun.call(x)[0])
        self.n_in = int(fun.size1_in(0))
        self.n_out = int(out.numel())
        name = fun.name() + "_dense"
        flat = ca.vec(out.T)  # row-major, as numpy reshapes it
        self.fun = ca.Function(name, x, [flat])
        self.backend = "vm"
        # Kernels by the number of varying inputs (the rest are fixed, see with_fixed), shared
        # by the copies; compiled on first use under the lock, cached on disk by _native.
        self._code = _native.one_row_code(self.fun) if jit else None
        self._natives: "dict | None" = None if self._code is None else {}
        self._compile_lock = threading.Lock()
        #: The build of the translated kernels (``_native.MODES``), fixed when the evaluator is made.
        self._build = _native.mode() if self._natives is not None else None
        if self._natives is not None:
            self.backend = "simd" if self._build == "avx2" else "portable"
        elif jit:
            try:
                folder = tempfile.mkdtemp(prefix="deformopt_jit_")
                atexit.register(shutil.rmtree, folder, True)
                opts = {"jit": True, "compiler": "shell", "jit_cleanup": False, "jit_options": {"flags": list(JIT_FLAGS), "directory": folder, "cleanup": False}}
                self.fun = ca.Function(name + "_jit", x, [flat], opts)
                self.backend = "jit"
            except Exception as exc:  # no working C compiler: the interpreted function is exact too
                logger.warning("JIT compilation of %s failed (%s); using the casadi virtual machine", name, exc)
        self._ops = int(self.fun.n_instructions())
        self._set_fixed(np.zeros(0))

    def _set_fixed(self, fixed: np.ndarray) -> None:
        """Fix the trailing inputs (read-only from here on) and start empty per-thread buffers."""
        fixed.flags.writeable = False
        self._fixed = fixed
        self._fixed_at = fixed.ctypes.data  # the fixed inputs' address, for the kernels
        self._local = threading.local()

    @property
    def jit(self) -> bool:
        """Whether the function runs as compiled code."""
        return self.backend != "vm"

    @property
    def n_vary(self) -> int:
        """Inputs per row that a call supplies (``n_in`` minus the fixed ones)."""
        return self.n_in - self._fixed.size

    @property
    def fixed(self) -> np.ndarray:
        """The fixed trailing inputs, read-only (empty unless made by :meth:`with_fixed`)."""
        return self._fixed

    def with_fixed(self, fixed) -> "RowEvaluator":
        """The same compiled function with the trailing inputs of every row fixed to ``fixed``.

        The fixed part is written into the (per-copy, per-thread) buffers once, so a call copies
        only the varying leading columns.  Its kernel is compiled now, not in the first
        (timed, online) call.
        """
        other = copy.copy(self)
        other._set_fixed(np.array(fixed, float).ravel())
        other.kernel()
        return other

    def kernel(self) -> "_native.RowKernel | None":
        """The translated kernel for this copy's split into varying and fixed inputs, or None."""
        if self._natives is None:
            return None
        n_vars = self.n_vary
        got = self._natives.get(n_vars, False)
        if got is False:
            with self._compile_lock:
                got = self._natives.get(n_vars, False)
                if got is False:
                    got = _native.compile_rows(self.fun, n_vars, self._code, self._build)
                    if got is None:
                        logger.warning("%s runs in casadi's virtual machine (the %s kernel failed)", self.fun.name(), self.backend)
                    self._natives[n_vars] = got
        return got

    def _slot(self, size: int):
        """This thread's (binding, run, input rows, output rows) for batches of ``size`` rows."""
        cache = getattr(self._local, "slots", None)
        if cache is None:
            cache = self._local.slots = {}
        slot = cache.get(size)
        if slot is None:
            kernel = self.kernel()
            slot = self._native_slot(kernel, size) if kernel is not None else self._casadi_slot(size)
            cache[size] = slot
        return slot

    def _casadi_slot(self, size: int):
        # Large batches are split over threads (the rows are independent, so the result does
        # not depend on it).  Starting the threads costs about as much as 200,000 operations.
        threads = THREADS > 1 and size * self._ops >= 300_000
        fm = self.fun.map(size, "thread", THREADS) if threads else self.fun.map(size)
        buf, run = fm.buffer()
        arg, res = self._buffers(size)
        buf.set_arg(0, memoryview(arg.reshape(-1)))
        buf.set_res(0, memoryview(res.reshape(-1)))
        return ((buf, fm), run, arg, res)

    def _buffers(self, size: int):
        """Input rows (size, n_in) with the fixed part written, and output rows (size, n_out);
        C order, i.e. the (n_in, size) column-major layout casadi's mapped buffers expect."""
        arg = np.zeros((size, self.n_in))
        if self._fixed.size:
            arg[:, self.n_vary :] = self._fixed
        return arg, np.zeros((size, self.n_out))

    def _native_slot(self, kernel, size: int):
        """The same buffers for the translated kernel (``size`` is a multiple of 8)."""
        arg, res = self._buffers(size)
        call, n_vars, n_in, n_out = kernel.call, kernel.n_vars, self.n_in, self.n_out
        xp, yp = arg.ctypes.data, res.ctypes.data
        pp = xp + 8 * n_vars  # the fixed inputs of the first row
        fast = _native.caller()
        if fast is not None:  # the extension's caller: ctypes costs microseconds a call
            rows, at = fast.call_rows, kernel.rows_at

            def run():
                rows(at, size, xp, n_in, pp, yp, n_out)
        else:

            def run():
                call(size, xp, n_in, pp, yp, n_out)

        return (None, run, arg, res)

    def bind_check(self, screen: "RowEvaluator", screen_on: bool, m0: int, max_sub: int,
                   plan: np.ndarray, dof: int, lim: np.ndarray, joint_limits: np.ndarray):
        """The compiled check's whole first pass (see
        :meth:`deformopt.feasibility.FeasibilityChecker.check`) with everything but the motion
        bound once: ``run(ctrl, t_grid) -> (code, rows, info)`` for C-contiguous control points
        (K, 4, dof) and grid (K + 1,); None without translated kernels (casadi's JIT or VM).

        This evaluator is the per-piece graph, ``screen`` the one-piece screen (run first when
        ``screen_on``; the refinement then starts from ``m0`` pieces of the flagged intervals),
        ``lim`` the speed-dependent torque limit's (peak, stall, slope) or empty,
        ``joint_limits`` (speed cap, q_lo, q_hi) per joint.  ``code`` is 0 (every interval
        passes; ``rows`` (K, n_out); ``info`` the worst bound/limit and 1.0 when every speed
        bound and joint range is inside ``joint_limits``), 1 (not finite), 2 (no interval, or a
        grid that does not increase), 5 (a piece cannot pass: rejected; ``rows`` holds every
        interval's row, the failing ones as refined when the refinement stopped), 6 (every
        piece passes, but an interval's reduced bound exceeds the limit at its largest speed
        bound even at the finest width: the step-by-step route may pass it) or 3 (not done: use
        the step-by-step route).  Every call allocates its own output and the C code its own
        scratch, so ``run`` is safe to share between threads.
        """
        kernel, ks = self.kernel(), screen.kernel()
        if kernel is None or ks is None or not kernel.has_check or kernel.n_vars != 4 * dof + 1:
            return None
        for a in (plan, lim, joint_limits):
            a.flags.writeable = False  # the C code reads them on every call
        calls = [kernel.bind_check(ks.rows_at, screen._fixed_at, screen_on, m0, max_sub, plan,
                                   self._fixed_at, dof, threads, lim, joint_limits) for threads in sorted({THREADS, 1})]
        n_out = self.n_out

        def run(ctrl, t_grid):
            n = ctrl.shape[0]
            out, info = np.empty((n, n_out)), np.empty(2)
            return calls[0 if _FORKED else -1](n, ctrl, t_grid, out, info), out, info

        # The call holds the addresses of the two evaluators' fixed inputs: keep them alive.
        run.fixed = (self._fixed, screen._fixed, plan, lim, joint_limits)
        return run

    def batch(self, n: int):
        """(input rows (n, n_vary) to fill, run, output rows (n, n_out)): views of this thread's
        buffers (valid until its next call of the same size), for callers that build the input
        in place; ``n <= CHUNK``."""
        if n > self.CHUNK:
            raise ValueError(f"batch of {n} rows > {self.CHUNK}: use rows() or call the evaluator")
        _, run, arg, res = self._slot(self._size(n))
        return arg[:n, : self.n_vary], run, res[:n]

    def rows(self, n: int, fill) -> np.ndarray:
        """Evaluate ``n`` rows whose input ``fill(z)`` writes into ``z`` (n, n_vary): in place
        when they fit one chunk (the output is then a view of this thread's buffer, valid until
        its next call), else chunk by chunk."""
        if n <= self.CHUNK:
            z, run, res = self.batch(n)
            fill(z)
            run()
            return res
        z = np.empty((n, self.n_vary))
        fill(z)
        return self(z)

    @staticmethod
    def _size(n: int) -> int:
        """Slot size for ``n <= CHUNK`` rows: a multiple of 8 (little wasted work, at most 32 slots)."""
        return max(8, -(-n // 8) * 8)

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """Rows ``q`` (N, n_vary) -> a new array (N, n_out)."""
        n = q.shape[0]
        width = self.n_vary
        out = np.empty((n, self.n_out))
        for s in range(0, n, self.CHUNK):
            m = min(self.CHUNK, n - s)
            _, run, arg, res = self._slot(self._size(m))
            arg[:m, :width] = q[s : s + m]
            run()
            out[s : s + m] = res[:m]
        return out
