"""The die stage of a run: for each standard rod, the compensated die curve, the die pair, their
checks and files.

Writes ``standard_rods/<name>-die.json`` (the die curve in the standard rod's frame, with the
material, the springback figures, the die pair's press frame and block, and the checks),
``dies/<name>-die.step`` (the die curve as a wire, product ``<name>-die_curve``) and the die
halves ``dies/<name>-upper.step`` / ``dies/<name>-lower.step`` (products ``<name>-upper`` /
``<name>-lower``, press frame) with their ``.stl`` / ``.glb``. Runs only when the study has a
``[die]`` table.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..bspline import StandardCurve
from .curve import DieCurve, best_fit_normal, compensate, verify
from .springback import Material

HALVES = ("upper", "lower")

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
        "material": m.to_dict(),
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


def pair_json(pair: Any, config: Any) -> dict[str, Any]:
    """The die pair's entry in the die JSON: press frame, block, groove, volumes (rounded)."""
    return {
        "frame": "press frame: x, y, z rows in the rod frame (z = press direction, upper half on +z), origin = die curve start (rod frame); press = (rod - origin) @ rows^T; mm",
        "press_frame_rows": [[_f(v) for v in row] for row in pair.frame.rotation],
        "press_frame_origin_mm": [_f(v) for v in pair.frame.origin_mm],
        "block_min_mm": [_f(v) for v in pair.lo_mm],
        "block_max_mm": [_f(v) for v in pair.hi_mm],
        "block_margin_mm": config.block_margin_mm,
        "clearance_mm": config.clearance_mm,
        "groove_radius_mm": _f(pair.groove_radius_mm),
        "groove_exits": [{"length_mm": _f(e.length_mm), "face": f"{'-+'[e.side > 0]}{'xyz'[e.axis]}"} for e in pair.exits],
        "volumes_mm3": {"block": round(pair.block_volume_mm3, 3), "upper": round(pair.volumes_mm3[0], 3),
                        "lower": round(pair.volumes_mm3[1], 3), "groove_expected": round(pair.groove_volume_mm3, 3)},
        "files": {h: f"dies/{pair.name}-{h}.step" for h in HALVES},
    }


def _pair_report(name: str, die: DieCurve, press: np.ndarray, config: Any, diameter_mm: float,
                 out_dir: Path, step_schema: str, epoch: int | None):
    """Build, check and write the die pair of one standard rod. Returns (checks, pair or None)."""
    from ..cad import kernel
    from ..cad.checks import Check, check_die_pair, die_meshes
    from ..cad.export import write_die_half
    from .blocks import build_die_pair

    try:
        pair = build_die_pair(die.curve, press, 0.5 * diameter_mm, clearance_mm=config.clearance_mm,
                              block_margin_mm=config.block_margin_mm, name=name)
    except (kernel.SweepError, RuntimeError) as exc:
        return [Check("die_pair", False, f"no die pair: {exc}")], None
    if len(pair.halves) != 2:
        return [Check("die_pair", False, f"the parting surface split the block into {len(pair.halves)} solid(s), not 2")], pair
    # one mesh per half: the mesh checks' and the files' (STL, GLB, the report's 3D view, which
    # embeds them): the groove at half the clearance, the parting and block faces coarser
    meshes, manifolds = die_meshes(*pair.halves, pair)
    # the run leaves out BRepAlgoAPI_Check's self-intersection test (seconds per half; `prebent
    # check dies/<name>-upper.step` runs it); the check's detail says so
    report = check_die_pair(name, *pair.halves, pair, min_draft_deg=config.min_draft_deg, meshes=meshes, manifolds=manifolds,
                            self_intersection=False)
    for half, shape, mesh in zip(HALVES, pair.halves, meshes):
        write_die_half(shape, mesh, out_dir / "dies", f"{name}-{half}",
                       description=f"{half} die half of standard rod {name}, {config.material.name}, rod {diameter_mm:g} mm, "
                                   f"clearance {config.clearance_mm:g} mm; press frame (z = press direction)",
                       step_schema=step_schema, epoch=epoch)
    return list(report.checks), pair


