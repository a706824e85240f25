"""The only module that imports OCP: thin, explicit wrappers around the OpenCASCADE calls we use.

Everything here works on raw OCP objects (``TopoDS_Shape``, ``Geom_BSplineCurve``) and plain
numpy arrays, in millimetres. The same code runs on two OCP builds:

* OCP 8 (build123d 0.13): the NCollection instantiations live in ``OCP.collections``
  (``Array1_gp_Pnt``, ``Array1_double``, ``Array1_int``, ``Sequence_TDF_Label``); ``TColgp``,
  ``TColStd``, ``TopTools`` and ``TDF`` no longer export them. The ``TopoDS`` down-casts exist only
  without the ``_s`` suffix (``TopoDS.Edge(shape)``).
* OCP 7.9 (CadQuery 2.8): the classic ``TColgp_Array1OfPnt``, ``TColStd_Array1OfReal``,
  ``TColStd_Array1OfInteger``, ``TDF_LabelSequence``; ``TopoDS.Edge`` and ``TopoDS.Edge_s`` both.

The differing names are resolved once, below, by OCP version; we call ``TopoDS.Edge`` (both have it).
Other static methods carry the ``_s`` suffix in both builds (``BRepGProp.VolumeProperties_s``,
``Interface_Static.SetCVal_s``, ``BRep_Tool.Triangulation_s``); ``APIHeaderSection_MakeHeader``
on a writer's model may report not-done in 7.9 (handled in :func:`write_step`).
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

import OCP
from OCP.APIHeaderSection import APIHeaderSection_MakeHeader
from OCP.BRep import BRep_Builder, BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Curve, BRepAdaptor_Surface
from OCP.BRepAlgoAPI import BRepAlgoAPI_Check, BRepAlgoAPI_Common, BRepAlgoAPI_Cut, BRepAlgoAPI_Splitter
from OCP.BRepBuilderAPI import (
    BRepBuilderAPI_MakeEdge,
    BRepBuilderAPI_MakeFace,
    BRepBuilderAPI_MakeWire,
)
from OCP.BRepCheck import BRepCheck_Analyzer
from OCP.BRepFill import BRepFill_TypeOfContact
from OCP.BRepGProp import BRepGProp, BRepGProp_Domain, BRepGProp_Face, BRepGProp_Vinert
from OCP.BRepMesh import BRepMesh_IncrementalMesh
from OCP.BRepOffsetAPI import BRepOffsetAPI_MakePipeShell
from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox, BRepPrimAPI_MakeCylinder
from OCP.BRepTools import BRepTools
from OCP.GC import GC_MakeArcOfCircle
from OCP.Geom import Geom_BSplineCurve, Geom_BSplineSurface
from OCP.GeomAbs import GeomAbs_CurveType, GeomAbs_SurfaceType
from OCP.GProp import GProp_GProps
from OCP.gp import gp_Ax2, gp_Circ, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec
from OCP.IFSelect import IFSelect_ReturnStatus
from OCP.Interface import Interface_Static
from OCP.Message import Message, Message_Gravity
from OCP.STEPCAFControl import STEPCAFControl_Reader, STEPCAFControl_Writer
from OCP.Standard import Standard_Failure
from OCP.StepRepr import StepRepr_NextAssemblyUsageOccurrence
from OCP.STEPControl import STEPControl_Controller, STEPControl_StepModelType
from OCP.TCollection import TCollection_ExtendedString, TCollection_HAsciiString
from OCP.TDataStd import TDataStd_Name
from OCP.TDF import TDF_Label
from OCP.TDocStd import TDocStd_Document
from OCP.TopAbs import TopAbs_ShapeEnum, TopAbs_Orientation
from OCP.TopExp import TopExp_Explorer
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS, TopoDS_Compound, TopoDS_Shape
from OCP.XCAFApp import XCAFApp_Application
from OCP.XCAFDoc import XCAFDoc_DocumentTool, XCAFDoc_ShapeTool
from OCP.XSControl import XSControl_WorkSession

OCP_VERSION: str = str(getattr(OCP, "__version__", "unknown"))
OCP_MAJOR: int = int(OCP_VERSION.split(".")[0]) if OCP_VERSION[:1].isdigit() else 8

if OCP_MAJOR >= 8:  # build123d 0.13
    from OCP.collections import Array1_double as _ArrayReal
    from OCP.collections import Array1_gp_Pnt as _ArrayPnt
    from OCP.collections import Array1_int as _ArrayInt
    from OCP.collections import Array2_gp_Pnt as _ArrayPnt2
    from OCP.collections import List_TopoDS_Shape as _ShapeList
    from OCP.collections import Sequence_TDF_Label as TDF_LabelSequence
else:  # CadQuery 2.8 (OCP 7.9)
    from OCP.TColgp import TColgp_Array1OfPnt as _ArrayPnt
    from OCP.TColStd import TColStd_Array1OfInteger as _ArrayInt
    from OCP.TColStd import TColStd_Array1OfReal as _ArrayReal
    from OCP.TColgp import TColgp_Array2OfPnt as _ArrayPnt2
    from OCP.TopTools import TopTools_ListOfShape as _ShapeList
    from OCP.TDF import TDF_LabelSequence

StepSchema = str  # "AP242" or "AP214"
_SCHEMA_VALUES = {"AP242": "AP242DIS", "AP214": "AP214IS"}


def _quiet() -> None:
    """Silence OCCT's console messages (STEP translator chatter) below failures."""
    for printer in Message.DefaultMessenger_s().Printers():
        printer.SetTraceLevel(Message_Gravity.Message_Fail)


