"""The compiled evaluators of the check's casadi graphs, built once per process and key."""

from __future__ import annotations

import logging
import os
import threading
import time

from ..compiled import RowEvaluator

logger = logging.getLogger(__name__)


#: Evaluators (and other per-model results) by key; the lock guards their first build.
_ENTRY_CACHE: dict = {}
_ENTRY_LOCK = threading.Lock()


#: JIT-compile the online model evaluation (set DEFORMOPT_JIT=0 to use casadi's interpreter).
_JIT = os.environ.get("DEFORMOPT_JIT", "1") != "0"


def _compiled(key: tuple, what: str, robot, build) -> RowEvaluator:
    """The evaluator of ``build()`` (a casadi Function), built once per ``key`` and process.

    The lock makes concurrent first calls (threads sharing a fresh checker) build it once; the
    evaluator itself is safe to share (:mod:`deformopt.compiled`).
    """
    got = _ENTRY_CACHE.get(key)
    if got is None:
        with _ENTRY_LOCK:
            got = _ENTRY_CACHE.get(key)
            if got is None:
                t0 = time.perf_counter()
                got = _ENTRY_CACHE[key] = RowEvaluator(build(), jit=_JIT)
                logger.info("%s of %s built in %.2f s (backend %s)", what, robot.name, time.perf_counter() - t0, got.backend)
    return got
