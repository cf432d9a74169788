"""Procedural stand-ins for the PCPNet shapes: a registry of named, deterministic mesh builders.

    SHAPES: dict[str, ShapeSpec]        name -> spec (role "train" / "test" / "extra", category, description, builder)
    build_mesh(name) -> trimesh.Trimesh  watertight, outward-wound, float64 vertices, roughly unit size
    shape_names(role=None) -> list[str]  registry names, optionally of one role

Names are bases without the point-count suffix: the cloud of ``torus`` at 100k points is ``torus100k`` (and
``torus100k_noise_white_1.00e-02`` etc., see :mod:`stages.naming`); no name repeats a PCPNet shape's, so a generated
cloud is never mistaken for a released one. The three analytic test shapes are not here: they are sampled exactly, by
:mod:`stages.synth.analytic`.

The split mirrors PCPNet's lists (trainingset_no_noise / testset_no_noise): training stands in for fandisk, bunny,
armadillo, dragon, boxunion_uniform, tortuga, flower and Cup33; test for sphere, cylinder, icosahedron, the three stars,
boxunion2, pipe, pipe_curve, column, column_head, Boxy_smooth, Cup34 and the organic scans (galera, netsuke, Liberty).
Shapes of role ``extra`` stand in for no PCPNet shape and are in no default list: only a dataset that names them
(data_manifest.yaml's ridged datasets) reads them. Categories: ``smooth`` (no crease anywhere), ``sharp`` (creases
or corners), ``thin`` (two sides closer than about 2 % of the bounding-box diagonal, so a neighbourhood can straddle
both).

Every mesh is built from manifold3d solids (primitives, extrusions, revolutions, boolean unions and differences) or
from an explicit closed parametric grid, then, for faceted solids, split so that no edge is longer than 1/60 of the
bounding-box diagonal: the flat faces are unchanged but carry many small triangles, so the density variants, whose
weights are per face, vary smoothly over them. Curved surfaces are tessellated with about 2 degrees per facet along a
circle (180 segments); neighbouring facets of the smooth shapes differ by at most 8.4 degrees (the bumps of
lumpy_blob), of the sharp ones by 40 degrees or more somewhere. Builders use no randomness; each runs in under 0.1 s
(all 27 in about a second).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, get_args

import manifold3d as mf
import numpy as np
import trimesh

__all__ = ["ShapeSpec", "SHAPES", "build_mesh", "shape_names"]

_Manifold = mf.Manifold
_CrossSection = mf.CrossSection
Role = Literal["train", "test", "extra"]

# Longest edge of faceted solids, as a fraction of the bounding-box diagonal (see module docstring).
_EDGE_FRACTION = 1.0 / 60.0
# Segments around a full circle: 2 pi / 180 = 2 degrees between neighbouring facets.
_SEGMENTS = 180


@dataclass(frozen=True)
class ShapeSpec:
    """One procedural shape.

    name: the base name, without point-count suffix (``torus``).
    role: ``train`` or ``test``, as the PCPNet shape it stands in for; ``extra`` for one that stands in for none.
    category: ``smooth``, ``sharp`` or ``thin``.
    description: one line saying what the shape is and which PCPNet shape it stands in for.
    builder: returns the mesh; deterministic.
    """

    name: str
    role: Role
    category: Literal["smooth", "sharp", "thin"]
    description: str
    builder: Callable[[], trimesh.Trimesh]


def build_mesh(name: str) -> trimesh.Trimesh:
    """The mesh of registry shape ``name``: watertight, outward-wound, float64 vertices (V,3), int64 faces (F,3)."""
    if name not in SHAPES:
        raise ValueError(f"name must be a registry shape ({', '.join(sorted(SHAPES))}); got {name!r}")
    return SHAPES[name].builder()


def shape_names(role: Role | None = None) -> list[str]:
    """Registry names in registry order, all or only those of ``role``."""
    if role is not None and role not in get_args(Role):
        raise ValueError(f"role must be {', '.join(map(repr, get_args(Role)))} or None; got {role!r}")
    return [name for name, spec in SHAPES.items() if role is None or spec.role == role]


# --- conversion and refinement ------------------------------------------------------------------------------------


def _mesh(solid: _Manifold) -> trimesh.Trimesh:
    """The manifold's triangles as a float64 trimesh (manifold3d keeps triangles outward-wound)."""
    out = solid.to_mesh64()
    vertices = np.asarray(out.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(out.tri_verts, dtype=np.int64)
    return trimesh.Trimesh(vertices, faces, process=False)


def _faceted(solid: _Manifold) -> trimesh.Trimesh:
    """A faceted solid split into triangles no longer than _EDGE_FRACTION of its diagonal (geometry unchanged)."""
    lo_hi = np.asarray(solid.bounding_box(), dtype=np.float64)
    diagonal = float(np.linalg.norm(lo_hi[3:] - lo_hi[:3]))
    return _mesh(solid.refine_to_length(diagonal * _EDGE_FRACTION))


def _grid_mesh(rings: np.ndarray, top: np.ndarray, bottom: np.ndarray) -> trimesh.Trimesh:
    """Close a stack of rings (R, K, 3), each ring a closed loop, with a pole vertex above the first and below the last.

    Quads between consecutive rings are split into two triangles; the winding is flipped once at the end if the
    enclosed volume came out negative, so the result is outward whatever the rings' direction.
    """
    n_rings, k = rings.shape[:2]
    vertices = np.concatenate([top[None], rings.reshape(-1, 3), bottom[None]])

    def ring(i: int) -> np.ndarray:
        return 1 + i * k + np.arange(k)  # vertex ids of ring i, after the top pole

    faces = [np.stack([np.zeros(k, np.int64), ring(0), np.roll(ring(0), -1)], axis=1)]
    for i in range(n_rings - 1):
        a, b = ring(i), ring(i + 1)
        a1, b1 = np.roll(a, -1), np.roll(b, -1)
        faces += [np.stack([a, b, b1], axis=1), np.stack([a, b1, a1], axis=1)]
    last = ring(n_rings - 1)
    faces.append(np.stack([np.full(k, len(vertices) - 1), np.roll(last, -1), last], axis=1))
    mesh = trimesh.Trimesh(vertices, np.concatenate(faces).astype(np.int64), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _tube_grid(centre: np.ndarray, frame_u: np.ndarray, frame_v: np.ndarray, radius: float, k: int) -> trimesh.Trimesh:
    """A closed tube: circles of ``radius`` in the planes (frame_u, frame_v) around each point of a closed curve."""
    angle = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False)
    rings = centre[:, None] + radius * (
        np.cos(angle)[None, :, None] * frame_u[:, None] + np.sin(angle)[None, :, None] * frame_v[:, None]
    )
    n_rings = len(rings)
    vertices = rings.reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_rings), np.arange(k), indexing="ij")
    a = i * k + j
    b = ((i + 1) % n_rings) * k + j
    a1 = i * k + (j + 1) % k
    b1 = ((i + 1) % n_rings) * k + (j + 1) % k
    faces = np.concatenate([np.stack([a, b, b1], -1).reshape(-1, 3), np.stack([a, b1, a1], -1).reshape(-1, 3)])
    mesh = trimesh.Trimesh(vertices, faces.astype(np.int64), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _sphere(segments: int = _SEGMENTS) -> _Manifold:
    return _Manifold.sphere(1.0, segments)


def _warped_sphere(warp: Callable[[np.ndarray], np.ndarray], segments: int = _SEGMENTS) -> trimesh.Trimesh:
    """The unit geodesic sphere with every vertex moved by ``warp`` ((n,3) -> (n,3)); faces unchanged."""
    mesh = _mesh(_sphere(segments))
    mesh.vertices = warp(np.asarray(mesh.vertices))
    return mesh


# --- outlines and prisms ------------------------------------------------------------------------------------------


def _star_polygon(points: int, outer: float, inner: float) -> np.ndarray:
    """(2 points, 2) counter-clockwise star polygon, a tip on +y."""
    angle = np.pi / 2 + np.arange(2 * points) * (np.pi / points)
    radius = np.where(np.arange(2 * points) % 2 == 0, outer, inner)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)


