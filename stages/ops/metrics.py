"""Evaluation metrics of the PCPNet-family protocol (docs/method.md §1.2-1.4).

Per shape, on its P evaluated (.pidx) points: ``unoriented_angles`` and ``oriented_angles`` (the errors),
``rmse``, ``pgp_curve`` and ``pgp_auc`` (their summaries), and ``cnd_reference`` (the CND reference normals).

Across shapes (§1.3): ``category_mean`` averages per-shape values (RMSE or PGP curves) over a list's shapes, and
``table_average`` averages the category columns into the "Average" column.

Rows of pred and gt need not be unit length; they are normalised here. A zero-length row has no direction, so it is
refused with a ValueError naming the array and the first such row, rather than silently turning into NaN and
poisoning the shape's RMSE. Arithmetic is float64.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from stages.ops._checks import check_float_rows

__all__ = [
    "PGP_THRESHOLDS",
    "OrientedAngles",
    "unoriented_angles",
    "oriented_angles",
    "rmse",
    "pgp_curve",
    "pgp_auc",
    "cnd_reference",
    "category_mean",
    "table_average",
]

# Integer degrees 0..30: SHS logs the curve for 0..29; the extra 30 closes the interval the AUC integrates (§9.11).
PGP_THRESHOLDS: tuple[int, ...] = tuple(range(31))


class OrientedAngles(NamedTuple):
    """Oriented errors of one shape.

    angles: (P,) float64 degrees in [0, 180], after the global flip when it happened.
    flipped: whether every prediction of the shape was negated (more than half were beyond 90 degrees).
    """

    angles: np.ndarray
    flipped: bool


def unoriented_angles(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Sign-free angle between each predicted and GT normal: degrees(arccos(|<n_gt, n_pred>|)), in [0, 90].

    Args:
        pred: (P, 3) float, finite, no zero rows; predicted normals, any length and sign.
        gt: (P, 3) float, finite, no zero rows; ground-truth normals.

    Returns:
        (P,) float64: [p] point p's angle in degrees, in [0, 90].
    """
    return np.degrees(np.arccos(np.abs(_cosines(pred, gt))))


def oriented_angles(pred: np.ndarray, gt: np.ndarray, *, global_flip: bool = True) -> OrientedAngles:
    """Signed angle degrees(arccos(<n_gt, n_pred>)), in [0, 180], with SHS-Net's global-flip rule.

    With ``global_flip`` (the SHS variant, used for seed Table 2): if strictly more than half of the points have an
    angle above 90 degrees, every prediction of the shape is negated and the angles recomputed. Exactly half does not
    flip, and an angle of exactly 90 degrees does not count as beyond. Without it: the raw angles (HSurf/CMG variant).

    Args:
        pred: (P, 3) float, finite, no zero rows; predicted normals.
        gt: (P, 3) float, finite, no zero rows; ground-truth normals, consistently oriented.
        global_flip: apply the rule above.

    Returns:
        OrientedAngles(angles (P,) float64 degrees, flipped bool).
    """
    cosines = _cosines(pred, gt)
    angles = np.degrees(np.arccos(cosines))
    # Counted on the angles, as the reference scripts do, so a cosine rounding to exactly 90 degrees is not "beyond".
    flipped = bool(global_flip) and 2 * int(np.count_nonzero(angles > 90.0)) > angles.shape[0]
    if flipped:
        angles = np.degrees(np.arccos(-cosines))
    return OrientedAngles(angles=angles, flipped=flipped)


def rmse(angles: np.ndarray) -> float:
    """Per-shape RMSE of angle errors.

    Args:
        angles: (P,) float, finite, P >= 1: [p] point p's error in degrees.

    Returns:
        sqrt(mean_p angles[p]^2), in degrees.
    """
    angles = _check_angles(angles)
    return float(np.sqrt(np.mean(angles**2)))


