"""Evaluation metrics against hand-built cases with known answers (docs/method.md §1.2-1.4)."""
import numpy as np
import pytest

from stages.ops.metrics import (
    PGP_THRESHOLDS,
    category_mean,
    cnd_reference,
    oriented_angles,
    pgp_auc,
    pgp_curve,
    rmse,
    table_average,
    unoriented_angles,
)

# Seed Table 1, PCA (PCPNet) row, and its quoted average (docs/method.md §1.3).
_PCA_ROW = {"None": 12.29, "0.12%": 12.87, "0.6%": 18.38, "1.2%": 27.52, "Striped": 13.66, "Gradient": 12.81}


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _rotated(gt: np.ndarray, degrees, rng: np.random.Generator) -> np.ndarray:
    """Each row of gt turned by degrees[i] about an axis perpendicular to it, so the angle between them is exact."""
    axis = np.cross(gt, rng.normal(size=gt.shape))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    theta = np.radians(np.broadcast_to(degrees, gt.shape[:1]))[:, None]
    return gt * np.cos(theta) + np.cross(axis, gt) * np.sin(theta)


@pytest.mark.parametrize("degrees, unoriented", [(0, 0), (10, 10), (30, 30), (89, 89), (90, 90), (120, 60),
                                                 (150, 30), (180, 0)])
def test_unoriented_known_angles(degrees, unoriented):
    rng = np.random.default_rng(0)
    gt = _unit(rng, 200)
    np.testing.assert_allclose(unoriented_angles(_rotated(gt, degrees, rng), gt), unoriented, atol=1e-5)


def test_length_and_sign_of_rows_do_not_matter():
    rng = np.random.default_rng(1)
    gt = _unit(rng, 100)
    pred = _rotated(gt, rng.uniform(0, 180, size=100), rng)
    scaled = pred * rng.uniform(0.01, 100, size=(100, 1)) * rng.choice([-1.0, 1.0], size=(100, 1))
    np.testing.assert_allclose(unoriented_angles(scaled, gt * 3.0), unoriented_angles(pred, gt), atol=1e-9)


def test_identical_rows_give_zero_not_nan():
    # The dot product of a unit vector with itself can round above 1; the clip keeps arccos defined.
    v = np.array([[0.1, 0.2, 0.3], [1e-3, 1.0, 1e3], [1.0, 1.0, 1.0]])
    np.testing.assert_allclose(unoriented_angles(v, v), 0.0, atol=1e-5)
    np.testing.assert_allclose(oriented_angles(v, v).angles, 0.0, atol=1e-5)


def test_oriented_30_and_150():
    rng = np.random.default_rng(2)
    gt = _unit(rng, 50)
    small = oriented_angles(_rotated(gt, 30, rng), gt)
    np.testing.assert_allclose(small.angles, 30, atol=1e-6)
    assert small.flipped is False
    pred = _rotated(gt, 150, rng)
    flipped = oriented_angles(pred, gt)
    np.testing.assert_allclose(flipped.angles, 30, atol=1e-6)
    assert flipped.flipped is True
    raw = oriented_angles(pred, gt, global_flip=False)
    np.testing.assert_allclose(raw.angles, 150, atol=1e-6)
    assert raw.flipped is False


@pytest.mark.parametrize("n_points, n_wrong, flips", [(10, 5, False), (10, 6, True), (7, 3, False), (7, 4, True),
                                                      (1, 1, True), (2, 1, False)])
def test_global_flip_needs_strictly_more_than_half(n_points, n_wrong, flips):
    rng = np.random.default_rng(3)
    gt = _unit(rng, n_points)
    degrees = np.where(np.arange(n_points) < n_wrong, 150.0, 30.0)
    result = oriented_angles(_rotated(gt, degrees, rng), gt)
    assert result.flipped is flips
    np.testing.assert_allclose(result.angles, 180.0 - degrees if flips else degrees, atol=1e-6)


def test_right_angles_do_not_count_as_wrong():
    gt = np.tile([0.0, 0.0, 1.0], (4, 1))
    pred = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [-0.5, 0.0, -1.0]])
    # Three points at exactly 90 degrees and one beyond: 1 of 4 is not more than half.
    result = oriented_angles(pred, gt)
    assert result.flipped is False
    np.testing.assert_allclose(result.angles[:3], 90.0)
    assert result.angles[3] > 90.0


