"""CadQuery plugin: ``import prebent_cad.cad.cadquery`` adds ``cadquery.Workplane.prebentRod``.

CadQuery (OCP 7.9) and build123d (OCP 8) cannot share one environment, so this module never
imports build123d: it wraps the raw kernel solid of :func:`prebent_cad.cad.rod.build_rod` in a
``cadquery.Solid``. It needs an environment with CadQuery and without build123d:
``make cadquery-env`` builds one (``.venv-cq``: CadQuery 2.8, then this project with
``--no-deps``, then its dependencies except build123d).
"""

from __future__ import annotations

import cadquery as cq

from .rod import CurveLike, build_rod


def prebent_rod_solid(rod: CurveLike, diameter_mm: float | None = None, *, proximal_extension_mm: float = 0.0) -> cq.Solid:
    """The rod as a ``cadquery.Solid`` in its own frame (start at the origin, chord along +z), mm."""
    geometry = build_rod(rod, diameter_mm, proximal_extension_mm=proximal_extension_mm)
    solid = cq.Solid(geometry.solid)
    solid.label = geometry.name
    return solid


def prebentRod(
    self: cq.Workplane,
    rod: CurveLike,
    diameter_mm: float | None = None,
    *,
    proximal_extension_mm: float = 0.0,
    combine: bool | str = True,
    clean: bool = True,
) -> cq.Workplane:
    """Place a standard rod at each point on the stack (or at the workplane origin), in the
    CadQuery manner: the rod's own frame is mapped onto the workplane's local coordinates, and
    with ``combine`` (default True, like ``box``) it is unioned with the solid in context
    (``"cut"``/``"s"`` subtracts it, e.g. from a die block).

    ``rod``: a ``StandardCurve``, a standard rod JSON dict, or the path of its JSON file.
    ``diameter_mm``: rod diameter in mm; None takes ``rod_diameter_mm`` from the JSON.
    """
    solid = prebent_rod_solid(rod, diameter_mm, proximal_extension_mm=proximal_extension_mm)
    return self.eachpoint(lambda loc: solid.moved(loc), useLocalCoordinates=True, combine=combine, clean=clean)


cq.Workplane.prebentRod = prebentRod
