"""MapMOS's MinkUNet14: exact size, trainable, batch-separable and equivariant to stride-16 shifts."""

import pytest
import torch

from mos.network import MinkUNet14, count_parameters
from mos.predictor import point_logits
from mos.sparse import conv


def random_scene(n: int, seed: int, half_width: int = 30, heights: tuple[int, int] = (-5, 10)):
    """(n, 4) float64 [x, y, z, t] points at 0.1 m voxel centres in |x|, |y| < half_width voxels and z in
    `heights`, scan/map times, (n, 1) ages in [1, 2]."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.randint(-half_width, half_width, (n, 2), generator=g)
    z = torch.randint(*heights, (n, 1), generator=g)
    cells = torch.cat([xy, z], 1)
    t = -(torch.rand(n, 1, generator=g) < 0.6).double()
    return torch.cat([(cells + 0.5) * 0.1, t], 1), (1 + torch.rand(n, 1, generator=g) * (-t)).float()


def test_parameter_count_is_mapmos():
    assert count_parameters(MinkUNet14()) == 1_846_977


def test_training_step_reaches_every_parameter():
    torch.manual_seed(0)
    net = MinkUNet14().train()
    points, ages = random_scene(1500, 1)
    logits = point_logits(net, points, ages, 0.1)
    assert logits.shape == (1500,) and torch.isfinite(logits).all()
    loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, (points[:, 0] > 0).float())
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_batched_samples_do_not_interact():
    torch.manual_seed(0)
    net = MinkUNet14().eval()
    a, fa = random_scene(800, 2)
    b, fb = random_scene(700, 3)
    with torch.inference_mode():
        alone = torch.cat([point_logits(net, a, fa, 0.1), point_logits(net, b, fb, 0.1)])
        batch = torch.cat([torch.zeros(800), torch.ones(700)]).long()
        together = point_logits(net, torch.cat([a, b]), torch.cat([fa, fb]), 0.1, batch=batch)
    assert torch.allclose(alone, together, atol=1e-5)


def test_shift_by_sixteen_voxels_changes_nothing():
    """Four stride-2 levels make the network equivariant to shifts by multiples of 16 voxels."""
    torch.manual_seed(0)
    net = MinkUNet14().eval()
    points, ages = random_scene(1000, 4)
    shifted = points + torch.tensor([1.6 * 3, -1.6 * 5, 1.6, 0.0], dtype=torch.float64)
    with torch.inference_mode():
        before = point_logits(net, points, ages, 0.1)
        after = point_logits(net, shifted, ages, 0.1)
    assert torch.allclose(before, after, atol=1e-5)


@pytest.fixture
def fused_calls(monkeypatch) -> list:
    """Counts the fused compiled convs run (conv._fused_conv, wrapped): inference, training forward and grad_x."""
    calls, fused = [], conv._fused_conv
    monkeypatch.setattr(conv, "_fused_conv", lambda *args: calls.append(1) or fused(*args))
    return calls


def test_fused_inference_equals_the_slot_loop_on_a_kitti_sized_scene(torch_threads, fused_calls, monkeypatch):
    """~160k voxels with ~16 of 81 neighbours each, as scan + local map: the same logits as the slot loop other
    devices run, on one thread and with the output rows split between two."""
    torch.manual_seed(0)
    net = MinkUNet14().eval()
    points, ages = random_scene(200_000, 5, half_width=120, heights=(-2, 2))
    with torch.no_grad():
        fused = point_logits(net, points, ages, 0.1)
    assert len(fused_calls) == 17  # every submanifold conv of the network
    monkeypatch.setattr(conv._FusedPairsConv, "apply", conv._SlotLoopConv.apply)
    reference = point_logits(net, points, ages, 0.1)
    assert reference.requires_grad and len(fused_calls) == 17
    assert fused.abs().max() > 0.1 and (fused - reference).abs().max() < 1e-4


def test_training_gradients_of_the_fused_kernel_equal_the_slot_loop(torch_threads, fused_calls, monkeypatch):
    """A CPU training step runs the fused kernel forward and for grad_x (2 calls a conv but the stem); every
    parameter's gradient equals that of the slot loop other devices run."""
    torch.manual_seed(0)
    net = MinkUNet14().train().double()
    points, ages = random_scene(1500, 1)

    def gradients():
        net.zero_grad()
        point_logits(net, points.double(), ages.double(), 0.1).square().sum().backward()
        return {name: p.grad.clone() for name, p in net.named_parameters()}

    fused = gradients()
    assert len(fused_calls) == 2 * 16
    monkeypatch.setattr(conv._FusedPairsConv, "apply", conv._SlotLoopConv.apply)
    loop = gradients()
    assert len(fused_calls) == 2 * 16  # the reference ran none
    for name, grad in fused.items():
        assert grad.abs().sum() > 0, name
        assert torch.allclose(grad, loop[name], rtol=1e-9, atol=1e-12), name
