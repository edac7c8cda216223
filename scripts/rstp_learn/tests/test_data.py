"""Dataset reader and normalisation."""
from pathlib import Path

import numpy as np
import pytest

from conftest import synthetic_demos
from rstp_learn.config import Normalisation
from rstp_learn.data import (denormalise_positions, load_demos, normalise_positions, normalise_state,
                             normalised_tensors, write_demos)


def test_normalisation_maps_bounds_to_unit_box_and_back():
    n = Normalisation()
    corners = np.array([[n.x[0], n.x[1]], [n.y[0], n.y[1]], [0.3, -0.2], [0.9, 0.1]])  # [4, 2]: like tau[4, L]
    z = normalise_positions(corners, n)
    assert np.allclose(z[0], [-1, 1]) and np.allclose(z[1], [-1, 1])
    assert np.array_equal(z[2:], corners[2:])  # cos, sin unchanged
    assert np.allclose(denormalise_positions(z, n), corners, atol=1e-12)
    s = normalise_state([n.x[0], n.y[1], 0.0], n)  # pose -> state
    assert np.allclose(s, [-1, 1, 1, 0])


def test_write_and_load_roundtrip(tmp_path):
    tau, obs = synthetic_demos(n=10, obstacle=True)
    folder = write_demos(tmp_path / "d", tau, obs)
    d = load_demos(folder, need_obstacle=True)
    assert d.tau.shape == (10, 4, 16) and d.obstacle.shape == (10, 2, 16)
    assert np.allclose(d.tau, tau, atol=2e-3)  # float16 storage
    assert len(d.manifest_sha256[0]) == 64
    t, o = normalised_tensors(d, Normalisation())
    assert t.shape == (10, 4, 16) and o.shape == (10, 2, 16)
    # two folders concatenate
    d2 = load_demos([folder, folder], need_obstacle=True)
    assert d2.count == 20


def test_static_dataset_refused_for_a_conditional_model(tmp_path):
    tau, _ = synthetic_demos(n=4)
    folder = write_demos(tmp_path / "s", tau)
    with pytest.raises(ValueError, match="obstacle"):
        load_demos(folder, need_obstacle=True)


def test_corrupt_npz_refused(tmp_path):
    tau, _ = synthetic_demos(n=4)
    folder = write_demos(tmp_path / "s", tau)
    np.savez(folder / "demos.npz", tau=(tau + 1).astype(np.float16))
    with pytest.raises(ValueError, match="sha256"):
        load_demos(folder)


REPO = Path(__file__).resolve().parents[3]


@pytest.mark.parametrize("folder,mode", [(REPO / "data/demos/static", "static"), (REPO / "data/demos/dynamic", "dynamic")])
def test_committed_datasets_load(folder, mode):
    """The datasets written by `rstp-server datagen` and committed under data/demos."""
    assert (Path(folder) / "manifest.json").exists(), f"{folder} is missing: run scripts/make-datasets.sh"
    d = load_demos(folder, need_obstacle=(mode == "dynamic"))
    assert d.manifests[0]["mode"] == mode
    assert d.tau.shape[1:] == (4, 128)
    t, o = normalised_tensors(d, Normalisation(), warn_outside=False)
    assert float(t[:, :2].abs().max()) <= 1.0
    # cos^2 + sin^2 = 1 (float16 storage)
    assert np.allclose(d.tau[:, 2] ** 2 + d.tau[:, 3] ** 2, 1.0, atol=2e-3)
    if o is not None:
        assert o.shape == (d.count, 2, 128)
