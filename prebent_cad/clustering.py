"""Dissimilarity matrix (parallel), complete-linkage clustering, the cut, rods vs tolerance (section 3.4)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from joblib import Parallel, delayed
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.distance import squareform

from .registration import dissimilarity


def _row_block(curves: Sequence[np.ndarray], rows: Sequence[int]) -> list[tuple[int, int, float]]:
    out = []
    for i in rows:
        for j in range(i + 1, len(curves)):
            out.append((i, j, dissimilarity(curves[i], curves[j]).rms_mm))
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
    """
    n = len(curves)
    curves = [np.ascontiguousarray(c, dtype=float) for c in curves]
    # Interleave rows so that blocks have similar numbers of pairs.
    blocks = max(1, min(n - 1, 4 * (jobs if jobs and jobs > 0 else 2)))
    rows = [list(range(b, n - 1, blocks)) for b in range(blocks)]
    matrix = np.zeros((n, n))
    parallel = Parallel(n_jobs=jobs or 1, return_as="generator")
    for result in parallel(delayed(_row_block)(curves, r) for r in rows):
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
