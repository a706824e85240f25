"""Rod surface meshes: reading, connected components, assigning them to rods, isotropic re-meshing.

Coordinates are millimetres in the frame of the rod's file (LPS for surfaces from CT).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pymeshlab
import trimesh
from scipy.spatial import cKDTree

from ..errors import StudyError
from ..study import UNITS_TO_MM, RodEntry, landmark_corrections, require_regular_file

__all__ = ["read_mesh", "Component", "split_components", "assign_components", "remesh_isotropic"]

#: Components smaller than this are noise specks (a 5.5 mm rod holds ~24 mm³ per mm).
MIN_COMPONENT_VOLUME_MM3 = 100.0
#: A measured diameter outside [1/FAR, FAR] × the study's rod diameter is not this rod.
FAR_DIAMETER_RATIO = 2.0

_MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off")


def probe_mesh(path: str | Path, *, field: str | None = None) -> None:
    """The checks of :func:`read_mesh` that read nothing: a supported suffix, a regular file
    that is not empty. Raises StudyError as :func:`read_mesh` would."""
    path = Path(path)
    if path.suffix.lower() not in _MESH_SUFFIXES:
        raise StudyError(path, field, f"unsupported mesh format {path.suffix!r} (use STL, PLY, OBJ or OFF)")
    require_regular_file(path, field)
    if path.stat().st_size == 0:
        raise StudyError(path, field, "no triangles found: the file is empty")


def read_mesh(path: str | Path, *, scale_to_mm: float = 1.0, field: str | None = None) -> trimesh.Trimesh:
    """Read a surface mesh (STL, PLY, OBJ, OFF) and scale it to millimetres.

    Returns
    -------
    trimesh.Trimesh with vertices (V, 3) in mm (file coordinates × ``scale_to_mm``),
    duplicate vertices merged.

    Raises
    ------
    StudyError for an unreadable, empty or non-finite mesh.
    """
    path = Path(path)
    probe_mesh(path, field=field)
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files; the file is the user's
        raise StudyError(path, field, f"cannot read mesh: {type(exc).__name__}: {exc}") from None
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=float)
    faces = np.asarray(getattr(loaded, "faces", np.empty((0, 3))), dtype=np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        raise StudyError(path, field, "no triangles found: the mesh is empty or not a valid mesh file")
    if not np.all(np.isfinite(vertices)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(vertices), axis=1)))
        raise StudyError(path, field, f"the mesh has NaN or infinite coordinates ({bad} of {len(vertices)} vertices)")
    mesh = trimesh.Trimesh(vertices * float(scale_to_mm), faces, process=True)
    mesh.remove_unreferenced_vertices()
    if not mesh.is_winding_consistent:  # badly exported STL: sections need one orientation
        trimesh.repair.fix_winding(mesh)
    if len(mesh.faces) == 0:
        raise StudyError(path, field, "the mesh has only degenerate triangles")
    return mesh


@dataclass(frozen=True)
class Component:
    """One connected piece of a rod surface, with cheap size figures."""

    mesh: trimesh.Trimesh  #: outward-oriented surface, mm
    volume_mm3: float  #: enclosed volume (approximate if the piece has holes)
    area_mm2: float
    watertight: bool

    @property
    def diameter_estimate_mm(self) -> float:
        """Diameter of the flat-ended cylinder with this volume and area (the thin one).

        From V = π r² L and A = 2 π r L + 2 π r²: 2 π r³ − A r + 2 V = 0, smaller positive
        root; 4 V / A (caps ignored) when the equation has no positive root.
        """
        if self.area_mm2 <= 0 or self.volume_mm3 <= 0:
            return 0.0
        roots = np.roots([2.0 * np.pi, 0.0, -self.area_mm2, 2.0 * self.volume_mm3])
        real = roots[(np.abs(roots.imag) < 1e-9 * np.abs(roots).max()) & (roots.real > 0)].real
        return 2.0 * float(real.min()) if len(real) else 4.0 * self.volume_mm3 / self.area_mm2


def split_components(mesh: trimesh.Trimesh) -> list[Component]:
    """Connected components of ``mesh``, outward oriented, by decreasing volume.

    Zero-area triangles (a repeated vertex index) share no edge with the surface and are
    pieces of their own, of zero volume: specks.
    """
    parts = mesh.split(only_watertight=False)
    comps = []
    for part in parts:
        with np.errstate(invalid="ignore", divide="ignore"):  # trimesh's centre of mass of a zero-volume piece
            volume_mm3 = float(part.volume)
        if volume_mm3 < 0:
            part.invert()
        comps.append(Component(part, abs(volume_mm3), float(part.area), bool(part.is_watertight)))
    comps.sort(key=lambda c: -c.volume_mm3)
    return comps


def _units_hint(diameter_mm: float, rod_diameter_mm: float) -> str:
    """A suggestion of the study's ``units`` that would make ``diameter_mm`` fit."""
    for units, scale in UNITS_TO_MM.items():
        if scale != 1.0 and abs(diameter_mm * scale / rod_diameter_mm - 1.0) < 0.3:
            return f'; the file looks like it is in {units}: set units = "{units}" in [study]'
    return ""


