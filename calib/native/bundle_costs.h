// The residual of the bundle adjuster (rigcal.calib._bundle), named by frames.
// For an observation of target point i by camera c at position j:
//   point_in_rig = rig_from_target[j] * point_in_target[i]
//   point_in_cam = cam_from_rig[c] * point_in_rig
//   pixel        = Model::Project(intrinsics[c], point_in_cam)
//   residual     = sqrt(weight) (pixel - observed)            (Personnaz eq. 5)
// A pose block a_from_b is (qw, qx, qy, qz, tx, ty, tz): x_a = R(q) x_b + t,
// q a unit quaternion (Personnaz eq. 3-4).
//
// ReprojectionError<Model> is the specification: one observation, automatic
// derivatives (ceres examples/snavely_reprojection_error.h).  The solver uses
// two faster forms of the same residual, which tests/test_bundle.py checks
// against it:
//   ViewReprojectionCost<Model>  every observation of one view in one block,
//                                with analytic Jacobians (the chain rule);
//   CompressedViewCost<Model>    that block as the R of the QR of [J r]: the
//                                same normal equations in N + 7 rows.
// Why: one block per view cuts Ceres' per-block work (evaluation calls,
// manifold products, Schur bookkeeping) by the points per view, and the
// compression its per-row work by 2P / (N + 7); the rotation matrices are
// formed once per block, and d pixel / d (point_in_cam, intrinsics) comes from
// projection.h's ProjectWithJacobians (analytic for the normalized-plane
// models, a Jet otherwise).  This is what makes the rig solve beat mrcal's.
#pragma once

#include <Eigen/Core>
#include <Eigen/QR>
#include <ceres/ceres.h>
#include <ceres/rotation.h>

#include <algorithm>
#include <array>
#include <memory>
#include <utility>
#include <vector>

#include "models.h"
#include "projection.h"

namespace rigcal::bundle {

constexpr int kPoseSize = 7;     // qw qx qy qz tx ty tz
constexpr int kWarpSize = 2;     // the target's warp parameters (e.g. kx, ky)
constexpr int kPoseTangent = 6;  // (d, dt) of Ceres' QuaternionManifold x R^3
using PoseBlock = std::array<double, kPoseSize>;

// The per-point loops below are flattened (every call in them inlined): GCC
// otherwise keeps Eigen's small fixed-size assignments (R x + t, the 2x3
// products), which the 17 models' instantiations share, as calls, and a view
// block's evaluation takes 5-7 % longer than with the same arithmetic written
// out by hand.
#if defined(__GNUC__)
#define RIGCAL_FLATTEN __attribute__((flatten))
#else
#define RIGCAL_FLATTEN
#endif

using Vector2 = Eigen::Vector2d;
using Vector3 = Eigen::Vector3d;
using Matrix3 = Eigen::Matrix3d;
template <int Rows, int Cols>
using RowMajorMatrix = Eigen::Matrix<double, Rows, Cols, Eigen::RowMajor>;
using WarpBasis = RowMajorMatrix<3, kWarpSize>;  // d point_in_target / d warp

// ------------------------------------------------------ the specification --

// point_in_a = a_from_b * point_in_b for a pose block (q unit: kept so by the manifold).
template <typename T>
void TransformPoint(const T* a_from_b, const T* point_in_b, T* point_in_a) {
  ceres::UnitQuaternionRotatePoint(a_from_b, point_in_b, point_in_a);
  for (int i = 0; i < 3; ++i) point_in_a[i] += a_from_b[4 + i];
}

// The pixel of a target point: Model::Project(cam_from_rig * rig_from_target * point).
template <class Model, typename T>
bool ProjectTargetPoint(const T* intrinsics, const T* cam_from_rig, const T* rig_from_target,
                        const T* point_in_target, T* pixel) {
  T point_in_rig[3], point_in_cam[3];
  TransformPoint(rig_from_target, point_in_target, point_in_rig);
  TransformPoint(cam_from_rig, point_in_rig, point_in_cam);
  return Model::Project(intrinsics, point_in_cam, pixel);
}

// Personnaz eq. (5) for one observation, sqrt(w) (pixel - observed), autodiffed
// over (intrinsics, cam_from_rig, rig_from_target): the reference.
template <class Model>
struct ReprojectionError {
  ReprojectionError(const double* point_in_target, const double* observed, double sqrt_weight)
      : point_in_target_{point_in_target[0], point_in_target[1], point_in_target[2]},
        observed_{observed[0], observed[1]},
        sqrt_weight_(sqrt_weight) {}

