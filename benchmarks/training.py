"""Training at scale: where a hierarchical fit's time goes, and drivers per second on Dask.

``python -m benchmarks.training [--users N] [--trips T] [--porto]``

- Simulated drivers (``--users`` × ``--trips`` on a synthetic city, planted weights): the per-user stage —
  one Newton step from the group's θ with the group's pooled Fisher information per driver
  (``models.maxent.learning.newton_from_prior``) — on a Dask ``LocalCluster`` with 1 and with 2 worker processes
  (the graph scattered once per worker), in drivers per second, the speed-up, and the same stage fitted to
  convergence per driver (the baseline: what a driver's fit cost before) on a sample, in the same run.
- ``--porto`` (needs the shared data): the same per-user stage for the Porto taxis on their matched trips,
  and the population fit with per-segment residuals, timed.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from collections.abc import Hashable, Sequence

import numpy as np

from app.jobs.executors import DaskExecutor
from benchmarks.common import report, shared_data
from models.evaluation.drivers import planted_drivers, simulate_trips
from models.maxent.graph import TurnGraph
from models.maxent.hierarchy import FitTask, newton_from_prior, pooled_fisher, run_fit_task
from models.maxent.learning import MaxEntIRL, TripData, trip_data
from models.network.features import turn_features
from models.network.synthetic import synthetic_city


def user_tasks(
    graph: TurnGraph,
    data: TripData,
    users: Sequence[Hashable],
    groups: Sequence[Hashable],
    strength: float,
    *,
    steps: int | None = 1,
    population: np.ndarray | None = None,
) -> list[FitTask]:
    """One task per driver: Newton steps from their group's θ — each group fitted here, from nothing, or
    (given the ``population`` θ) two Newton steps from it, as a training job does."""
    by_group: dict[Hashable, list[int]] = defaultdict(list)
    by_user: dict[Hashable, list[int]] = defaultdict(list)
    for i, (user, group) in enumerate(zip(users, groups, strict=True)):
        by_group[group].append(i)
        by_user[user].append(i)
    group_theta, group_fisher = {}, {}
    pooled = None if population is None else pooled_fisher(graph, data, population)
    for group, index in by_group.items():
        subset = data.subset(np.asarray(index))
        if population is None or pooled is None:
            group_theta[group] = MaxEntIRL(l2=1.0).fit(graph, subset).theta_
        else:
            group_theta[group] = newton_from_prior(graph, subset, population, 16.0, steps=2, fisher=pooled)
        group_fisher[group] = pooled_fisher(graph, subset, group_theta[group])
    tasks = []
    for index in by_user.values():
        group = groups[index[0]]
        tasks.append(
            FitTask(data.subset(np.asarray(index)), group_theta[group], strength, 100, steps, group_fisher[group])
        )
    return tasks


def dask_rate(graph: TurnGraph, tasks: list[FitTask], workers: int) -> float:
    """Drivers per second of the per-user stage on a local Dask cluster of ``workers`` processes (the
    cluster's start-up and the graph's scatter are not counted; a warm-up task per worker is)."""
    from distributed import Client, LocalCluster

    with (
        LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        with DaskExecutor(client).bind(graph) as fit_many:
            fit_many(tasks[:workers])  # every worker holds the graph and its parents' factorisations
            started = time.perf_counter()
            fit_many(tasks)
            return len(tasks) / (time.perf_counter() - started)


def per_user_figures(name: str, graph: TurnGraph, tasks: list[FitTask], baseline_sample: int) -> None:
    one = dask_rate(graph, tasks, 1)
    two = dask_rate(graph, tasks, 2)
    sample = tasks[:baseline_sample]
    started = time.perf_counter()
    for task in sample:
        run_fit_task(graph, FitTask(task.trips, task.prior, task.l2, task.max_iter))
    converged = len(sample) / (time.perf_counter() - started)
    report(
        f"{name}: per-user stage ({len(tasks):,} drivers)",
        [
            ("1 Dask worker", f"{one:,.1f} drivers/s"),
            ("2 Dask workers", f"{two:,.1f} drivers/s"),
            ("speed-up, 2 over 1", f"{two / one:.2f}×"),
            (f"baseline: fitted to convergence, in process ({len(sample)} drivers)", f"{converged:,.2f} drivers/s"),
            ("one Newton step over the baseline (2 workers)", f"{two / converged:,.0f}×"),
        ],
    )


def simulated(users: int, trips: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    network, _ = synthetic_city(3000, rng)
    graph = TurnGraph(network, turn_features(network))
    groups = max(1, users // 500)
    _, _, drivers = planted_drivers(graph, groups, max(1, users // groups), rng)
    started = time.perf_counter()
    simulated_trips = simulate_trips(graph, drivers, trips, rng)
    print(
        f"simulated {len(simulated_trips):,} trips of {len(drivers):,} drivers in {time.perf_counter() - started:.0f} s"
    )
    data = trip_data(graph, [t.segments for t in simulated_trips])
    tasks = user_tasks(graph, data, [t.user for t in simulated_trips], [t.group for t in simulated_trips], 16.0)
    per_user_figures(f"synthetic city ({network.n_segments:,} segments)", graph, tasks, 20)


def porto() -> None:
    from app.evaluation import trips_from_traces
    from app.io.osm import read_osm
    from app.io.traces import read_traces
    from models.matching.cleaning import clean_path
    from models.maxent.residuals import fit_with_residuals

    osm, csv = shared_data("porto/porto.osm.pbf"), shared_data("porto/trips_2013-07-01.csv")
    if osm is None or csv is None:
        print("Porto: skipped (the shared data is not here)")
        return
    network, _ = read_osm(osm)
    matched, _ = trips_from_traces(network, read_traces(csv, "porto").traces, group_by="CALL_TYPE")
    graph = TurnGraph(network, turn_features(network))
    data = trip_data(graph, [clean_path(network, t.path) for t in matched])
    started = time.perf_counter()
    population, delta = fit_with_residuals(graph, data)
    population_s = time.perf_counter() - started
    report("Porto: population", [("θ and per-segment residuals, 2 rounds", f"{population_s:.0f} s")])
    graph = graph.with_segment_rewards(delta)
    users, groups = [t.user for t in matched], [t.group for t in matched]
    tasks = user_tasks(graph, data, users, groups, 16.0, population=population)
    per_user_figures(f"Porto ({network.n_segments:,} segments)", graph, tasks, 10)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, default=1000)
    parser.add_argument("--trips", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--porto", action="store_true")
    args = parser.parse_args(argv)
    simulated(args.users, args.trips, args.seed)
    if args.porto:
        porto()


if __name__ == "__main__":
    main()
