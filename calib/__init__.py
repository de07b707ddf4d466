"""rigcal.calib: camera models, projection, poses and single-camera tools."""
from rigcal.calib.models import (Model, ModelInfo, Projection, model_info, models, project,
                                 unproject)

__all__ = ["Model", "ModelInfo", "Projection", "model_info", "models", "project", "unproject"]