  template <typename T>
  bool operator()(const T* intrinsics, const T* cam_from_rig, const T* rig_from_target,
                  T* residual) const {
    const T point_in_target[3] = {T(point_in_target_[0]), T(point_in_target_[1]),
                                  T(point_in_target_[2])};
    T pixel[2];
    if (!ProjectTargetPoint<Model>(intrinsics, cam_from_rig, rig_from_target, point_in_target,
                                   pixel))
      return false;
    residual[0] = sqrt_weight_ * (pixel[0] - observed_[0]);
    residual[1] = sqrt_weight_ * (pixel[1] - observed_[1]);
    return true;
  }

  static ceres::CostFunction* Create(const double* point_in_target, const double* observed,
                                     double sqrt_weight) {
    return new ceres::AutoDiffCostFunction<ReprojectionError, 2, Model::kNumParams, kPoseSize,
                                           kPoseSize>(
        new ReprojectionError(point_in_target, observed, sqrt_weight));
  }

 private:
  double point_in_target_[3];
  double observed_[2];
  double sqrt_weight_;
};

// ---------------------------------------------------- analytic derivatives --

// R(q) of a unit quaternion (w, x, y, z): the same polynomial as
// ceres::UnitQuaternionRotatePoint, R x = x + 2 w (v × x) + 2 v × (v × x).
inline Matrix3 RotationFromUnitQuaternion(const double* q) {
  const double w = q[0], a = q[1], b = q[2], c = q[3];
  Matrix3 R;
  R << 1 - 2 * (b * b + c * c), 2 * (a * b - w * c), 2 * (a * c + w * b),  //
      2 * (a * b + w * c), 1 - 2 * (a * a + c * c), 2 * (b * c - w * a),   //
      2 * (a * c - w * b), 2 * (b * c + w * a), 1 - 2 * (a * a + b * b);
  return R;
}

// A pose block as a rotation matrix and a translation, formed once per
// residual block: point_in_a = a_from_b * point_in_b.
struct RigidTransform {
  explicit RigidTransform(const double* pose)
      : rotation(RotationFromUnitQuaternion(pose)), translation(pose + 4) {}
  Vector3 operator*(const Vector3& point) const { return rotation * point + translation; }

