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
        if not (isinstance(c, dict) and isinstance(c.get("members"), list) and isinstance(c.get("cluster"), int)):
            raise StudyError(path, f"clusters[{i}]", "needs an integer 'cluster' and a 'members' list")
    for name, rod in summary["standard_rods"].items():
        if not isinstance(rod, dict) or not isinstance(rod.get("members_fit"), dict):
            raise StudyError(path, f"standard_rods.{name}.members_fit", "missing or not an object")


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
