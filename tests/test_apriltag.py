"""AprilTag / AprilGrid detection: native binding, 2-bit border, pixel convention, sub-pixel
corners on renders with known truth, real AprilGrid images, bad inputs."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from rigcal.targets import _apriltag
from rigcal.targets.aprilgrid_completion import GridCompletionOptions, complete_aprilgrid
from rigcal.targets.aprilgrid_layout import assemble_aprilgrid, kalibr_aprilgrid_corners
from rigcal.targets.apriltag import detect_aprilgrid, detect_tags
from rigcal.targets.apriltag_passes import (APRILGRID_PASSES, AprilTagOptions, DetectionPass,
                                            merge_by_id, run_pass)
from rigcal.targets.apriltag_passes import _to_original_pixels, _undo_erosion
from rigcal.targets.apriltag_refine import (code_correlation, refine_corners_by_cornersubpix,
                                            refine_corners_by_edges)

BLACK, WHITE = 30.0, 220.0
SUPERSAMPLE = 4   # samples per pixel side: box-filtered like a sensor's pixel area


# ----------------------------------------------------------------------------- renderer
def grid_colour(board_xy: np.ndarray, *, rows: int, cols: int, tag_size: float,
                tag_spacing: float, black_border_bits: int) -> np.ndarray:
    """Reflectance (0 black .. 1 white) of a Kalibr AprilGrid at board points (..., 2) metres.

    Tag t = row * cols + col, row 0 at the bottom (y up); black squares of the gap's size sit
    at the gap crossings, touching the tags' corners, as Kalibr prints them.
    """
    pitch = tag_size * (1 + tag_spacing)
    gap = tag_spacing * tag_size
    x, y = board_xy[..., 0], board_xy[..., 1]
    col, row = np.floor(x / pitch).astype(int), np.floor(y / pitch).astype(int)
    lx, ly = x - col * pitch, y - row * pitch
    out = np.ones(x.shape)
    in_tag = (lx < tag_size) & (ly < tag_size) & (col >= 0) & (col < cols) & (row >= 0) & (
        row < rows)
    # Gap-crossing squares: the gap-sized cells before every tag column/row and after the last.
    def in_gap(coord, count):
        shifted = coord + gap
        index = np.floor(shifted / pitch)
        return (shifted - index * pitch < gap) & (index >= 0) & (index <= count)
    out[in_gap(x, cols) & in_gap(y, rows)] = 0.0
    cells = 6 + 2 * black_border_bits
    codes = np.stack([_apriltag.tag_image("tag36h11", black_border_bits, t)
                      for t in range(rows * cols)]) / 255.0
    u = np.clip(np.floor(lx / tag_size * cells).astype(int) + 1, 0, cells + 1)
    v = np.clip(np.floor((tag_size - ly) / tag_size * cells).astype(int) + 1, 0, cells + 1)
    tag_ids = np.clip(row * cols + col, 0, rows * cols - 1)
    out[in_tag] = codes[tag_ids[in_tag], v[in_tag], u[in_tag]]
    return out


def render_plane(colour, H_pixels_from_board: np.ndarray, size_wh, *, blur_px: float,
                 noise: float, rng) -> np.ndarray:
    """(H, W) uint8 image of a plane textured by colour(board (..., 2)) seen via a homography.

    Pixel (0, 0)'s centre is at (0, 0); each pixel averages SUPERSAMPLE^2 samples over its
    area, then Gaussian blur (sigma blur_px) and Gaussian noise (sigma noise * 255).
    """
    w, h = size_wh
    s = SUPERSAMPLE
    sub = (np.arange(s) + 0.5) / s - 0.5
    xs = (np.arange(w)[:, None] + sub[None, :]).reshape(-1)
    ys = (np.arange(h)[:, None] + sub[None, :]).reshape(-1)
    X, Y = np.meshgrid(xs, ys)
    pix = np.stack([X, Y, np.ones_like(X)], axis=-1) @ np.linalg.inv(H_pixels_from_board).T
    board = pix[..., :2] / pix[..., 2:3]
    hi = BLACK + (WHITE - BLACK) * colour(board)
    img = hi.reshape(h, s, w, s).mean(axis=(1, 3))
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img = img + rng.normal(0.0, noise * 255.0, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def homography(*, f: float, size_wh, tilt_deg: float, yaw_deg: float, distance: float,
               centre_xy) -> np.ndarray:
    """Pinhole (f pixels, centred) looking at the board point centre_xy from `distance` metres,
    the board tilted about its x axis and turned about the optical axis; board y up."""
    from scipy.spatial.transform import Rotation
    w, h = size_wh
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    flip_y = np.diag([1.0, -1.0, -1.0])   # board y up -> camera y down, board faces the camera
    R = Rotation.from_euler("zx", [yaw_deg, tilt_deg], degrees=True).as_matrix() @ flip_y
    t = np.array([0, 0, distance]) - R @ np.array([centre_xy[0], centre_xy[1], 0.0])
    return K @ np.column_stack([R[:, 0], R[:, 1], t])


def project(H: np.ndarray, board_xyz: np.ndarray) -> np.ndarray:
    p = np.concatenate([board_xyz[..., :2], np.ones(board_xyz.shape[:-1] + (1,))], -1) @ H.T
    return p[..., :2] / p[..., 2:3]


GRID = dict(rows=6, cols=6, tag_size=0.088, tag_spacing=0.3)
GRID_CENTRE = (3 * 0.088 * 1.3 - 0.3 * 0.088 / 2,) * 2
IMAGE_WH = (752, 480)


def grid_render(rng, *, tilt_deg, yaw_deg, blur_px, noise, distance=1.0, f=460.0):
    H = homography(f=f, size_wh=IMAGE_WH, tilt_deg=tilt_deg, yaw_deg=yaw_deg, distance=distance,
                   centre_xy=GRID_CENTRE)
    image = render_plane(lambda b: grid_colour(b, black_border_bits=2, **GRID), H, IMAGE_WH,
                         blur_px=blur_px, noise=noise, rng=rng)
    truth = project(H, kalibr_aprilgrid_corners(**GRID))
    return image, truth


APRILGRID = AprilTagOptions(black_border_bits=2, passes=APRILGRID_PASSES)


# ----------------------------------------------------------------------------- native layer
def test_widened_border_family_decodes_what_stock_family_cannot(rng):
    image, _ = grid_render(rng, tilt_deg=20, yaw_deg=10, blur_px=0.7, noise=0.01)
    assert sorted(detect_tags(image, options=APRILGRID).ids.tolist()) == list(range(36))
    plain = (DetectionPass(upsample=1, dilate_px=0, decimate=1.0),)
    two_bit = detect_tags(image, options=AprilTagOptions(black_border_bits=2, passes=plain))
    stock = detect_tags(image, options=AprilTagOptions(black_border_bits=1, passes=plain))
    assert len(two_bit.ids) > 0
    assert len(stock.ids) == 0


@pytest.mark.parametrize("dilate_px", [2, 3])
def test_seeds_undo_the_dilation(rng, dilate_px):
    """A pass's k x k grey dilation shrinks every black quad by (k - 1) / 2 px per side;
    run_pass moves the sides back out, so the template fit starts close."""
    image, truth = grid_render(rng, tilt_deg=30, yaw_deg=15, blur_px=1.0, noise=0.02)
    p = DetectionPass(upsample=1, dilate_px=dilate_px, decimate=2.0)
    seeds = merge_by_id(run_pass(image, p, APRILGRID))
    native = _apriltag.Detector("tag36h11", 2, _apriltag.DetectorOptions()).detect(
        cv2.dilate(image, np.ones((dilate_px, dilate_px), np.uint8)))
    ids, shrunk = native[0].astype(int), _to_original_pixels(native[3], p)
    error = {name: np.median(np.linalg.norm(c - truth[i], axis=-1))
             for name, i, c in (("seeds", seeds.ids, seeds.corners), ("shrunk", ids, shrunk))}
    print(f"dilation {dilate_px} px: median corner error {error}")
    # measured: seeds 0.10 / 0.23 px, shrunk 0.78 / 1.6 px (k = 2 / 3)
    assert error["seeds"] < 0.35
    assert error["shrunk"] > max(0.5 * (dilate_px - 1), 3 * error["seeds"])


def test_undo_erosion_moves_every_side_out_and_keeps_degenerate_quads():
    square = np.array([[[0.0, 10], [10, 10], [10, 0], [0, 0]]])
    grown = _undo_erosion(square, DetectionPass(dilate_px=3))    # reach (3 - 1) / 2 = 1 px
    np.testing.assert_allclose(grown, [[[-1, 11], [11, 11], [11, -1], [-1, -1]]], atol=1e-12)
    np.testing.assert_array_equal(_undo_erosion(square, DetectionPass(dilate_px=1)), square)
    collinear = np.array([[[0.0, 0], [1, 0], [2, 0], [3, 0]]])
    np.testing.assert_array_equal(_undo_erosion(collinear, DetectionPass(dilate_px=2)), collinear)


def test_tag_image_has_the_requested_border():
    for bits in (1, 2, 3):
        img = _apriltag.tag_image("tag36h11", bits, 7)
        cells = 6 + 2 * bits
        assert img.shape == (cells + 2, cells + 2)
        assert np.all(img[0] == 255) and np.all(img[1:bits + 1, 1:-1] == 0)
    stock = _apriltag.tag_image("tag36h11", 1, 7)
    assert np.array_equal(_apriltag.tag_image("tag36h11", 2, 7)[3:-3, 3:-3], stock[2:-2, 2:-2])


# Pixel convention: libapriltag's raw corners (no decimation, no refinement) of a large sharp
# tag are within ~0.1 px of the truth; an unconverted half-pixel offset would show as 0.71 px.
RAW_CORNER_BIAS_TOLERANCE_PX = 0.15


def test_native_corners_use_rigcal_pixel_convention(rng):
    image, truth = grid_render(rng, tilt_deg=0, yaw_deg=3, blur_px=0.0, noise=0.0, f=900.0,
                               distance=1.4)
    raw = detect_tags(image, options=AprilTagOptions(
        black_border_bits=2, refine="none",
        passes=(DetectionPass(upsample=1, dilate_px=0, decimate=1.0),)))
    assert len(raw.ids) >= 4
    bias = (raw.corners - truth[raw.ids]).reshape(-1, 2).mean(axis=0)
    assert np.linalg.norm(bias) < RAW_CORNER_BIAS_TOLERANCE_PX, bias


# ----------------------------------------------------------------------------- accuracy
# Renders: tilt up to 60 deg, blur 0.5-1.5 px, noise 1-3 % (issue 4's bench conditions).
# libapriltag alone (all five AprilGrid passes) finds 36/33/23/10 of the 36 tags here (blurred
# gap-crossing squares merge with the tags' corners); the grid completion finds the rest (35
# of 36 at 60 deg: one tag's predicted quad is too small / unreadable).  Corners come from the
# whole-tag template fit.  Measured RMS at 0/30/45/60 deg: 0.009/0.023/0.021/0.051 px (the
# per-side edge fits gave 0.015/0.041/0.042/0.24 px); tolerances ~1.6x that, max tolerances
# ~3x the measured max (a single corner's error).
RENDER_CASES = [(0, 5, 0.5, 0.01, 36, 0.015, 0.06), (30, 20, 1.0, 0.02, 36, 0.04, 0.2),
                (45, -30, 1.0, 0.02, 36, 0.04, 0.25), (60, 10, 1.5, 0.03, 35, 0.08, 0.5)]
# Largest single-corner error allowed where the RMS is ~0.04 px (px): ~5 sigma.
CORNER_MAX_TOLERANCE_PX = 0.25
# What completion improves on: libapriltag with all five AprilGrid passes (measured).
LIBAPRILTAG_ALONE_MAX_FOUND = {0: 36, 30: 33, 45: 23, 60: 10}


def _corner_errors(found, truth):
    return np.linalg.norm(found.corners - truth[found.ids], axis=-1)


@pytest.mark.parametrize("tilt,yaw,blur,noise,min_found,rms_tolerance_px,max_tolerance_px",
                         RENDER_CASES)
def test_aprilgrid_detection_rate_and_corner_accuracy(rng, tilt, yaw, blur, noise, min_found,
                                                      rms_tolerance_px, max_tolerance_px):
    image, truth = grid_render(rng, tilt_deg=tilt, yaw_deg=yaw, blur_px=blur, noise=noise)
    alone = detect_tags(image, options=APRILGRID)
    found = detect_aprilgrid(image, kalibr_aprilgrid_corners(**GRID), options=APRILGRID)
    assert len(alone.ids) <= LIBAPRILTAG_ALONE_MAX_FOUND[tilt]
    assert set(found.ids.tolist()) <= set(range(36))
    assert len(np.unique(found.ids)) == len(found.ids) >= min_found
    assert found.refined.all()
    err = _corner_errors(found, truth)
    rms = float(np.sqrt(np.mean(err ** 2)))
    print(f"tilt {tilt} blur {blur} noise {noise}: {len(alone.ids)} -> {len(found.ids)}/36 tags, "
          f"corner RMS {rms:.4f} px, max {err.max():.3f} px")
    assert rms < rms_tolerance_px
    assert err.max() < max_tolerance_px


def test_completion_never_adds_a_tag_whose_code_disagrees(rng):
    """Tags predicted at the right place but checked against the wrong code are all refused;
    the right codes correlate far above the threshold."""
    image, truth = grid_render(rng, tilt_deg=30, yaw_deg=20, blur_px=1.0, noise=0.02)
    threshold = GridCompletionOptions().min_code_correlation
    patterns = np.stack([_apriltag.tag_image("tag36h11", 2, t)[1:-1, 1:-1] for t in range(36)])
    grey = image.astype(np.float32)
    right = code_correlation(grey, truth, patterns / 255.0, black_border_bits=2)
    wrong = code_correlation(grey, truth, np.roll(patterns, 1, axis=0) / 255.0,
                             black_border_bits=2)
    rotated = code_correlation(grey, np.roll(truth, 1, axis=1), patterns / 255.0,
                               black_border_bits=2)
    assert right.min() > threshold + 0.2
    assert np.nanmax(wrong) < threshold and np.nanmax(rotated) < threshold


def test_completion_without_seeds_or_on_a_blank_image_adds_nothing(rng):
    blank = np.full((480, 752), 200, np.uint8)
    assert len(detect_aprilgrid(blank, kalibr_aprilgrid_corners(**GRID), options=APRILGRID).ids) == 0
    image, truth = grid_render(rng, tilt_deg=20, yaw_deg=0, blur_px=0.7, noise=0.01)
    found = detect_aprilgrid(image, kalibr_aprilgrid_corners(**GRID), options=APRILGRID)
    # A wrong layout (spacing 0.6 instead of 0.3) predicts the seeds' neighbours ~11 px off:
    # every prediction must be refused (by the edge fit or by the code).
    other = kalibr_aprilgrid_corners(rows=6, cols=6, tag_size=0.088, tag_spacing=0.6)
    central = np.isin(found.ids, [14, 15, 20, 21])
    seeds = found._replace(**{f: getattr(found, f)[central] for f in found._fields})
    again = complete_aprilgrid(image, seeds, other, options=APRILGRID)
    assert np.array_equal(again.ids, seeds.ids)


def test_refined_corner_accuracy_without_completion(rng):
    image, truth = grid_render(rng, tilt_deg=0, yaw_deg=5, blur_px=0.5, noise=0.01)
    found = detect_tags(image, options=APRILGRID)
    assert len(found.ids) == 36 and found.refined.all()
    assert np.sqrt(np.mean(_corner_errors(found, truth) ** 2)) < 0.05


def test_edge_refinement_beats_cornersubpix_on_blurred_l_corners(rng):
    """cornerSubPix is pulled inside a blurred L-junction; the edge fits are not."""
    image, truth = grid_render(rng, tilt_deg=30, yaw_deg=15, blur_px=1.5, noise=0.01)
    raw = detect_tags(image, options=AprilTagOptions(black_border_bits=2, refine="none",
                                                     passes=APRILGRID_PASSES))
    kwargs = dict(black_border_bits=2, cells_across=10)
    edges, ok_e = refine_corners_by_edges(image, raw.corners, **kwargs)
    subpix, ok_s = refine_corners_by_cornersubpix(image, raw.corners, **kwargs)
    # Every tag whose libapriltag quad starts within 3 px refines (one quad here has a corner
    # square merged into it, 5 px off: refused by the 5 px shift bound); the methods are
    # compared on the refined tags.
    seed_error = np.linalg.norm(raw.corners - truth[raw.ids], axis=-1).max(axis=1)
    assert ok_e[seed_error < 3.0].all() and ok_e.sum() >= len(ok_e) - 1
    rms = {name: float(np.sqrt(np.mean(np.sum((c - truth[raw.ids])[ok_e] ** 2, -1))))
           for name, c in (("edges", edges), ("cornersubpix", subpix), ("raw", raw.corners))}
    print("corner RMS px:", rms)
    assert rms["edges"] < rms["cornersubpix"]
    assert rms["edges"] < rms["raw"]


def test_assembly_gives_kalibr_point_ids_and_board_points(rng):
    image, truth = grid_render(rng, tilt_deg=20, yaw_deg=0, blur_px=0.7, noise=0.01)
    found = detect_tags(image, options=APRILGRID)
    keep = found.ids % 3 != 0   # a partial grid
    partial = found._replace(**{f: getattr(found, f)[keep] for f in found._fields})
    grid = assemble_aprilgrid(partial, kalibr_aprilgrid_corners(**GRID))
    assert len(grid.ids) == 4 * keep.sum()
    tag, corner = np.divmod(grid.ids, 4)
    assert np.all(tag % 3 != 0)
    np.testing.assert_allclose(grid.pixels, truth[tag, corner], atol=CORNER_MAX_TOLERANCE_PX)
    # Kalibr: tag 7 = row 1, col 1; corner 2 = its top-right
    pitch = GRID["tag_size"] * (1 + GRID["tag_spacing"])
    row7 = grid.points[grid.ids == 4 * 7 + 2]
    np.testing.assert_allclose(row7, [[pitch + 0.088, pitch + 0.088, 0.0]], atol=1e-12)


# ----------------------------------------------------------------------------- real data
# aprilgrid-images/PROVENANCE.md: 36 tags per TUM VI / EuRoC frame (aprilgrid-rs's test counts).
# Measured with the default AprilGrid passes (README section); the floors below are those
# counts minus nothing, so a regression fails.  Ids must lie on the grid (no false ids).
# With the grid completion (6x6 Kalibr grid, tag 0.088 m, spacing 0.3) right/r45/top_right
# rise from 33/35/34 to 36; top.png's other tags are not fully in view.
REAL_MIN_TAGS = {"EuRoC.png": 36, "TUM_VI.png": 36, "right.png": 36, "r45.png": 36,
                 "top.png": 30, "iphone.png": 66, "two_boards.png": 72,
                 "1520525725372653511.png": 36, "top_right.png": 36}
REAL_MAX_ID = {"two_boards.png": 71, "iphone.png": 65}


@pytest.mark.realdata
@pytest.mark.parametrize("name", sorted(REAL_MIN_TAGS))
def test_real_aprilgrid_images(shared_data, name):
    image = cv2.imread(str(shared_data / "aprilgrid-images" / name), cv2.IMREAD_UNCHANGED)
    found = detect_aprilgrid(image, kalibr_aprilgrid_corners(**GRID), options=APRILGRID)
    assert len(found.ids) >= REAL_MIN_TAGS[name]
    assert found.ids.max() <= REAL_MAX_ID.get(name, 35)
    assert len(np.unique(found.ids)) == len(found.ids)
    side = np.linalg.norm(found.corners[:, 1] - found.corners[:, 0], axis=-1)
    assert np.all(side > 8)


@pytest.mark.realdata
def test_real_apriltag_photos_match_reference(shared_data):
    """Plain 1-bit tag36h11 photos: ids equal libapriltag's reference, corners close."""
    folder = shared_data / "apriltag-test-images"
    for jpg in sorted(folder.glob("*.jpg")):
        reference = {}
        for line in jpg.with_suffix(".txt").read_text().splitlines():
            numbers = [float(v) for v in line.replace("(", " ").replace(")", " ")
                       .replace(",", " ").split()]
            if numbers:
                reference[int(numbers[0])] = np.array(numbers[1:9]).reshape(4, 2)
        image = cv2.imread(str(jpg))
        found = detect_tags(image, options=AprilTagOptions(passes=(DetectionPass(decimate=1.0),)))
        assert set(found.ids.tolist()) <= set(reference), jpg.name
        # The 2-bit family must not read these 1-bit tags as (false) AprilGrid tags.
        assert len(detect_tags(image, options=APRILGRID).ids) == 0, jpg.name
        for tag_id, corners in zip(found.ids, found.corners):
            # Reference is libapriltag's (corner-origin pixels, sorted): compare as sets.
            ref = np.sort(reference[tag_id] - 0.5, axis=0)
            assert np.abs(np.sort(corners, axis=0) - ref).max() < 1.5, (jpg.name, tag_id)