def test_rmse_closed_forms():
    assert rmse(np.array([3.0, 4.0])) == pytest.approx(np.sqrt(12.5))
    assert rmse(np.full(17, 2.5)) == pytest.approx(2.5)
    rng = np.random.default_rng(4)
    gt = _unit(rng, 300)
    assert rmse(unoriented_angles(_rotated(gt, 30, rng), gt)) == pytest.approx(30.0, abs=1e-6)


def test_pgp_is_strict_at_a_threshold_equal_to_an_error():
    angles = np.array([0.0, 5.0, 5.0, 10.0, 29.5])
    curve = pgp_curve(angles, thresholds=[0, 5, 6, 10, 11, 30])
    np.testing.assert_array_equal(curve, [0.0, 0.2, 0.6, 0.6, 0.8, 1.0])


def test_pgp_default_curve():
    curve = pgp_curve(np.array([0.5, 3.0, 45.0]))
    assert curve.shape == (31,) and len(PGP_THRESHOLDS) == 31
    assert curve[0] == 0.0 and curve[1] == pytest.approx(1 / 3) and curve[4] == pytest.approx(2 / 3)
    assert curve[30] == pytest.approx(2 / 3)  # the 45-degree point is never good


def test_pgp_auc_closed_forms():
    # Errors 0.5, 1.5, ..., 29.5: exactly alpha of 30 lie below integer alpha, so PGP(alpha) = alpha / 30, area 1/2.
    assert pgp_auc(pgp_curve(np.arange(30) + 0.5)) == pytest.approx(0.5, abs=1e-15)
    # All errors zero: PGP is 0 at 0 (strict) and 1 from 1 on, so the area is (0.5 + 29) / 30.
    assert pgp_auc(pgp_curve(np.zeros(10))) == pytest.approx(29.5 / 30)
    assert pgp_auc(pgp_curve(np.full(10, 30.0))) == 0.0
    assert pgp_auc(np.array([0.0, 1.0]), thresholds=[0, 10]) == pytest.approx(0.5)


def test_cnd_reference_takes_the_nearest_clean_normal():
    rng = np.random.default_rng(5)
    ticks = np.arange(5.0)
    clean = np.stack(np.meshgrid(ticks, ticks, [0.0]), axis=-1).reshape(-1, 3)  # unit-spaced, 25 points
    clean_normals = _unit(rng, 25)
    picks = rng.choice(25, size=12, replace=True)
    # Each noisy point lies within 0.4 of its clean point, so that clean point is its nearest (spacing 1).
    offsets = rng.normal(size=(12, 3))
    offsets *= rng.uniform(0, 0.4, size=(12, 1)) / np.linalg.norm(offsets, axis=1, keepdims=True)
    reference = cnd_reference(clean[picks] + offsets, clean, clean_normals)
    np.testing.assert_array_equal(reference, clean_normals[picks])


def test_cnd_of_a_clean_shape_against_itself_is_rmse():
    rng = np.random.default_rng(6)
    points = rng.uniform(size=(500, 3))
    gt = _unit(rng, 500)
    np.testing.assert_array_equal(cnd_reference(points, points, gt), gt)
    pred = _rotated(gt, rng.uniform(0, 40, size=500), rng)
    assert rmse(unoriented_angles(pred, cnd_reference(points, points, gt))) == rmse(unoriented_angles(pred, gt))


def test_aggregation_reproduces_the_pca_row():
    # Three shapes per column spread about the quoted value: the category value is the mean of per-shape RMSEs.
    per_column = {col: {f"shape{i}": value + delta for i, delta in enumerate((-1.5, 0.25, 1.25))}
                  for col, value in _PCA_ROW.items()}
    columns = {col: category_mean(shapes) for col, shapes in per_column.items()}
    for col, value in _PCA_ROW.items():
        assert columns[col] == pytest.approx(value)
    assert table_average(columns, expected=list(_PCA_ROW)) == pytest.approx(16.255)
    assert table_average(list(_PCA_ROW.values())) == pytest.approx(16.255)


