"""mrcal's splined stereographic model in a calibration: its configuration from the data
and its start from a stereographic fit (mrcal's recommended sequence, splined-models.html
"Core redundancy").

The model (calib/native/splined_models.h) is a stereographic core (fx fy cx cy) corrected
by B-spline surfaces over a grid of Nx x Ny knots spanning fov_x_deg horizontally.  Its
core and its knots are nearly redundant (a change of focal length is matched by a
bump of every knot), so, as mrcal-calibrate-cameras does, the core comes from a
LENSMODEL_STEREOGRAPHIC fit and is then held fixed while the knots are solved.

A name may leave the configuration out ("splined_stereographic", or with some keys:
calib.models.parse_configured_name); then Nx, Ny, order take their defaults and
fov_x_deg is chosen so that the knots cover the whole imager under the stereographic fit.
"""
from __future__ import annotations

import math

import numpy as np

from rigcal.calib.models import configured_name, model_info, parse_configured_name
from rigcal.errors import InputError

FAMILY = "splined_stereographic"
#: The core the knots' solve holds fixed (mrcal: do_optimize_intrinsics_core=False).
CORE = ("fx", "fy", "cx", "cy")
#: The chosen field of view exceeds the imager's by this factor in u (the outer patches
#: reach past the corners' pixels, not just to them).
FIELD_MARGIN = 1.02
#: mrcal's largest fov_x_deg in practice; a field past it is a fit gone wrong.
MAX_FOV_X_DEG = 340


#: The core is held by a stiff prior (1 / CORE_STIFFNESS px of std), not by the bundle's
#: fixed-parameter mask: Ceres applies a mask as a dense (N x N-4) Jacobian product on
#: every evaluation, which on a 388-parameter block cost 80 times the model itself
#: (measured: 12 s of a 29 s solve on the cv::omnidir corners).
CORE_STIFFNESS = 1e4


def is_splined(model: str) -> bool:
    """True when `model` names the splined family, configuration complete or not."""
    parsed = parse_configured_name(model)
    return parsed is not None and parsed[0] == FAMILY


def check_name(model: str) -> None:
    """InputError (source "model") unless `model` names a usable splined configuration,
    fov_x_deg possibly left out (checked before any solve, with the rest as given)."""
    family, config = parse_configured_name(model)
    if config["fov_x_deg"] is None:
        config["fov_x_deg"] = 100   # any valid field: the others are what is checked
    model_info(configured_name(family, config))


def knots_margin(order: int) -> int:
    """Knots past the field's edge (mrcal's layout): 2 cubic, 1 quadratic."""
    return 2 if order == 3 else 1


def field_u(stereographic_params, image_size) -> tuple[float, float]:
    """(max |u_x|, max |u_y|) over the imager's border under a stereographic camera
    (fx fy cx cy): u = ((x - cx)/fx, (y - cy)/fy) of its pixels."""
    fx, fy, cx, cy = np.asarray(stereographic_params, dtype=float)[:4]
    width, height = image_size
    xs, ys = np.array([-0.5, width - 0.5]), np.array([-0.5, height - 0.5])
    return float(np.max(np.abs(xs - cx)) / fx), float(np.max(np.abs(ys - cy)) / fy)


def resolve_name(model: str, stereographic_params, image_size) -> str:
    """rigcal's full name of the splined `model`: its given keys, defaults for the others
    and, when fov_x_deg is absent, the smallest whole degree whose knots cover the imager
    (FIELD_MARGIN) under the stereographic camera stereographic_params (4,)."""
    family, config = parse_configured_name(model)
    if config["fov_x_deg"] is None:
        ux, uy = field_u(stereographic_params, image_size)
        margin = knots_margin(config["order"])
        # the knots' spacing is the same in x and y: the y half-width is u_edge scaled
        ratio = (config["Nx"] - 1 - margin) / max(config["Ny"] - 1 - margin, 1)
        u_edge = FIELD_MARGIN * max(ux, uy * ratio)
        fov = math.ceil(math.degrees(4 * math.atan(u_edge / 2)))
        if not 0 < fov <= MAX_FOV_X_DEG:
            raise InputError(f"the stereographic fit's field ({fov} degrees across) is no "
                             f"lens a {family} grid can cover; give fov_x_deg", source="model")
        config["fov_x_deg"] = fov
    return model_info(configured_name(family, config)).name


def start_params(model: str, stereographic_params) -> np.ndarray:
    """(N,) the splined `model` (a full name) equal to the stereographic camera: its core,
    every knot 0."""
    info = model_info(model)
    params = np.zeros(info.num_params)
    params[:4] = np.asarray(stereographic_params, dtype=float)[:4]
    return params


def priors(model: str, image_size, num_measurements: int, core) -> list:
    """[IntrinsicsPrior] of a splined camera's solve: calib.regularization's light priors
    on its knots, and its core (4,) held by CORE_STIFFNESS (mrcal-calibrate-cameras: core
    not optimized)."""
    from rigcal.calib.regularization import IntrinsicsPrior, regularization_priors

    light = regularization_priors([model], [image_size], num_measurements)[0]
    knots = light.index >= len(CORE)
    partner, _, cross = light.partners()
    none = np.full(len(CORE), -1)
    return [IntrinsicsPrior(np.concatenate([np.arange(len(CORE)), light.index[knots]]),
                            np.concatenate([np.asarray(core, float)[:4], light.target[knots]]),
                            np.concatenate([np.full(len(CORE), CORE_STIFFNESS),
                                            light.scale[knots]]),
                            np.concatenate([none, partner[knots]]),
                            np.concatenate([np.zeros(len(CORE)), cross[knots]]))]
