"""How far the trip has come: the chance that it ends within the next stretch, from how far trips drive.

Eq. 15's posterior knows where the car is but not how much of its trip is behind it: near the end it still
spreads its mass over long continuations, and "the trip ends where the car is now" beats its best guess. The
survival of training trips' driven lengths, S(d) = P(L > d), gives the hazard of ending within ``stretch_m``
more, q(d) = (S(d) − S(d + stretch)) / S(d) (Kaplan–Meier without censoring: every training trip ended), and
``toward_car`` mixes that much of a point mass at the car into the posterior, so its best guess (the geometric
median) is pulled toward the car exactly as much as the hazard says.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


class TripProgress:
    """Ending-soon probabilities from (n,) training trips' driven lengths ``lengths_m``."""

    def __init__(self, lengths_m: NDArray[np.float64], *, stretch_m: float = 500.0) -> None:
        if not stretch_m > 0.0:
            raise ValueError("stretch_m must be positive")
        self.lengths_m = np.sort(np.asarray(lengths_m, dtype=np.float64))
        self.stretch_m = float(stretch_m)

    def survival(self, driven_m: float) -> float:
        """S(d): the share of training trips longer than ``driven_m`` (add-one smoothed: never 0)."""
        n = self.lengths_m.shape[0]
        longer = n - int(np.searchsorted(self.lengths_m, driven_m, side="right"))
        return (longer + 1.0) / (n + 1.0)

    def ending_soon(self, driven_m: float) -> float:
        """q(d) = P(L ≤ d + stretch | L > d), in [0, 1)."""
        now = self.survival(driven_m)
        return max(0.0, (now - self.survival(driven_m + self.stretch_m)) / now)


def toward_car(posterior: NDArray[np.float64], current: int, ending_soon: float) -> NDArray[np.float64]:
    """(m,) (1 − q) · posterior + q · δ(current): the trip ends at the car's segment with probability q."""
    out = (1.0 - ending_soon) * np.asarray(posterior, dtype=np.float64)
    out[current] += ending_soon
    return out
