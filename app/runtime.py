"""Taichi initialisation (the only place that calls ``ti.init``)."""
from __future__ import annotations

import os
import sys

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # otherwise ti.init tries the network
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

_state = {"key": None, "arch": None, "generation": 0}  # generation: how many times ti.init ran
# Taichi's offline cache keeps at most 100 MB by default and then drops the least recently used quarter. The test
# suite's kernel variants fill ~90 MB, so after `make test` the demo's and the bench's kernels would be dropped
# and compiled again (docs/performance.md). Our directory may hold this much instead.
OFFLINE_CACHE_BYTES = 1 << 30


def init_taichi(arch: str = "cpu", precision: str = "f64", quiet: bool = True, threads: int | None = None) -> str:
    """Initialise Taichi once per (arch, precision, threads); returns the arch actually used. ``threads``: the
    CPU backend's thread count (default: Taichi's, all cores).

    ``gpu`` tries cuda, then vulkan, then cpu with a warning (never ``ti.gpu``: it segfaults on machines
    without a GPU). Kernel compilation is cached across runs (Taichi's offline cache).
    """
    key = (arch, precision, threads)
    if _state["key"] == key:
        return _state["arch"]
    import io
    import contextlib

    import taichi as ti

    fp = ti.f64 if precision == "f64" else ti.f32
    targets = [ti.cuda, ti.vulkan, ti.cpu] if arch == "gpu" else ti.cpu
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):  # "Starting on arch=..." goes to stdout
        # make_cpu_multithreading_loop=False: Taichi then splits a CPU range-for into tasks of the loop's
        # block_dim iterations (default 32). Its default transform hands each thread at least 512 iterations, so
        # the force pass's loop over a few chunks of integration points ran on one thread (measured here).
        # Taichi 1.7.4's offline-cache key leaves that option out (a kernel cached under the default ran serially
        # here after the change), so our kernels get a cache directory of their own.
        cache = os.environ.get("TI_OFFLINE_CACHE_FILE_PATH") or os.path.join(
            os.path.expanduser("~"), ".cache", "taichi", "ticache-fuzzy-mtled")
        ti.init(arch=targets, default_fp=fp, offline_cache=True, offline_cache_file_path=cache, log_level=ti.ERROR,
                random_seed=0, make_cpu_multithreading_loop=False, offline_cache_max_size_of_files=OFFLINE_CACHE_BYTES,
                **({} if threads is None else {"cpu_max_num_threads": int(threads)}))
    used = str(ti.lang.impl.current_cfg().arch).split(".")[-1]
    if arch == "gpu" and used in ("x64", "arm64"):
        print("warning: no CUDA or Vulkan device found; running on the CPU", file=sys.stderr)
    _state.update(key=key, arch=used, generation=_state["generation"] + 1)
    return used


def generation() -> int:
    """How many times :func:`init_taichi` has (re)initialised Taichi: fields from an earlier one are gone."""
    return _state["generation"]


def on_gpu() -> bool:
    """Whether Taichi runs on a GPU (CUDA or Vulkan): the contact points are then swept colour by colour
    (taichi_kernels/system.py: contact_colours), not in the CPU's nested-dissection blocks."""
    return _state["arch"] not in (None, "x64", "arm64")


def solve_settings(solver: dict):
    """The case file's resolved ``[solver]`` section as relax.SolveSettings for this process's Taichi (on a GPU the
    contact colours are built for its colour sweep)."""
    from fuzzy_mtled.taichi_kernels.relax import SolveSettings

    return SolveSettings(tolerance=float(solver["tolerance"]), consecutive=int(solver["consecutive"]),
                         max_steps=int(solver["max_steps"]), ramp_steps=int(solver["ramp_steps"]),
                         precision=str(solver["precision"]), colour_contact=on_gpu())
