"""Whole-tag template fits of AprilTag corners (targets/native/tag_template_fit.cc via
targets.apriltag_refine.refine_tags_by_template): corners and blur recovered on supersampled renders
of a tag under perspective, the covariance predicts the scatter, a wrong code fits worse, the
AprilGrid layout is the printed grid, bad inputs; on a real EuRoC frame the corners lie on one
homography (after undistortion) better than the per-side edge fits' do."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from rigcal.targets.aprilgrid_layout import aprilgrid_layout
from rigcal.targets.apriltag_refine import (_UNIT_SQUARE_CORNERS, UNCHECKED_STEP_PX,
                                            plain_tag_layout, refine_tags_by_template)
from rigcal.targets.specs.aprilgrid import AprilGridSpec

SUPERSAMPLE = 12   # samples per pixel side; blur applied at that resolution (optics first)
BLACK, WHITE = 35.0, 215.0
SIZE = 88
TAG_ID = 5
LAYOUT = plain_tag_layout("tag36h11", 1)
CELLS = LAYOUT.cells   # 8 cells across tag36h11's black square


def homography(*, tilt_deg: float, roll_deg: float = 20.0, side_px: float = 44.0) -> np.ndarray:
    """(3, 3) tag cells -> pixels: a square tag of side_px, rolled, tilted about the image's
    x axis by tilt_deg seen from 4 tag sides away (perspective), centred in the image."""
    a, t = np.radians(roll_deg), np.radians(tilt_deg)
    scale = side_px / CELLS
    centre = np.array([CELLS / 2, CELLS / 2])
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    # A plane tilted by t, seen by a pinhole camera at distance d: x = f X / (d + Y sin t) ...
    d = 4.0 * CELLS
    A = np.eye(3)
    A[:2, :2] = R * scale
    A[:2, 2] = -R @ centre * scale
    tilt = np.array([[1.0, 0, 0], [0, np.cos(t), 0], [0, np.sin(t) / d / scale, 1.0]])
    shift = np.array([[1.0, 0, (SIZE - 1) / 2], [0, 1.0, (SIZE - 1) / 2], [0, 0, 1.0]])
    return shift @ tilt @ A


def tag_corners_px(H: np.ndarray) -> np.ndarray:
    return cv2.perspectiveTransform((_UNIT_SQUARE_CORNERS * CELLS)[None].astype(float), H)[0]


def render(H: np.ndarray, *, blur_px: float, noise: float, rng, tag_id: int = TAG_ID
           ) -> np.ndarray:
    """(SIZE, SIZE) uint8: the plain tag warped by H on white paper, point-sampled on a
    SUPERSAMPLE-fold grid, blurred there, averaged over each pixel, plus Gaussian noise."""
    s = SUPERSAMPLE
    axis = (np.arange(SIZE * s) + 0.5) / s - 0.5
    x, y = np.meshgrid(axis, axis)
    uvw = np.linalg.inv(H) @ np.stack([x.ravel(), y.ravel(), np.ones(x.size)])
    u, v = uvw[0] / uvw[2], uvw[1] / uvw[2]
    code = LAYOUT.values[tag_id][1:-1, 1:-1]
    inside = (u >= 0) & (u < CELLS) & (v >= 0) & (v < CELLS)
    iu, iv = np.clip(u.astype(int), 0, CELLS - 1), np.clip(v.astype(int), 0, CELLS - 1)
    albedo = np.where(inside, code[iv, iu], 1.0).reshape(x.shape).astype(np.float32)
    fine = BLACK + (WHITE - BLACK) * albedo
    if blur_px > 0:
        fine = cv2.GaussianBlur(fine, (0, 0), blur_px * s)
    image = fine.reshape(SIZE, s, SIZE, s).mean(axis=(1, 3))
    image = image + rng.normal(0.0, noise * 255.0, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def fit(image, truth, *, start_error_px, rng, tag_id=TAG_ID, layout=LAYOUT):
    start = truth + rng.uniform(-start_error_px, start_error_px, truth.shape)
    return refine_tags_by_template(image, start[None], np.array([tag_id]), layout)


# Noiseless renders: the model's approximations (the per-axis footprint product at cell
# corners, blur on the pixel grid) leave a worst corner of 0.008-0.016 px at 0 deg and
# 0.016-0.023 px at 60 deg under this strong perspective (0.04-0.066 px with the former
# equal-variance box footprint; 0.009-0.019 px with the Huber weights from the third iteration
# instead of the second); the per-side edge fits left 0.2 px RMS on 60-degree AprilGrid
# renders with 1.5 px blur.
NOISELESS_CORNER_TOLERANCE_PX = 0.03
# The model blurs the box-integrated pattern with a discrete Gaussian on the pixel grid; the
# optics blur continuously.  The two differ by a fraction of the pixel's own variance (1/12
# px^2), so the fitted sigma is 0.04-0.10 px above the optics' (measured 0.6 -> 0.69-0.70,
# 1.5 -> 1.54-1.56); the corners are unaffected (the difference is even about every edge).
BLUR_TOLERANCE_PX = 0.15
# A clean render's own code explains ~0.999 of its grey-level variance (8-bit quantisation and
# 1 % noise are the rest); another tag36h11 code differs in >= 11 of 36 data bits and
# explained 0.42 in test_a_wrong_code_explains_less: a 0.1 margin is far inside that gap.
RIGHT_CODE_MIN_EXPLAINED = 0.99
WRONG_CODE_MIN_SHORTFALL = 0.1


@pytest.mark.parametrize("tilt_deg", [0.0, 60.0])
@pytest.mark.parametrize("blur_px", [0.6, 1.5])
def test_corners_and_blur_are_recovered_without_noise(tilt_deg, blur_px, rng):
    H = homography(tilt_deg=tilt_deg)
    truth = tag_corners_px(H)
    image = render(H, blur_px=blur_px, noise=0.0, rng=rng)
    result = fit(image, truth, start_error_px=1.0, rng=rng)
    assert result.ok[0]
    error = np.linalg.norm(result.corners[0] - truth, axis=1)
    print(f"tilt {tilt_deg} blur {blur_px}: worst corner {error.max():.4f} px, "
          f"fitted blur {result.sigma[0]:.3f} px")
    assert error.max() < NOISELESS_CORNER_TOLERANCE_PX, error
    assert abs(result.sigma[0] - blur_px) < BLUR_TOLERANCE_PX
    assert result.explained[0] > RIGHT_CODE_MIN_EXPLAINED


def test_covariance_predicts_the_scatter(rng):
    """Over noise draws the corner errors' NEES (e^T C^-1 e per corner) averages to 2."""
    H = homography(tilt_deg=45.0)
    truth = tag_corners_px(H)
    clean = render(H, blur_px=1.0, noise=0.0, rng=rng).astype(float)
    nees, errors, predicted = [], [], []
    for _ in range(40):
        image = np.clip(np.rint(clean + rng.normal(0, 0.03 * 255, clean.shape)), 0, 255)
        r = fit(image.astype(np.uint8), truth, start_error_px=0.5, rng=rng)
        assert r.ok[0]
        e = r.corners[0] - truth
        nees += [e[k] @ np.linalg.solve(r.covariance[0, k], e[k]) for k in range(4)]
        errors.append(e)
        predicted.append(np.sqrt(np.diagonal(r.covariance[0], axis1=1, axis2=2)))
    print(f"mean NEES/2 {np.mean(nees) / 2:.2f}; corner scatter {np.std(errors, axis=0).mean():.4f} "
          f"px, predicted {np.mean(predicted):.4f} px")
    # 160 corners (correlated in groups of 4 by the shared homography): mean NEES 2 +- ~0.4;
    # a covariance mis-scaled by 1.5x in variance would give 1.3 or 3.
    assert 1.5 < np.mean(nees) < 2.7, np.mean(nees)


