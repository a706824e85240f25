"""The design review report: OUT/report.html and OUT/figures/*.png from an output folder.

- ``write_report(out_dir, summary) -> Path``: called by run_study on the finished (temporary)
  output folder; draws every figure and writes the page. Works with zero standard rods.
- ``rebuild_report(out_dir) -> Path``: ``prebent report OUT``; reads OUT/summary.json and the
  files beside it, rewrites report.html and figures/ without recomputing anything.

The page is self-contained and offline: styles, scripts and the 3D meshes are inlined, figures
are PNG files under figures/ referenced relatively. Same OUT in, byte-identical files out.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from . import figures, html
from ..errors import StudyError
from .inputs import ReportInputs, curvature_profile, load_inputs, read_mesh, read_summary

__all__ = ["write_report", "rebuild_report"]

FIGURES = "figures"
REPORT = "report.html"


def write_report(out_dir: Path, summary: dict) -> Path:
    """Write ``out_dir/report.html`` and ``out_dir/figures/*.png``; return the page's path.

    ``summary`` is the run's summary.json content; the other inputs (dissimilarity.csv,
    linkage.csv, intervals/ or centrelines/, standard_rods/) are read from ``out_dir``.
    A missing or malformed input raises StudyError naming the file and field.
    """
    return _write(Path(out_dir), summary)[0]


def _write(out_dir: Path, summary: dict) -> tuple[Path, list[str]]:
    """The page and the figures written (paths relative to OUT)."""
    inputs = load_inputs(out_dir, summary)
    fig_dir = out_dir / FIGURES
    fig_dir.mkdir(parents=True, exist_ok=True)
    context = _context(out_dir, inputs, fig_dir)
    page = out_dir / REPORT
    page.write_text(html.render(context), encoding="utf-8", newline="\n")
    return page, context["written"]


def rebuild_report(out_dir: Path) -> Path:
    """Rebuild report.html and figures/ of an existing output folder without recomputing.

    Figures the previous report wrote (listed in summary.json's ``files``) that this one does not
    are removed; files the tool did not write are kept. The ``files`` list is brought up to date
    so that ``prebent run --force`` keeps cleaning up. Raises StudyError when OUT or one of its
    files is missing or malformed.
    """
    out_dir = Path(out_dir)
    summary = read_summary(out_dir)
    _refuse_links(out_dir, summary)
    files = summary.get("files")
    listed = [f for f in files if isinstance(f, str)] if isinstance(files, list) else []
    before = {f for f in listed if f.startswith(FIGURES + "/") and f.endswith(".png")}
    page, written = _write(out_dir, summary)
    after = set(written)
    hashes = summary.get("file_sha256")
    hashes = {k: v for k, v in hashes.items() if isinstance(k, str)} if isinstance(hashes, dict) else None
    for rel in sorted(before - after):
        stale = out_dir / rel
        if (stale.is_file() and not stale.is_symlink() and out_dir.resolve() in stale.resolve().parents
                and hashes is not None and hashes.get(rel) == _sha256(stale)):
            stale.unlink()
    new = dict(summary)
    if isinstance(files, list):
        new["files"] = sorted(set(f for f in listed if not f.startswith(FIGURES + "/")) | after | {REPORT})
    if hashes is not None:
        kept = {k: v for k, v in hashes.items() if not k.startswith(FIGURES + "/") and k != REPORT}
        new["file_sha256"] = {**kept, **{rel: _sha256(out_dir / rel) for rel in sorted(after | {REPORT})}}
    if isinstance(new.get("failed_stage"), dict) and new["failed_stage"].get("stage") == "report":
        del new["failed_stage"]  # the page now exists
    if new != summary:
        (out_dir / "summary.json").write_text(json.dumps(new, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return page


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _refuse_links(out_dir: Path, summary: dict) -> None:
    """Every file the rebuild writes stays inside OUT: no symbolic link on the way to one."""
    names = [REPORT, "summary.json", FIGURES]
    names += [f"{FIGURES}/{n}" for n in ("planarity.png", "dendrogram.png", "dissimilarity.png", "rods_vs_tolerance.png")]
    names += [f"{FIGURES}/{name}_{kind}.png" for name in summary["standard_rods"] for kind in ("views", "curvature")]
    for rel in names:
        if (out_dir / rel).is_symlink():
            raise StudyError(out_dir / rel, None, "is a symbolic link; the report writes only inside OUT")


def _rel(out_dir: Path, path: Path) -> str:
    return path.relative_to(out_dir).as_posix()


def _context(out_dir: Path, inp: ReportInputs, fig_dir: Path) -> dict[str, Any]:
    s = inp.summary
    params = s["parameters"]
    tol = float(params["tolerance_mm"])
    rods = s["rods"]

    figs = {
        "planarity": figures.planarity_boxplot(inp.planarity, inp.labels, fig_dir / "planarity.png",
                                               whole_rod=inp.planarity_source != "intervals"),
    }
    order = figures.dendrogram(inp.linkage, inp.ids, inp.labels, tol, fig_dir / "dendrogram.png")
    if len(inp.ids) >= 2:
        figs["dendrogram"] = fig_dir / "dendrogram.png"
    figs["heatmap"] = figures.heatmap(inp.matrix, inp.ids, order, inp.labels, fig_dir / "dissimilarity.png")
    figs["rods_vs_tolerance"] = figures.rods_vs_tolerance(s["rods_vs_tolerance"], tol,
                                                          fig_dir / "rods_vs_tolerance.png")
    coverage = _coverage(s)
    if coverage:
        figs["coverage_vs_tolerance"] = figures.coverage_vs_tolerance(
            s["rods_vs_tolerance"], s.get("cover_vs_tolerance", []), tol, fig_dir / "coverage_vs_tolerance.png")
        figs["member_distances"] = figures.member_distances(
            {m: s["selection"]["methods"][m]["members_d_rms_mm"] for m in _methods(s["selection"])}, tol,
            fig_dir / "member_distances.png")

    standard = []
    for name, rod in inp.standard.items():
        entry = s["standard_rods"][name]
        fit = entry["members_fit"]
        beyond = {rid for rid, m in fit.items() if m.get("beyond_tolerance")}
        curve_pts = rod.curve.sample(400)
        views = figures.cluster_views(name, rod.aligned, curve_pts, sorted(beyond), fig_dir / f"{name}_views.png")
        checks = rod.data.get("checks") or None
        s_mm, kappa = curvature_profile(rod.curve)
        limit = params.get("min_bend_radius_mm")
        limit_label = "study minimum"
        if not limit:
            limit, limit_label = float(params.get("rod_diameter_mm", 0.0)) / 2 or None, "rod radius"
        curv = figures.curvature(name, s_mm, kappa, fig_dir / f"{name}_curvature.png",
                                 min_bend_radius_mm=checks.get("min_bend_radius_mm") if checks else None,
                                 min_bend_position_mm=checks.get("min_bend_position_mm") if checks else None,
                                 limit_radius_mm=limit, limit_label=limit_label)
        downloads = []
        for label, rel in (("STEP", f"standard_rods/{name}.step"), ("STL", f"standard_rods/{name}.stl"),
                           ("GLB", f"standard_rods/{name}.glb"), ("JSON", f"standard_rods/{name}.json")):
            if (out_dir / rel).is_file():
                downloads.append({"label": label, "href": rel, "size_kb": (out_dir / rel).stat().st_size / 1024})
        mesh = None
        if rod.mesh_path is not None:
            vertices, triangles = read_mesh(rod.mesh_path)
            mesh = html.mesh_payload(name, vertices, triangles, curve_pts, rod.aligned, beyond)
        die = _die_entry(out_dir, name, fig_dir)
        standard.append({
            "die": die,
            "name": name,
            "cluster": entry.get("cluster"),
            "colour": figures.cluster_colour(int(entry.get("cluster") or 1)),
            "length_mm": entry.get("length_mm"),
            "fit_rms_mm": entry.get("fit_rms_mm"),
            "fit_iterations": entry.get("fit_iterations"),
            "fit_converged": entry.get("fit_converged"),
            "reference_member": rod.data.get("reference_member"),
            "members": [{"id": rid, "patient": rods.get(rid, {}).get("patient", ""),
                         "side": rods.get(rid, {}).get("side", ""),
                         "rms_mm": m.get("rms_mm"), "max_mm": m.get("max_mm"), "beyond": rid in beyond}
                        for rid, m in fit.items()],
            "beyond": sorted(beyond),
            "max_deviation_mm": max((m.get("max_mm") or 0.0 for m in fit.values()), default=None),
            "views": _rel(out_dir, views),
            "curvature": _rel(out_dir, curv),
            "checks": checks,
            "checks_passed": entry.get("checks_passed"),
            "downloads": downloads,
            "mesh": mesh,
        })

    clusters = [{"number": c["cluster"], "colour": figures.cluster_colour(c["cluster"]),
                 "members": c["members"], "standard_rod": c.get("standard_rod")} for c in s["clusters"]]
    assembly = "standard_rods.step" if (out_dir / "standard_rods.step").is_file() else None
    written = [_rel(out_dir, p) for p in figs.values()]
    written += [r[k] for r in standard for k in ("views", "curvature")]
    written += [r["die"]["curvature"] for r in standard if r["die"]]
    return {
        "written": sorted(written),
        "title": f"prebent-cad design review: {s['study'].get('name') or s['study'].get('file', '')}",
        "tool": s.get("tool", "prebent-cad"),
        "version": s.get("version", ""),
        "study": s["study"],
        "n_rods": len(rods),
        "n_patients": len({r.get("patient") for r in rods.values()}),
        "parameters": _flatten(params),
        "tolerance_mm": tol,
        "verdict": _verdict(s, standard, clusters),
        "figures": {k: _rel(out_dir, v) for k, v in figs.items()},
        "planarity_source": inp.planarity_source,
        "rods": [{"id": rid, **{k: rods[rid].get(k) for k in ("patient", "side", "cluster", "interval_length_mm",
                                                                "chord_mm", "interval_points", "warnings")},
                  "extraction": rods[rid]["extraction"] if isinstance(rods[rid].get("extraction"), dict) and
                  rods[rid]["extraction"].get("figure") == f"extraction/{rid}.png" and
                  (out_dir / "extraction" / f"{rid}.png").is_file() else None,  # post-op CT (centreline.postop)
                  "planarity_max": rods[rid].get("planarity_mm", {}).get("max"),
                  "planarity_median": rods[rid].get("planarity_mm", {}).get("median"),
                  "colour": figures.cluster_colour(inp.labels[rid])} for rid in inp.ids],
        "clusters": clusters,
        "standard_rods": standard,
        "unstandardised": [c for c in clusters if not c["standard_rod"]],
        "assembly": assembly,
        "min_cluster_size": params.get("min_cluster_size"),
        "coverage": coverage,
        "die_view_gap_mm": DIE_VIEW_GAP_MM,
    }


def _die_entry(out_dir: Path, name: str, fig_dir: Path) -> dict[str, Any] | None:
    """The die section of one standard rod (from standard_rods/<name>-die.json), or None without one."""
    path = out_dir / "standard_rods" / f"{name}-die.json"
    if not path.is_file():
        return None
    from ..errors import StudyError

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        profile = data["curvature_profile"]
        arrays = [np.asarray(profile[k], dtype=float) for k in ("s_mm", "standard_per_mm", "die_per_mm", "released_per_mm")]
        springback, checks, material = data["springback"], data["checks"], data["material"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as exc:
        raise StudyError(path, None, f"not a die curve file: {exc}") from None
    curv = figures.die_curvature(name, *arrays, fig_dir / f"{name}_die_curvature.png")
    downloads = [{"label": label, "href": rel, "size_kb": (out_dir / rel).stat().st_size / 1024}
                 for label, rel in (("die curve STEP", f"dies/{name}-die.step"), ("die curve JSON", f"standard_rods/{name}-die.json"))
                 if (out_dir / rel).is_file()]
    for half in ("upper", "lower"):
        for label, ext in (("STEP", "step"), ("STL", "stl"), ("GLB", "glb")):
            rel = f"dies/{name}-{half}.{ext}"
            if (out_dir / rel).is_file():
                downloads.append({"label": f"{half} half {label}", "href": rel, "size_kb": (out_dir / rel).stat().st_size / 1024})
    return {"curvature": _rel(out_dir, curv), "springback": springback, "checks": checks, "material": material,
            "press_direction": data.get("press_direction"), "downloads": downloads,
            "pair": data.get("die_pair"), "mesh": _die_pair_mesh(out_dir, name, path, data)}


#: In the report's 3D view of a die pair the upper half is lifted by this much along the press direction.
DIE_VIEW_GAP_MM = 30.0


def _die_pair_mesh(out_dir: Path, name: str, path: Path, data: dict) -> str | None:
    """The 3D viewer's data of a die pair: both halves from their STL (press frame, mm), the
    upper one lifted by ``DIE_VIEW_GAP_MM`` along z to show the groove, and the die curve in
    the lower half; None without the halves."""
    from ..bspline import StandardCurve
    from ..errors import StudyError

    files = [out_dir / "dies" / f"{name}-{half}.stl" for half in ("upper", "lower")]
    if "die_pair" not in data or not all(f.is_file() for f in files):
        return None
    try:
        rows = np.asarray(data["die_pair"]["press_frame_rows"], dtype=float).reshape(3, 3)
        origin = np.asarray(data["die_pair"]["press_frame_origin_mm"], dtype=float).reshape(3)
    except (KeyError, TypeError, ValueError) as exc:
        raise StudyError(path, "die_pair.press_frame_rows", f"missing or invalid: {exc}") from None
    (v_up, t_up), (v_lo, t_lo) = (read_mesh(f) for f in files)
    vertices = np.concatenate([v_up + np.float32([0.0, 0.0, DIE_VIEW_GAP_MM]), v_lo])
    triangles = np.concatenate([t_up, t_lo + len(v_up)])
    curve = (StandardCurve.load(path).sample(400) - origin) @ rows.T
    return html.mesh_payload(f"{name} die pair", vertices, triangles, curve, {}, set())


def _methods(sel: dict) -> list[str]:
    """The selection methods in a fixed order (summary.json's keys come back sorted)."""
    return [m for m in ("linkage", "cover") if m in sel["methods"]]


def _coverage(s: dict) -> dict[str, Any] | None:
    """Both selection methods side by side (summary.json's ``selection`` and ``leave_one_out``)."""
    sel = s.get("selection")
    if not isinstance(sel, dict) or "methods" not in sel:
        return None
    n = len(s["rods"])
    loo = s.get("leave_one_out") or {}
    rows = []
    for method in _methods(sel):
        m = sel["methods"][method]
        entry = loo.get(method)
        rows.append({
            "method": method,
            "exported": method == sel.get("method"),
            "standard_rods": m["standard_rods"],
            "covered": n - len(m["uncovered"]),
            "uncovered": m["uncovered"],
            "outliers": m["outliers"],
            "worst_member_mm": max(m["members_d_rms_mm"].values(), default=None),
            "loo": None if entry is None else {"fraction": entry["fraction_covered"], "covered": entry["covered"],
                                               "n": entry["rods_left_out"], "low": entry["wilson_95"][0],
                                               "high": entry["wilson_95"][1],
                                               "scheme": entry.get("scheme", "leave-one-out")},
        })
    return {"rows": rows, "n_rods": n, "lower_bound": sel.get("lower_bound"), "method": sel.get("method"),
            "max_deviation_mm": sel.get("max_deviation_mm")}


def _flatten(params: dict, prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for key in sorted(params):
        value = params[key]
        if isinstance(value, dict):
            out += _flatten(value, f"{prefix}{key}.")
        else:
            out.append((prefix + key, "–" if value is None else value))
    return out


def _verdict(s: dict, standard: list[dict], clusters: list[dict]) -> dict[str, Any]:
    """Headline and details: released / failed checks / checks not run / no standard rods."""
    failed = []
    not_run = []
    for rod in standard:
        if rod["checks"] is None:
            not_run.append(rod["name"])
        elif not rod["checks"].get("passed"):
            names = [c.get("name", "?") for c in rod["checks"].get("checks", []) if c.get("passed") is False]
            failed.append({"name": rod["name"], "checks": names})
        if rod.get("die") and not rod["die"]["checks"].get("passed"):
            failed.append({"name": f"{rod['name']} die", "checks": [c.get("name", "?") for c in rod["die"]["checks"].get("checks", []) if c.get("passed") is False]})
    notes = []
    for rod in standard:
        if rod["beyond"]:
            notes.append(f"{rod['name']}: {len(rod['beyond'])} member(s) deviate beyond the "
                         f"{s['parameters']['tolerance_mm']:g} mm tolerance ({', '.join(rod['beyond'])})")
    lonely = [m for c in clusters if not c["standard_rod"] for m in c["members"]]
    if lonely:
        notes.append(f"{len(lonely)} rod(s) in clusters below the minimum size get no standard rod: {', '.join(lonely)}")
    if not standard:
        state, headline = "none", "No standard rods: no cluster reached the minimum cluster size"
    elif failed:
        state = "fail"
        headline = (f"CHECKS FAILED for {len(failed)} of {len(standard)} standard rods: "
                    + "; ".join(f"{f['name']} ({', '.join(f['checks']) or 'see table'})" for f in failed))
    elif not_run:
        state, headline = "none", f"CAD checks not run for {', '.join(not_run)}: not released"
    else:
        state, headline = "pass", f"All {len(standard)} standard rods released: every CAD check passed"
    return {"state": state, "headline": headline, "failed": failed, "not_run": not_run, "notes": notes}
