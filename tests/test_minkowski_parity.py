"""Parity with MinkowskiEngine 0.5.4: golden outputs of MapMOS's network made by
tools/make_minkowski_fixtures.py (random weights, real KITTI points) must be reproduced by mosmap
after converting the MinkowskiEngine-layout checkpoint. No MinkowskiEngine needed here."""

from pathlib import Path

import numpy as np
import pytest
import torch

from mos import MOSConfig, ScanToMapMOS
from mos.checkpoint import convert_mapmos_checkpoint, mapmos_to_mosmap_state_dict
from mos.predictor import MAP_TIME, SCAN_TIME, normalized_age, point_logits
from mos.sparse import kernel_offsets

FIXTURES = Path(__file__).parent / "fixtures" / "minkowski"


@pytest.fixture(scope="module")
def case() -> dict:
    return dict(np.load(FIXTURES / "case.npz"))


@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> Path:
    return convert_mapmos_checkpoint(FIXTURES / "mapmos_random.ckpt", tmp_path_factory.mktemp("ckpt") / "converted.pt")


def test_kernel_slot_order_is_minkowski_engines(case):
    assert np.array_equal(case["offsets_3333"], kernel_offsets((3, 3, 3, 3)).numpy())
    assert np.array_equal(case["offsets_5551"], kernel_offsets((5, 5, 5, 1)).numpy())
    parity_of_slot = [[s & 1, (s >> 1) & 1, (s >> 2) & 1] for s in range(8)]
    assert case["parities_stride"].tolist() == parity_of_slot
    assert case["parities_transposed"].tolist() == parity_of_slot


def test_converted_weights_give_minkowski_engines_logits(case, converted):
    model = ScanToMapMOS.from_checkpoint(converted)
    model.config = MOSConfig(max_range=None)  # MapMOS's net sees every point of the fixture
    scan_logits, map_logits = model.predict(
        case["scan_points"], case["map_points"], case["map_timestamps"], scan_index=float(case["scan_index"])
    )
    assert np.abs(case["eval_scan_logits"]).max() > 0.1  # the fixture's logits are not trivially small
    np.testing.assert_allclose(scan_logits, case["eval_scan_logits"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(map_logits, case["eval_map_logits"], rtol=0, atol=1e-5)


def test_training_mode_logits_and_gradients_match(case, converted):
    """Training-mode BatchNorm normalises the few coarse voxels by their own small variance, which
    amplifies float32 rounding: MinkowskiEngine's logits are ~1e-4 off the exact (float64) result,
    as are mosmap's in float32. So mosmap runs in float64 here and the tolerance is ME's own error."""
    model = ScanToMapMOS.from_checkpoint(converted)
    network = model.network.double().train()
    scan, map_points = case["scan_points"], case["map_points"]
    xyz = torch.from_numpy(np.vstack([scan, map_points]))
    times = torch.cat([torch.full((len(scan), 1), SCAN_TIME), torch.full((len(map_points), 1), MAP_TIME)])
    indices = torch.from_numpy(np.concatenate([np.full(len(scan), case["scan_index"]), case["map_timestamps"]]))
    ages = normalized_age(indices).double().view(-1, 1)
    logits = point_logits(network, torch.cat([xyz, times], 1), ages, 0.1)
    np.testing.assert_allclose(logits.detach().numpy(), case["train_logits"], rtol=0, atol=5e-4)
    (logits * torch.from_numpy(case["upstream"]).double()).sum().backward()
    params = dict(network.named_parameters())
    me_names = [k for k in case if k.startswith("grad/")]
    assert len(me_names) == 5
    for me_name in me_names:
        ours = mapmos_to_mosmap_state_dict({"mos.MinkUNet." + me_name[len("grad/") :]: torch.zeros(1)})
        grad = params[next(iter(ours))].grad.numpy()
        expected = case[me_name].reshape(grad.shape)
        np.testing.assert_allclose(grad, expected, rtol=0, atol=1e-4 * np.abs(expected).max(), err_msg=me_name)
