// Residuals of recon's least-squares problems, as small templated functors
// (autodiff by ceres::AutoDiffCostFunction, in the style of Ceres'
// examples/snavely_reprojection_error.h), named by the frames they map between.
//
// Frames and parameter blocks (Python's recon/least_squares.py documents the same):
//   lower (8)        L of Devernay & Faugeras 1995 eq. 9, the Euclidean-from-projective
//                    collineation: lower triangular, L[3][3] = 1, L[0][0] = sign (a
//                    constant +-1), the rest row by row: L10 L11 L20 L21 L22 L30 L31 L32
//   displacement (6) angle-axis (rad) then translation: x' = R x + t (Euclidean frame)
//   point (3)        a Euclidean point at the first position (L's frame)
//   camera (12)      a 3x4 projective camera, row major (on a sphere manifold)
//   homogeneous (4)  a projective point (on a sphere manifold)
//   rank2 (7)        F = U0 R(du) diag(1, s, 0) R(dv)^T V0^T: (du, dv, s)
//   affine (5)       Faugeras et al. 1995 §3.3's (beta, gamma, lambda, mu, nu) with
//                    alpha = 1: log(beta), log(gamma), lambda, mu, nu
//   infinity (3)     v of the plane at infinity (v, 1) in camera 0's frame
// Pixels: (0, 0) is the centre of the top-left pixel; residuals are in pixels
// (or, in disparity space, in (x, y, d) units).
#pragma once

#include <ceres/ceres.h>
#include <ceres/rotation.h>

#include <array>
#include <cmath>
#include <utility>
#include <vector>

namespace rigcal {
namespace recon {

using Mat34 = std::array<double, 12>;  // row major
using Mat33 = std::array<double, 9>;   // row major

// L (4x4, row major) from its 8 parameters and L[0][0] = sign.
template <typename T>
void LowerFromParams(const T* p, double sign, T* L) {
  for (int i = 0; i < 16; ++i) L[i] = T(0.0);
  L[0] = T(sign);
  L[4] = p[0], L[5] = p[1];
  L[8] = p[2], L[9] = p[3], L[10] = p[4];
  L[12] = p[5], L[13] = p[6], L[14] = p[7], L[15] = T(1.0);
}

// y = L x for a lower-triangular L (4x4 row major), x (4,).
template <typename T>
void MultiplyLower(const T* L, const T* x, T* y) {
  for (int r = 0; r < 4; ++r) {
    y[r] = T(0.0);
    for (int c = 0; c <= r; ++c) y[r] += L[4 * r + c] * x[c];
  }
}

// z = L^-1 y for a lower-triangular L, by forward substitution (no inverse formed).
template <typename T>
void SolveLower(const T* L, const T* y, T* z) {
  for (int r = 0; r < 4; ++r) {
    T sum = y[r];
    for (int c = 0; c < r; ++c) sum -= L[4 * r + c] * z[c];
    z[r] = sum / L[5 * r];
  }
}

// A homogeneous point displaced: [R x + t w; w] for x = (x, w) (4,).
template <typename T>
void Displace(const T* displacement, const T* x, T* y) {
  ceres::AngleAxisRotatePoint(displacement, x, y);
  for (int i = 0; i < 3; ++i) y[i] += displacement[3 + i] * x[3];
  y[3] = x[3];
}

// The pixel of a homogeneous point x (4,) by a 3x4 camera P (row major, doubles).
template <typename T>
void Project(const double* P, const T* x, T* pixel) {
  T h[3];
  for (int r = 0; r < 3; ++r)
    h[r] = P[4 * r] * x[0] + P[4 * r + 1] * x[1] + P[4 * r + 2] * x[2] + P[4 * r + 3] * x[3];
  pixel[0] = h[0] / h[2];
  pixel[1] = h[1] / h[2];
}

// H X = L^-1 D L X (seed 001 eq. 1): a projective point of position k (doubles)
// carried to position k+1.
template <typename T>
void CarryToNextPosition(const T* lower, const T* displacement, double sign,
                         const double* point_k, T* point_k1) {
  T L[16], x[4], euclidean_k[4], euclidean_k1[4];
  LowerFromParams(lower, sign, L);
  for (int i = 0; i < 4; ++i) x[i] = T(point_k[i]);
  MultiplyLower(L, x, euclidean_k);
  Displace(displacement, euclidean_k, euclidean_k1);
  SolveLower(L, euclidean_k1, point_k1);
}

// Devernay §5 in image space: a projective point of position k carried to position
// k+1 by H = L^-1 D L (seed 001 eq. 1) and projected by both rig cameras, against
// its pixels there.  Residuals (4): camera 0 (x, y), camera 1 (x, y).
struct TransferImageError {
  TransferImageError(const Mat34& P0, const Mat34& P1, const double* point_k,
                     const double* pixels_k1, double sign)
      : P0_(P0), P1_(P1), sign_(sign) {
    for (int i = 0; i < 4; ++i) point_k_[i] = point_k[i];
    for (int i = 0; i < 4; ++i) pixels_[i] = pixels_k1[i];
  }

