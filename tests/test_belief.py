"""VolumetricBelief against a brute-force reference: a Python dict of log-odds per voxel."""

import math
from collections import defaultdict

import numpy as np
import pytest

from belief import VolumetricBelief
from mosmap_common import DataError
from tests.ring_sensor import assert_plateau, ring_drive


class DictBelief:
    """The belief rules written the slow, obvious way."""

    def __init__(self, voxel_size: float, max_range: float):
        self.voxel_size, self.max_range = voxel_size, max_range
        self.log_odds: dict[tuple[int, int, int], float] = {}

    def voxel(self, p) -> tuple[int, int, int]:
        return tuple(math.floor(c / self.voxel_size) for c in p)

    def update(self, points, logits):
        hits = defaultdict(list)
        for p, logit in zip(points, logits, strict=True):
            hits[self.voxel(p)].append(logit)
        for v, values in hits.items():
            self.log_odds[v] = self.log_odds.get(v, 0.0) + sum(values) / len(values)

    def query(self, points):
        return np.array([self.log_odds.get(self.voxel(p), 0.0) for p in points])

    def prune(self, center):
        for v in list(self.log_odds):
            c = (np.array(v) + 0.5) * self.voxel_size
            if np.linalg.norm(c - center) >= self.max_range:
                del self.log_odds[v]


def random_scan(rng, n, center, spread):
    """Points clustered so that many share voxels (several per voxel and repeated across updates)."""
    return center + np.round(rng.normal(0, spread, (n, 3)), 1)


def assert_same(belief: VolumetricBelief, ref: DictBelief):
    centers, log_odds = belief.voxels()
    assert len(belief) == len(ref.log_odds) == centers.shape[0]
    got = {ref.voxel(c): lo for c, lo in zip(centers, log_odds, strict=True)}
    assert got.keys() == ref.log_odds.keys()
    for v, lo in ref.log_odds.items():
        assert got[v] == pytest.approx(lo, abs=1e-9)


def test_update_query_prune_match_dict_reference_over_a_drive():
    rng = np.random.default_rng(1)
    belief, ref = VolumetricBelief(voxel_size=0.25, max_range=6.0), DictBelief(0.25, 6.0)
    for step in range(25):
        center = np.array([0.5 * step, 0.1 * step, 0.0])
        points = random_scan(rng, 3000, center, 3.0)
        logits = rng.normal(0, 2, points.shape[0])
        belief.update(points, logits)
        ref.update(points, logits)
        probe = np.concatenate([points[:500], random_scan(rng, 500, center, 6.0)])
        np.testing.assert_allclose(belief.query(probe), ref.query(probe), atol=1e-9)
        belief.prune(center)
        ref.prune(center)
        assert_same(belief, ref)


def test_duplicates_in_one_update_count_once_with_their_mean():
    belief = VolumetricBelief(voxel_size=1.0)
    points = np.array([[0.1, 0.1, 0.1], [0.9, 0.2, 0.5], [0.5, 0.5, 0.5], [5.5, 0.5, 0.5]])
    belief.update(points, np.array([1.0, 2.0, 6.0, -1.0]))
    belief.update(points[:1], np.array([4.0]))
    np.testing.assert_allclose(belief.query(points), [3.0 + 4.0, 7.0, 7.0, -1.0])


def test_unknown_voxels_read_zero_and_growth_keeps_values():
    rng = np.random.default_rng(2)
    belief = VolumetricBelief(voxel_size=0.1)
    points = rng.uniform(-50, 50, (200_000, 3))
    logits = rng.normal(size=points.shape[0])
    belief.update(points, logits)
    assert len(belief) == np.unique(np.floor(points / 0.1), axis=0).shape[0]
    np.testing.assert_allclose(belief.query(points[:1000]), logits[:1000])
    assert (belief.query(points[:1000] + 1000.0) == 0).all()


def test_negative_coordinates_use_floor_voxels():
    belief = VolumetricBelief(voxel_size=0.5)
    belief.update(np.array([[-0.1, -0.1, -0.1]]), np.array([2.0]))
    assert belief.query(np.array([[-0.4, -0.4, -0.4], [0.1, 0.1, 0.1]])).tolist() == [2.0, 0.0]
    centers, _ = belief.voxels()
    np.testing.assert_allclose(centers, [[-0.25, -0.25, -0.25]])


