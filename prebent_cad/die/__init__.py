"""Die design: springback of the rod (springback.py), the compensated die curve (curve.py), the
stamping-die pair around it (blocks.py) and the die stage of a run (stage.py). Runs only when
the study has a ``[die]`` table.

``compensate(curve, material, radius_mm) -> DieCurve``; ``build_die_pair(die_curve,
press_direction, rod_radius_mm) -> DiePair``; ``Material``, ``PRESETS``.
"""

from .blocks import DiePair, build_die_pair
from .curve import DieCurve, compensate, release, verify
from .springback import PRESETS, Material, moment_nmm, released_curvature

__all__ = ["DieCurve", "DiePair", "Material", "PRESETS", "build_die_pair", "compensate", "moment_nmm", "release",
           "released_curvature", "verify"]
