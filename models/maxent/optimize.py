"""A projected L-BFGS minimiser whose line search treats +∞ as "step too long".

SciPy's L-BFGS-B ends the run at the first trial point where the objective is +∞, and the MaxEnt loss is
+∞ wherever θ makes Z diverge — a region the first long steps often reach. This minimiser backtracks out of
it instead, so every accepted iterate has a finite loss. Box bounds are handled by projection with an active
set (variables held at a bound by their gradient do not move), which is all the learners need.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class MinimizeResult:
    x: NDArray[np.float64]
    fun: float
    n_iter: int
    n_evaluations: int
    converged: bool
    message: str


def _wolfe_step(
    fun: Callable[[NDArray[np.float64]], tuple[float, NDArray[np.float64]]],
    x: NDArray[np.float64],
    f: float,
    g: NDArray[np.float64],
    direction: NDArray[np.float64],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    c1: float = 1e-4,
    c2: float = 0.9,
) -> tuple[NDArray[np.float64] | None, float, NDArray[np.float64], int]:
    """A step along ``direction`` (projected onto the box) meeting the strong Wolfe conditions, by
    extrapolation and bisection (Nocedal & Wright, Alg. 3.5–3.6). A non-finite loss counts as too far.
    Returns (point, loss, gradient, evaluations); point is None when no decrease was found."""
    slope0 = float(g @ direction)
    evaluations = 0
    best: tuple[NDArray[np.float64] | None, float, NDArray[np.float64]] = (None, f, g)

    def at(step: float) -> tuple[NDArray[np.float64], float, NDArray[np.float64], float]:
        nonlocal evaluations, best
        point = np.clip(x + step * direction, lo, hi)
        value, gradient = fun(point)
        evaluations += 1
        if math.isfinite(value) and value < best[1] and value <= f + c1 * float(g @ (point - x)):
            best = (point, value, gradient)
        return point, value, gradient, float(gradient @ direction) if math.isfinite(value) else math.nan

    def sufficient(point: NDArray[np.float64], value: float) -> bool:
        return math.isfinite(value) and value <= f + c1 * float(g @ (point - x))

    low, low_value = 0.0, f
    high = math.inf
    step = 1.0
    for _ in range(40):
        point, value, gradient, slope = at(step)
        if not sufficient(point, value) or (value >= low_value and step > 0 and low > 0):
            high = step
        elif abs(slope) <= -c2 * slope0:
            return point, value, gradient, evaluations
        elif slope >= 0:
            high = step
        else:
            low, low_value = step, value
        if high == math.inf:
            step *= 2.0  # still descending steeply: extrapolate
        else:
            step = 0.5 * (low + high)
            if high - low < 1e-12 * max(high, 1.0):
                break
    return best[0], best[1], best[2], evaluations


def minimize_lbfgs(
    fun: Callable[[NDArray[np.float64]], tuple[float, NDArray[np.float64]]],
    x0: NDArray[np.float64],
    *,
    lower: NDArray[np.float64] | None = None,
    upper: NDArray[np.float64] | None = None,
    max_iter: int = 200,
    gtol: float = 1e-6,
    ftol: float = 1e-10,
    memory: int = 10,
    callback: Callable[[int, NDArray[np.float64], float], None] | None = None,
) -> MinimizeResult:
    """Minimise ``fun`` (value and gradient) from ``x0`` (finite there) within [lower, upper].

    Stops when the projected gradient's max-norm is below ``gtol``, when the loss improves by less than
    ``ftol`` (relative) over an iteration, or after ``max_iter`` iterations.
    """
    n = x0.shape[0]
    lo = np.full(n, -np.inf) if lower is None else np.asarray(lower, dtype=np.float64)
    hi = np.full(n, np.inf) if upper is None else np.asarray(upper, dtype=np.float64)
    x = np.clip(np.asarray(x0, dtype=np.float64), lo, hi)
    f, g = fun(x)
    evaluations = 1
    if not math.isfinite(f):
        raise ValueError("the objective must be finite at the starting point")
    s_list: list[NDArray[np.float64]] = []
    y_list: list[NDArray[np.float64]] = []

    def projected_gradient(x: NDArray[np.float64], g: NDArray[np.float64]) -> NDArray[np.float64]:
        pg = g.copy()
        pg[(x <= lo) & (g > 0)] = 0.0
        pg[(x >= hi) & (g < 0)] = 0.0
        return pg

    for iteration in range(1, max_iter + 1):
        pg = projected_gradient(x, g)
        if np.max(np.abs(pg)) <= gtol:
            return MinimizeResult(x, f, iteration - 1, evaluations, True, "projected gradient below gtol")
        free = pg != 0.0
        # Two-loop recursion on the free variables.
        q = np.where(free, g, 0.0)
        alphas = []
        for s, y in zip(reversed(s_list), reversed(y_list), strict=True):
            rho = 1.0 / float(y @ s)
            a = rho * float(s @ q)
            alphas.append(a)
            q = q - a * y
        if s_list:
            q *= float(s_list[-1] @ y_list[-1]) / float(y_list[-1] @ y_list[-1])
        else:
            q /= max(float(np.linalg.norm(q)), 1.0)  # a cautious first step
        for (s, y), a in zip(zip(s_list, y_list, strict=True), reversed(alphas), strict=True):
            rho = 1.0 / float(y @ s)
            b = rho * float(y @ q)
            q = q + (a - b) * s
        direction = -np.where(free, q, 0.0)
        slope = float(g @ direction)
        if slope >= 0.0:  # not a descent direction: restart from steepest descent
            s_list.clear()
            y_list.clear()
            direction = -pg / max(float(np.linalg.norm(pg)), 1.0)
            slope = float(g @ direction)
        found = _wolfe_step(fun, x, f, g, direction, lo, hi)
        evaluations += found[3]
        if found[0] is None:
            return MinimizeResult(x, f, iteration - 1, evaluations, False, "line search found no decrease")
        candidate, f_new, g_new = found[0], found[1], found[2]
        s_vec = candidate - x
        y_vec = g_new - g
        if float(s_vec @ y_vec) > 1e-12 * float(np.linalg.norm(s_vec) * np.linalg.norm(y_vec)):
            s_list.append(s_vec)
            y_list.append(y_vec)
            if len(s_list) > memory:
                s_list.pop(0)
                y_list.pop(0)
        improvement = f - f_new
        x, f, g = candidate, f_new, g_new
        if callback is not None:
            callback(iteration, x, f)
        if improvement <= ftol * max(abs(f), 1.0):
            converged = np.max(np.abs(projected_gradient(x, g))) <= max(gtol, 1e3 * gtol)
            return MinimizeResult(x, f, iteration, evaluations, bool(converged), "loss stopped improving")
    return MinimizeResult(x, f, max_iter, evaluations, False, "iteration budget spent")
