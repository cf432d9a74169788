"""One PCPNet-protocol cloud from a mesh or an analytic shape, and reading user meshes.

    generate_cloud(source, variant, *, n=100000, seed, pidx_count=5000)
        -> {"points": (N,3) f32, "normals": (N,3) f32 unit, "pidx": (P,) i32}
    load_mesh(path) -> trimesh.Trimesh

``source`` is a trimesh.Trimesh, the name of a procedural shape (:data:`stages.synth.shapes.SHAPES`) or the name of an
analytic shape (:data:`stages.synth.analytic.ANALYTIC_SHAPES`). ``variant`` is a PCPNet shape name (or its parsed
:class:`stages.naming.ShapeName`); only its suffix matters: ``torus100k`` is clean, ``torus100k_noise_white_5.00e-02``
has noise s = 0.05, ``torus100k_ddist_minmax`` the gradient density, ``torus100k_ddist_minmax_layers`` the striped one.

Seeding follows the protocol's idea (``generate_pcloud_dataset.m``): the sampling generator is reset for every file, to
PCG64 seeded with (52435234, seed), and the pidx generator to (590239578, seed). Consequences, all intended:

* equal (source, variant, n, seed) give byte-identical arrays; another seed gives other points and another pidx;
* a noisy cloud is its clean twin plus noise, point for point (same generator state before sampling, noise drawn
  after); the released files are not aligned that way (they were evidently not made in one run), so nothing may rely
  on it except tests, which use it to observe the noise offsets exactly;
* pidx depends only on (n, pidx_count, seed): the same indices for every shape and variant, as in the protocol.

Points are computed in float64 and rounded to float32 once; normals are unit in float64 before rounding.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from pipeline.validation import Count, NonNegativeInt, check
from stages.naming import ShapeName, parse_shape_name
from stages.synth.analytic import ANALYTIC_SHAPES
from stages.synth.mesh_sampling import sample_mesh
from stages.synth.shapes import SHAPES, build_mesh
from stages.synth.variants import add_white_noise, gradient_face_weights, pidx, striped_face_weights

__all__ = ["SAMPLING_SEED", "PIDX_SEED", "generate_cloud", "load_mesh"]

SAMPLING_SEED = 52435234
"""The protocol's ``rng(52435234)`` reset before every file; combined with the caller's seed."""
PIDX_SEED = 590239578
"""The protocol's ``rng(590239578)`` for the .pidx files; combined with the caller's seed."""


def generate_cloud(
    source: trimesh.Trimesh | str,
    variant: str | ShapeName,
    *,
    n: int = 100_000,
    seed: int,
    pidx_count: int = 5000,
) -> dict[str, np.ndarray]:
    """Sample one cloud of the PCPNet protocol.

    Args:
        source: the surface: a triangle mesh, wound outward, or a procedural or analytic shape's name.
        variant: PCPNet name (or ShapeName) whose noise level and density variant are applied; density variants
            exist for meshes only.
        n: number of points N, a positive int.
        seed: a non-negative int; see the module docstring.
        pidx_count: P, the evaluation subset's size, in [1, N].

    Returns:
        points (N, 3) float32; normals (N, 3) float32, the unit normal of the clean surface at each point's sample
        (noise moves the point, not its normal); pidx (P,) int32, distinct zero-based indices into the points.
    """
    shape = variant if isinstance(variant, ShapeName) else parse_shape_name(variant)
    check("seed", seed, NonNegativeInt)
    check("n", n, Count)
    rng = np.random.default_rng([SAMPLING_SEED, int(seed)])

    if isinstance(source, str) and source in ANALYTIC_SHAPES:
        if shape.density != "uniform":
            raise ValueError(
                f"variant {shape.name!r} asks for {shape.density} density; analytic shape {source!r} has uniform only"
            )
        points, normals = ANALYTIC_SHAPES[source].sample(n, rng)
    else:
        mesh = _as_mesh(source)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        points, normals, _ = sample_mesh(vertices, faces, n, rng, face_weights=_density(shape, vertices, faces))
    if shape.noise > 0:
        points = add_white_noise(points, shape.noise, rng)

    subset = pidx(n, pidx_count, rng=np.random.default_rng([PIDX_SEED, int(seed)]))
    return {
        "points": points.astype(np.float32),
        "normals": normals.astype(np.float32),
        "pidx": subset.astype(np.int32),
    }


def load_mesh(path: str | Path) -> trimesh.Trimesh:
    """Read a triangle mesh (OBJ, OFF, PLY, STL; anything trimesh reads) as stored: no merging, no re-orientation.

    Polygons are split into triangles by trimesh; a file with several objects is concatenated into one mesh.

    Raises:
        ValueError: naming the file, when it is missing, cannot be parsed, has no triangles, vertices of other than
            3 coordinates, non-finite vertices or no triangle of positive area.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"mesh file {str(path)!r} does not exist")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    # trimesh's loaders raise whatever their parsers do (ValueError, KeyError, IndexError, ...); any of them means
    # the file is unreadable, which is what the caller needs to hear, with the file's name.
    except Exception as exc:  # noqa: BLE001
        raise ValueError(f"mesh file {str(path)!r} cannot be read: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh file {str(path)!r} has no triangles")
    vertices = np.asarray(mesh.vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        # trimesh keeps an OBJ's "v 1 2" as a 2-column array
        raise ValueError(f"mesh file {str(path)!r} has vertices of {vertices.shape[-1]} coordinates (expected 3)")
    if not np.isfinite(vertices).all():
        raise ValueError(f"mesh file {str(path)!r} has non-finite vertex coordinates")
    if not (mesh.area_faces > 0).any():
        raise ValueError(f"mesh file {str(path)!r} has no triangle of positive area ({len(mesh.faces)} triangles, "
                         "all degenerate): there is no surface to sample")
    return mesh


def _as_mesh(source: trimesh.Trimesh | str) -> trimesh.Trimesh:
    if isinstance(source, trimesh.Trimesh):
        return source
    if isinstance(source, str) and source in SHAPES:
        return build_mesh(source)
    known = ", ".join(sorted(SHAPES) + sorted(ANALYTIC_SHAPES))
    raise ValueError(f"source must be a trimesh.Trimesh or a shape name ({known}); got {source!r}")


def _density(shape: ShapeName, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    """Face weights of the name's density variant (None for uniform); the box is that of all vertices, as in
    ``sample_mesh.m``."""
    if shape.density == "uniform":
        return None
    centroids = vertices[faces].mean(axis=1)
    bbmin, bbmax = vertices.min(axis=0), vertices.max(axis=0)
    if shape.density == "gradient":
        return gradient_face_weights(centroids, bbmin, bbmax)
    return striped_face_weights(centroids, bbmin, bbmax)
