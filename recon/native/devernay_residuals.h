// Residuals of the Devernay bundles (recon/native/least_squares.cc), beside §5's
// transfer in residuals.h (whose helpers and parameter blocks they use): the
// intrinsic constraints on L (zero skew, square pixels), the Devernay bundle over L
// (its Euclidean reprojection), and the rig bundle with F free over the Euclidean
// rig itself.
#pragma once

#include <ceres/ceres.h>
#include <ceres/rotation.h>

#include "residuals.h"

namespace rigcal {
namespace recon {

// A = M M^T (3x3) of each Euclidean camera P_c L^-1, M = (P_c L^-1)[:, :3] = lambda K R:
// A is lambda^2 K K^T, which gives K's entries without a decomposition.
template <typename T>
void EuclideanCameraConics(const double* P0, const double* P1, double sign, const T* lower,
                           T A[2][3][3]) {
  T L[16], columns[3][4];
  LowerFromParams(lower, sign, L);
  for (int j = 0; j < 3; ++j) {  // columns 0..2 of L^-1
    T unit[4] = {T(0.0), T(0.0), T(0.0), T(0.0)};
    unit[j] = T(1.0);
    SolveLower(L, unit, columns[j]);
  }
  const double* cameras[2] = {P0, P1};
  for (int c = 0; c < 2; ++c) {
    T M[3][3];
    for (int r = 0; r < 3; ++r)
      for (int j = 0; j < 3; ++j) {
        M[r][j] = T(0.0);
        for (int k = 0; k < 4; ++k) M[r][j] += cameras[c][4 * r + k] * columns[j][k];
      }
    for (int r = 0; r < 3; ++r)
      for (int s = 0; s < 3; ++s)
        A[c][r][s] = M[r][0] * M[s][0] + M[r][1] * M[s][1] + M[r][2] * M[s][2];
  }
}

// A constraint on L: weight x Formula::Of(A) for each Euclidean camera P_c L^-1, A its
// lambda^2 K K^T (EuclideanCameraConics).  Residuals (2): cameras 0 and 1.
template <typename Formula>
struct LowerConstraintError {
  LowerConstraintError(const Mat34& P0, const Mat34& P1, double sign, double weight)
      : P0_(P0), P1_(P1), sign_(sign), weight_(weight) {}

  template <typename T>
  bool operator()(const T* lower, T* residual) const {
    T A[2][3][3];
    EuclideanCameraConics(P0_.data(), P1_.data(), sign_, lower, A);
    for (int c = 0; c < 2; ++c) residual[c] = weight_ * Formula::Of(A[c]);
    return true;
  }

  static ceres::CostFunction* Create(const Mat34& P0, const Mat34& P1, double sign,
                                     double weight) {
    return new ceres::AutoDiffCostFunction<LowerConstraintError, 2, 8>(
        new LowerConstraintError(P0, P1, sign, weight));
  }

 private:
  Mat34 P0_, P1_;
  double sign_, weight_;
};

// Zero skew (seed 001 §4, its ref. [8]): skew / fy = (A01 A22 - A02 A12) /
// (A11 A22 - A12^2), the same number as K[0][1] / K[1][1] of an RQ decomposition.
struct ZeroSkewFormula {
  template <typename T>
  static T Of(const T A[3][3]) {
    return (A[0][1] * A[2][2] - A[0][2] * A[1][2]) / (A[1][1] * A[2][2] - A[1][2] * A[1][2]);
  }
};

// Square pixels: fx^2 / fy^2 - 1.  From A / A22 = K K^T: cx = A02, cy = A12,
// fy^2 = A11 - cy^2, skew fy = A01 - cx cy, fx^2 = A00 - cx^2 - skew^2.
struct SquarePixelsFormula {
  template <typename T>
  static T Of(const T A[3][3]) {
    const T cx = A[0][2] / A[2][2], cy = A[1][2] / A[2][2];
    const T fy2 = A[1][1] / A[2][2] - cy * cy;
    const T skew_fy = A[0][1] / A[2][2] - cx * cy;
    const T fx2 = A[0][0] / A[2][2] - cx * cx - skew_fy * skew_fy / fy2;
    return fx2 / fy2 - T(1.0);
  }
};

using ZeroSkewError = LowerConstraintError<ZeroSkewFormula>;
using SquarePixelsError = LowerConstraintError<SquarePixelsFormula>;

// The Devernay bundle: a Euclidean point at the first position, displaced to
// position k by D_0k, seen by the rig's projective cameras P_c L^-1 (seed 001
// eq. 1 read from the Euclidean side), against its pixels.  Residuals (4):
// camera 0 (x, y), camera 1 (x, y).  FirstPosition: D_00 = identity, no block.
struct EuclideanReprojectionError {
  EuclideanReprojectionError(const Mat34& P0, const Mat34& P1, const double* pixels,
                             double sign)
      : P0_(P0), P1_(P1), sign_(sign) {
    for (int i = 0; i < 4; ++i) pixels_[i] = pixels[i];
  }

