"""rigcal.app.distributed: inline, process-pool and Dask runs give identical, ordered results.

The Dask runs use a distributed.LocalCluster bound to 127.0.0.1 only (worker
processes, like a real cluster's), for both task kinds a session distributes:
detection (rendered disk-target images) and per-view calibration.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rigcal.app import distributed
from rigcal.app.distributed import Execution, run_tasks
from rigcal.app.pipeline.detect import DetectTask, detect_task
from rigcal.app.session.config import from_session
from rigcal.app.session.runner import run_session
from rigcal.app.session.stages import RunOptions
from rigcal.errors import InputError
from rigcal.rig.per_view import calibrate_view_task, view_tasks
from rigcal.targets.specs.loader import load_spec

RIGCAL = Path(sys.executable).with_name("rigcal")


def _square(x: int) -> int:
    return x * x


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """A 2-camera, 2-position CamCal disk-target session with images (4 renders)."""
    folder = tmp_path_factory.mktemp("rendered")
    subprocess.run([str(RIGCAL), "render", "--preset", "personnaz", "--positions", "2",
                    "--supersample", "2", "-o", str(folder)], check=True, capture_output=True)
    return folder


@pytest.fixture(scope="module")
def cluster():
    distributed_module = pytest.importorskip("distributed")
    # distributed's nanny sets OMP/MKL/OPENBLAS_NUM_THREADS=1 and MALLOC_TRIM_THRESHOLD_ in this
    # process's environment for the workers it spawns, and leaves them there: later tests'
    # subprocesses then ran BLAS on one thread while this process uses every core, and their
    # results differed in the last bits (test_session's killed-and-rerun, in the full suite).
    saved = dict(os.environ)
    try:
        with distributed_module.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                             host="127.0.0.1", dashboard_address=None,
                                             silence_logs=40) as local:
            yield local.scheduler_address
    finally:
        os.environ.clear()
        os.environ.update(saved)


def _view_tasks(folder: Path):
    tasks, _ = view_tasks(from_session(folder))
    return tasks


def _assert_same_views(a, b):
    assert len(a) == len(b)
    for views_a, views_b in zip(a, b):
        for va, vb in zip(views_a, views_b):
            assert (va.camera, va.position) == (vb.camera, vb.position)
            # Same code on the same inputs: bit-identical, not merely close.
            np.testing.assert_array_equal(va.params, vb.params)
            np.testing.assert_array_equal(va.R_cam_from_target, vb.R_cam_from_target)
            np.testing.assert_array_equal(va.t_cam_from_target, vb.t_cam_from_target)


def _assert_same_detections(a, b):
    assert [o.image for o in a] == [o.image for o in b]
    for oa, ob in zip(a, b):
        assert oa.problem == ob.problem and oa.image_size == ob.image_size
        np.testing.assert_array_equal(oa.points.ids, ob.points.ids)
        np.testing.assert_array_equal(oa.points.pixels, ob.points.pixels)


def test_results_keep_the_items_order_with_every_local_backend():
    items = list(range(7))
    progress = []
    assert run_tasks(_square, items, progress=lambda d, t: progress.append((d, t))) == \
        [x * x for x in items]
    assert progress[-1] == (7, 7)
    assert run_tasks(_square, items, execution=Execution(jobs=2)) == [x * x for x in items]
    assert run_tasks(_square, [], execution=Execution(jobs=2)) == []


def test_per_view_calibration_is_identical_in_processes(rendered):
    tasks = _view_tasks(rendered)
    assert len(tasks) >= 3
    inline = run_tasks(calibrate_view_task, tasks)
    _assert_same_views(inline, run_tasks(calibrate_view_task, tasks,
                                         execution=Execution(jobs=2)))


def test_dask_per_view_calibration_is_identical_to_the_local_run(rendered, cluster):
    tasks = _view_tasks(rendered)
    progress = []
    dask = run_tasks(calibrate_view_task, tasks, execution=Execution(scheduler=cluster),
                     progress=lambda d, t: progress.append(d))
    _assert_same_views(run_tasks(calibrate_view_task, tasks), dask)
    assert sorted(progress) == list(range(1, len(tasks) + 1))


def test_dask_detection_is_identical_to_the_local_run(rendered, cluster):
    spec = load_spec(rendered / "target.yaml")
    images = sorted((rendered / "images").rglob("*.png"))
    tasks = [DetectTask(image, spec) for image in images]
    local = run_tasks(detect_task, tasks)
    assert all(len(o.points) > 0 for o in local)
    _assert_same_detections(local, run_tasks(detect_task, tasks,
                                             execution=Execution(scheduler=cluster)))


def test_a_whole_session_on_dask_equals_the_local_session(rendered, cluster, tmp_path):
    """Detection and per-view on the cluster: the session's files are byte-identical."""
    import shutil
    runs = {}
    for name, execution in (("local", Execution()), ("dask", Execution(scheduler=cluster))):
        folder = tmp_path / name
        shutil.copytree(rendered, folder)
        run_session(folder, RunOptions(execution=execution, progress=False,
                                       stop_after="perview"),
                            say=lambda message: None)
        runs[name] = folder
    views = [(f / "results" / "perview" / "views.json").read_bytes() for f in runs.values()]
    assert views[0] == views[1]
    detections = [sorted(p.name for p in (f / "detections").rglob("*.json"))
                  for f in runs.values()]
    assert detections[0] == detections[1] and len(detections[0]) == 4


BAD_EXECUTIONS = [
    ({"jobs": 0}, "--jobs"),
    ({"jobs": -2}, "--jobs"),
    ({"jobs": 2.5}, "--jobs"),
    ({"scheduler": "127.0.0.1:8786"}, "--scheduler"),
    ({"scheduler": "tcp://"}, "--scheduler"),
    ({"scheduler": "http://127.0.0.1:8786"}, "--scheduler"),
]


@pytest.mark.parametrize("kwargs, argument", BAD_EXECUTIONS)
def test_bad_execution_options_name_the_argument(kwargs, argument):
    with pytest.raises(InputError, match=argument):
        Execution(**kwargs)


def test_an_unreachable_scheduler_is_a_clear_input_error(monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(distributed, "SCHEDULER_TIMEOUT_S", 1)
    # Port 9 (discard) on loopback: nothing listens there in a test environment.
    with pytest.raises(InputError, match="cannot reach the Dask scheduler"):
        run_tasks(_square, [1], execution=Execution(scheduler="tcp://127.0.0.1:9"))
