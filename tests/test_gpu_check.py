"""benchmarks/gpu_check.py on a tiny setting (no GPU here): the script runs end to end, its figures are in range,
and its device sampler draws eq. 1's law."""
import numpy as np
import pytest
from scipy import stats

from benchmarks import gpu_check
from stages.ops.global_sampling import sampling_weights

torch = pytest.importorskip("torch")


def test_the_tiny_check_runs_and_reports_figures_in_range():
    result = gpu_check.run(tiny=True)
    training = result["training"]
    assert training["steps"] == gpu_check.TINY["steps"]
    assert 0 <= training["data_wait_share"] <= 1 and training["patches_per_s"] > 0
    distances = result["global_sampling"]["mean_draw_distance"]
    assert abs(distances["cpu"] - distances["device"]) < 0.05 * distances["cpu"]
    assert result["predict"]["rows"] == gpu_check.TINY["predict"]


def test_the_device_sampler_draws_distinct_ids_with_the_query_and_eq1s_law():
    rng = np.random.default_rng(4)
    points = rng.random((40, 3)).astype(np.float32)
    query, r, draws = 6, 4, 6000
    generator = torch.Generator().manual_seed(1)
    rows = gpu_check.keys_global_sample(torch.from_numpy(points), torch.full((draws,), query), r, generator).numpy()
    assert all(len(set(row)) == r and query in row for row in rows)
    # Slot 1 is never the forced query's slot: its law is the sequential draw's second pick, simulated directly.
    dmax = float(np.linalg.norm(points - points[query], axis=1).max())
    simulated = []
    for _ in range(draws):
        g = sampling_weights(points, query, dmax, rng.choice(40, int(r / 1.5), replace=False))
        first = rng.choice(40, p=g / g.sum())
        g[first] = 0.0
        simulated.append(rng.choice(40, p=g / g.sum()))
    a = np.bincount(rows[:, 1], minlength=40).astype(float)
    b = np.bincount(simulated, minlength=40).astype(float)
    assert stats.chi2_contingency(np.vstack([a, b])[:, (a + b) > 0]).pvalue > 1e-3