# --------------------------------------------------------------------------------------------
# Curves
# --------------------------------------------------------------------------------------------


def bspline_curve(control_points_mm: np.ndarray, knots: np.ndarray, degree: int) -> Geom_BSplineCurve:
    """Non-rational, non-periodic ``Geom_BSplineCurve`` from a full knot vector.

    control_points_mm : (n, 3) poles in mm.
    knots : (n + degree + 1,) non-decreasing knot vector; equal values become multiplicities.
    OCCT accepts the method's unclamped uniform vector as is; the curve's parameter range is
    then [t_degree, t_n] (``FirstParameter``/``LastParameter``).
    """
    cp = np.asarray(control_points_mm, dtype=float)
    knots = np.asarray(knots, dtype=float)
    values, mults = [], []
    for k in knots:
        if values and k == values[-1]:
            mults[-1] += 1
        else:
            values.append(float(k))
            mults.append(1)
    poles = _ArrayPnt(1, len(cp))
    for i, p in enumerate(cp, start=1):
        poles.SetValue(i, gp_Pnt(float(p[0]), float(p[1]), float(p[2])))
    kn = _ArrayReal(1, len(values))
    mu = _ArrayInt(1, len(values))
    for i, (k, m) in enumerate(zip(values, mults), start=1):
        kn.SetValue(i, k)
        mu.SetValue(i, m)
    return Geom_BSplineCurve(poles, kn, mu, int(degree), False)


def clamped_copy(curve: Geom_BSplineCurve, t0: float, t1: float) -> Geom_BSplineCurve:
    """Exact clamped equivalent of ``curve`` on [t0, t1] (a copy; ``curve`` is unchanged).

    ``Segment`` inserts knots to full multiplicity at t0 and t1 and drops the poles outside, so
    the result has end knots of multiplicity degree + 1, starts and ends at the curve's end
    points, and keeps the same parametrisation.
    """
    copy = bspline_curve(curve_poles_mm(curve), curve_knot_vector(curve), curve.Degree())
    copy.Segment(float(t0), float(t1))
    return copy


def curve_poles_mm(curve: Geom_BSplineCurve) -> np.ndarray:
    """(n, 3) poles in mm."""
    return np.array([[curve.Pole(i).X(), curve.Pole(i).Y(), curve.Pole(i).Z()] for i in range(1, curve.NbPoles() + 1)])


def curve_knot_vector(curve: Geom_BSplineCurve) -> np.ndarray:
    """The full (flat) knot vector, multiplicities expanded."""
    out: list[float] = []
    for i in range(1, curve.NbKnots() + 1):
        out += [curve.Knot(i)] * curve.Multiplicity(i)
    return np.asarray(out, dtype=float)


def curve_range(curve) -> tuple[float, float]:
    return float(curve.FirstParameter()), float(curve.LastParameter())


def evaluate(curve, params: np.ndarray) -> np.ndarray:
    """(k, 3) points of a ``Geom_Curve`` at parameters ``params`` (k,), mm."""
    out = np.empty((len(params), 3))
    for i, t in enumerate(np.asarray(params, dtype=float)):
        p = curve.Value(float(t))
        out[i] = (p.X(), p.Y(), p.Z())
    return out


def edge_from_curve(curve) -> TopoDS_Shape:
    return BRepBuilderAPI_MakeEdge(curve).Edge()


def line_edge(start_mm: Sequence[float], end_mm: Sequence[float]) -> TopoDS_Shape:
    return BRepBuilderAPI_MakeEdge(gp_Pnt(*map(float, start_mm)), gp_Pnt(*map(float, end_mm))).Edge()


def wire_from_edges(edges: Sequence[TopoDS_Shape]) -> TopoDS_Shape:
    maker = BRepBuilderAPI_MakeWire()
    for e in edges:
        maker.Add(TopoDS.Edge(e))
    if not maker.IsDone():
        raise RuntimeError("could not build a wire from the centre-curve edges")
    return maker.Wire()


# --------------------------------------------------------------------------------------------
# Sweep
# --------------------------------------------------------------------------------------------


class SweepError(RuntimeError):
    """The kernel could not sweep the rod's cross-section along its centre curve."""


