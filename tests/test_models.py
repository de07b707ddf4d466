"""The camera-model registry: every test iterates rigcal.calib.models(), so a new
model is tested automatically.  Peers (mrcal, OpenCV) and the manuals' formulas
(written out again here, independently of the C++) are the oracles."""
from __future__ import annotations

import cv2
import mrcal
import numpy as np
import pytest

import model_fields
from rigcal import calib
from rigcal.errors import InputError

MODELS = [info.name for info in calib.models()]
IMAGE_SIZE = (640, 480)  # (w, h) px of the imager used for the round trips

# Central-difference check (h = 1e-5 of each parameter's scale): truncation error
# O(h^2) ~ 1e-10 and round-off ~ eps*|pixel|/h ~ 1e-10, both relative to the
# column's magnitude; 1e-6 leaves margin and still catches any wrong term (those
# are off by >= 1e-3 relative).
GRADIENT_RTOL = 1e-6
# A central difference's round-off is ~eps |pixel| / h: 50 eps of margin.
ROUNDOFF_EPS = 1e-14
# Unprojection stops at 1e-11 px; round trips must close to 1e-8 px.
ROUND_TRIP_PX = 1e-8
# Agreement with mrcal / cv2: same formula in double precision, 1e-9 px (issue 2).
PEER_PX = 1e-9


def typical_params(name: str, rng: np.random.Generator) -> np.ndarray:
    """A plausible parameter vector for `name`: fx, fy ~ 600 px, centre near the
    imager's, distortion that stays one-to-one over the imager; a fisheye lens of
    fx ~ 300 px for the wide-angle models (model_fields.WIDE_ANGLE_PARAMS)."""
    info = calib.model_info(name)
    if info.wide_angle:
        return model_fields.wide_angle_params(name, rng)
    base = {"fx": 600 + 20 * rng.random(), "fy": 590 + 20 * rng.random(),
            "cx": 320 + 5 * rng.random(), "cy": 240 + 5 * rng.random()}
    if info.distortion_space == "pixels":  # Personnaz eq. 2: coefficients in 1/px, 1/px^2
        extra = {"s": 0.4, "k1": -3e-5 * (1 + rng.random()), "k2": 2e-9 * rng.random(),
                 "xc": base["cx"] + 6, "yc": base["cy"] - 4}
    else:
        extra = {"s": 0.4}
    return np.array([base.get(n, extra.get(n, 0.02 * rng.uniform(-1, 1)))
                     for n in info.param_names])


def points_in_view(rng: np.random.Generator, n: int, model: str = "pinhole",
                   params=None) -> np.ndarray:
    """(n, 3) points the model images: within a ~60 degree field of view for the
    perspective models, over the model's whole field of view (z <= 0 included)
    for the wide-angle ones."""
    if calib.model_info(model).wide_angle:
        return model_fields.points_over_field(model, params, rng, n)
    xy = rng.uniform(-0.5, 0.5, size=(n, 2))
    z = rng.uniform(1.0, 4.0, size=(n, 1))
    return np.concatenate([xy * z, z], axis=1)


def imager_grid(model: str = "pinhole", params=None, nx: int = 17,
                ny: int = 13) -> np.ndarray:
    """(K, 2) pixels: a grid over the 640x480 imager, or for a wide-angle model over
    the image of its whole field of view (model_fields.pixels_over_field)."""
    if calib.model_info(model).wide_angle:
        return model_fields.pixels_over_field(model, params)
    w, h = IMAGE_SIZE
    u, v = np.meshgrid(np.linspace(0, w - 1, nx), np.linspace(0, h - 1, ny))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def unit_rays(points: np.ndarray) -> np.ndarray:
    return points / np.linalg.norm(points, axis=-1, keepdims=True)


# ----------------------------------------------------------------- registry --

def test_registry_lists_the_required_models():
    required = {"pinhole", "pinhole_skew", "personnaz", "opencv4", "opencv5", "opencv8",
                "opencv12", *(f"camcal{i}" for i in range(7, 17))}
    assert required <= set(MODELS)
    assert {m.value for m in calib.Model} == set(MODELS)
    for info in calib.models():
        assert info.param_names[:4] == ("fx", "fy", "cx", "cy"), info.name
        assert len(set(info.param_names)) == info.num_params, info.name
    assert calib.model_info(calib.Model.OPENCV8).num_params == 12
    assert [calib.model_info(f"camcal{i}").camcal_model_id for i in range(7, 17)] == \
        list(range(7, 17))


