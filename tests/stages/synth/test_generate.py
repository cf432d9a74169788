"""generate_cloud end to end: outputs, seeding, each variant's law, the armadillo against PCPNet's released cloud."""
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import stats
from scipy.spatial import cKDTree

from stages.naming import noisy_name
from stages.synth.generate import generate_cloud, load_mesh
from stages.synth.variants import NOISE_LEVELS
from tests.stages.synth.test_mesh_sampling import plane_grid
from tests.stages.synth.test_variants import STRIPED_SLABS


def hairline_strip() -> trimesh.Trimesh:
    """A 1 x 0.0001 strip in 600 cells: its L1 coordinate f is x to within 1e-4, so a point's slab is floor(30 x)
    exactly (cells never straddle a slab boundary) and f-bins have equal area."""
    return plane_grid(600, 1, (1.0, 1e-4))


@pytest.mark.parametrize("source", ["ball", "sphere_analytic", "mesh"])
def test_outputs_have_declared_shapes_and_dtypes(source):
    surface = trimesh.creation.box() if source == "mesh" else source
    cloud = generate_cloud(surface, "x100k_noise_white_1.00e-02", n=6000, seed=0)
    assert set(cloud) == {"points", "normals", "pidx"}
    assert cloud["points"].dtype == cloud["normals"].dtype == np.float32 and cloud["pidx"].dtype == np.int32
    assert cloud["points"].shape == cloud["normals"].shape == (6000, 3) and cloud["pidx"].shape == (5000,)
    np.testing.assert_allclose(np.linalg.norm(cloud["normals"].astype(np.float64), axis=1), 1.0, atol=1e-6)
    assert len(np.unique(cloud["pidx"])) == 5000 and 0 <= cloud["pidx"].min() and cloud["pidx"].max() < 6000


@pytest.mark.parametrize(
    "variant", ["t100k", "t100k_noise_white_1.00e-01", "t100k_ddist_minmax", "t100k_ddist_minmax_layers"]
)
def test_same_seed_is_byte_identical_other_seed_differs(variant):
    first = generate_cloud("torus", variant, n=3000, seed=4, pidx_count=1000)
    again = generate_cloud("torus", variant, n=3000, seed=4, pidx_count=1000)
    other = generate_cloud("torus", variant, n=3000, seed=5, pidx_count=1000)
    for key in first:
        assert first[key].tobytes() == again[key].tobytes(), key
        assert first[key].tobytes() != other[key].tobytes(), key


def test_pidx_depends_on_seed_and_size_only():
    # As in the protocol: one index set for every shape and variant of a given size.
    a = generate_cloud("ball", "ball20k", n=20000, seed=3)["pidx"]
    b = generate_cloud("sheet_analytic", "sheet_analytic20k_noise_white_5.00e-02", n=20000, seed=3)["pidx"]
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("s", NOISE_LEVELS)
def test_noise_offsets_uniform_of_width_s_lmax_and_normal_std(s):
    # The noisy cloud is its clean twin plus noise (same generator state before sampling), so offsets are exact.
    clean = generate_cloud("d20", "d20100k", n=20000, seed=1)
    noisy = generate_cloud("d20", noisy_name("d20100k", s), n=20000, seed=1)
    np.testing.assert_array_equal(clean["normals"], noisy["normals"])
    points = clean["points"].astype(np.float64)
    offsets = noisy["points"].astype(np.float64) - points
    width = s * np.ptp(points, axis=0).max()
    for axis in range(3):
        ks = stats.kstest(offsets[:, axis], stats.uniform(loc=-width / 2, scale=width).cdf)
        assert ks.pvalue > 1e-3, (axis, ks)
    along = (offsets * clean["normals"].astype(np.float64)).sum(axis=1)
    assert along.std() == pytest.approx(width / np.sqrt(12.0), rel=0.02)


def test_gradient_variant_log_density_slope():
    strip = hairline_strip()
    points = generate_cloud(strip, "strip100k_ddist_minmax", n=100000, seed=2)["points"].astype(np.float64)
    counts = np.bincount(np.minimum((points[:, 0] * 25).astype(int), 24), minlength=25)
    centres = (np.arange(25) + 0.5) / 25
    sqrt_w = np.sqrt(counts)
    design = np.stack([np.ones(25), centres], axis=1) * sqrt_w[:, None]
    _, slope = np.linalg.lstsq(design, np.log(counts) * sqrt_w, rcond=None)[0]
    # Bins of width 1/25 over exp(b f) shift log counts by a constant only, so the slope is b = log2(0.01) = -6.644.
    # Measured -6.673 (seed 2).
    assert slope == pytest.approx(np.log2(0.01), abs=0.15)


def test_striped_variant_has_the_30_specified_slabs():
    strip = hairline_strip()
    points = generate_cloud(strip, "strip100k_ddist_minmax_layers", n=100000, seed=3)["points"].astype(np.float64)
    counts = np.bincount(np.minimum((points[:, 0] * 30).astype(int), 29), minlength=30)
    # Equal-area slabs: counts are proportional to the slab densities. Measured: chi-square p = 0.07.
    assert stats.chisquare(counts, counts.sum() * STRIPED_SLABS / STRIPED_SLABS.sum()).pvalue > 1e-3
    np.testing.assert_array_equal(np.sign(np.diff(counts)), np.sign(np.diff(STRIPED_SLABS)))


