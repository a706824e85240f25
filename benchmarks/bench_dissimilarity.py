"""Time D_rms per pair against trimesh's ICP used as a start-anchored, rotation-only ICP.

Prints the median time per pair of
  * prebent_cad.dissimilarity(a, b) called once per pair,
  * prebent_cad.dissimilarity_matrix (batched: one target against all its sources), per pair,
  * trimesh.registration.icp on the same pairs (start points moved to the origin, no
    translation, no scaling; closest points to the target's samples), per pair,
and the time and peak memory of dissimilarity_matrix for N rods on the given cores.

Usage: python benchmarks/bench_dissimilarity.py [--pairs 200] [--rods 200] [--jobs 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import time

import numpy as np

from prebent_cad import dissimilarity, dissimilarity_matrix, synthetic
from prebent_cad.curves import cut_interval, order_points, resample


def cohort_intervals(n_rods: int, seed: int) -> list[np.ndarray]:
    patients = [(f"P{i:04d}", i % 5, (i + (i % 7 == 0)) % 5) for i in range((n_rods + 1) // 2)]
    rods = synthetic.make_cohort(patients, seed=seed)[:n_rods]
    # about 300 points per curve, as in the issue
    return [resample(cut_interval(order_points(r.points, r.sacral_point), r.sacral_point, r.t10_point).points, 0.95)
            for r in rods]


def trimesh_pair(a: np.ndarray, b: np.ndarray) -> float:
    import trimesh.registration as reg

    src, tgt = (a, b) if np.linalg.norm(a[-1] - a[0]) < np.linalg.norm(b[-1] - b[0]) else (b, a)
    _, moved, cost = reg.icp(src - src[0], tgt - tgt[0], initial=np.eye(4), threshold=1e-6,
                             max_iterations=50, reflection=False, translation=False, scale=False)
    return float(np.sqrt(cost))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--rods", type=int, default=200)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    curves = cohort_intervals(60, seed=1)
    rng = np.random.default_rng(0)
    pairs = [tuple(rng.choice(len(curves), 2, replace=False)) for _ in range(args.pairs)]
    print(f"points per curve: median {int(np.median([len(c) for c in curves]))}")

    def per_pair(fn):
        times = []
        for i, j in pairs:
            t = time.perf_counter()
            fn(curves[i], curves[j])
            times.append(time.perf_counter() - t)
        return statistics.median(times)

    ours = per_pair(lambda a, b: dissimilarity(a, b))
    theirs = per_pair(trimesh_pair)
    t = time.perf_counter()
    dissimilarity_matrix(curves, jobs=1)
    batched = (time.perf_counter() - t) / (len(curves) * (len(curves) - 1) / 2)
    print(f"{'method':<52}{'per pair':>12}")
    print(f"{'prebent_cad.dissimilarity (one call per pair)':<52}{ours * 1e6:>9.0f} us")
    print(f"{'prebent_cad.dissimilarity_matrix, 1 core, per pair':<52}{batched * 1e6:>9.0f} us")
    print(f"{'trimesh.registration.icp, rotation only':<52}{theirs * 1e6:>9.0f} us")
    print(f"ratio trimesh / dissimilarity: {theirs / ours:.2f}; trimesh / matrix per pair: {theirs / batched:.2f}")

    big = cohort_intervals(args.rods, seed=2)
    t = time.perf_counter()
    dissimilarity_matrix(big, jobs=args.jobs)
    elapsed = time.perf_counter() - t
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    n_pairs = args.rods * (args.rods - 1) // 2
    print(f"dissimilarity_matrix: {args.rods} rods ({n_pairs} pairs) on {args.jobs} workers: {elapsed:.1f} s "
          f"({elapsed / n_pairs * 1e6:.0f} us per pair); extrapolated to 1,000 rods: {elapsed / n_pairs * 499500:.0f} s; "
          f"peak memory of this process {peak_mb:.0f} MB (workers not counted)")


if __name__ == "__main__":
    main()