  template <typename T>
  bool operator()(const T* lower, const T* displacement, T* residual) const {
    T projective_k1[4];
    CarryToNextPosition(lower, displacement, sign_, point_k_, projective_k1);
    Project(P0_.data(), projective_k1, residual);
    Project(P1_.data(), projective_k1, residual + 2);
    for (int i = 0; i < 4; ++i) residual[i] -= pixels_[i];
    return true;
  }

  static ceres::CostFunction* Create(const Mat34& P0, const Mat34& P1, const double* point_k,
                                     const double* pixels_k1, double sign) {
    return new ceres::AutoDiffCostFunction<TransferImageError, 4, 8, 6>(
        new TransferImageError(P0, P1, point_k, pixels_k1, sign));
  }

 private:
  Mat34 P0_, P1_;
  double point_k_[4];
  double pixels_[4];  // camera 0 (x, y), camera 1 (x, y) at position k+1
  double sign_;
};

// Devernay §5 in disparity space: (x, y, d) of H X_k against those of X_{k+1}.
struct TransferDisparityError {
  TransferDisparityError(const double* point_k, const double* point_k1, double sign)
      : sign_(sign) {
    for (int i = 0; i < 4; ++i) point_k_[i] = point_k[i];
    for (int i = 0; i < 3; ++i) target_[i] = point_k1[i] / point_k1[3];
  }

  template <typename T>
  bool operator()(const T* lower, const T* displacement, T* residual) const {
    T projective_k1[4];
    CarryToNextPosition(lower, displacement, sign_, point_k_, projective_k1);
    for (int i = 0; i < 3; ++i) residual[i] = projective_k1[i] / projective_k1[3] - target_[i];
    return true;
  }

  static ceres::CostFunction* Create(const double* point_k, const double* point_k1,
                                     double sign) {
    return new ceres::AutoDiffCostFunction<TransferDisparityError, 3, 8, 6>(
        new TransferDisparityError(point_k, point_k1, sign));
  }

 private:
  double point_k_[4];
  double target_[3];
  double sign_;
};

// Projective bundle adjustment (Faugeras et al. 1995 §2.5.2): a homogeneous point
// by a projective camera, in normalized image coordinates, divided by the view's
// normalization scale (so in pixels).  Residuals (2).
struct ProjectiveReprojectionError {
  ProjectiveReprojectionError(const double* observed, double scale)
      : observed_{observed[0], observed[1]}, scale_(scale) {}

  template <typename T>
  bool operator()(const T* camera, const T* point, T* residual) const {
    T h[3];
    for (int r = 0; r < 3; ++r)
      h[r] = camera[4 * r] * point[0] + camera[4 * r + 1] * point[1] +
             camera[4 * r + 2] * point[2] + camera[4 * r + 3] * point[3];
    residual[0] = (h[0] / h[2] - observed_[0]) / scale_;
    residual[1] = (h[1] / h[2] - observed_[1]) / scale_;
    return true;
  }

  static ceres::CostFunction* Create(const double* observed, double scale) {
    return new ceres::AutoDiffCostFunction<ProjectiveReprojectionError, 2, 12, 4>(
        new ProjectiveReprojectionError(observed, scale));
  }

