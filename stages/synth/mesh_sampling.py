"""Uniform (or density-weighted) point sampling on a triangle mesh, as the PCPNet generator does it.

    sample_mesh(vertices (V,3) f64, faces (F,3) int, n, rng, face_weights=None (F,) f64)
        -> MeshSample(points (n,3) f64, normals (n,3) f64, face_ids (n,) i64)

face_ids[i] = f means point i lies on triangle faces[f] and normals[i] is that triangle's unit normal.

The protocol (docs/protocol.md §1, ``sample_mesh.m``): a face is drawn with probability proportional to its area times
its density weight; the point is placed with uniform barycentric coordinates by the square-root trick,
p = (1 - sqrt(u)) a + sqrt(u)(1 - v) b + sqrt(u) v c for u, v uniform in [0, 1); the ground-truth normal is the
normalised face normal cross(b - a, c - a), constant over the triangle (not interpolated), so it is outward exactly
when the mesh is wound counter-clockwise seen from outside.

Randomness comes only from the ``rng`` argument, drawn in a fixed order (n face draws, then n u, then n v), so equal
generator states give identical samples.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pipeline.validation import Count, check
from stages.synth._checks import as_point_rows

__all__ = ["MeshSample", "sample_mesh"]

# A triangle whose doubled area is below this fraction of the largest one has a normal that is rounding noise
# (collinear vertices give |cross| ~ 1e-17 rather than 0), so it counts as degenerate and is never drawn.
_DEGENERATE_RELATIVE_AREA = 1e-12


class MeshSample(NamedTuple):
    """Points on a mesh: points (n,3) f64, normals (n,3) f64 unit, face_ids (n,) i64 into the mesh's faces."""

    points: np.ndarray
    normals: np.ndarray
    face_ids: np.ndarray


def sample_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    rng: np.random.Generator,
    face_weights: np.ndarray | None = None,
) -> MeshSample:
    """Draw ``n`` points on the surface, face chosen by area (times ``face_weights``), uniform inside the face.

    Args:
        vertices: (V, 3) float, finite; vertex positions.
        faces: (F, 3) integer, entries in [0, V); faces[f] = (a, b, c) is one triangle, wound so that
            cross(b - a, c - a) points outward.
        n: number of points, a positive int.
        rng: the only source of randomness.
        face_weights: (F,) float, finite, >= 0, optional; relative sample density per unit area on each face (the
            density variants). None means uniform density.

    Returns:
        MeshSample with points (n, 3) float64, normals (n, 3) float64 unit face normals, face_ids (n,) int64.
        Degenerate (zero-area) faces and faces of weight 0 are never drawn.

    Raises:
        ValueError: on a malformed argument, or when every face has zero area times weight.
        TypeError: when ``rng`` is not a numpy Generator.
    """
    vertices = as_point_rows(vertices, "vertices", "V")
    faces = _as_faces(faces, len(vertices))
    check("n", n, Count)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator; got {type(rng).__name__}")
    areas, unit_normals = _areas_and_normals(vertices, faces)
    weights = areas
    if face_weights is not None:
        weights = areas * _as_face_weights(face_weights, len(faces))
    total = weights.sum()
    if not total > 0:
        raise ValueError(f"the mesh has no face of positive area times weight ({len(faces)} faces); nothing to sample")

    cdf = np.cumsum(weights) / total
    # Rounding can leave cdf[-1] a hair below 1; pinning it keeps every u in [0, 1) inside the table.
    cdf[-1] = 1.0
    # side="right": face f is drawn iff cdf[f-1] <= u < cdf[f], an empty interval for a zero-weight face.
    face_ids = np.searchsorted(cdf, rng.random(n), side="right").astype(np.int64)
    su = np.sqrt(rng.random(n))
    v = rng.random(n)
    tri = vertices[faces[face_ids]]
    points = (
        (1.0 - su)[:, None] * tri[:, 0] + (su * (1.0 - v))[:, None] * tri[:, 1] + (su * v)[:, None] * tri[:, 2]
    )
    return MeshSample(points=points, normals=unit_normals[face_ids], face_ids=face_ids)


def _areas_and_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Areas (F,) with degenerate faces set to 0, and unit normals (F,3) (zero rows for degenerate faces)."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    doubled = np.linalg.norm(cross, axis=1)
    degenerate = doubled <= _DEGENERATE_RELATIVE_AREA * (doubled.max() if len(doubled) else 0.0)
    doubled = np.where(degenerate, 0.0, doubled)
    normals = np.zeros_like(cross)
    np.divide(cross, doubled[:, None], out=normals, where=~degenerate[:, None])
    return 0.5 * doubled, normals


def _as_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    arr = np.asarray(faces)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.integer) or len(arr) == 0:
        raise ValueError(f"faces must be a non-empty integer array (F, 3); got {arr.dtype} {arr.shape}")
    if arr.min() < 0 or arr.max() >= n_vertices:
        raise ValueError(f"faces entries must be in [0, V={n_vertices}); got range [{arr.min()}, {arr.max()}]")
    return arr.astype(np.int64, copy=False)


def _as_face_weights(face_weights: np.ndarray, n_faces: int) -> np.ndarray:
    arr = np.asarray(face_weights)
    if arr.shape != (n_faces,) or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"face_weights must be a numeric array (F={n_faces},); got {arr.dtype} {arr.shape}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all() or arr.min() < 0:
        bad = int(np.flatnonzero(~(np.isfinite(arr) & (arr >= 0)))[0])
        raise ValueError(f"face_weights must be finite and >= 0; face {bad} has {float(arr[bad])}")
    return arr