def pgp_curve(angles: np.ndarray, thresholds: Sequence[float] | np.ndarray = PGP_THRESHOLDS) -> np.ndarray:
    """Percentage of good points: for each threshold alpha, the fraction of points with a < alpha (strict).

    Args:
        angles: (P,) finite angle errors in degrees, P >= 1.
        thresholds: (T,) finite thresholds in degrees; default the integers 0..30.

    Returns:
        (T,) float64: [t] the fraction of points with an error below thresholds[t], in [0, 1]; PGP(0) is always 0
        and a point exactly at alpha is not counted.
    """
    angles = np.sort(_check_angles(angles))
    thresholds = _check_thresholds(thresholds, increasing=False)
    # side="left" counts the elements strictly below each threshold.
    return np.searchsorted(angles, thresholds, side="left") / angles.shape[0]


def pgp_auc(curve: np.ndarray, thresholds: Sequence[float] | np.ndarray = PGP_THRESHOLDS) -> float:
    """Normalised area under a PGP curve: the trapezoid rule over ``thresholds``, divided by their span (§1.3, §9.11).

    Args:
        curve: (T,) PGP fractions in [0, 1] at ``thresholds`` (one shape's, or a list's mean curve).
        thresholds: (T,) strictly increasing degrees, T >= 2; default the integers 0..30, giving area / 30.

    Returns:
        float in [0, 1]: 1 would mean every point below every threshold.
    """
    thresholds = _check_thresholds(thresholds, increasing=True)
    curve = np.asarray(curve, dtype=np.float64)
    if curve.shape != thresholds.shape:
        raise ValueError(f"curve must have shape {thresholds.shape} like thresholds; got {curve.shape}")
    if not (np.isfinite(curve).all() and (curve >= 0).all() and (curve <= 1).all()):
        raise ValueError(f"curve must hold fractions in [0, 1]; got min {float(curve.min())}, max {float(curve.max())}")
    area = np.sum((curve[1:] + curve[:-1]) / 2 * np.diff(thresholds))
    return float(area / (thresholds[-1] - thresholds[0]))


def cnd_reference(noisy_points: np.ndarray, clean_points: np.ndarray, clean_normals: np.ndarray) -> np.ndarray:
    """CND reference normals (§1.4): for each evaluated point, the GT normal of the nearest clean point.

    Args:
        noisy_points: (P, 3) float, finite; positions of the evaluated points of the noisy shape.
        clean_points: (M, 3) float, finite, M >= 1; the clean twin's points (no index correspondence assumed).
        clean_normals: (M, 3) float, finite; the clean twin's GT normals, row i belonging to clean_points[i].

    Returns:
        (P, 3) normals, dtype of ``clean_normals``: row j is clean_normals[i] with i the nearest clean point to
        noisy_points[j] (Euclidean, exact kd-tree search; among equidistant points the kd-tree's choice). A clean
        shape evaluated against itself gets its own normals back, so CND equals RMSE there.
    """
    noisy_points = check_float_rows(noisy_points, "noisy_points", "n")
    clean_points = check_float_rows(clean_points, "clean_points", "n")
    clean_normals = check_float_rows(clean_normals, "clean_normals", "n")
    if clean_points.shape[0] == 0:
        raise ValueError("clean_points must hold at least one point (M, 3); got (0, 3)")
    if clean_normals.shape != clean_points.shape:
        raise ValueError(f"clean_normals must match clean_points {clean_points.shape}; got {clean_normals.shape}")
    nearest = cKDTree(clean_points).query(noisy_points, k=1)[1]
    return clean_normals[nearest]


