"""Shared timing, peak-memory and machine-floor helpers for the benchmarks (not part of the library)."""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import time
from pathlib import Path

import torch

#: Where the scripts write their JSON (EFIS_BENCH_RESULTS overrides it, e.g. for the smoke test).
RESULTS = Path(os.environ.get("EFIS_BENCH_RESULTS") or Path(__file__).resolve().parent / "results")


def timeit_interleaved(fns: dict, repeats=7, warmup=2, self_timed=()) -> dict[str, list[float]]:
    """Wall times (s) of each function of ``fns``, timed in turns: a, b, a, b, ...; one list per key,
    entry i from turn i. For the keys in ``self_timed`` the time recorded is what the function
    returns (it times itself, as the hot floor kernels of :func:`floor_kernels` do).

    This shared virtual machine's speed drifts by up to 2x within minutes; timing the implementations
    in alternation makes each ratio compare calls made under the same conditions. Summarise with
    :func:`summary` and :func:`turn_ratio`.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            own = fn()
            ts[k].append(own if k in self_timed else time.perf_counter() - t)
    return ts


def summary(times: list[float]) -> tuple[float, float]:
    """(median, min) of a list of times."""
    return statistics.median(times), min(times)


def turn_ratio(num: list[float], den: list[float]) -> float:
    """Median over turns of num[i] / den[i]: the ratio of two implementations timed in the same turns.

    Less sensitive to the machine's drift than the ratio of the two medians (each turn's pair of calls
    ran under the same conditions); the scripts report both.
    """
    return statistics.median(a / b for a, b in zip(num, den))


def _peak_child(q, builder, args):
    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", torch.get_num_threads())))
    fn = builder(*args)
    rss_before = _rss_kb()
    fn()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss    # kB on Linux
    q.put(max(peak - rss_before, 0) / 1024.0)


def _rss_kb():
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1024


def peak_memory_mb(builder, *args, repeats=3):
    """Peak resident-memory increase (MB) of one call of the function ``builder(*args)`` returns.

    Measured in fresh spawned processes (CPU: ru_maxrss high-water mark minus the resident size just
    before the call), so earlier allocations of this process cannot hide or inflate it; the median of
    ``repeats`` children, since a single child's figure moved by up to 3x here. On CUDA use
    torch.cuda.max_memory_allocated instead (see the scripts).
    """
    ctx = mp.get_context("spawn")
    peaks = []
    for _ in range(repeats):
        q = ctx.Queue()
        p = ctx.Process(target=_peak_child, args=(q, builder, args))
        p.start()
        peaks.append(q.get())
        p.join()
    return statistics.median(peaks)


def machine_floor(width=128, n=5000, repeats=7):
    """Measured throughput of this machine for the flow's two kinds of work.

    Returns GFLOP/s of a float32 (2, n, w) x (2, w, w) batched matmul (the hidden layers' shape) and
    ns per float32 sine on a (2, n, w) tensor, each the best of ``3 * repeats`` back-to-back runs (the
    hot kernels of :func:`floor_kernels`, called once here).
    """
    kernels = floor_kernels(width, n, hot=3 * repeats)
    kernels["bmm"](), kernels["sin"]()                                    # warm-up
    gflops = bmm_flops(width, n) / kernels["bmm_hot"]() / 1e9
    ns_per_sin = kernels["sin_hot"]() / (2 * n * width) * 1e9
    return gflops, ns_per_sin


def bmm_flops(width, n):
    """FLOPs of one (2, n, w) x (2, w, w) batched matmul, the hidden layers' shape."""
    return 2 * 2 * n * width * width


def floor_kernels(width=128, n=5000, hot=5):
    """The floor's two kernels as zero-argument functions, to time in turns with the flow.

    ``bmm``: a (2, n, w) x (2, w, w) product; ``sin``: the sines of a (2, n, w) tensor (preallocated
    outputs). ``bmm_hot`` / ``sin_hot`` run the same kernel ``hot`` times back to back and return the
    fastest of those runs' times, so their operands are in cache: the strict floor, timed in the same
    turns (use the value each call returns, not its own wall time).
    """
    a, b = torch.randn(2, n, width), torch.randn(2, width, width)
    out, s = torch.empty(2, n, width), torch.empty(2, n, width)
    kernels = {"bmm": lambda: torch.bmm(a, b, out=out), "sin": lambda: torch.sin(a, out=s)}

    def hot_of(fn):
        def run():
            best = float("inf")
            for _ in range(hot):
                t = time.perf_counter()
                fn()
                best = min(best, time.perf_counter() - t)
            return best
        return run
    return {**kernels, **{f"{k}_hot": hot_of(fn) for k, fn in kernels.items()}}


def flow_cost(config, n):
    """FLOPs (multiply-adds x 2) and sines of one evaluation of psi_t for an EFISFlow config on n points."""
    flops = sines = 0
    for kept in config.resolved_masks():
        n_in, n_out = len(kept) + 1, config.dim - len(kept)
        w = config.width
        per_net = n_in * w + (config.depth - 1) * w * w + w * n_out
        flops += 2 * 2 * n * per_net
        sines += 2 * n * w * config.depth
    return flops, sines


def machine_info():
    return dict(python=platform.python_version(), torch=torch.__version__, threads=torch.get_num_threads(),
                cpu=platform.processor() or platform.machine(), cores=os.cpu_count(),
                cuda=torch.cuda.get_device_name() if torch.cuda.is_available() else None)


def save(name, payload):
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    os.replace(tmp, path)
    return path
