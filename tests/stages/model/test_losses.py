"""L1-L5 on closed forms, the frame convention through the losses, and the confidence weighting of L3-L5."""
import math

import pytest
import torch

from stages.model.config import TERMS, LossConfig
from stages.model.losses import (
    LossTargets,
    consistency_loss,
    per_sample_losses,
    sine_loss,
    total_loss,
    transform_loss,
    weight_loss,
    weight_targets,
    z_direction_loss,
)
from stages.model.network import NetworkOutput
from stages.model.qstn import quat_to_rotmat

D = torch.float64


def _unit(rows) -> torch.Tensor:
    """Rows (nested lists, last axis 3) normalised to unit length, float64."""
    return torch.nn.functional.normalize(torch.tensor(rows, dtype=D), dim=-1)


def _rz(degrees: float) -> torch.Tensor:
    t = math.radians(degrees)
    return torch.tensor([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]],
                        dtype=D)


def _batch(batch: int = 4, k: int = 12, m: int = 5, seed: int = 0) -> tuple[NetworkOutput, LossTargets]:
    """Random outputs and targets, every term non-zero (float64)."""
    g = torch.Generator().manual_seed(seed)
    normals = torch.nn.functional.normalize(torch.randn(batch, k, 3, generator=g, dtype=D), dim=2)
    patch = torch.rand(batch, k, 3, generator=g, dtype=D) * 2 - 1
    patch[:, 0] = 0.0
    outputs = NetworkOutput(
        normal=torch.nn.functional.normalize(torch.randn(batch, 3, generator=g, dtype=D), dim=1),
        rotation=quat_to_rotmat(torch.randn(batch, 4, generator=g, dtype=D)),
        weights=0.01 + torch.rand(batch, m, generator=g, dtype=D),
        neighbour_normals=torch.nn.functional.normalize(torch.randn(batch, m, 3, generator=g, dtype=D), dim=2),
    )
    return outputs, LossTargets(normals[:, 0], normals, patch)


def test_sine_loss_closed_forms():
    a = _unit([[1, 2, 3], [1, 2, 3], [1, 0, 0], [1, 0, 0]])
    b = torch.stack([a[0], -a[1], _unit([0, 1, 0]), _unit([math.cos(math.radians(30)), 0.5, 0])])
    torch.testing.assert_close(sine_loss(a, b), torch.tensor([0.0, 0.0, 1.0, 0.5], dtype=D), atol=1e-15, rtol=0)


def test_sine_loss_has_zero_gradient_at_exactly_parallel_vectors():
    a = _unit([0, 0, 1]).requires_grad_()
    sine_loss(a, _unit([0, 0, -1])).backward()
    assert torch.equal(a.grad, torch.zeros(3, dtype=D))


def test_z_loss_is_zero_for_a_transform_mapping_the_gt_to_plus_or_minus_z():
    n = _unit([[0.3, -0.5, 0.8], [-0.6, 0.0, 0.2]])
    helper = torch.tensor([1.0, 0.0, 0.0], dtype=D).expand_as(n)
    a = torch.nn.functional.normalize(torch.linalg.cross(n, helper, dim=1), dim=1)
    b = torch.linalg.cross(n, a, dim=1)
    to_plus_z = torch.stack([a, b, n], dim=2)        # columns a, b, n: n @ R = (0, 0, 1), det +1
    to_minus_z = torch.stack([a, -b, -n], dim=2)     # n @ R = (0, 0, -1), det +1
    for rotation, z in ((to_plus_z, 1.0), (to_minus_z, -1.0)):
        torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(2, dtype=D))
        torch.testing.assert_close((n.unsqueeze(1) @ rotation).squeeze(1)[:, 2], torch.full((2,), z, dtype=D))
        torch.testing.assert_close(z_direction_loss(n, rotation), torch.zeros(2, dtype=D), atol=1e-15, rtol=0)
    # The identity leaves a GT along x perpendicular to z (1) and one at 30 degrees from z at sin 30 = 0.5.
    n = _unit([[1, 0, 0], [0, 0.5, math.cos(math.radians(30))]])
    torch.testing.assert_close(z_direction_loss(n, torch.eye(3, dtype=D).expand(2, 3, 3)),
                               torch.tensor([1.0, 0.5], dtype=D))


def test_matrix_transform_loss_is_zero_for_rotations_and_27_for_twice_the_identity():
    rotation = quat_to_rotmat(torch.randn(50, 4, generator=torch.Generator().manual_seed(2), dtype=D))
    assert transform_loss(rotation, form="matrix").abs().max() < 1e-24
    # |I - (2I)(2I)^T|_F^2 = 3 * (1 - 4)^2.
    torch.testing.assert_close(transform_loss(2 * torch.eye(3, dtype=D)[None], form="matrix"),
                               torch.tensor([27.0], dtype=D))


