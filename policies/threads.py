"""One BLAS thread for inference.

A decision multiplies matrices of a few dozen rows. Spread over a BLAS library's default
thread pool (one thread per core), each product pays for waking and joining the threads
far more than for the arithmetic, and on a loaded machine a waiting thread costs a time
slice: on the 2-core CI machine the AH-SMDP forward pass at N = 50 took 12.7 ms with the
default threads and 0.10 ms with one (docs/operations.md, `benchmarks/bench_decision.py
--blas-threads`). So the inference entry points — the daemon, the simulators, evaluation,
the sweeps' workers — call `limit_blas_threads()` once; training keeps its threads.
"""

from __future__ import annotations

import logging

# Imported first: threadpoolctl limits the BLAS libraries loaded when it is called, and
# numpy's is the one inference multiplies with.
import numpy  # noqa: F401
from threadpoolctl import ThreadpoolController, threadpool_limits

log = logging.getLogger(__name__)

INFERENCE_BLAS_THREADS = 1

__all__ = ["INFERENCE_BLAS_THREADS", "blas_threads", "limit_blas_threads"]


def limit_blas_threads(threads: int = INFERENCE_BLAS_THREADS) -> threadpool_limits:
    """Cap every loaded BLAS library of this process at `threads` threads, until the
    process ends or the returned limiter's `restore_original_limits()` is called."""
    if threads < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
    limiter = threadpool_limits(limits=threads, user_api="blas")
    log.debug("BLAS limited to %d thread(s)", threads)
    return limiter


def blas_threads() -> int | None:
    """The most threads any loaded BLAS library of this process may use (None: no BLAS loaded)."""
    counts = [int(p.num_threads) for p in ThreadpoolController().select(user_api="blas").lib_controllers]
    return max(counts) if counts else None