  Matrix3 rotation;
  Vector3 translation;
};

// [x]×, the matrix of x × (·).
inline Matrix3 Skew(const Vector3& x) {
  Matrix3 S;
  S << 0, -x[2], x[1],  //
      x[2], 0, -x[0],     //
      -x[1], x[0], 0;
  return S;
}

// d (R(q) x) / dq (3x4) of the polynomial above, on all of R^4 (Ceres'
// QuaternionManifold then multiplies it by its PlusJacobian): with v = (q1, q2, q3),
//   d/dw = 2 v × x,   d/dv = -2 w [x]× + 2 ((v·x) I + v x^T - 2 x v^T).
inline RowMajorMatrix<3, 4> RotatedPointQuaternionJacobian(const double* q, const Vector3& x) {
  const double w = q[0];
  const Eigen::Map<const Vector3> v(q + 1);
  RowMajorMatrix<3, 4> D;
  D.col(0) = 2 * v.cross(x);
  D.rightCols<3>() = -2 * w * Skew(x) +
                     2 * (v.dot(x) * Matrix3::Identity() + v * x.transpose() -
                          2 * x * v.transpose());
  return D;
}

// d residual / d (q, t) (2x7) of a pose block a_from_b, from the residual's
// derivative by the point the pose outputs (2x3) and the point it moves:
// [d residual / d point_in_a · d (R(q) point_in_b) / dq,  d residual / d point_in_a].
template <class Out>
void PoseJacobian(const RowMajorMatrix<2, 3>& dresidual_dpoint_in_a, const double* a_from_b,
                  const Vector3& point_in_b, Out&& dresidual_dpose) {
  dresidual_dpose.template leftCols<4>() =
      dresidual_dpoint_in_a * RotatedPointQuaternionJacobian(a_from_b, point_in_b);
  dresidual_dpose.template rightCols<3>() = dresidual_dpoint_in_a;
}

// -------------------------------------------------- one block per view --

// Personnaz eq. (5) for the observations of one view (camera c, position j):
// residuals (2P,), with analytic Jacobians over the blocks (intrinsics[c],
// cam_from_rig[c], rig_from_target[j] [, target warp]):
//   d r / d intrinsics      = sqrt(w) d pixel / d intrinsics
//   d r / d cam_from_rig    = PoseJacobian(A, cam_from_rig, point_in_rig),
//                             A = sqrt(w) d pixel / d point_in_cam
//   d r / d rig_from_target = PoseJacobian(A R_cam_from_rig, rig_from_target, point_in_target)
//   d r / d warp            = A R_cam_from_rig R_rig_from_target B_k.
template <class Model>
class ViewReprojectionCost final : public ceres::CostFunction {
 public:
  static constexpr int kN = Model::kNumParams;

  // points_in_target (P, 3), observed (P, 2) px, sqrt_weights (P,); warp_basis
  // (P, 3, kWarpSize) or empty: with it a 4th parameter block, the target's
  // warp k (kWarpSize,), moves point i to point_in_target_i + B_i k (the
  // target's own shape estimated, e.g. mrcal's two-parameter board deflection).
  ViewReprojectionCost(std::vector<double> points_in_target, std::vector<double> observed,
                       std::vector<double> sqrt_weights, std::vector<double> warp_basis = {})
      : points_in_target_(std::move(points_in_target)), observed_(std::move(observed)),
        sqrt_weights_(std::move(sqrt_weights)), warp_basis_(std::move(warp_basis)) {
    set_num_residuals(2 * static_cast<int>(sqrt_weights_.size()));
    *mutable_parameter_block_sizes() = {kN, kPoseSize, kPoseSize};
    if (warped()) mutable_parameter_block_sizes()->push_back(kWarpSize);
  }

  bool warped() const { return !warp_basis_.empty(); }
  size_t num_points() const { return sqrt_weights_.size(); }
  // Observation k's data (CompressedViewCost forms its own Jacobian rows from them).
  double sqrt_weight(size_t k) const { return sqrt_weights_[k]; }
  Eigen::Map<const Vector2> observed(size_t k) const {
    return Eigen::Map<const Vector2>(&observed_[2 * k]);
  }
  Eigen::Map<const WarpBasis> warp_basis(size_t k) const {
    return Eigen::Map<const WarpBasis>(&warp_basis_[3 * kWarpSize * k]);
  }
  // Target point k as currently estimated: point_in_target + B_k warp (warp nullptr: rigid).
  Vector3 PointInTarget(size_t k, const double* warp) const {
    Vector3 point = Eigen::Map<const Vector3>(&points_in_target_[3 * k]);
    if (warp)
      for (int w = 0; w < kWarpSize; ++w) point += warp_basis(k).col(w) * warp[w];
    return point;
  }

