"""ScanToMapMOS: one logit per input point, the range crop, MapMOS's age feature, input errors."""

import warnings

import numpy as np
import pytest
import torch

from mos import MOSConfig, ScanToMapMOS
from mos.network import MinkUNet14
from mos.predictor import OUTSIDE_CROP_LOGIT, normalized_age


@pytest.fixture(scope="module")
def predictor() -> ScanToMapMOS:
    torch.manual_seed(0)
    return ScanToMapMOS(MOSConfig(max_range=20.0), network=MinkUNet14())


def scene(seed: int, n_scan: int = 900, n_map: int = 1200):
    rng = np.random.default_rng(seed)
    scan = rng.uniform(-30, 30, (n_scan, 3)).astype(np.float32) * [1, 1, 0.05]
    map_points = rng.uniform(-30, 30, (n_map, 3)).astype(np.float32) * [1, 1, 0.05]
    return scan, map_points, rng.integers(3, 9, n_map).astype(np.float64)


def test_every_point_gets_a_logit_and_outside_the_crop_it_is_zero(predictor):
    scan, map_points, stamps = scene(0)
    scan_logits, map_logits = predictor.predict(scan, map_points, stamps)
    assert scan_logits.shape == (len(scan),) and map_logits.shape == (len(map_points),)
    assert scan_logits.dtype == np.float32 and map_logits.dtype == np.float32
    outside = np.linalg.norm(scan, axis=1) > 20.0
    assert outside.any() and (~outside).any()
    assert (scan_logits[outside] == OUTSIDE_CROP_LOGIT).all()
    assert (scan_logits[~outside] != 0).mean() > 0.99
    assert (map_logits[np.linalg.norm(map_points, axis=1) > 20.0] == OUTSIDE_CROP_LOGIT).all()


def test_no_crop_feeds_every_point():
    torch.manual_seed(0)
    uncropped = ScanToMapMOS(MOSConfig(max_range=None), network=MinkUNet14())
    scan, map_points, stamps = scene(1)
    scan_logits, map_logits = uncropped.predict(scan, map_points, stamps)
    assert (scan_logits != 0).mean() > 0.99 and (map_logits != 0).mean() > 0.99


def test_empty_map_and_empty_scan(predictor):
    scan, map_points, stamps = scene(2)
    s, m = predictor.predict(scan, np.zeros((0, 3)), np.zeros(0))
    assert s.shape == (len(scan),) and m.shape == (0,)
    s, m = predictor.predict(np.zeros((0, 3)), map_points, stamps)
    assert s.shape == (0,) and m.shape == (len(map_points),)
    s, m = predictor.predict(np.full((4, 3), 100.0), np.zeros((0, 3)), np.zeros(0))
    assert (s == OUTSIDE_CROP_LOGIT).all()


def test_default_scan_index_is_one_after_the_newest_map_scan(predictor):
    scan, map_points, stamps = scene(3)
    implicit = predictor.predict(scan, map_points, stamps)
    explicit = predictor.predict(scan, map_points, stamps, scan_index=stamps.max() + 1)
    older = predictor.predict(scan, map_points, stamps, scan_index=stamps.max() + 5)
    assert all(np.array_equal(a, b) for a, b in zip(implicit, explicit, strict=True))
    assert not np.array_equal(implicit[1], older[1])


def test_normalized_age_is_mapmos_formula():
    ages = normalized_age(torch.tensor([10.0, 10.0, 9.0, 5.0, 0.0]))
    assert ages.tolist() == pytest.approx([1.0, 1.0, 1.1, 1.5, 2.0])
    assert normalized_age(torch.tensor([4.0, 4.0])).tolist() == [1.0, 1.0]


def test_bad_input_is_named(predictor):
    scan, map_points, stamps = scene(4)
    with pytest.raises(ValueError, match="scan_points must be"):
        predictor.predict(scan[:, :2], map_points, stamps)
    with pytest.raises(ValueError, match="map_timestamps must be"):
        predictor.predict(scan, map_points, stamps[:-1])
    bad = scan.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        predictor.predict(bad, map_points, stamps)
    with pytest.raises(ValueError, match="newer than scan_index"):
        predictor.predict(scan, map_points, stamps, scan_index=4)


def test_default_constructor_warns_without_shipped_weights(tmp_path, monkeypatch):
    import mos.predictor

    monkeypatch.setattr(mos.predictor, "DEFAULT_WEIGHTS", tmp_path / "absent.pt")
    with pytest.warns(UserWarning, match="no default MOS weights"):
        model = ScanToMapMOS()
    assert isinstance(model.network, MinkUNet14)


def test_default_constructor_loads_shipped_weights(tmp_path, monkeypatch):
    import mos.predictor
    from mos.checkpoint import save_checkpoint

    torch.manual_seed(3)
    net = MinkUNet14()
    path = save_checkpoint(tmp_path / "default.pt", net, MOSConfig(max_range=30.0), {"source": "test"})
    monkeypatch.setattr(mos.predictor, "DEFAULT_WEIGHTS", path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = ScanToMapMOS()
    assert model.config.max_range == 30.0
    assert torch.equal(model.network.conv0p1s1.weight, net.conv0p1s1.weight)


def test_crop_is_the_odometrys_strict_range_rule(predictor):
    """min_range < |p| < max_range: a point at exactly 20 m is outside the 20 m crop, one just inside is fed."""
    scan, map_points, stamps = scene(2)
    scan[:2] = [[20.0, 0.0, 0.0], [0.0, 19.99, 0.0]]
    scan_logits, _ = predictor.predict(scan, map_points, stamps)
    assert scan_logits[0] == OUTSIDE_CROP_LOGIT and scan_logits[1] != OUTSIDE_CROP_LOGIT
