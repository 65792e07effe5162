"""``procab evaluate``'s outputs: ``metrics.json``, the Markdown report with the seed's tables, and the plots."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from app.evaluation.common import Evaluation
from app.evaluation.personal import signal_metrics, signal_report
from models.evaluation.scores import CALIBRATION_RADII_M, DestinationScores
from models.maxent.progress import CONFIDENCE
from models.timing.scoring import METHODS as DURATION_METHODS


def _clean(value: Any) -> Any:
    """JSON without NaN: NaN and ±inf become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def metrics_of(evaluation: Evaluation) -> dict[str, Any]:
    """The numbers of the report, JSON-ready."""
    frequent = evaluation.frequent
    data: dict[str, Any] = {
        "meta": evaluation.meta,
        "routes": {s.name: {**s.summary(), "no_route": s.no_route} for s in evaluation.routes},
        "destinations": {s.name: s.summary() for s in evaluation.destinations},
        "seconds": {name: round(v, 2) for name, v in evaluation.seconds.items()},
        "fitted": evaluation.fitted,
    }
    if frequent is not None and frequent.any():
        data["routes_frequent_users"] = {s.name: s.summary(frequent) for s in evaluation.routes}
    if evaluation.signal is not None:
        data["driver_signal"] = signal_metrics(evaluation.signal, evaluation.dropoffs)
    if evaluation.durations:
        data["durations"] = {
            f"{fraction:g}": {
                "trips": len(scores.total_s),
                "rmsle": {name: round(scores.rmsle(name), 4) for name in DURATION_METHODS} if scores.total_s else {},
                "remaining_interval_10_90_coverage": round(scores.coverage(), 3) if scores.total_s else None,
            }
            for fraction, scores in evaluation.durations.items()
        }
    return _clean(data)


def _percent(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.2f}%"


def _number(value: float | None, digits: int = 2) -> str:
    return "N/A" if value is None else f"{value:.{digits}f}"


TRIVIAL_ROUTES = ("Fastest (free-flow time)",)
TRIVIAL_DESTINATIONS = ("Current position (trivial)", "Dead reckoning (trivial)")


def _bold(text: str, loses: bool) -> str:
    return f"**{text}**" if loses else text


def _route_table(rows: dict[str, dict[str, Any]], names: Iterable[str], first: str) -> list[str]:
    """Rows of the route tables; a model's match or ≥ 90 % share in bold where the trivial answer (the
    fastest route) does better."""
    trivial = [rows[name] for name in TRIVIAL_ROUTES if name in rows]
    best = {
        key: max((row[key] for row in trivial if row[key] is not None), default=None)
        for key in ("matching", "match_90")
    }

    def loses(name: str, key: str) -> bool:
        value = rows[name][key]
        return name not in TRIVIAL_ROUTES and value is not None and best[key] is not None and value < best[key]

    lines = [f"| {first} | Matching | 90% Match | Log Prob | Turn accuracy |", "|---|---:|---:|---:|---:|"]
    for name in names:
        row = rows[name]
        lines.append(
            f"| {name} | {_bold(_percent(row['matching']), loses(name, 'matching'))} | "
            f"{_bold(_percent(row['match_90']), loses(name, 'match_90'))} | "
            f"{_number(row['log_probability'])} | {_percent(row['turn_accuracy'])} |"
        )
    return lines


def _destination_table(rows: dict[str, dict[str, Any]], key: str, lower_is_better: bool, digits: int) -> list[str]:
    """One destination table (a row per model, a column per trip fraction); a model's value in bold where a
    trivial answer does better at that fraction."""
    trivial = [rows[name][key] for name in TRIVIAL_DESTINATIONS if name in rows]
    lines = []
    for name, row in rows.items():
        cells = []
        for c, value in enumerate(row[key]):
            others = [t[c] for t in trivial if t[c] is not None]
            if value is None or not others or name in TRIVIAL_DESTINATIONS:
                loses = False
            else:
                loses = value > min(others) if lower_is_better else value < max(others)
            text = _number(value, digits) if lower_is_better else _percent(value)
            cells.append(_bold(text, loses))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _period_line(meta: dict[str, Any]) -> str:
    periods = meta.get("periods") or {}
    if periods.get("gap_s") is None:
        return "- Trip times: not known"

    def when(t: float) -> str:
        return time.strftime("%Y-%m-%d %H:%M", time.gmtime(t))

    return (
        f"- Training trips start {when(periods['train_first'])} – {when(periods['train_last'])} UTC, test trips "
        f"{when(periods['test_first'])} – {when(periods['test_last'])} UTC: the first test trip starts "
        f"{periods['gap_s'] / 60:.1f} min after the last training trip"
    )


