"""A standard rod's exact centre curve in the CAD kernel and the solid swept along it.

Frame and units: the standard rod's own frame (start S(t0) at the origin, chord along +z), mm.
The curve runs from the sacral end (t0) to the T10 end (t1); the optional proximal extension is
a straight, tangent-continuous piece beyond the T10 end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np

from ..bspline import StandardCurve
from ..errors import StudyError
from . import kernel

CurveLike = Union[StandardCurve, dict, str, Path]


@dataclass(frozen=True)
class RodGeometry:
    """Everything built for one rod, as raw kernel shapes (no build123d / CadQuery types).

    ``curve``: the input curve. ``kernel_curve``: the ``Geom_BSplineCurve`` on the method's knot
    vector (unclamped uniform as given, range [t_degree, t_n]). ``clamped_curve``: its exact
    clamped equivalent on ``curve.domain``. ``centre_wire``: the clamped edge, plus the straight
    extension edge if any. ``solid``: the swept ``TopoDS_Solid``. ``centre_length_mm``: length
    of ``centre_wire`` (curve + extension).
    """

    name: str
    curve: StandardCurve
    diameter_mm: float
    proximal_extension_mm: float
    kernel_curve: Any
    clamped_curve: Any
    centre_wire: Any
    solid: Any
    centre_length_mm: float

    @property
    def radius_mm(self) -> float:
        return 0.5 * self.diameter_mm


@dataclass(frozen=True)
class RodSpec:
    """What a solid from :func:`rod_solid` remembers of its rod (``solid.prebent_rod``).

    Plain data only (no kernel handles), so that build123d can copy the solid (``moved``,
    booleans deep-copy it).
    """

    name: str
    curve: StandardCurve
    diameter_mm: float
    proximal_extension_mm: float


def as_curve(curve: CurveLike) -> StandardCurve:
    """A ``StandardCurve`` from a curve, a standard rod's JSON dict, or the path of its JSON file."""
    if isinstance(curve, StandardCurve):
        return curve
    if isinstance(curve, dict):
        return StandardCurve.from_json_dict(curve)
    if isinstance(curve, (str, Path)):
        return StandardCurve.load(curve)
    raise TypeError(f"expected a StandardCurve, a standard rod JSON dict or its path, got {type(curve).__name__}")


def rod_diameter(curve: StandardCurve, diameter_mm: float | None) -> float:
    """The explicit diameter, else the curve's ``rod_diameter_mm`` from its JSON; checked > 0."""
    if diameter_mm is None:
        diameter_mm = curve.meta.get("rod_diameter_mm")
        if diameter_mm is None:
            raise StudyError(curve.name or None, "rod_diameter_mm", "missing: pass diameter_mm or put it in the rod's JSON")
    try:
        d = float(diameter_mm)
    except (TypeError, ValueError):
        raise StudyError(curve.name or None, "rod_diameter_mm", f"not a number: {diameter_mm!r}") from None
    if not (math.isfinite(d) and d > 0):
        raise StudyError(curve.name or None, "rod_diameter_mm", f"must be positive, got {diameter_mm!r}")
    return d


def _check_regular(curve: StandardCurve, samples: int = 2001) -> None:
    """The centre curve must be regular (non-zero tangent everywhere) to be swept; OCCT may crash otherwise."""
    speed = np.linalg.norm(curve(np.linspace(*curve.domain, samples), 1), axis=1)
    length = curve.length_mm(samples)
    if not (length > 1e-3 and speed.min() > 1e-9 * max(length, 1.0)):
        raise StudyError(curve.name or None, "control_points", f"degenerate centre curve (length {length:.3g} mm, a zero tangent): cannot sweep a rod along it")


def kernel_curves(curve: StandardCurve):
    """(unclamped ``Geom_BSplineCurve`` on the full knot vector, exact clamped copy on the domain)."""
    raw = kernel.bspline_curve(curve.control_points, curve.knots, curve.degree)
    return raw, kernel.clamped_copy(raw, *curve.domain)


def build_rod(curve: CurveLike, diameter_mm: float | None = None, *, proximal_extension_mm: float = 0.0) -> RodGeometry:
    """Kernel curve, centre wire and the swept solid of one rod (all mm).

    The circle of ``diameter_mm`` is swept along the centre wire in corrected-Frenet mode.
    ``proximal_extension_mm`` > 0 adds a straight edge of that length along the end tangent
    at the T10 end (t1), tangent-continuous with the curve.
    """
    c = as_curve(curve)
    d = rod_diameter(c, diameter_mm)
    ext = float(proximal_extension_mm)
    if not (math.isfinite(ext) and ext >= 0):
        raise ValueError(f"proximal_extension_mm must be zero or positive, got {proximal_extension_mm!r}")
    _check_regular(c)
    raw, clamped = kernel_curves(c)
    t0, t1 = c.domain
    edges = [kernel.edge_from_curve(clamped)]
    if ext > 0:
        end = c(t1)
        tangent = c(t1, 1)
        tangent = tangent / np.linalg.norm(tangent)
        edges.append(kernel.line_edge(end, end + ext * tangent))
    wire = kernel.wire_from_edges(edges)
    solid = kernel.sweep_circle(wire, c(t0), c(t0, 1), 0.5 * d)
    return RodGeometry(
        name=c.name,
        curve=c,
        diameter_mm=d,
        proximal_extension_mm=ext,
        kernel_curve=raw,
        clamped_curve=clamped,
        centre_wire=wire,
        solid=solid,
        centre_length_mm=kernel.length_mm(wire),
    )


def rod_solid(curve: CurveLike, diameter_mm: float | None, *, proximal_extension_mm: float = 0.0):
    """The rod as a ``build123d.Solid`` (mm, the rod's own frame), labelled with the rod's name.

    ``curve``: a ``StandardCurve``, a standard rod JSON dict, or the path of its JSON file.
    ``diameter_mm``: rod diameter; ``None`` takes ``rod_diameter_mm`` from the JSON.
    The returned solid remembers its rod (``solid.prebent_rod``, a :class:`RodSpec`), so
    ``check_solid(solid)`` can run the curve-based checks without being given the curve again.
    """
    import build123d  # the build123d extra; the CadQuery plugin wraps build_rod instead

    rod = build_rod(curve, diameter_mm, proximal_extension_mm=proximal_extension_mm)
    solid = build123d.Solid(rod.solid)
    solid.label = rod.name
    solid.prebent_rod = RodSpec(rod.name, rod.curve, rod.diameter_mm, rod.proximal_extension_mm)
    return solid
