"""Light priors on the intrinsics the views determine least (mrcal's regularization).

Where no board was seen (an imager's corners, with a few views) the distortion terms
extrapolate freely, and the principal point trades against the camera's tilt.  A light
Gaussian prior pulls each distortion term towards 0 (the model without distortion) and
the principal point towards the imager's centre.  Its weight follows mrcal's rule: at
typical values (TYPICAL_DISTORTION, TYPICAL_CENTRE_OFFSET_PX) each group of priors costs
PRIOR_COST_FRACTION of what the observations cost at 1 px per measurement, so the priors
decide only the directions the observations leave nearly free.  The rational terms of
OpenCV's denominator (k4, k5, k6) are held 5x tighter: with all of them near 0 the
denominator stays near 1, away from the 0/0 it can otherwise reach.

The seeds' own models (personnaz, camcal*, pinhole_skew) get no prior: they are solved as
their papers solve them.

    >>> priors = regularization_priors(["opencv8"], [(1000, 800)], 640)
    >>> priors[0].index.tolist(), priors[0].scale.round(4).tolist()[:2]
    ([4, 5, 6, 7, 8, 9, 10, 11, 2, 3], [0.2236, 0.2236])
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from rigcal.calib.models import model_info, parse_configured_name
from rigcal.errors import InputError

#: The priors' total cost per group at typical values, as a fraction of the observations'
#: cost at 1 px per measurement (mrcal's 0.5 % / 2).
PRIOR_COST_FRACTION = 0.0025
#: A typical distortion parameter's magnitude and principal-point offset (px).
TYPICAL_DISTORTION = 2.0
TYPICAL_CENTRE_OFFSET_PX = 500.0
#: How much tighter OpenCV's rational denominator terms are held.
RATIONAL_TIGHTER = 5.0
#: How much tighter a splined model's knot values (dux, duy) are held: mrcal's typical
#: knot value is 0.2, not 2.0 (its radial weight; the tangential one is SPLINED_TANGENTIAL
#: times that).
SPLINED_TIGHTER = 10.0

#: How much harder a splined knot's tangential component is pulled than its radial one
#: (mrcal's directional regularization: noise would otherwise curl the knots' field,
#: trading with the camera's roll; the centre knot of an odd grid is pulled alike).
SPLINED_TANGENTIAL = 10.0

#: The distortion parameters pulled to 0, by model; models not listed have none.
_DISTORTION = {
    "opencv4": ("k1", "k2", "p1", "p2"),
    "opencv5": ("k1", "k2", "p1", "p2", "k3"),
    "opencv8": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "opencv12": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4"),
    "kannala_brandt": ("k1", "k2", "k3", "k4"),
    "mei": ("k1", "k2", "p1", "p2"),
}
_RATIONAL = {"opencv8": ("k4", "k5", "k6"), "opencv12": ("k4", "k5", "k6")}
#: The models whose principal point is pulled to the imager's centre.
_CENTRED = frozenset(_DISTORTION) | {"pinhole", "stereographic", "double_sphere", "eucm",
                                     "splined_stereographic"}


@dataclasses.dataclass(frozen=True)
class IntrinsicsPrior:
    """One camera's prior: residuals scale_i (params[index_i] - target_i)
    + cross_i (params[partner_i] - target of partner_i), in the units of a pixel residual.

    index    (n,) int   parameter indices in the model's order
    target   (n,)       the values pulled towards
    scale    (n,) > 0   1 / the prior's std in those parameters' units, times 1 px
    partner  (n,) int   or None: a second parameter the row weights (one of `index`), -1
                        for none; rows with partners are a square root (upper
                        triangular, positive diagonal) of a non-diagonal prior
    cross    (n,)       or None: the partner's weight (0 where partner is -1)
    """

    index: np.ndarray
    target: np.ndarray
    scale: np.ndarray
    partner: np.ndarray | None = None
    cross: np.ndarray | None = None

    @property
    def size(self) -> int:
        return int(self.index.size)

    def partners(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(partner (n,) int, -1 none; its target (n,); cross (n,)), zeros without."""
        if self.partner is None:
            return np.full(self.size, -1), np.zeros(self.size), np.zeros(self.size)
        partner = np.asarray(self.partner, int)
        target_of = dict(zip(np.asarray(self.index).tolist(), np.asarray(self.target).tolist()))
        partner_target = np.array([target_of.get(int(j), 0.0) for j in partner])
        return partner, partner_target, np.asarray(self.cross, float)

    def residuals(self, params: np.ndarray) -> np.ndarray:
        """(n,) the rows at params (N,)."""
        r = self.scale * (params[self.index] - self.target)
        partner, partner_target, cross = self.partners()
        paired = partner >= 0
        r[paired] += cross[paired] * (params[partner[paired]] - partner_target[paired])
        return r


