"""PCPNet's analytic shapes: rounded boxes sampled uniformly by area, each point with its exact normal.

    sample_rounded_box(r, L (3,), n, rng) -> (points (n,3) f64, normals (n,3) f64 unit)
    sphere_analytic(n, rng), cylinder_analytic(n, rng), sheet_analytic(n, rng) -> the same, PCPNet's parameters

A rounded box is the Minkowski sum of the axis box [-L/2, L/2] (L = full side lengths) with a ball of radius r: six
flat faces (the box faces pushed out by r), twelve quarter-cylinders of radius r along the box edges and eight sphere
octants at the corners. At every point the outward normal is exactly (p - clip(p, -L/2, L/2)) / r.

Construction, as in ``sample_analytic.m`` (``roundedcube``, docs/protocol.md §2): one uniform draw per point
picks a piece with probability proportional to its area (corner sphere 4 pi r^2 in all; cylinders around axis a,
2 pi r L_a each group; face pairs 2 L_a L_b each); a corner point is r v + sign(v) L/2 for v uniform on the unit
sphere; an edge point has its axial coordinate uniform in [-L_a/2, L_a/2] and an angle t uniform in [0, 2 pi); a face
point has its two in-plane coordinates uniform and lies on either face of the pair with probability 1/2. That file
indexes ``L`` as side lengths (faces at +-(L/2 + r)), which is how the parameters read naturally too: the sheet
r = 0.01, L = (1.98, 0.5, 0) is then exactly 2 long and 0.02 thick. Our draws are vectorised (all piece choices first,
then each piece's coordinates in a fixed order), so values differ from MATLAB's but the law is the same.

Pieces of zero area (sides with L_a = 0) are never drawn. Analytic shapes have no density variants in the protocol.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.validation import Count, PositiveFloat, check

__all__ = [
    "AnalyticSpec",
    "ANALYTIC_SHAPES",
    "sample_rounded_box",
    "sphere_analytic",
    "cylinder_analytic",
    "sheet_analytic",
]

# Piece order for the area table: the corner sphere, cylinders around x, y, z, then face pairs normal to x, y, z.
_SPHERE, _CYLINDERS, _FACES = 0, (1, 2, 3), (4, 5, 6)


def sample_rounded_box(
    r: float, L: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``n`` points uniformly by area on the rounded box with corner radius ``r`` and box side lengths ``L``.

    Args:
        r: corner radius, a finite float > 0.
        L: (3,) float, finite, >= 0; side lengths of the inner box, centred at the origin.
        n: number of points, a positive int.
        rng: the only source of randomness.

    Returns:
        points (n, 3) float64 on the surface and normals (n, 3) float64, the exact outward unit normals.
    """
    check("r", r, PositiveFloat)
    side = np.asarray(L)
    if side.shape != (3,) or not np.issubdtype(side.dtype, np.number) or not np.all(np.isfinite(side) & (side >= 0)):
        raise ValueError(f"L must be a finite numeric array (3,) of side lengths >= 0; got {side.tolist()!r}")
    check("n", n, Count)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator; got {type(rng).__name__}")
    r = float(r)
    side = side.astype(np.float64)
    half = side / 2.0

    areas = np.array(
        [4.0 * np.pi * r * r]
        + [2.0 * np.pi * r * side[a] for a in range(3)]
        + [2.0 * side[(a + 1) % 3] * side[(a + 2) % 3] for a in range(3)]
    )
    cdf = np.cumsum(areas) / areas.sum()
    cdf[-1] = 1.0
    # side="right" gives zero-area pieces an empty interval, so they are never drawn.
    piece = np.searchsorted(cdf, rng.random(n), side="right")

    points = np.empty((n, 3))
    normals = np.empty((n, 3))
    rows = np.flatnonzero(piece == _SPHERE)
    v = rng.standard_normal((len(rows), 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    normals[rows] = v
    points[rows] = r * v + np.sign(v) * half
    for axis, code in enumerate(_CYLINDERS):
        rows = np.flatnonzero(piece == code)
        b, c = (axis + 1) % 3, (axis + 2) % 3
        along = (rng.random(len(rows)) - 0.5) * side[axis]
        t = rng.random(len(rows)) * (2.0 * np.pi)
        nb, nc = np.cos(t), np.sin(t)
        normals[rows, axis], normals[rows, b], normals[rows, c] = 0.0, nb, nc
        points[rows, axis] = along
        points[rows, b] = r * nb + np.sign(nb) * half[b]
        points[rows, c] = r * nc + np.sign(nc) * half[c]
    for axis, code in enumerate(_FACES):
        rows = np.flatnonzero(piece == code)
        b, c = (axis + 1) % 3, (axis + 2) % 3
        sign = np.where(rng.random(len(rows)) < 0.5, 1.0, -1.0)
        points[rows, b] = (rng.random(len(rows)) - 0.5) * side[b]
        points[rows, c] = (rng.random(len(rows)) - 0.5) * side[c]
        points[rows, axis] = sign * (half[axis] + r)
        normals[rows] = 0.0
        normals[rows, axis] = sign
    return points, normals


@dataclass(frozen=True)
class AnalyticSpec:
    """One of PCPNet's analytic test shapes: a rounded box with corner radius ``r`` and side lengths ``L``."""

    name: str
    r: float
    L: tuple[float, float, float]
    category: str
    description: str

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """points (n,3) f64 and exact unit normals (n,3) f64, as :func:`sample_rounded_box`."""
        return sample_rounded_box(self.r, np.array(self.L), n, rng)


ANALYTIC_SHAPES: dict[str, AnalyticSpec] = {
    spec.name: spec
    for spec in (
        AnalyticSpec("sphere_analytic", 1.0, (0.0, 0.0, 0.0), "smooth", "unit sphere (roundedcube r=1, L=0)"),
        AnalyticSpec(
            "cylinder_analytic", 1.0, (2.0, 0.0, 0.0), "smooth", "capsule along x: radius 1, straight part 2 long"
        ),
        AnalyticSpec(
            "sheet_analytic", 0.01, (1.98, 0.5, 0.0), "thin", "2 x 0.52 x 0.02 sheet with fully rounded rims"
        ),
    )
}
"""PCPNet's three analytic test shapes by name (their ``<name>100k`` files); all are test shapes."""


def sphere_analytic(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """PCPNet's sphere_analytic (r=1, L=0): points (n,3) f64 on the unit sphere and their normals, equal to them."""
    return ANALYTIC_SHAPES["sphere_analytic"].sample(n, rng)


def cylinder_analytic(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """PCPNet's cylinder_analytic (r=1, L=(2,0,0)): points (n,3) f64 on a capsule along x, exact normals (n,3)."""
    return ANALYTIC_SHAPES["cylinder_analytic"].sample(n, rng)


def sheet_analytic(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """PCPNet's sheet_analytic (r=0.01, L=(1.98,0.5,0)): points (n,3) f64 on a thin sheet, exact normals (n,3)."""
    return ANALYTIC_SHAPES["sheet_analytic"].sample(n, rng)