 private:
  double observed_[2];
  double scale_;
};

// The epipolar lines of a match (x_a, x_b) under F (x_b^T F x_a = 0, 3x3 row major):
// F x_a (in image b) and F^T x_b (in image a), homogeneous; returns x_b^T F x_a.
template <typename T>
T EpipolarLines(const T* F, const double* x_a, const double* x_b, T* F_xa, T* Ft_xb) {
  for (int r = 0; r < 3; ++r) {
    F_xa[r] = F[3 * r] * x_a[0] + F[3 * r + 1] * x_a[1] + F[3 * r + 2];
    Ft_xb[r] = F[r] * x_b[0] + F[3 + r] * x_b[1] + F[6 + r];
  }
  return x_b[0] * F_xa[0] + x_b[1] * F_xa[1] + F_xa[2];
}

// det of a 4x4 matrix given as 4 rows of 4 (cofactor expansion along the first row).
template <typename T>
T Determinant4(const T* const rows[4]) {
  auto minor = [&](int skip) {  // 3x3 minor of rows 1..3 without column `skip`
    int c[3], n = 0;
    for (int j = 0; j < 4; ++j)
      if (j != skip) c[n++] = j;
    const T *a = rows[1], *b = rows[2], *d = rows[3];
    return a[c[0]] * (b[c[1]] * d[c[2]] - b[c[2]] * d[c[1]]) -
           a[c[1]] * (b[c[0]] * d[c[2]] - b[c[2]] * d[c[0]]) +
           a[c[2]] * (b[c[0]] * d[c[1]] - b[c[1]] * d[c[0]]);
  };
  return rows[0][0] * minor(0) - rows[0][1] * minor(1) + rows[0][2] * minor(2) -
         rows[0][3] * minor(3);
}

// F (3x3 row major) with x_b^T F x_a = 0 for cameras P_a, P_b (3x4 row major), up to
// scale: F[j][i] = (-1)^(i+j) det[P_a without row i; P_b without row j] (Hartley &
// Zisserman eq. 17.3), polynomial in the cameras (no pseudo-inverse to differentiate).
template <typename T>
void FundamentalOfCameras(const T* camera_a, const T* camera_b, T* F) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      const T* rows[4];
      int n = 0;
      for (int r = 0; r < 3; ++r)
        if (r != i) rows[n++] = camera_a + 4 * r;
      for (int r = 0; r < 3; ++r)
        if (r != j) rows[n++] = camera_b + 4 * r;
      const T det = Determinant4(rows);
      F[3 * j + i] = (i + j) % 2 == 0 ? det : -det;
    }
}

// Epipolar line adjustment (Faugeras et al. 1995 §2.5.1), one pair of views a, b and
// all their common tracks: each point's signed distance to the epipolar line of its
// correspondent, in normalized coordinates divided by that view's scale (px).
// Residuals (2 per track): in view b, then in view a.
struct EpipolarLineErrors {
  EpipolarLineErrors(std::vector<double> xa, std::vector<double> xb, double scale_a,
                     double scale_b)
      : xa_(std::move(xa)), xb_(std::move(xb)), scale_a_(scale_a), scale_b_(scale_b) {}

  template <typename T>
  bool operator()(const T* camera_a, const T* camera_b, T* residual) const {
    using std::sqrt;
    T F[9];
    FundamentalOfCameras(camera_a, camera_b, F);
    for (size_t k = 0; k < xa_.size() / 2; ++k) {
      T F_xa[3], Ft_xb[3];
      const T algebraic = EpipolarLines(F, &xa_[2 * k], &xb_[2 * k], F_xa, Ft_xb);
      residual[2 * k] = algebraic / sqrt(F_xa[0] * F_xa[0] + F_xa[1] * F_xa[1]) / scale_b_;
      residual[2 * k + 1] =
          algebraic / sqrt(Ft_xb[0] * Ft_xb[0] + Ft_xb[1] * Ft_xb[1]) / scale_a_;
    }
    return true;
  }

