"""rigcal.calib: camera models, projection, poses and single-camera tools.

The names below are loaded on first use (PEP 562), so `import rigcal.calib` does not pay
for cv2 (imported by pnp, ~1 s) unless a command needs it.
"""
from __future__ import annotations

import importlib

# Eager: the function `models` must shadow the submodule of the same name, and the
# registry is cheap (numpy + the native module).
from rigcal.calib.models import (Model, ModelInfo, Projection, model_info, models, project,
                                 unproject)

_EXPORTS = {
    "rigcal.calib.linear": ("LinearCalibration", "ZhangCalibration", "decompose_projection",
                            "dlt", "homography", "toscani", "zhang"),
    "rigcal.calib.pnp": ("PnPResult", "solve_pnp"),
    "rigcal.calib.triangulation": ("Triangulation", "TriangulationStatus",
                                   "hartley_sturm_correction", "triangulate_linear",
                                   "triangulate_pair", "triangulate_two_view",
                                   "triangulate_views"),
    "rigcal.calib.absolute_orientation": ("AbsoluteOrientation",),
    "rigcal.calib.uncertainty": ("StateCovariance", "projection_uncertainty",
                                 "state_covariance"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = ["Model", "ModelInfo", "Projection", "model_info", "models", "project",
           "unproject", *_MODULE_OF]


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'rigcal.calib' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
