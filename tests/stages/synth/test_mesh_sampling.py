"""sample_mesh: face normals on a box, area-proportional face frequencies, uniform barycentric placement, validation."""
import numpy as np
import pytest
import trimesh
from scipy import stats

from stages.synth.mesh_sampling import sample_mesh


def plane_grid(cells_x: int, cells_y: int, size: tuple[float, float] = (1.0, 1.0)) -> trimesh.Trimesh:
    """The rectangle [0, sx] x [0, sy] at z = 0, two triangles per grid cell, wound so normals are +z."""
    xs, ys = np.linspace(0.0, size[0], cells_x + 1), np.linspace(0.0, size[1], cells_y + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    i, j = np.meshgrid(np.arange(cells_x), np.arange(cells_y), indexing="ij")
    a = (i * (cells_y + 1) + j).ravel()
    b, c, d = a + cells_y + 1, a + cells_y + 2, a + 1
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return trimesh.Trimesh(vertices, faces, process=False)


def _triangles_with_degenerate() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Four triangles of areas 0.5, 2, 0 (collinear) and 0 (repeated vertex), in z = 0, normals +z."""
    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [4, 0, 0], [2, 2, 0], [5, 0, 0], [6, 0, 0], [7, 0, 0]],
        dtype=np.float64,
    )
    faces = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8], [0, 0, 1]])
    return vertices, faces, np.array([0.5, 2.0, 0.0, 0.0])


def test_box_normals_are_outward_axes():
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    points, normals, face_ids = sample_mesh(box.vertices, box.faces, 4000, np.random.default_rng(0))
    assert points.dtype == normals.dtype == np.float64 and face_ids.dtype == np.int64
    assert points.shape == normals.shape == (4000, 3) and face_ids.shape == (4000,)
    axis = np.argmax(np.abs(normals), axis=1)
    rows = np.arange(len(normals))
    # Exactly +-e_axis: the other two components are 0 and the axis component is +-1.
    np.testing.assert_allclose(np.abs(normals[rows, axis]), 1.0, atol=1e-15)
    np.testing.assert_allclose(np.abs(normals).sum(axis=1), 1.0, atol=1e-15)
    # Outward, and the point lies on the face the normal names: p[axis] = sign * half extent.
    half = np.array([1.0, 0.5, 0.25])
    np.testing.assert_allclose(points[rows, axis], normals[rows, axis] * half[axis], atol=1e-12)
    assert np.all(np.abs(points) <= half + 1e-12)
    assert set(np.unique(axis)) == {0, 1, 2}


def test_normals_are_the_sampled_face_normals():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    points, normals, face_ids = sample_mesh(sphere.vertices, sphere.faces, 3000, np.random.default_rng(1))
    tri = sphere.vertices[sphere.faces[face_ids]]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    np.testing.assert_allclose(normals, cross / np.linalg.norm(cross, axis=1, keepdims=True), atol=1e-14)
    # icosphere is wound outward, so every face normal points away from the centre.
    assert np.all((normals * points).sum(axis=1) > 0)
    # Each point lies in the plane of its face.
    np.testing.assert_allclose(((points - tri[:, 0]) * normals).sum(axis=1), 0.0, atol=1e-14)


def test_face_frequencies_follow_area_and_degenerate_faces_never_drawn():
    vertices, faces, areas = _triangles_with_degenerate()
    _, _, face_ids = sample_mesh(vertices, faces, 20000, np.random.default_rng(2))
    counts = np.bincount(face_ids, minlength=len(faces))
    assert counts[2] == counts[3] == 0
    chi = stats.chisquare(counts[:2], 20000 * areas[:2] / areas.sum())
    assert chi.pvalue > 1e-3


def test_face_weights_multiply_area():
    grid = plane_grid(2, 2)
    weights = np.array([0.0, 1.0, 2.0, 4.0, 0.5, 0.0, 3.0, 1.0])
    _, _, face_ids = sample_mesh(grid.vertices, grid.faces, 30000, np.random.default_rng(3), face_weights=weights)
    counts = np.bincount(face_ids, minlength=len(grid.faces))
    assert counts[weights == 0].sum() == 0
    expected = grid.area_faces * weights
    chi = stats.chisquare(counts[weights > 0], 30000 * expected[weights > 0] / expected.sum())
    assert chi.pvalue > 1e-3


def test_points_are_uniform_in_the_triangle():
    # Uniform on the triangle (0,0), (1,0), (0,1): both coordinates have CDF 1 - (1 - t)^2 on [0, 1].
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    points, _, _ = sample_mesh(vertices, np.array([[0, 1, 2]]), 20000, np.random.default_rng(4))
    assert np.all(points[:, :2] >= 0) and np.all(points[:, 0] + points[:, 1] <= 1 + 1e-15)
    for axis in (0, 1):
        assert stats.kstest(points[:, axis], lambda t: 1.0 - (1.0 - np.clip(t, 0, 1)) ** 2).pvalue > 1e-3
    # The third barycentric direction: x + y has CDF s^2.
    assert stats.kstest(points[:, 0] + points[:, 1], lambda s: np.clip(s, 0, 1) ** 2).pvalue > 1e-3


def test_same_generator_state_same_sample_other_state_differs():
    box = trimesh.creation.box()
    first = sample_mesh(box.vertices, box.faces, 500, np.random.default_rng(7))
    again = sample_mesh(box.vertices, box.faces, 500, np.random.default_rng(7))
    other = sample_mesh(box.vertices, box.faces, 500, np.random.default_rng(8))
    for a, b in zip(first, again):
        assert a.tobytes() == b.tobytes()
    assert first.points.tobytes() != other.points.tobytes()


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"vertices": np.zeros((4, 2))}, ValueError, r"vertices must be a non-empty numeric array \(V, 3\); got float"),
        ({"vertices": np.full((4, 3), np.nan)}, ValueError, r"vertices must be finite; row 0 is \[nan, nan, nan\]"),
        ({"faces": np.zeros((2, 3))}, ValueError, r"faces must be a non-empty integer array \(F, 3\); got float64"),
        ({"faces": np.array([[0, 1, 4]])}, ValueError, r"faces entries must be in \[0, V=4\); got range \[0, 4\]"),
        ({"n": 0}, ValueError, r"n must be >= 1; got 0"),
        ({"n": 2.0}, ValueError, r"n must be an int; got 2\.0"),
        ({"rng": 3}, TypeError, r"rng must be a numpy.random.Generator; got int"),
        ({"face_weights": np.ones(3)}, ValueError, r"face_weights must be a numeric array \(F=2,\); got float64 \(3"),
        ({"face_weights": np.array([1.0, -1.0])}, ValueError, r"face_weights must be finite and >= 0; face 1 has -1.0"),
        ({"face_weights": np.zeros(2)}, ValueError, r"no face of positive area times weight \(2 faces\)"),
    ],
)
def test_invalid_arguments_are_named(kwargs, error, match):
    args = {
        "vertices": np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        "faces": np.array([[0, 1, 2], [0, 2, 3]]),
        "n": 10,
        "rng": np.random.default_rng(0),
    }
    with pytest.raises(error, match=match):
        sample_mesh(**(args | kwargs))