  RIGCAL_FLATTEN bool Evaluate(double const* const* parameters, double* residuals,
                               double** jacobians) const override {
    const double* intrinsics = parameters[0];
    const RigidTransform cam_from_rig(parameters[1]), rig_from_target(parameters[2]);
    const double* warp = warped() ? parameters[3] : nullptr;
    const bool any_jacobian = jacobians != nullptr &&
                              (jacobians[0] || jacobians[1] || jacobians[2] ||
                               (warped() && jacobians[3]));
    for (size_t k = 0; k < num_points(); ++k) {
      const Vector3 point_in_target = PointInTarget(k, warp);
      const Vector3 point_in_rig = rig_from_target * point_in_target;
      const Vector3 point_in_cam = cam_from_rig * point_in_rig;
      Eigen::Map<Vector2> residual(residuals + 2 * k);
      const bool ok = any_jacobian
                          ? ResidualWithJacobians(k, parameters, cam_from_rig, rig_from_target,
                                                  point_in_target, point_in_rig, point_in_cam,
                                                  residual, jacobians)
                          : Residual(k, intrinsics, point_in_cam, residual);
      if (!ok) return false;  // not imageable: Ceres rejects the step
    }
    return true;
  }

 private:
  bool Residual(size_t k, const double* intrinsics, const Vector3& point_in_cam,
                Eigen::Map<Vector2>& residual) const {
    Vector2 pixel;
    if (!Model::Project(intrinsics, point_in_cam.data(), pixel.data())) return false;
    residual = sqrt_weights_[k] * (pixel - observed(k));
    return true;
  }

  bool ResidualWithJacobians(size_t k, double const* const* parameters,
                             const RigidTransform& cam_from_rig,
                             const RigidTransform& rig_from_target,
                             const Vector3& point_in_target, const Vector3& point_in_rig,
                             const Vector3& point_in_cam, Eigen::Map<Vector2>& residual,
                             double** jacobians) const {
    Vector2 pixel;
    RowMajorMatrix<2, 3> dpixel_dpoint_in_cam;
    RowMajorMatrix<2, kN> dpixel_dintrinsics;
    if (!ProjectWithJacobians<Model>(parameters[0], point_in_cam.data(), pixel.data(),
                                     dpixel_dpoint_in_cam.data(), dpixel_dintrinsics.data()))
      return false;
    const double s = sqrt_weights_[k];
    residual = s * (pixel - observed(k));
    if (jacobians[0])
      Eigen::Map<RowMajorMatrix<2, kN>>(jacobians[0] + 2 * k * kN) = s * dpixel_dintrinsics;
    const RowMajorMatrix<2, 3> dresidual_dpoint_in_cam = s * dpixel_dpoint_in_cam;
    if (jacobians[1])
      PoseJacobian(dresidual_dpoint_in_cam, parameters[1], point_in_rig,
                   Eigen::Map<RowMajorMatrix<2, kPoseSize>>(jacobians[1] + 2 * k * kPoseSize));
    const bool warp_jacobian = warped() && jacobians[3];
    if (!jacobians[2] && !warp_jacobian) return true;
    const RowMajorMatrix<2, 3> dresidual_dpoint_in_rig =
        dresidual_dpoint_in_cam * cam_from_rig.rotation;
    if (jacobians[2])
      PoseJacobian(dresidual_dpoint_in_rig, parameters[2], point_in_target,
                   Eigen::Map<RowMajorMatrix<2, kPoseSize>>(jacobians[2] + 2 * k * kPoseSize));
    if (warp_jacobian)
      Eigen::Map<RowMajorMatrix<2, kWarpSize>>(jacobians[3] + 2 * k * kWarpSize) =
          dresidual_dpoint_in_rig * rig_from_target.rotation * warp_basis(k);
    return true;
  }