def sweep_circle(
    spine_wire: TopoDS_Shape,
    start_mm: Sequence[float],
    tangent: Sequence[float],
    radius_mm: float,
    *,
    mode: Literal["corrected_frenet", "frenet"] = "corrected_frenet",
    seam_direction: Sequence[float] | None = None,
    max_degree: int | None = None,
    max_segments: int | None = None,
) -> TopoDS_Shape:
    """Solid swept by a circle of ``radius_mm`` along ``spine_wire`` (corrected-Frenet mode).

    The circle lies in the plane through ``start_mm`` normal to ``tangent`` (the spine's start
    tangent). ``SetMode(False)`` selects ``GeomFill_IsCorrectedFrenet``. ``mode="frenet"``
    (``SetMode(True)``) exists only to show why not: the Frenet frame turns over at the
    inflection of an S-shaped rod and the solid comes out several % short in volume, while
    ``BRepCheck_Analyzer`` still calls it valid (tests/test_cad.py). Raises ``SweepError``.
    ``seam_direction`` (3,), normal to ``tangent``: where the circle's start vertex (and so the
    swept faces' seam) lies; default: OCCT's choice. ``max_degree`` / ``max_segments``: the
    swept surface's largest degree and number of spans along the spine (``SetMaxDegree`` /
    ``SetMaxSegments``; default OCCT's 11 and 30); the approximation keeps its 3D tolerance
    (1e-4 mm) either way, a lower degree with more spans is cheaper to intersect, mesh and integrate.
    """
    t = np.asarray(tangent, dtype=float)
    if seam_direction is None:
        axes = gp_Ax2(gp_Pnt(*map(float, start_mm)), gp_Dir(*map(float, t / np.linalg.norm(t))))
    else:
        axes = gp_Ax2(gp_Pnt(*map(float, start_mm)), gp_Dir(*map(float, t / np.linalg.norm(t))), gp_Dir(*map(float, seam_direction)))
    circle = gp_Circ(axes, float(radius_mm))
    profile = wire_from_edges([BRepBuilderAPI_MakeEdge(circle).Edge()])
    return _pipe_solid(spine_wire, profile, mode == "frenet", max_degree, max_segments)


def _pipe_solid(spine_wire: TopoDS_Shape, profile: TopoDS_Shape, mode, max_degree: int | None, max_segments: int | None
                ) -> TopoDS_Shape:
    """BRepOffsetAPI_MakePipeShell of ``profile`` along ``spine_wire`` closed into a solid;
    ``mode``: the argument of ``SetMode`` (a bool: Frenet or corrected Frenet), or a tuple of
    its arguments (a guide wire and its options). Raises ``SweepError``."""
    pipe = BRepOffsetAPI_MakePipeShell(TopoDS.Wire(spine_wire))
    pipe.SetMode(*mode) if isinstance(mode, tuple) else pipe.SetMode(mode)
    if max_degree is not None:
        pipe.SetMaxDegree(int(max_degree))
    if max_segments is not None:
        pipe.SetMaxSegments(int(max_segments))
    pipe.Add(profile, False, False)
    try:
        pipe.Build()
    except Standard_Failure as exc:
        raise SweepError(f"pipe-shell sweep failed: {exc}") from exc
    if not pipe.IsDone():
        raise SweepError("pipe-shell sweep failed")
    if not pipe.MakeSolid():
        raise SweepError("pipe-shell sweep did not close into a solid")
    return pipe.Shape()


def sweep_profile(
    spine_wire: TopoDS_Shape,
    start_mm: Sequence[float],
    axes: np.ndarray,
    vertices_mm: np.ndarray,
    arc_midpoints_mm: np.ndarray,
    guide_wire: TopoDS_Shape,
    *,
    max_degree: int | None = None,
    max_segments: int | None = None,
) -> TopoDS_Shape:
    """Solid swept by a closed profile of lines and circular arcs along ``spine_wire``, turned
    about the spine by a guide.

    The profile is given in the plane through ``start_mm`` (3,) spanned by the rows of ``axes``
    (2, 3) (orthonormal, both normal to the spine's start tangent), in (u, v) mm: a point (u, v)
    lies at start + u axes[0] + v axes[1]. Edge i runs from ``vertices_mm[i]`` to
    ``vertices_mm[i + 1]`` (the last back to the first): a line where ``arc_midpoints_mm[i]``
    (k, 2) is NaN, else the circular arc through that midpoint. The section stays normal to
    the spine, and turns with the direction from the spine to ``guide_wire`` in that normal
    plane (``SetMode(guide, False, BRepFill_NoContact)``: ``GeomFill_GuideTrihedronPlan``, the
    guide point where the spine's normal plane cuts the guide), so a profile feature laid out
    along that direction at the start stays along it. (``SetMode(gp_Dir)``, the constant
    binormal, does not: it keeps the section's angle to that direction, so the section leaves
    the spine's normal plane where the spine's slope changes, and a round groove comes out
    elliptic and up to 9 % short in volume on a die curve.) ``max_degree`` / ``max_segments``
    as in :func:`sweep_circle`. Raises ``SweepError``.
    """
    origin = np.asarray(start_mm, dtype=float)
    rows = np.asarray(axes, dtype=float)

    def point(uv) -> gp_Pnt:
        return gp_Pnt(*map(float, origin + uv[0] * rows[0] + uv[1] * rows[1]))

    vertices = np.asarray(vertices_mm, dtype=float)
    mids = np.asarray(arc_midpoints_mm, dtype=float)
    edges = []
    for i in range(len(vertices)):
        a, b = vertices[i], vertices[(i + 1) % len(vertices)]
        if np.isnan(mids[i]).any():
            edges.append(BRepBuilderAPI_MakeEdge(point(a), point(b)).Edge())
        else:
            edges.append(BRepBuilderAPI_MakeEdge(GC_MakeArcOfCircle(point(a), point(mids[i]), point(b)).Value()).Edge())
    profile = wire_from_edges(edges)
    return _pipe_solid(spine_wire, profile, (TopoDS.Wire(guide_wire), False, BRepFill_TypeOfContact.BRepFill_NoContact),
                       max_degree, max_segments)


def subshapes(shape: TopoDS_Shape, kind: str) -> list[TopoDS_Shape]:
    """Sub-shapes of one kind: "solid", "shell", "face", "wire", "edge", "vertex"."""
    enum = getattr(TopAbs_ShapeEnum, f"TopAbs_{kind.upper()}")
    out = []
    exp = TopExp_Explorer(shape, enum)
    while exp.More():
        out.append(exp.Current())
        exp.Next()
    return out


