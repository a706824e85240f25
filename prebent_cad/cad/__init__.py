"""CAD layer: exact kernel B-spline, swept rod solid, release checks, deterministic exports.

Public API (mm throughout, the rod's own frame):
``rod_solid``, ``check_solid``, ``CheckReport``, ``export_standard_rod``, ``export_standard_rods``
(the run's CAD stage), ``export_assembly``, ``check_path``, ``check_command``.
"""

from .checks import Check, CheckReport, check_solid
from .export import check_command, check_path, export_assembly, export_standard_rod, export_standard_rods
from .rod import build_rod, rod_solid

__all__ = [
    "Check",
    "CheckReport",
    "build_rod",
    "check_command",
    "check_path",
    "check_solid",
    "export_assembly",
    "export_standard_rod",
    "export_standard_rods",
    "rod_solid",
]
