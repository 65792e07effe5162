"""One BLAS thread per process.

procab runs its parallel work in processes (the training executors, ``procab serve --workers``, the matching
pool) and in compiled kernels; the matrix products it leaves to BLAS are small (a turn feature matrix times
θ), where BLAS's own threads only compete for the cores: forked workers with BLAS threads of their own run
slower than one worker alone (docs/benchmarks.md, "One BLAS thread per process").
"""

from __future__ import annotations

from threadpoolctl import threadpool_limits


def single_threaded_blas() -> None:
    """Limit every BLAS library loaded in this process to one thread, from now on."""
    threadpool_limits(1, user_api="blas")
