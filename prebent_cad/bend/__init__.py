"""CNC bend programs (LRA / YBC) of the standard rods: the program from the standard curve with
springback per bend (program.py), the formed rod it makes (simulate.py), its checks (checks.py)
and the run's bend stage and files (stage.py). Runs only when the study has a ``[bend]`` table.

``plan(curve, material, rod_radius_mm=, die_radius_mm=, pitch_mm=) -> BendProgram``;
``formed_rod(feed, rotation, released_angle, released_radius, start_mm=, start_tangent=, reference=)``.
The springback model is the die stage's (:mod:`prebent_cad.die.springback`).
"""

from .program import CONVENTIONS, BendProgram, default_die_radius_mm, plan, released_radius_mm
from .simulate import deviation_mm, formed_rod

__all__ = ["BendProgram", "CONVENTIONS", "default_die_radius_mm", "deviation_mm", "formed_rod", "plan", "released_radius_mm"]