def analyzer_valid(shape: TopoDS_Shape) -> bool:
    """``BRepCheck_Analyzer(shape).IsValid()`` (topology and geometry, no self-intersection)."""
    return bool(BRepCheck_Analyzer(shape).IsValid())


def boolean_check(shape: TopoDS_Shape, *, parallel: bool = False, self_intersection: bool = True) -> tuple[bool, int]:
    """``BRepAlgoAPI_Check`` with small-edge and (unless ``self_intersection=False``)
    self-intersection tests: (valid, number of faults).

    ``parallel``: OCCT's own threads for the face/face intersections (a die half: about 1.5x
    faster on 2 cores; the result is the same). Without the self-intersection test the check
    still runs BOPAlgo_ArgumentAnalyzer's type, small-edge, rebuild-face, continuity, tangency
    and curve-on-surface tests (milliseconds on a die half; the self-intersection test: seconds).
    """
    check = BRepAlgoAPI_Check()
    check.SetData(shape, True, bool(self_intersection))
    check.SetRunParallel(bool(parallel))
    check.Perform()
    faults = check.Result()
    return bool(check.IsValid()), int(faults.Size())


def is_closed(shape: TopoDS_Shape) -> bool:
    """Every shell closed (``BRep_Tool.IsClosed`` on each shell: each edge shared by two faces, or a seam).

    Called per shell because on a solid ``IsClosed`` returns the ``Closed`` flag, which a STEP
    reader does not set.
    """
    shells = subshapes(shape, "shell")
    return bool(shells) and all(BRep_Tool.IsClosed_s(s) for s in shells)


def volume_mm3(shape: TopoDS_Shape) -> float:
    props = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, props)
    return float(props.Mass())


def length_mm(shape: TopoDS_Shape) -> float:
    props = GProp_GProps()
    BRepGProp.LinearProperties_s(shape, props)
    return float(props.Mass())


def _planar_face_props(shape: TopoDS_Shape) -> list[GProp_GProps]:
    """Surface properties of the planar faces (a swept rod's two end caps)."""
    out = []
    for f in subshapes(shape, "face"):
        face = TopoDS.Face(f)
        if BRepAdaptor_Surface(face).GetType() == GeomAbs_SurfaceType.GeomAbs_Plane:
            props = GProp_GProps()
            BRepGProp.SurfaceProperties_s(face, props)
            out.append(props)
    return out


def planar_face_areas_mm2(shape: TopoDS_Shape) -> list[float]:
    """Areas of the planar faces (a swept rod's two end caps), mm^2."""
    return [float(p.Mass()) for p in _planar_face_props(shape)]


def planar_face_centres_mm(shape: TopoDS_Shape) -> np.ndarray:
    """(k, 3) centroids of the planar faces (a swept rod's end caps), with placements applied, mm."""
    centres = [p.CentreOfMass() for p in _planar_face_props(shape)]
    return np.asarray([(c.X(), c.Y(), c.Z()) for c in centres], dtype=float).reshape(-1, 3)


def placement(shape: TopoDS_Shape) -> tuple[np.ndarray, np.ndarray]:
    """The shape's location as x -> R x + t: (R (3, 3), t (3,) mm)."""
    trsf = shape.Location().Transformation()
    rot = np.array([[trsf.Value(i, j) for j in (1, 2, 3)] for i in (1, 2, 3)])
    return rot, np.array([trsf.Value(i, 4) for i in (1, 2, 3)])


def edge_bspline(edge: TopoDS_Shape) -> Geom_BSplineCurve | None:
    """The edge's 3D curve if it is a B-spline, else None (range: the edge's own parameters)."""
    adaptor = BRepAdaptor_Curve(TopoDS.Edge(edge))
    if adaptor.GetType() != GeomAbs_CurveType.GeomAbs_BSplineCurve:
        return None
    return adaptor.BSpline()


def edge_range(edge: TopoDS_Shape) -> tuple[float, float]:
    adaptor = BRepAdaptor_Curve(TopoDS.Edge(edge))
    return float(adaptor.FirstParameter()), float(adaptor.LastParameter())


def edge_points_mm(edge: TopoDS_Shape, count: int) -> np.ndarray:
    """(count, 3) points at equally spaced parameters of an edge (location applied), mm."""
    adaptor = BRepAdaptor_Curve(TopoDS.Edge(edge))
    ts = np.linspace(adaptor.FirstParameter(), adaptor.LastParameter(), count)
    out = np.empty((count, 3))
    for i, t in enumerate(ts):
        p = adaptor.Value(float(t))
        out[i] = (p.X(), p.Y(), p.Z())
    return out


# --------------------------------------------------------------------------------------------
# Die blocks: box, height-field face, Booleans, accurate volumes
# --------------------------------------------------------------------------------------------


def box_solid(lo_mm: Sequence[float], hi_mm: Sequence[float]) -> TopoDS_Shape:
    """Axis-aligned box solid between the corners ``lo_mm`` and ``hi_mm`` (3,), mm."""
    return BRepPrimAPI_MakeBox(gp_Pnt(*map(float, lo_mm)), gp_Pnt(*map(float, hi_mm))).Shape()


