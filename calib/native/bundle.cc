// Bundle adjustment of "cameras of a rig observe a known target at several
// positions": rigcal.calib._bundle.  Python (calib/bundle.py) validates every
// input before it reaches this file, so nothing here can trip a glog CHECK of
// Ceres (which would abort the interpreter); see "Safety" below.
//
// Parameterization (Personnaz & Sturm 2002 §2.1-2.2: rotations by unit
// quaternions, translations by 3-vectors):
//   intrinsics[c]        (N_c,) the camera model's parameters (models.h); a
//                        per-camera mask of fixed entries uses SubsetManifold
//   cam_from_rig[c]      (7,) = (qw, qx, qy, qz, tx, ty, tz), x_cam = R(q) x_rig + t
//                        (Personnaz eq. 3, X' = R X + t)
//   rig_from_target[j]   (7,) likewise, x_rig = R(q) x_target + t (position j; eq. 4)
// Each pose is ONE parameter block on ProductManifold<QuaternionManifold,
// EuclideanManifold<3>>, so a position is the single block b_j = (q_j, t_j) of
// eq. 10 and one Schur e-block (tangent 6); the camera blocks form a.  Eq. 12
// (position j's measurements do not depend on b_k, k != j) is what makes J
// block-arrowhead (eq. 13) and the positions eliminable first.
// Ceres' QuaternionManifold updates q <- [cos|d|, sin|d| d/|d|] * q: a left
// perturbation by the rotation vector 2d.  Covariances are returned in the
// tangent (w, t) with w = 2d (radians), i.e. R <- Exp(w) R, t <- t + dt.
//
// Residual: Personnaz eq. (5), chi = sum_l ||x_l - x^_l||^2, a 2-vector per
// observation scaled by sqrt(weight).  Residual blocks (ViewReprojectionCost):
// one per VIEW (camera c, position j) holding all its observations, 2 P_view
// residuals over the blocks (intrinsics[c], cam_from_rig[c],
// rig_from_target[j]); this cuts Ceres' per-block work (evaluation calls,
// manifold Jacobian products, Schur bookkeeping) by the points per view.  A
// robust loss acts on a block's whole squared norm, so with a loss (and when
// asked, group_views = false) each observation is its own block instead.
// A view block of many points is compressed to N + 7 rows (N + 9 with a
// target warp) with the same normal equations (CompressedViewCost).
// Jacobians are analytic (the chain rule below), not autodiff over the whole
// chain: the poses' rotation matrices are formed once per block,
// d x_cam / d (q, t) is written out, and d pixel / d (x_cam, intrinsics) is
// projection.h's ProjectWithJacobians, the same compile-time dispatch as
// rigcal.calib.project with gradients: models "pinhole after a normalized-plane
// distortion" by the chain rule through the normalized plane with the model's
// analytic DistortionJacobians (OpenCV) or a Jet over (x, y, coefficients)
// (CamCal), any other model by a Jet over (x_cam, intrinsics).  The autodiff
// functor (ReprojectionError) is kept as the reference the tests compare to.
//
// Safety (Ceres CHECKs this usage can reach, and why they cannot fire):
//   - parameter blocks are preallocated and never reallocated (stable
//     pointers), each added with its final size; no block appears twice in a
//     residual (distinct buffers);
//   - manifolds/constness are set only on blocks that are in the problem;
//   - RemoveResidualBlock is called once per id (enable_fast_removal);
//   - the elimination ordering holds exactly the problem's parameter blocks;
//   - Covariance: only free blocks, no duplicate pairs, and blocks are read
//     only after Compute() succeeded (a rank-deficient problem returns false,
//     which is reported as a status).
#include <Eigen/Dense>
#include <ceres/ceres.h>
#include <ceres/rotation.h>
#include <glog/logging.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <memory>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

#include "models.h"
#include "projection.h"

namespace py = pybind11;
using Array = py::array_t<double, py::array::c_style | py::array::forcecast>;
using IndexArray = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

namespace rigcal {
namespace {

constexpr int kPoseSize = 7;     // qw qx qy qz tx ty tz
constexpr int kWarpSize = 2;     // the target's warp parameters (e.g. kx, ky)
constexpr int kPoseTangent = 6;  // w (rad, left perturbation), dt
using PoseBlock = std::array<double, kPoseSize>;
using PoseManifold = ceres::ProductManifold<ceres::QuaternionManifold, ceres::EuclideanManifold<3>>;

// x_out = R(q) x + t for a pose block (q unit: kept so by the manifold).
template <typename T>
void TransformPoint(const T* pose, const T* x, T* x_out) {
  ceres::UnitQuaternionRotatePoint(pose, x, x_out);
  for (int i = 0; i < 3; ++i) x_out[i] += pose[4 + i];
}

// The pixel of a target point: Model::Project(cam_from_rig * rig_from_target * X).
template <class Model, typename T>
bool ProjectTargetPoint(const T* intrinsics, const T* cam_from_rig, const T* rig_from_target,
                        const T* point_in_target, T* pixel) {
  T point_in_rig[3], point_in_cam[3];
  TransformPoint(rig_from_target, point_in_target, point_in_rig);
  TransformPoint(cam_from_rig, point_in_rig, point_in_cam);
  return Model::Project(intrinsics, point_in_cam, pixel);
}

// Personnaz eq. (5) for one observation: sqrt(w) (x^ - x), autodiffed
// (ceres examples/snavely_reprojection_error.h style).
template <class Model>
struct ReprojectionError {
  ReprojectionError(const double* point_in_target, const double* observed, double sqrt_weight)
      : point_{point_in_target[0], point_in_target[1], point_in_target[2]},
        observed_{observed[0], observed[1]},
        sqrt_weight_(sqrt_weight) {}

  template <typename T>
  bool operator()(const T* intrinsics, const T* cam_from_rig, const T* rig_from_target,
                  T* residual) const {
    const T point[3] = {T(point_[0]), T(point_[1]), T(point_[2])};
    T pixel[2];
    if (!ProjectTargetPoint<Model>(intrinsics, cam_from_rig, rig_from_target, point, pixel))
      return false;
    residual[0] = sqrt_weight_ * (pixel[0] - observed_[0]);
    residual[1] = sqrt_weight_ * (pixel[1] - observed_[1]);
    return true;
  }

  static ceres::CostFunction* Create(const double* point, const double* observed,
                                     double sqrt_weight) {
    return new ceres::AutoDiffCostFunction<ReprojectionError, 2, Model::kNumParams, kPoseSize,
                                           kPoseSize>(
        new ReprojectionError(point, observed, sqrt_weight));
  }