# ----------------------------------------------------------------------------- bad inputs
BAD_INPUTS = [
    (dict(image=np.zeros((4, 4), np.uint8)), ValueError, "at least 8x8"),
    (dict(image=np.zeros((20, 20, 2), np.uint8)), ValueError, "image must be"),
    (dict(image=np.zeros((20, 20), np.int32)), TypeError, "uint8, uint16 or float"),
    (dict(image=np.full((20, 20), np.nan)), ValueError, "NaN"),
    (dict(options=AprilTagOptions(family="tag99h1")), ValueError, "unknown tag family"),
    (dict(options=AprilTagOptions(refine="magic")), ValueError, "options.refine"),
    (dict(options=AprilTagOptions(passes=())), ValueError, "options.passes"),
    (dict(options=AprilTagOptions(passes=(DetectionPass(decimate=0.5),))), ValueError,
     "options.passes"),
    (dict(options=AprilTagOptions(max_hamming=5)), ValueError, "max_hamming"),
    (dict(options=AprilTagOptions(family="tagStandard41h12", black_border_bits=2)), ValueError,
     "reversed"),
    (dict(options={"family": "tag36h11"}), TypeError, "AprilTagOptions"),
]


@pytest.mark.parametrize("kwargs,error,message", BAD_INPUTS)
def test_bad_inputs(kwargs, error, message):
    kwargs = {"image": np.full((32, 32), 128, np.uint8), **kwargs}
    with pytest.raises(error, match=message):
        detect_tags(kwargs.pop("image"), **kwargs)