def cylinder_solid(axis_xy_mm: Sequence[float], radius_mm: float, z0_mm: float, z1_mm: float) -> TopoDS_Shape:
    """Solid cylinder of ``radius_mm`` about the vertical axis through (x, y) ``axis_xy_mm``, from
    z0 to z1 (mm)."""
    x, y = map(float, axis_xy_mm)
    axes = gp_Ax2(gp_Pnt(x, y, float(z0_mm)), gp_Dir(0.0, 0.0, 1.0))
    return BRepPrimAPI_MakeCylinder(axes, float(radius_mm), float(z1_mm) - float(z0_mm)).Shape()


def box_in_frame(rotation: np.ndarray, origin_mm: Sequence[float], lo_mm: Sequence[float], hi_mm: Sequence[float]) -> TopoDS_Shape:
    """Box [lo, hi] (mm) given in a local frame: rows of ``rotation`` (3, 3) are the local x, y, z
    axes (orthonormal, right-handed) and ``origin_mm`` (3,) its origin, both in world coordinates."""
    r = np.asarray(rotation, dtype=float)
    trsf = gp_Trsf()
    trsf.SetValues(*(float(v) for row in range(3) for v in (*r[:, row], float(origin_mm[row]))))
    return box_solid(lo_mm, hi_mm).Moved(TopLoc_Location(trsf))


def cut_all(shape: TopoDS_Shape, tools: Sequence[TopoDS_Shape]) -> TopoDS_Shape:
    """``shape`` minus every solid of ``tools`` in one Boolean (BRepAlgoAPI_Cut with a tool list,
    on OCCT's threads: the same shape as serial, half the time on 2 cores). Raises
    ``RuntimeError`` if it fails."""
    op = BRepAlgoAPI_Cut()
    op.SetArguments(_shape_list([shape]))
    op.SetTools(_shape_list(list(tools)))
    op.SetRunParallel(True)
    op.Build()
    if not op.IsDone():
        raise RuntimeError("Boolean cut failed")
    return op.Shape()


def _knots_mults(knots: np.ndarray):
    values, counts = np.unique(np.asarray(knots, dtype=float), return_counts=True)
    kn, mu = _ArrayReal(1, len(values)), _ArrayInt(1, len(values))
    for i, (k, m) in enumerate(zip(values, counts), start=1):
        kn.SetValue(i, float(k))
        mu.SetValue(i, int(m))
    return kn, mu


def height_field_face(poles_mm: np.ndarray, knots_x: np.ndarray, knots_y: np.ndarray, degree: int) -> TopoDS_Shape:
    """Face on the tensor-product B-spline surface with poles (nx, ny, 3) mm and clamped knot
    vectors ``knots_x`` (nx + degree + 1,), ``knots_y`` (ny + degree + 1,), bounded by its domain.

    With the poles' x, y at the knots' Greville abscissae the surface is the graph z = h(x, y)
    of the scalar spline with the poles' z as coefficients (linear precision), parameter u = x, v = y.
    """
    poles = np.asarray(poles_mm, dtype=float)
    arr = _ArrayPnt2(1, poles.shape[0], 1, poles.shape[1])
    for i in range(poles.shape[0]):
        for j in range(poles.shape[1]):
            arr.SetValue(i + 1, j + 1, gp_Pnt(*map(float, poles[i, j])))
    uk, um = _knots_mults(knots_x)
    vk, vm = _knots_mults(knots_y)
    surface = Geom_BSplineSurface(arr, uk, vk, um, vm, int(degree), int(degree))
    return BRepBuilderAPI_MakeFace(surface, 1e-7).Face()


def _shape_list(shapes: Sequence[TopoDS_Shape]):
    out = _ShapeList()
    for s in shapes:
        out.Append(s)
    return out


def cut(shape: TopoDS_Shape, tool: TopoDS_Shape) -> TopoDS_Shape:
    """Boolean difference ``shape - tool`` (BRepAlgoAPI_Cut). Raises ``RuntimeError`` if it fails."""
    op = BRepAlgoAPI_Cut(shape, tool)
    if not op.IsDone():
        raise RuntimeError("Boolean cut failed")
    return op.Shape()


def common(shape: TopoDS_Shape, tool: TopoDS_Shape) -> TopoDS_Shape:
    """Boolean intersection (BRepAlgoAPI_Common). Raises ``RuntimeError`` if it fails."""
    op = BRepAlgoAPI_Common(shape, tool)
    if not op.IsDone():
        raise RuntimeError("Boolean common failed")
    return op.Shape()


def split_solids(shape: TopoDS_Shape, tool: TopoDS_Shape) -> list[TopoDS_Shape]:
    """The solids of ``shape`` split by ``tool`` (a face; BRepAlgoAPI_Splitter on OCCT's threads),
    in result order."""
    op = BRepAlgoAPI_Splitter()
    op.SetArguments(_shape_list([shape]))
    op.SetTools(_shape_list([tool]))
    op.SetRunParallel(True)
    op.Build()
    if not op.IsDone():
        raise RuntimeError("Boolean split failed")
    return subshapes(op.Shape(), "solid")


def volume_centre(shape: TopoDS_Shape, epsilon: float = 1e-7) -> tuple[float, np.ndarray]:
    """(volume mm^3, centre of mass (3,) mm) by adaptive integration to relative ``epsilon``.

    The default ``VolumeProperties`` (a fixed Gauss rule per face) is wrong by several % on a
    large trimmed B-spline face such as a die's parting surface, while the solid is valid: the
    adaptive rule gets the volume of a die half to 1e-6.
    """
    props = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, props, float(epsilon), False)
    c = props.CentreOfMass()
    return float(props.Mass()), np.array([c.X(), c.Y(), c.Z()])


