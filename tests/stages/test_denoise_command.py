"""``normals denoise``: a user's cloud in, its denoised points and filtered normals out, with estimate's readers,
writers and refusals."""
import re

import numpy as np
import pytest
import trimesh

from stages import pretrained
from stages.app import main


def _noisy_plane(path, n=1500, sigma=0.01, seed=0):
    rng = np.random.default_rng(seed)
    points = np.c_[rng.uniform(-1, 1, (n, 2)), rng.normal(0, sigma, n)]
    np.savetxt(path, points)
    return points


def test_a_noisy_plane_comes_out_closer_to_the_plane(tmp_path, capsys):
    points = _noisy_plane(tmp_path / "plane.xyz")
    assert main(["denoise", str(tmp_path / "plane.xyz"), "--k", "30", "--out", str(tmp_path / "out.xyz")]) == 0
    out = np.loadtxt(tmp_path / "out.xyz")
    normals = np.loadtxt(tmp_path / "out.normals")
    assert out.shape == points.shape and normals.shape == points.shape
    assert np.abs(out[:, 2]).mean() < np.abs(points[:, 2]).mean() / 4
    assert np.abs(normals[:, 2]).min() > 0.99
    assert "1500 points denoised (pca, k=30 normals" in capsys.readouterr().out


@pytest.mark.parametrize("extra, message", [
    (["--checkpoint", "m.pt"], "--checkpoint FILE goes with --method model"),
    (["--neighbours", "1"], "--neighbours 1: must be >= 2"),
    (["--step", "0"], r"--step 0.0 must be in \(0, 1\]"),
    (["--out", "OUT.normals"], "unknown output format '.normals'"),
    (["--out", "IN"], "is the input"),
])
def test_usage_errors_exit_2_before_the_cloud_is_read(tmp_path, capsys, extra, message):
    _noisy_plane(tmp_path / "in.xyz", n=50)
    extra = [str(tmp_path / "out.normals") if e == "OUT.normals" else str(tmp_path / "in.xyz") if e == "IN" else e
             for e in extra]
    assert main(["denoise", str(tmp_path / "in.xyz"), *extra]) == 2
    assert re.search(message, capsys.readouterr().err)


def test_an_unreadable_cloud_fails_with_one_line(tmp_path, capsys):
    (tmp_path / "junk.xyz").write_text("1 2\n")
    assert main(["denoise", str(tmp_path / "junk.xyz")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "junk.xyz" in err[0]


def test_the_shipped_network_gives_the_normals_with_model(tmp_path, capsys):
    # wiring only: on 600 points a 128-point patch spans a fifth of the sphere, far from what the network learned
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(600, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * (1 + rng.normal(0, 0.01, (600, 1)))
    np.savetxt(tmp_path / "sphere.xyz", points)
    assert main(["denoise", str(tmp_path / "sphere.xyz"), "--method", "model", "--out", str(tmp_path / "o.ply")]) == 0
    label = pretrained.card(pretrained.DEFAULT).label
    assert f"600 points denoised ({label} normals" in capsys.readouterr().out

    out = trimesh.load(tmp_path / "o.ply")
    assert out.vertices.shape == points.shape and np.isfinite(out.vertices).all()