def test_elementwise_transform_loss_closed_forms():
    # R ⊙ R^T - I of Rz(t) is non-zero at (0,0), (1,1) by cos^2 - 1 and at (0,1), (1,0) by -sin^2:
    # mean over 9 entries 4 sin^4(t) / 9. It is 0 only for diagonal sign matrices such as diag(1, -1, -1).
    rotation = torch.stack([_rz(0), _rz(30), _rz(90), torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=D))])
    expected = torch.tensor([0.0, 4 * 0.5**4 / 9, 4 / 9, 0.0], dtype=D)
    torch.testing.assert_close(transform_loss(rotation), expected)
    torch.testing.assert_close(transform_loss(rotation, form="elementwise"), expected)


def test_weight_targets_by_hand_on_three_points():
    # Query at (1, 1, 1), GT normal z. Re-centred: (0,0,0), (2,0,0), (0,0,h); divided by the largest norm 2.
    # h = 1: e = (0, 0, 1/4), mean 1/12, delta = 0.3 / 12 + 1e-5 = 0.02501 (above the floor 0.0025).
    # h = 0.1: e = (0, 0, 0.0025), 0.3 * mean + 1e-5 = 0.00026 < 0.0025, so delta = 0.0025 and w = exp(-1).
    query = torch.tensor([1.0, 1.0, 1.0], dtype=D)
    offsets = torch.tensor([[[0.0, 0, 0], [2, 0, 0], [0, 0, 1.0]], [[0.0, 0, 0], [2, 0, 0], [0, 0, 0.1]]], dtype=D)
    normal = torch.tensor([[0.0, 0.0, 1.0]] * 2, dtype=D)
    expected = torch.tensor([[1.0, 1.0, math.exp(-0.25 / 0.02501)], [1.0, 1.0, math.exp(-1.0)]], dtype=D)
    torch.testing.assert_close(weight_targets(query + offsets, normal), expected)
    # L4 = mean_k (w_pred - w_gt)^2; the loss reads only the first M = 3 of K = 4 rows.
    patch = torch.cat([query + offsets, torch.full((2, 1, 3), 5.0, dtype=D)], dim=1)
    predicted = torch.tensor([[0.5, 1.0, 0.2], [1.0, 0.0, 0.0]], dtype=D)
    by_hand = torch.tensor([(0.25 + (0.2 - expected[0, 2]) ** 2) / 3, (1 + math.exp(-2.0)) / 3], dtype=D)
    torch.testing.assert_close(weight_loss(predicted, patch, normal), by_hand)


def test_weight_targets_of_a_patch_collapsed_onto_its_query_are_one():
    torch.testing.assert_close(weight_targets(torch.ones(1, 4, 3, dtype=D), _unit([[0, 0, 1]])),
                               torch.ones(1, 4, dtype=D))


def test_consistency_loss_closed_forms():
    gt = _unit([[0, 0, 1], [0, 0, 1], [1, 0, 0], [0, 1, 0]])[None]    # K = 4 rows, M = 3 used
    predicted = _unit([[0, 0, 1], [0, 0, -1], [0, 1, 0]])[None]       # parallel, antiparallel, perpendicular
    weights = torch.tensor([[0.2, 0.4, 0.6]], dtype=D)
    # sin: mean(0.2 * 0, 0.4 * 0, 0.6 * 1); mse: mean(0, 0.4 * |2 z|^2, 0.6 * |x - y|^2).
    torch.testing.assert_close(consistency_loss(weights, predicted, gt), torch.tensor([0.2], dtype=D))
    torch.testing.assert_close(consistency_loss(weights, predicted, gt, form="mse"),
                               torch.tensor([(0.4 * 4 + 0.6 * 2) / 3], dtype=D))


def test_a_network_outputting_the_rotated_gt_has_zero_center_and_consistency_loss():
    outputs, targets = _batch()
    rotation, m = outputs.rotation, outputs.weights.shape[1]
    exact = outputs._replace(normal=-(targets.normal.unsqueeze(1) @ rotation).squeeze(1),
                             neighbour_normals=targets.patch_normals[:, :m] @ rotation)
    terms = per_sample_losses(exact, targets)
    torch.testing.assert_close(terms["center"], torch.zeros(4, dtype=D), atol=1e-12, rtol=0)
    torch.testing.assert_close(terms["consistency"], torch.zeros(4, dtype=D), atol=1e-12, rtol=0)
    # The same outputs compared without mapping them back by R^T would not match.
    assert (sine_loss(exact.normal, targets.normal) > 1e-3).all()


def test_total_is_the_lambda_sum_of_the_batch_means():
    outputs, targets = _batch()
    config = LossConfig(lambda_transform=0.3, lambda_z=0.7, lambda_center=1.1, lambda_weight=1.3,
                        lambda_consistency=1.7, transform_form="matrix", consistency="mse")
    per_sample = per_sample_losses(outputs, targets, config)
    assert tuple(per_sample) == TERMS and all(v.shape == (4,) for v in per_sample.values())
    assert all((v > 0).all() for name, v in per_sample.items() if name != "transform")
    total, terms = total_loss(outputs, targets, None, config)
    torch.testing.assert_close(terms, {name: v.mean() for name, v in per_sample.items()})
    lambdas = (0.3, 0.7, 1.1, 1.3, 1.7)
    torch.testing.assert_close(total, sum(lam * terms[name] for lam, name in zip(lambdas, TERMS, strict=True)))
    assert LossConfig() == LossConfig(0.1, 0.5, 0.1, 1.0, 0.25, "elementwise", "sin")