def volume_centres(shapes: Sequence[TopoDS_Shape], reference_mm: Sequence[float], epsilon: float = 1e-7
                   ) -> list[tuple[float, np.ndarray]]:
    """(volume mm^3, centre of mass (3,) mm) of each closed shape, by the adaptive rule of
    :func:`volume_centre`, integrating a face shared by two of the shapes once.

    Each face contributes the signed volume of the cone from ``reference_mm`` (3,) over it
    (divergence theorem; one reference point for every face and shape). A face shared by two
    shapes (the same face, ``IsSame``, as the halves of a split share their parting faces)
    is integrated once: its contribution to a shape holding it with the opposite orientation
    is the negative (same centre). Same figures as :func:`volume_centre` per shape to its
    ``epsilon``; on a split die the parting faces, most of the integration time, are done once.
    """
    origin = gp_Pnt(*map(float, reference_mm))
    done: list[tuple[TopoDS_Shape, float, np.ndarray]] = []  # face, volume, volume * centre
    out = []
    for shape in shapes:
        volume, moment = 0.0, np.zeros(3)
        for f in subshapes(shape, "face"):
            hit = next(((g, v, m) for g, v, m in done if g.IsSame(f)), None)
            if hit is not None:
                sign = 1.0 if hit[0].Orientation() == f.Orientation() else -1.0
                volume, moment = volume + sign * hit[1], moment + sign * hit[2]
                continue
            face = TopoDS.Face(f)
            props = BRepGProp_Vinert()
            props.SetLocation(origin)
            surface = BRepGProp_Face(face)
            if surface.NaturalRestriction():
                props.Perform(surface, origin, float(epsilon))
            else:
                props.Perform(surface, BRepGProp_Domain(face), origin, float(epsilon))
            c = props.CentreOfMass()
            v = float(props.Mass())
            m = v * np.array([c.X(), c.Y(), c.Z()])
            done.append((f, v, m))
            volume, moment = volume + v, moment + m
        out.append((volume, moment / volume if volume else np.full(3, np.nan)))
    return out


# --------------------------------------------------------------------------------------------
# Tessellation
# --------------------------------------------------------------------------------------------


def _triangulation_nodes_mm(tri, loc: TopLoc_Location) -> np.ndarray:
    """(NbNodes, 3) nodes of a ``Poly_Triangulation`` in mm, the face's location applied.

    Read as coordinate tuples in one pass (``gp_Pnt.Coord``): OCP gives no array view of the
    nodes. A non-identity location is applied node by node with ``gp_Pnt.Transformed``, as
    OCCT does, so that the coordinates are the same to the last bit.
    """
    n = tri.NbNodes()
    if loc.IsIdentity():
        return np.array([tri.Node(i).Coord() for i in range(1, n + 1)], dtype=np.float64).reshape(-1, 3)
    trsf = loc.Transformation()
    return np.array([tri.Node(i).Transformed(trsf).Coord() for i in range(1, n + 1)], dtype=np.float64).reshape(-1, 3)


def tessellate(shape: TopoDS_Shape, linear_deflection_mm: float, angular_deflection_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate every face: (vertices (V, 3) mm, triangles (T, 3) int, outward-oriented).

    Faces are meshed by ``BRepMesh_IncrementalMesh``; vertices are not merged across faces
    (do that in the caller, e.g. manifold3d's ``Mesh.merge``). Deterministic for one input.
    """
    BRepTools.Clean_s(shape)
    BRepMesh_IncrementalMesh(shape, float(linear_deflection_mm), False, float(angular_deflection_rad), False)
    mesh = _triangulation_arrays(shape)
    BRepTools.Clean_s(shape)
    return mesh


def tessellate_graded(shapes: Sequence[TopoDS_Shape], fine_faces: Sequence[TopoDS_Shape], fine: tuple[float, float],
                      coarse: tuple[float, float], *, parallel: bool = False) -> list[tuple[np.ndarray, np.ndarray]]:
    """Triangulate ``shapes`` with (linear mm, angular rad) deflection ``fine`` on ``fine_faces``
    and ``coarse`` on every other face: one mesh (vertices, triangles) per shape, as :func:`tessellate`.

    The fine faces are meshed first; BRepMesh then keeps their triangulations and their edges'
    discretisation when it meshes the rest, so the meshes stay watertight. A face shared by two of
    the shapes is meshed once (the same triangles in both). Deterministic for one input.
    ``parallel``: BRepMesh meshes the faces of each pass on OCCT's threads (the fine faces in one
    pass, as a compound); the same triangles as without.
    """
    for shape in shapes:
        BRepTools.Clean_s(shape)
    if parallel:
        builder, fine_compound = BRep_Builder(), TopoDS_Compound()
        builder.MakeCompound(fine_compound)
        for face in fine_faces:
            builder.Add(fine_compound, face)
        BRepMesh_IncrementalMesh(fine_compound, float(fine[0]), False, float(fine[1]), True)
    else:
        for face in fine_faces:
            BRepMesh_IncrementalMesh(face, float(fine[0]), False, float(fine[1]), False)
    for shape in shapes:
        BRepMesh_IncrementalMesh(shape, float(coarse[0]), False, float(coarse[1]), bool(parallel))
    meshes = [_triangulation_arrays(shape) for shape in shapes]
    for shape in shapes:
        BRepTools.Clean_s(shape)
    return meshes


def is_planar(face: TopoDS_Shape) -> bool:
    """Whether a face lies on a plane."""
    return BRepAdaptor_Surface(TopoDS.Face(face)).GetType() == GeomAbs_SurfaceType.GeomAbs_Plane


def _triangulation_arrays(shape: TopoDS_Shape) -> tuple[np.ndarray, np.ndarray]:
    """The faces' triangulations as (vertices (V, 3) mm, triangles (T, 3), outward-oriented)."""
    verts, tris, base = [], [], 0
    for f in subshapes(shape, "face"):
        face = TopoDS.Face(f)
        loc = TopLoc_Location()
        tri = BRep_Tool.Triangulation_s(face, loc)
        if tri is None:
            raise RuntimeError("face without triangulation")
        nodes = _triangulation_nodes_mm(tri, loc)
        t = np.array([tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)], dtype=np.int64).reshape(-1, 3)
        t -= 1
        if face.Orientation() == TopAbs_Orientation.TopAbs_REVERSED:
            t = t[:, [0, 2, 1]]
        verts.append(nodes)
        tris.append(t + base)
        base += len(nodes)
    return np.concatenate(verts), np.concatenate(tris)


