"""The die stage of a run: for each standard rod, the compensated die curve, its checks and files.

Writes ``standard_rods/<name>-die.json`` (the die curve in the standard rod's frame, with the
material and the springback figures) and ``dies/<name>-die.step`` (the die curve as a wire,
product ``<name>-die_curve``). Runs only when the study has a ``[die]`` table.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..bspline import StandardCurve
from .curve import DieCurve, best_fit_normal, compensate

DIE_SUFFIX = "-die"


def _f(value: float) -> float:
    return float(f"{value:.6f}")


def die_json(die: DieCurve, standard_name: str, press_direction: np.ndarray, checks: dict) -> dict[str, Any]:
    """The die curve file's content: the standard rod JSON's curve fields plus material, springback
    figures, press direction and checks (floats rounded for byte-identical reruns)."""
    c = die.curve
    figures = {k: (None if v is None else (_f(v) if isinstance(v, float) else v))
               for k, v in die.springback_figures().items() if k != "straight_intervals_mm"}
    figures["straight_intervals_mm"] = [[_f(a), _f(b)] for a, b in die.straight_intervals_mm]
    m = die.material
    return {
        "name": c.name,
        "standard_rod": standard_name,
        "degree": int(c.degree),
        "knots": [_f(k) for k in c.knots],
        "knot_mode": "clamped",
        "control_points": [[_f(v) for v in p] for p in c.control_points],
        "domain": [_f(c.domain[0]), _f(c.domain[1])],
        "frame": "the standard rod's frame (start point at the origin, the standard curve's chord along +z); parameter: arc length; mm",
        "units": "mm",
        "rod_diameter_mm": _f(2 * die.radius_mm),
        "length_mm": _f(c.length_mm()),
        "material": {"name": m.name, "youngs_modulus_gpa": m.youngs_modulus_gpa, "yield_strength_mpa": m.yield_strength_mpa,
                     "hardening_modulus_gpa": m.hardening_modulus_gpa, "source": m.source},
        "springback": figures,
        "press_direction": [_f(v) for v in press_direction],
        "curvature_profile": {  # every 20th sample: arc length, standard, die and released curvature
            "s_mm": [_f(v) for v in die.standard.s[::20]],
            "standard_per_mm": [_f(v) for v in die.standard.kappa[::20]],
            "die_per_mm": [_f(v) for v in die.die.kappa[::20]],
            "released_per_mm": [_f(v) for v in die.released.kappa[::20]],
        },
        "checks": checks,
    }


def run_die_stage(curves: list[StandardCurve], config: Any, *, diameter_mm: float, out_dir: Path,
                  step_schema: str = "AP242", epoch: int | None = None, progress: Any = None) -> dict[str, dict]:
    """Design, check and write the die curve of every standard rod into ``out_dir``.

    config : ``study.DieConfig``. Returns {standard rod name: die check report dict}.
    """
    from ..cad.checks import check_die_curve
    from ..cad.export import write_curve_step

    results: dict[str, dict] = {}
    for curve in curves:
        die = compensate(curve, config.material, 0.5 * diameter_mm, name=curve.name + DIE_SUFFIX)
        press = best_fit_normal(die.die.points) if config.press_direction == "auto" else np.asarray(config.press_direction, float)
        press = press / np.linalg.norm(press)
        report = check_die_curve(die.curve.name, die, press, min_draft_deg=config.min_draft_deg)
        checks = report.to_dict()
        data = die_json(die, curve.name, press, checks)
        path = out_dir / "standard_rods" / f"{die.curve.name}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        rounded = StandardCurve(die.curve.degree, np.asarray(data["knots"]), np.asarray(data["control_points"]),
                                tuple(data["domain"]), die.curve.name)
        write_curve_step(rounded, out_dir / "dies" / f"{die.curve.name}.step", die.curve.name + "_curve",
                         description=f"springback-compensated die curve of standard rod {curve.name}, {config.material.name}, rod {diameter_mm:g} mm",
                         step_schema=step_schema, epoch=epoch)
        results[curve.name] = checks
        if progress is not None:
            progress(1)
    return results