def test_category_mean_is_a_mean_of_shape_rmses_not_a_pooled_rmse():
    per_shape = {"a": rmse(np.array([1.0])), "b": rmse(np.full(3, 3.0)), "c": 100.0}
    assert category_mean(per_shape, shapes=["a", "b"]) == pytest.approx(2.0)  # pooled would be sqrt(7)


def test_category_mean_of_pgp_curves():
    curves = {"a": pgp_curve(np.array([0.5, 20.0])), "b": pgp_curve(np.array([2.5]))}
    mean = category_mean(curves)
    np.testing.assert_allclose(mean, (curves["a"] + curves["b"]) / 2)
    assert mean.shape == (31,)


_V = np.eye(3)[[0, 1, 2, 0]]


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: unoriented_angles(_V[:, :2], _V), r"pred must be a float array \(n, 3\); got float64 \(4, 2\)"),
        (lambda: unoriented_angles(_V, _V.astype(int)), r"gt must be a float array \(n, 3\); got int64 \(4, 3\)"),
        (lambda: unoriented_angles(_V, _V[:3]), r"pred and gt must have the same shape \(P, 3\); got \(4, 3\) and "
                                                r"\(3, 3\)"),
        (lambda: unoriented_angles(np.where(np.arange(4)[:, None] == 2, np.inf, _V), _V),
         r"pred must be finite; row 2 is"),
        (lambda: unoriented_angles(_V * (np.arange(4) != 1)[:, None], _V),
         r"pred must have non-zero rows .*; row 1 is zero \(1 zero rows in all\)"),
        (lambda: oriented_angles(_V, np.zeros((4, 3))), r"gt must have non-zero rows .*; row 0 is zero \(4 zero rows"),
        (lambda: rmse(np.array([])), r"angles must be a non-empty 1-D array \(P,\); got shape \(0,\)"),
        (lambda: rmse(np.ones((2, 2))), r"angles must be a non-empty 1-D array \(P,\); got shape \(2, 2\)"),
        (lambda: rmse(np.array([1.0, np.nan])), r"angles must be finite; entry 1 is not"),
        (lambda: pgp_curve(np.ones(3), thresholds=[]), r"thresholds must be a 1-D list of at least 1 finite degrees"),
        (lambda: pgp_auc(np.ones(31), thresholds=[0, 10, 5]), r"thresholds must be strictly increasing; got"),
        (lambda: pgp_auc(np.ones(1), thresholds=[0]), r"thresholds must be a 1-D list of at least 2 finite degrees"),
        (lambda: pgp_auc(np.ones(30)), r"curve must have shape \(31,\) like thresholds; got \(30,\)"),
        (lambda: pgp_auc(np.full(31, 1.5)), r"curve must hold fractions in \[0, 1\]; got min 1.5, max 1.5"),
        (lambda: cnd_reference(_V, np.zeros((0, 3)), np.zeros((0, 3))),
         r"clean_points must hold at least one point \(M, 3\); got \(0, 3\)"),
        (lambda: cnd_reference(_V, _V, _V[:3]), r"clean_normals must match clean_points \(4, 3\); got \(3, 3\)"),
        (lambda: cnd_reference(_V[:, :2], _V, _V), r"noisy_points must be a float array \(n, 3\)"),
        (lambda: category_mean({}), r"category_mean needs at least one shape; got none"),
        (lambda: category_mean({"a": 1.0}, shapes=["a", "a"]), r"shapes must name each shape once; repeated: \['a'\]"),
        (lambda: category_mean({"a": 1.0}, shapes=["a", "b"]), r"per_shape has no value for shapes \['b'\]"),
        (lambda: category_mean({"a": 1.0, "b": np.ones(31)}),
         r"per_shape values must be all floats or all \(T,\) arrays of one T; got shapes \[\(\), \(31,\)\]"),
        (lambda: category_mean({"a": 1.0, "b": np.nan}), r"per_shape values must be finite; not for \['b'\]"),
        (lambda: table_average([]), r"columns must be a non-empty set of finite floats; got \[\]"),
        (lambda: table_average({"None": 1.0}, expected=["None", "0.12%"]),
         r"columns must be exactly \['None', '0.12%'\]; got \['None'\]"),
        (lambda: table_average([1.0, 2.0], expected=["None"]),
         r"columns must be a mapping of column name -> value when expected is given"),
    ],
)
def test_validation_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()
