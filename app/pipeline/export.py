"""The export stage: a rig file as other tools' files (calib.export: mrcal .cameramodel,
OpenCV YAML, CamCal .cam, Kalibr camchain)."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from rigcal.calib.camera import read_rig
from rigcal.calib.export import EXPORTERS, ExportReport, export_rig


def export(rig_file: Path, folder: Path, tools: Sequence[str] = tuple(EXPORTERS)
           ) -> list[ExportReport]:
    """The rig of `rig_file` (rigcal-rig) as each of `tools`' files in `folder`."""
    return export_rig(read_rig(rig_file), folder, tools=tools)
