"""The field of view of the wide-angle models, written out from their papers'
domains independently of the C++: points and pixels over a model's whole field of
view (z <= 0 included), for the registry-wide tests (test_models.py) and the peer
comparisons (test_fisheye_models.py)."""
from __future__ import annotations

import numpy as np

from rigcal import calib

# A fisheye lens of fx ~ 300 px per model, the coefficients of real lenses
# (Mei: BoofCV's fisheye, xi > 1 so that the 1/xi bound is exercised; double
# sphere / EUCM: Usenko et al. 2018 Table 2 magnitudes).
WIDE_ANGLE_PARAMS = {
    "kannala_brandt": {"k1": 0.01, "k2": -0.002, "k3": 3e-4, "k4": -2e-5},
    "mei": {"xi": 1.1, "k1": -0.1, "k2": 0.02, "p1": 1e-3, "p2": -1e-3},
    "double_sphere": {"xi": -0.2, "alpha": 0.6},
    "eucm": {"alpha": 0.6, "beta": 1.1},
    "stereographic": {},
}
#: The registry's examples of mrcal's splined stereographic model (calib.models()): their
#: knots' values (dux, duy) are drawn in +-SPLINE_DELTA, a correction of a few percent of
#: u whose slope (~ SPLINE_DELTA x knots per u) keeps the map one-to-one.
SPLINED = [info.name for info in calib.models() if info.family == "splined_stereographic"]
SPLINE_DELTA = 0.01
WIDE_ANGLE_PARAMS.update({name: {} for name in SPLINED})
# Points and pixels stay this fraction of the domain's bound inside it.
FIELD_MARGIN = 0.97


def wide_angle_params(name: str, rng: np.random.Generator) -> np.ndarray:
    """(N,) parameters of a ~300 px fisheye for wide-angle model `name`, each
    coefficient within 10 % of WIDE_ANGLE_PARAMS."""
    info = calib.model_info(name)
    values = {"fx": 300 + 20 * rng.random(), "fy": 295 + 20 * rng.random(),
              "cx": 320 + 5 * rng.random(), "cy": 240 + 5 * rng.random()}
    for key, value in WIDE_ANGLE_PARAMS[name].items():
        values[key] = value * (1 + 0.1 * rng.uniform(-1, 1))
    knots = rng.uniform(-SPLINE_DELTA, SPLINE_DELTA, info.num_params - 4)
    return np.concatenate([[values[n] for n in info.param_names[:4]],
                           [values[n] for n in info.param_names[4:]] if not info.configuration
                           else knots])


def splined_field_u(config: dict) -> tuple[float, float]:
    """The half-widths (u_x, u_y) of the normalized stereographic image u that a splined
    model's knots span (mrcal's layout, written out: knots 1/k apart, k = (Nx - 1 - m) /
    (2 u_edge), u_edge = 2 tan(fov_x/4), m = 2 knots (cubic) or 1 (quadratic) past the
    edges; the y half-width by the same spacing)."""
    margin = 2 if config["order"] == 3 else 1
    u_edge = 2 * np.tan(np.radians(config["fov_x_deg"]) / 4)
    spacing = 2 * u_edge / (config["Nx"] - 1 - margin)
    return u_edge, spacing * (config["Ny"] - 1 - margin) / 2


def _unified_bound(xi: float) -> float:
    """Mei / UCM: one-to-one where z > -w |P|, w = xi (xi <= 1) or 1/xi."""
    return 1 / xi if xi > 1 else xi


def _alpha_bound(alpha: float) -> float:
    """Usenko et al. 2018: w1 = alpha/(1 - alpha) for alpha <= 0.5, else (1 - alpha)/alpha."""
    return alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha


def _kannala_brandt_max_angle(k) -> float:
    """pi, or the first zero of d theta_d / d theta (where the image folds back)."""
    theta = np.linspace(0, np.pi, 200001)[1:]
    t2 = theta**2
    slope = 1 + 3 * k[0] * t2 + 5 * k[1] * t2**2 + 7 * k[2] * t2**3 + 9 * k[3] * t2**4
    folded = np.flatnonzero(slope <= 0)
    return float(theta[folded[0] - 1]) if folded.size else np.pi


