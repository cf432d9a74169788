"""GPU check: does the training stream keep a GPU busy, and what do global sampling and prediction gain there?

On the first CUDA device (the CPU where there is none), with the paper profile (K = 700, R = 1200, batch 145):

1. Training shapes: two generated 100k-point tori (clean, and noisy at s = 0.05) with 20000 queries each, their
   kNN, eq. 1 draws (``stages.ops.global_sampling``, on the CPU, timed per row) and PCA frames, as the stages
   cache them.
2. Global sampling on the device: eq. 1 by exponential keys over all N points, a block of queries at a time
   (``keys_global_sample`` below: the same law as the stage's, other random bits; the stage does not use it), timed
   per row beside the CPU figure, with the mean distance of the drawn points to their query on both sides as a
   check that they draw alike.
3. Training: ``--steps`` steps of the paper network through the real trainer and stream (``stages.training``),
   whose log gives steps/s, patches/s and the share of each step spent waiting for its batch (target < 5%).
4. Prediction: the trained network over ``--predict`` test rows, ``stages.training.inference.predict_normals`` on
   one CPU thread against the same loop on the device.

    python benchmarks/gpu_check.py                 # a few minutes on a GPU; writes reports/benchmarks/gpu_check.json
    python benchmarks/gpu_check.py --tiny          # seconds, on any machine: the same code on a tiny setting

``--tiny`` (small clouds, the tiny network) only prints: it checks the script, not the hardware.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._clouds import cached_arrays  # noqa: E402
from benchmarks._report import write_result  # noqa: E402
from stages.model.config import NetworkConfig  # noqa: E402
from stages.ops.global_sampling import FALLOFF, FLOOR, random_set_size  # noqa: E402
from stages.ops.patches import PatchSource, ShapeArrays  # noqa: E402
from stages.training.stream import TrainingShape  # noqa: E402
from stages.training.trainer import PROFILES, train  # noqa: E402

PAPER = {"points": 100_000, "queries": 20_000, "network": NetworkConfig(), "batch": 145, "steps": 300,
         "predict": 5000}
TINY = {"points": 3000, "queries": 200, "network": NetworkConfig.tiny(), "batch": 16, "steps": 6, "predict": 100}
CLOUDS = ("torus100k", "torus100k_noise_white_5.00e-02")
WARMUP = 5  # first steps left out of the rates: allocator and kernel selection


def keys_global_sample(points, queries, r: int, generator, block: int = 256):
    """Eq. 1 on a torch device: (Q, r) int64 ids by exponential keys, the query forced into slot 0 when missed.

    points (N, 3) float32 tensor and queries (Q,) int64 tensor on the device; generator: a torch.Generator there.
    Per block of queries: distances to every point, g = clip(1 - 1.5 d / d_max, 0.05, 1), the m = int(r / 1.5)
    points of the uniform set U (the m smallest of uniform keys) set to 1, then the r smallest of E / g in
    increasing order (docs/method.md §2.4).
    """
    import torch

    n, m = len(points), random_set_size(r)
    out = torch.empty((len(queries), r), dtype=torch.int64, device=points.device)
    for start in range(0, len(queries), block):
        ids = queries[start:start + block]
        dist = torch.cdist(points[ids], points)
        dmax = dist.amax(dim=1, keepdim=True).clamp_min(torch.finfo(dist.dtype).tiny)
        weights = (1.0 - FALLOFF * dist / dmax).clamp_(FLOOR, 1.0)
        uniform = torch.rand((len(ids), n), generator=generator, device=points.device)
        weights.scatter_(1, uniform.topk(m, dim=1, largest=False).indices, 1.0)
        exponential = torch.empty_like(weights).exponential_(generator=generator)
        chosen = (exponential / weights).topk(r, dim=1, largest=False, sorted=True).indices
        missed = ~(chosen == ids[:, None]).any(dim=1)
        chosen[missed, 0] = ids[missed]
        out[start:start + len(ids)] = chosen
    return out


def mean_draw_distance(points: np.ndarray, ids: np.ndarray, drawn: np.ndarray) -> float:
    """Mean distance, over rows and slots 1.., of the drawn points (Q, r) to their queries (Q,)."""
    return float(np.linalg.norm(points[drawn[:, 1:]] - points[ids][:, None], axis=-1).mean())


def predict_on(model, arrays: ShapeArrays, rows: int, device, batch: int) -> np.ndarray:
    """(rows, 3) world normals of the first ``rows`` queries, batches assembled and run on ``device``."""
    import torch

    from stages.model.network import to_world

    source = PatchSource([arrays], device)
    out = []
    with torch.inference_mode():
        for start in range(0, rows, batch):
            idx = np.arange(start, min(start + batch, rows))
            b = source.batch(np.zeros_like(idx), idx, np.zeros_like(idx), 1)
            result = model(b.patch, b.global_sample)
            out.append(to_world(result.normal, result.rotation, b.frames).cpu().numpy())
    return np.concatenate(out)


def run(tiny: bool) -> dict:
    import torch

    from stages.training.inference import predict_normals

    setting = TINY if tiny else PAPER
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    network = setting["network"]
    k, r = network.patch_points, network.global_points
    shapes, cpu_sampling_s = [], 0.0
    for name in CLOUDS:
        arrays, seconds = cached_arrays(name, queries=setting["queries"], k=k, r_prime=r, n=setting["points"])
        shapes.append(arrays)
        cpu_sampling_s += seconds
    rows = sum(len(a.ids) for a in shapes)

    first = shapes[0]
    points = torch.from_numpy(first.points).to(device)
    queries = torch.from_numpy(first.ids.astype(np.int64)).to(device)
    generator = torch.Generator(device=device).manual_seed(0)
    keys_global_sample(points, queries[:8], r, generator)  # warm-up: kernels, allocator
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    device_draws = keys_global_sample(points, queries, r, generator)
    if device.type == "cuda":
        torch.cuda.synchronize()
    device_sampling_s = time.perf_counter() - start

    batch = setting["batch"]
    config = replace(PROFILES["paper"], network=network, epochs=1, batch_size=batch,
                     samples_per_shape=setting["steps"] * batch // len(shapes), milestones=())
    training = [TrainingShape(a, np.ones(len(a.ids), np.float32)) for a in shapes]
    with tempfile.TemporaryDirectory() as workdir:
        model, log = train(training, config, Path(workdir))
    steady = log[WARMUP:] if len(log) > 2 * WARMUP else log
    wait, step = steady[:, -2].sum(), steady[:, -1].sum()

    count = min(setting["predict"], len(first.ids))
    predict_arrays = replace(first, ids=first.ids[:count], knn=first.knn[:count], kth=first.kth[:count],
                             frames=first.frames[:count], global_idx=first.global_idx[:, :count],
                             dmax=first.dmax[:count])
    start = time.perf_counter()
    on_cpu = predict_normals(model, predict_arrays, network.global_branch)
    cpu_predict_s = time.perf_counter() - start
    on_device_model = model.to(device).eval()
    predict_on(on_device_model, predict_arrays, min(count, 64), device, 64)  # warm-up
    start = time.perf_counter()
    on_device = predict_on(on_device_model, predict_arrays, count, device, 512)
    device_predict_s = time.perf_counter() - start
    agreement = np.degrees(np.arccos(np.clip(np.abs((on_cpu * on_device).sum(axis=1)), 0, 1)))

    return {
        "device": torch.cuda.get_device_name(0) if device.type == "cuda" else "cpu (no CUDA device)",
        "setting": "tiny" if tiny else "paper",
        "torch": torch.__version__,
        "training": {"steps": int(len(log)), "steps_per_s": round(float(len(steady) / (wait + step)), 2),
                     "patches_per_s": round(float(len(steady) * batch / (wait + step)), 1),
                     "data_wait_share": round(float(wait / (wait + step)), 4), "target_wait_share": "< 0.05"},
        "global_sampling": {
            "cpu_us_per_row": round(cpu_sampling_s / rows * 1e6, 1),
            "device_us_per_row": round(device_sampling_s / len(first.ids) * 1e6, 1),
            "cpu_over_device": round(cpu_sampling_s / rows / (device_sampling_s / len(first.ids)), 2),
            "mean_draw_distance": {
                "cpu": round(mean_draw_distance(first.points, first.ids, first.global_idx[0]), 4),
                "device": round(mean_draw_distance(first.points, first.ids, device_draws[:, :r].cpu().numpy()), 4)}},
        "predict": {"rows": count, "cpu_patches_per_s": round(count / cpu_predict_s, 1),
                    "device_patches_per_s": round(count / device_predict_s, 1),
                    "device_over_cpu": round(cpu_predict_s / device_predict_s, 2),
                    "max_angle_cpu_vs_device_deg": round(float(agreement.max()), 6)},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="a tiny setting that checks the script in seconds")
    args = parser.parse_args()
    result = run(args.tiny)
    if args.tiny:
        print(result)
    else:
        write_result("gpu_check", {"command": "python benchmarks/gpu_check.py", **result})


if __name__ == "__main__":
    main()