  std::vector<double> points_in_target_, observed_, sqrt_weights_, warp_basis_;
};

// ---------------------------------------------- the view block compressed --

// A view block compressed to a square root of its Gauss-Newton information:
// with A = [J r] (2P x (C+1)), any R with R^T R = A^T A gives residuals
// r~ = R[:, C] and Jacobians J~ = R[:, :C] with
//   J~^T J~ = J^T J,   J~^T r~ = J^T r,   ||r~||^2 = ||r||^2,
// i.e. the same cost, gradient, Gauss-Newton / LM normal equations, Schur
// complement and covariance as the uncompressed block, in C + 1 rows instead
// of 2P (~16 instead of 280): Ceres' per-row work (Jacobian checks, manifold
// products, Schur elimination) shrinks accordingly.  (The idea of
// "square-root" bundle adjustment, Demmel et al. CVPR 2021, applied per view.)
// R from a Householder QR of A (rank-deficient A is fine: a single view does
// not fix all its columns).  A residual-only evaluation returns (0, ..., ||r||).
//
// One view cannot tell the camera's pose from the target's: only point_in_cam =
// R_c (R_j X + t_j) + t_c enters.  In the tangent spaces (d, dt) of Ceres'
// QuaternionManifold x R^3 (q <- [cos|d|, sin|d| d/|d|] q, a left rotation by
// 2d), with z = R_j X and A~ = d r / d point_in_rig = A R_c:
//   d r / d (d_j, t_j) = A~ [-2 [z]x, I]                    =: J_j
//   d r / d (d_c, t_c) = A [-2 [R_c point_in_rig]x, I] = J_j T,
//   T = [[R_c^T, 0], [-2 [t_j]x R_c^T, R_c^T]]   (6x6, from [R y]x = R [y]x R^T)
// so the QR runs on [J_K J_j J_warp r] (N + 6 + 2 + 1 columns instead of the
// N + 14 + 2 + 1 ambient ones: ~2x fewer flops, 8 fewer rows) and the camera's
// rows are R_j T.  Ceres wants ambient Jacobians G (its local Jacobian is
// G P with P = blockdiag(P_q, I3) the manifold's PlusJacobian): a tangent row g
// is returned as (g_d P_q^T / |q|^2, g_t), exact since P_q^T P_q = |q|^2 I (the
// columns of P_q are e_i q).  The ambient values are therefore not those of
// the autodiff reference, only their products with P (tests/test_bundle.py).
template <class Model>
class CompressedViewCost final : public ceres::CostFunction {
 public:
  static constexpr int kN = Model::kNumParams;
  static constexpr int kCols = kN + kPoseTangent + kWarpSize;  // most QR columns

  explicit CompressedViewCost(std::unique_ptr<ViewReprojectionCost<Model>> view)
      : view_(std::move(view)) {
    *mutable_parameter_block_sizes() = view_->parameter_block_sizes();
    set_num_residuals(Columns() + 1);
  }

  // Back to the uncompressed block (when compressing would not shorten it).
  std::unique_ptr<ViewReprojectionCost<Model>> ReleaseView() { return std::move(view_); }

  // The QR's columns when every block varies: kCols without the warp when absent.
  int Columns() const { return view_->warped() ? kCols : kCols - kWarpSize; }

  bool Evaluate(double const* const* parameters, double* residuals,
                double** jacobians) const override {
    const int rows = view_->num_residuals();
    Scratch& scratch = ThreadScratch();
    const Wanted wanted{jacobians && jacobians[0], jacobians && (jacobians[1] || jacobians[2]),
                        view_->warped() && jacobians && jacobians[3]};
    if (!wanted.intrinsics && !wanted.pose && !wanted.warp) {
      scratch.r.resize(rows);
      if (!view_->Evaluate(parameters, scratch.r.data(), nullptr)) return false;
      Eigen::Map<Eigen::VectorXd> compressed(residuals, Columns() + 1);
      compressed.setZero();
      compressed[Columns()] = Eigen::Map<const Eigen::VectorXd>(scratch.r.data(), rows).norm();
      return true;
    }
    // Only the blocks Ceres asks for enter the QR (the QR costs ~2 rows x cols^2):
    // R^T R is A^T A restricted to them.
    const Layout layout = wanted.ColumnLayout();
    scratch.A.resize(static_cast<size_t>(rows) * (layout.cols + 1));
    Eigen::Map<ColMajorMatrix> A(scratch.A.data(), rows, layout.cols + 1);
    if (!FillRows(parameters, wanted, layout, A)) return false;  // not imageable
    SquareRootFactorInPlace(A);  // A's upper (cols + 1) x (cols + 1) triangle is R
    WriteCompressed(parameters, jacobians, wanted, layout, A, residuals);
    return true;
  }