def _double_sphere_max_angle(p) -> float:
    """Usenko et al. 2018: z > -w2 |P|, w2 = (w1 + xi)/sqrt(2 w1 xi + xi^2 + 1)."""
    w1, xi = _alpha_bound(p["alpha"]), p["xi"]
    return float(np.arccos(-(w1 + xi) / np.sqrt(2 * w1 * xi + xi**2 + 1)))


def _eucm_max_angle(p) -> float:
    """z > -w rho, rho = sqrt(beta r^2 + z^2): |tan theta| > sqrt((1 - w^2)/(w^2 beta))."""
    w = _alpha_bound(p["alpha"])
    if w >= 1:
        return np.pi
    return float(np.pi - np.arctan(np.sqrt((1 - w**2) / (w**2 * p["beta"]))))


#: Per wide-angle model: its parameters by name -> the largest angle (rad) it images
#: one-to-one.
_MAX_ANGLE = {
    "kannala_brandt": lambda p: _kannala_brandt_max_angle([p["k1"], p["k2"], p["k3"], p["k4"]]),
    "mei": lambda p: float(np.arccos(-_unified_bound(p["xi"]))),
    "double_sphere": _double_sphere_max_angle,
    "eucm": _eucm_max_angle,
    "stereographic": lambda p: np.pi,
}
# A splined model's field: the circle inside its knots' rectangle (it projects beyond,
# extrapolating its outer patches as mrcal does, but is no lens there).
_MAX_ANGLE.update({name: (lambda p, name=name: float(
    2 * np.arctan(min(splined_field_u(calib.model_info(name).config)) / 2)))
    for name in SPLINED})


def domain_angle(model: str, params) -> float:
    """The largest angle (rad) `model` projects at all: its one-to-one field, or the
    whole sphere but the negative axis for the splined models (their extrapolation)."""
    return np.pi if model in SPLINED else max_angle(model, params)


def max_angle(model: str, params) -> float:
    """The largest angle from the optical axis (rad) that `model` images one-to-one."""
    p = dict(zip(calib.model_info(model).param_names, np.asarray(params, dtype=float)))
    return _MAX_ANGLE[model](p)


def directions(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """(..., 3) unit rays at angle theta from the axis, azimuth phi."""
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                     np.cos(theta)], axis=-1)


def points_over_field(model: str, params, rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) points over the model's whole field of view, up to FIELD_MARGIN of its
    bound, at 1-4 m; the first on the optical axis (a branch of its own)."""
    theta = FIELD_MARGIN * max_angle(model, params) * np.sqrt(rng.random(n))
    theta[0] = 0.0
    rays = directions(theta, rng.uniform(0, 2 * np.pi, n))
    return rays * rng.uniform(1.0, 4.0, (n, 1))


def pixels_over_field(model: str, params, steps: int = 25) -> np.ndarray:
    """(K, 2) a grid of pixels inside the image of the field of view (the normalized
    radius below that of every pixel of the ring at FIELD_MARGIN of the bound)."""
    params = np.asarray(params, dtype=float)
    fx, fy, cx, cy = params[:4]
    ring = directions(np.full(720, FIELD_MARGIN * max_angle(model, params)),
                      np.linspace(0, 2 * np.pi, 720, endpoint=False))
    edge = calib.project(ring, model, params)
    radius = np.hypot((edge[:, 0] - cx) / fx, (edge[:, 1] - cy) / fy)
    limit = radius.min()
    m = np.linspace(-limit, limit, steps)
    mx, my = (a.ravel() for a in np.meshgrid(m, m))
    inside = np.hypot(mx, my) < limit
    return np.stack([fx * mx[inside] + cx, fy * my[inside] + cy], axis=1)
