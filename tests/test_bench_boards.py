"""The board-corner benchmark (bench/boards.py, bench/board_scenes.py): its scoring on
hand-made scenes, and its --quick run's tables.  No timing is asserted."""
from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest

from bench import boards
from bench.board_scenes import (AS_GIVEN, CORRECT_WITHIN_PX, Labels, Scene, half_turn,
                                measure)

# A 4 x 3 grid of corners 20 px apart: a board made of its truth alone.
TRUTH = np.stack(np.meshgrid(np.arange(4) * 20.0 + 100, np.arange(3) * 20.0 + 100), -1) \
    .reshape(-1, 2)
SCENES = [Scene(0, False, np.zeros((1, 1), np.uint8), TRUTH, np.ones(len(TRUTH), bool)),
          Scene(0, True, np.zeros((1, 1), np.uint8), TRUTH, np.ones(len(TRUTH), bool))]
OFFSET = np.array([0.1, -0.2])


def _score(run, labels: Labels):
    return measure(SCENES, {"m": run}, repeats=1, labels={"m": labels})["m"]


def test_a_half_turned_numbering_is_wrong_as_given_and_right_up_to_the_turn():
    def turned(image):
        return np.arange(len(TRUTH))[::-1], TRUTH + OFFSET
    as_given = _score(turned, AS_GIVEN)
    assert as_given.found == 0 and as_given.wrong == 2 * len(TRUTH)
    up_to_turn = _score(turned, half_turn(len(TRUTH)))
    assert up_to_turn.found == up_to_turn.visible == 2 * len(TRUTH)
    assert up_to_turn.found_partial == up_to_turn.visible_partial == len(TRUTH)
    np.testing.assert_allclose(up_to_turn.errors, np.tile(OFFSET, (2 * len(TRUTH), 1)))


def test_a_mirrored_opencv_order_is_one_of_the_grid_labellings():
    mirrored = np.arange(12).reshape(3, 4)[:, ::-1].ravel()

    def opencv(image):               # its corner k, in its order, is the board's mirrored[k]
        return np.arange(len(TRUTH)), TRUTH[mirrored]
    tally = _score(opencv, boards.grid_labellings(4, 3))
    assert tally.found == 2 * len(TRUTH) and tally.wrong == 0
    assert not _score(opencv, AS_GIVEN).found


def test_nearest_labels_take_each_id_once_and_count_strays_wrong():
    stray = TRUTH[:1] + [CORRECT_WITHIN_PX + 1.0, 0.0]           # near no corner
    pixels = np.concatenate([TRUTH[::-1] + OFFSET, TRUTH[:1] - 2 * OFFSET, stray])

    def unlabelled(image):
        return np.full(len(pixels), -1), pixels
    tally = _score(unlabelled, Labels(nearest=True))
    # Corner 0 claimed three times: the nearest claim counts, the other two are wrong.
    assert tally.found == 2 * len(TRUTH) and tally.wrong == 2 * 2
    assert np.all(np.linalg.norm(tally.errors, axis=-1) < 0.3)


def _rows(table: str) -> dict[tuple[str, str], list[str]]:
    """(tilt, method) -> the row's cells, of one markdown table."""
    rows = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and cells[0].isdigit():
            rows[(cells[0], cells[1])] = cells
    return rows


def _found(cell: str) -> tuple[int, int]:
    found, visible = cell.split()[0].split("/")
    return int(found), int(visible)


@pytest.fixture(scope="module")
def tables() -> dict[str, dict]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert boards.main(["--quick"]) == 0
    parts = out.getvalue().split("### ")[1:]
    assert [p.split(",")[0] for p in parts] == [b.title for b in boards.BOARDS]
    return {b.name: _rows(p) for b, p in zip(boards.BOARDS, parts)}


@pytest.mark.slow
def test_quick_run_has_every_method_at_both_tilts(tables):
    for board in boards.BOARDS:
        methods = board.methods(boards.resolve_spec(board.name))
        assert set(tables[board.name]) == {(str(t), m) for t in boards.QUICK_TILTS_DEG
                                           for m in methods}


@pytest.mark.slow
def test_quick_run_shows_what_each_detector_can_identify(tables):
    eco, chess, grid = (tables[b.name] for b in boards.BOARDS)
    for tilt in map(str, boards.QUICK_TILTS_DEG):
        # ECoCheck: rigcal's ids come from the dots, partial views included, none wrong;
        # SB, all or nothing, never finds a partial view.
        assert _found(eco[(tilt, "rigcal")][3])[0] > 0 and eco[(tilt, "rigcal")][4] == "0"
        assert _found(eco[(tilt, "cv2 SB")][3])[0] == 0
        # rigcal's chessboard corners are SB's, verified: the same corners, the same errors.
        assert chess[(tilt, "rigcal")][2:9] == chess[(tilt, "cv2 SB")][2:9]
        assert _found(chess[(tilt, "rigcal")][3])[0] == 0
        # Square grids: whole views found (up to the board's half turn), none wrong.
        found, visible = _found(grid[(tilt, "rigcal")][2])
        assert found >= 0.9 * visible and grid[(tilt, "rigcal")][4] == "0"


def test_an_unknown_board_is_refused():
    with pytest.raises(SystemExit) as refused, contextlib.redirect_stderr(io.StringIO()):
        boards.main(["--boards", "ecocheck_9x7,charuco_7x5"])
    assert refused.value.code == 2