# --------------------------------------------------------------------------------------------
# STEP
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepHeader:
    """Fixed FILE_NAME fields of a STEP header (ISO 10303-21)."""

    name: str
    timestamp: str  # ISO 8601, e.g. "2026-01-01T00:00:00"
    author: str
    organization: str
    originating_system: str
    authorization: str
    description: str


@dataclass(frozen=True)
class StepPart:
    """One product of a STEP file: a named shape placed at ``offset_mm`` (translation, mm)."""

    name: str
    shape: TopoDS_Shape
    offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _new_document() -> TDocStd_Document:
    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    app = XCAFApp_Application.GetApplication_s()
    app.InitDocument(doc)
    XCAFDoc_DocumentTool.SetLengthUnit_s(doc, 0.001)  # document unit: mm, given in metres
    return doc


def _location(offset_mm: Sequence[float]) -> TopLoc_Location:
    trsf = gp_Trsf()
    trsf.SetTranslation(gp_Vec(*map(float, offset_mm)))
    return TopLoc_Location(trsf)


@contextlib.contextmanager
def _step_statics(values: dict[str, str | int]):
    """OCCT's process-wide STEP settings (``Interface_Static``) set to ``values`` for the
    transfer, then put back: a die designer's own ``build123d.export_step`` in the same process
    got this writer's schema and product name. The STEP controller is initialised first, so
    that the settings exist and hold OCCT's defaults (before it, they read as empty)."""
    STEPControl_Controller.Init_s()
    before = {key: Interface_Static.IVal_s(key) if isinstance(value, int) else Interface_Static.CVal_s(key)
              for key, value in values.items()}
    try:
        for key, value in values.items():
            (Interface_Static.SetIVal_s if isinstance(value, int) else Interface_Static.SetCVal_s)(key, value)
        yield
    finally:
        for key, value in before.items():
            (Interface_Static.SetIVal_s if isinstance(value, int) else Interface_Static.SetCVal_s)(key, value)


def write_step(path: str | Path, parts: Sequence[StepPart], header: StepHeader, *, schema: StepSchema = "AP242", assembly_name: str | None = None) -> None:
    """Write ``parts`` to a STEP file in millimetres with a fixed header.

    Without ``assembly_name`` each part is a top-level product named ``part.name``, placed by
    its offset. With it, the parts are instances in one assembly product of that name.
    The output depends only on the inputs: the header fields are all set here.
    """
    if schema not in _SCHEMA_VALUES:
        raise ValueError(f"step schema must be one of {sorted(_SCHEMA_VALUES)}, got {schema!r}")
    _quiet()
    STEPControl_Controller.Init_s()
    doc = _new_document()
    tool = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    tool.SetAutoNaming_s(False)
    root = None
    if assembly_name is not None:
        root = tool.NewShape()
        TDataStd_Name.Set_s(root, TCollection_ExtendedString(assembly_name))
    for part in parts:
        if root is None:
            shape = part.shape if not any(part.offset_mm) else part.shape.Moved(_location(part.offset_mm))
            label = tool.AddShape(shape, False, False)
            TDataStd_Name.Set_s(label, TCollection_ExtendedString(part.name))
        else:
            proto = tool.AddShape(part.shape, False, False)
            TDataStd_Name.Set_s(proto, TCollection_ExtendedString(part.name))
            comp = tool.AddComponent(root, proto, _location(part.offset_mm))
            TDataStd_Name.Set_s(comp, TCollection_ExtendedString(part.name))
    if root is not None:
        tool.UpdateAssemblies()

    with _step_statics({"write.step.schema": _SCHEMA_VALUES[schema], "write.step.unit": "MM",
                        "write.surfacecurve.mode": 1, "write.step.product.name": header.name}):
        writer = STEPCAFControl_Writer(XSControl_WorkSession(), False)
        writer.SetNameMode(True)
        writer.SetColorMode(False)
        writer.SetLayerMode(False)
        if not writer.Transfer(doc, STEPControl_StepModelType.STEPControl_AsIs):
            raise RuntimeError("STEP transfer failed")
        model = writer.ChangeWriter().Model()
        if root is not None:  # only an assembly's components make NEXT_ASSEMBLY_USAGE_OCCURRENCEs
            _renumber_assembly_occurrences(model)
        hdr = APIHeaderSection_MakeHeader(model)
        if not hdr.IsDone():  # OCP 7.9: the model has no header yet
            hdr = APIHeaderSection_MakeHeader(0)
        hdr.SetName(TCollection_HAsciiString(header.name))
        hdr.SetTimeStamp(TCollection_HAsciiString(header.timestamp))
        hdr.SetAuthorValue(1, TCollection_HAsciiString(header.author))
        hdr.SetOrganizationValue(1, TCollection_HAsciiString(header.organization))
        hdr.SetPreprocessorVersion(TCollection_HAsciiString(f"Open CASCADE STEP processor (OCP {OCP_VERSION})"))
        hdr.SetOriginatingSystem(TCollection_HAsciiString(header.originating_system))
        hdr.SetAuthorisation(TCollection_HAsciiString(header.authorization))
        hdr.SetDescriptionValue(1, TCollection_HAsciiString(header.description))
        hdr.Apply(model)
        path = Path(path)
        # OCCT writes through a narrow-char path; write to a plain temp name next to the target.
        fd, tmp = tempfile.mkstemp(suffix=".step", dir=path.parent)
        os.close(fd)
        try:
            status = writer.Write(tmp)
            if status != IFSelect_ReturnStatus.IFSelect_RetDone:
                raise RuntimeError(f"STEP write failed: {status}")
            mask = os.umask(0o022)
            os.umask(mask)
            os.chmod(tmp, 0o666 & ~mask)  # mkstemp makes it 0600
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)


