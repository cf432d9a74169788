"""Benchmark: the network's forward (and forward + backward) pass, ours vs the channels-first one it replaced.

Reference: stages/model/network.py and qstn.py as of commit f46c039 (read with ``git show``, so this needs the
repository's history), every 1x1 conv a oneDNN Conv1d on (B, C, N). Ours: ``stages.model.network.Network``,
channels-last F.linear, split convs and eval BatchNorm folded. Both get the same state_dict. One torch thread,
batches of 64 as ``predict`` runs them (stages/training/inference.py). Cases: forward in ``inference_mode`` for
the shipped cpu-profile network (K = 128, R = 192) and a paper-size one (random init), and forward + backward in
training mode for the cpu profile (the trainer's step without the optimiser). The two alternate, ``--repeats``
times each (the machine is shared), and each keeps its fastest pass. Also reported: the largest difference of
the two forwards' outputs, relative to each output's largest entry.

    python benchmarks/network.py [--repeats 5]

Writes reports/benchmarks/network.json.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import types
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages import pretrained  # noqa: E402
from stages.formats.model_file import load_model_file  # noqa: E402
from stages.model.config import NetworkConfig  # noqa: E402
from stages.model.network import Network  # noqa: E402
from stages.training.inference import BATCH, network_from_parts  # noqa: E402
from stages.training.threads import fixed_threads  # noqa: E402

REFERENCE_COMMIT = "f46c039"


def reference_module() -> types.ModuleType:
    """stages/model/network.py of REFERENCE_COMMIT as a module, its QSTN from qstn.py of the same commit."""
    def source(path: str) -> str:
        return subprocess.run(["git", "show", f"{REFERENCE_COMMIT}:{path}"], cwd=REPO, check=True,
                              capture_output=True, text=True).stdout

    qstn = types.ModuleType("reference_qstn")
    exec(compile(source("stages/model/qstn.py"), "reference_qstn", "exec"), qstn.__dict__)
    network = types.ModuleType("reference_network")
    network.QSTN = qstn.QSTN
    text = source("stages/model/network.py").replace("from stages.model.qstn import QSTN\n", "")
    exec(compile(text, "reference_network", "exec"), network.__dict__)
    return network


def inputs(config: NetworkConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of BATCH patches (rows sorted by distance, row 0 at the origin) and global samples, unit ball."""
    g = torch.Generator().manual_seed(0)
    patch = torch.randn(BATCH, config.patch_points, 3, generator=g)
    patch = patch / patch.norm(dim=2, keepdim=True) * torch.rand(BATCH, config.patch_points, 1, generator=g)
    patch[:, 0] = 0.0
    patch = patch.gather(1, patch.norm(dim=2).argsort(dim=1)[:, :, None].expand(-1, -1, 3))
    return patch, torch.rand(BATCH, config.global_points, 3, generator=g) * 2 - 1


def forward(net, patch, global_sample):
    net.eval()
    with torch.inference_mode():
        return net(patch, global_sample)


def forward_backward(net, patch, global_sample):
    net.train()
    net.zero_grad()
    out = net(patch, global_sample)
    (out.normal.sum() + out.weights.sum() + out.neighbour_normals.sum()).backward()


def compare(ours: Network, reference, step, repeats: int) -> dict:
    """Fastest pass of each over ``repeats`` alternating rounds after one warm-up each, as patches/s."""
    patch, global_sample = inputs(ours.config)
    nets = {"reference": reference, "ours": ours}
    seconds = dict.fromkeys(nets, float("inf"))
    for name, net in nets.items():
        step(net, patch, global_sample)
    for _ in range(repeats):
        for name, net in nets.items():
            start = time.perf_counter()
            step(net, patch, global_sample)
            seconds[name] = min(seconds[name], time.perf_counter() - start)
    result = {"reference_patches_per_s": round(BATCH / seconds["reference"], 1),
              "ours_patches_per_s": round(BATCH / seconds["ours"], 1),
              "speedup": round(seconds["reference"] / seconds["ours"], 2)}
    if step is forward:
        outputs = [forward(net, patch, global_sample) for net in (ours, reference)]
        difference = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(*outputs, strict=True))
        result["max_relative_difference"] = float(f"{difference:.2e}")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    old = reference_module()
    model_file = load_model_file(pretrained.card(pretrained.DEFAULT).verified_file())
    shipped = network_from_parts(model_file.network, model_file.weights, model_file.layout)
    torch.manual_seed(0)
    paper = Network(NetworkConfig())
    cases = {}
    with fixed_threads(1):
        for name, ours, step, repeats in [("cpu_forward", shipped, forward, args.repeats),
                                          ("paper_forward", paper, forward, max(1, args.repeats // 2)),
                                          ("cpu_forward_backward", shipped, forward_backward, args.repeats)]:
            reference = old.Network(ours.config)
            reference.load_state_dict(ours.state_dict())
            cases[name] = {"repeats": repeats, **compare(ours, reference, step, repeats)}
            print(name, cases[name], flush=True)
    write_result("network", {"command": "python benchmarks/network.py", "cores": os.cpu_count(), "threads": 1,
                             "batch": BATCH, "reference": f"git {REFERENCE_COMMIT}", "model": pretrained.DEFAULT,
                             "torch": torch.__version__, **cases})


if __name__ == "__main__":
    main()
