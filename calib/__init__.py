"""rigcal.calib: camera models, projection, poses and single-camera tools."""
from rigcal.calib.models import (Model, ModelInfo, Projection, model_info, models, project,
                                 unproject)
from rigcal.calib.linear import (LinearCalibration, ZhangCalibration, decompose_projection, dlt,
                                 homography, toscani, zhang)
from rigcal.calib.pnp import PnPResult, solve_pnp
from rigcal.calib.triangulation import (Triangulation, TriangulationStatus,
                                        hartley_sturm_correction, triangulate_linear,
                                        triangulate_pair, triangulate_two_view, triangulate_views)
from rigcal.calib.absolute_orientation import AbsoluteOrientation

__all__ = ["Model", "ModelInfo", "Projection", "model_info", "models", "project", "unproject",
           "LinearCalibration", "ZhangCalibration", "decompose_projection", "dlt", "homography",
           "toscani", "zhang", "PnPResult", "solve_pnp", "Triangulation", "TriangulationStatus",
           "hartley_sturm_correction", "triangulate_linear", "triangulate_pair",
           "triangulate_two_view", "triangulate_views", "AbsoluteOrientation"]