 private:
  double point_[3];
  double observed_[2];
  double sqrt_weight_;
};

// ------------------------------------------------- analytic view residual --

// R(q) of a unit quaternion (w, x, y, z), row major: the same polynomial as
// ceres::UnitQuaternionRotatePoint, R x = x + 2 w (v × x) + 2 v × (v × x).
void RotationFromUnitQuaternion(const double* q, double* R) {
  const double w = q[0], a = q[1], b = q[2], c = q[3];
  R[0] = 1 - 2 * (b * b + c * c), R[1] = 2 * (a * b - w * c), R[2] = 2 * (a * c + w * b);
  R[3] = 2 * (a * b + w * c), R[4] = 1 - 2 * (a * a + c * c), R[5] = 2 * (b * c - w * a);
  R[6] = 2 * (a * c - w * b), R[7] = 2 * (b * c + w * a), R[8] = 1 - 2 * (a * a + b * b);
}

// y = R x + t.
inline void Transform(const double* R, const double* t, const double* x, double* y) {
  for (int r = 0; r < 3; ++r) y[r] = R[3 * r] * x[0] + R[3 * r + 1] * x[1] + R[3 * r + 2] * x[2] + t[r];
}

// D = d (R(q) x) / dq (3x4, row major) for the polynomial above, as a function
// on all of R^4 (Ceres' QuaternionManifold then multiplies by its
// PlusJacobian): with v = (q1, q2, q3),
//   d/dw = 2 v × x,   d/dv = -2 w [x]× + 2 ((v·x) I + v x^T - 2 x v^T).
void RotatedPointQuaternionJacobian(const double* q, const double* x, double* D) {
  const double w = q[0], v[3] = {q[1], q[2], q[3]};
  const double vx = v[0] * x[0] + v[1] * x[1] + v[2] * x[2];
  const double cross[3] = {v[1] * x[2] - v[2] * x[1], v[2] * x[0] - v[0] * x[2],
                           v[0] * x[1] - v[1] * x[0]};
  const double skew_x[3][3] = {{0, -x[2], x[1]}, {x[2], 0, -x[0]}, {-x[1], x[0], 0}};
  for (int r = 0; r < 3; ++r) {
    D[4 * r] = 2 * cross[r];
    for (int s = 0; s < 3; ++s)
      D[4 * r + 1 + s] = -2 * w * skew_x[r][s] +
                         2 * ((r == s ? vx : 0.0) + v[r] * x[s] - 2 * x[r] * v[s]);
  }
}

// One pose block's Jacobian rows for one observation: out (2x7 at row
// stride 7) = [A D, A] with A (2x3) = d residual / d (the pose's output point),
// D (3x4) = d (R(q) x) / dq.
void PoseJacobianRows(const double* A, const double* D, double* out) {
  for (int r = 0; r < 2; ++r) {
    for (int s = 0; s < 4; ++s)
      out[kPoseSize * r + s] =
          A[3 * r] * D[s] + A[3 * r + 1] * D[4 + s] + A[3 * r + 2] * D[8 + s];
    for (int s = 0; s < 3; ++s) out[kPoseSize * r + 4 + s] = A[3 * r + s];
  }
}

// Personnaz eq. (5) for the observations of one view (camera c, position j),
// residuals (2 P,) = sqrt(w_k) (x^_k - x_k), with analytic Jacobians:
//   x_rig = R_j X + t_j,  x_cam = R_c x_rig + t_c,  x^ = Model::Project(K, x_cam),
//   d r / d K       = sqrt(w) d x^ / d K         (ProjectWithJacobians, projection.h)
//   d r / d (q_c, t_c) = A [D(q_c, x_rig), I],     A = sqrt(w) d x^ / d x_cam
//   d r / d (q_j, t_j) = A R_c [D(q_j, X), I].
template <class Model>
class ViewReprojectionCost final : public ceres::CostFunction {
 public:
  static constexpr int kN = Model::kNumParams;

  // points (P, 3) in the target frame, observed (P, 2) px, sqrt_weights (P,);
  // warp_basis (P, 3, kWarpSize) or empty: with it a 4th parameter block, the
  // target's warp k (kWarpSize,), moves each point to X + B k (the target's own
  // shape estimated, e.g. mrcal's two-parameter board deflection).
  ViewReprojectionCost(std::vector<double> points, std::vector<double> observed,
                       std::vector<double> sqrt_weights, std::vector<double> warp_basis = {})
      : points_(std::move(points)), observed_(std::move(observed)),
        sqrt_weights_(std::move(sqrt_weights)), warp_basis_(std::move(warp_basis)) {
    set_num_residuals(2 * static_cast<int>(sqrt_weights_.size()));
    *mutable_parameter_block_sizes() = {kN, kPoseSize, kPoseSize};
    if (warped()) mutable_parameter_block_sizes()->push_back(kWarpSize);
  }

  bool warped() const { return !warp_basis_.empty(); }
  // The block's data (CompressedViewCost forms its own Jacobian rows from them).
  double sqrt_weight(size_t k) const { return sqrt_weights_[k]; }
  const double* observed(size_t k) const { return &observed_[2 * k]; }
  const double* warp_basis(size_t k) const { return &warp_basis_[3 * k * kWarpSize]; }

  bool Evaluate(double const* const* parameters, double* residuals,
                double** jacobians) const override {
    const double* intrinsics = parameters[0];
    const double* cam = parameters[1];
    const double* pos = parameters[2];
    double R_cam[9], R_pos[9];
    RotationFromUnitQuaternion(cam, R_cam);
    RotationFromUnitQuaternion(pos, R_pos);
    const bool any_jacobian = jacobians != nullptr &&
                              (jacobians[0] || jacobians[1] || jacobians[2] ||
                               (warped() && jacobians[3]));
    for (size_t k = 0; k < sqrt_weights_.size(); ++k) {
      double X[3], x_rig[3], x_cam[3];
      WarpedPoint(k, warped() ? parameters[3] : nullptr, X);
      Transform(R_pos, pos + 4, X, x_rig);
      Transform(R_cam, cam + 4, x_rig, x_cam);
      const bool ok = any_jacobian
                          ? PointWithJacobians(k, intrinsics, cam, pos, R_cam, R_pos, X, x_rig,
                                               x_cam, residuals, jacobians)
                          : PointResidual(k, intrinsics, x_cam, residuals);
      if (!ok) return false;  // not imageable: Ceres rejects the step
    }
    return true;
  }

  // X_k + B_k warp (warp nullptr: X_k).
  void WarpedPoint(size_t k, const double* warp, double* X) const {
    for (int r = 0; r < 3; ++r) {
      X[r] = points_[3 * k + r];
      if (warp)
        for (int w = 0; w < kWarpSize; ++w)
          X[r] += warp_basis_[(3 * k + r) * kWarpSize + w] * warp[w];
    }
  }

 private:
  bool PointResidual(size_t k, const double* intrinsics, const double* x_cam,
                     double* residuals) const {
    double pixel[2];
    if (!Model::Project(intrinsics, x_cam, pixel)) return false;
    for (int r = 0; r < 2; ++r)
      residuals[2 * k + r] = sqrt_weights_[k] * (pixel[r] - observed_[2 * k + r]);
    return true;
  }