def _landmark_hint(point_mm: np.ndarray, trees: Sequence[cKDTree], limit_mm: float, markups: bool = False) -> str:
    """What would put a landmark ((3,) mm) that is far from every component on one: x and y
    negated (RAS given for LPS; for a landmark of a markups file: its coordinateSystem wrong),
    or a factor of the units (cm or m given for mm, ...)."""
    for correction, moved in landmark_corrections(point_mm):
        for k, tree in enumerate(trees):
            if tree.query(moved)[0] > limit_mm:
                continue
            if correction != "RAS":
                return (f"; × {correction:g} it lies on component {k}: the landmarks look like they are "
                        "in other units than the file")
            if markups:
                return (f"; with x and y negated it lies on component {k}: the markups file's coordinateSystem looks "
                        "wrong (RAS positions in a file that says LPS, or the reverse)")
            return (f"; with x and y negated it lies on component {k}: the landmarks look like RAS "
                    "coordinates (as 3D Slicer shows them), negate their x and y")
    return ""


def check_diameter(diameter_mm: float, rod_diameter_mm: float, scale_to_mm: float, *,
                   file: str | Path, field: str | None, what: str) -> None:
    """StudyError when a measured diameter is far from the study's (wrong part or wrong units)."""
    ratio = diameter_mm / rod_diameter_mm if rod_diameter_mm > 0 else np.inf
    if 1.0 / FAR_DIAMETER_RATIO <= ratio <= FAR_DIAMETER_RATIO:
        return
    hint = _units_hint(diameter_mm / scale_to_mm, rod_diameter_mm)
    raise StudyError(file, field, f"{what} has a diameter of {diameter_mm:.4g} mm, far from "
                     f"rod_diameter_mm = {rod_diameter_mm:g}{hint}")