 private:
  using ColMajorMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic>;
  // R of the QR (at most kCols + 1 square), on the stack.
  using TriangleMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::ColMajor,
                                       kCols + 1, kCols + 1>;
  using TangentRows = Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::ColMajor, kCols + 1, 3>;

  struct Layout {  // first QR column of each block; cols = the residual's column
    int pose, warp, cols;
  };
  struct Wanted {  // which Jacobians Ceres asked for (pose: either pose block)
    bool intrinsics, pose, warp;
    Layout ColumnLayout() const {
      const int pose_column = intrinsics ? kN : 0;
      const int warp_column = pose_column + (pose ? kPoseTangent : 0);
      return {pose_column, warp_column, warp_column + (warp ? kWarpSize : 0)};
    }
  };

  // Per-thread buffers reused across evaluations (Ceres evaluates residual
  // blocks from num_threads threads; views differ in size, and a std::vector
  // keeps its capacity): once warm, an evaluation allocates only the QR's two
  // column-sized vectors.
  struct Scratch {
    std::vector<double> r, A;
  };
  static Scratch& ThreadScratch() {
    thread_local Scratch scratch;
    return scratch;
  }

  // A = [J_K J_j J_warp r] (rows x (cols + 1)), the tangent Jacobian of the
  // header comment, two rows per point.  False when a point is not imageable.
  RIGCAL_FLATTEN bool FillRows(double const* const* parameters, const Wanted& wanted,
                               const Layout& layout, Eigen::Map<ColMajorMatrix>& A) const {
    const double* intrinsics = parameters[0];
    const RigidTransform cam_from_rig(parameters[1]), rig_from_target(parameters[2]);
    const double* warp = view_->warped() ? parameters[3] : nullptr;
    for (size_t k = 0; k < view_->num_points(); ++k) {
      const Vector3 point_in_target = view_->PointInTarget(k, warp);
      const Vector3 z = rig_from_target.rotation * point_in_target;  // R_j X
      const Vector3 point_in_rig = z + rig_from_target.translation;
      const Vector3 point_in_cam = cam_from_rig * point_in_rig;
      Vector2 pixel;
      RowMajorMatrix<2, 3> dpixel_dpoint_in_cam;
      RowMajorMatrix<2, kN> dpixel_dintrinsics;
      if (!ProjectWithJacobians<Model>(intrinsics, point_in_cam.data(), pixel.data(),
                                       dpixel_dpoint_in_cam.data(), dpixel_dintrinsics.data()))
        return false;
      const double s = view_->sqrt_weight(k);
      const int row = static_cast<int>(2 * k);
      A.template block<2, 1>(row, layout.cols) = s * (pixel - view_->observed(k));
      if (wanted.intrinsics) A.template block<2, kN>(row, 0) = s * dpixel_dintrinsics;
      if (!wanted.pose && !wanted.warp) continue;
      // A~ = sqrt(w) d pixel / d point_in_cam R_c
      const RowMajorMatrix<2, 3> dresidual_dpoint_in_rig =
          s * (dpixel_dpoint_in_cam * cam_from_rig.rotation);
      if (wanted.pose) {  // A~ (-2 [z]x) row by row: a^T (-2 [z]x) = 2 (z x a); then A~
        for (int r = 0; r < 2; ++r)
          A.template block<1, 3>(row + r, layout.pose) =
              2 * z.cross(dresidual_dpoint_in_rig.row(r).transpose()).transpose();
        A.template block<2, 3>(row, layout.pose + 3) = dresidual_dpoint_in_rig;
      }
      if (wanted.warp)  // A~ R_j B_k
        A.template block<2, kWarpSize>(row, layout.warp) =
            dresidual_dpoint_in_rig * (rig_from_target.rotation * view_->warp_basis(k));
    }
    return true;
  }