@pytest.mark.parametrize("model", MODELS)
def test_gradients_match_central_differences(model, rng):
    params = typical_params(model, rng)
    points = points_in_view(rng, 25, model, params)
    result = calib.project(points, model, params, get_gradients=True)
    assert result.dpixels_dpoints.shape == (25, 2, 3)
    assert result.dpixels_dparams.shape == (25, 2, params.size)

    def central(f, x, scale):
        columns = []
        for i in range(x.shape[-1]):
            h = 1e-5 * scale[i]
            plus, minus = x.copy(), x.copy()
            plus[..., i] += h
            minus[..., i] -= h
            columns.append((f(plus) - f(minus)) / (2 * h))
        return np.stack(columns, axis=-1)

    numeric_points = central(lambda p: calib.project(p, model, params), points,
                             np.ones(3))
    param_scale = np.where(np.abs(params) > 0, np.abs(params), 1e-3)
    numeric_params = central(lambda q: calib.project(points, model, q), params, param_scale)
    # A column much smaller than the pixels (a splined model's knot that a point barely
    # touches) is judged against the difference's own round-off, ~eps |pixel| / h.
    roundoff = ROUNDOFF_EPS * np.abs(result.pixels).max() / (1e-5 * np.r_[np.ones(3),
                                                                         param_scale])
    for analytic, numeric, floor in ((result.dpixels_dpoints, numeric_points, roundoff[:3]),
                                     (result.dpixels_dparams, numeric_params, roundoff[3:])):
        column_scale = np.max(np.abs(analytic), axis=(0, 1), keepdims=True) + 1e-300
        error = np.maximum(np.abs(analytic - numeric) - floor, 0.0)
        assert np.max(error / column_scale) < GRADIENT_RTOL


@pytest.mark.parametrize("model", MODELS)
def test_unproject_then_project_closes_over_the_imager(model, rng):
    params = typical_params(model, rng)
    pixels = imager_grid(model, params)
    rays = calib.unproject(pixels, model, params)
    assert rays.shape == (pixels.shape[0], 3)
    assert np.all(np.isfinite(rays)), "unprojection failed inside the imager"
    if calib.model_info(model).wide_angle:  # unit rays, some at and beyond 90 degrees
        assert np.allclose(np.linalg.norm(rays, axis=1), 1.0, rtol=0, atol=1e-15)
        assert np.any(rays[:, 2] < 0) == (model_fields.max_angle(model, params) > np.pi / 2)
    else:
        assert np.all(rays[:, 2] == 1.0)
    assert np.max(np.abs(calib.project(rays, model, params) - pixels)) < ROUND_TRIP_PX


@pytest.mark.parametrize("model", MODELS)
def test_project_then_unproject_recovers_the_ray(model, rng):
    params = typical_params(model, rng)
    points = points_in_view(rng, 200, model, params)
    rays = calib.unproject(calib.project(points, model, params), model, params)
    if calib.model_info(model).wide_angle:
        assert np.max(np.abs(rays - unit_rays(points))) < 1e-9
    else:
        assert np.max(np.abs(rays - points / points[:, 2:])) < 1e-9


@pytest.mark.parametrize("model", MODELS)
def test_points_outside_the_domain_are_nan_not_garbage(model, rng):
    """Behind the camera for the perspective models; for the wide-angle ones the
    origin, the negative axis and any direction past the domain's bound."""
    params = typical_params(model, rng)
    outside = [[0.0, 0.0, 0.0], [0.0, 0.0, -2.0]]
    if not calib.model_info(model).wide_angle:
        outside.append([0.1, 0.2, -1.0])
    elif model_fields.domain_angle(model, params) < np.pi:
        angle = 1.01 * model_fields.domain_angle(model, params)
        outside.append([np.sin(angle), 0.0, np.cos(angle)])
    result = calib.project(outside, model, params, get_gradients=True)
    assert np.all(np.isnan(result.pixels))
    assert np.all(np.isnan(result.dpixels_dparams))
    assert np.all(np.isnan(result.dpixels_dpoints))


# -------------------------------------------------------------------- peers --