def test_a_wrong_code_explains_less(rng):
    H = homography(tilt_deg=30.0)
    truth = tag_corners_px(H)
    image = render(H, blur_px=1.0, noise=0.01, rng=rng)
    right = fit(image, truth, start_error_px=0.5, rng=np.random.default_rng(1))
    wrong = fit(image, truth, start_error_px=0.5, rng=np.random.default_rng(1), tag_id=TAG_ID + 1)
    print(f"explained: own code {right.explained[0]:.3f}, another {wrong.explained[0]:.3f}")
    assert right.explained[0] > RIGHT_CODE_MIN_EXPLAINED
    assert wrong.explained[0] < right.explained[0] - WRONG_CODE_MIN_SHORTFALL


def test_aprilgrid_layout_is_the_printed_grid():
    """Every interval of every tag's layout has the albedo the spec prints at its centre."""
    spec = AprilGridSpec(tagCols=3, tagRows=2, borderBits=2)
    layout = aprilgrid_layout(spec.corner_positions().reshape(-1, 4, 3), family="tag36h11",
                              black_border_bits=2)
    surface = spec.surfaces()[0]
    low = surface.origin[:2]
    cells = layout.cells
    bit = spec.tagSize / cells
    mids = np.concatenate([[layout.bounds[0] - 0.5], 0.5 * (layout.bounds[1:] + layout.bounds[:-1]),
                           [layout.bounds[-1] + 0.5]])
    u, v = np.meshgrid(mids, mids)
    for tag in range(spec.num_tags):
        top_left = spec.tag_origins()[tag] + np.array([0.0, spec.tagSize])
        board = np.stack([top_left[0] + u * bit, top_left[1] - v * bit], axis=-1)
        printed = surface.albedo(board - low)
        np.testing.assert_array_equal(layout.values[tag], printed, err_msg=f"tag {tag}")
    assert layout.margin == pytest.approx(0.5 * spec.tagSpacing * cells)