  // The residuals and ambient Jacobians from R (A's upper triangle); rows past
  // cols + 1 are zero.
  RIGCAL_FLATTEN void WriteCompressed(double const* const* parameters, double** jacobians,
                                      const Wanted& wanted, const Layout& layout,
                                      const Eigen::Map<ColMajorMatrix>& A,
                                      double* residuals) const {
    const int rows = Columns() + 1, n = layout.cols + 1;
    const TriangleMatrix R = A.topLeftCorner(n, n).template triangularView<Eigen::Upper>();
    Eigen::Map<Eigen::VectorXd> compressed(residuals, rows);
    compressed.setZero();
    compressed.head(n) = R.col(layout.cols);
    if (wanted.intrinsics) {
      Eigen::Map<RowMajorMatrix<Eigen::Dynamic, kN>> J(jacobians[0], rows, kN);
      J.setZero();
      J.topRows(n) = R.leftCols(kN);
    }
    if (wanted.warp) {
      Eigen::Map<RowMajorMatrix<Eigen::Dynamic, kWarpSize>> J(jacobians[3], rows, kWarpSize);
      J.setZero();
      J.topRows(n) = R.middleCols(layout.warp, kWarpSize);
    }
    if (!wanted.pose) return;
    // Tangent rows of rig_from_target, J_j; those of cam_from_rig are J_j T:
    // ((g_d + 2 t_j x g_t) R_c^T, g_t R_c^T) row by row.
    const TangentRows rig_from_target_d = R.middleCols(layout.pose, 3);
    const TangentRows translation = R.middleCols(layout.pose + 3, 3);
    const double* rig_from_target = parameters[2];
    if (jacobians[2])
      WriteAmbientPoseRows(rig_from_target_d, translation, rig_from_target, rows, jacobians[2]);
    if (jacobians[1]) {
      const Eigen::Map<const Vector3> t_rig_from_target(rig_from_target + 4);
      TangentRows v(n, 3);
      for (int i = 0; i < n; ++i)
        v.row(i) = rig_from_target_d.row(i) +
                   2 * t_rig_from_target.cross(translation.row(i).transpose()).transpose();
      const Matrix3 R_cam_from_rig = RotationFromUnitQuaternion(parameters[1]);
      WriteAmbientPoseRows(v * R_cam_from_rig.transpose(), translation * R_cam_from_rig.transpose(),
                           parameters[1], rows, jacobians[1]);
    }
  }

  // Tangent rows (g_d, g_t) (n x 3 each) of a pose block as ambient (q, t) rows
  // (rows x 7, zero past n) whose products with the PlusJacobian
  // blockdiag(P_q, I3) are the tangent rows: (g_d P_q^T / |q|^2, g_t).
  static void WriteAmbientPoseRows(const TangentRows& g_d, const TangentRows& g_t,
                                   const double* pose, int rows, double* out) {
    RowMajorMatrix<4, 3> P_q;
    ceres::QuaternionManifold().PlusJacobian(pose, P_q.data());
    const double norm2 =
        pose[0] * pose[0] + pose[1] * pose[1] + pose[2] * pose[2] + pose[3] * pose[3];
    Eigen::Map<RowMajorMatrix<Eigen::Dynamic, kPoseSize>> J(out, rows, kPoseSize);
    J.setZero();
    const int n = static_cast<int>(g_d.rows());
    J.topLeftCorner(n, 4) = g_d * P_q.transpose() / norm2;
    J.block(0, 4, n, 3) = g_t;
  }