def _distortion_indices(model: str) -> tuple[list[int], list[float]]:
    """The indices of `model`'s regularized distortion terms and their relative weights."""
    info = model_info(model)
    if info.family == "splined_stereographic":   # every knot value
        return list(range(4, info.num_params)), [SPLINED_TIGHTER] * (info.num_params - 4)
    names = info.param_names
    chosen = _DISTORTION.get(model, ())
    rational = _RATIONAL.get(model, ())
    return ([names.index(n) for n in chosen],
            [RATIONAL_TIGHTER if n in rational else 1.0 for n in chosen])


def _centred(model: str) -> bool:
    """Whether `model`'s principal point is pulled to the imager's centre (by family)."""
    return model_info(model).family in _CENTRED


def board_measurements(observations, num_target_points: int) -> int:
    """mrcal's measurement count that scales the priors: 2 per target point in every view
    (camera, position) of calib.bundle.Observations, seen or not, so that the priors of a
    view do not depend on how much of the board it saw (and match mrcal's exactly)."""
    views = np.unique(np.stack([observations.camera, observations.position]), axis=1)
    return 2 * num_target_points * views.shape[1]


def regularization_priors(models: Sequence[str], image_sizes: Sequence[tuple[int, int]],
                          num_measurements: int) -> list[IntrinsicsPrior]:
    """The mrcal-style priors of C cameras, one IntrinsicsPrior each (size 0: none).

    models            (C,) registered model names
    image_sizes       (C,) (width, height) px: the principal point is pulled to
                      ((width - 1) / 2, (height - 1) / 2)
    num_measurements  the observations' measurement count (board_measurements)
    """
    if len(image_sizes) != len(models):
        raise InputError(f"has {len(image_sizes)} entries for {len(models)} cameras",
                         source="image_sizes")
    if num_measurements <= 0:
        raise InputError(f"must be > 0, got {num_measurements}", source="num_measurements")
    distortion = [_distortion_indices(m) for m in models]
    num_distortion = sum(len(index) for index, _ in distortion)
    num_centre = 2 * sum(_centred(m) for m in models)
    budget = PRIOR_COST_FRACTION * num_measurements
    distortion_scale = np.sqrt(budget / max(num_distortion, 1)) / TYPICAL_DISTORTION
    centre_scale = np.sqrt(budget / max(num_centre, 1)) / TYPICAL_CENTRE_OFFSET_PX
    priors = []
    for model, (width, height), (index, weight) in zip(models, image_sizes, distortion):
        target = [0.0] * len(index)
        scale = [distortion_scale * w for w in weight]
        if _centred(model):
            index = index + [2, 3]
            target += [(width - 1) / 2.0, (height - 1) / 2.0]
            scale += [centre_scale, centre_scale]
        partner, cross = None, None
        if model_info(model).family == "splined_stereographic":
            scale, partner, cross = _knot_rows(model, scale, len(index))
        priors.append(IntrinsicsPrior(np.asarray(index, dtype=int),
                                      np.asarray(target, dtype=float),
                                      np.asarray(scale, dtype=float), partner, cross))
    return priors


def _knot_rows(model: str, scale: list[float], num_rows: int):
    """A splined model's knot rows (its first 2 Nx Ny rows, (dux, duy) of each knot in
    order, the principal point's after them): each knot's radial pull at its scale and
    its tangential pull SPLINED_TANGENTIAL times harder, as the upper-triangular square
    root [[a, b], [0, c]] of the 2 x 2 form s^2 (u u^T + k^2 u' u'^T) (u the knot's
    direction from the grid's centre, u' its normal).  -> (scale, partner, cross) (n,)."""
    config = parse_configured_name(model)[1]
    nx, ny = int(config["Nx"]), int(config["Ny"])
    scale = np.asarray(scale, float)
    partner, cross = np.full(num_rows, -1), np.zeros(num_rows)
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny))               # row-major knots
    u = np.stack([2.0 * ix - nx + 1, 2.0 * iy - ny + 1], -1).reshape(-1, 2)
    norm = np.linalg.norm(u, axis=1)
    centre = norm == 0
    u = np.where(centre[:, None], [1.0, 0.0], u / np.where(centre, 1.0, norm)[:, None])
    k = np.where(centre, 1.0, SPLINED_TANGENTIAL)
    s = scale[0:2 * nx * ny:2]
    q11 = s**2 * (u[:, 0]**2 + k**2 * u[:, 1]**2)
    q12 = s**2 * u[:, 0] * u[:, 1] * (1.0 - k**2)
    a = np.sqrt(q11)
    b = q12 / a
    c = s**2 * k / a                                  # det = s^4 k^2 = (a c)^2
    dux = 4 + 2 * np.arange(nx * ny)
    scale[0:2 * nx * ny:2], scale[1:2 * nx * ny:2] = a, c
    partner[0:2 * nx * ny:2], cross[0:2 * nx * ny:2] = dux + 1, b
    return scale, partner, cross
