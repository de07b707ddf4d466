"""Camera models: the registry, projection with gradients, unprojection.

The registry lives in C++ (calib/native/models.h, one templated struct per model
dispatched from one list); this module is its Python face.  Every function
broadcasts over leading dimensions, like mrcal's.

    >>> import numpy as np, rigcal.calib as calib
    >>> calib.project(np.array([0.1, -0.2, 2.0]), "pinhole", [800, 800, 320, 240])
    array([360., 160.])
"""
from __future__ import annotations

import dataclasses
import enum
import re
from typing import NamedTuple

import numpy as np

from rigcal.calib import _native
from rigcal.errors import InputError


@dataclasses.dataclass(frozen=True)
class ModelInfo:
    """What the registry says about one camera model.

    name                   registry name, e.g. "opencv8"
    description, formula   human-readable; formula in the normalized plane x = X/Z, y = Y/Z
                           (r2 = x^2 + y^2) unless the model says pixels
    param_names            tuple of N names; the first four are always fx, fy, cx, cy (px)
    has_skew               K has a skew term
    has_distortion_centre  distortion about its own centre (xc, yc), not (cx, cy)
    distortion_space       "none" | "normalized" | "pixels" | "angular" (on the angle from
                           the axis: Kannala-Brandt)
    mrcal_lensmodel        exact mrcal equivalent ("LENSMODEL_OPENCV8"), "" if none
    opencv_num_distortion  length of the exact cv2 (core) distortion vector, -1 if none
    camcal_model_id        CamCal's -m id (manual §4.5), -1 if none
    wide_angle             images rays at and beyond 90 degrees from the axis (z <= 0);
                           unproject gives unit rays for it
    opencv_module          exact cv2 lens module, "fisheye" or "omnidir"; "" if none
    kalibr_model           exact Kalibr "camera_model-distortion_model", "" if none
    family                 the model's family: its name, or for a configured model (one
                           whose parameters follow a configuration: splined_stereographic)
                           the name without the configuration
    configuration          "" or the configuration as named, e.g.
                           "order=3_Nx=16_Ny=12_fov_x_deg=100" (name = family_configuration)
    """

    name: str
    description: str
    formula: str
    param_names: tuple[str, ...]
    has_skew: bool
    has_distortion_centre: bool
    distortion_space: str
    mrcal_lensmodel: str
    opencv_num_distortion: int
    camcal_model_id: int
    wide_angle: bool
    opencv_module: str
    kalibr_model: str
    family: str
    configuration: str

    @property
    def num_params(self) -> int:
        return len(self.param_names)

    @property
    def config(self) -> dict[str, int]:
        """The configuration as numbers, e.g. {"order": 3, "Nx": 16, ...}; {} if none."""
        return {key: int(value) for key, value in
                (item.split("=") for item in _config_items(self.configuration))}

    @property
    def param_groups(self) -> tuple["ParamGroup", ...]:
        """The parameters by kind, from the registry's layout: fx, fy (FOCAL), the principal
        point cx, cy (CENTRE), the skew s when the model has one (SKEW), every other
        parameter (DISTORTION, the distortion centre xc, yc included: with weak distortion
        it is barely determined and may lie far outside the image)."""
        names = self.param_names
        centre = names[2:4]
        skew = ("s",) if self.has_skew else ()
        grouped = set(names[:2] + centre + skew)
        groups = (ParamGroup(FOCAL, names[:2]), ParamGroup(CENTRE, centre),
                  ParamGroup(SKEW, skew),
                  ParamGroup(DISTORTION, tuple(n for n in names if n not in grouped)))
        return tuple(g for g in groups if g.names)


FOCAL, CENTRE, SKEW, DISTORTION = "focal length", "centre", "skew", "distortion"
#: A focal length beyond this many image widths (a 0.06 degree field of view) is a
#: damaged file, not a lens.
MAX_FOCAL_PER_SIDE = 1000.0


@dataclasses.dataclass(frozen=True)
class ParamGroup:
    """Parameters of one kind (FOCAL, CENTRE, SKEW or DISTORTION) of a model, by name."""

    kind: str
    names: tuple[str, ...]


def param_problems(model: str | Model, params, image_size=None) -> list[tuple[str, str]]:
    """(parameter name, what is wrong) for every parameter outside its group's valid range;
    [] for a usable camera.

    params (N,) in registry order; image_size (width, height) px or None (then only the
    checks that need no image: finite numbers, positive focal lengths).  Focal lengths
    must be > 0 (and at most MAX_FOCAL_PER_SIDE image sides), a centre (principal point,
    distortion centre) within one image size of the image, every parameter finite.
    """
    info = model_info(model)
    values = dict(zip(info.param_names, np.asarray(params, dtype=np.float64).reshape(-1)))
    side = None if image_size is None else float(max(image_size))
    problems = []
    for group in info.param_groups:
        for axis, name in enumerate(group.names):
            problem = _group_problem(group.kind, values[name], axis % 2, image_size, side)
            if problem:
                problems.append((name, problem))
    return problems


