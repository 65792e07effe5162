import json

import numpy as np
import pytest

from app.io.artifacts import (
    ArtifactError,
    current_version,
    list_networks,
    load_network,
    read_metadata,
    save_network,
)
from models.network.features import turn_features
from models.network.synthetic import synthetic_city


@pytest.fixture(scope="module")
def city():
    return synthetic_city(1500, np.random.default_rng(21))[0]


def test_round_trip_is_exact(tmp_path, city):
    metadata = save_network(tmp_path, "town", city, source={"kind": "synthetic"})
    artifact = load_network(tmp_path, "town")
    assert artifact.network.version == city.version == metadata["version"]
    for name, array in city.arrays().items():
        loaded = artifact.network.arrays()[name]
        assert loaded.dtype == array.dtype, name
        np.testing.assert_array_equal(loaded, array, err_msg=name)
    assert artifact.network.driving_side == city.driving_side
    np.testing.assert_array_equal(artifact.features.values, turn_features(city).values)
    assert artifact.features.names == turn_features(city).names
    assert metadata["segments"] == city.n_segments and metadata["turns"] == city.n_turns
    assert json.loads((tmp_path / "networks" / "town" / f"{city.version}.json").read_text())["name"] == "town"


def test_versions_accumulate_and_current_moves(tmp_path, city):
    other, _ = synthetic_city(800, np.random.default_rng(22))
    save_network(tmp_path, "town", city)
    save_network(tmp_path, "town", other)
    assert current_version(tmp_path, "town") == other.version
    assert load_network(tmp_path, "town").network.version == other.version
    assert load_network(tmp_path, "town", city.version).network.version == city.version
    assert list_networks(tmp_path) == ["town"]


def test_tampered_artifact_is_refused(tmp_path, city):
    save_network(tmp_path, "town", city)
    path = tmp_path / "networks" / "town" / f"{city.version}.npz"
    with np.load(path) as stored:
        arrays = {key: stored[key] for key in stored.files}
    arrays["length_m"] = arrays["length_m"] * 1.01
    np.savez_compressed(path, **arrays)
    with pytest.raises(ArtifactError, match="does not match"):
        load_network(tmp_path, "town")


def test_missing_and_invalid_names_are_clear_errors(tmp_path, city):
    with pytest.raises(ArtifactError, match="no network named 'nowhere'"):
        load_network(tmp_path, "nowhere")
    with pytest.raises(ArtifactError, match="invalid"):
        save_network(tmp_path, "../escape", city)
    save_network(tmp_path, "town", city)
    with pytest.raises(ArtifactError, match="no version"):
        read_metadata(tmp_path, "town", "0" * 32)
    assert not list((tmp_path / "networks" / "town").glob(".*.tmp"))  # no half-written files left