def _smooth_star(k: int, lobes: int = 5, amplitude: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """The curve R(t) = 1 + amplitude cos(lobes t) sampled at k angles: points (k, 2) and outward unit normals (k, 2).

    With amplitude 0.2 and 5 lobes the tightest concave bend has radius 0.15, so offsets up to that stay simple.
    """
    t = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False) + np.pi / 2
    radius = 1.0 + amplitude * np.cos(lobes * (t - np.pi / 2))
    d_radius = -amplitude * lobes * np.sin(lobes * (t - np.pi / 2))
    points = np.stack([radius * np.cos(t), radius * np.sin(t)], axis=1)
    tangent = np.stack([d_radius * np.cos(t) - radius * np.sin(t), d_radius * np.sin(t) + radius * np.cos(t)], axis=1)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    return points, normal / np.linalg.norm(normal, axis=1, keepdims=True)


def _rounded_prism(
    outline: np.ndarray, normals: np.ndarray, half_height: float, rho: float, cap_rings: int = 16, band_rows: int = 12
) -> trimesh.Trimesh:
    """The prism over a smooth closed outline (star-shaped about the origin), its rims rounded with radius ``rho``.

    The surface is the boundary of (outline prism of height 2 half_height) + (ball of radius rho): flat caps at
    z = +-(half_height + rho), quarter-round bands c + rho (cos p n + sin p e_z) +- half_height e_z, and the wall
    c + rho n. rho = 0 leaves sharp rims. The caps are triangulated by rings scaled towards the centre.
    """
    top = half_height + rho
    profile = [(lam, 0.0, top) for lam in np.arange(1, cap_rings) / cap_rings]
    band = np.linspace(np.pi / 2, 0.0, band_rows + 1) if rho > 0 else np.array([0.0])
    profile += [(1.0, rho * np.cos(p), half_height + rho * np.sin(p)) for p in band]
    # Wall rows about as far apart as outline vertices (the outline has radius ~1), so wall triangles are not slivers.
    wall_rows = max(2, int(np.ceil(2 * half_height / (2 * np.pi / len(outline)))))
    profile += [(1.0, rho, z) for z in np.linspace(half_height, -half_height, wall_rows + 1)[1:-1]]
    profile += [(1.0, rho * np.cos(p), -half_height - rho * np.sin(p)) for p in band[::-1]]
    profile += [(lam, 0.0, -top) for lam in np.arange(cap_rings - 1, 0, -1) / cap_rings]
    rings = np.stack(
        [np.column_stack([lam * outline + a * normals, np.full(len(outline), z)]) for lam, a, z in profile]
    )
    return _grid_mesh(rings, np.array([0.0, 0.0, top]), np.array([0.0, 0.0, -top]))