  bool PointWithJacobians(size_t k, const double* intrinsics, const double* cam,
                          const double* pos, const double* R_cam, const double* R_pos,
                          const double* X, const double* x_rig, const double* x_cam,
                          double* residuals, double** jacobians) const {
    double pixel[2], dpixel_dx[6], dpixel_dK[2 * kN];
    if (!ProjectWithJacobians<Model>(intrinsics, x_cam, pixel, dpixel_dx, dpixel_dK))
      return false;
    const double s = sqrt_weights_[k];
    double A[6];  // sqrt(w) d x^ / d x_cam, 2x3
    for (int i = 0; i < 6; ++i) A[i] = s * dpixel_dx[i];
    for (int r = 0; r < 2; ++r) residuals[2 * k + r] = s * (pixel[r] - observed_[2 * k + r]);
    if (jacobians[0]) {
      double* rows = jacobians[0] + 2 * k * kN;
      for (int i = 0; i < 2 * kN; ++i) rows[i] = s * dpixel_dK[i];
    }
    double D[12];
    if (jacobians[1]) {
      RotatedPointQuaternionJacobian(cam, x_rig, D);
      PoseJacobianRows(A, D, jacobians[1] + 2 * k * kPoseSize);
    }
    const bool warp_jacobian = warped() && jacobians[3];
    if (!jacobians[2] && !warp_jacobian) return true;
    double AR[6];  // A R_cam
    for (int r = 0; r < 2; ++r)
      for (int i = 0; i < 3; ++i)
        AR[3 * r + i] = A[3 * r] * R_cam[i] + A[3 * r + 1] * R_cam[3 + i] +
                        A[3 * r + 2] * R_cam[6 + i];
    if (jacobians[2]) {
      RotatedPointQuaternionJacobian(pos, X, D);
      PoseJacobianRows(AR, D, jacobians[2] + 2 * k * kPoseSize);
    }
    if (warp_jacobian) {  // d r / d warp = A R_cam R_pos B_k (2 x kWarpSize)
      double ARR[6];
      for (int r = 0; r < 2; ++r)
        for (int i = 0; i < 3; ++i)
          ARR[3 * r + i] = AR[3 * r] * R_pos[i] + AR[3 * r + 1] * R_pos[3 + i] +
                           AR[3 * r + 2] * R_pos[6 + i];
      const double* B = &warp_basis_[3 * k * kWarpSize];
      for (int r = 0; r < 2; ++r)
        for (int w = 0; w < kWarpSize; ++w)
          jacobians[3][(2 * k + r) * kWarpSize + w] =
              ARR[3 * r] * B[w] + ARR[3 * r + 1] * B[kWarpSize + w] +
              ARR[3 * r + 2] * B[2 * kWarpSize + w];
    }
    return true;
  }