def _group_problem(kind: str, value: float, axis: int, image_size, side) -> str:
    """What is wrong with `value`, a parameter of group `kind` (axis 0: x, 1: y), or ""."""
    if not np.isfinite(value):
        return f"must be a finite number, got {value}"
    if kind == FOCAL:
        if not value > 0:
            return f"a focal length must be > 0 px, got {value:g}"
        if side is not None and value > MAX_FOCAL_PER_SIDE * side:
            return (f"a focal length of {value:g} px is over {MAX_FOCAL_PER_SIDE:g} times the "
                    f"image size ({side:g} px)")
    if kind == CENTRE and image_size is not None:
        extent = float(image_size[axis])
        if not -extent <= value <= 2 * extent:
            return (f"{value:g} px is more than an image size ({extent:g} px) outside the "
                    "image")
    return ""


def _load_registry() -> dict[str, ModelInfo]:
    registry = {}
    for raw in _native.model_infos():
        raw = dict(raw)
        raw["param_names"] = tuple(raw["param_names"])
        registry[raw["name"]] = ModelInfo(**raw)
    return registry


_REGISTRY: dict[str, ModelInfo] = _load_registry()
_CONFIGURED: dict[str, ModelInfo] = {}   # configured models met so far, by name

#: Enum of the registered models, generated from the C++ list (values are names; a
#: configured family's examples are keyed by name with the configuration, upper case).
Model = enum.Enum("Model", {name.upper(): name for name in _REGISTRY}, type=str)

#: The configured families (e.g. splined_stereographic) -> their configuration keys,
#: in the order names give them, with the default of each (None: no default).
CONFIGURATION_KEYS = {"splined_stereographic": {"order": 3, "Nx": 16, "Ny": 12,
                                                "fov_x_deg": None}}
#: mrcal's spelling of a configured family's name, e.g. LENSMODEL_SPLINED_STEREOGRAPHIC_...
_MRCAL_PREFIX = "LENSMODEL_"


def models() -> tuple[ModelInfo, ...]:
    """Every registered model, in registry order (a configured family by its examples)."""
    return tuple(_REGISTRY.values())


def _config_items(text: str) -> list[str]:
    """"order=3_Nx=16_fov_x_deg=100" -> ["order=3", "Nx=16", "fov_x_deg=100"] (a key
    may hold underscores, a value not); text between no key= is an item of its own."""
    return re.findall(r"[A-Za-z][A-Za-z_]*=[^_]*|[^_]+", text)


def parse_configured_name(name: str) -> tuple[str, dict[str, int | None]] | None:
    """(family, configuration) of a configured model's name in any accepted spelling, or
    None when `name` names no configured family.

    Accepted: rigcal's "splined_stereographic_order=3_Nx=16_Ny=12_fov_x_deg=100", mrcal's
    "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_...", and short ones: the family alone or
    with some keys, in any order ("splined_stereographic_Nx=24_Ny=18"); absent keys take
    CONFIGURATION_KEYS' defaults (fov_x_deg: None, to be chosen from the data).
    InputError (source "model") for a bad key or value of a known family."""
    if not isinstance(name, str):
        return None
    for family, keys in CONFIGURATION_KEYS.items():
        for prefix in (family, _MRCAL_PREFIX + family.upper()):
            if name != prefix and not name.startswith(prefix + "_"):
                continue
            config = dict(keys)
            for item in _config_items(name[len(prefix) + 1:]):
                key, _, value = item.partition("=")
                if key not in keys or not value.isdigit():
                    raise InputError(f"camera model {name!r}: {item!r} is not one of "
                                     f"{', '.join(k + '=<integer>' for k in keys)}",
                                     source="model")
                config[key] = int(value)
            return family, config
    return None


def configured_name(family: str, config: dict[str, int]) -> str:
    """rigcal's name of a configured model, e.g. splined_stereographic_order=3_Nx=16_..."""
    return family + "".join(f"_{key}={int(config[key])}" for key in CONFIGURATION_KEYS[family])


def model_info(model: str | Model) -> ModelInfo:
    """The ModelInfo of `model`: a name such as "opencv8", a Model, or a configured
    model's name in any spelling parse_configured_name accepts, configuration complete
    (its info's name is then rigcal's spelling)."""
    name = model.value if isinstance(model, Model) else model
    if isinstance(name, str) and name in _REGISTRY:
        return _REGISTRY[name]
    if isinstance(name, str) and name in _CONFIGURED:
        return _CONFIGURED[name]
    parsed = parse_configured_name(name)
    if parsed is None:
        raise InputError(f"unknown camera model {name!r}; known: {', '.join(_REGISTRY)} "
                         f"(configured: {', '.join(CONFIGURATION_KEYS)}, e.g. "
                         f"{configured_name('splined_stereographic', _EXAMPLE_CONFIG)})",
                         source="model")
    family, config = parsed
    missing = [key for key, value in config.items() if value is None]
    if missing:
        raise InputError(f"camera model {name!r} needs its {', '.join(missing)} (e.g. "
                         f"{configured_name(family, _with_example(config))}); "
                         "`rigcal calibrate` chooses fov_x_deg from the data", source="model")
    canonical = configured_name(family, config)
    try:
        raw = dict(_native.model_info(canonical))
    except ValueError as exc:   # a configuration the model refuses (native's message)
        raise InputError(str(exc), source="model") from None
    info = ModelInfo(**{**raw, "param_names": tuple(raw["param_names"])})
    _CONFIGURED[name] = _CONFIGURED[canonical] = info
    return info