def _destination_tables(destinations: dict[str, dict[str, Any]], fractions: list[float]) -> list[str]:
    """The destination error tables, one per measure, against the share of the trip seen."""
    header = "| Model | " + " | ".join(f"{round(100 * f)}%" for f in fractions) + " |"
    rule = "|---|" + "---:|" * len(fractions)
    tables = (
        ("top1_km", "Destination prediction error (km, top-1 place)", True, 2),
        (
            "point_km",
            "Destination prediction error (km, best single point: the posterior's geometric median; "
            "with trip progress pulled toward the car, as served)",
            True,
            2,
        ),
        ("expected_km", "Destination prediction error (km, probability-weighted)", True, 2),
        ("top1_within_0.5km", "Share of trips whose top-1 place is within 0.5 km of the true end", False, 2),
        ("top1_within_1km", "Share of trips whose top-1 place is within 1 km of the true end", False, 2),
    )
    lines: list[str] = []
    for key, title, lower_is_better, digits in tables:
        lines += [
            f"## {title}, against the share of the trip seen",
            "",
            header,
            rule,
            *_destination_table(destinations, key, lower_is_better, digits),
            "",
        ]
    return lines


def _calibration_tables(destinations: dict[str, dict[str, Any]], fractions: list[float]) -> list[str]:
    """Per radius: the posterior's mean mass within it of the best point against the share of test trips that
    end there, per fraction (models only: a trivial answer puts all its mass on one point)."""
    models = {name: row for name, row in destinations.items() if name not in TRIVIAL_DESTINATIONS}
    if not models:
        return []
    lines: list[str] = []
    for radius in next(iter(models.values()))["calibration"]:
        lines += [
            f"## Calibration within {float(radius):g} m of the best single point: the posterior's mass there / "
            "the share of trips that end there",
            "",
            "| Model | " + " | ".join(f"{round(100 * f)}%" for f in fractions) + " |",
            "|---|" + "---:|" * len(fractions),
        ]
        for name, row in models.items():
            pairs = zip(row["calibration"][radius]["predicted"], row["calibration"][radius]["observed"], strict=True)
            lines.append(f"| {name} | " + " | ".join(f"{100 * p:.0f} / {100 * o:.0f} %" for p, o in pairs) + " |")
        lines.append("")
    return [*lines, "![calibration](calibration.png)", ""]


def _next_turn_lines(destinations: dict[str, dict[str, Any]]) -> list[str]:
    """Next-turn accuracy with the destination unknown (what predictions and live trips serve), per model that
    predicts turns; Table 2's turn accuracy knows the destination."""
    rows = [(name, row["turn_accuracy"]) for name, row in destinations.items() if row.get("turn_accuracy") is not None]
    if not rows:
        return []
    return [
        "## Next turn with the destination unknown",
        "",
        "At every junction of a test trip with a choice, the most likely next segment given the trip so far, "
        "marginal over the destination posterior (as predictions and live trips serve it).",
        "",
        "| Model | Turn accuracy |",
        "|---|---:|",
        *(f"| {name} | {_percent(value)} |" for name, value in rows),
        "",
    ]


def _progress_lines(fitted: dict[str, Any]) -> list[str]:
    """How the trip-progress row's pull was chosen, when it ran."""
    progress = fitted.get("trip_progress")
    if not progress:
        return []
    held = progress["held_out"]
    stretches = [key[len("worst_at_") : -len("_m")] for key in held if key.startswith("worst_at_")]
    tried = ", ".join(f"{s} m: {held[f'worst_at_{s}_m']:.2f} (bound {held[f'bound_at_{s}_m']:.2f})" for s in stretches)
    return [
        "Trip progress: the best guess moves toward the car by q(d), the chance that the trip ends within "
        f"**{progress['stretch_m']:g} m** more after d metres; the stretch is chosen on held-out training trips "
        "as the shortest whose worst ratio to the current position's error over the fractions stays ≤ 1 with "
        f"{CONFIDENCE:.0%} confidence (a bootstrap of the held-out trips). Worst ratio per stretch tried: {tried}.",
        "",
    ]