  template <typename T>
  bool Residuals(const T* lower, const T* point_in_position, T* residual) const {
    T L[16], euclidean[4] = {point_in_position[0], point_in_position[1], point_in_position[2],
                             T(1.0)};
    T projective[4];
    LowerFromParams(lower, sign_, L);
    SolveLower(L, euclidean, projective);
    Project(P0_.data(), projective, residual);
    Project(P1_.data(), projective, residual + 2);
    for (int i = 0; i < 4; ++i) residual[i] -= pixels_[i];
    return true;
  }

  template <typename T>
  bool operator()(const T* lower, const T* displacement_0k, const T* point_at_0,
                  T* residual) const {
    T point_in_position[3];
    ceres::AngleAxisRotatePoint(displacement_0k, point_at_0, point_in_position);
    for (int i = 0; i < 3; ++i) point_in_position[i] += displacement_0k[3 + i];
    return Residuals(lower, point_in_position, residual);
  }

  static ceres::CostFunction* Create(const Mat34& P0, const Mat34& P1, const double* pixels,
                                     double sign) {
    return new ceres::AutoDiffCostFunction<EuclideanReprojectionError, 4, 8, 6, 3>(
        new EuclideanReprojectionError(P0, P1, pixels, sign));
  }

 protected:
  Mat34 P0_, P1_;
  double pixels_[4];
  double sign_;
};

struct FirstPositionReprojectionError : EuclideanReprojectionError {
  using EuclideanReprojectionError::EuclideanReprojectionError;

  template <typename T>
  bool operator()(const T* lower, const T* point_at_0, T* residual) const {
    return Residuals(lower, point_at_0, residual);
  }

  static ceres::CostFunction* Create(const Mat34& P0, const Mat34& P1, const double* pixels,
                                     double sign) {
    return new ceres::AutoDiffCostFunction<FirstPositionReprojectionError, 4, 8, 3>(
        new FirstPositionReprojectionError(P0, P1, pixels, sign));
  }
};

// The Euclidean rig bundle (the Devernay bundle with F free): a point at its group's
// reference position, moved by the position's motion (none at a reference), seen by
// camera 0 (K0 [I | 0]) and camera 1 (K1 [R | b]).  intrinsics (10): per camera fx,
// fy / fx, cx, cy, skew; rotation (3) angle-axis of camera 1 from camera 0; baseline
// (3) on the unit sphere (the scale of the scene).  Residuals (4): camera 0 (x, y),
// camera 1 (x, y).
template <typename T>
void PinholePixel(const T* k, const T* x, T* pixel) {
  const T u = x[0] / x[2], v = x[1] / x[2];
  pixel[0] = k[0] * u + k[4] * v + k[2];
  pixel[1] = k[0] * k[1] * v + k[3];
}

struct RigReprojectionError {
  explicit RigReprojectionError(const double* pixels) {
    for (int i = 0; i < 4; ++i) pixels_[i] = pixels[i];
  }

  template <typename T>
  bool Residuals(const T* intrinsics, const T* rotation, const T* baseline, const T* x,
                 T* residual) const {
    T in1[3];
    ceres::AngleAxisRotatePoint(rotation, x, in1);
    for (int i = 0; i < 3; ++i) in1[i] += baseline[i];
    PinholePixel(intrinsics, x, residual);
    PinholePixel(intrinsics + 5, in1, residual + 2);
    for (int i = 0; i < 4; ++i) residual[i] -= pixels_[i];
    return true;
  }

  template <typename T>
  bool operator()(const T* intrinsics, const T* rotation, const T* baseline, const T* motion,
                  const T* point, T* residual) const {
    T moved[3];
    ceres::AngleAxisRotatePoint(motion, point, moved);
    for (int i = 0; i < 3; ++i) moved[i] += motion[3 + i];
    return Residuals(intrinsics, rotation, baseline, moved, residual);
  }

  static ceres::CostFunction* Create(const double* pixels) {
    return new ceres::AutoDiffCostFunction<RigReprojectionError, 4, 10, 3, 3, 6, 3>(
        new RigReprojectionError(pixels));
  }

 protected:
  double pixels_[4];
};

struct RigReferenceReprojectionError : RigReprojectionError {
  using RigReprojectionError::RigReprojectionError;

  template <typename T>
  bool operator()(const T* intrinsics, const T* rotation, const T* baseline, const T* point,
                  T* residual) const {
    return Residuals(intrinsics, rotation, baseline, point, residual);
  }

  static ceres::CostFunction* Create(const double* pixels) {
    return new ceres::AutoDiffCostFunction<RigReferenceReprojectionError, 4, 10, 3, 3, 3>(
        new RigReferenceReprojectionError(pixels));
  }
};

}  // namespace recon
}  // namespace rigcal
