"""Reading an output folder (OUT) back for the report: summary, CSVs, standard rods, meshes."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..bspline import StandardCurve
from ..curves import planarity
from ..errors import StudyError
from ..study import SAFE_ID


def read_summary(out_dir: Path) -> dict[str, Any]:
    """``OUT/summary.json`` as a dict, validated enough for the report."""
    path = out_dir / "summary.json"
    if not out_dir.is_dir():
        raise StudyError(out_dir, None, "output folder not found")
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StudyError(path, None, "file not found (is this a prebent output folder?)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StudyError(path, None, f"not valid JSON: {exc}") from None
    check_summary(summary, path)
    return summary


def check_summary(summary: Any, path: Path) -> None:
    """Raise StudyError naming the first field of a summary the report cannot use."""
    if not isinstance(summary, dict):
        raise StudyError(path, None, "must hold a JSON object")
    expected = {"rods": dict, "clusters": list, "parameters": dict, "standard_rods": dict,
                "rods_vs_tolerance": list, "study": dict}
    for key, kind in expected.items():
        if key not in summary:
            raise StudyError(path, key, "missing")
        if not isinstance(summary[key], kind):
            raise StudyError(path, key, f"must be a JSON {'object' if kind is dict else 'array'}")
    if not isinstance(summary["parameters"].get("tolerance_mm"), (int, float)):
        raise StudyError(path, "parameters.tolerance_mm", "missing or not a number")
    for i, c in enumerate(summary["clusters"]):
        if not (isinstance(c, dict) and isinstance(c.get("members"), list) and _is_int(c.get("cluster"))):
            raise StudyError(path, f"clusters[{i}]", "needs an integer 'cluster' and a 'members' list")
        if not all(isinstance(m, str) for m in c["members"]) or not isinstance(c.get("standard_rod"), (str, type(None))):
            raise StudyError(path, f"clusters[{i}]", "'members' must be rod ids and 'standard_rod' a name or null")
    params = summary["parameters"]
    for key in ("tolerance_mm", "rod_diameter_mm", "min_bend_radius_mm", "min_cluster_size"):
        if key in params and not (params[key] is None or _is_number(params[key])):
            raise StudyError(path, f"parameters.{key}", "must be a number")
    for key in ("name", "file"):
        if not isinstance(summary["study"].get(key, ""), str):
            raise StudyError(path, f"study.{key}", "must be a string")
    for rid, rod in summary["rods"].items():
        where = f"rods.{rid}"
        if not SAFE_ID.fullmatch(rid):
            raise StudyError(path, "rods", f"{rid!r} is not a rod id the tool writes")
        if not isinstance(rod, dict) or not _is_int(rod.get("cluster")):
            raise StudyError(path, f"{where}.cluster", "missing or not an integer")
        for key in ("patient", "side"):
            if not isinstance(rod.get(key, ""), str):
                raise StudyError(path, f"{where}.{key}", "must be a string")
        for key in ("interval_length_mm", "chord_mm", "interval_points"):
            if not (rod.get(key) is None or _is_number(rod.get(key))):
                raise StudyError(path, f"{where}.{key}", "must be a number")
        if not isinstance(rod.get("warnings", []), list):
            raise StudyError(path, f"{where}.warnings", "must be a list")
        flat = rod.get("planarity_mm", {})
        if not isinstance(flat, dict) or not all(v is None or _is_number(v) for v in flat.values()):
            raise StudyError(path, f"{where}.planarity_mm", "must be an object of numbers")
    for i, row in enumerate(summary["rods_vs_tolerance"]):
        if not (isinstance(row, dict) and all(_is_number(row.get(k)) for k in ("tolerance_mm", "clusters", "standard_rods"))):
            raise StudyError(path, f"rods_vs_tolerance[{i}]", "needs numbers tolerance_mm, clusters, standard_rods")
    for name, rod in summary["standard_rods"].items():
        if not SAFE_ID.fullmatch(name):
            raise StudyError(path, "standard_rods", f"{name!r} is not a standard rod name the tool writes")
        where = f"standard_rods.{name}"
        if not isinstance(rod, dict) or not isinstance(rod.get("members_fit"), dict):
            raise StudyError(path, f"{where}.members_fit", "missing or not an object")
        if not isinstance(rod.get("members", []), list) or not all(isinstance(m, str) and SAFE_ID.fullmatch(m) for m in rod.get("members", [])):
            raise StudyError(path, f"{where}.members", "must be a list of rod ids")
        if not _is_int(rod.get("cluster", 1)):
            raise StudyError(path, f"{where}.cluster", "must be an integer")
        for key in ("length_mm", "fit_rms_mm", "fit_iterations"):
            if not (rod.get(key) is None or _is_number(rod.get(key))):
                raise StudyError(path, f"{where}.{key}", "must be a number")
        for rid, m in rod["members_fit"].items():
            if not (isinstance(m, dict) and all(m.get(k) is None or _is_number(m.get(k)) for k in ("rms_mm", "max_mm"))):
                raise StudyError(path, f"{where}.members_fit.{rid}", "needs numbers rms_mm and max_mm")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def read_points(path: Path) -> np.ndarray:
    """(N, 3) mm points from a CSV with header x,y,z written by the pipeline."""
    header, rows = _read_csv(path)
    if [c.strip().lower() for c in header] != ["x", "y", "z"]:
        raise StudyError(path, "header", "must be exactly x,y,z")
    pts = _numbers(path, rows, 3)
    if len(pts) < 2:
        raise StudyError(path, "x,y,z", "needs at least 2 points")
    return pts


def read_matrix(path: Path) -> tuple[list[str], np.ndarray]:
    """Rod ids and the (n, n) mm dissimilarity matrix from ``dissimilarity.csv``."""
    header, rows = _read_csv(path)
    if not header or header[0] != "rod_id":
        raise StudyError(path, "header", "must start with rod_id")
    ids = header[1:]
    if [r[0] for r in rows] != ids:
        raise StudyError(path, "rod_id", "row ids must match the header's ids in the same order")
    matrix = _numbers(path, [r[1:] for r in rows], len(ids))
    return ids, matrix


def read_linkage(path: Path, n: int) -> np.ndarray:
    """The (n - 1, 4) scipy linkage matrix from ``linkage.csv``."""
    header, rows = _read_csv(path)
    if header != ["cluster_a", "cluster_b", "height_mm", "size"]:
        raise StudyError(path, "header", "must be cluster_a,cluster_b,height_mm,size")
    z = _numbers(path, rows, 4)
    if len(z) != max(n - 1, 0):
        raise StudyError(path, None, f"needs {n - 1} rows for {n} rods, has {len(z)}")
    return z


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = [r for r in csv.reader(fh) if r]
    except FileNotFoundError:
        raise StudyError(path, None, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise StudyError(path, None, f"cannot read: {exc}") from None
    if not rows:
        raise StudyError(path, "header", "empty file")
    return rows[0], rows[1:]


def _numbers(path: Path, rows: list[list[str]], width: int) -> np.ndarray:
    for i, r in enumerate(rows, start=1):
        if len(r) != width:
            raise StudyError(path, None, f"data row {i} has {len(r)} values, needs {width}")
    try:
        arr = np.array([[float(c) for c in r] for r in rows], dtype=float).reshape(len(rows), width)
    except ValueError as exc:
        raise StudyError(path, None, f"not a number: {exc}") from None
    if not np.all(np.isfinite(arr)):
        raise StudyError(path, None, "NaN or infinite value")
    return arr


@dataclass
class StandardRodData:
    """One standard rod as the report needs it (rod frame, mm)."""

    name: str
    data: dict[str, Any]  #: standard_rods/<name>.json
    curve: StandardCurve
    aligned: dict[str, np.ndarray] = field(default_factory=dict)  #: member id -> (K, 3) aligned I_e points
    mesh_path: Path | None = None  #: standard_rods/<name>.stl, when the CAD stage ran


@dataclass
class ReportInputs:
    summary: dict[str, Any]
    ids: list[str]
    labels: dict[str, int]  #: rod id -> cluster number
    matrix: np.ndarray  #: (n, n) mm
    linkage: np.ndarray  #: (n - 1, 4)
    planarity: dict[str, np.ndarray]  #: rod id -> (K,) mm distances of I_e points from their best-fit plane
    planarity_source: str  #: "intervals" (I_e) or "centrelines" (whole rod, for OUTs written without intervals/)
    standard: dict[str, StandardRodData]


def load_inputs(out_dir: Path, summary: dict[str, Any]) -> ReportInputs:
    """Everything the report draws, read from OUT; StudyError names a missing or bad file."""
    check_summary(summary, out_dir / "summary.json")
    ids, matrix = read_matrix(out_dir / "dissimilarity.csv")
    if sorted(ids) != sorted(summary["rods"]):
        raise StudyError(out_dir / "dissimilarity.csv", "rod_id", "rod ids differ from summary.json's rods")
    z = read_linkage(out_dir / "linkage.csv", len(ids))
    labels = {rid: int(summary["rods"][rid].get("cluster", 0)) for rid in ids}
    source = "intervals" if all((out_dir / "intervals" / f"{rid}.csv").is_file() for rid in ids) else "centrelines"
    flat = {rid: planarity(read_points(out_dir / source / f"{rid}.csv")) for rid in ids}
    standard: dict[str, StandardRodData] = {}
    for name in sorted(summary["standard_rods"], key=_natural):
        folder = out_dir / "standard_rods"
        json_path = folder / f"{name}.json"
        curve = StandardCurve.load(json_path)
        data = dict(curve.meta)
        members = summary["standard_rods"][name].get("members", [])
        aligned = {}
        for rid in members:
            p = folder / "aligned" / name / f"{rid}.csv"
            if p.is_file():
                aligned[rid] = read_points(p)
        stl = folder / f"{name}.stl"
        standard[name] = StandardRodData(name, data, curve, aligned, stl if stl.is_file() else None)
    return ReportInputs(summary, ids, labels, matrix, z, flat, source, standard)


def _natural(name: str) -> tuple:
    digits = "".join(c for c in name if c.isdigit())
    return (int(digits) if digits else 0, name)


def curvature_profile(curve: StandardCurve, samples: int = 2001) -> tuple[np.ndarray, np.ndarray]:
    """Arc length s (samples,) mm from the curve's start and curvature kappa (samples,) 1/mm."""
    t = np.linspace(*curve.domain, samples)
    d1, d2 = curve(t, 1), curve(t, 2)
    speed = np.linalg.norm(d1, axis=1)
    kappa = np.linalg.norm(np.cross(d1, d2), axis=1) / np.maximum(speed, 1e-12) ** 3
    pts = curve(t)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return s, kappa


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float32 mm and triangles (T, 3) int of an STL, shared vertices merged."""
    import trimesh

    try:
        mesh = trimesh.load(path, file_type="stl", force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types on corrupt files
        raise StudyError(path, None, f"cannot read the mesh: {exc}") from None
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.int64)