def test_confidence_scales_each_samples_center_weight_and_consistency_terms():
    outputs, targets = _batch()
    per_sample = per_sample_losses(outputs, targets)
    _, plain = total_loss(outputs, targets)
    confidence = torch.tensor([0.0, 0.5, 1.0, 0.8], dtype=D)
    _, weighted = total_loss(outputs, targets, confidence)
    doubled = confidence.clone()
    doubled[1] *= 2
    _, more = total_loss(outputs, targets, doubled)
    torch.testing.assert_close(total_loss(outputs, targets, torch.ones(4, dtype=D))[1], plain)
    for name in ("transform", "z"):
        torch.testing.assert_close(weighted[name], plain[name], rtol=0, atol=0)
        torch.testing.assert_close(more[name], plain[name], rtol=0, atol=0)
    for name in ("center", "weight", "consistency"):
        # Batch mean, not normalised by sum c: sample 0 drops out, the others count c_i / B.
        torch.testing.assert_close(weighted[name], (confidence * per_sample[name]).sum() / 4)
        torch.testing.assert_close(weighted[name], (per_sample[name][1:] * confidence[1:]).sum() / 4)
        torch.testing.assert_close(more[name] - weighted[name], 0.5 * per_sample[name][1] / 4)


@pytest.mark.parametrize("changes, message", [
    ({"lambda_z": -0.1}, r"LossConfig\.lambda_z must be >= 0; got -0\.1"),
    ({"lambda_center": float("nan")}, r"LossConfig\.lambda_center must be finite; got nan"),
    ({"lambda_weight": True}, r"LossConfig\.lambda_weight must be a float; got True"),
    ({"transform_form": "frobenius"},
     r"LossConfig\.transform_form must be one of 'elementwise', 'matrix'; got 'frobenius'"),
    ({"consistency": "cos"}, r"LossConfig\.consistency must be one of 'sin', 'mse'; got 'cos'"),
])
def test_bad_loss_configs_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        LossConfig(**changes)


_OUTPUTS, _TARGETS = _batch(batch=2, k=12, m=5)


@pytest.mark.parametrize("call, message", [
    (lambda: sine_loss(torch.zeros(4, 2), torch.zeros(4, 2)), r"a must be a float tensor \(\.\.\., 3\)"),
    (lambda: sine_loss(torch.zeros(4, 3), torch.zeros(5, 3)),
     r"b must have the shape of a \(4, 3\); got \(5, 3\)"),
    (lambda: transform_loss(torch.zeros(2, 3)),
     r"rotation must be a float tensor \(B, 3, 3\); got torch.float32 \(2, 3\)"),
    (lambda: transform_loss(torch.zeros(2, 3, 3), form="x"),
     r"form must be one of \('elementwise', 'matrix'\); got 'x'"),
    (lambda: z_direction_loss(torch.zeros(2, 3), torch.zeros(3, 3, 3)),
     r"rotation must be a float tensor \(B, 3, 3\) with B = 2; got torch.float32 \(3, 3, 3\)"),
    (lambda: weight_loss(torch.zeros(2, 5), torch.zeros(2, 4, 3), torch.zeros(2, 3)),
     r"patch rows K must be >= M = 5 weighted rows; got K = 4"),
    (lambda: weight_loss(torch.zeros(2, 5, dtype=torch.int64), torch.zeros(2, 8, 3), torch.zeros(2, 3)),
     r"weights must be a float tensor \(B, M\); got torch.int64 \(2, 5\)"),
    (lambda: consistency_loss(torch.zeros(2, 5), torch.zeros(2, 4, 3), torch.zeros(2, 8, 3)),
     r"normals must be a float tensor \(B, M, 3\) with B = 2, M = 5; got torch.float32 \(2, 4, 3\)"),
    (lambda: consistency_loss(torch.zeros(2, 5), torch.zeros(2, 5, 3), torch.zeros(2, 4, 3)),
     r"target rows K must be >= M = 5 weighted rows; got K = 4"),
    (lambda: consistency_loss(torch.zeros(2, 5), torch.zeros(2, 5, 3), torch.zeros(2, 8, 3), form="cos"),
     r"form must be one of \('sin', 'mse'\); got 'cos'"),
    (lambda: per_sample_losses(_OUTPUTS, _TARGETS._replace(patch=_TARGETS.patch[:1])),
     r"patch must be a float tensor \(B, K, 3\) with B = 2; got torch.float64 \(1, 12, 3\)"),
    (lambda: per_sample_losses(_OUTPUTS, _TARGETS, {"lambda_z": 0}), r"config must be a LossConfig; got dict"),
    (lambda: total_loss(_OUTPUTS, _TARGETS, torch.ones(3, dtype=D)),
     r"confidence must be a float tensor \(2,\); got torch.float64 \(3,\)"),
])
def test_bad_loss_inputs_are_refused(call, message):
    with pytest.raises(ValueError, match=message):
        call()
