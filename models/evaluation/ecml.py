"""The ECML/PKDD 2015 taxi-destination winner's model (de Brébisson et al., arXiv 1508.00021) as a peer
destination predictor, trained on the same training trips and scored on the same prefixes as procab's.

Its input: the first 5 and the last 5 positions of the trip so far (here the midpoints of the prefix's first
and last 5 segments, standardised local metres; a prefix of fewer segments repeats its ends) and embeddings
(10 numbers each) of the metadata each dataset has: the driver (taxi), the group (Porto's caller type), the
quarter-hour of the day, the weekday and the week of the year, in the trips' local time. One hidden layer of
500 ReLUs, a softmax over the cluster centres of the training destinations (mean-shift, ``MEANSHIFT_M``), and
the prediction the probability-weighted centre, trained on its distance to the true end itself (Adam, the
prefixes cut afresh each epoch at uniformly random shares of each trip; early stopping on the latest tenth of
the training trips). It is a baseline: ``procab evaluate``'s ``mlp`` row.

PyTorch and scikit-learn (mean-shift) are imported when it is fitted: ``pip install 'procab[peers]'``.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Hashable, Sequence
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from numpy.typing import NDArray

from models.evaluation.predictors import LabelledTrips
from models.maxent.destinations import SegmentIndex
from models.maxent.graph import TurnGraph
from models.maxent.progress import TRIP_FRACTIONS, prefix_end

#: points taken from each end of the prefix
ENDS = 5
#: mean-shift bandwidth over the training destinations (m; the winner's 0.001° of latitude, about 110 m)
MEANSHIFT_M = 110.0
HIDDEN = 500
EMBEDDING = 10


class PeersMissingError(RuntimeError):
    """PyTorch or scikit-learn is not installed."""


def _peers() -> tuple[Any, Any]:
    try:
        import torch
        from sklearn.cluster import MeanShift
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise PeersMissingError(
            f"the ECML winner's MLP needs PyTorch and scikit-learn ({exc.name} is missing): "
            "pip install 'procab[peers]', or leave mlp out of --models"
        ) from exc
    return torch, MeanShift


def _calendar(starts: Sequence[float] | None, n: int, zone: ZoneInfo) -> NDArray[np.int64]:
    """(n, 3) quarter-hour of the day (0–95), weekday (0–6) and ISO week (0–53) of each trip's start; zeros
    where the start is unknown."""
    out = np.zeros((n, 3), dtype=np.int64)
    for i, start in enumerate(starts if starts is not None else [float("nan")] * n):
        if start == start:
            local = dt.datetime.fromtimestamp(float(start), zone)
            out[i] = (local.hour * 4 + local.minute // 15, local.weekday(), local.isocalendar()[1])
    return out


class WinnerMLP:
    """The ECML/PKDD 2015 winner's MLP (see the module), behind the destination predictor interface: its
    posterior puts each cluster's probability on the segment nearest the cluster's centre, its best point is
    the probability-weighted centre (what it was trained to place)."""

    name = "ECML 2015 winner's MLP"
    #: ``for_trip`` takes the trip's start time (its calendar embeddings)
    takes_start = True

    def __init__(
        self,
        *,
        timezone: str = "UTC",
        epochs: int = 200,
        patience: int = 10,
        batch: int = 200,
        learning_rate: float = 1e-3,
        seed: int = 0,
    ) -> None:
        self.zone = ZoneInfo(timezone)
        self.epochs, self.patience, self.batch, self.learning_rate, self.seed = (
            epochs, patience, batch, learning_rate, seed,
        )  # fmt: skip
        self.index: SegmentIndex | None = None
        self.network_: Any = None
        self.epochs_run_ = 0

    # -- inputs ---------------------------------------------------------------------------------------------
    def _positions(self, path: NDArray[np.int64]) -> NDArray[np.float64]:
        """(4 · ENDS,) the first and last ENDS midpoints of ``path``, standardised, ends repeated when short."""
        assert self.index is not None
        xy = self.index.xy[path]
        first = xy[np.minimum(np.arange(ENDS), xy.shape[0] - 1)]
        last = xy[np.maximum(np.arange(xy.shape[0] - ENDS, xy.shape[0]), 0)]
        return ((np.vstack([first, last]) - self._mean) / self._scale).ravel()

    def _codes(self, values: Sequence[Hashable], known: dict[Hashable, int]) -> NDArray[np.int64]:
        """Embedding rows: 0 for a value not seen in training."""
        return np.array([known.get(v, 0) for v in values], dtype=np.int64)

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        torch, MeanShift = _peers()
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        network = graph.network
        self.index, self.length_m = SegmentIndex(network), network.length_m
        paths = [np.asarray(p, dtype=np.int64) for p in trips.paths]
        ends = self.index.xy[[int(p[-1]) for p in paths]]
        self._mean, self._scale = ends.mean(axis=0), float(ends.std()) or 1.0
        shift = MeanShift(bandwidth=MEANSHIFT_M, bin_seeding=True, min_bin_freq=1).fit(ends)
        self.centres_ = np.asarray(shift.cluster_centers_, dtype=np.float64)
        _, self.centre_segment_ = self.index.tree.query(self.centres_)
        self.users_ = {u: k + 1 for k, u in enumerate(dict.fromkeys(trips.users))}
        self.groups_ = {g: k + 1 for k, g in enumerate(dict.fromkeys(trips.groups))}
        meta = np.column_stack([
            self._codes(trips.users, self.users_), self._codes(trips.groups, self.groups_),
            _calendar(trips.starts, len(paths), self.zone),
        ])  # fmt: skip
        self.model_ = self._network(torch, meta)
        order = np.argsort(trips.starts) if trips.starts is not None else np.arange(len(paths))
        n_valid = max(1, len(paths) // 10) if len(paths) >= 10 else 0
        valid, train = order[len(paths) - n_valid :], order[: len(paths) - n_valid]
        fixed = [(i, f) for i in valid for f in TRIP_FRACTIONS]  # the validation prefixes stay put
        best, best_state, waited = np.inf, None, 0
        optimiser = torch.optim.Adam(self.model_.parameters(), lr=self.learning_rate)
        for epoch in range(self.epochs):
            cases = [(int(i), float(f)) for i in train for f in rng.uniform(0.05, 0.95, 4)]
            rng.shuffle(cases)
            self.model_.train()
            for start in range(0, len(cases), self.batch):
                optimiser.zero_grad()
                loss = self._loss(torch, paths, meta, ends, cases[start : start + self.batch])
                loss.backward()
                optimiser.step()
            self.epochs_run_ = epoch + 1
            if not fixed:
                continue
            self.model_.eval()
            with torch.no_grad():
                score = float(self._loss(torch, paths, meta, ends, fixed))
            if score < best - 1e-6:
                best, waited = score, 0
                best_state = {k: v.clone() for k, v in self.model_.state_dict().items()}
            else:
                waited += 1
                if waited >= self.patience:
                    break
        if best_state is not None:
            self.model_.load_state_dict(best_state)
        self.model_.eval()
        self._torch = torch

    def _network(self, torch: Any, meta: NDArray[np.int64]) -> Any:
        nn = torch.nn
        sizes = [len(self.users_) + 1, len(self.groups_) + 1, 96, 7, 54]
        centres = torch.tensor((self.centres_ - self._mean) / self._scale, dtype=torch.float32)

        class Net(nn.Module):  # type: ignore[name-defined]
            def __init__(self) -> None:
                super().__init__()
                self.embed = nn.ModuleList([nn.Embedding(s, EMBEDDING) for s in sizes])
                self.hidden = nn.Linear(4 * ENDS + EMBEDDING * len(sizes), HIDDEN)
                self.out = nn.Linear(HIDDEN, centres.shape[0])
                self.register_buffer("centres", centres)

            def forward(self, positions: Any, codes: Any) -> tuple[Any, Any]:
                embedded = [e(codes[:, k]) for k, e in enumerate(self.embed)]
                h = torch.relu(self.hidden(torch.cat([positions, *embedded], dim=1)))
                p = torch.softmax(self.out(h), dim=1)
                return p, p @ self.centres

        return Net()

    def _inputs(self, torch: Any, paths: Sequence[NDArray[np.int64]], meta: NDArray[np.int64], cases: Any) -> Any:
        positions, rows = [], []
        for i, fraction in cases:
            path = paths[i]
            positions.append(self._positions(path[: prefix_end(self.length_m, path, fraction) + 1]))
            rows.append(i)
        return (
            torch.tensor(np.array(positions), dtype=torch.float32),
            torch.tensor(meta[rows], dtype=torch.long),
        )

    def _loss(
        self, torch: Any, paths: Sequence[NDArray[np.int64]], meta: NDArray[np.int64], ends: NDArray, cases: Any
    ) -> Any:
        positions, codes = self._inputs(torch, paths, meta, cases)
        _, guess = self.model_(positions, codes)
        truth = torch.tensor((ends[[i for i, _ in cases]] - self._mean) / self._scale, dtype=torch.float32)
        return torch.sqrt(((guess - truth) ** 2).sum(dim=1) + 1e-9).mean()

    # -- predictions ----------------------------------------------------------------------------------------
    def for_trip(self, origin: int, user: Hashable, group: Hashable, start: float = float("nan")) -> _WinnerTrip:
        if self.index is None:
            raise RuntimeError(f"{self.name} is not fitted")
        codes = np.concatenate([
            self._codes([user], self.users_), self._codes([group], self.groups_),
            _calendar([start], 1, self.zone)[0],
        ])  # fmt: skip
        return _WinnerTrip(self, codes)

    def predict(self, path: NDArray[np.int64], codes: NDArray[np.int64]) -> tuple[NDArray, NDArray]:
        """(C,) cluster probabilities and the (2,) probability-weighted centre (local metres) for a prefix."""
        torch = self._torch
        with torch.no_grad():
            p, guess = self.model_(
                torch.tensor(self._positions(path)[None, :], dtype=torch.float32),
                torch.tensor(codes[None, :], dtype=torch.long),
            )
        return p.numpy()[0].astype(np.float64), guess.numpy()[0].astype(np.float64) * self._scale + self._mean


class _WinnerTrip:
    def __init__(self, model: WinnerMLP, codes: NDArray[np.int64]) -> None:
        self.model, self.codes = model, codes
        self._last: tuple[bytes, tuple[NDArray, NDArray]] | None = None

    def _predict(self, path: NDArray[np.int64]) -> tuple[NDArray, NDArray]:
        key = np.asarray(path, dtype=np.int64).tobytes()
        if self._last is None or self._last[0] != key:
            self._last = (key, self.model.predict(np.asarray(path, dtype=np.int64), self.codes))
        return self._last[1]

    def posterior(self, path: NDArray[np.int64]) -> NDArray[np.float64]:
        assert self.model.index is not None
        p, _ = self._predict(path)
        out = np.zeros(self.model.index.xy.shape[0])
        np.add.at(out, self.model.centre_segment_, p)
        return out / out.sum()

    def best_point(self, path: NDArray[np.int64], posterior: NDArray[np.float64]) -> NDArray[np.float64]:
        """(2,) the probability-weighted cluster centre: the point the model was trained to place."""
        return self._predict(path)[1]