def assign_components(components: Sequence[Component], rods: Sequence[RodEntry], *,
                      rod_diameter_mm: float, scale_to_mm: float, landmark_tolerance_mm: float,
                      file: str | Path, min_volume_mm3: float = MIN_COMPONENT_VOLUME_MM3) -> dict[str, int]:
    """Give each rod entry one component of the surface in its file.

    Specks (components under ``min_volume_mm3``) are dropped first; the rest are numbered
    0, 1, ... by decreasing volume (what ``component = N`` refers to). A rod takes its
    explicit component, else the one nearest its ``sacral_point``.

    Returns
    -------
    {rod id: index into ``components``} (indices of the full list, specks included).

    Raises
    ------
    StudyError: wrong units (every piece far too small or large), no component left,
    component index out of range, landmark far from every component, two rods on one
    component, or the chosen component's diameter far from the study's rod diameter.
    """
    field_all = ", ".join(r.field_prefix for r in rods) or None
    if not components:
        raise StudyError(file, field_all, "the surface is empty")
    largest = components[0]
    # Wrong units show on the largest piece before anything else makes sense.
    if _units_hint(largest.diameter_estimate_mm / scale_to_mm, rod_diameter_mm):
        check_diameter(largest.diameter_estimate_mm, rod_diameter_mm, scale_to_mm, file=file,
                       field=field_all, what="the largest piece of the surface")
    kept = [i for i, c in enumerate(components) if c.volume_mm3 >= min_volume_mm3]
    if not kept:
        raise StudyError(file, field_all, f"no piece of the surface is larger than {min_volume_mm3:g} mm³ "
                         f"(largest {largest.volume_mm3:.3g} mm³): only noise specks")
    trees = [cKDTree(components[i].mesh.vertices) for i in kept]
    limit_mm = landmark_tolerance_mm + 0.5 * rod_diameter_mm
    taken: dict[int, str] = {}
    result: dict[str, int] = {}
    for rod in rods:
        if rod.component is not None:
            if rod.component >= len(kept):
                raise StudyError(file, f"{rod.field_prefix}.component", f"component {rod.component} does not exist: "
                                 f"the surface has {len(kept)} component(s) after dropping specks, numbered from 0 by decreasing volume")
            k = rod.component
            dist = float(trees[k].query(rod.sacral_point)[0])
        else:
            dists = np.array([t.query(rod.sacral_point)[0] for t in trees])
            k = int(np.argmin(dists))
            dist = float(dists[k])
        if dist > limit_mm:
            raise StudyError(file, f"{rod.field_prefix}.sacral_point",
                             f"{dist:.1f} mm from the nearest rod surface (component {k}); "
                             "landmarks must be in the file's coordinates (LPS mm for CT)"
                             + _landmark_hint(rod.sacral_point, trees, limit_mm, "sacral_point" in rod.landmark_sources)
                             + rod.landmark_origin("sacral_point"))
        if k in taken:
            raise StudyError(file, rod.field_prefix, f"takes component {k}, already taken by {taken[k]}: "
                             "move sacral_point onto its own rod or give `component = N` (if the rods touch "
                             "or a cross-link joins them, they are one piece and must be separated first)"
                             + rod.landmark_origin("sacral_point"))
        taken[k] = rod.field_prefix
        comp = components[kept[k]]
        check_diameter(comp.diameter_estimate_mm, rod_diameter_mm, scale_to_mm, file=file,
                       field=rod.field_prefix, what=f"component {k}")
        result[rod.id] = kept[k]
    return result


def remesh_isotropic(mesh: trimesh.Trimesh, *, target_edge_mm: float = 1.0, iterations: int = 6,
                     max_surface_distance_mm: float | None = None) -> trimesh.Trimesh:
    """Isotropic explicit re-meshing (pymeshlab) to edges of about ``target_edge_mm``.

    The target length is passed as an absolute value (pymeshlab's default is a
    percentage of the bounding-box diagonal). Every vertex is projected back onto the input
    surface after each iteration. With ``max_surface_distance_mm``, an edge collapse or flip
    is also refused when it would take the surface farther than that from the input (the
    filter's surface-distance check): four fifths of the re-meshing time on a 25k-face rod.
    The centre line does not need it: the re-meshed surface only seeds the contraction, and
    the axis is then refined on sections of the input surface (without the check the centre
    line of the demo's rods moved by under 0.0001 mm, 2026-12-16).

    Returns
    -------
    trimesh.Trimesh, vertices (V, 3) mm, outward oriented.
    """
    absolute = getattr(pymeshlab, "PureValue", None) or getattr(pymeshlab, "AbsoluteValue")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(mesh.vertices, dtype=np.float64),
                               face_matrix=np.asarray(mesh.faces, dtype=np.int32)))
    options = dict(iterations=iterations, targetlen=absolute(float(target_edge_mm)), featuredeg=60.0,
                   checksurfdist=max_surface_distance_mm is not None)
    if max_surface_distance_mm is not None:
        options["maxsurfdist"] = absolute(float(max_surface_distance_mm))
    ms.meshing_isotropic_explicit_remeshing(**options)
    out = ms.current_mesh()
    result = trimesh.Trimesh(out.vertex_matrix(), out.face_matrix(), process=True)
    if result.volume < 0:
        result.invert()
    return result