  std::vector<double> points_, observed_, sqrt_weights_, warp_basis_;
};

// The observations of one residual block, in the view cost's layout
// (warp_basis empty unless the target's warp is estimated).
struct BlockData {
  std::vector<double> points, observed, sqrt_weights, warp_basis;
  bool compress = true;  // CompressedViewCost where it shortens the block
};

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
// One view cannot tell the camera's pose from the target's: only x_cam =
// R_c (R_j X + t_j) + t_c enters.  In the tangent spaces (d, dt) of Ceres'
// QuaternionManifold x ProductManifold (q <- [cos|d|, sin|d| d/|d|] q, a left
// rotation by 2d), with z = R_j X and A~ = d r / d x_rig = A R_c:
//   d r / d (d_j, t_j) = A~ [-2 [z]x, I]                    =: J_j
//   d r / d (d_c, t_c) = A [-2 [R_c x_rig]x, I] = J_j T,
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
  using RowMajorMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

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
    const int rows = view_->num_residuals(), columns = Columns();
    const bool warped = view_->warped();
    Scratch& scratch = ThreadScratch();
    const Wanted wanted{jacobians && jacobians[0], jacobians && (jacobians[1] || jacobians[2]),
                        warped && jacobians && jacobians[3]};
    if (!wanted.intrinsics && !wanted.pose && !wanted.warp) {
      scratch.r.resize(rows);
      if (!view_->Evaluate(parameters, scratch.r.data(), nullptr)) return false;
      std::fill(residuals, residuals + columns, 0.0);
      residuals[columns] = Eigen::Map<const Eigen::VectorXd>(scratch.r.data(), rows).norm();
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
  bool FillRows(double const* const* parameters, const Wanted& wanted, const Layout& layout,
                Eigen::Map<ColMajorMatrix>& A) const {
    const double* intrinsics = parameters[0];
    const double* cam = parameters[1];
    const double* pos = parameters[2];
    double R_cam[9], R_pos[9];
    RotationFromUnitQuaternion(cam, R_cam);
    RotationFromUnitQuaternion(pos, R_pos);
    const double* warp = view_->warped() ? parameters[3] : nullptr;
    const size_t count = static_cast<size_t>(view_->num_residuals() / 2);
    for (size_t k = 0; k < count; ++k) {
      double X[3], z[3], x_rig[3], x_cam[3];
      view_->WarpedPoint(k, warp, X);
      const double zero[3] = {0.0, 0.0, 0.0};
      Transform(R_pos, zero, X, z);
      for (int i = 0; i < 3; ++i) x_rig[i] = z[i] + pos[4 + i];
      Transform(R_cam, cam + 4, x_rig, x_cam);
      double pixel[2], dpixel_dx[6], dpixel_dK[2 * kN];
      if (!ProjectWithJacobians<Model>(intrinsics, x_cam, pixel, dpixel_dx, dpixel_dK))
        return false;
      const double s = view_->sqrt_weight(k);
      const double* observed = view_->observed(k);
      for (int r = 0; r < 2; ++r) {
        const int row = static_cast<int>(2 * k) + r;
        A(row, layout.cols) = s * (pixel[r] - observed[r]);
        if (wanted.intrinsics)
          for (int i = 0; i < kN; ++i) A(row, i) = s * dpixel_dK[kN * r + i];
        if (!wanted.pose && !wanted.warp) continue;
        double a[3];  // row r of A~ = sqrt(w) d pixel / d x_cam R_c
        for (int i = 0; i < 3; ++i)
          a[i] = s * (dpixel_dx[3 * r] * R_cam[i] + dpixel_dx[3 * r + 1] * R_cam[3 + i] +
                      dpixel_dx[3 * r + 2] * R_cam[6 + i]);
        if (wanted.pose) {  // a^T (-2 [z]x) = 2 (z x a), then a
          A(row, layout.pose) = 2 * (z[1] * a[2] - z[2] * a[1]);
          A(row, layout.pose + 1) = 2 * (z[2] * a[0] - z[0] * a[2]);
          A(row, layout.pose + 2) = 2 * (z[0] * a[1] - z[1] * a[0]);
          for (int i = 0; i < 3; ++i) A(row, layout.pose + 3 + i) = a[i];
        }
        if (wanted.warp) {  // a^T R_j B_k
          const double* B = view_->warp_basis(k);
          for (int w = 0; w < kWarpSize; ++w) {
            double sum = 0.0;
            for (int i = 0; i < 3; ++i)
              sum += a[i] * (R_pos[3 * i] * B[w] + R_pos[3 * i + 1] * B[kWarpSize + w] +
                             R_pos[3 * i + 2] * B[2 * kWarpSize + w]);
            A(row, layout.warp + w) = sum;
          }
        }
      }
    }
    return true;
  }

  // The residuals and ambient Jacobians from R (A's upper triangle); rows past
  // cols + 1 are zero.
  void WriteCompressed(double const* const* parameters, double** jacobians, const Wanted& wanted,
                       const Layout& layout, const Eigen::Map<ColMajorMatrix>& A,
                       double* residuals) const {
    const double* cam = parameters[1];
    const double* pos = parameters[2];
    double R_cam[9], P_cam[12], P_pos[12];
    RotationFromUnitQuaternion(cam, R_cam);
    if (jacobians[1]) ceres::QuaternionManifold().PlusJacobian(cam, P_cam);
    if (jacobians[2]) ceres::QuaternionManifold().PlusJacobian(pos, P_pos);
    auto R = [&](int i, int c) { return i <= layout.cols && c >= i ? A(i, c) : 0.0; };
    for (int i = 0; i <= Columns(); ++i) {
      residuals[i] = R(i, layout.cols);
      if (wanted.intrinsics)
        for (int k = 0; k < kN; ++k) jacobians[0][i * kN + k] = R(i, k);
      if (wanted.warp)
        for (int w = 0; w < kWarpSize; ++w)
          jacobians[3][i * kWarpSize + w] = R(i, layout.warp + w);
      if (!wanted.pose) continue;
      double g_pos[kPoseTangent];
      for (int k = 0; k < kPoseTangent; ++k) g_pos[k] = R(i, layout.pose + k);
      if (jacobians[2]) AmbientPoseRow(g_pos, pos, P_pos, jacobians[2] + i * kPoseSize);
      if (jacobians[1]) {
        // g_cam = g_pos T: ((g_d + 2 t_j x g_t) R_c^T, g_t R_c^T)
        const double* g_t = g_pos + 3;
        const double* t_j = pos + 4;
        const double v[3] = {g_pos[0] + 2 * (t_j[1] * g_t[2] - t_j[2] * g_t[1]),
                             g_pos[1] + 2 * (t_j[2] * g_t[0] - t_j[0] * g_t[2]),
                             g_pos[2] + 2 * (t_j[0] * g_t[1] - t_j[1] * g_t[0])};
        double g_cam[kPoseTangent];
        for (int r = 0; r < 3; ++r) {
          g_cam[r] = R_cam[3 * r] * v[0] + R_cam[3 * r + 1] * v[1] + R_cam[3 * r + 2] * v[2];
          g_cam[3 + r] =
              R_cam[3 * r] * g_t[0] + R_cam[3 * r + 1] * g_t[1] + R_cam[3 * r + 2] * g_t[2];
        }
        AmbientPoseRow(g_cam, cam, P_cam, jacobians[1] + i * kPoseSize);
      }
    }
  }

  // A tangent row g (d, dt) as an ambient (q, t) row whose product with the
  // PlusJacobian blockdiag(P_q, I3) is g: (g_d P_q^T / |q|^2, g_t).
  static void AmbientPoseRow(const double* g, const double* q, const double* P_q, double* out) {
    const double norm2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    for (int a = 0; a < 4; ++a)
      out[a] = (g[0] * P_q[3 * a] + g[1] * P_q[3 * a + 1] + g[2] * P_q[3 * a + 2]) / norm2;
    for (int i = 0; i < 3; ++i) out[4 + i] = g[3 + i];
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

template <class Model>
ceres::CostFunction* MakeViewCost(BlockData data) {
  auto view = std::make_unique<ViewReprojectionCost<Model>>(
      std::move(data.points), std::move(data.observed), std::move(data.sqrt_weights),
      std::move(data.warp_basis));
  // Compress only where it shortens the block.
  if (!data.compress) return view.release();
  const int view_rows = view->num_residuals();
  auto compressed = std::make_unique<CompressedViewCost<Model>>(std::move(view));
  if (compressed->num_residuals() < view_rows) return compressed.release();
  return compressed->ReleaseView().release();
}

template <class Model>
ceres::CostFunction* MakeAutoDiffCost(BlockData data) {  // one observation; the reference
  return ReprojectionError<Model>::Create(data.points.data(), data.observed.data(),
                                          data.sqrt_weights[0]);
}

// What the solver needs of a model, one row per registered model.
struct ModelOps {
  std::string name;
  int num_params;
  ceres::CostFunction* (*make_view_cost)(BlockData data);
  ceres::CostFunction* (*make_autodiff_cost)(BlockData data);
  bool (*project)(const double* intrinsics, const double* cam_from_rig,
                  const double* rig_from_target, const double* point, double* pixel);
};

const std::vector<ModelOps>& ModelTable() {
  static const auto* table = [] {
    auto* t = new std::vector<ModelOps>();
    ForEachModel([t](auto model) {
      using Model = decltype(model);
      t->push_back({Model::kName, Model::kNumParams, &MakeViewCost<Model>,
                    &MakeAutoDiffCost<Model>, &ProjectTargetPoint<Model, double>});
    });
    return t;
  }();
  return *table;
}

const ModelOps& FindModel(const std::string& name) {
  for (const auto& ops : ModelTable())
    if (ops.name == name) return ops;
  throw std::invalid_argument("unknown camera model '" + name + "'");
}

// ---------------------------------------------------------------- inputs --

// Options, already validated in Python (calib/bundle.py BundleOptions).
struct SolveOptions {
  bool vary_intrinsics = true;
  bool vary_extrinsics = true;
  bool vary_motion = true;
  int reference_camera = 0;  // its cam_from_rig is held fixed; -1: none
  std::vector<std::vector<int>> fixed_intrinsics;  // per camera: indices held fixed
  std::string loss = "none";                       // none | huber | cauchy
  double loss_scale = 1.0;                         // px (of the weighted residual)
  int max_iterations = 100;
  double function_tolerance = 1e-10;
  double gradient_tolerance = 1e-12;
  double parameter_tolerance = 1e-10;
  double outlier_threshold = std::numeric_limits<double>::infinity();  // px
  int max_outlier_rounds = 10;
  std::string linear_solver = "auto";  // or a Ceres name, e.g. "DENSE_SCHUR"
  bool compute_covariance = false;
  int num_threads = 1;
  bool group_views = true;  // one residual block per view (without a robust loss)
  bool compress_views = true;  // a view block as the R of its QR (CompressedViewCost)
  double initial_trust_region_radius = 1e6;
};

struct Observations {
  std::vector<int64_t> camera, position, point;
  std::vector<double> pixels;   // (K, 2)
  std::vector<double> weights;  // (K,)
  size_t size() const { return camera.size(); }
};

// All parameter blocks, preallocated: their addresses are Ceres' block ids.
struct Parameters {
  std::vector<const ModelOps*> models;
  std::vector<std::vector<double>> intrinsics;
  std::vector<PoseBlock> cam_from_rig;
  std::vector<PoseBlock> rig_from_target;
  std::vector<double> points;  // (P, 3)
  // The target's warp (kWarpSize,) and its basis (P, 3, kWarpSize): point i is
  // X_i + B_i warp.  warp_basis empty: the target is rigid as given.
  std::vector<double> warp, warp_basis;
  bool warped() const { return !warp_basis.empty(); }
};

PoseBlock PoseFromMatrix(const double* R, const double* t) {
  PoseBlock pose;
  ceres::RotationMatrixToQuaternion(ceres::RowMajorAdapter3x3(R), pose.data());
  const double norm = std::sqrt(pose[0] * pose[0] + pose[1] * pose[1] + pose[2] * pose[2] +
                                pose[3] * pose[3]);
  for (int i = 0; i < 4; ++i) pose[i] /= norm;
  for (int i = 0; i < 3; ++i) pose[4 + i] = t[i];
  return pose;
}

std::vector<PoseBlock> PosesFromArrays(const Array& R, const Array& t) {
  std::vector<PoseBlock> poses(static_cast<size_t>(t.shape(0)));
  for (size_t i = 0; i < poses.size(); ++i) poses[i] = PoseFromMatrix(R.data() + 9 * i, t.data() + 3 * i);
  return poses;
}

// ---------------------------------------------------------------- output --

struct CovarianceBlock {  // one free block's rows in the camera covariance matrix
  std::string kind;       // "intrinsics" | "cam_from_rig" | "target_warp" (camera -1)
  int camera;
  std::vector<int> parameters;  // intrinsics: free parameter indices; pose: 0..5 tangent
};

struct SolveOutput {
  std::vector<std::vector<double>> intrinsics;
  std::vector<PoseBlock> cam_from_rig, rig_from_target;
  std::vector<double> warp;        // (kWarpSize,) or empty
  std::vector<double> residuals;   // (K, 2) unweighted x^ - x, px
  std::vector<int> outlier_round;  // (K,) -1 inlier, else the round that rejected it
  int iterations = 0;
  int rounds = 0;
  std::string termination, message, linear_solver, report;
  double initial_cost = 0.0, final_cost = 0.0;
  std::string covariance_status = "not requested";
  std::vector<CovarianceBlock> covariance_blocks;
  std::vector<double> camera_covariance;  // (F, F) tangent, unscaled (J^T W J)^-1
  std::vector<double> motion_covariance;  // (M, 6, 6), NaN where not free
};

// ---------------------------------------------------------------- solver --

// The observations (indices k) of one residual block and its Ceres id
// (nullptr once every observation was rejected).
struct ResidualGroup {
  int64_t camera, position;
  std::vector<size_t> observations;
  ceres::ResidualBlockId id;
};

class BundleAdjuster {
 public:
  BundleAdjuster(Parameters params, Observations obs, SolveOptions options)
      : p_(std::move(params)), obs_(std::move(obs)), options_(std::move(options)),
        problem_(ProblemOptions()) {}

  SolveOutput Run() {
    SolveOutput out;
    out.outlier_round.assign(obs_.size(), -1);
    AddResiduals();
    ConfigureBlocks();
    ceres::Solver::Options solver_options = MakeSolverOptions();
    for (int round = 0;; ++round) {
      ceres::Solver::Summary summary;
      ceres::Solve(solver_options, &problem_, &summary);
      // summary.iterations holds iteration 0 (the start) too; empty when
      // nothing is free.
      out.iterations += std::max(0, static_cast<int>(summary.iterations.size()) - 1);
      out.rounds = round + 1;
      if (round == 0) out.initial_cost = summary.initial_cost;
      out.final_cost = summary.final_cost;
      out.termination = ceres::TerminationTypeToString(summary.termination_type);
      out.message = summary.message;
      out.linear_solver = ceres::LinearSolverTypeToString(summary.linear_solver_type_used);
      out.report = summary.FullReport();
      if (summary.termination_type == ceres::FAILURE || round >= options_.max_outlier_rounds ||
          RejectOutliers(round, &out.outlier_round) == 0)
        break;
    }
    if (options_.compute_covariance) ComputeCovariance(&out);
    ComputeResiduals(&out.residuals);
    out.intrinsics = p_.intrinsics;
    out.cam_from_rig = p_.cam_from_rig;
    out.rig_from_target = p_.rig_from_target;
    out.warp = p_.warp;
    return out;
  }

 private:
  static ceres::Problem::Options ProblemOptions() {
    ceres::Problem::Options o;
    o.enable_fast_removal = true;  // outlier rounds remove residual blocks
    return o;
  }

  ceres::LossFunction* MakeLoss() const {
    // Ceres' losses act on s = ||r||^2; a = the scale in px.
    if (options_.loss == "huber") return new ceres::HuberLoss(options_.loss_scale);
    if (options_.loss == "cauchy") return new ceres::CauchyLoss(options_.loss_scale);
    return nullptr;
  }

  // The observations of each residual block: per view (camera, position) in
  // order of first appearance, or one per observation (with a robust loss,
  // which must act per point, or when asked).
  void GroupObservations() {
    const bool per_view = options_.group_views && options_.loss == "none";
    std::vector<std::vector<int64_t>> slot(p_.intrinsics.size(),
                                           std::vector<int64_t>(p_.rig_from_target.size(), -1));
    for (size_t k = 0; k < obs_.size(); ++k) {
      int64_t& g = slot[obs_.camera[k]][obs_.position[k]];
      if (!per_view || g < 0) {
        g = static_cast<int64_t>(groups_.size());
        groups_.push_back({obs_.camera[k], obs_.position[k], {}, nullptr});
      }
      groups_[g].observations.push_back(k);
    }
  }

  void AddResiduals() {
    // One loss shared by all residuals; the problem reference-counts and
    // deletes it once its last block is gone.
    loss_ = MakeLoss();
    rejected_.assign(obs_.size(), false);
    GroupObservations();
    for (auto& group : groups_) group.id = AddGroup(group);
  }

  // Adds the group's not-rejected observations as one residual block;
  // nullptr when none is left.
  ceres::ResidualBlockId AddGroup(const ResidualGroup& group) {
    BlockData data;
    for (size_t k : group.observations) {
      if (rejected_[k]) continue;
      const double* X = &p_.points[3 * obs_.point[k]];
      data.points.insert(data.points.end(), X, X + 3);
      if (p_.warped()) {
        const double* B = &p_.warp_basis[3 * kWarpSize * obs_.point[k]];
        data.warp_basis.insert(data.warp_basis.end(), B, B + 3 * kWarpSize);
      }
      data.observed.insert(data.observed.end(), &obs_.pixels[2 * k], &obs_.pixels[2 * k + 2]);
      data.sqrt_weights.push_back(std::sqrt(obs_.weights[k]));
    }
    if (data.sqrt_weights.empty()) return nullptr;
    data.compress = options_.compress_views;
    const auto c = group.camera;
    std::vector<double*> blocks = {p_.intrinsics[c].data(), p_.cam_from_rig[c].data(),
                                   p_.rig_from_target[group.position].data()};
    if (p_.warped()) blocks.push_back(p_.warp.data());
    return problem_.AddResidualBlock(p_.models[c]->make_view_cost(std::move(data)), loss_,
                                     blocks);
  }

  bool IntrinsicsFree(size_t c) const {
    return options_.vary_intrinsics &&
           options_.fixed_intrinsics[c].size() < p_.intrinsics[c].size();
  }
  bool ExtrinsicsFree(size_t c) const {
    return options_.vary_extrinsics && static_cast<int>(c) != options_.reference_camera;
  }

  // Manifolds and constness (the LM / SLM block choices of Personnaz §4.1).
  void ConfigureBlocks() {
    for (size_t c = 0; c < p_.intrinsics.size(); ++c) {
      double* intrinsics = p_.intrinsics[c].data();
      if (problem_.HasParameterBlock(intrinsics)) {
        const auto& fixed = options_.fixed_intrinsics[c];
        if (!IntrinsicsFree(c))
          problem_.SetParameterBlockConstant(intrinsics);
        else if (!fixed.empty())
          problem_.SetManifold(intrinsics, new ceres::SubsetManifold(
                                               static_cast<int>(p_.intrinsics[c].size()), fixed));
      }
      double* pose = p_.cam_from_rig[c].data();
      if (problem_.HasParameterBlock(pose)) {
        problem_.SetManifold(pose, new PoseManifold());
        if (!ExtrinsicsFree(c)) problem_.SetParameterBlockConstant(pose);
      }
    }
    for (auto& position : p_.rig_from_target) {
      if (!problem_.HasParameterBlock(position.data())) continue;
      problem_.SetManifold(position.data(), new PoseManifold());
      if (!options_.vary_motion) problem_.SetParameterBlockConstant(position.data());
    }
  }

  int FreeCameraTangentSize() const {
    int size = 0;
    for (size_t c = 0; c < p_.intrinsics.size(); ++c) {
      if (IntrinsicsFree(c))
        size += static_cast<int>(p_.intrinsics[c].size() - options_.fixed_intrinsics[c].size());
      if (ExtrinsicsFree(c)) size += kPoseTangent;
    }
    return size + (p_.warped() ? kWarpSize : 0);
  }

  // Linear solver by problem size: with free motion, the positions are
  // eliminated first (Personnaz eq. 13's block structure, Schur complement on
  // the camera blocks); a dense Schur complement up to a few hundred camera
  // parameters, sparse beyond, iterative for very large rigs.
  ceres::LinearSolverType ChooseLinearSolver() const {
    const int camera_size = FreeCameraTangentSize();
    const bool sparse = ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::SUITE_SPARSE) ||
                        ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::EIGEN_SPARSE);
    if (options_.vary_motion && camera_size > 0) {
      if (camera_size <= 500 || !sparse) return ceres::DENSE_SCHUR;
      return camera_size <= 20000 ? ceres::SPARSE_SCHUR : ceres::ITERATIVE_SCHUR;
    }
    if (options_.vary_motion) return sparse ? ceres::SPARSE_NORMAL_CHOLESKY : ceres::DENSE_QR;
    // Motion fixed ("LM"): few, dense camera columns over many rows.
    return camera_size <= 500 || !sparse ? ceres::DENSE_NORMAL_CHOLESKY
                                         : ceres::SPARSE_NORMAL_CHOLESKY;
  }

  ceres::Solver::Options MakeSolverOptions() {
    ceres::Solver::Options o;
    o.max_num_iterations = options_.max_iterations;
    o.function_tolerance = options_.function_tolerance;
    o.gradient_tolerance = options_.gradient_tolerance;
    o.parameter_tolerance = options_.parameter_tolerance;
    o.num_threads = options_.num_threads;
    o.initial_trust_region_radius = options_.initial_trust_region_radius;
    o.logging_type = ceres::SILENT;
    o.minimizer_progress_to_stdout = false;
    if (options_.linear_solver == "auto")
      o.linear_solver_type = ChooseLinearSolver();
    else  // the name was checked by Solve() before the GIL was released
      ceres::StringToLinearSolverType(options_.linear_solver, &o.linear_solver_type);
    if (o.linear_solver_type == ceres::ITERATIVE_SCHUR) o.preconditioner_type = ceres::SCHUR_JACOBI;
    if (IsSchurType(o.linear_solver_type)) o.linear_solver_ordering = PositionsFirstOrdering();
    return o;
  }

  // Group 0 (eliminated first): the positions; group 1: the cameras.  Every
  // block of the problem, constant or not, must be in the ordering.
  std::shared_ptr<ceres::ParameterBlockOrdering> PositionsFirstOrdering() {
    auto ordering = std::make_shared<ceres::ParameterBlockOrdering>();
    for (auto& position : p_.rig_from_target)
      if (problem_.HasParameterBlock(position.data()))
        ordering->AddElementToGroup(position.data(), 0);
    for (size_t c = 0; c < p_.intrinsics.size(); ++c) {
      if (problem_.HasParameterBlock(p_.intrinsics[c].data()))
        ordering->AddElementToGroup(p_.intrinsics[c].data(), 1);
      if (problem_.HasParameterBlock(p_.cam_from_rig[c].data()))
        ordering->AddElementToGroup(p_.cam_from_rig[c].data(), 1);
    }
    if (p_.warped() && problem_.HasParameterBlock(p_.warp.data()))
      ordering->AddElementToGroup(p_.warp.data(), 1);  // shared by every view, like a camera
    return ordering;
  }

  double PixelError(size_t k, double* residual) const {
    const auto c = obs_.camera[k], j = obs_.position[k], i = obs_.point[k];
    double pixel[2], X[3];  // the target point as currently estimated (warped)
    for (int r = 0; r < 3; ++r) {
      X[r] = p_.points[3 * i + r];
      for (int w = 0; p_.warped() && w < kWarpSize; ++w)
        X[r] += p_.warp_basis[(3 * i + r) * kWarpSize + w] * p_.warp[w];
    }
    if (!p_.models[c]->project(p_.intrinsics[c].data(), p_.cam_from_rig[c].data(),
                               p_.rig_from_target[j].data(), X, pixel))
      pixel[0] = pixel[1] = std::numeric_limits<double>::quiet_NaN();
    residual[0] = pixel[0] - obs_.pixels[2 * k];
    residual[1] = pixel[1] - obs_.pixels[2 * k + 1];
    return std::hypot(residual[0], residual[1]);
  }

  void ComputeResiduals(std::vector<double>* residuals) const {
    residuals->resize(2 * obs_.size());
    for (size_t k = 0; k < obs_.size(); ++k) PixelError(k, residuals->data() + 2 * k);
  }

  // Removes the observations whose pixel error exceeds the threshold (NaN,
  // i.e. no longer imageable, counts as exceeding): a group that lost some is
  // rebuilt from the rest (the new block is added before the old is removed,
  // so that the shared loss's reference count never drops to zero while in
  // use).  Returns how many were removed.
  int RejectOutliers(int round, std::vector<int>* outlier_round) {
    if (!std::isfinite(options_.outlier_threshold)) return 0;
    int rejected = 0;
    for (auto& group : groups_) {
      bool changed = false;
      for (size_t k : group.observations) {
        if (rejected_[k]) continue;
        double residual[2];
        if (PixelError(k, residual) <= options_.outlier_threshold) continue;
        rejected_[k] = true;
        (*outlier_round)[k] = round;
        changed = true;
        ++rejected;
      }
      if (!changed) continue;
      ceres::ResidualBlockId old_id = group.id;
      group.id = AddGroup(group);
      problem_.RemoveResidualBlock(old_id);
    }
    return rejected;
  }

  // A free block whose observations were all rejected has zero Jacobian
  // columns; it is held constant for the covariance (its std stays NaN) so
  // that the others can still be computed.
  bool StillObserved(double* block) {
    if (!problem_.HasParameterBlock(block)) return false;
    std::vector<ceres::ResidualBlockId> residuals;
    problem_.GetResidualBlocksForParameterBlock(block, &residuals);
    if (!residuals.empty()) return true;
    problem_.SetParameterBlockConstant(block);
    return false;
  }

  // (J^T W J)^-1 of the free blocks in the tangent space (Ceres SPARSE_QR,
  // which detects rank deficiency and then returns false instead of a matrix).
  void ComputeCovariance(SolveOutput* out) {
    std::vector<const double*> camera_blocks;
    for (size_t c = 0; c < p_.intrinsics.size(); ++c) {
      if (IntrinsicsFree(c) && StillObserved(p_.intrinsics[c].data())) {
        camera_blocks.push_back(p_.intrinsics[c].data());
        out->covariance_blocks.push_back({"intrinsics", static_cast<int>(c), FreeIndices(c)});
      }
      if (ExtrinsicsFree(c) && StillObserved(p_.cam_from_rig[c].data())) {
        camera_blocks.push_back(p_.cam_from_rig[c].data());
        out->covariance_blocks.push_back({"cam_from_rig", static_cast<int>(c), {0, 1, 2, 3, 4, 5}});
      }
    }
    if (p_.warped() && StillObserved(p_.warp.data())) {
      camera_blocks.push_back(p_.warp.data());
      out->covariance_blocks.push_back({"target_warp", -1, {0, 1}});
    }
    std::vector<const double*> motion_blocks;
    if (options_.vary_motion)
      for (auto& position : p_.rig_from_target)
        if (StillObserved(position.data())) motion_blocks.push_back(position.data());

    std::vector<std::pair<const double*, const double*>> pairs;
    for (size_t a = 0; a < camera_blocks.size(); ++a)
      for (size_t b = a; b < camera_blocks.size(); ++b)
        pairs.emplace_back(camera_blocks[a], camera_blocks[b]);
    for (const double* block : motion_blocks) pairs.emplace_back(block, block);

    ceres::Covariance::Options covariance_options;
    covariance_options.num_threads = options_.num_threads;
    ceres::Covariance covariance(covariance_options);
    if (pairs.empty()) {
      out->covariance_status = "no free parameter is observed";
      return;
    }
    if (!covariance.Compute(pairs, &problem_)) {
      out->covariance_status =
          "failed: the Jacobian is rank deficient (some free parameters are not determined "
          "by the observations)";
      out->covariance_blocks.clear();
      return;
    }
    out->covariance_status = "ok";
    ExtractCameraCovariance(covariance, camera_blocks, out);
    ExtractMotionCovariance(covariance, motion_blocks, out);
  }

  std::vector<int> FreeIndices(size_t c) const {
    std::vector<int> free;
    const auto& fixed = options_.fixed_intrinsics[c];
    for (int i = 0; i < static_cast<int>(p_.intrinsics[c].size()); ++i)
      if (std::find(fixed.begin(), fixed.end(), i) == fixed.end()) free.push_back(i);
    return free;
  }

  // Pose tangent (d, dt) -> (w = 2 d, dt): the Jacobian diag(2,2,2,1,1,1).
  static std::vector<double> TangentScale(const CovarianceBlock& block) {
    std::vector<double> scale(block.parameters.size(), 1.0);
    if (block.kind == "cam_from_rig") std::fill(scale.begin(), scale.begin() + 3, 2.0);
    return scale;
  }

  void ExtractCameraCovariance(const ceres::Covariance& covariance,
                               const std::vector<const double*>& blocks, SolveOutput* out) {
    std::vector<int> offsets{0};
    for (const auto& block : out->covariance_blocks)
      offsets.push_back(offsets.back() + static_cast<int>(block.parameters.size()));
    const int size = offsets.back();
    out->camera_covariance.assign(static_cast<size_t>(size) * size, 0.0);
    for (size_t a = 0; a < blocks.size(); ++a) {
      const auto scale_a = TangentScale(out->covariance_blocks[a]);
      for (size_t b = a; b < blocks.size(); ++b) {
        const auto scale_b = TangentScale(out->covariance_blocks[b]);
        const int rows = static_cast<int>(scale_a.size()), cols = static_cast<int>(scale_b.size());
        std::vector<double> buffer(static_cast<size_t>(rows) * cols);
        covariance.GetCovarianceBlockInTangentSpace(blocks[a], blocks[b], buffer.data());
        for (int r = 0; r < rows; ++r)
          for (int s = 0; s < cols; ++s) {
            const double value = buffer[r * cols + s] * scale_a[r] * scale_b[s];
            out->camera_covariance[(offsets[a] + r) * size + offsets[b] + s] = value;
            out->camera_covariance[(offsets[b] + s) * size + offsets[a] + r] = value;
          }
      }
    }
  }

  void ExtractMotionCovariance(const ceres::Covariance& covariance,
                               const std::vector<const double*>& motion_blocks,
                               SolveOutput* out) {
    const size_t count = p_.rig_from_target.size();
    constexpr int kBlock = kPoseTangent * kPoseTangent;
    out->motion_covariance.assign(count * kBlock, std::numeric_limits<double>::quiet_NaN());
    if (!options_.vary_motion) return;
    const double scale[kPoseTangent] = {2, 2, 2, 1, 1, 1};
    for (size_t j = 0; j < count; ++j) {
      const double* block = p_.rig_from_target[j].data();
      if (std::find(motion_blocks.begin(), motion_blocks.end(), block) == motion_blocks.end())
        continue;
      double buffer[kBlock];
      covariance.GetCovarianceBlockInTangentSpace(block, block, buffer);
      for (int r = 0; r < kPoseTangent; ++r)
        for (int s = 0; s < kPoseTangent; ++s)
          out->motion_covariance[j * kBlock + r * kPoseTangent + s] =
              buffer[r * kPoseTangent + s] * scale[r] * scale[s];
    }
  }

  Parameters p_;
  Observations obs_;
  SolveOptions options_;
  ceres::Problem problem_;
  std::vector<ResidualGroup> groups_;
  std::vector<bool> rejected_;             // (K,) removed by the outlier loop
  ceres::LossFunction* loss_ = nullptr;    // owned by problem_
};

// ------------------------------------------------------------- bindings --

template <typename T>
std::vector<T> ToVector(const py::array_t<T, py::array::c_style | py::array::forcecast>& a) {
  return std::vector<T>(a.data(), a.data() + a.size());
}

Array PosesRotations(const std::vector<PoseBlock>& poses) {
  Array R({static_cast<py::ssize_t>(poses.size()), py::ssize_t{3}, py::ssize_t{3}});
  for (size_t i = 0; i < poses.size(); ++i)
    ceres::QuaternionToRotation(poses[i].data(), R.mutable_data() + 9 * i);  // row major
  return R;
}

Array PosesTranslations(const std::vector<PoseBlock>& poses) {
  Array t({static_cast<py::ssize_t>(poses.size()), py::ssize_t{3}});
  for (size_t i = 0; i < poses.size(); ++i)
    std::copy(poses[i].begin() + 4, poses[i].end(), t.mutable_data() + 3 * i);
  return t;
}

Array ToArray(const std::vector<double>& values, std::vector<py::ssize_t> shape) {
  Array a(shape);
  std::copy(values.begin(), values.end(), a.mutable_data());
  return a;
}

py::dict OutputToPython(const SolveOutput& out, py::ssize_t num_obs, py::ssize_t num_positions) {
  py::dict d;  // private to calib/bundle.py, which builds the typed BundleResult
  py::list intrinsics;
  for (const auto& v : out.intrinsics) intrinsics.append(ToArray(v, {static_cast<py::ssize_t>(v.size())}));
  d["intrinsics"] = intrinsics;
  d["cam_from_rig_R"] = PosesRotations(out.cam_from_rig);
  d["cam_from_rig_t"] = PosesTranslations(out.cam_from_rig);
  d["rig_from_target_R"] = PosesRotations(out.rig_from_target);
  d["rig_from_target_t"] = PosesTranslations(out.rig_from_target);
  d["target_warp"] = ToArray(out.warp, {static_cast<py::ssize_t>(out.warp.size())});
  d["residuals"] = ToArray(out.residuals, {num_obs, 2});
  d["outlier_round"] = py::array_t<int>(static_cast<py::ssize_t>(out.outlier_round.size()),
                                        out.outlier_round.data());
  d["iterations"] = out.iterations;
  d["rounds"] = out.rounds;
  d["termination"] = out.termination;
  d["message"] = out.message;
  d["linear_solver"] = out.linear_solver;
  d["report"] = out.report;
  d["initial_cost"] = out.initial_cost;
  d["final_cost"] = out.final_cost;
  d["covariance_status"] = out.covariance_status;
  py::list blocks;
  for (const auto& b : out.covariance_blocks) blocks.append(py::make_tuple(b.kind, b.camera, b.parameters));
  d["covariance_blocks"] = blocks;
  const auto size = static_cast<py::ssize_t>(std::lround(std::sqrt(out.camera_covariance.size())));
  d["camera_covariance"] = ToArray(out.camera_covariance, {size, size});
  d["motion_covariance"] = out.motion_covariance.empty()
                               ? py::object(py::none())
                               : py::object(ToArray(out.motion_covariance, {num_positions, 6, 6}));
  return d;
}

py::dict Solve(const std::vector<std::string>& models, const std::vector<Array>& intrinsics,
               const Array& cam_R, const Array& cam_t, const Array& pos_R, const Array& pos_t,
               const Array& points, const IndexArray& obs_camera, const IndexArray& obs_position,
               const IndexArray& obs_point, const Array& pixels, const Array& weights,
               const Array& warp, const Array& warp_basis, const SolveOptions& options) {
  Parameters params;
  for (size_t c = 0; c < models.size(); ++c) {
    params.models.push_back(&FindModel(models[c]));
    params.intrinsics.push_back(ToVector(intrinsics[c]));
    if (static_cast<int>(params.intrinsics.back().size()) != params.models.back()->num_params)
      throw std::invalid_argument("intrinsics[" + std::to_string(c) + "] has the wrong length");
  }
  params.cam_from_rig = PosesFromArrays(cam_R, cam_t);
  params.rig_from_target = PosesFromArrays(pos_R, pos_t);
  params.points = ToVector(points);
  if (warp_basis.size() > 0) {  // shapes checked in Python: (kWarpSize,), (P, 3, kWarpSize)
    if (warp.size() != kWarpSize || warp_basis.size() != points.size() * kWarpSize)
      throw std::invalid_argument("target warp: inconsistent sizes");
    params.warp = ToVector(warp);
    params.warp_basis = ToVector(warp_basis);
  }
  Observations obs{ToVector(obs_camera), ToVector(obs_position), ToVector(obs_point),
                   ToVector(pixels), ToVector(weights)};
  if (options.fixed_intrinsics.size() != models.size())
    throw std::invalid_argument("fixed_intrinsics needs one entry per camera");
  ceres::LinearSolverType solver_type;
  if (options.linear_solver != "auto" &&
      !ceres::StringToLinearSolverType(options.linear_solver, &solver_type))
    throw std::invalid_argument("unknown linear solver '" + options.linear_solver + "'");
  const auto num_obs = static_cast<py::ssize_t>(obs.size());
  const auto num_positions = static_cast<py::ssize_t>(params.rig_from_target.size());
  SolveOutput out;
  {
    py::gil_scoped_release release;  // everything below touches no Python object
    BundleAdjuster adjuster(std::move(params), std::move(obs), options);
    out = adjuster.Run();
  }
  return OutputToPython(out, num_obs, num_positions);
}

// Test hook (tests/test_bundle.py): residuals (R,) and Jacobians [(R, N),
// (R, 7), (R, 7)] wrt (intrinsics, cam_from_rig, rig_from_target) of the
// observations of one view, poses as 7-vectors (qw, qx, qy, qz, t): from the
// view block the solver uses (R = 2P, or N + 7 rows when compressed: tangent-space
// rows, equal to the reference only after the PlusJacobian), or from
// the per-observation autodiff reference (R = 2P).
py::tuple EvaluateView(const std::string& model, const Array& intrinsics, const Array& cam_pose,
                       const Array& pos_pose, const Array& points, const Array& pixels,
                       const Array& sqrt_weights, bool autodiff) {
  const ModelOps& ops = FindModel(model);
  const auto count = static_cast<size_t>(sqrt_weights.size());
  if (intrinsics.size() != ops.num_params || cam_pose.size() != kPoseSize ||
      pos_pose.size() != kPoseSize || static_cast<size_t>(points.size()) != 3 * count ||
      static_cast<size_t>(pixels.size()) != 2 * count || count == 0)
    throw std::invalid_argument("evaluate_view: inconsistent sizes");
  auto block = [&](size_t k, size_t size) {
    return BlockData{std::vector<double>(points.data() + 3 * k, points.data() + 3 * (k + size)),
                     std::vector<double>(pixels.data() + 2 * k, pixels.data() + 2 * (k + size)),
                     std::vector<double>(sqrt_weights.data() + k,
                                         sqrt_weights.data() + k + size)};
  };
  std::vector<std::unique_ptr<ceres::CostFunction>> costs;
  if (autodiff)
    for (size_t k = 0; k < count; ++k) costs.emplace_back(ops.make_autodiff_cost(block(k, 1)));
  else
    costs.emplace_back(ops.make_view_cost(block(0, count)));
  py::ssize_t rows = 0;
  for (const auto& cost : costs) rows += cost->num_residuals();
  const int n = ops.num_params;
  Array residuals(rows), J0({rows, py::ssize_t{n}}), J1({rows, py::ssize_t{kPoseSize}}),
      J2({rows, py::ssize_t{kPoseSize}});
  const double* parameters[3] = {intrinsics.data(), cam_pose.data(), pos_pose.data()};
  bool ok = true;
  py::ssize_t first = 0;
  for (const auto& cost : costs) {
    double* jacobians[3] = {J0.mutable_data() + first * n, J1.mutable_data() + first * kPoseSize,
                            J2.mutable_data() + first * kPoseSize};
    ok = cost->Evaluate(parameters, residuals.mutable_data() + first, jacobians) && ok;
    first += cost->num_residuals();
  }
  return py::make_tuple(ok, residuals, py::make_tuple(J0, J1, J2));
}

}  // namespace
}  // namespace rigcal