def test_a_single_tag_grid_is_a_plain_tag():
    corners = AprilGridSpec(tagCols=1, tagRows=1).corner_positions().reshape(-1, 4, 3)
    layout = aprilgrid_layout(corners, family="tag36h11", black_border_bits=2)
    np.testing.assert_array_equal(layout.bounds, np.arange(11.0))
    assert np.all(layout.values[0][[0, -1]] == 1) and np.all(layout.values[0][:, [0, -1]] == 1)


def test_non_planar_grid_has_no_layout():
    corners = AprilGridSpec(tagCols=2, tagRows=1).corner_positions().reshape(-1, 4, 3)
    corners[1, :, 2] = 0.05
    assert aprilgrid_layout(corners, family="tag36h11", black_border_bits=2) is None


IMAGE = np.full((40, 40), 128, np.uint8)
QUAD = np.array([[[5.0, 30], [30, 30], [30, 5], [5, 5]]])


@pytest.mark.parametrize("args, error, match", [
    (dict(corners=QUAD[0]), ValueError, "corners must have shape"),
    (dict(ids=np.array([0, 1])), ValueError, "ids must be"),
    (dict(ids=np.array([10 ** 6])), ValueError, "ids must be"),
    (dict(image=np.zeros((40, 40, 5))), ValueError, "image"),
    (dict(threads=0), ValueError, "threads must be >= 1"),
])
def test_bad_inputs_are_refused(args, error, match):
    call = dict(image=IMAGE, corners=QUAD, ids=np.array([0]), layout=LAYOUT) | args
    with pytest.raises(error, match=match):
        refine_tags_by_template(call.pop("image"), call.pop("corners"), call.pop("ids"),
                                call.pop("layout"), **call)


