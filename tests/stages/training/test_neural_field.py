"""The neural gradient field on a sphere (true normals = positions), its config declarations and determinism."""
import dataclasses
import math

import numpy as np
import pytest

from stages.training.neural_field import (
    NeuralGFConfig,
    NeuralGFModel,
    _learning_rate,
    _make_queries,
    fit_neural_gf,
    gradient_normals,
    orient_neural_gf,
    outward_normals,
)
from tests.stages.ops.test_orient_mst import pca_of, sphere_with_normals

# A few seconds per fit on one core; enough for a sphere.
TINY = NeuralGFConfig(hidden_layers=2, hidden_width=32, iterations=250, warmup_iterations=125, lr=5e-3,
                      queries_per_iteration=500, raw_per_iteration=250, copies=4, dis_k=10, device="cpu", threads=1)
N = 1200


@pytest.fixture(scope="module")
def sphere():
    return sphere_with_normals(N, seed=11)


@pytest.fixture(scope="module")
def model(sphere):
    return fit_neural_gf(sphere[0], TINY, seed=0)


def _sign_free_degrees(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    dots = np.abs(np.einsum("ij,ij->i", a.astype(np.float64), b))
    return np.degrees(np.arccos(np.clip(dots, 0.0, 1.0)))


def test_gradient_normals_are_radial_and_inward(sphere, model):
    points, truth = sphere
    normals = gradient_normals(model, points)
    assert normals.dtype == np.float32 and normals.shape == (N, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    assert (_sign_free_degrees(normals, truth) < 20).mean() > 0.95
    # NeuralGF's convention (docs/method.md §9.10): f > 0 inside, so the gradient points towards the centre.
    assert (np.einsum("ij,ij->i", normals, truth) < 0).mean() > 0.95
    assert model.losses.shape == (TINY.iterations,) and model.losses[-1] < model.losses[0]


def test_outward_normals_negate_the_inward_gradient(sphere, model):
    points, truth = sphere
    np.testing.assert_array_equal(outward_normals(model, points), -gradient_normals(model, points))
    assert (np.einsum("ij,ij->i", outward_normals(model, points), truth) > 0).mean() > 0.95


def test_orient_neural_gf_orients_pca_normals_outward(sphere):
    points, truth = sphere
    normals = pca_of(points)
    # Scramble the signs so that nothing but the field can orient them.
    normals = normals * np.random.default_rng(12).choice([-1.0, 1.0], size=(N, 1)).astype(np.float32)
    oriented = orient_neural_gf(points, normals, TINY, seed=0)
    assert oriented.dtype == np.float32
    np.testing.assert_array_equal(np.abs(oriented), np.abs(normals))
    assert (np.einsum("ij,ij->i", oriented, truth) > 0).mean() > 0.95


def test_equal_seeds_give_identical_fits(sphere, model):
    points = sphere[0]
    again = fit_neural_gf(points, TINY, seed=0)
    np.testing.assert_array_equal(again.losses, model.losses)
    np.testing.assert_array_equal(gradient_normals(again, points), gradient_normals(model, points))
    other = fit_neural_gf(points, dataclasses.replace(TINY, iterations=20, warmup_iterations=10), seed=1)
    assert not np.array_equal(other.losses, model.losses[:20])


def test_gradient_normals_do_not_depend_on_the_block(sphere, model):
    points = sphere[0]
    small = NeuralGFModel(model.network, model.centre, model.scale, model.losses,
                          dataclasses.replace(model.config, inference_block=7))
    np.testing.assert_allclose(gradient_normals(small, points), gradient_normals(model, points), atol=1e-6)


def test_queries_displacement_and_neighbours():
    rng = np.random.default_rng(13)
    cloud = sphere_with_normals(3000, seed=14)[0] / 2
    config = dataclasses.replace(TINY, copies=5, dis_k=7, dis_scale=0.2)
    queries, neighbours = _make_queries(cloud, config, rng)
    assert queries.shape == (15000, 3) and queries.dtype == np.float32
    assert neighbours.shape == (15000, 8) and neighbours.dtype == np.int32
    # Copy c of point i is cloud[i] + N(0, 1) * sigma_i * 0.2 (N = 3000 < 20000: no enlargement).
    sigma = np.sort(np.linalg.norm(cloud[:, None] - cloud[None], axis=-1), axis=1)[:, 7]
    scaled = (queries.reshape(5, 3000, 3) - cloud) / (sigma[:, None] * 0.2)
    assert abs(scaled.std() - 1.0) < 0.02 and abs(scaled.mean()) < 0.02
    # Column 0 is each query's nearest raw point, the rest sorted by distance.
    dist = np.linalg.norm(cloud[neighbours] - queries[:, None], axis=-1)
    assert (np.diff(dist, axis=1) >= 0).all()
    brute = np.linalg.norm(queries[:500, None] - cloud[None], axis=-1).min(axis=1)
    np.testing.assert_allclose(dist[:500, 0], brute, rtol=1e-5)


def test_learning_rate_schedule():
    config = dataclasses.replace(TINY, iterations=100, warmup_iterations=40, lr=0.01)
    assert math.isclose(_learning_rate(20, config), 0.005)
    assert math.isclose(_learning_rate(40, config), 0.01)
    assert math.isclose(_learning_rate(70, config), 0.005)
    assert math.isclose(_learning_rate(100, config), 0.0, abs_tol=1e-15)


def test_profiles():
    paper = NeuralGFConfig.paper()
    assert (paper.hidden_layers, paper.hidden_width, paper.iterations, paper.warmup_iterations) == (8, 256, 20000,
                                                                                                    10000)
    assert (paper.lr, paper.queries_per_iteration, paper.raw_per_iteration) == (1e-3, 5000, 2500)
    assert (paper.copies, paper.dis_k, paper.dis_scale, paper.inference_block) == (None, 25, 0.15, 200_000)
    cpu = NeuralGFConfig.cpu()
    assert cpu.iterations < paper.iterations and cpu.hidden_width < paper.hidden_width
    assert (cpu.dis_k, cpu.dis_scale) == (paper.dis_k, paper.dis_scale)


def test_config_accepts_optional_none_and_rejects_long_warmup():
    assert NeuralGFConfig(copies=None, threads=None).copies is None
    with pytest.raises(ValueError, match=r"warmup_iterations must be < iterations = 100; got 100"):
        NeuralGFConfig(iterations=100, warmup_iterations=100)


def test_fit_rejects():
    points = sphere_with_normals(50, seed=15)[0]
    with pytest.raises(ValueError, match=r"at least max\(dis_k \+ 1, 8\) = 11 points; got 10"):
        fit_neural_gf(points[:10], TINY)
    with pytest.raises(ValueError, match=r"seed must be >= 0; got -1"):
        fit_neural_gf(points, TINY, seed=-1)
    with pytest.raises(ValueError, match=r"config must be a NeuralGFConfig; got dict"):
        fit_neural_gf(points, {"iterations": 3})
    with pytest.raises(ValueError, match=r"non-zero extent"):
        fit_neural_gf(np.ones((50, 3)), TINY)
    with pytest.raises(ValueError, match=r"points must be float32 or float64 \(N, 3\)"):
        fit_neural_gf(points[:, :2], TINY)
    with pytest.raises(ValueError, match=r"model must be a NeuralGFModel; got str"):
        gradient_normals("model", points)
    with pytest.raises(ValueError, match=r"normals must have one row per point \(N = 50, 3\); got \(49, 3\)"):
        orient_neural_gf(points, points[:49], TINY)