PYBIND11_MODULE(_bundle, m) {
  // Ceres logs through glog: its WARNINGs (e.g. a rank-deficient covariance,
  // a linear solver falling back) are facts the result reports itself
  // (covariance_status, warnings), so only errors reach stderr.
  FLAGS_minloglevel = google::GLOG_ERROR;
  using rigcal::SolveOptions;
  m.doc() = "rigcal bundle adjuster (Ceres); use rigcal.calib.bundle instead";
  py::class_<SolveOptions>(m, "SolveOptions")
      .def(py::init<>())
      .def_readwrite("vary_intrinsics", &SolveOptions::vary_intrinsics)
      .def_readwrite("vary_extrinsics", &SolveOptions::vary_extrinsics)
      .def_readwrite("vary_motion", &SolveOptions::vary_motion)
      .def_readwrite("reference_camera", &SolveOptions::reference_camera)
      .def_readwrite("fixed_intrinsics", &SolveOptions::fixed_intrinsics)
      .def_readwrite("loss", &SolveOptions::loss)
      .def_readwrite("loss_scale", &SolveOptions::loss_scale)
      .def_readwrite("max_iterations", &SolveOptions::max_iterations)
      .def_readwrite("function_tolerance", &SolveOptions::function_tolerance)
      .def_readwrite("gradient_tolerance", &SolveOptions::gradient_tolerance)
      .def_readwrite("parameter_tolerance", &SolveOptions::parameter_tolerance)
      .def_readwrite("outlier_threshold", &SolveOptions::outlier_threshold)
      .def_readwrite("max_outlier_rounds", &SolveOptions::max_outlier_rounds)
      .def_readwrite("linear_solver", &SolveOptions::linear_solver)
      .def_readwrite("compute_covariance", &SolveOptions::compute_covariance)
      .def_readwrite("num_threads", &SolveOptions::num_threads)
      .def_readwrite("group_views", &SolveOptions::group_views)
      .def_readwrite("compress_views", &SolveOptions::compress_views)
      .def_readwrite("initial_trust_region_radius", &SolveOptions::initial_trust_region_radius);
  m.def("solve", &rigcal::Solve, py::arg("models"), py::arg("intrinsics"), py::arg("cam_R"),
        py::arg("cam_t"), py::arg("pos_R"), py::arg("pos_t"), py::arg("points"),
        py::arg("obs_camera"), py::arg("obs_position"), py::arg("obs_point"), py::arg("pixels"),
        py::arg("weights"), py::arg("warp"), py::arg("warp_basis"), py::arg("options"));
  m.def("evaluate_view", &rigcal::EvaluateView, py::arg("model"), py::arg("intrinsics"),
        py::arg("cam_pose"), py::arg("pos_pose"), py::arg("points"), py::arg("pixels"),
        py::arg("sqrt_weights"), py::arg("autodiff"));
  m.def("sparse_available", [] {
    return ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::SUITE_SPARSE) ||
           ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::EIGEN_SPARSE);
  });
}
