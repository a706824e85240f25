"""Dissimilarity matrix (parallel), complete-linkage clustering, the cut, rods vs tolerance (section 3.4)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from joblib import Parallel, delayed
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.distance import squareform

from .registration import PreparedCurve, align_prepared, prepare_curve


#: Sources aligned at once against one target (bounds the memory of a batch to ~100 MB).
_BATCH = 256


def _target_rows(prepared: Sequence[PreparedCurve], order: np.ndarray, rows: Sequence[int]):
    """D of every pair (target = order[p], sources = order[p+1:]) for the given positions p."""
    out = []
    for p in rows:
        target = prepared[order[p]]
        later = order[p + 1:]
        for b in range(0, len(later), _BATCH):
            chunk = later[b: b + _BATCH]
            _, rms, _ = align_prepared(target, [prepared[q] for q in chunk])
            out.extend((int(order[p]), int(q), float(d)) for q, d in zip(chunk, rms))
    return out


def dissimilarity_matrix(curves: Sequence[np.ndarray], jobs: int | None = None,
                         progress: Callable[[int], None] | None = None) -> np.ndarray:
    """Symmetric (n, n) matrix of D_rms mm with a zero diagonal.

    Parameters
    ----------
    curves : n arrays (N_i, 3) mm of ordered centre points from the start point (I_e only).
    jobs : joblib workers (None: 1; -1: all cores). Run inside
        ``joblib.parallel_config(backend="dask")`` to spread it over a Dask cluster.
    progress : called with the number of pairs finished, block by block.

    Each rod is resampled once; each target (the longer chord of a pair) is then aligned with
    all its sources in one batch (:func:`prebent_cad.registration.align_prepared`).
    """
    n = len(curves)
    prepared = [prepare_curve(c) for c in curves]
    # Targets in order of descending chord (ties: input order): every later rod is a source.
    order = np.array(sorted(range(n), key=lambda i: (-prepared[i].chord_mm, i)), dtype=int)
    workers = jobs if jobs and jobs > 0 else (1 if not jobs else -1)
    blocks = max(1, min(n - 1, 8 * (2 if workers == -1 else workers)))
    # Interleave target positions so that blocks hold similar numbers of pairs.
    rows = [list(range(b, n - 1, blocks)) for b in range(blocks)]
    matrix = np.zeros((n, n))
    parallel = Parallel(n_jobs=workers, return_as="generator")
    for result in parallel(delayed(_target_rows)(prepared, order, r) for r in rows if r):
        for i, j, d in result:
            matrix[i, j] = matrix[j, i] = d
        if progress:
            progress(len(result))
    return matrix


@dataclass(frozen=True)
class Clustering:
    """Complete-linkage clusters of a dissimilarity matrix, cut at a tolerance."""

    labels: np.ndarray  #: (n,) cluster number 1..k of each rod (1 = largest)
    linkage: np.ndarray  #: (n-1, 4) scipy linkage matrix
    tolerance_mm: float

    @property
    def count(self) -> int:
        return int(self.labels.max())

    def members(self, cluster: int) -> np.ndarray:
        return np.flatnonzero(self.labels == cluster)


def cluster(matrix: np.ndarray, tolerance_mm: float, ids: Sequence[str] | None = None) -> Clustering:
    """Complete linkage on D, cut so that no two rods of a cluster are more than
    ``tolerance_mm`` apart (inclusive). Clusters are numbered 1..k by descending size,
    ties by their first member's id.
    """
    n = len(matrix)
    ids = list(ids) if ids is not None else [f"{i:09d}" for i in range(n)]
    z = linkage(squareform(matrix, checks=False), method="complete")
    raw = fcluster(z, t=tolerance_mm, criterion="distance")
    groups = [np.flatnonzero(raw == c) for c in np.unique(raw)]
    groups.sort(key=lambda g: (-len(g), min(ids[i] for i in g)))
    labels = np.zeros(n, dtype=int)
    for number, g in enumerate(groups, start=1):
        labels[g] = number
    return Clustering(labels, z, float(tolerance_mm))


def rods_vs_tolerance(z: np.ndarray, n: int, min_cluster_size: int = 2) -> list[tuple[float, int, int]]:
    """How many clusters and standard rods each tolerance gives.

    Returns (tolerance_mm, clusters, standard rods) at every linkage height (the counts hold
    from that height up to the next), starting at 0 mm.
    """
    heights = np.concatenate([[0.0], np.unique(z[:, 2])])
    out = []
    for h in heights:
        raw = fcluster(z, t=h, criterion="distance")
        sizes = np.bincount(raw)[1:]
        out.append((float(h), int(len(sizes)), int(np.sum(sizes >= min_cluster_size))))
    return out