  static ceres::CostFunction* Create(std::vector<double> xa, std::vector<double> xb,
                                     double scale_a, double scale_b) {
    const int residuals = static_cast<int>(xa.size());  // 2 per track
    return new ceres::AutoDiffCostFunction<EpipolarLineErrors, ceres::DYNAMIC, 12, 12>(
        new EpipolarLineErrors(std::move(xa), std::move(xb), scale_a, scale_b), residuals);
  }

 private:
  std::vector<double> xa_, xb_;
  double scale_a_, scale_b_;
};

// Devernay's collineation refinement: H X1 projected by both rig cameras against
// the pixels at position 2.  H (16, row major) on a sphere manifold.  Residuals (4).
struct CollineationImageError {
  CollineationImageError(const Mat34& P0, const Mat34& P1, const double* point_1,
                         const double* pixels_2)
      : P0_(P0), P1_(P1) {
    for (int i = 0; i < 4; ++i) point_[i] = point_1[i];
    for (int i = 0; i < 4; ++i) pixels_[i] = pixels_2[i];
  }

  template <typename T>
  bool operator()(const T* H, T* residual) const {
    T x[4];
    for (int r = 0; r < 4; ++r)
      x[r] = H[4 * r] * point_[0] + H[4 * r + 1] * point_[1] + H[4 * r + 2] * point_[2] +
             H[4 * r + 3] * point_[3];
    Project(P0_.data(), x, residual);
    Project(P1_.data(), x, residual + 2);
    for (int i = 0; i < 4; ++i) residual[i] -= pixels_[i];
    return true;
  }

  static ceres::CostFunction* Create(const Mat34& P0, const Mat34& P1, const double* point_1,
                                     const double* pixels_2) {
    return new ceres::AutoDiffCostFunction<CollineationImageError, 4, 16>(
        new CollineationImageError(P0, P1, point_1, pixels_2));
  }

 private:
  Mat34 P0_, P1_;
  double point_[4];
  double pixels_[4];
};

// F in pixels of the rank-2 parameters: T1^T U0 R(du) diag(1, s, 0) R(dv)^T V0^T T0
// (Hartley-normalized coordinates inside, recon/weak/fundamental.py says why).
template <typename T>
void PixelFundamental(const T* rank2, const Mat33& U0, const Mat33& V0, const Mat33& T0,
                      const Mat33& T1, T* F) {
  T Ru[9], Rv[9], U[9], V[9], Fn[9], left[9];
  ceres::AngleAxisToRotationMatrix(rank2, ceres::RowMajorAdapter3x3(Ru));
  ceres::AngleAxisToRotationMatrix(rank2 + 3, ceres::RowMajorAdapter3x3(Rv));
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      U[3 * r + c] = U0[3 * r] * Ru[c] + U0[3 * r + 1] * Ru[3 + c] + U0[3 * r + 2] * Ru[6 + c];
      V[3 * r + c] = V0[3 * r] * Rv[c] + V0[3 * r + 1] * Rv[3 + c] + V0[3 * r + 2] * Rv[6 + c];
    }
  const T singular[3] = {T(1.0), rank2[6], T(0.0)};
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c)
      Fn[3 * r + c] = U[3 * r] * singular[0] * V[3 * c] +
                      U[3 * r + 1] * singular[1] * V[3 * c + 1] +
                      U[3 * r + 2] * singular[2] * V[3 * c + 2];
  for (int r = 0; r < 3; ++r)  // T1^T Fn
    for (int c = 0; c < 3; ++c)
      left[3 * r + c] = T1[r] * Fn[c] + T1[3 + r] * Fn[3 + c] + T1[6 + r] * Fn[6 + c];
  for (int r = 0; r < 3; ++r)  // (T1^T Fn) T0
    for (int c = 0; c < 3; ++c)
      F[3 * r + c] =
          left[3 * r] * T0[c] + left[3 * r + 1] * T0[3 + c] + left[3 * r + 2] * T0[6 + c];
}

// Every match's epipolar distance(s) under the rank-2 F, in one block (F is formed
// once per evaluation): "sampson" (kPerMatch 1, HZ eq. 11.9) or "symmetric" (2: x1
// to the line F x0, then x0 to F^T x1), signed, px.  Residuals: kPerMatch x N.
template <int kPerMatch>
struct EpipolarErrors {
  EpipolarErrors(const Mat33& U0, const Mat33& V0, const Mat33& T0, const Mat33& T1,
                 std::vector<double> x0, std::vector<double> x1)
      : U0_(U0), V0_(V0), T0_(T0), T1_(T1), x0_(std::move(x0)), x1_(std::move(x1)) {}

