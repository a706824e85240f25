"""Die design: springback of the rod (springback.py), the compensated die curve (curve.py) and
the die stage of a run (stage.py). Runs only when the study has a ``[die]`` table.

``compensate(curve, material, radius_mm) -> DieCurve``; ``Material``, ``PRESETS``.
"""

from .curve import DieCurve, compensate, release, verify
from .springback import PRESETS, Material, moment_nmm, released_curvature

__all__ = ["DieCurve", "Material", "PRESETS", "compensate", "moment_nmm", "release", "released_curvature", "verify"]