OPENCV_MODELS = [m.name for m in calib.models() if m.opencv_num_distortion >= 0]


def realistic_opencv_params(model: str, rng) -> np.ndarray:
    """Distortion of a real wide lens (k1 = -0.3 ...) on top of random small terms."""
    params = typical_params(model, rng)
    named = dict(zip(calib.model_info(model).param_names, params))
    wide_lens = {"k1": -0.28, "k2": 0.09, "p1": 1e-3, "p2": -5e-4, "k3": -0.012}
    named.update({k: v for k, v in wide_lens.items() if k in named})
    return np.array(list(named.values()))


@pytest.mark.parametrize("model", OPENCV_MODELS)
def test_agrees_with_mrcal_and_opencv(model, rng):
    info = calib.model_info(model)
    params = realistic_opencv_params(model, rng)
    points = points_in_view(rng, 500)
    ours = calib.project(points, model, params, get_gradients=True)

    theirs, dq_dpoints, dq_dparams = mrcal.project(points, info.mrcal_lensmodel, params,
                                                   get_gradients=True)
    assert np.max(np.abs(ours.pixels - theirs)) < PEER_PX
    assert np.allclose(ours.dpixels_dpoints, dq_dpoints, rtol=1e-9, atol=1e-9)
    assert np.allclose(ours.dpixels_dparams, dq_dparams, rtol=1e-9, atol=1e-9)

    fx, fy, cx, cy = params[:4]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    distortion = params[4:] if info.opencv_num_distortion else np.zeros(0)
    cv_pixels, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, distortion)
    assert np.max(np.abs(ours.pixels - cv_pixels[:, 0, :])) < PEER_PX


# ---------------------------------------- the manuals' formulas, written again --

def camcal_distortion(model_id: int, c: np.ndarray, x: np.ndarray, y: np.ndarray):
    """CamCal manual §2.4, model by model, transcribed independently of the C++."""
    r2 = x * x + y * y
    a, b, g, d, e = (list(c) + [0.0] * 5)[:5]
    table = {
        7: (x + a * x * r2, y + a * y * r2),
        8: (x + a * x * r2 + b * x, y + a * y * r2 + g * y),
        9: (x + a * x * r2, y + b * y * r2),
        10: (x + a * (3 * x**2 + y**2) + 2 * b * x * y, y + b * (x**2 + 3 * y**2) + 2 * a * x * y),
        11: (x + a * r2, y + a * r2),
        12: (x + a * x**2 + b * y**2, y + g * x**2 + d * y**2),
        13: (x + a * x**2 + b * y**2 + e * x * r2, y + g * x**2 + d * y**2 + e * y * r2),
        14: (x + a * (3 * x**2 + y**2) + 2 * b * x * y + g * r2,
             y + b * (x**2 + 3 * y**2) + 2 * a * x * y + g * r2),
        15: (x + a * (3 * x**2 + y**2) + 2 * b * x * y + g * x * r2,
             y + b * (x**2 + 3 * y**2) + 2 * a * x * y + g * y * r2),
        16: (x + a * r2 + b * x * r2, y + a * r2 + b * y * r2),
    }
    return table[model_id]


CAMCAL_MODELS = [m.name for m in calib.models() if m.camcal_model_id >= 0]


@pytest.mark.parametrize("model", CAMCAL_MODELS)
def test_camcal_models_follow_manual_section_2_4(model, rng):
    info = calib.model_info(model)
    params = typical_params(model, rng)
    points = points_in_view(rng, 100)
    x, y = points[:, 0] / points[:, 2], points[:, 1] / points[:, 2]
    xd, yd = camcal_distortion(info.camcal_model_id, params[4:], x, y)
    expected = np.stack([params[0] * xd + params[2], params[1] * yd + params[3]], axis=1)
    assert np.max(np.abs(calib.project(points, model, params) - expected)) < 1e-10


def test_personnaz_follows_equations_1_and_2(rng):
    params = typical_params("personnaz", rng)
    fx, fy, cx, cy, s, k1, k2, xc, yc = params
    points = points_in_view(rng, 100)
    K = np.array([[fx, s, cx], [0, fy, cy], [0, 0, 1]])  # eq. (1)
    linear = (points / points[:, 2:]) @ K.T
    offset = linear[:, :2] - [xc, yc]
    r = np.linalg.norm(offset, axis=1, keepdims=True)
    expected = [xc, yc] + (1 + k1 * r + k2 * r**2) * offset  # eq. (2)
    assert np.max(np.abs(calib.project(points, "personnaz", params) - expected)) < 1e-10