#: The configuration of the error messages' example.
_EXAMPLE_CONFIG = {"order": 3, "Nx": 16, "Ny": 12, "fov_x_deg": 100}


def _with_example(config: dict) -> dict:
    """`config` with its missing (None) values from _EXAMPLE_CONFIG."""
    return {key: _EXAMPLE_CONFIG[key] if value is None else value
            for key, value in config.items()}


class Projection(NamedTuple):
    """Result of project(..., get_gradients=True).

    pixels          (..., 2)
    dpixels_dpoints (..., 2, 3)
    dpixels_dparams (..., 2, N)
    """

    pixels: np.ndarray
    dpixels_dpoints: np.ndarray
    dpixels_dparams: np.ndarray


def _as_float_array(value, argument: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"must be an array of numbers ({exc})", source=argument) from None
    return array


def _broadcast_rows(data: np.ndarray, data_name: str, width: int,
                    params: np.ndarray, num_params: int, model: str):
    """Broadcasts data (..., width) with params (..., N); returns rows of data (K, width),
    rows of params (K, N), or (1, N) when params is one vector, and the leading shape."""
    if data.ndim < 1 or data.shape[-1] != width:
        raise InputError(f"must have shape (..., {width}), got {data.shape}", source=data_name)
    if params.ndim < 1 or params.shape[-1] != num_params:
        raise InputError(f"model {model!r} takes {num_params} parameters, "
                         f"got shape {params.shape}", source="params")
    try:
        leading = np.broadcast_shapes(data.shape[:-1], params.shape[:-1])
    except ValueError:
        raise InputError(f"leading dimensions of {data_name} {data.shape[:-1]} and params "
                         f"{params.shape[:-1]} do not broadcast", source=data_name) from None
    rows_data = np.broadcast_to(data, leading + (width,)).reshape(-1, width)
    if params.size == num_params:  # one vector for every row: the native code shares it
        rows_params = params.reshape(1, num_params)
    else:
        rows_params = np.broadcast_to(params, leading + (num_params,)).reshape(-1, num_params)
    return np.ascontiguousarray(rows_data), np.ascontiguousarray(rows_params), leading


def project(points, model: str | Model, params, *, get_gradients: bool = False):
    """Projects camera-frame points to pixels.

    points  (..., 3)  point_in_cam, metres (any unit: only ratios matter)
    params  (..., N)  model parameters in registry order (model_info(model).param_names)
    Leading dimensions broadcast.  Returns pixels (..., 2), or with
    get_gradients=True a Projection(pixels, dpixels_dpoints (..., 2, 3),
    dpixels_dparams (..., 2, N)), derivatives exact (written out through the normalized
    plane for the OpenCV models, automatic differentiation for the others).
    Points that the model cannot image (z <= 0) give NaN.
    """
    info = model_info(model)
    points = _as_float_array(points, "points")
    params = _as_float_array(params, "params")
    rows_points, rows_params, leading = _broadcast_rows(
        points, "points", 3, params, info.num_params, info.name)
    outputs = _native.project(info.name, rows_points, rows_params, bool(get_gradients))
    pixels = outputs[0].reshape(leading + (2,))
    if not get_gradients:
        return pixels
    return Projection(pixels, outputs[1].reshape(leading + (2, 3)),
                      outputs[2].reshape(leading + (2, info.num_params)))


def unproject(pixels, model: str | Model, params) -> np.ndarray:
    """Back-projects pixels to rays in the camera frame.

    pixels  (..., 2)  pixel coordinates, (0, 0) = centre of the top-left pixel
    params  (..., N)  model parameters
    Returns (..., 3) rays with project(ray) == pixel: (x, y, 1) found by a damped
    Newton iteration for the perspective models, unit rays (any z, exact inverse)
    for the wide-angle ones (model_info(model).wide_angle); NaN rows where the model
    cannot be inverted there (outside its one-to-one region).  Leading dimensions
    broadcast.
    """
    info = model_info(model)
    pixels = _as_float_array(pixels, "pixels")
    params = _as_float_array(params, "params")
    rows_pixels, rows_params, leading = _broadcast_rows(
        pixels, "pixels", 2, params, info.num_params, info.name)
    return _native.unproject(info.name, rows_pixels, rows_params).reshape(leading + (3,))