  // R of the Householder QR of A (A = Q R), computed in A's own storage
  // (Eigen's in-place decomposition through Ref): backward stable, unlike a
  // factorization of A^T A, whose squared condition number leaves errors in
  // J~^T r~ that do not cancel at the minimum (measured: rejected steps).
  // Below the diagonal A then holds the Householder vectors, not zeros.
  static void SquareRootFactorInPlace(Eigen::Map<ColMajorMatrix>& A) {
    const Eigen::HouseholderQR<Eigen::Ref<ColMajorMatrix>> qr(A);
  }

  std::unique_ptr<ViewReprojectionCost<Model>> view_;
};

// ---------------------------------------------------------------- prior --

// The rows of a prior on one parameter block: r_i = scale_i (x[index_i] - target_i)
// + cross_i (x[partner_i] - partner_target_i), partner_i -1 (and cross_i 0) where the
// row weights one parameter.
struct PriorRows {
  std::vector<int> index, partner;
  std::vector<double> target, scale, partner_target, cross;
};

// A Gaussian prior on some of one camera's intrinsics (calib/regularization.py chooses
// the rows: mrcal-style regularization of distortion and principal point; a row with a
// partner is one row of a 2 x 2 square root, e.g. a spline knot's radial and 10x
// tangential pull).  Linear, so its Jacobian is constant.
class IntrinsicsPriorCost final : public ceres::CostFunction {
 public:
  IntrinsicsPriorCost(int num_params, PriorRows rows) : rows_(std::move(rows)) {
    set_num_residuals(static_cast<int>(rows_.index.size()));
    mutable_parameter_block_sizes()->push_back(num_params);
  }

  bool Evaluate(double const* const* parameters, double* residuals,
                double** jacobians) const override {
    const int count = num_residuals(), cols = parameter_block_sizes()[0];
    const double* x = parameters[0];
    for (int i = 0; i < count; ++i) {
      residuals[i] = rows_.scale[i] * (x[rows_.index[i]] - rows_.target[i]);
      if (rows_.partner[i] >= 0)
        residuals[i] += rows_.cross[i] * (x[rows_.partner[i]] - rows_.partner_target[i]);
    }
    if (jacobians != nullptr && jacobians[0] != nullptr) {
      std::fill(jacobians[0], jacobians[0] + count * cols, 0.0);
      for (int i = 0; i < count; ++i) {
        jacobians[0][i * cols + rows_.index[i]] = rows_.scale[i];
        if (rows_.partner[i] >= 0) jacobians[0][i * cols + rows_.partner[i]] += rows_.cross[i];
      }
    }
    return true;
  }

 private:
  PriorRows rows_;
};

// ----------------------------------------------------------- construction --

// The observations of one residual block, in the view cost's layout
// (warp_basis empty unless the target's warp is estimated).
struct BlockData {
  std::vector<double> points_in_target, observed, sqrt_weights, warp_basis;
  bool compress = true;  // CompressedViewCost where it shortens the block
};

// The solver's block for a view: compressed where that shortens it.
template <class Model>
ceres::CostFunction* MakeViewCost(BlockData data) {
  auto view = std::make_unique<ViewReprojectionCost<Model>>(
      std::move(data.points_in_target), std::move(data.observed), std::move(data.sqrt_weights),
      std::move(data.warp_basis));
  if (!data.compress) return view.release();
  const int view_rows = view->num_residuals();
  auto compressed = std::make_unique<CompressedViewCost<Model>>(std::move(view));
  if (compressed->num_residuals() < view_rows) return compressed.release();
  return compressed->ReleaseView().release();
}

// The reference for one observation (BlockData of one point).
template <class Model>
ceres::CostFunction* MakeAutoDiffCost(BlockData data) {
  return ReprojectionError<Model>::Create(data.points_in_target.data(), data.observed.data(),
                                          data.sqrt_weights[0]);
}

}  // namespace rigcal::bundle
