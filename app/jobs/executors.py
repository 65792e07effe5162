"""Where a training job's per-member work runs: a local process pool (default) or a Dask cluster.

The work is any task with ``run(graph)`` (``GraphTask``): the fits (``models.maxent.learning.FitTask``) and the
held-out scoring of each fitted weights row (``app.jobs.training.scoring.ScoreTask``).

Either way the turn graph travels once, not per task: local workers are forked after the graph (and its
solver ordering) is built and share it copy-on-write; on Dask it is scattered to every worker once and the
tasks receive a reference to it.
"""

from __future__ import annotations

import multiprocessing
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import Any, Protocol

from threadpoolctl import threadpool_limits

from app.matching import default_workers
from app.threads import single_threaded_blas
from models.errors import ProcabError
from models.maxent.graph import TurnGraph

#: told the number of tasks finished so far, and how many there are, after each one finishes
OnDone = Callable[[int, int], None]


class ExecutorError(ProcabError):
    """The executor cannot be reached or is misconfigured."""


class GraphTask(Protocol):
    """A picklable unit of work on the bound graph."""

    def run(self, graph: TurnGraph) -> Any: ...


#: Runs tasks on the bound graph, anywhere, returning their results in task order. A ``RunMany`` is a
#: ``models.maxent.learning.FitMany`` when the tasks are fits.
RunMany = Callable[[Sequence[GraphTask]], list[Any]]


class Executor(Protocol):
    name: str

    def bind(self, graph: TurnGraph, on_done: OnDone | None = None) -> Any:
        """A context manager yielding a ``RunMany`` that runs tasks on ``graph``."""


_graph: TurnGraph | None = None  # the graph forked workers inherit


def _worker_start() -> None:
    single_threaded_blas()  # the pool is the parallelism: BLAS threads in each worker would oversubscribe


def _run_on_inherited_graph(task: GraphTask) -> Any:
    assert _graph is not None, "the worker was not forked from a bound executor"
    return task.run(_graph)


def _collect(futures: Sequence[Any], on_done: OnDone | None) -> list[Any]:
    """Results in task order (local or Dask futures); ``on_done`` hears of each as it finishes; the first
    failure is raised."""
    total, finished, lock = len(futures), 0, threading.Lock()

    def count(_future: Any) -> None:  # runs on the executor's threads
        nonlocal finished
        with lock:
            finished += 1
            done = finished
        if on_done is not None:
            on_done(done, total)

    for future in futures:
        future.add_done_callback(count)
    return [future.result() for future in futures]


class LocalExecutor:
    """Tasks on ``workers`` forked processes (default: one per core); 1 runs them in this process."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = default_workers() if workers is None else workers
        if self.workers < 1:
            raise ExecutorError(f"workers must be at least 1, got {self.workers}")
        self.name = f"local:{self.workers}"

    @contextmanager
    def bind(self, graph: TurnGraph, on_done: OnDone | None = None) -> Iterator[RunMany]:
        graph.ordering  # noqa: B018  (built once here, inherited by every worker)
        if self.workers == 1 or "fork" not in multiprocessing.get_all_start_methods():

            def serial(tasks: Sequence[GraphTask]) -> list[Any]:
                out = []
                for i, task in enumerate(tasks):
                    out.append(task.run(graph))
                    if on_done is not None:
                        on_done(i + 1, len(tasks))
                return out

            yield serial
            return
        global _graph
        _graph = graph
        try:
            with ProcessPoolExecutor(
                self.workers, mp_context=multiprocessing.get_context("fork"), initializer=_worker_start
            ) as pool:

                def fan_out(tasks: Sequence[GraphTask]) -> list[Any]:
                    return _collect([pool.submit(_run_on_inherited_graph, task) for task in tasks], on_done)

                yield fan_out
        finally:
            _graph = None


def _run_batch_on_scattered_graph(graph: TurnGraph, tasks: Sequence[GraphTask]) -> list[Any]:
    with threadpool_limits(1, user_api="blas"):  # a Dask worker's threads are the parallelism
        return [task.run(graph) for task in tasks]


#: Dask tasks carry batches, at least this many batches per worker thread (for balance) and at most
#: ``MAX_BATCH`` tasks each: a driver's Newton step takes milliseconds, less than a Dask task's overhead.
BATCHES_PER_THREAD = 8
MAX_BATCH = 32


class DaskExecutor:
    """Tasks on a Dask distributed cluster at ``address`` (``tcp://HOST:PORT``, or a ``distributed.Client``)."""

    def __init__(self, address: Any) -> None:
        self.address = address
        self.name = f"dask:{address}" if isinstance(address, str) else "dask"

    @contextmanager
    def bind(self, graph: TurnGraph, on_done: OnDone | None = None) -> Iterator[RunMany]:
        from distributed import Client

        owned = isinstance(self.address, str)
        try:
            client = Client(self.address, timeout="10s") if owned else self.address
        except OSError as exc:
            raise ExecutorError(f"cannot reach the Dask scheduler at {self.address}: {exc}") from None
        try:
            graph.ordering  # noqa: B018  (computed once, shipped with the graph)
            shared = client.scatter(graph, broadcast=True, hash=False)

            def fan_out(tasks: Sequence[GraphTask]) -> list[Any]:
                threads = max(1, sum(client.nthreads().values()))
                size = max(1, min(MAX_BATCH, len(tasks) // (BATCHES_PER_THREAD * threads)))
                batches = [list(tasks[i : i + size]) for i in range(0, len(tasks), size)]
                futures = [client.submit(_run_batch_on_scattered_graph, shared, b, pure=False) for b in batches]

                def done(batches_done: int, _total: int) -> None:  # progress in tasks, not batches
                    if on_done is not None:
                        on_done(min(len(tasks), batches_done * size), len(tasks))

                return [result for batch in _collect(futures, done) for result in batch]

            yield fan_out
        finally:
            if owned:
                client.close()


def executor_from(spec: str | None) -> Executor:
    """``None``/``local``/``local:N`` → a local pool; ``dask://HOST:PORT`` → that Dask scheduler."""
    if spec is None or spec == "local":
        return LocalExecutor()
    if spec.startswith("local:"):
        try:
            return LocalExecutor(int(spec.split(":", 1)[1]))
        except ValueError:
            raise ExecutorError(f"executor {spec!r}: expected local:N with N a number of processes") from None
    if spec.startswith("dask://"):
        return DaskExecutor("tcp://" + spec[len("dask://") :])
    if spec.startswith("tcp://"):
        return DaskExecutor(spec)
    raise ExecutorError(f"unknown executor {spec!r}: use local, local:N or dask://HOST:PORT")