def _renumber_assembly_occurrences(model) -> None:
    """Give NEXT_ASSEMBLY_USAGE_OCCURRENCEs the ids 1, 2, ... in file order.

    OCCT numbers them from a process-wide static counter, so a second export in the same
    process would otherwise differ from the first.
    """
    # the model's entities in file order, filtered by type in OCCT (not one Python object per
    # entity: a die pair's assembly has some 50,000)
    occurrences = model.Entities()
    occurrences.SelectType(StepRepr_NextAssemblyUsageOccurrence.get_type_descriptor_s(), True)
    k = 0
    occurrences.Start()
    while occurrences.More():
        k += 1
        occurrences.Value().SetId(TCollection_HAsciiString(str(k)))
        occurrences.Next()


@dataclass(frozen=True)
class StepContents:
    """What :func:`read_step` found: named top-level shapes, in file order."""

    names: list[str]
    shapes: list[TopoDS_Shape]


@contextmanager
def _console_into(lines: list[str]):
    """Run the block with this process's standard output and error (file descriptors 1 and
    2) sent to a temporary file, and append the lines written there to ``lines`` without
    terminal colours and OCCT's ``****`` frames. OCCT's STEP parser prints its syntax errors
    (with the line of the file) to the console instead of returning them. Only for calls
    made while no other thread writes to the console (``prebent check``)."""
    sys.stdout.flush()
    sys.stderr.flush()
    with tempfile.TemporaryFile() as tmp:
        saved = os.dup(1), os.dup(2)
        try:
            os.dup2(tmp.fileno(), 1)
            os.dup2(tmp.fileno(), 2)
            yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            tmp.seek(0)
            text = re.sub(r"\x1b\[[0-9;]*m", "", tmp.read().decode("utf-8", "replace"))
            lines.extend(line.strip(" *\t") for line in text.splitlines() if line.strip(" *\t"))


def read_step(path: str | Path) -> StepContents:
    """Read a STEP file with XCAF: (product names, shapes with placements applied).

    Raises ``ValueError`` if the file cannot be read as STEP.
    """
    _quiet()
    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    XCAFApp_Application.GetApplication_s().InitDocument(doc)
    reader = STEPCAFControl_Reader()
    reader.SetNameMode(True)
    console: list[str] = []
    with _console_into(console):
        status = reader.ReadFile(str(path))
    if status != IFSelect_ReturnStatus.IFSelect_RetDone:
        said = [line.split("Undefined Parsing:", 1)[-1].strip() for line in console]
        raise ValueError("not a readable STEP file" + (f": {'; '.join(said)}" if said else f" ({status.name})"))
    if not reader.Transfer(doc):
        raise ValueError("STEP transfer failed: the file holds no shape that could be read")
    tool = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    labels = TDF_LabelSequence()
    tool.GetFreeShapes(labels)
    names: list[str] = []
    shapes: list[TopoDS_Shape] = []

    def name_of(label: TDF_Label) -> str:
        attr = TDataStd_Name()
        if label.FindAttribute(TDataStd_Name.GetID_s(), attr):
            return attr.Get().ToExtString()
        return ""

    def visit(label: TDF_Label) -> None:
        if XCAFDoc_ShapeTool.IsAssembly_s(label):
            comps = TDF_LabelSequence()
            XCAFDoc_ShapeTool.GetComponents_s(label, comps, False)
            for i in range(1, comps.Length() + 1):
                comp = comps.Value(i)
                names.append(name_of(comp))
                shapes.append(XCAFDoc_ShapeTool.GetShape_s(comp))
        else:
            names.append(name_of(label))
            shapes.append(XCAFDoc_ShapeTool.GetShape_s(label))

    for i in range(1, labels.Length() + 1):
        visit(labels.Value(i))
    return StepContents(names, shapes)
