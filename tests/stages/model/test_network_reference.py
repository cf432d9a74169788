"""The channels-last network (1x1 convs as F.linear, split convs, eval BatchNorm folded) against the plain
channels-first forward of the same layers (as of commit f46c039), kept below as ``_reference`` and run on the same
modules, so on the same
parameters: the same function, outputs, parameter gradients and BatchNorm running statistics, in train and eval
mode.

Float64 shows the math is the same (agreement to ~1e-11). In float32 eval mode both are within 1e-5 of each other.
In float32 training mode BatchNorm's batch statistics amplify rounding: at random init the reference's own
gradients are off its float64 ones by more than their size (some channels have almost no variance), so there the
shipped (trained) model is used, and the network is held to the reference's distance from float64.
"""
import copy

import pytest
import torch
from torch.nn import functional as F

from stages.model.config import NetworkConfig
from stages.model.losses import LossTargets, total_loss
from stages.model.network import Network, NetworkOutput
from stages.model.qstn import quat_to_rotmat
from stages.training.trainer import PROFILES
from tests.stages.model.test_network import _inputs


def _reference(net: Network, patch: torch.Tensor, global_sample: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
    """(normal, rotation, weights, neighbour_normals) by the channels-first forward of f46c039 on net's modules."""
    if net.qstn is None:
        rotation = torch.eye(3, dtype=patch.dtype).expand(len(patch), 3, 3)
    else:
        pooled = net.qstn.points(patch.transpose(1, 2)).amax(dim=2)
        rotation = quat_to_rotmat(F.normalize(net.qstn.head(pooled) + net.qstn.identity, dim=1))
        patch = patch @ rotation
        if global_sample is not None:
            global_sample = global_sample @ rotation
    config = net.config
    kept, m = config.patch_points // 4 // 2, config.neighbours
    idx = None
    if config.encode_knn > 1:
        distances = torch.cdist(patch, patch)
        distances.diagonal(dim1=1, dim2=2).fill_(float("inf"))
        idx = distances.topk(config.encode_knn, dim=2, largest=False).indices
    local, distance_weights = _encoder(net.local_encoder, patch, idx)
    if net.global_encoder is not None:
        code = _encoder(net.global_encoder, global_sample, None)[0].amax(dim=2, keepdim=True)
        local = torch.cat([local, code.expand(-1, -1, kept)], dim=1)
    y0 = net.join(local)
    y1 = _pile(net.piles[0], y0, kept, distance_weights)
    y2 = _pile(net.piles[1], y1, m, distance_weights) + y1[:, :, :m] + y0[:, :, :m]
    feat = net.refine(_pile(net.piles[2], y2, m, distance_weights))
    weights = 0.01 + torch.sigmoid(net.weight_head(feat))
    weighted = net.weighted(feat * weights)
    attention = torch.softmax(net.query(weighted), dim=2).amax(dim=1, keepdim=True)
    normal = F.normalize(net.normal_head((net.value(weighted) * attention).sum(dim=2)), dim=1)
    neighbour_normals = F.normalize(net.neighbour_head(feat.transpose(1, 2)), dim=2)
    return normal, rotation, weights.squeeze(1), neighbour_normals


def _gather(x, idx):
    (b, c, n), k = x.shape, idx.shape[2]
    return x.gather(2, idx.reshape(b, 1, n * k).expand(b, c, n * k)).view(b, c, n, k)


def _graph_conv(conv, x, pos, idx):
    if idx is None:
        edges = centre = x
    else:
        neighbours = _gather(x, idx)
        centre = x.unsqueeze(3).expand_as(neighbours)
        if conv.relative:
            edges = torch.cat([_gather(pos, idx) - pos.unsqueeze(3), neighbours - centre], dim=1)
        else:
            edges = torch.cat([centre, neighbours, neighbours - centre], dim=1)
        edges, centre = edges.flatten(2), centre.flatten(2)
    y = torch.cat([conv.first(edges), centre], dim=1)
    for layer in conv.dense:
        y = torch.cat([layer(y), y], dim=1)
    y = conv.out(y)
    return y if idx is None else y.view(len(x), -1, x.shape[2], idx.shape[2]).amax(dim=3)


def _pile(pile, x, keep, weights):
    pooled = pile.spread(x * weights[:, :, : x.shape[2]]).amax(dim=2, keepdim=True)
    return pile.out(torch.cat([x[:, :, :keep], pile.summary(pooled).expand(-1, -1, keep)], dim=1))


def _encoder(encoder, points, idx):
    pos = points.transpose(1, 2)
    x = pos
    for trans, conv in zip(encoder.encode.trans, encoder.encode.convs, strict=True):
        x = _graph_conv(conv, trans(x), pos, idx)
    fusion = encoder.fusion
    embedding = fusion.embed(pos)
    fused = fusion.before(torch.cat([embedding, x], dim=1))
    fused = fusion.after(torch.cat([fused, embedding, x], dim=1))
    y = encoder.lift(torch.cat([x, fused], dim=1))
    distance = pos.norm(dim=1)
    weights = torch.sigmoid(-encoder.alpha * distance + encoder.beta)
    total = weights.sum(dim=1, keepdim=True)
    weights = (weights / (total + (total == 0) + 1e-6) * distance.shape[1]).unsqueeze(1)
    n, piles = encoder.n, encoder.piles
    y1 = _pile(piles[0], y, 2 * n, weights)
    y2 = _pile(piles[1], y1, n, weights) + y1[:, :, :n]
    y3 = _pile(piles[2], y2, n, weights)
    y4 = _pile(piles[3], y3, n // 2, weights) + y3[:, :, : n // 2]
    y5 = _pile(piles[4], y4, n // 2, weights)
    return encoder.head(y5), weights[:, :, : n // 2]


def _network(config: NetworkConfig, dtype: torch.dtype) -> Network:
    """A network with a rotating QSTN and BatchNorm statistics and affines away from their defaults."""
    torch.manual_seed(0)
    net = Network(config).to(dtype)
    with torch.no_grad():
        if net.qstn is not None:
            net.qstn.head[-1].weight.normal_(0, 0.1)
        for module in net.modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                module.running_mean.normal_(0, 0.1)
                module.running_var.uniform_(0.5, 2)
                module.weight.normal_(1, 0.2)
                module.bias.normal_(0, 0.1)
    return net


def _step(net: Network, forward, batch: int, train: bool, dtype: torch.dtype):
    """(outputs, parameter gradients, state_dict afterwards) of one loss on a copy of net, by ``forward``."""
    net = copy.deepcopy(net).train(train)
    patch, global_sample = _inputs(net.config, batch)
    patch = patch.to(dtype)
    global_sample = None if global_sample is None else global_sample.to(dtype)
    outputs = forward(net, patch, global_sample)
    generator = torch.Generator().manual_seed(1)
    normals = F.normalize(torch.randn(batch, net.config.patch_points, 3, generator=generator, dtype=dtype), dim=2)
    loss, _ = total_loss(NetworkOutput(*outputs), LossTargets(normals[:, 0], normals, patch),
                         torch.rand(batch, generator=generator, dtype=dtype))
    loss.backward()
    return [o.detach() for o in outputs], {k: p.grad for k, p in net.named_parameters()}, net.state_dict()


def _new(net, patch, global_sample):
    return tuple(net(patch, global_sample))


def _raw_neighbours(net, patch, global_sample):
    """_new's outputs with the neighbour normals as the neighbour head gives them, before F.normalize: normalizing
    divides a row's rounding by the row's length, which the exact function does not bound."""
    raw = []
    hook = net.neighbour_head.register_forward_hook(lambda module, args, out: raw.append(out))
    try:
        normal, rotation, weights, _ = _new(net, patch, global_sample)
    finally:
        hook.remove()
    return normal, rotation, weights, raw[0]


def _errors(got, want) -> tuple[float, float]:
    """(largest output error relative to that output's largest entry, largest gradient error relative to the
    largest gradient entry of any parameter: a parameter whose gradient is 0 in exact math, query.bias under the
    softmax, has only rounding noise of its own)."""
    (outputs, grads, _), (ref_outputs, ref_grads, _) = got, want
    scale = max(float(g.abs().max()) for g in ref_grads.values())
    out = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(outputs, ref_outputs, strict=True))
    return out, max(float((grads[k] - ref_grads[k]).abs().max()) for k in ref_grads) / scale


CONFIGS = {"tiny": NetworkConfig.tiny(), "per-point": NetworkConfig.tiny(encode_knn=1),
           "bare": NetworkConfig.tiny(global_branch=False, qstn=False), "cpu": PROFILES["cpu"].network}


@pytest.mark.parametrize("name", CONFIGS)
@pytest.mark.parametrize("train", [True, False])
def test_float64_matches_the_channels_first_reference(name, train):
    net = _network(CONFIGS[name], torch.float64)
    got, want = _step(net, _new, 4, train, torch.float64), _step(net, _reference, 4, train, torch.float64)
    out, grad = _errors(got, want)
    assert out < 1e-10 and grad < 1e-10, (out, grad)
    assert got[2].keys() == want[2].keys()
    for key, value in want[2].items():  # the running statistics a training step updates
        torch.testing.assert_close(got[2][key], value, rtol=1e-12, atol=1e-12)


def test_float32_eval_matches_the_reference_within_1e_5():
    net = _network(CONFIGS["cpu"], torch.float32)
    out, grad = _errors(_step(net, _new, 8, False, torch.float32), _step(net, _reference, 8, False, torch.float32))
    assert out < 1e-5 and grad < 1e-5, (out, grad)


def _shipped() -> list[str]:
    from stages import pretrained

    return sorted(path.stem for path in pretrained.FOLDER.glob("*.json"))


@pytest.mark.parametrize("name", _shipped())
def test_float32_training_mode_of_a_shipped_model_is_as_close_to_float64_as_the_reference(name):
    from stages import pretrained
    from stages.formats.model_file import load_model_file
    from stages.training.inference import network_from_parts

    model = load_model_file(pretrained.card(name).verified_file())
    net = network_from_parts(model.network, model.weights, model.layout)
    # the reference predates the fine scale's branch: there float64 is the network's own (the same function as the
    # reference's wherever both run: the float64 test above), and only outputs are compared, since BatchNorm's batch
    # statistics leave float32 gradients no closer than their size (see the module docstring); the neighbour normals
    # before their normalization, whose rows here run down to 1/32 of the median row's length
    reference_runs = net.config.fine_points is None
    exact = _step(net.double(), _reference if reference_runs else _raw_neighbours, 16, True, torch.float64)
    net.float()
    ours = _errors(_step(net, _new if reference_runs else _raw_neighbours, 16, True, torch.float32), exact)
    if not reference_runs:
        # measured: ours_n_cpu_fine16_synth 1.3e-5, ours_n_cpu_ridged_synth 1.0e-5 (after normalization 1.0e-3, all
        # in one row of length 0.07 against the median's 2.3, and 4.3e-5)
        assert ours[0] < 1e-4, ours
        return
    theirs = _errors(_step(net, _reference, 16, True, torch.float32), exact)
    # measured (largest relative output error, ours vs the reference's): ours_n_cpu_synth 2.6e-5 vs 1.2e-5,
    # ours_n_cpu_f512_synth 6.8e-5 vs 7.4e-6, both in per-neighbour outputs, under BatchNorm over a batch of 16,
    # which amplifies rounding; either is far inside float32's reach of the float64 outputs (1e-4 of their scale)
    assert ours[0] < max(3 * theirs[0], 1e-4) and ours[1] < 3 * theirs[1], (ours, theirs)
