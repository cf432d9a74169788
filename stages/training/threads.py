"""What decides a torch stage's bytes besides its inputs and params: the intra-op thread count and the build.

On CPU, torch's backward reductions split their work by the number of intra-op threads, so a training run under
OMP_NUM_THREADS=1 and under two threads gives different weights from the first step. The torch stages therefore
fix the count themselves (``fixed_threads``) and key on what they cannot fix (``torch_build``, memoised on disk so
that a plan need not import torch).
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.util
import json
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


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
    it) and, for a stage that runs on CUDA when torch sees a device (``uses_cuda``), which device that is.

    A plan needs this for every train, predict and orient unit, and asking torch costs its import (1-2 s, more
    than the rest of a cached ``normals report``) plus CUDA's start with ``uses_cuda``. So the answer is memoised
    on disk, per machine and torch install: in ``$XDG_CACHE_HOME/normals`` (default ``$HOME/.cache/normals``), one
    small file per fingerprint of everything the probe's answer can depend on (``_fingerprint``), written
    atomically after a probe and used only when the fingerprint it holds equals the current one exactly. A changed
    torch install, CPU, env var or GPU gives another fingerprint and so a fresh probe; the memo only saves the
    import, it never decides a key that torch would not give. Not in the store cache: ``key_extra`` is not told
    which one a command uses (``--cache``), so ``$NORMALS_CACHE`` / ``.normals-cache`` would be a guess that leaves
    a stray folder wherever a command with ``--cache`` runs, and the answer describes the machine and its torch, not
    a project's data (several projects' caches on one machine share it; machines sharing a home each get their own
    file, the fingerprint naming it). Where the fingerprint cannot be complete (no ``/proc/cpuinfo``: not Linux; a
    WSL or ROCm GPU node for ``uses_cuda``) or the folder cannot be written, torch is asked as before; where torch
    is already imported its answer is free and is taken instead (and mends a memo that disagrees).
    """
    fingerprint = _fingerprint(uses_cuda)
    if fingerprint is None:
        return _probe(uses_cuda)
    digest = hashlib.sha256(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()[:32]
    if digest not in _BUILDS:
        folder = _memo_folder()
        path = folder / f"torch-build-{digest}.json" if folder is not None else None
        memo = _read_memo(path, fingerprint, uses_cuda) if path is not None else None
        # torch's own answer when it is loaded anyway (then free), which also mends a memo that disagrees
        build = _probe(uses_cuda) if memo is None or "torch" in sys.modules else memo
        if path is not None and build != memo:
            _write_memo(path, {"memo": _MEMO_VERSION, "fingerprint": fingerprint, "build": build})
        _BUILDS[digest] = json.dumps(build)
    return json.loads(_BUILDS[digest])


def _probe(uses_cuda: bool) -> dict:
    """What torch itself says (imports torch, and starts CUDA with ``uses_cuda`` when a device is seen)."""
    import torch

    build = {"torch": str(torch.__version__), "cpu_capability": torch.backends.cpu.get_cpu_capability()}
    if not uses_cuda:
        return build
    if torch.cuda.is_available():
        build["device"] = {"cuda": torch.version.cuda, "name": torch.cuda.get_device_name()}
    else:
        build["device"] = "cpu"
    return build


# Bump when _probe's answer or the memo's layout changes, so that no older memo is read.
_MEMO_VERSION = 1
# this process's answers by fingerprint digest, as JSON (each caller gets its own copy)
_BUILDS: dict[str, str] = {}
# Env vars torch reads for what _probe asks: the kernel level, and which CUDA device is device 0 and whether one is
# seen at all; the loader's own, which could swap a library under torch.
_CPU_ENV = ("ATEN_CPU_CAPABILITY", "LD_LIBRARY_PATH", "LD_PRELOAD")
_CUDA_ENV = ("CUDA_VISIBLE_DEVICES", "CUDA_DEVICE_ORDER", "NVIDIA_VISIBLE_DEVICES", "PYTORCH_NVML_BASED_CUDA_CHECK",
             "HIP_VISIBLE_DEVICES", "ROCR_VISIBLE_DEVICES")
# /proc/cpuinfo fields that vary by core, by boot or by the second without a change of instruction set
_VOLATILE_CPUINFO = frozenset({"processor", "cpu MHz", "bogomips", "BogoMIPS", "core id", "apicid", "initial apicid",
                               "physical id", "siblings", "cpu cores"})


def _fingerprint(uses_cuda: bool) -> dict | None:
    """Everything ``_probe``'s answer can depend on, without importing torch; None when that cannot be complete.

    torch's install: the package folder (another venv, another torch) and size, mtime and inode of its version
    file, its ``_C`` extension and every library in ``torch/lib`` (``libtorch_cpu.so`` holds the kernel dispatch;
    with ``uses_cuda``, ``libtorch_cuda.so`` and, beside, the ``nvidia`` wheels' CUDA runtime libraries). The CPU:
    /proc/cpuinfo's distinct lines less the per-core and per-second fields (model, flags / Features, ...), which
    is where the kernel reports the instruction sets it enabled. The env vars above. With ``uses_cuda``: the
    NVIDIA driver's version and GPUs (/proc/driver/nvidia) and the /dev/nvidia* nodes.
    """
    spec = importlib.util.find_spec("torch")
    cpu = _cpu_identity()
    if spec is None or spec.origin is None or cpu is None:
        return None
    package = Path(spec.origin).parent
    names = ["version.py", *(p.name for p in package.glob("_C.*")), *(f"lib/{p.name}" for p in _files(package / "lib"))]
    fingerprint = {"uses_cuda": uses_cuda, "torch": str(package), "files": _stats(package, names), "cpu": cpu,
                   "env": {name: os.environ.get(name) for name in _CPU_ENV + (_CUDA_ENV if uses_cuda else ())}}
    if uses_cuda:
        gpu = _gpu_identity()
        if gpu is None:
            return None
        wheels = {root: sorted(str(p.relative_to(root)) for p in root.glob("*/lib/*"))
                  for root in _namespace_paths("nvidia")}
        fingerprint["gpu"] = gpu
        fingerprint["cuda_wheels"] = {str(root): _stats(root, names) for root, names in wheels.items()}
    return fingerprint


def _files(folder: Path) -> list[Path]:
    try:
        return sorted(p for p in folder.iterdir() if p.is_file())
    except OSError:
        return []


def _stats(root: Path, names: list[str]) -> dict[str, list[int] | None]:
    """{name: [size, mtime_ns, inode] or None when absent} of files under ``root``."""
    out = {}
    for name in names:
        try:
            st = (root / name).stat()
            out[name] = [st.st_size, st.st_mtime_ns, st.st_ino]
        except OSError:
            out[name] = None
    return out


def _namespace_paths(name: str) -> list[Path]:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return []
    return sorted(Path(p) for p in (spec.submodule_search_locations or [])) if spec is not None else []


@functools.cache
def _cpu_identity() -> str | None:
    """A digest of /proc/cpuinfo's distinct lines less the volatile fields; None where there is none to read.
    Once per process: a running process's CPU does not change."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    lines = {line.strip() for line in text.splitlines()
             if line.strip() and line.split(":", 1)[0].strip() not in _VOLATILE_CPUINFO}
    return hashlib.sha256("\n".join(sorted(lines)).encode()).hexdigest() if lines else None


def _gpu_identity() -> dict | None:
    """The NVIDIA driver version, its GPUs' information files and the /dev/nvidia* nodes; None where a GPU could be
    reached some other way than these describe (WSL's /dev/dxg, ROCm's /dev/kfd)."""
    try:
        nodes = sorted(os.listdir("/dev"))
    except OSError:
        return None
    if "dxg" in nodes or "kfd" in nodes:
        return None
    driver = Path("/proc/driver/nvidia")
    gpus = {}
    for path in sorted(driver.glob("gpus/*/information")):
        try:
            gpus[path.parent.name] = path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return None
    try:
        version = (driver / "version").read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        version = None
    except OSError:
        return None
    return {"driver": version, "gpus": gpus, "nodes": [n for n in nodes if n.startswith("nvidia")]}


def _memo_folder() -> Path | None:
    """$XDG_CACHE_HOME/normals, or $HOME/.cache/normals (an XDG_CACHE_HOME that is not absolute is ignored, as the
    XDG spec says); None without a home."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    if not os.path.isabs(base):
        try:
            base = str(Path.home() / ".cache")
        except RuntimeError:
            return None
    return Path(base) / "normals"


def _read_memo(path: Path, fingerprint: dict, uses_cuda: bool) -> dict | None:
    """The memo's build when it is one for exactly ``fingerprint``, else None (absent, torn, foreign, stale)."""
    try:
        memo = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(memo, dict) or memo.get("memo") != _MEMO_VERSION or memo.get("fingerprint") != fingerprint:
        return None
    build = memo.get("build")
    if not isinstance(build, dict) or not all(isinstance(build.get(k), str) for k in ("torch", "cpu_capability")) \
            or ("device" in build) != uses_cuda:
        return None
    return build


def _write_memo(path: Path, memo: dict) -> None:
    """Write ``memo`` whole or not at all (the store's atomic JSON write); a folder that cannot be written only
    means the next process probes again."""
    from pipeline.store import write_json_atomic

    with contextlib.suppress(OSError):
        write_json_atomic(path, memo)