def test_tag_image_rejects_bad_id():
    with pytest.raises(ValueError, match="tag_id must be 0..586"):
        _apriltag.tag_image("tag36h11", 1, 587)


@pytest.mark.parametrize("upsample", [1, 2])
def test_a_later_pass_around_missing_tags_finds_them_where_the_whole_image_does(rng,
                                                                                upsample):
    """_run_pass_around searches the box around the tags still missing: it finds those
    tags at the corners the whole-image pass gives (the crop's offset undone, zoom
    included), and nothing else."""
    from rigcal.targets.apriltag import _run_pass_around
    image, truth = grid_render(rng, tilt_deg=20, yaw_deg=10, blur_px=0.8, noise=0.01)
    p = DetectionPass(upsample=upsample, dilate_px=2, decimate=2.0, only_if_missing=True)
    whole = merge_by_id(run_pass(image, p, APRILGRID))
    wanted = whole.ids[:2]                    # two tags "still missing"
    around = merge_by_id(_run_pass_around(image, p, APRILGRID, truth[wanted]))
    assert set(wanted) <= set(around.ids) and len(around.ids) < len(whole.ids)
    # seeds, refined later: libapriltag's decimation by 2 samples the crop on the other pixel
    # parity when its offset is odd, so the quads move by a fraction of their own ~0.1-0.25 px
    # error (test_seeds_undo_the_dilation); a crop offset left undone would be >= 1 px
    for tag in wanted:
        np.testing.assert_allclose(around.corners[list(around.ids).index(tag)],
                                   whole.corners[list(whole.ids).index(tag)], atol=0.25)