def test_density_variants_need_a_mesh_and_names_are_checked():
    with pytest.raises(ValueError, match=r"asks for gradient density; analytic shape 'sphere_analytic' has uniform"):
        generate_cloud("sphere_analytic", "sphere_analytic100k_ddist_minmax", n=100, seed=0, pidx_count=10)
    with pytest.raises(ValueError, match=r"source must be a trimesh.Trimesh or a shape name \(.*\); got 'bunny'"):
        generate_cloud("bunny", "bunny100k", n=100, seed=0, pidx_count=10)
    with pytest.raises(ValueError, match=r"seed must be >= 0; got -1"):
        generate_cloud("ball", "ball100k", n=100, seed=-1, pidx_count=10)
    with pytest.raises(ValueError, match=r"n must be >= 1; got 0"):
        generate_cloud("ball", "ball100k", n=0, seed=0)
    with pytest.raises(ValueError, match=r"count must be <= 100; got 5000 \(n_points = 100\)"):
        generate_cloud("ball", "ball100k", n=100, seed=0)


@pytest.mark.parametrize("suffix", ["obj", "off", "ply", "stl"])
def test_load_mesh_reads_common_formats(tmp_path, suffix):
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    path = tmp_path / f"box.{suffix}"
    box.export(path)
    mesh = load_mesh(path)
    assert len(mesh.faces) == 12 and mesh.area == pytest.approx(box.area)


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("bad.off", "this is not a mesh\n", r"mesh file '.*bad.off' cannot be read"),
        ("empty.obj", "", r"mesh file '.*empty.obj' has no triangles"),
        ("points.obj", "v 0 0 0\nv 1 0 0\n", r"mesh file '.*points.obj' has no triangles"),
        ("nan.obj", "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", r"mesh file '.*nan.obj' has non-finite vertex"),
    ],
)
def test_load_mesh_names_the_bad_file(tmp_path, name, content, match):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(ValueError, match=match):
        load_mesh(path)
    with pytest.raises(ValueError, match=r"mesh file '.*missing.obj' does not exist"):
        load_mesh(tmp_path / "missing.obj")


def _pcpnet_normalised(points: np.ndarray) -> np.ndarray:
    """PCPNet's scale: its patch radius is a fraction of the shape's bounding-box diagonal (pcpnet_dataset.py), so
    clouds compare after centring the box and dividing by that diagonal."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (points - (lo + hi) / 2) / np.linalg.norm(hi - lo)


def _direction_histogram(normals: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Fraction of normals nearest each of ``directions`` (oriented: n and -n fall in opposite bins)."""
    bins = cKDTree(directions).query(normals)[1]
    return np.bincount(bins, minlength=len(directions)) / len(normals)


def test_armadillo_matches_pcpnet_release(shared_data: Path):
    """Generate from libigl's armadillo.obj and compare with PCPNet's armadillo100k.xyz/.normals.

    The released cloud is in the source mesh's units (about +-60, diagonal 229) and libigl's copy in other units
    (diagonal 1.51) and turned 180 degrees about y (x -> -x, z -> -z, found by nearest-neighbour distances: other
    flips give 40x larger distances); we undo the turn and compare after PCPNet normalisation (centred box, unit
    diagonal). Measured with seeds 0, 1, 2:
      bounding-box extents   (0.5549, 0.6615, 0.5045) vs released (0.5550, 0.6615, 0.5043): max diff 1.6e-4-2.8e-4
      mean NN spacing ratio  generated / released 0.9954-0.9971
      mean distance generated -> nearest released point / released spacing 1.016-1.020 (same surface)
      oriented normal histogram, 162 icosphere bins: total variation 0.030-0.034 (between two generated seeds: 0.022)
      normal . normal of nearest released point: mean 0.981 (same outward orientation)
    """
    released_dir = shared_data / "pcpnet"
    mesh_path = shared_data / "meshes" / "libigl-tutorial-data" / "armadillo.obj"
    if not mesh_path.is_file() or not (released_dir / "armadillo100k.normals").is_file():
        pytest.skip("armadillo mesh or released armadillo100k files absent")
    released = np.loadtxt(released_dir / "armadillo100k.xyz")
    released_normals = np.loadtxt(released_dir / "armadillo100k.normals")
    cloud = generate_cloud(load_mesh(mesh_path), "armadillo100k", n=100000, seed=0)
    turn = np.diag([-1.0, 1.0, -1.0])
    ours = _pcpnet_normalised(cloud["points"].astype(np.float64) @ turn.T)
    ours_normals = cloud["normals"].astype(np.float64) @ turn.T
    theirs = _pcpnet_normalised(released)

    np.testing.assert_allclose(np.ptp(ours, axis=0), np.ptp(theirs, axis=0), atol=1e-3)

    ours_tree, theirs_tree = cKDTree(ours), cKDTree(theirs)
    spacing_ours = ours_tree.query(ours, k=2)[0][:, 1].mean()
    spacing_theirs = theirs_tree.query(theirs, k=2)[0][:, 1].mean()
    assert spacing_ours / spacing_theirs == pytest.approx(1.0, abs=0.02)
    distance, nearest = theirs_tree.query(ours)
    assert distance.mean() / spacing_theirs < 1.05

    directions = trimesh.creation.icosphere(subdivisions=2).vertices
    ours_hist = _direction_histogram(ours_normals, directions)
    tv = 0.5 * np.abs(ours_hist - _direction_histogram(released_normals, directions)).sum()
    assert tv < 0.05
    assert (ours_normals * released_normals[nearest]).sum(axis=1).mean() > 0.97
