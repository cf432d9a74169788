"""The procedural shape registry: counts, metadata, and every mesh closed, outward, non-degenerate and deterministic."""
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from stages.naming import parse_shape_name
from stages.synth.analytic import ANALYTIC_SHAPES
from stages.synth.mesh_sampling import sample_mesh
from stages.synth.shapes import SHAPES, ShapeSpec, build_mesh, shape_names


@pytest.fixture(scope="module")
def meshes() -> dict[str, tuple[trimesh.Trimesh, float]]:
    """Every registry mesh with its build time in seconds, built once."""
    built = {}
    for name in SHAPES:
        start = time.perf_counter()
        mesh = build_mesh(name)
        built[name] = (mesh, time.perf_counter() - start)
    return built


def test_registry_mirrors_pcpnet_split():
    assert len(shape_names("train")) >= 8 and len(shape_names("test")) >= 16
    assert shape_names() == list(SHAPES)
    categories = {spec.category for spec in SHAPES.values() if spec.role == "test"}
    assert categories == {"smooth", "sharp", "thin"}
    assert not set(SHAPES) & set(ANALYTIC_SHAPES)


@pytest.mark.parametrize("name", list(SHAPES))
def test_spec_metadata(name):
    spec = SHAPES[name]
    assert isinstance(spec, ShapeSpec) and spec.name == name
    assert spec.role in {"train", "test", "extra"} and spec.category in {"smooth", "sharp", "thin"}
    assert spec.description.strip() and "\n" not in spec.description
    # A base name: it parses back to itself, so "<name>100k_noise_white_1.00e-02" etc. are well-formed.
    assert parse_shape_name(f"{name}100k").base == f"{name}100k" and "_noise_white_" not in name


@pytest.mark.parametrize("name", list(SHAPES))
def test_mesh_is_closed_outward_and_non_degenerate(meshes, name):
    mesh, seconds = meshes[name]
    assert isinstance(mesh, trimesh.Trimesh)
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    assert np.isfinite(mesh.vertices).all()
    assert 1000 <= len(mesh.faces) <= 200_000
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0  # consistent winding with positive volume: normals point outward
    areas = mesh.area_faces
    assert areas.min() > 1e-6 * areas.mean()
    extents = np.ptp(mesh.vertices, axis=0)
    assert 1.0 < np.linalg.norm(extents) < 5.0 and extents.min() > 0
    assert seconds < 2.0  # well under a second here; the margin is for a loaded machine


@pytest.mark.parametrize("name", list(SHAPES))
def test_category_matches_geometry(meshes, name):
    mesh, _ = meshes[name]
    category = SHAPES[name].category
    dihedral = np.degrees(mesh.face_adjacency_angles).max()
    if category == "smooth":
        # Measured: at most 8.4 degrees between neighbouring facets (lumpy_blob); no crease.
        assert dihedral < 10.0
    else:
        # Measured: at least 41.8 degrees (d20's edges); the others have 90-degree rims or more.
        assert dihedral > 30.0
    if category == "thin":
        # Cast from sampled points straight inward: the opposite side is nearer than 2 % of the diagonal.
        points, normals, _ = sample_mesh(mesh.vertices, mesh.faces, 200, np.random.default_rng(0))
        origins = points - 1e-6 * normals
        hits, rays, _ = mesh.ray.intersects_location(origins, -normals, multiple_hits=False)
        depth = np.linalg.norm(hits - origins[rays], axis=1)
        assert len(rays) > 150 and np.median(depth) < 0.02 * np.linalg.norm(np.ptp(mesh.vertices, axis=0))


def test_extra_shapes_are_in_no_default_list():
    extra = set(shape_names("extra"))
    assert extra == {"grooved_drum", "scalloped_prism"}
    assert not extra & (set(shape_names("train")) | set(shape_names("test")))


def test_ridged_detail_has_its_stated_radii(meshes):
    # The drum: the wall at radius 0.5, grooves 0.05 deep (closest to the axis at 0.45), beads 0.04 proud (0.54).
    drum, _ = meshes["grooved_drum"]
    side = drum.vertices[np.abs(drum.vertices[:, 2]) < 0.79]  # the caps' vertices reach the axis
    radial = np.linalg.norm(side[:, :2], axis=1)
    assert radial.min() == pytest.approx(0.45, abs=1e-3) and radial.max() == pytest.approx(0.54, abs=1e-3)
    assert np.ptp(drum.vertices[:, 2]) == pytest.approx(1.6)
    # The prism: 18 lobes of radius 0.045 centred on the rim of a 0.45 disc, so the outline reaches 0.495 at each.
    prism, _ = meshes["scalloped_prism"]
    rim = prism.vertices[np.linalg.norm(prism.vertices[:, :2], axis=1) > 0.49]
    lobe = np.round(np.arctan2(rim[:, 1], rim[:, 0]) / (2 * np.pi / 18)) % 18
    assert np.linalg.norm(prism.vertices[:, :2], axis=1).max() == pytest.approx(0.495, abs=1e-3)
    assert set(lobe.astype(int)) == set(range(18))


def test_builders_are_deterministic(meshes):
    for name, (mesh, _) in meshes.items():
        again = build_mesh(name)
        assert again.vertices.tobytes() == mesh.vertices.tobytes(), name
        assert again.faces.tobytes() == mesh.faces.tobytes(), name


def test_no_name_repeats_a_pcpnet_shape(shared_data: Path):
    released = set()
    for listing in (shared_data / "pcpnet").glob("*.txt"):
        released |= {parse_shape_name(line.strip()).base for line in listing.read_text().splitlines() if line.strip()}
    assert released  # the lists were found
    assert not {f"{name}100k" for name in SHAPES} & released


def test_unknown_names_are_refused():
    with pytest.raises(ValueError, match=r"name must be a registry shape \(ball, blob, .*, wavy_sheet\); got 'bunny'"):
        build_mesh("bunny")
    with pytest.raises(ValueError, match=r"role must be 'train', 'test', 'extra' or None; got 'val'"):
        shape_names("val")
