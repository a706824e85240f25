"""How far the post-op centre line can be off over a bridged span, by the span's length.

Over a bridged span (no clean section: inside tulip heads, connectors) the post-op extraction
takes the smoothing spline of the clean sections' centroids (``centreline.postop``, its
``SMOOTHING``). This script measures that spline's error on the demo families' true curves
(``prebent_cad.testing.synthetic.make_cohort``, 10 rods), with stations every 1 mm, tulip heads
hiding 17 mm every 25-40 mm, centroid noise 0.04 mm (the clean fit's RMS on the phantoms), and
one more stretch of 5-90 mm hidden at a random place (40 trials per rod). The error is the
largest distance from the true axis inside the hidden run that holds that stretch (tulips next
to it merged in), binned by that run's length. It is what ``MAX_BRIDGED_SPAN_MM`` (the
post-op warning) rests on.

Run: ``python benchmarks/postop_bridging.py`` (a few seconds).
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import make_smoothing_spline

from prebent_cad.centreline.postop import MAX_BRIDGED_SPAN_MM, SMOOTHING
from prebent_cad.curves import arc_length, resample
from prebent_cad.testing.synthetic import make_cohort

TULIP_MM = 17.0
NOISE_MM = 0.04
BINS_MM = ((0, 20), (20, 30), (30, 40), (40, 50), (50, 60), (60, 80), (80, 120))


def bridging_errors(seed: int = 2, rods: int = 10, trials: int = 40) -> np.ndarray:
    """(k, 2): the hidden run's length mm and the spline's largest error in it mm, per trial."""
    rng = np.random.default_rng(seed)
    cohort = make_cohort(seed=11, landmark_noise_mm=0.0, point_noise_mm=0.0, random_pose=False)[::2][:rods]
    rows = []
    for rod in cohort:
        pts = resample(rod.true_curve, 1.0)
        s = arc_length(pts)
        for _ in range(trials):
            clean = np.ones(len(s), bool)
            centre, spacing = rng.uniform(0, 20), rng.uniform(25, 40)
            while centre < s[-1]:
                clean &= np.abs(s - centre) >= 0.5 * TULIP_MM
                centre += spacing + rng.uniform(-2, 2)
            length = rng.uniform(5, 90)
            start = rng.uniform(40, s[-1] - 40 - length)
            clean &= ~((s > start) & (s < start + length))
            lo = hi = int(np.searchsorted(s, start + 0.5 * length))
            while lo > 0 and not clean[lo - 1]:
                lo -= 1
            while hi < len(s) - 1 and not clean[hi + 1]:
                hi += 1
            noisy = pts + rng.normal(0, NOISE_MM, pts.shape)
            fit = make_smoothing_spline(s[clean], noisy[clean], lam=SMOOTHING, axis=0)(s)
            run = slice(lo, hi + 1)
            rows.append((s[hi] - s[lo] + 2.0, np.linalg.norm(fit[run] - pts[run], axis=1).max()))
    return np.array(rows)


def main() -> None:
    rows = bridging_errors()
    print(f"bridging error of the clean sections' spline (MAX_BRIDGED_SPAN_MM = {MAX_BRIDGED_SPAN_MM:g} mm)")
    for lo, hi in BINS_MM:
        e = rows[(rows[:, 0] >= lo) & (rows[:, 0] < hi), 1]
        if len(e):
            print(f"span {lo:3d}-{hi:3d} mm ({len(e):3d} trials): error median {np.median(e):.3f}, "
                  f"90 % {np.quantile(e, 0.9):.3f}, max {e.max():.3f} mm")


if __name__ == "__main__":
    main()