def test_pinhole_skew_is_K_of_equation_1():
    K = np.array([[700.0, 1.5, 330.0], [0, 690.0, 250.0], [0, 0, 1]])
    point = np.array([0.3, -0.2, 2.0])
    h = K @ point
    pixel = calib.project(point, "pinhole_skew", [700, 690, 330, 250, 1.5])
    assert np.allclose(pixel, h[:2] / h[2], atol=1e-12)


# ------------------------------------------------------------- broadcasting --

def test_project_and_unproject_broadcast_leading_dimensions(rng):
    params = np.stack([typical_params("opencv8", rng) for _ in range(4)])  # (4, 12)
    points = points_in_view(rng, 15).reshape(5, 1, 3, 3)  # (5, 1, 3, 3)
    pixels = calib.project(points, "opencv8", params[:, None, :])  # -> (5, 4, 3, 2)
    assert pixels.shape == (5, 4, 3, 2)
    assert np.allclose(pixels[2, 1, 0], calib.project(points[2, 0, 0], "opencv8", params[1]))
    rays = calib.unproject(pixels, "opencv8", params[:, None, :])
    assert rays.shape == (5, 4, 3, 3)
    gradients = calib.project(points, "opencv8", params[:, None, :], get_gradients=True)
    assert gradients.dpixels_dparams.shape == (5, 4, 3, 2, 12)


# The gradient path evaluates the same formulas as the plain one (a Jet's value part
# may round a division differently: 1e-12 px is ~1e3 ulp of a 1e3 px pixel).
SAME_PIXELS_PX = 1e-12


@pytest.mark.parametrize("model", MODELS)
def test_one_shared_parameter_vector_equals_one_per_row(model, rng):
    """A single (N,) vector is passed to the native code once, not copied per row:
    the results must be those of the same vector repeated (K, N)."""
    params = typical_params(model, rng)
    points = points_in_view(rng, 40, model, params)
    shared = calib.project(points, model, params, get_gradients=True)
    per_row = calib.project(points, model, np.tile(params, (40, 1)), get_gradients=True)
    for ours, theirs in zip(shared, per_row):
        assert np.array_equal(ours, theirs)
    assert np.array_equal(calib.unproject(shared.pixels, model, params),
                          calib.unproject(shared.pixels, model, np.tile(params, (40, 1))))
    plain = calib.project(points, model, params)
    assert np.max(np.abs(plain - shared.pixels)) < SAME_PIXELS_PX


def test_unproject_fails_cleanly_outside_the_one_to_one_region():
    # Strong barrel distortion folds back beyond r ~ 1.3: such pixels have no
    # valid ray, and must come back as NaN, not as a wrong ray.
    params = [600, 600, 320, 240, -0.6, 0.0, 0.0, 0.0]
    rays = calib.unproject([[320.0, 240.0], [320 + 600 * 5.0, 240.0]], "opencv4", params)
    assert np.all(np.isfinite(rays[0])) and np.all(np.isnan(rays[1]))


@pytest.mark.parametrize("call, argument", [
    (lambda: calib.project([[0, 0, 1.0]], "no_such_model", [1, 1, 0, 0]), "model"),
    (lambda: calib.project([[0, 0, 1.0]], "pinhole", [1, 1, 0]), "params"),
    (lambda: calib.project([[0, 0]], "pinhole", [1, 1, 0, 0]), "points"),
    (lambda: calib.project(np.zeros((3, 3)), "pinhole", np.ones((2, 4))), "points"),
    (lambda: calib.project([["a", "b", "c"]], "pinhole", [1, 1, 0, 0]), "points"),
    (lambda: calib.unproject([[1.0, 2.0, 3.0]], "pinhole", [1, 1, 0, 0]), "pixels"),
    (lambda: calib.unproject([[1.0, 2.0]], "opencv8", [1, 1, 0, 0]), "params"),
])
def test_bad_inputs_raise_input_error_naming_the_argument(call, argument):
    with pytest.raises(InputError) as info:
        call()
    assert info.value.source == argument