def category_mean(
    per_shape: Mapping[str, float | np.ndarray], shapes: Iterable[str] | None = None
) -> float | np.ndarray:
    """Category value (§1.3): the arithmetic mean over a list's shapes of per-shape values, not a pooled RMSE.

    Args:
        per_shape: shape name -> that shape's value: a float (RMSE) or a (T,) array (PGP curve), all alike.
        shapes: the list's shape names (each once); default every key of ``per_shape``. Each must be present.

    Returns:
        float for scalar values, (T,) float64 for curves.
    """
    names = list(per_shape) if shapes is None else list(shapes)
    if not names:
        raise ValueError("category_mean needs at least one shape; got none")
    if len(set(names)) != len(names):
        repeated = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"shapes must name each shape once; repeated: {repeated}")
    missing = [n for n in names if n not in per_shape]
    if missing:
        raise ValueError(f"per_shape has no value for shapes {missing}")
    values = [np.asarray(per_shape[n], dtype=np.float64) for n in names]
    if len({v.shape for v in values}) != 1 or values[0].ndim > 1:
        found = sorted({v.shape for v in values})
        raise ValueError(f"per_shape values must be all floats or all (T,) arrays of one T; got shapes {found}")
    stacked = np.stack(values)
    if not np.isfinite(stacked).all():
        bad = [n for n, v in zip(names, values) if not np.isfinite(v).all()]
        raise ValueError(f"per_shape values must be finite; not for {bad}")
    mean = stacked.mean(axis=0)
    return float(mean) if mean.ndim == 0 else mean


def table_average(columns: Mapping[str, float] | Sequence[float], *, expected: Iterable[str] | None = None) -> float:
    """The "Average" column (§1.3): the plain mean of the category values, e.g. the 6 PCPNet columns.

    Args:
        columns: column name -> category value, or just the values.
        expected: column names that must be exactly the keys of ``columns`` (a mapping), so a missing column
            cannot silently shrink the average; default no check.

    Returns:
        float.
    """
    if expected is not None:
        if not isinstance(columns, Mapping):
            raise ValueError("columns must be a mapping of column name -> value when expected is given")
        want, have = list(expected), list(columns)
        if sorted(want) != sorted(have):
            raise ValueError(f"columns must be exactly {want}; got {have}")
    values = np.asarray(list(columns.values()) if isinstance(columns, Mapping) else list(columns), dtype=np.float64)
    if values.ndim != 1 or values.size == 0 or not np.isfinite(values).all():
        raise ValueError(f"columns must be a non-empty set of finite floats; got {values.tolist()}")
    return float(values.mean())


def _cosines(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Row-wise cosines of the angles between two sets of normals.

    Args:
        pred, gt: (P, 3) float, finite, no zero rows.

    Returns:
        (P,) float64: [p] the cosine of the angle between pred[p] and gt[p], clipped to [-1, 1] against rounding.
    """
    pred = _unit_rows("pred", pred)
    gt = _unit_rows("gt", gt)
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape (P, 3); got {pred.shape} and {gt.shape}")
    return np.clip(np.einsum("ij,ij->i", pred, gt), -1.0, 1.0)


def _unit_rows(name: str, vectors: np.ndarray) -> np.ndarray:
    vectors = check_float_rows(vectors, name, "n")
    lengths = np.linalg.norm(vectors, axis=1)
    zero = np.flatnonzero(lengths == 0)
    if zero.size:
        raise ValueError(
            f"{name} must have non-zero rows (a normal needs a direction); row {int(zero[0])} is zero "
            f"({zero.size} zero rows in all)"
        )
    return vectors / lengths[:, None]




def _check_angles(angles: np.ndarray) -> np.ndarray:
    angles = np.asarray(angles, dtype=np.float64)
    if angles.ndim != 1 or angles.size == 0:
        raise ValueError(f"angles must be a non-empty 1-D array (P,); got shape {angles.shape}")
    if not np.isfinite(angles).all():
        raise ValueError(f"angles must be finite; entry {int(np.flatnonzero(~np.isfinite(angles))[0])} is not")
    return angles


def _check_thresholds(thresholds: Sequence[float] | np.ndarray, *, increasing: bool) -> np.ndarray:
    thresholds = np.asarray(thresholds, dtype=np.float64)
    if thresholds.ndim != 1 or thresholds.size < (2 if increasing else 1) or not np.isfinite(thresholds).all():
        raise ValueError(
            f"thresholds must be a 1-D list of at least {2 if increasing else 1} finite degrees; got "
            f"{thresholds.tolist()}"
        )
    if increasing and not (np.diff(thresholds) > 0).all():
        raise ValueError(f"thresholds must be strictly increasing; got {thresholds.tolist()}")
    return thresholds
