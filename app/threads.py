"""One BLAS thread per process.

procab runs its parallel work in processes (the training executors, ``procab serve --workers``, the matching
pool) and in compiled kernels; the matrix products it leaves to BLAS are small (a turn feature matrix times
θ), where BLAS's own threads only compete for the cores. On this 2-core machine two forked training workers
with two OpenBLAS threads each scored weights rows at 6.6/s against 14.5/s for one worker alone; with one
BLAS thread each, 29.9/s.
"""

from __future__ import annotations

from threadpoolctl import threadpool_limits


def single_threaded_blas() -> None:
    """Limit every BLAS library loaded in this process to one thread, from now on."""
    threadpool_limits(1, user_api="blas")
