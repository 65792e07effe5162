"""Network artifacts: a road network and its turn features on disk, versioned by the network's content hash.

Layout under the data directory::

    networks/NAME/VERSION.npz    every RoadNetwork array plus ``features`` (n_turns × n_features)
    networks/NAME/VERSION.json   metadata: counts, bbox, class mix, feature names, source, import report
    networks/NAME/CURRENT        the version that ``load_network(NAME)`` returns

Files are written to a temporary name and renamed, so a reader never sees half an artifact, and an older
version stays loadable by its hash after a re-import.
"""

from __future__ import annotations

import io
import json
import os
import re
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from models.errors import ProcabError
from models.network.features import FEATURE_SET_VERSION, TurnFeatures, turn_features
from models.network.roads import ROAD_CLASSES, RoadNetwork
from models.timing.bands import TimeBands
from models.timing.model import TravelTimes, travel_times_arrays, travel_times_from_arrays

ARTIFACT_FORMAT = 1
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class ArtifactError(ProcabError):
    """A network artifact is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class NetworkArtifact:
    """A loaded artifact."""

    name: str
    network: RoadNetwork
    features: TurnFeatures
    metadata: dict[str, Any]


def validate_name(name: str) -> str:
    if not _NAME.match(name):
        raise ArtifactError(
            f"network name {name!r} is invalid: use 1–64 letters, digits, '_', '.', '-', "
            "starting with a letter or digit"
        )
    return name


def network_summary(network: RoadNetwork) -> dict[str, Any]:
    """Counts, bounding box and km per road class: what ``procab network info`` prints."""
    km_by_class = np.bincount(network.road_class, weights=network.length_m, minlength=len(ROAD_CLASSES)) / 1000.0
    return {
        "version": network.version,
        "nodes": network.n_nodes,
        "segments": network.n_segments,
        "turns": network.n_turns,
        "km": round(float(network.length_m.sum()) / 1000.0, 3),
        "bbox": [round(v, 7) for v in network.bbox],
        "driving_side": network.driving_side,
        "class_km": {name: round(float(km), 3) for name, km in zip(ROAD_CLASSES, km_by_class, strict=True) if km > 0},
        "oneway_share": round(float(network.oneway.mean()), 4),
    }


def write_atomically(path: Path, write: Any) -> None:
    """Write through ``write(handle)`` to a temporary file beside ``path``, then rename: readers never see
    half a file."""
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "wb") as handle:
            write(handle)
        os.chmod(temporary, 0o644)  # mkstemp creates 0600; artifacts are meant to be shared read-only
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def save_network(
    data_dir: Path,
    name: str,
    network: RoadNetwork,
    *,
    features: TurnFeatures | None = None,
    source: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``network`` (and its features) as the current version of ``name``; return the metadata."""
    validate_name(name)
    features = features if features is not None else turn_features(network)
    if features.values.shape[0] != network.n_turns:
        raise ArtifactError("features must have one row per turn of the network")
    directory = Path(data_dir) / "networks" / name
    directory.mkdir(parents=True, exist_ok=True)
    version = network.version
    metadata = {
        "format": ARTIFACT_FORMAT,
        "name": name,
        **network_summary(network),
        "feature_set_version": features.version,
        "feature_names": list(features.names),
        "created_at": int(time.time()),
        "source": dict(source or {}),
    }
    arrays = {**network.arrays(), "features": features.values}
    write_atomically(directory / f"{version}.npz", lambda handle: np.savez_compressed(handle, **arrays))  # type: ignore[arg-type]
    write_atomically(
        directory / f"{version}.json", lambda handle: handle.write(json.dumps(metadata, indent=2).encode())
    )
    write_atomically(directory / "CURRENT", lambda handle: handle.write(f"{version}\n".encode()))
    return metadata


def current_version(data_dir: Path, name: str) -> str:
    pointer = Path(data_dir) / "networks" / validate_name(name) / "CURRENT"
    try:
        return pointer.read_text().strip()
    except FileNotFoundError:
        known = ", ".join(list_networks(data_dir)) or "none"
        raise ArtifactError(f"no network named {name!r} in {data_dir} (known: {known})") from None


def read_metadata(data_dir: Path, name: str, version: str | None = None) -> dict[str, Any]:
    version = version or current_version(data_dir, name)
    path = Path(data_dir) / "networks" / name / f"{version}.json"
    try:
        return dict(json.loads(path.read_text()))
    except FileNotFoundError:
        raise ArtifactError(f"network {name!r} has no version {version!r}") from None


def load_network(data_dir: Path, name: str, version: str | None = None) -> NetworkArtifact:
    """Load a stored network (the current version unless ``version`` is given) and check its hash."""
    metadata = read_metadata(data_dir, name, version)
    version = metadata["version"]
    path = Path(data_dir) / "networks" / name / f"{version}.npz"
    try:
        with np.load(path, allow_pickle=False) as stored:
            arrays = {key: stored[key] for key in stored.files}
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise ArtifactError(f"{path}: cannot read network artifact ({exc})") from None
    values = arrays.pop("features")
    network = RoadNetwork(**arrays, driving_side=metadata["driving_side"])
    if network.version != version:
        raise ArtifactError(f"{path}: content hash {network.version} does not match its version {version}")
    if metadata["feature_set_version"] != FEATURE_SET_VERSION:
        # Features are derived data: rebuild them rather than serve a stale definition.
        features = turn_features(network)
    else:
        features = TurnFeatures(names=tuple(metadata["feature_names"]), values=values)
    return NetworkArtifact(name=name, network=network, features=features, metadata=metadata)


def list_networks(data_dir: Path) -> list[str]:
    root = Path(data_dir) / "networks"
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / "CURRENT").is_file())


def encode_travel_times(model: TravelTimes) -> bytes:
    """A learned travel-time model as the bytes of an .npz (stored in its database row)."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **travel_times_arrays(model))  # type: ignore[arg-type]
    return buffer.getvalue()


def decode_travel_times(blob: bytes, bands: TimeBands, network: RoadNetwork) -> TravelTimes:
    """The inverse of ``encode_travel_times`` for the network it was learned on."""
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as stored:
            arrays = {key: stored[key] for key in stored.files}
        return travel_times_from_arrays(arrays, bands, network.length_m, network.end_control)
    except (ValueError, OSError, KeyError) as exc:
        raise ArtifactError(f"cannot read a stored travel-time model ({exc})") from None
