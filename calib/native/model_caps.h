// What the registry (models.h) says about a model besides its formula: the
// capability table every model struct fills as `kCaps`, read by the Python
// face (calib/models.py ModelInfo), the exporters and the tests.
#pragma once

namespace rigcal {

// Where the distortion acts: nowhere, in the normalized image plane
// (x/z, y/z; CamCal manual §2.4, OpenCV), or in pixels (Personnaz eq. 2), or
// on the angle from the optical axis / the unit sphere (the fisheye models).
enum class DistortionSpace { kNone, kNormalized, kPixels, kAngular };

struct ModelCaps {
  bool has_skew;
  bool has_distortion_centre;
  DistortionSpace distortion_space;
  const char* mrcal_lensmodel;  // exact mrcal equivalent, "" when none
  int opencv_num_distortion;    // exact cv2 (core) distortion-vector length, -1 when none
  int camcal_model_id;          // CamCal -m id (manual §4.5), -1 when none
  // Rays at and beyond 90 deg from the axis (z <= 0) can be imaged: unprojection
  // returns unit rays, not (x, y, 1).
  bool wide_angle = false;
  const char* opencv_module = "";  // exact cv2 lens module: "fisheye", "omnidir", "" if none
  const char* kalibr_model = "";   // exact Kalibr "camera_model-distortion_model", "" if none
};

}  // namespace rigcal
