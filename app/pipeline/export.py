"""The export stage: a rig file as other tools' files (calib.export: mrcal .cameramodel,
OpenCV YAML, CamCal .cam, Kalibr camchain)."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from rigcal.calib.camera import read_rig
from rigcal.calib.export import EXPORTERS, ExportReport, export_rig
from rigcal.errors import InputError


def export(rig_file: Path, folder: Path, tools: Sequence[str] = tuple(EXPORTERS)
           ) -> list[ExportReport]:
    """The rig of `rig_file` (rigcal-rig) as each of `tools`' files in `folder`; an error
    about one camera names the rig file."""
    rig = read_rig(rig_file)
    try:
        return export_rig(rig, folder, tools=tools)
    except InputError as exc:
        if exc.source is not None:
            raise
        raise InputError(exc.message, source=str(rig_file), field=exc.field) from None
