"""Exports of a rig to other tools; the writers live in rigcal.calib.export (a single
camera needs them too, and calib must not import rig).  Re-exported here so that the
rig's exports are where a rig user looks for them."""
from rigcal.calib.export import (EXPORTERS, ExportReport, camcal_cam_text,  # noqa: F401
                                 export_rig, kalibr_camchain_text, write_camcal, write_kalibr,
                                 write_mrcal, write_opencv)
