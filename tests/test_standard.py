"""The standard-curve fit's choice of start parameter against the exhaustive search."""

import pytest

from prebent_cad import fit_standard_curve
from prebent_cad.bspline import fit_bspline
from prebent_cad.curves import cut_interval, order_points
from prebent_cad.standard import FIT_STEP_MM, _start_fits


def _family(rods, family):
    return [cut_interval(order_points(r.points, r.sacral_point), r.sacral_point, r.t10_point).points
            for r in rods if r.family == family]


@pytest.mark.parametrize("family", [0, 2])
def test_fit_is_within_half_a_percent_of_the_exhaustive_start_search(demo_rods, family):
    """The exhaustive search (a full fit on the 1 mm samples for each of the nine candidate
    start parameters, the best converged one kept) against the fit, which searches the
    candidates on the 4 mm samples and fits the 1 mm samples once."""
    curves = _family(demo_rods, family)
    fit = fit_standard_curve(curves)
    exhaustive = [(not f.converged, f.rms_mm) for _, f in _start_fits(fit.aligned, FIT_STEP_MM, degree=3,
                                                                    control_points=5, knots="uniform",
                                                                    rel_tolerance=1e-6, max_iterations=200)]
    best = min(exhaustive)
    assert not best[0] and fit.converged
    assert fit.rms_mm <= best[1] * 1.005


def test_fit_rms_is_that_of_its_start_parameter(demo_rods):
    """The reported RMS is the full fit's at the chosen start parameter (not the search's).

    The run's full fit starts from the search's curve, this one from the principal axis: both
    stop where the RMS changes by less than rel_tolerance (1e-6) per round."""
    curves = _family(demo_rods, 1)
    fit = fit_standard_curve(curves)
    from prebent_cad.standard import _stacked_samples

    points, starts = _stacked_samples(fit.aligned, FIT_STEP_MM)
    again = fit_bspline(points, start_points=starts, start_parameter=fit.curve.domain[0])
    assert fit.rms_mm == pytest.approx(again.rms_mm, rel=1e-6)
    assert fit.rms_mm != pytest.approx(fit_standard_curve(curves[:-1]).rms_mm, rel=1e-4)  # the check can fail