def run_die_stage(curves: list[StandardCurve], config: Any, *, diameter_mm: float, out_dir: Path,
                  step_schema: str = "AP242", epoch: int | None = None, progress: Any = None,
                  die_pair: bool = True, jobs: int | None = None) -> dict[str, dict]:
    """Design, check and write the die curve and die pair of every standard rod into ``out_dir``.

    config : ``study.DieConfig``. Returns {standard rod name: die check report dict} (the die
    curve's checks followed by the die pair's), in the order of ``curves``. ``die_pair=False``:
    the die curves only (their files and checks; for tests of the curve stage, the pair takes
    most of the time). ``jobs``: joblib worker processes sharing the rods (None or 1: this
    process; -1: all cores); a rod's files and checks are its own, the same either way.
    """
    args = dict(config=config, diameter_mm=diameter_mm, out_dir=out_dir, step_schema=step_schema, epoch=epoch, die_pair=die_pair)
    if jobs in (None, 1) or len(curves) < 2:
        chunks = [[curve] for curve in curves]
        reports = (_die_rods(chunk, args) for chunk in chunks)
    else:
        from joblib import Parallel, delayed, effective_n_jobs

        # One task per worker, a run of consecutive rods each: after a task loky restarts a
        # worker whose memory grew by more than 300 MB since its first one (a die pair's
        # OCCT and mesh memory does), and the new worker pays the OCP import again.
        workers = min(effective_n_jobs(jobs), len(curves))
        bounds = np.linspace(0, len(curves), workers + 1).round().astype(int)
        chunks = [curves[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
        reports = Parallel(n_jobs=workers, return_as="generator")(delayed(_die_rods)(chunk, args) for chunk in chunks)
    results: dict[str, dict] = {}
    for chunk, chunk_reports in zip(chunks, reports):
        for curve, checks in zip(chunk, chunk_reports):
            results[curve.name] = checks
        if progress is not None:
            progress(len(chunk))
    return results


def _die_rods(curves: list[StandardCurve], args: dict) -> list[dict]:
    """:func:`die_rod` of each curve, in order (one worker's share of ``run_die_stage``)."""
    return [die_rod(curve, **args) for curve in curves]


def die_rod(curve: StandardCurve, *, config: Any, diameter_mm: float, out_dir: Path, step_schema: str,
            epoch: int | None, die_pair: bool) -> dict:
    """The die stage of one standard rod (``run_die_stage``): its die curve, die pair, checks and
    files. Returns the die check report dict."""
    from ..cad.checks import CheckReport, check_die_curve
    from ..cad.export import write_curve_step
    from .correct import sensitivity

    # the die follows the standard curve as published in standard_rods/<name>.json (6 decimals)
    curve = StandardCurve(curve.degree, np.array([_f(k) for k in curve.knots]),
                          np.array([[_f(v) for v in p] for p in curve.control_points]),
                          (_f(curve.domain[0]), _f(curve.domain[1])), curve.name)
    die = compensate(curve, config.material, 0.5 * diameter_mm, name=curve.name + DIE_SUFFIX)
    press = best_fit_normal(die.die.points) if config.press_direction == "auto" else np.asarray(config.press_direction, float)
    press = press / np.linalg.norm(press)
    press = np.array([_f(v) for v in press])  # as published in the die JSON
    curve_report = check_die_curve(die.curve.name, die, press, min_draft_deg=config.min_draft_deg)
    # the pair is built on the die curve as published (rounded), as `prebent check` rebuilds it
    data = die_json(die, curve.name, press, {}, config.min_draft_deg)
    rounded = StandardCurve(die.curve.degree, np.asarray(data["knots"]), np.asarray(data["control_points"]),
                            tuple(data["domain"]), die.curve.name)
    published = DieCurve(rounded, die.material, die.radius_mm, die.standard, die.die, die.released,
                         die.straight_intervals_mm, die.fit_max_mm, die.release_max_mm)
    pair_checks, pair = ((), None) if not die_pair else _pair_report(curve.name, published, press, config, diameter_mm,
                                                                    out_dir, step_schema, epoch)
    report = CheckReport(die.curve.name, tuple(curve_report.checks) + tuple(pair_checks),
                         curve_report.min_bend_radius_mm, curve_report.min_bend_position_mm, None)
    checks = report.to_dict()
    data["checks"] = checks
    data["clearance_mm"] = config.clearance_mm
    data["block_margin_mm"] = config.block_margin_mm
    if pair is not None and len(pair.halves) == 2:
        data["die_pair"] = pair_json(pair, config)
    data["sensitivity"] = sensitivity(rounded, curve, config.material, 0.5 * diameter_mm)
    path = out_dir / "standard_rods" / f"{die.curve.name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    write_curve_step(rounded, out_dir / "dies" / f"{die.curve.name}.step", die.curve.name + "_curve",
                     description=f"springback-compensated die curve of standard rod {curve.name}, {config.material.name}, rod {diameter_mm:g} mm",
                     step_schema=step_schema, epoch=epoch)
    return checks


def check_die_file(path: Path) -> Any:
    """``prebent check`` on a die: ``standard_rods/<name>-die.json`` or ``dies/<name>-die.step``.

    The die curve is read from the file (for a STEP: its B-spline edge, which must match the JSON
    beside the run's standard rods), the standard curve from ``standard_rods/<standard_rod>.json``
    and the material and press direction from the die JSON; then the die checks run again.
    Bad input raises ``StudyError``. Returns a ``CheckReport``.
    """
    from ..cad import kernel
    from ..cad.checks import check_die_curve
    from ..cad.export import read_step_file
    from ..errors import StudyError

    path = Path(path)
    if path.suffix.lower() in (".step", ".stp"):
        json_path = path.parent.parent / "standard_rods" / f"{path.stem}.json"
        if not json_path.is_file():
            raise StudyError(path, None, f"a die STEP is checked with its die JSON, not found: {json_path}")
        contents = read_step_file(path)
        edges = [e for s in contents.shapes for e in kernel.subshapes(s, "edge")]
        splines = [kernel.edge_bspline(e) for e in edges]
        if len(edges) != 1 or splines[0] is None:
            raise StudyError(path, None, f"expected the die curve as one B-spline edge, found {len(edges)} edge(s)")
        step_points = kernel.edge_points_mm(edges[0], 200)
    else:
        json_path, step_points = path, None
    die_curve = StandardCurve.load(json_path)
    data, config, diameter, standard_name = read_die_settings(json_path)
    material, press = config.material, np.asarray(config.press_direction)
    if step_points is not None:
        ts = np.linspace(*die_curve.domain, 200)
        gap = float(np.linalg.norm(step_points - die_curve(ts), axis=1).max())
        if gap > 1e-3:
            raise StudyError(path, None, f"the STEP curve differs from {json_path.name} by {gap:.3g} mm")
    standard = StandardCurve.load(json_path.parent / f"{standard_name}.json")
    die = verify(die_curve, standard, material, 0.5 * diameter)
    return check_die_curve(die_curve.name, die, press, min_draft_deg=config.min_draft_deg)


def check_die_half_file(path: Path) -> Any:
    """``prebent check dies/<name>-upper.step`` (or ``-lower``): the die pair checks on the two
    half STEP files beside each other, against the design rebuilt from ``standard_rods/<name>-die.json``
    (die curve, press direction, rod diameter, clearance and margin; the parting surface and the
    block follow from them). Bad input raises ``StudyError``. Returns a ``CheckReport``.
    """
    from ..cad import kernel
    from ..cad.checks import check_die_pair
    from ..cad.export import read_step_file
    from ..errors import StudyError
    from .blocks import build_die_pair

    path = Path(path)
    name, _, _ = path.stem.rpartition("-")
    json_path = path.parent.parent / "standard_rods" / f"{name}{DIE_SUFFIX}.json"
    if not json_path.is_file():
        raise StudyError(path, None, f"a die half is checked with its die JSON, not found: {json_path}")
    data, config, diameter, _ = read_die_settings(json_path)
    press, radius = np.asarray(config.press_direction), 0.5 * diameter
    clearance, margin = config.clearance_mm, config.block_margin_mm
    try:
        block = np.asarray([data["die_pair"]["block_min_mm"], data["die_pair"]["block_max_mm"]], dtype=float).reshape(2, 3)
    except (KeyError, TypeError, ValueError) as exc:
        raise StudyError(json_path, "die_pair.block_min_mm/block_max_mm", f"missing or invalid: {exc}") from None
    if not np.all(np.isfinite(block)):
        raise StudyError(json_path, "die_pair.block_min_mm/block_max_mm", "NaN or infinite values")
    halves = []
    for half in HALVES:
        file = path.parent / f"{name}-{half}{path.suffix}"  # the other half saved like this one (.step, .stp, .STEP)
        if not file.is_file():
            raise StudyError(path, None, f"the other die half is needed too, not found: {file}")
        contents = read_step_file(file)
        items = [(n, s) for n, s in zip(contents.names, contents.shapes) if kernel.subshapes(s, "solid")]
        if len(items) != 1 or items[0][0] != f"{name}-{half}":
            raise StudyError(file, None, f"expected one solid product named {name}-{half}, found {[n for n, _ in items]}")
        halves.append(items[0][1])
    pair = build_die_pair(StandardCurve.load(json_path), press, radius, clearance_mm=clearance, block_margin_mm=margin, name=name)
    gap = float(np.abs(np.stack([pair.lo_mm, pair.hi_mm]) - block).max())
    if gap > 1e-3:
        raise StudyError(json_path, "die_pair.block_min_mm", f"the block rebuilt from the die curve differs from the file's by {gap:.3g} mm")
    return check_die_pair(name, halves[0], halves[1], pair, min_draft_deg=config.min_draft_deg)


#: The die JSON's fields that hold a [die] table's settings: JSON field -> [die] key.
_DIE_TABLE_FIELDS = {"press_direction": "press_direction", "min_draft_deg": "min_draft_deg",
                     "clearance_mm": "clearance_mm", "block_margin_mm": "block_margin_mm"}
_MATERIAL_FIGURES = ("youngs_modulus_gpa", "yield_strength_mpa", "hardening_modulus_gpa", "elongation")


def read_die_settings(json_path: Path) -> tuple[dict, Any, float, str]:
    """A die JSON read back for ``prebent check``, validated with the rules of a study's [die]
    table (``study.load_material`` and the press direction, draft, clearance and margin), the rod
    diameter as a study's, and the standard rod's name as an id: (the JSON, a ``DieConfig``, the
    rod diameter mm, the standard rod's name). StudyError names the JSON's field."""
    from ..cad.export import _diameter_in_range
    from ..errors import StudyError
    from ..study import _check_positive, _load_die, is_safe_id, read_json

    data = read_json(json_path)
    if not isinstance(data, dict):
        raise StudyError(json_path, None, "must hold a JSON object")
    material = data.get("material")
    if not isinstance(material, dict):
        raise StudyError(json_path, "material", "missing or not a JSON object")
    for key in ("youngs_modulus_gpa", "yield_strength_mpa"):
        if key not in material:
            raise StudyError(json_path, f"material.{key}", "missing")
    table = {key: material[key] for key in _MATERIAL_FIGURES if key in material and material[key] is not None}
    table.update({key: data[field] for field, key in _DIE_TABLE_FIELDS.items() if field in data})
    if not isinstance(table.get("press_direction"), list):  # the file holds the direction used, never "auto"
        raise StudyError(json_path, "press_direction", f"must be a non-zero vector [x, y, z], got {table.get('press_direction')!r}")
    try:
        config = _load_die(table, json_path)
    except StudyError as exc:  # "die.clearance_mm" -> "clearance_mm", "die.yield_strength_mpa" -> "material.yield_strength_mpa"
        key = (exc.field or "").removeprefix("die.")
        field = f"material.{key}" if key in _MATERIAL_FIGURES else key
        raise StudyError(json_path, field, exc.reason) from None
    if not isinstance(material.get("name", ""), str):
        raise StudyError(json_path, "material.name", "must be a string")
    named = Material(material.get("name", config.material.name), config.material.youngs_modulus_gpa,
                     config.material.yield_strength_mpa, config.material.hardening_modulus_gpa,
                     str(material.get("source", "")), config.material.elongation)
    config = replace(config, material=named)
    diameter = _check_positive(json_path, "rod_diameter_mm", data.get("rod_diameter_mm"))
    _diameter_in_range(json_path, "rod_diameter_mm", diameter)
    standard_name = data.get("standard_rod")
    if not is_safe_id(standard_name):  # it names a file beside the die JSON
        raise StudyError(json_path, "standard_rod", f"must be a standard rod's name (S1, S2, ...), got {standard_name!r}")
    return data, config, diameter, standard_name
