"""A collection of N flows canonical -> shape: Dask LocalCluster tasks against one run after the other.

The same N run configs (sphere -> rounded_box, blob, bar, figure_rest by default: laptop-size built-in genus-0
shapes; the collection config's reconstruction) are trained twice into fresh temporary folders:

* ``sequential``: :func:`efis_nb.runs.jobs.run_morph` of each task in this process, one after the other
  (one torch thread, as the laptop preset trains);
* ``local_cluster``: :func:`efis_nb.runs.collection.run_collection` on an embedded LocalCluster of
  ``--workers`` worker processes (one torch thread each), cluster start-up included (also timed alone).

Prints the wall times and their ratio and writes benchmarks/results/collection.json. Each phase takes
minutes, so the two are timed once each, one after the other (not in turns): on a shared machine read
the ratio with the machine's load in mind.

    python benchmarks/bench_collection.py [--n 4] [--workers 2] [--preset laptop] [--steps S]
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from _common import machine_info, save

ROOT = Path(__file__).resolve().parents[1]
SHAPES = ["rounded_box", "blob", "bar", "figure_rest"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4, help="number of shapes (at most 4)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--preset", default="laptop", choices=("ci", "laptop", "paper"))
    ap.add_argument("--steps", type=int, help="override the preset's training steps")
    args = ap.parse_args()
    os.environ["EFIS_PROGRESS"] = "0"
    import torch

    from efis_nb.runs.collection import load_collection_config, local_cluster, run_collection
    from efis_nb.runs.config import RunConfig
    from efis_nb.runs.jobs import run_morph

    data = {"name": "bench", "canonical": "sphere", "shapes": SHAPES[:args.n], "preset": args.preset,
            "train": {} if args.steps is None else {"steps": args.steps},
            "reconstruction": {"times": [0.0, 0.5, 1.0], "res": 48, "modes": ["forw", "backw"]}}
    cc = load_collection_config(data)
    load = {"start": os.getloadavg()}
    tmp = Path(tempfile.mkdtemp(prefix="efis_bench_collection_"))
    try:
        torch.set_num_threads(1)
        t = time.perf_counter()
        for name, run in cc.tasks.items():
            run_morph(RunConfig.from_dict(run, where=name), tmp / "seq" / name)
        t_seq = time.perf_counter() - t
        load["after_sequential"] = os.getloadavg()

        t = time.perf_counter()
        cluster = local_cluster(args.workers)
        t_start = time.perf_counter() - t
        cluster.close()
        t = time.perf_counter()
        index = run_collection(data, tmp / "par", workers=args.workers, progress=False)
        t_par = time.perf_counter() - t
        assert not index["failed"], index["failed"]
        load["after_cluster"] = os.getloadavg()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    result = {"machine": machine_info(), "n": args.n, "workers": args.workers, "preset": args.preset,
              "steps": cc.tasks[next(iter(cc.tasks))].get("train", {}).get("steps"),
              "sequential_s": t_seq, "local_cluster_s": t_par, "cluster_startup_s": t_start,
              "ratio_sequential_over_cluster": t_seq / t_par, "load_average_1_5_15min": load}
    save("collection", result)
    print(f"| N | workers | sequential | LocalCluster (start-up) | sequential / LocalCluster |\n|---|---|---|---|---|\n"
          f"| {args.n} | {args.workers} | {t_seq:.1f} s | {t_par:.1f} s ({t_start:.1f} s) | "
          f"{t_seq / t_par:.2f}x |\nload averages (1, 5, 15 min): {load}")


if __name__ == "__main__":
    main()