  template <typename T>
  bool operator()(const T* rank2, T* residual) const {
    using std::sqrt;
    T F[9];
    PixelFundamental(rank2, U0_, V0_, T0_, T1_, F);
    for (size_t k = 0; k < x0_.size() / 2; ++k) {
      T F_x0[3], Ft_x1[3];
      const T algebraic = EpipolarLines(F, &x0_[2 * k], &x1_[2 * k], F_x0, Ft_x1);
      T* out = residual + kPerMatch * k;
      if constexpr (kPerMatch == 1) {
        out[0] = algebraic / sqrt(F_x0[0] * F_x0[0] + F_x0[1] * F_x0[1] +
                                  Ft_x1[0] * Ft_x1[0] + Ft_x1[1] * Ft_x1[1]);
      } else {
        out[0] = algebraic / sqrt(F_x0[0] * F_x0[0] + F_x0[1] * F_x0[1]);
        out[1] = algebraic / sqrt(Ft_x1[0] * Ft_x1[0] + Ft_x1[1] * Ft_x1[1]);
      }
    }
    return true;
  }

  // x0, x1: the N matches' pixels, (x, y) each.
  static ceres::CostFunction* Create(const Mat33& U0, const Mat33& V0, const Mat33& T0,
                                     const Mat33& T1, std::vector<double> x0,
                                     std::vector<double> x1) {
    const int residuals = static_cast<int>(kPerMatch * (x0.size() / 2));
    return new ceres::AutoDiffCostFunction<EpipolarErrors, ceres::DYNAMIC, 7>(
        new EpipolarErrors(U0, V0, T0, T1, std::move(x0), std::move(x1)), residuals);
  }

 private:
  Mat33 U0_, V0_, T0_, T1_;
  std::vector<double> x0_, x1_;
};

// Faugeras et al. 1995 §3.3: the affine change A of upgrade.affine_change applied to
// a direction w (3,) of the base affine frame: U diag(d) w, U = [[1, l, m], [0, 1, n],
// [0, 0, 1]] (the skews), d = U^-1 (1, beta, gamma) (the fifth point's image).
template <typename T>
void AffineDirection(const T* affine, const T* d, const double* w, T* direction) {
  const T y[3] = {d[0] * w[0], d[1] * w[1], d[2] * w[2]};
  direction[0] = y[0] + affine[2] * y[1] + affine[3] * y[2];
  direction[1] = y[1] + affine[4] * y[2];
  direction[2] = y[2];
}

// §3.3's E: the cosine of two directions (the points at infinity of two orthogonal
// space lines, in the base affine frame) after the affine change of the parameters;
// alpha = 1, since the cosine does not change with the scale of d.  Residuals (1).
struct OrthogonalDirectionsError {
  OrthogonalDirectionsError(const double* w_a, const double* w_b)
      : w_a_{w_a[0], w_a[1], w_a[2]}, w_b_{w_b[0], w_b[1], w_b[2]} {}

  template <typename T>
  bool operator()(const T* affine, T* residual) const {
    using std::exp;
    using std::sqrt;
    T d[3];  // U^-1 (1, beta, gamma), by back substitution
    d[2] = exp(affine[1]);
    d[1] = exp(affine[0]) - affine[4] * d[2];
    d[0] = T(1.0) - affine[2] * d[1] - affine[3] * d[2];
    T a[3], b[3];
    AffineDirection(affine, d, w_a_, a);
    AffineDirection(affine, d, w_b_, b);
    const T dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    residual[0] = dot / sqrt((a[0] * a[0] + a[1] * a[1] + a[2] * a[2]) *
                             (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]));
    return true;
  }

  static ceres::CostFunction* Create(const double* w_a, const double* w_b) {
    return new ceres::AutoDiffCostFunction<OrthogonalDirectionsError, 1, 5>(
        new OrthogonalDirectionsError(w_a, w_b));
  }

 private:
  double w_a_[3], w_b_[3];
};