def _duration_table(durations: dict[str, Any]) -> list[str]:
    """The trip-duration table (RMSLE by share of the trip's time), when timed trips were scored."""
    if not durations:
        return []
    shares = list(durations)
    lines = [
        "## Trip duration from part of the trip (RMSLE of the total time; lower is better)",
        "",
        "Each timed test trip cut at a share of its time; every method predicts its total time (ECML/PKDD 2015's "
        "second task). Trivial rows: the training trips' times, elapsed × distance ratio, posted speeds.",
        "",
        "| Method | " + " | ".join(f"{round(100 * float(f))}%" for f in shares) + " |",
        "|---|" + "---:|" * len(shares),
    ]
    for name in DURATION_METHODS:
        values = [durations[f]["rmsle"].get(name) for f in shares]
        best = [min(durations[f]["rmsle"].values()) for f in shares]
        cells = [
            "–" if v is None else (f"**{v:.3f}**" if v == b else f"{v:.3f}") for v, b in zip(values, best, strict=True)
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return [
        *lines,
        "| trips | " + " | ".join(str(durations[f]["trips"]) for f in shares) + " |",
        "| procab's 10–90 % interval of the remaining time: coverage | "
        + " | ".join(_percent(durations[f]["remaining_interval_10_90_coverage"]) for f in shares)
        + " |",
        "",
    ]


def report_markdown(data: dict[str, Any]) -> str:
    """``report.md``: the seed's tables, filled in."""
    meta = data["meta"]
    routes = data["routes"]
    markov = [name for name in routes if name.startswith("Markov-")]
    others = [name for name in routes if name not in markov]
    maxent = [name for name in others if name.startswith("MaxEnt") or name.startswith("Oracle")]
    lines = [
        f"# procab evaluation — {meta.get('source', 'trips')}",
        "",
        f"- Network: {meta['network']['segments']:,} segments, {meta['network']['turns']:,} turns"
        + (f" ({meta['network_name']})" if meta.get("network_name") else ""),
        f"- Split: **{meta['config']['split']}**, seed {meta['config']['seed']}: {meta['train_trips']:,} training "
        f"trips ({meta['train_users']:,} drivers), {meta['test_trips']:,} test trips ({meta['test_users']:,} drivers)",
        _period_line(meta),
        f"- Written by `{meta.get('command', 'procab evaluate')}`",
        *(f"- Left out: {line}" for line in meta.get("skipped", [])),
        "- **Bold**: a model that does worse than a trivial answer (the fastest route; the current position or "
        "dead reckoning for destinations) on that measure.",
        "",
        "## Table 2 — route prediction",
        "",
        "Matching: the share of the true path's length the predicted route covers (mean over test trips). "
        "90% Match: the share of test trips matched at least 90 %. Log Prob: mean log-probability of the true "
        "path (probabilistic models). Turn accuracy: the most likely next segment at every junction of the true "
        "path with a choice, given the path so far and the destination.",
        "",
        *_route_table(routes, others, "Model"),
        "",
        "## Table 3 — Markov models by destination grid, travel time and MaxEnt",
        "",
        "Markov-k (N×N): next segment given the last k segments and the destination's cell in an N×N grid over "
        "the map (1×1 = no destination).",
        "",
        *_route_table(routes, [*markov, others[0], *maxent], "Model"),
        "",
    ]
    if "routes_frequent_users" in data:
        frequent = data["routes_frequent_users"]
        chosen = [name for name in frequent if name.startswith(("MaxEnt", "Oracle", "Fastest"))]
        count = next(iter(frequent.values()))["trips"]
        lines += [
            f"## Drivers with ≥ {meta['config']['frequent_user_trips']} training trips ({count:,} test trips)",
            "",
            *_route_table(frequent, chosen, "Model"),
            "",
        ]
    if "driver_signal" in data:
        lines += signal_report(data["driver_signal"], meta["config"]["signal_min_trips"])
    lines += _destination_tables(data["destinations"], meta["config"]["fractions"])
    lines += _progress_lines(data.get("fitted") or {})
    lines += _calibration_tables(data["destinations"], meta["config"]["fractions"])
    lines += _next_turn_lines(data["destinations"])
    lines += _duration_table(data.get("durations") or {})
    lines += [
        "![destination error](destination_error.png)",
        "",
        "![route match](route_match.png)",
        "",
        "## Time per model (fit and score, seconds)",
        "",
        "| Model | Seconds |",
        "|---|---:|",
        *(f"| {name} | {seconds:.1f} |" for name, seconds in data["seconds"].items()),
        "",
    ]
    return "\n".join(lines)


def write_plots(evaluation: Evaluation, out: Path) -> list[Path]:
    """``destination_error.png`` (error against trip fraction, per model) and ``route_match.png`` (the
    distribution of route match per model, as the share of trips matched at least x)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    figure, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for destination in evaluation.destinations:
        fractions = 100 * np.array(destination.fractions)
        axes[0].plot(fractions, destination.top1_km.mean(axis=0), marker="o", label=destination.name)
        axes[1].plot(fractions, destination.expected_km.mean(axis=0), marker="o", label=destination.name)
    for axis, title in zip(axes, ("top-1 place", "probability-weighted"), strict=True):
        axis.set_title(f"Destination error ({title})")
        axis.set_xlabel("share of the trip seen (%)")
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("error (km)")
    axes[1].legend(fontsize=8)
    figure.tight_layout()
    path = out / "destination_error.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    written.append(path)

    models = [d for d in evaluation.destinations if d.name not in TRIVIAL_DESTINATIONS]
    if models:
        written.append(_reliability_plot(plt, models, out))

    figure, axis = plt.subplots(figsize=(7.5, 4.5))
    thresholds = np.linspace(0.0, 1.0, 101)
    for scores in evaluation.routes:
        if scores.name.startswith("Markov-") and not scores.name.endswith(("(1x1)", "(10x10)")):
            continue  # one unconditioned and one conditioned Markov curve per order keep the plot readable
        share = [(scores.match >= x - 1e-12).mean() for x in thresholds]
        axis.plot(100 * thresholds, 100 * np.array(share), label=scores.name)
    axis.set_xlabel("route match at least (%)")
    axis.set_ylabel("test trips (%)")
    axis.set_title("Route match distribution")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7)
    figure.tight_layout()
    path = out / "route_match.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    written.append(path)
    return written


def _reliability_plot(plt: Any, models: list[DestinationScores], out: Path) -> Path:
    """``calibration.png``: per radius, the share of trips ending within it of the best point against the
    posterior's mass there, in bins of that mass (pooled over fractions); the diagonal is perfect."""
    figure, axes = plt.subplots(1, len(CALIBRATION_RADII_M), figsize=(5 * len(CALIBRATION_RADII_M), 4.4))
    for r, (axis, radius) in enumerate(zip(np.atleast_1d(axes), CALIBRATION_RADII_M, strict=True)):
        axis.plot([0, 100], [0, 100], color="0.6", linestyle="--", linewidth=1)
        for scores in models:
            mean, share, count = scores.reliability(r)
            used = count >= 10
            axis.plot(100 * mean[used], 100 * share[used], marker="o", label=scores.name)
        axis.set_title(f"Within {radius:g} m of the best point")
        axis.set_xlabel("posterior's mass there (%)")
        axis.set_ylabel("trips that end there (%)")
        axis.grid(alpha=0.3)
    np.atleast_1d(axes)[-1].legend(fontsize=7)
    figure.tight_layout()
    path = out / "calibration.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def write_report(evaluation: Evaluation, out: Path) -> list[Path]:
    """Write ``metrics.json``, ``report.md`` and the plots into ``out`` (created); returns the files."""
    out.mkdir(parents=True, exist_ok=True)
    data = metrics_of(evaluation)
    metrics = out / "metrics.json"
    metrics.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    report = out / "report.md"
    report.write_text(report_markdown(data), encoding="utf-8")
    return [report, metrics, *write_plots(evaluation, out)]
