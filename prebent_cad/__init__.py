"""prebent-cad: standardized pre-bent spinal rods from CT scans of rods used in past surgeries.

The public API (all lengths in millimetres):

- ``load_study(path) -> Study``: read and validate a study.toml
- ``run_study(study, out, ...) -> RunResult``: the whole method, writing OUT atomically
- ``dissimilarity(a, b) -> Dissimilarity``: start-anchored D_rms of two ordered centre-point sets
- ``dissimilarity_matrix(curves, jobs=None) -> (n, n) array``
- ``fit_standard_curve(curves, degree=3, control_points=5, knots="uniform") -> StandardFit``
- ``rod_solid(curve, diameter_mm)`` and ``check_solid(solid)``: the CAD layer (build123d)
"""

__version__ = "0.1.0"

from .bspline import StandardCurve  # noqa: E402
from .clustering import cluster, dissimilarity_matrix, rods_vs_tolerance  # noqa: E402
from .errors import StudyError  # noqa: E402
from .pipeline import run_study  # noqa: E402
from .registration import Dissimilarity, dissimilarity  # noqa: E402
from .standard import StandardFit, fit_standard_curve  # noqa: E402
from .study import Study, load_study  # noqa: E402


def rod_solid(curve, diameter_mm, **kwargs):
    """Swept solid of a rod (build123d.Solid); see prebent_cad.cad.rod_solid."""
    from .cad import rod_solid as _rod_solid

    return _rod_solid(curve, diameter_mm, **kwargs)


def check_solid(solid, **kwargs):
    """CAD checks of a rod solid (CheckReport); see prebent_cad.cad.check_solid."""
    from .cad import check_solid as _check_solid

    return _check_solid(solid, **kwargs)


__all__ = [
    "StandardCurve", "StudyError", "Study", "load_study", "run_study", "dissimilarity",
    "Dissimilarity", "dissimilarity_matrix", "cluster", "rods_vs_tolerance", "fit_standard_curve",
    "StandardFit", "rod_solid", "check_solid", "__version__",
]
