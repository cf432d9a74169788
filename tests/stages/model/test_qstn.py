"""Quaternion -> rotation (PCPNet convention) on closed forms, and the QSTN's identity bias and output shapes."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from stages.model.config import PAPER_WIDTHS
from stages.model.qstn import QSTN, quat_to_rotmat


def _random_quaternions(n: int, seed: int = 0) -> torch.Tensor:
    """(n, 4) float64 quaternions of norms spread over [0.1, 10], scalar first."""
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    return q / q.norm(dim=1, keepdim=True) * torch.logspace(-1, 1, n, dtype=torch.float64)[:, None]


def test_random_quaternions_give_orthonormal_matrices_with_det_one():
    rotation = quat_to_rotmat(_random_quaternions(500))
    eye = torch.eye(3, dtype=torch.float64).expand(500, 3, 3)
    torch.testing.assert_close(rotation @ rotation.transpose(1, 2), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(500, dtype=torch.float64), atol=1e-12, rtol=0)


def test_identity_quaternion_of_any_scale_gives_the_identity():
    q = torch.tensor([[1.0, 0.0, 0.0, 0.0], [3.0, 0.0, 0.0, 0.0], [-0.5, 0.0, 0.0, 0.0]])
    torch.testing.assert_close(quat_to_rotmat(q), torch.eye(3).expand(3, 3, 3))


def test_known_quaternions_give_their_rotations():
    t = math.radians(30.0)
    c, s = math.cos(t), math.sin(t)
    q = torch.tensor([
        [math.cos(t / 2), 0.0, 0.0, math.sin(t / 2)],  # +30 degrees about z
        [math.cos(t / 2), math.sin(t / 2), 0.0, 0.0],  # +30 degrees about x
        [0.0, 1.0, 0.0, 0.0],                          # 180 degrees about x
    ], dtype=torch.float64)
    expected = torch.tensor([
        [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
        [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]],
        [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
    ], dtype=torch.float64)
    torch.testing.assert_close(quat_to_rotmat(q), expected, atol=1e-15, rtol=0)
    # Row vectors turn the other way: e_x @ Rz(+30) is e_x turned by -30 degrees about z.
    row = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64) @ expected[0]
    torch.testing.assert_close(row, torch.tensor([c, -s, 0.0], dtype=torch.float64))


def test_matches_scipy_scalar_last_and_sign_free():
    q = _random_quaternions(50, seed=1)
    reference = Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix()
    np.testing.assert_allclose(quat_to_rotmat(q).numpy(), reference, atol=1e-12)
    torch.testing.assert_close(quat_to_rotmat(-q), quat_to_rotmat(q), atol=1e-14, rtol=0)


@pytest.mark.parametrize("q, message", [
    (torch.zeros(2, 3), r"q must be a float tensor \(B, 4\); got torch.float32 \(2, 3\)"),
    (torch.zeros(2, 4, dtype=torch.int64), r"q must be a float tensor \(B, 4\); got torch.int64 \(2, 4\)"),
    (torch.zeros(4), r"q must be a float tensor \(B, 4\); got torch.float32 \(4,\)"),
    (np.zeros((2, 4)), r"q must be a float tensor \(B, 4\); got ndarray"),
    (torch.tensor([[1.0, 0, 0, 0], [0.0, 0, 0, 0]]), r"q must have non-zero rows; row 1 is all zeros"),
])
def test_bad_quaternions_are_refused(q, message):
    with pytest.raises(ValueError, match=message):
        quat_to_rotmat(q)


def test_qstn_outputs_unit_quaternions_and_rotations():
    torch.manual_seed(0)
    qstn = QSTN((8, 16, 32, 16, 8))
    torch.nn.init.normal_(qstn.head[-1].weight)  # away from its identity start
    out = qstn(torch.randn(4, 50, 3))
    assert not torch.allclose(out.rotation, torch.eye(3).expand(4, 3, 3), atol=0.1)
    assert out.rotation.shape == (4, 3, 3) and out.quaternion.shape == (4, 4)
    torch.testing.assert_close(out.quaternion.norm(dim=1), torch.ones(4))
    torch.testing.assert_close(out.rotation, quat_to_rotmat(out.quaternion))
    torch.testing.assert_close(out.rotation @ out.rotation.transpose(1, 2), torch.eye(3).expand(4, 3, 3),
                               atol=1e-6, rtol=0)


def test_an_untrained_qstn_is_the_identity_and_learns_away_from_it():
    torch.manual_seed(0)
    qstn = QSTN((8, 16, 32, 16, 8))
    patch = torch.randn(3, 20, 3)
    out = qstn(patch)
    torch.testing.assert_close(out.quaternion, torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(3, 4))
    torch.testing.assert_close(out.rotation, torch.eye(3).expand(3, 3, 3))
    # the zero last layer still gets a gradient: one step towards a target rotation moves it
    target = quat_to_rotmat(torch.tensor([[0.9, 0.3, 0.1, 0.2]]).expand(3, 4))
    optimiser = torch.optim.SGD(qstn.parameters(), lr=0.1)
    (out.rotation - target).square().sum().backward()
    optimiser.step()
    assert not torch.allclose(qstn(patch).rotation, torch.eye(3).expand(3, 3, 3), atol=1e-4)


def test_paper_qstn_has_pcpnet_parameter_count():
    c1, c2, c3, f1, f2 = PAPER_WIDTHS
    # Conv/linear weights and biases plus BatchNorm's two affine vectors per hidden layer: 801,796, the
    # "about 0.80 M" of docs/method.md §3.2.
    expected = sum(i * o + o for i, o in [(3, c1), (c1, c2), (c2, c3), (c3, f1), (f1, f2), (f2, 4)])
    expected += 2 * (c1 + c2 + c3 + f1 + f2)
    assert sum(p.numel() for p in QSTN().parameters()) == expected == 801_796


@pytest.mark.parametrize("widths", [(8, 16, 32, 16), (8, 16, 0, 16, 8), (8, 16, 32, 16, 8.0)])
def test_bad_widths_are_refused(widths):
    with pytest.raises(ValueError, match=r"widths must be 5 positive ints \(c1, c2, c3, f1, f2\); got"):
        QSTN(widths)


def test_bad_patch_is_refused():
    with pytest.raises(ValueError, match=r"patch must be a tensor \(B, K, 3\); got torch.float32 \(2, 10, 2\)"):
        QSTN((8, 16, 32, 16, 8))(torch.zeros(2, 10, 2))