// The known-K Euclidean upgrade (recon/stratified/fountain.py): a camera K^-1 P_j =
// [M | m] of the frame where K^-1 P_0 = [I | 0], moved to the frame of the plane at
// infinity (v, 1): N = M + m v^T must be a scaled rotation.  Residuals (6): the upper
// triangle, row by row, of N N^T / (tr(N N^T) / 3) - I.
struct ScaledRotationError {
  explicit ScaledRotationError(const double* camera) {
    for (int i = 0; i < 12; ++i) camera_[i] = camera[i];
  }

  template <typename T>
  bool operator()(const T* v, T* residual) const {
    T N[3][3];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) N[r][c] = camera_[4 * r + c] + camera_[4 * r + 3] * v[c];
    T A[3][3];
    for (int r = 0; r < 3; ++r)
      for (int s = r; s < 3; ++s)
        A[r][s] = N[r][0] * N[s][0] + N[r][1] * N[s][1] + N[r][2] * N[s][2];
    const T scale = (A[0][0] + A[1][1] + A[2][2]) / 3.0;
    int k = 0;
    for (int r = 0; r < 3; ++r)
      for (int s = r; s < 3; ++s) residual[k++] = A[r][s] / scale - (r == s ? 1.0 : 0.0);
    return true;
  }

  // camera (12): K^-1 P_j, row major.
  static ceres::CostFunction* Create(const double* camera) {
    return new ceres::AutoDiffCostFunction<ScaledRotationError, 6, 3>(
        new ScaledRotationError(camera));
  }

 private:
  double camera_[12];
};

// Self-calibration with zero skew and square pixels (recon/stratified/self_calibration.py):
// a camera E_j = [M | m] of a start Euclidean frame, moved by the correction
// X_start = [[A, 0], [q^T, 1]] X_new (A upper triangular, A_00 = 1; q the plane at
// infinity's change): M' = M A + m q^T ~ K R.  From the DIAC w = M' M'^T ~ K K^T
// (HZ §19.3, K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]): cx = w02 / w22, cy = w12 / w22,
// fy^2 = w11 / w22 - cy^2, s fy = w01 / w22 - cx cy, fx^2 = w00 / w22 - cx^2 - s^2.
// Residuals (2): s / fy (the skew angle, rad, to first order) and fy / fx - 1.
struct SelfCalibrationError {
  explicit SelfCalibrationError(const double* camera) {
    for (int i = 0; i < 12; ++i) camera_[i] = camera[i];
  }

  template <typename T>
  bool operator()(const T* x, T* residual) const {
    // x: a01 a02 a11 a12 a22 q0 q1 q2.
    const T A[3][3] = {{T(1.0), x[0], x[1]}, {T(0.0), x[2], x[3]}, {T(0.0), T(0.0), x[4]}};
    T N[3][3];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) {
        N[r][c] = camera_[4 * r + 3] * x[5 + c];
        for (int k = 0; k <= c; ++k) N[r][c] += camera_[4 * r + k] * A[k][c];
      }
    T w[3][3];
    for (int r = 0; r < 3; ++r)
      for (int s = r; s < 3; ++s)
        w[r][s] = N[r][0] * N[s][0] + N[r][1] * N[s][1] + N[r][2] * N[s][2];
    const T cx = w[0][2] / w[2][2], cy = w[1][2] / w[2][2];
    const T fy2 = w[1][1] / w[2][2] - cy * cy;
    const T skew_fy = w[0][1] / w[2][2] - cx * cy;
    const T skew = skew_fy / sqrt(fy2);
    const T fx2 = w[0][0] / w[2][2] - cx * cx - skew * skew;
    residual[0] = skew_fy / fy2;
    residual[1] = sqrt(fy2 / fx2) - 1.0;
    return true;
  }

  // camera (12): E_j, row major.
  static ceres::CostFunction* Create(const double* camera) {
    return new ceres::AutoDiffCostFunction<SelfCalibrationError, 2, 8>(
        new SelfCalibrationError(camera));
  }

 private:
  double camera_[12];
};

}  // namespace recon
}  // namespace rigcal
