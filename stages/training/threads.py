"""What decides a torch stage's bytes besides its inputs and params: the intra-op thread count and the build.

On CPU, torch's backward reductions split their work by the number of intra-op threads, so a training run under
OMP_NUM_THREADS=1 and under two threads gives different weights from the first step. The torch stages therefore
fix the count themselves (``fixed_threads``) and key on what they cannot fix (``torch_build``).
"""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def fixed_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` torch intra-op threads in the calling thread, then restore the count; None
    leaves the count as it is.

    With torch's OpenMP backend the count is per calling thread once that thread has run its lazy initialisation
    (which ``get_num_threads`` triggers), so a unit in one dask worker thread does not change another's.
    """
    if threads is None:
        yield
        return
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def torch_build(uses_cuda: bool) -> dict:
    """The parts of the environment that decide a torch stage's bytes and cannot be fixed per call: torch's
    version, the CPU kernels torch dispatches to (``AVX2``, ``AVX512``, ...; ``ATEN_CPU_CAPABILITY`` can lower
    it) and, for a stage that runs on CUDA when torch sees a device (``uses_cuda``), which device that is."""
    import torch

    build = {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability()}
    if not uses_cuda:
        return build
    if torch.cuda.is_available():
        build["device"] = {"cuda": torch.version.cuda, "name": torch.cuda.get_device_name()}
    else:
        build["device"] = "cpu"
    return build
