"""B-spline curves of standard rods: knot vectors, evaluation through scipy, the JSON form."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.interpolate import BSpline

from .errors import StudyError

KnotMode = Literal["uniform", "clamped"]


def knot_vector(degree: int, control_points: int, mode: KnotMode = "uniform") -> np.ndarray:
    """Knot vector of a B-spline with ``control_points`` coefficients, domain [0, 1].

    ``uniform``: the method's equally spaced, unclamped knots t_0..t_m (m = n_ctrl + degree),
    scaled so that the curve's domain [t_degree, t_{m-degree}] is [0, 1].
    ``clamped``: end knots repeated degree + 1 times, inner knots equally spaced.
    """
    if control_points <= degree:
        raise ValueError("control_points must exceed degree")
    spans = control_points - degree
    if mode == "uniform":
        return (np.arange(control_points + degree + 1, dtype=float) - degree) / spans
    if mode == "clamped":
        inner = np.linspace(0.0, 1.0, spans + 1)
        return np.concatenate([np.zeros(degree), inner, np.ones(degree)])
    raise ValueError(f"unknown knot mode {mode!r}")


@dataclass(frozen=True)
class StandardCurve:
    """A B-spline centre curve in millimetres.

    ``control_points`` is (n, 3) mm, ``knots`` has n + degree + 1 entries, and the curve is
    defined on ``domain`` = (t_degree, t_{n}) of the knot vector. In a standard rod's JSON the
    frame is: start point S(t_start) at the origin, the chord to S(t_end) along +z, +x towards
    the curve point farthest from that chord.
    """

    degree: int
    knots: np.ndarray
    control_points: np.ndarray
    domain: tuple[float, float]
    name: str = ""
    meta: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def spline(self) -> BSpline:
        return BSpline(self.knots, self.control_points, self.degree, extrapolate=False)

    def __call__(self, t: np.ndarray | float, nu: int = 0) -> np.ndarray:
        """Points (or the nu-th derivative) at parameters t, clipped to the domain. mm."""
        t = np.clip(np.asarray(t, dtype=float), *self.domain)
        return BSpline(self.knots, self.control_points, self.degree, extrapolate=True)(t, nu)

    def sample(self, count: int) -> np.ndarray:
        """(count, 3) points at equally spaced parameters over the domain, mm."""
        return self(np.linspace(*self.domain, count))

    def length_mm(self, samples: int = 4001) -> float:
        pts = self.sample(samples)
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "StandardCurve":
        """The curve under x -> R x + t (B-splines are affine invariant)."""
        cp = self.control_points @ np.asarray(rotation).T + np.asarray(translation)
        return StandardCurve(self.degree, self.knots, cp, self.domain, self.name, self.meta)

    def to_json_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "degree": int(self.degree),
            "knots": [float(k) for k in self.knots],
            "control_points": [[float(v) for v in p] for p in self.control_points],
            "domain": [float(self.domain[0]), float(self.domain[1])],
            **self.meta,
        }

    @staticmethod
    def from_json_dict(data: dict[str, Any], file: str | Path | None = None) -> "StandardCurve":
        """Validate and build a curve from a standard rod's JSON (``standard_rods/<name>.json``)."""
        try:
            degree = data["degree"]
            knots = np.asarray(data["knots"], dtype=float)
            cp = np.asarray(data["control_points"], dtype=float)
            domain = data.get("domain", [knots[degree], knots[len(knots) - degree - 1]])
        except KeyError as exc:
            raise StudyError(file, exc.args[0], "missing") from None
        except (TypeError, ValueError) as exc:
            raise StudyError(file, "knots/control_points", f"not numeric: {exc}") from None
        if not isinstance(degree, int) or degree < 1:
            raise StudyError(file, "degree", f"must be a positive integer, got {degree!r}")
        if cp.ndim != 2 or cp.shape[1] != 3 or len(cp) <= degree:
            raise StudyError(file, "control_points", f"must be a list of more than {degree} [x, y, z] points")
        if knots.ndim != 1 or len(knots) != len(cp) + degree + 1:
            raise StudyError(file, "knots", f"must have {len(cp) + degree + 1} values for {len(cp)} control points of degree {degree}")
        if not (np.all(np.isfinite(knots)) and np.all(np.isfinite(cp))):
            raise StudyError(file, "control_points", "NaN or infinite values")
        if np.any(np.diff(knots) < 0):
            raise StudyError(file, "knots", "must be non-decreasing")
        t0, t1 = float(domain[0]), float(domain[1])
        if not (knots[degree] - 1e-12 <= t0 < t1 <= knots[len(cp)] + 1e-12):
            raise StudyError(file, "domain", f"must lie in [{knots[degree]}, {knots[len(cp)]}]")
        known = {"name", "degree", "knots", "control_points", "domain"}
        meta = {k: v for k, v in data.items() if k not in known}
        return StandardCurve(degree, knots, cp, (t0, t1), str(data.get("name", "")), meta)

    @staticmethod
    def load(path: str | Path) -> "StandardCurve":
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise StudyError(path, None, "file not found") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise StudyError(path, None, f"not valid JSON: {exc}") from None
        if not isinstance(data, dict):
            raise StudyError(path, None, "must hold a JSON object")
        return StandardCurve.from_json_dict(data, path)