def test_threads_give_the_same_fits(rng):
    """Tags fitted on several native threads: each tag's fit is the single-threaded one."""
    H = homography(tilt_deg=60.0)
    image = render(H, blur_px=1.0, noise=0.02, rng=rng)
    # Five fits of the same tag from different starts: five independent tasks in one call.
    starts = tag_corners_px(H) + rng.uniform(-1, 1, (5, 4, 2))
    ids = np.full(5, TAG_ID)
    one = refine_tags_by_template(image, starts, ids, LAYOUT, threads=1)
    for threads in (2, 3, 8):
        many = refine_tags_by_template(image, starts, ids, LAYOUT, threads=threads)
        np.testing.assert_array_equal(many.corners, one.corners)
        np.testing.assert_array_equal(many.ok, one.ok)
    assert one.ok.all()


def test_the_unchecked_final_step_stays_close_to_checking_every_step(rng):
    """The final step taken without its evaluation (UNCHECKED_STEP_PX) moves the corners
    by a small fraction of their noise, and the covariance hardly at all."""
    H = homography(tilt_deg=45.0)
    truth = tag_corners_px(H)
    image = render(H, blur_px=1.0, noise=0.02, rng=rng)
    starts = truth + rng.uniform(-0.5, 0.5, (20, 4, 2))
    ids = np.full(len(starts), TAG_ID)
    checked = refine_tags_by_template(image, starts, ids, LAYOUT, unchecked_step_px=0.0)
    taken = refine_tags_by_template(image, starts, ids, LAYOUT)
    assert checked.ok.all() and taken.ok.all()
    moved = np.linalg.norm(taken.corners - checked.corners, axis=-1)
    sd_ratio = np.sqrt(np.diagonal(taken.covariance, axis1=-2, axis2=-1)
                       / np.diagonal(checked.covariance, axis1=-2, axis2=-1))
    noise_sd = np.sqrt(np.diagonal(checked.covariance, axis1=-2, axis2=-1)).mean()
    print(f"unchecked step: corners moved {moved.max():.4f} px at most (noise sd {noise_sd:.4f}"
          f" px), corner sd ratio {sd_ratio.min():.3f}-{sd_ratio.max():.3f}")
    assert moved.max() > 0                         # the unchecked step was taken at all
    assert moved.max() < UNCHECKED_STEP_PX / 2
    assert 0.8 < sd_ratio.min() and sd_ratio.max() < 1.25


def test_a_featureless_image_is_not_ok():
    result = refine_tags_by_template(IMAGE, QUAD, np.array([0]), LAYOUT)
    assert not result.ok[0]
    np.testing.assert_array_equal(result.corners, QUAD)
    assert np.all(np.isnan(result.covariance))


# Real EuRoC frame (../shared/data): the homography residual of all corners after undistortion
# with EuRoC's published calibration (python -m bench tags-real) is 0.153 px with the template fit
# and 0.193 px with the per-side edge fits; that calibration's own error is a floor under both.
EUROC_TEMPLATE_MAX_RESIDUAL_PX = 0.17
EUROC_IMPROVEMENT_OVER_EDGES = 0.9   # template residual < 0.9 x the edge fits' (measured 0.79)


def test_real_euroc_frame_fits_one_homography_better_than_edge_fits(shared_data):
    from bench import tags as bench_tags
    from rigcal.targets.apriltag import detect_aprilgrid
    from rigcal.targets.apriltag_passes import APRILGRID_PASSES, AprilTagOptions
    image = cv2.imread(str(shared_data / "euroc-cam-april-aprilgrid" / "aprilgrid" /
                           "aprilgrid.png"), cv2.IMREAD_GRAYSCALE)
    tag_corners = AprilGridSpec().corner_positions().reshape(-1, 4, 3)
    residual = {}
    for refine in ("template", "edges"):
        found = detect_aprilgrid(image, tag_corners, options=AprilTagOptions(
            black_border_bits=2, passes=APRILGRID_PASSES, refine=refine))
        assert len(found.ids) == 36 and found.refined.all()
        residual[refine] = bench_tags._homography_residual(found.ids, found.corners, "cam0",
                                                           tag_corners)
    assert residual["template"] < EUROC_TEMPLATE_MAX_RESIDUAL_PX
    assert residual["template"] < EUROC_IMPROVEMENT_OVER_EDGES * residual["edges"]
