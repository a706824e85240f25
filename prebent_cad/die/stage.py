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
from .curve import DieCurve, best_fit_normal, compensate, verify

DIE_SUFFIX = "-die"


def _f(value: float) -> float:
    return float(f"{value:.6f}")


def die_json(die: DieCurve, standard_name: str, press_direction: np.ndarray, checks: dict, min_draft_deg: float) -> dict[str, Any]:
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
        "min_draft_deg": min_draft_deg,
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
        # the die follows the standard curve as published in standard_rods/<name>.json (6 decimals)
        curve = StandardCurve(curve.degree, np.array([_f(k) for k in curve.knots]),
                              np.array([[_f(v) for v in p] for p in curve.control_points]),
                              (_f(curve.domain[0]), _f(curve.domain[1])), curve.name)
        die = compensate(curve, config.material, 0.5 * diameter_mm, name=curve.name + DIE_SUFFIX)
        press = best_fit_normal(die.die.points) if config.press_direction == "auto" else np.asarray(config.press_direction, float)
        press = press / np.linalg.norm(press)
        report = check_die_curve(die.curve.name, die, press, min_draft_deg=config.min_draft_deg)
        checks = report.to_dict()
        data = die_json(die, curve.name, press, checks, config.min_draft_deg)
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


def check_die_file(path: Path) -> Any:
    """``prebent check`` on a die: ``standard_rods/<name>-die.json`` or ``dies/<name>-die.step``.

    The die curve is read from the file (for a STEP: its B-spline edge, which must match the JSON
    beside the run's standard rods), the standard curve from ``standard_rods/<standard_rod>.json``
    and the material and press direction from the die JSON; then the die checks run again.
    Bad input raises ``StudyError``. Returns a ``CheckReport``.
    """
    from ..cad import kernel
    from ..cad.checks import check_die_curve
    from ..errors import StudyError
    from .springback import Material

    path = Path(path)
    if path.suffix.lower() in (".step", ".stp"):
        json_path = path.parent.parent / "standard_rods" / f"{path.stem}.json"
        if not json_path.is_file():
            raise StudyError(path, None, f"a die STEP is checked with its die JSON, not found: {json_path}")
        try:
            contents = kernel.read_step(path)
        except ValueError as exc:
            raise StudyError(path, None, str(exc)) from None
        edges = [e for s in contents.shapes for e in kernel.subshapes(s, "edge")]
        splines = [kernel.edge_bspline(e) for e in edges]
        if len(edges) != 1 or splines[0] is None:
            raise StudyError(path, None, f"expected the die curve as one B-spline edge, found {len(edges)} edge(s)")
        step_points = kernel.edge_points_mm(edges[0], 200)
    else:
        json_path, step_points = path, None
    die_curve = StandardCurve.load(json_path)
    data = json.loads(json_path.read_text(encoding="utf-8"))
    try:
        m = data["material"]
        material = Material(str(m["name"]), float(m["youngs_modulus_gpa"]), float(m["yield_strength_mpa"]),
                            float(m["hardening_modulus_gpa"]), str(m.get("source", "")))
        press = np.asarray(data["press_direction"], dtype=float).reshape(3)
        diameter = float(data["rod_diameter_mm"])
        standard_name = str(data["standard_rod"])
    except (KeyError, TypeError, ValueError) as exc:
        raise StudyError(json_path, "material/press_direction/rod_diameter_mm/standard_rod", f"missing or invalid: {exc}") from None
    if step_points is not None:
        ts = np.linspace(*die_curve.domain, 200)
        gap = float(np.linalg.norm(step_points - die_curve(ts), axis=1).max())
        if gap > 1e-3:
            raise StudyError(path, None, f"the STEP curve differs from {json_path.name} by {gap:.3g} mm")
    standard = StandardCurve.load(json_path.parent / f"{standard_name}.json")
    die = verify(die_curve, standard, material, 0.5 * diameter)
    return check_die_curve(die_curve.name, die, press, min_draft_deg=float(data.get("min_draft_deg", 5.0)))
