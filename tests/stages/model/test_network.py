"""The two-branch network: output shapes and ranges for the paper, tiny and ablation configs, the frame
round-trip back to the world, the shared QSTN turning both inputs, one paper-size training step, and the
boundary checks.

Parameter counts (weights, biases and BatchNorm affine vectors; running statistics excluded):
  Network(NetworkConfig())        4,075,979 = 3,274,183 backbone (1,480,754 per encoder) + 801,796 QSTN
                                  (docs/method.md §3.1/§3.2: about 3.27 M + 0.80 M; SHS's 65-parameter sign
                                  logit is omitted, §9.13)
  Network(NetworkConfig.tiny())   64,579
"""
import time

import pytest
import torch

from stages.model.config import NetworkConfig
from stages.model.losses import LossTargets, total_loss
from stages.model.network import Network, to_pca_frame, to_world
from stages.model.qstn import quat_to_rotmat


def _inputs(config: NetworkConfig, batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Points in the unit ball, rows of the patch sorted by distance with row 0 at the origin."""
    g = torch.Generator().manual_seed(seed)
    patch = torch.randn(batch, config.patch_points, 3, generator=g)
    patch = patch / patch.norm(dim=2, keepdim=True) * torch.rand(batch, config.patch_points, 1, generator=g)
    patch[:, 0] = 0.0
    patch = patch.gather(1, patch.norm(dim=2).argsort(dim=1)[:, :, None].expand(-1, -1, 3))
    global_sample = None
    if config.global_branch:
        global_sample = torch.rand(batch, config.global_points, 3, generator=g) * 2 - 1
    return patch, global_sample


def _orthonormal(batch: int, seed: int) -> torch.Tensor:
    """(batch, 3, 3) float64 random orthonormal matrices, alternately det +1 and det -1."""
    q, _ = torch.linalg.qr(torch.randn(batch, 3, 3, generator=torch.Generator().manual_seed(seed),
                                       dtype=torch.float64))
    q = q * torch.sign(torch.linalg.det(q))[:, None, None]
    q[1::2, :, 2] *= -1
    return q


def _check_output(out, batch: int, m: int) -> None:
    assert out.normal.shape == (batch, 3)
    assert out.rotation.shape == (batch, 3, 3)
    assert out.weights.shape == (batch, m)
    assert out.neighbour_normals.shape == (batch, m, 3)
    torch.testing.assert_close(out.normal.norm(dim=1), torch.ones(batch))
    torch.testing.assert_close(out.neighbour_normals.norm(dim=2), torch.ones(batch, m))
    assert ((out.weights > 0.01) & (out.weights < 1.01)).all()
    torch.testing.assert_close(out.rotation @ out.rotation.transpose(1, 2), torch.eye(3).expand(batch, 3, 3),
                               atol=1e-5, rtol=0)


@pytest.mark.parametrize("changes", [{}, {"global_branch": False}, {"qstn": False},
                                     {"global_branch": False, "qstn": False}, {"encode_knn": 1},
                                     {"fine_points": 32}, {"fine_points": 16, "global_branch": False},
                                     {"frame_prior": True}])
@pytest.mark.parametrize("train", [True, False])
def test_tiny_config_output_shapes(changes, train):
    config = NetworkConfig.tiny(**changes)
    torch.manual_seed(0)
    net = Network(config).train(train)
    out = net(*_inputs(config, 3))
    assert config.neighbours == 4
    _check_output(out, 3, 4)
    if not config.qstn:
        assert torch.equal(out.rotation, torch.eye(3).expand(3, 3, 3))


def test_paper_config_counts_and_eval_output_shapes():
    config = NetworkConfig()
    assert (config.patch_points, config.global_points, config.encode_knn, config.neighbours) == (700, 1200, 16, 43)
    torch.manual_seed(0)
    net = Network(config).eval()
    counts = {name: sum(p.numel() for p in module.parameters())
              for name, module in [("all", net), ("qstn", net.qstn), ("local", net.local_encoder)]}
    assert counts == {"all": 4_075_979, "qstn": 801_796, "local": 1_480_754}
    with torch.no_grad():
        _check_output(net(*_inputs(config, 1)), 1, 43)


def test_paper_size_training_step_has_finite_loss_and_gradients():
    config = NetworkConfig()
    torch.manual_seed(0)
    net = Network(config).train()
    patch, global_sample = _inputs(config, 2)
    normals = torch.nn.functional.normalize(torch.randn(2, 700, 3), dim=2)
    start = time.perf_counter()
    out = net(patch, global_sample)
    _check_output(out, 2, 43)
    loss, terms = total_loss(out, LossTargets(normals[:, 0], normals, patch), torch.tensor([0.9, 0.5]))
    loss.backward()
    elapsed = time.perf_counter() - start
    assert torch.isfinite(loss) and all(torch.isfinite(t) for t in terms.values())
    missing = [name for name, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert missing == []
    assert elapsed < 60, f"one paper-size step at B = 2 took {elapsed:.1f} s"


def test_outputs_map_back_to_the_world_through_r_transpose_then_u_transpose():
    # A "network" that outputs the world GT rotated into the QSTN frame, n'' = n @ U @ R, for any orthonormal
    # U (det -1 included) and rotation R gives the world GT back, for query and neighbour normals alike.
    batch = 6
    frames = _orthonormal(batch, seed=3)
    assert (torch.linalg.det(frames)[1::2] < 0).all()
    rotation = quat_to_rotmat(torch.randn(batch, 4, generator=torch.Generator().manual_seed(4),
                                          dtype=torch.float64))
    world = torch.nn.functional.normalize(torch.randn(batch, 5, 3, dtype=torch.float64), dim=2)
    in_qstn_frame = world @ frames @ rotation
    torch.testing.assert_close(to_world(in_qstn_frame, rotation, frames), world, atol=1e-12, rtol=0)
    torch.testing.assert_close(to_world(in_qstn_frame[:, 0], rotation, frames), world[:, 0], atol=1e-12, rtol=0)
    torch.testing.assert_close(to_pca_frame(in_qstn_frame, rotation), world @ frames, atol=1e-12, rtol=0)


def test_qstn_rotation_comes_from_the_patch_and_turns_both_inputs():
    config = NetworkConfig.tiny()
    torch.manual_seed(1)
    net = Network(config).eval()
    with torch.no_grad():  # a QSTN that rotates (an untrained one is the identity)
        net.qstn.head[-1].weight.normal_()
    patch, global_sample = _inputs(config, 3)
    with torch.no_grad():
        out = net(patch, global_sample)
        other_global = net(patch, torch.flip(global_sample, dims=[2]))
        normal, weights, neighbour_normals = net._predict(patch @ out.rotation, global_sample @ out.rotation)
    assert not torch.allclose(out.rotation, torch.eye(3).expand(3, 3, 3), atol=1e-3)
    torch.testing.assert_close(other_global.rotation, out.rotation)
    torch.testing.assert_close(out.normal, normal)
    torch.testing.assert_close(out.weights, weights)
    torch.testing.assert_close(out.neighbour_normals, neighbour_normals)


def test_the_fine_scale_is_the_nearest_rows_in_their_own_unit_ball():
    # _fine_patch is the F nearest rows over their largest norm: norms of at most 1 with one equal to 1, the same
    # for any scale of the patch, turned with it by any rotation, and zeros where every row is the query.
    from stages.model.network import _fine_patch

    config = NetworkConfig.tiny(fine_points=16)
    patch, _ = _inputs(config, 4)
    fine = _fine_patch(patch, 16)
    radius = patch[:, 15].norm(dim=1)
    torch.testing.assert_close(fine, patch[:, :16] / radius[:, None, None])
    torch.testing.assert_close(fine.norm(dim=2).amax(dim=1), torch.ones(4))
    torch.testing.assert_close(_fine_patch(patch * 0.01, 16), fine)
    turn = _orthonormal(4, seed=5).float()
    torch.testing.assert_close(_fine_patch(patch @ turn, 16), fine @ turn, atol=1e-6, rtol=0)
    assert torch.equal(_fine_patch(torch.zeros(2, 64, 3), 16), torch.zeros(2, 16, 3))


def test_the_fine_code_reaches_the_normal_and_leaves_the_plain_network_as_it_was():
    # The fine encoder's output is joined in: its weights get gradients and zeroing its last layer changes the
    # normal; a network without the fine scale keeps its parameters' names (so its model files load as before).
    plain, fine = NetworkConfig.tiny(), NetworkConfig.tiny(fine_points=32)
    torch.manual_seed(0)
    net = Network(fine).train()
    patch, global_sample = _inputs(fine, 3)
    out = net(patch, global_sample)
    out.normal.sum().backward()
    grads = [p.grad for name, p in net.named_parameters() if name.startswith("fine_encoder.")]
    assert grads and all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
    names = {name for name, _ in Network(plain).named_parameters()}
    assert names == {name for name, _ in net.named_parameters() if not name.startswith("fine_encoder.")}
    net.eval()
    with torch.no_grad():
        before = net(patch, global_sample).normal
        net.fine_encoder.head[-1][0].weight.zero_()
        net.fine_encoder.head[-1][0].bias.zero_()
        after = net(patch, global_sample).normal
    assert not torch.allclose(before, after)


@pytest.mark.parametrize("qstn", [True, False])
def test_the_frame_prior_starts_at_the_frames_normal_and_adds_the_heads_correction_to_it(qstn):
    # Untrained, both normals are the PCA frame's e3 whatever the QSTN turns; with the heads' last layers set, the
    # normal is normalise(e3 @ R + h) with h the head's own output; every other weight starts as without the prior.
    torch.manual_seed(0)
    plain = Network(NetworkConfig.tiny(qstn=qstn))
    torch.manual_seed(0)
    net = Network(NetworkConfig.tiny(qstn=qstn, frame_prior=True)).eval()
    zeroed = ("normal_head.1.", "neighbour_head.")
    plain_state, state = plain.state_dict(), net.state_dict()
    assert plain_state.keys() == state.keys()
    assert all(torch.equal(plain_state[name], state[name]) for name in state if not name.startswith(zeroed))
    assert all(not state[name].any() for name in state if name.startswith(zeroed))
    patch, global_sample = _inputs(net.config, 5)
    e3 = torch.tensor([0.0, 0.0, 1.0])
    with torch.no_grad():
        if qstn:  # a QSTN that turns: its last layer's bias away from the identity quaternion
            net.qstn.head[-1].bias.add_(torch.tensor([0.0, 0.4, -0.3, 0.2]))
        out = net(patch, global_sample)
        assert torch.allclose(out.rotation, torch.eye(3).expand(5, 3, 3)) != qstn
        torch.testing.assert_close(to_pca_frame(out.normal, out.rotation), e3.expand(5, 3), atol=1e-6, rtol=0)
        torch.testing.assert_close(to_pca_frame(out.neighbour_normals, out.rotation), e3.expand(5, 4, 3), atol=1e-6,
                                   rtol=0)
        net.normal_head[1].weight.normal_(0, 0.3)
        net.normal_head[1].bias.normal_(0, 0.3)
        heads = []
        net.normal_head.register_forward_hook(lambda module, args, output: heads.append(output))
        out = net(patch, global_sample)
    (h,) = heads
    expected = torch.nn.functional.normalize(e3 @ out.rotation + h, dim=1)
    torch.testing.assert_close(out.normal, expected, atol=1e-6, rtol=0)
    assert (to_pca_frame(out.normal, out.rotation) @ e3).abs().min() < 0.999


@pytest.mark.parametrize("changes, message", [
    ({"patch_points": 15}, r"NetworkConfig\.patch_points must be >= 16; got 15"),
    ({"global_points": 7}, r"NetworkConfig\.global_points must be >= 8; got 7"),
    ({"growth_rate": 0}, r"NetworkConfig\.growth_rate must be >= 1; got 0"),
    ({"encoder_width": True}, r"NetworkConfig\.encoder_width must be an int; got True"),
    ({"encode_knn": 64}, r"NetworkConfig\.encode_knn must be < patch_points = 64; got 64"),
    ({"fusion_width": 28}, r"NetworkConfig\.fusion_width must be > position_width \+ code channels = 28; got 28"),
    ({"qstn_widths": (8, 16)}, r"NetworkConfig\.qstn_widths must be a tuple of at least 5 items; got \(8, 16\)"),
    ({"qstn": 1}, r"NetworkConfig.qstn must be a bool; got 1"),
    ({"fine_points": 64}, r"NetworkConfig\.fine_points must be > encode_knn = 4 and < patch_points = 64; got 64"),
    ({"fine_points": 16, "encode_knn": 16}, r"NetworkConfig\.fine_points must be > encode_knn = 16 and < "),
    ({"fine_points": 32, "patch_reach": 2}, r"NetworkConfig\.fine_points must be None unless patch_reach = 1"),
    ({"frame_rule": "band"}, r"NetworkConfig\.frame_rule must be 'wide' unless frame_points > patch_points = 64"),
    ({"frame_rule": "band", "frame_points": 128, "patch_reach": 2},
     r"NetworkConfig\.frame_rule must be 'wide' or 'residual' with patch_reach = 2 \(the band's plane is the K "),
    ({"frame_rule": "band", "frame_points": 128, "band_points": 128},
     r"NetworkConfig\.band_points must be None unless frame_rule = 'band' and band_points < frame_points = 128"),
    ({"frame_points": 128, "band_width": 6.0}, r"NetworkConfig\.band_width must be 4.0 unless frame_rule = 'band'"),
])
def test_bad_configs_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        NetworkConfig.tiny(**changes)


def test_network_refuses_a_non_config():
    with pytest.raises(ValueError, match=r"config must be a NetworkConfig; got dict"):
        Network({})


@pytest.mark.parametrize("patch, global_sample, message", [
    (torch.zeros(2, 63, 3), torch.zeros(2, 64, 3),
     r"patch must be a torch.float32 tensor \(B, 64, 3\) with B >= 1; got torch.float32 \(2, 63, 3\)"),
    (torch.zeros(2, 64, 2), torch.zeros(2, 64, 3), r"patch must be .*; got torch.float32 \(2, 64, 2\)"),
    (torch.zeros(2, 64, 3, dtype=torch.float64), torch.zeros(2, 64, 3),
     r"patch must be a torch.float32 tensor .*; got torch.float64 \(2, 64, 3\)"),
    (torch.zeros(64, 3), torch.zeros(2, 64, 3), r"patch must be .*; got torch.float32 \(64, 3\)"),
    (torch.zeros(1, 64, 3), torch.zeros(1, 64, 3),
     r"patch must hold B >= 2 patches in training mode \(BatchNorm\); got B = 1"),
    (torch.zeros(2, 64, 3), None, r"global_sample must be a tensor \(B, 64, 3\); got None"),
    (torch.zeros(2, 64, 3), torch.zeros(2, 60, 3),
     r"global_sample must be a torch.float32 tensor \(B, 64, 3\) with B >= 1; got torch.float32 \(2, 60, 3\)"),
    (torch.zeros(2, 64, 3), torch.zeros(3, 64, 3), r"global_sample must hold B = 2 samples like patch; got 3"),
])
def test_bad_inputs_are_refused(patch, global_sample, message):
    net = Network(NetworkConfig.tiny()).train()
    with pytest.raises(ValueError, match=message):
        net(patch, global_sample)


def test_single_branch_network_refuses_a_global_sample():
    net = Network(NetworkConfig.tiny(global_branch=False))
    with pytest.raises(ValueError, match=r"global_sample must be None for a network without the global branch"):
        net(torch.zeros(2, 64, 3), torch.zeros(2, 64, 3))


@pytest.mark.parametrize("call, message", [
    (lambda: to_pca_frame(torch.zeros(2, 4), torch.zeros(2, 3, 3)),
     r"vectors must be a float tensor \(B, 3\) or \(B, M, 3\); got torch.float32 \(2, 4\)"),
    (lambda: to_pca_frame(torch.zeros(2, 3), torch.zeros(3, 3, 3)),
     r"rotation must be a float tensor \(2, 3, 3\); got torch.float32 \(3, 3, 3\)"),
    (lambda: to_world(torch.zeros(2, 5, 3), torch.zeros(2, 3, 3), torch.zeros(2, 3)),
     r"frames must be a float tensor \(2, 3, 3\); got torch.float32 \(2, 3\)"),
])
def test_bad_frame_mappings_are_refused(call, message):
    with pytest.raises(ValueError, match=message):
        call()