def test_prune_measures_voxel_centre_and_drops_at_exactly_max_range():
    belief = VolumetricBelief(voxel_size=1.0, max_range=10.0)
    belief.update(np.array([[8.9, 0.2, 0.2], [9.9, 0.2, 0.2], [10.2, 0.2, 0.2]]), np.array([1.0, 1.0, 1.0]))
    belief.prune(np.array([-0.5, 0.5, 0.5]))  # centres at 9 m, exactly 10 m and 11 m
    np.testing.assert_allclose(belief.voxels()[0], [[8.5, 0.5, 0.5]])


def test_memory_is_bounded_by_range_on_a_long_drive():
    """1000 scans of a small ring sensor driving straight: voxel count and bytes plateau."""
    rng = np.random.default_rng(3)
    belief = VolumetricBelief(voxel_size=0.25, max_range=15.0)
    counts, sizes = {}, {}
    for scan, center, points in ring_drive(1000, 720, (3.0, 14.0), (0.0, 2.5), step=0.5, seed=3):
        belief.update(points, rng.normal(size=points.shape[0]))
        belief.prune(center)
        counts[scan], sizes[scan] = len(belief), belief.nbytes
    assert_plateau(counts, sizes)
    centers, _ = belief.voxels()
    assert np.linalg.norm(centers - center, axis=1).max() <= 15.0


def test_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    belief = VolumetricBelief(voxel_size=0.3, max_range=40.0)
    points = rng.uniform(-20, 20, (5000, 3))
    belief.update(points, rng.normal(size=5000))
    path = tmp_path / "belief.npz"
    belief.save(path)
    loaded = VolumetricBelief.load(path)
    assert (loaded.voxel_size, loaded.max_range, len(loaded)) == (0.3, 40.0, len(belief))
    np.testing.assert_array_equal(loaded.query(points), belief.query(points))
    assert [p.name for p in tmp_path.iterdir()] == ["belief.npz"]


def test_save_creates_its_folder_and_keeps_any_file_name(tmp_path):
    belief = VolumetricBelief()
    belief.update(np.zeros((1, 3)), np.ones(1))
    path = tmp_path / "run" / "belief.bin"
    belief.save(path)
    assert [p.name for p in path.parent.iterdir()] == ["belief.bin"]
    assert len(VolumetricBelief.load(path)) == 1


def test_load_rejects_other_files(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(DataError, match="other.npz: not a mosmap-volumetric-belief-v1 file"):
        VolumetricBelief.load(path)
    (tmp_path / "garbage.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="garbage.npz: not a readable .npz belief file"):
        VolumetricBelief.load(tmp_path / "garbage.npz")


def test_bad_input_is_rejected_clearly():
    belief = VolumetricBelief()
    with pytest.raises(ValueError, match="shape"):
        belief.update(np.zeros((4, 2)), np.zeros(4))
    with pytest.raises(ValueError, match="logits"):
        belief.update(np.zeros((4, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="not finite"):
        belief.query(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="beyond"):
        belief.update(np.array([[1e7, 0.0, 0.0]]), np.zeros(1))
    assert len(belief) == 0


def test_pruning_almost_everything_releases_memory_and_keeps_the_rest():
    rng = np.random.default_rng(5)
    belief = VolumetricBelief(voxel_size=0.5, max_range=5.0)
    points = rng.uniform(-100, 100, (100_000, 3))
    logits = rng.normal(size=points.shape[0])
    belief.update(points, logits)
    full = belief.nbytes
    belief.prune(np.zeros(3))
    near = np.linalg.norm((np.floor(points / 0.5) + 0.5) * 0.5, axis=1) <= 5.0
    assert len(belief) == np.unique(np.floor(points[near] / 0.5), axis=0).shape[0] > 0
    assert belief.nbytes < full / 20
    np.testing.assert_allclose(belief.query(points[near]), logits[near])
    belief.update(points[:10], logits[:10])
    np.testing.assert_allclose(belief.query(points[:10]), logits[:10] + np.where(near[:10], logits[:10], 0))


def test_empty_inputs_and_empty_belief_round_trip(tmp_path):
    belief = VolumetricBelief()
    belief.update(np.empty((0, 3)), np.empty(0))
    belief.prune([0.0, 0.0, 0.0])
    assert len(belief) == 0 and belief.query(np.zeros((2, 3))).tolist() == [0.0, 0.0]
    belief.save(tmp_path / "empty.npz")
    loaded = VolumetricBelief.load(tmp_path / "empty.npz")
    assert len(loaded) == 0 and loaded.voxels()[0].shape == (0, 3)