def _annulus(outer: float, inner: float, centre: tuple[float, float] = (0.0, 0.0)) -> _CrossSection:
    ring = _CrossSection.circle(outer, _SEGMENTS) - _CrossSection.circle(inner, _SEGMENTS)
    return ring.translate(centre)


def _rim_circles(radius: float, count: int, circle_radius: float) -> _CrossSection:
    """``count`` circles of ``circle_radius`` evenly spaced with their centres on a circle of ``radius``, one on +x."""
    angle = np.arange(count) * (2 * np.pi / count)
    circles = [
        _CrossSection.circle(circle_radius, 48).translate((radius * np.cos(a), radius * np.sin(a))) for a in angle
    ]
    return _CrossSection.batch_boolean(circles, mf.OpType.Add)


def _fluted_disc(radius: float, flutes: int, flute_radius: float) -> _CrossSection:
    """A disc with ``flutes`` round grooves cut into its rim (a classical column's cross-section)."""
    return _CrossSection.circle(radius, _SEGMENTS) - _rim_circles(radius, flutes, flute_radius)


def _box(size: tuple[float, float, float], centre: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> _Manifold:
    return _Manifold.cube(size, True).translate(centre)


def _cylinder_z(radius: float, z0: float, z1: float, segments: int = _SEGMENTS) -> _Manifold:
    return _Manifold.cylinder(z1 - z0, radius, -1.0, segments).translate((0.0, 0.0, z0))


# --- smooth -------------------------------------------------------------------------------------------------------


def _ellipsoid() -> trimesh.Trimesh:
    return _warped_sphere(lambda v: v * np.array([1.0, 0.7, 0.5]))


def _torus() -> trimesh.Trimesh:
    return _mesh(_CrossSection.circle(0.35, 96).translate((1.0, 0.0)).revolve(_SEGMENTS))


def _blob() -> trimesh.Trimesh:
    def warp(v: np.ndarray) -> np.ndarray:
        x, y, z = v.T
        radius = 1.0 + 0.18 * np.sin(2.0 * x + 0.5) * np.cos(1.5 * y) + 0.12 * x * z + 0.1 * np.cos(3.0 * z)
        return v * radius[:, None] * np.array([1.0, 0.85, 1.2])

    return _warped_sphere(warp)


def _lumpy_blob() -> trimesh.Trimesh:
    bumps = np.array([[0.0, 0.0, 1.0], [0.8, 0.6, 0.0], [-0.6, 0.8, 0.0], [0.0, -0.6, -0.8], [-0.7, -0.3, 0.6]])
    heights = np.array([0.35, 0.25, 0.3, 0.2, 0.25])

    def warp(v: np.ndarray) -> np.ndarray:
        cos_angle = v @ bumps.T
        radius = 1.0 + (heights * np.exp(-(1.0 - cos_angle) / 0.08)).sum(axis=1)
        return v * radius[:, None]

    return _warped_sphere(warp)


def _torus_knot() -> trimesh.Trimesh:
    t = np.linspace(0.0, 2.0 * np.pi, 720, endpoint=False)
    centre = np.stack([(2 + np.cos(3 * t)) * np.cos(2 * t), (2 + np.cos(3 * t)) * np.sin(2 * t), np.sin(3 * t)], 1)
    tangent = np.stack(
        [
            -3 * np.sin(3 * t) * np.cos(2 * t) - 2 * (2 + np.cos(3 * t)) * np.sin(2 * t),
            -3 * np.sin(3 * t) * np.sin(2 * t) + 2 * (2 + np.cos(3 * t)) * np.cos(2 * t),
            3 * np.cos(3 * t),
        ],
        1,
    )
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    # The offset from the knot's core circle is never parallel to the tangent (whose azimuthal part is >= 2), so it
    # gives a frame that closes up without twist after one turn.
    core_offset = np.stack([np.cos(3 * t) * np.cos(2 * t), np.cos(3 * t) * np.sin(2 * t), np.sin(3 * t)], 1)
    frame_u = core_offset - (core_offset * tangent).sum(1, keepdims=True) * tangent
    frame_u /= np.linalg.norm(frame_u, axis=1, keepdims=True)
    frame_v = np.cross(tangent, frame_u)
    mesh = _tube_grid(centre, frame_u, frame_v, 0.4, 72)
    mesh.vertices = mesh.vertices * 0.4
    return mesh


def _ball() -> trimesh.Trimesh:
    return _mesh(_sphere())


def _superquadric_boxy() -> trimesh.Trimesh:
    def warp(v: np.ndarray) -> np.ndarray:
        # Radial projection of the sphere onto |x|^6 + |y|^6 + |z|^6 = 1: a box with smoothly rounded edges.
        return v / ((np.abs(v) ** 6).sum(axis=1) ** (1.0 / 6.0))[:, None] * np.array([1.0, 0.8, 0.6])

    return _warped_sphere(warp, segments=2 * _SEGMENTS)


def _star_prism_smooth() -> trimesh.Trimesh:
    outline, normals = _smooth_star(2 * _SEGMENTS)
    return _rounded_prism(outline, normals, half_height=0.15, rho=0.1)


# --- sharp --------------------------------------------------------------------------------------------------------


def _star_prism_sharp() -> trimesh.Trimesh:
    return _faceted(_CrossSection([_star_polygon(5, 1.0, 0.45)]).extrude(0.5).translate((0.0, 0.0, -0.25)))


def _star_prism_halfsmooth() -> trimesh.Trimesh:
    outline, normals = _smooth_star(2 * _SEGMENTS)
    return _rounded_prism(outline, normals, half_height=0.25, rho=0.0)


def _d20() -> trimesh.Trimesh:
    ico = trimesh.creation.icosahedron()
    solid = _Manifold(mf.Mesh64(np.asarray(ico.vertices, np.float64), np.asarray(ico.faces, np.uint64)))
    return _faceted(solid)


def _can() -> trimesh.Trimesh:
    return _faceted(_cylinder_z(0.5, -1.0, 1.0))


def _cross_boxes() -> trimesh.Trimesh:
    bars = [_box((2.0, 0.5, 0.5)), _box((0.5, 1.6, 0.5)), _box((0.5, 0.5, 1.2), (0.0, 0.0, 0.3))]
    return _faceted(_Manifold.batch_boolean(bars, mf.OpType.Add))


def _block_steps() -> trimesh.Trimesh:
    base = _box((1.6, 1.0, 0.6))
    tilted = _box((1.0, 0.8, 0.9), (0.3, 0.2, 0.35)).rotate((0.0, 0.0, 30.0))
    return _faceted(base + tilted)


def _machined_part() -> trimesh.Trimesh:
    # Fandisk-like: a block with a cylindrical groove across its top, a chamfered end and a slanted fin on one side.
    block = _box((2.0, 1.2, 0.8), (0.0, 0.0, 0.4))
    groove = _Manifold.cylinder(2.0, 0.45, -1.0, _SEGMENTS, True).rotate((90.0, 0.0, 0.0)).translate((0.25, 0.0, 1.05))
    fin = _box((0.9, 0.5, 0.35)).rotate((25.0, 0.0, 0.0)).translate((-0.3, -0.65, 0.45))
    # trim_by_plane keeps n.x >= offset (n normalised): this cuts the edge x = -1, z = 0.8 along x - z = -1.5.
    part = (block - groove + fin).trim_by_plane((1.0, 0.0, -1.0), -1.5 / np.sqrt(2.0))
    return _faceted(part)


def _gear() -> trimesh.Trimesh:
    teeth = 14
    angle = np.arange(4 * teeth) * (2 * np.pi / (4 * teeth))
    radius = np.tile([0.8, 1.0, 1.0, 0.8], teeth)
    outline = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    profile = _CrossSection([outline]) - _CrossSection.circle(0.3, _SEGMENTS)
    return _faceted(profile.extrude(0.4).translate((0.0, 0.0, -0.2)))


def _cup_solid(radius: float, height: float, wall: float, bottom: float) -> _Manifold:
    """An open cup: a cylinder of ``radius`` and ``height`` hollowed down to a floor of thickness ``bottom``."""
    outer = _cylinder_z(radius, 0.0, height)
    cavity = _cylinder_z(radius - wall, bottom, height + 1.0)
    return outer - cavity


def _cup() -> trimesh.Trimesh:
    return _faceted(_cup_solid(0.6, 1.2, 0.08, 0.1))


def _cup_handle() -> trimesh.Trimesh:
    radius, height, wall = 0.55, 1.1, 0.07
    cup = _cup_solid(radius, height, wall, 0.1)
    handle = (
        _CrossSection.circle(0.06, 48).translate((0.32, 0.0)).revolve(_SEGMENTS)
        .rotate((90.0, 0.0, 0.0))
        .translate((radius, 0.0, 0.6))
    )
    # The handle is cut off inside the wall, halfway through it: nothing pokes into the cavity, and the union meets
    # the wall in a proper overlap rather than on coincident surfaces (which leave slivers).
    return _faceted(cup + (handle - _cylinder_z(radius - wall / 2, -1.0, 2.0)))


def _pipe_straight() -> trimesh.Trimesh:
    return _faceted(_annulus(0.5, 0.4).extrude(2.0).translate((0.0, 0.0, -1.0)))


def _pipe_bent() -> trimesh.Trimesh:
    bend_radius, outer, inner, straight = 0.9, 0.3, 0.24, 0.6
    bend = _annulus(outer, inner, (bend_radius, 0.0)).revolve(_SEGMENTS // 4, 90.0)
    # The bend starts in the plane y = 0 and ends in x = 0; straight runs continue it along -y and -x.
    run = _annulus(outer, inner).extrude(straight)
    run_y = run.rotate((90.0, 0.0, 0.0)).translate((bend_radius, 0.0, 0.0))
    run_x = run.rotate((0.0, -90.0, 0.0)).translate((0.0, bend_radius, 0.0))
    return _faceted(_Manifold.batch_boolean([bend, run_y, run_x], mf.OpType.Add))


def _column_fluted() -> trimesh.Trimesh:
    return _faceted(_fluted_disc(0.4, 16, 0.05).extrude(2.0).translate((0.0, 0.0, -1.0)))


def _column_capital() -> trimesh.Trimesh:
    shaft = _fluted_disc(0.35, 16, 0.045).extrude(1.6).translate((0.0, 0.0, -0.8))
    plinth = _box((1.0, 1.0, 0.15), (0.0, 0.0, -0.875))
    echinus = _Manifold.cylinder(0.2, 0.36, 0.55, _SEGMENTS).translate((0.0, 0.0, 0.8))
    abacus = _box((1.2, 1.2, 0.15), (0.0, 0.0, 1.075))
    return _faceted(_Manifold.batch_boolean([shaft, plinth, echinus, abacus], mf.OpType.Add))


def _twisted_prism() -> trimesh.Trimesh:
    # The twisted sides are curved across their width too, so the outline carries 40 vertices per side; a 4-vertex
    # square would leave facets spanning a whole side, tilted by +-24 degrees against the true surface.
    t = np.linspace(-0.4, 0.4, 41)[:-1]
    side = np.stack([t, np.full_like(t, -0.4)], axis=1)
    turn = np.array([[0.0, -1.0], [1.0, 0.0]])
    outline = np.concatenate([side @ np.linalg.matrix_power(turn, q).T for q in range(4)])
    return _faceted(_CrossSection([outline]).extrude(2.0, 60, 90.0).translate((0.0, 0.0, -1.0)))


def _grooved_drum() -> trimesh.Trimesh:
    # Round detail about as wide as a 128-point patch at 100k points (about 0.05): six grooves of radius 0.05 round the
    # upper half, six beads of radius 0.04 round the lower half, each meeting the wall in a crease.
    radius, half = 0.5, 0.8
    profile = _CrossSection.square((radius, 2 * half)).translate((0.0, -half))
    grooves = [_CrossSection.circle(0.05, 48).translate((radius, z)) for z in np.linspace(0.1, 0.7, 6)]
    beads = [_CrossSection.circle(0.04, 48).translate((radius, z)) for z in np.linspace(-0.7, -0.1, 6)]
    section = profile - _CrossSection.batch_boolean(grooves, mf.OpType.Add)
    return _faceted((section + _CrossSection.batch_boolean(beads, mf.OpType.Add)).revolve(_SEGMENTS))


def _scalloped_prism() -> trimesh.Trimesh:
    outline = _CrossSection.circle(0.45, _SEGMENTS) + _rim_circles(0.45, 18, 0.045)
    return _faceted(outline.extrude(1.6).translate((0.0, 0.0, -0.8)))


# --- thin ---------------------------------------------------------------------------------------------------------


def _sheet() -> trimesh.Trimesh:
    return _faceted(_box((2.0, 1.0, 0.03)))


def _wavy_sheet() -> trimesh.Trimesh:
    mesh = _faceted(_box((2.0, 1.2, 0.03)))
    vertices = np.array(mesh.vertices)
    vertices[:, 2] += 0.15 * np.sin(np.pi * vertices[:, 0]) * np.cos(0.5 * np.pi * vertices[:, 1])
    mesh.vertices = vertices
    return mesh


SHAPES: dict[str, ShapeSpec] = {
    spec.name: spec
    for spec in (
        # train: stand-ins for fandisk, bunny, armadillo, dragon, boxunion_uniform, tortuga, flower, Cup33
        ShapeSpec(
            "machined_part", "train", "sharp", "block with a round groove, chamfer and fin (fandisk)", _machined_part
        ),
        ShapeSpec("blob", "train", "smooth", "sphere warped by smooth low-frequency terms (bunny, armadillo)", _blob),
        ShapeSpec("torus_knot", "train", "smooth", "(2,3) torus knot tube, tight concave bends (dragon)", _torus_knot),
        ShapeSpec("cross_boxes", "train", "sharp", "union of three orthogonal bars (boxunion_uniform)", _cross_boxes),
        ShapeSpec("ellipsoid", "train", "smooth", "ellipsoid with semi-axes 1, 0.7, 0.5 (tortuga)", _ellipsoid),
        ShapeSpec("torus", "train", "smooth", "torus, radii 1 and 0.35 (flower's smooth saddles)", _torus),
        ShapeSpec("gear", "train", "sharp", "14-tooth gear plate with a bore (flower's petals and creases)", _gear),
        ShapeSpec("cup", "train", "sharp", "open cylindrical cup, thin wall and floor (Cup33)", _cup),
        ShapeSpec("wavy_sheet", "train", "thin", "0.03-thick slab bent by a sine wave", _wavy_sheet),
        # test: stand-ins for PCPNet's testset_no_noise shapes
        ShapeSpec("ball", "test", "smooth", "unit geodesic sphere (sphere)", _ball),
        ShapeSpec("can", "test", "sharp", "closed cylinder, radius 0.5, height 2 (cylinder)", _can),
        ShapeSpec("d20", "test", "sharp", "regular icosahedron (icosahedron)", _d20),
        ShapeSpec("star_prism_sharp", "test", "sharp", "5-point star polygon extruded (star_sharp)", _star_prism_sharp),
        ShapeSpec(
            "star_prism_halfsmooth", "test", "sharp", "smooth 5-lobed star outline, sharp rims (star_halfsmooth)",
            _star_prism_halfsmooth,
        ),
        ShapeSpec(
            "star_prism_smooth", "test", "smooth", "smooth 5-lobed star prism, rims rounded (star_smooth)",
            _star_prism_smooth,
        ),
        ShapeSpec("block_steps", "test", "sharp", "block united with a tilted block (boxunion2)", _block_steps),
        ShapeSpec("pipe_straight", "test", "sharp", "straight tube with flat annular ends (pipe)", _pipe_straight),
        ShapeSpec("pipe_bent", "test", "sharp", "tube bent 90 degrees between straight runs (pipe_curve)", _pipe_bent),
        ShapeSpec("column_fluted", "test", "sharp", "cylinder with 16 round flutes (column)", _column_fluted),
        ShapeSpec(
            "column_capital", "test", "sharp", "fluted column on a plinth under a flared capital (column_head)",
            _column_capital,
        ),
        ShapeSpec(
            "superquadric_boxy", "test", "smooth", "superellipsoid |x|^6+|y|^6+|z|^6=1, stretched (Boxy_smooth)",
            _superquadric_boxy,
        ),
        ShapeSpec("cup_handle", "test", "sharp", "cup with a round handle (Cup34)", _cup_handle),
        ShapeSpec("lumpy_blob", "test", "smooth", "sphere with five smooth bumps (netsuke, Liberty)", _lumpy_blob),
        ShapeSpec(
            "twisted_prism", "test", "sharp", "square bar twisted by 90 degrees (galera's ruled hull)", _twisted_prism
        ),
        ShapeSpec("sheet", "test", "thin", "flat 2 x 1 x 0.03 slab (thin sheets)", _sheet),
        # extra: ridged detail that PCPNet's training lists lack, for the ridged datasets
        ShapeSpec(
            "grooved_drum", "extra", "sharp", "cylinder with six round grooves and six round beads about its axis",
            _grooved_drum,
        ),
        ShapeSpec(
            "scalloped_prism", "extra", "sharp", "disc with 18 round lobes on its rim, extruded", _scalloped_prism
        ),
    )
}
"""The procedural shapes by name: training shapes, then test shapes, then extra ones."""
