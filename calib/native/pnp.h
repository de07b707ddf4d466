// Global start of a camera pose from known target points and normalized image points
// (K = I, no distortion): the rotation that minimizes the algebraic object-space error
// over SO(3), the translation eliminated in closed form.  The idea is SQPnP's
// (Terzakis & Lourakis, ECCV 2020: the minimizers lie near the nearest rotations of the
// eigenvectors of the cost matrix); the search is our own: a Newton descent on SO(3)
// from the nearest rotation of each of the 18 vectors +-e_k.  calib/pnp.py refines the
// result in pixels with the camera model.
//
// Cost, for points X_i (target frame) seen at normalized (x_i, y_i):
//   e_i = A_i (R X_i + t),  A_i = [[1, 0, -x_i], [0, 1, -y_i]]   (cross product with the
//   ray, 2 rows),  cost = sum_i |e_i|^2 = r^T Omega r  with r = vec(R) row-major and
//   t = P r, the translation that minimizes it for that R.
#pragma once

#include <Eigen/Cholesky>
#include <Eigen/Core>
#include <Eigen/Eigenvalues>
#include <Eigen/LU>
#include <Eigen/SVD>

#include <array>
#include <cmath>
#include <limits>

namespace rigcal {
namespace pnp {

using Matrix3 = Eigen::Matrix3d;
using Matrix9 = Eigen::Matrix<double, 9, 9>;
using Matrix39 = Eigen::Matrix<double, 3, 9>;
using Vector9 = Eigen::Matrix<double, 9, 1>;

// The quadratic form of the cost: cost(R) = r^T omega r, t(R) = translation r.
struct CostMatrix {
  Matrix9 omega;
  Matrix39 translation;
};

// B_i (3x9): R X_i = B_i r for r = vec(R) row-major.
inline Matrix39 PointBlock(const Eigen::Vector3d& X) {
  Matrix39 B = Matrix39::Zero();
  for (int row = 0; row < 3; ++row) B.block<1, 3>(row, 3 * row) = X.transpose();
  return B;
}

// Q_i = A_i^T A_i (3x3) of the normalized image point (x, y).
inline Matrix3 RayForm(double x, double y) {
  Matrix3 Q;
  Q << 1.0, 0.0, -x, 0.0, 1.0, -y, -x, -y, x * x + y * y;
  return Q;
}

// Omega and P of n points: points (n, 3) and normalized (n, 2), row major.  False when
// sum Q_i is singular (every ray the same: no translation is determined).
inline bool BuildCostMatrix(const double* points, const double* normalized, long n,
                            CostMatrix* out) {
  Matrix3 q_sum = Matrix3::Zero();
  Matrix39 qb_sum = Matrix39::Zero();
  Matrix9 bqb_sum = Matrix9::Zero();
  for (long i = 0; i < n; ++i) {
    const Eigen::Vector3d X(points[3 * i], points[3 * i + 1], points[3 * i + 2]);
    const Matrix3 Q = RayForm(normalized[2 * i], normalized[2 * i + 1]);
    const Matrix39 B = PointBlock(X);
    q_sum += Q;
    qb_sum += Q * B;
    bqb_sum += B.transpose() * Q * B;
  }
  const Eigen::LDLT<Matrix3> q_inverse(q_sum);
  if (q_inverse.info() != Eigen::Success || !q_inverse.isPositive() ||
      q_inverse.vectorD().minCoeff() <= 1e-12 * q_inverse.vectorD().maxCoeff())
    return false;
  out->translation = -q_inverse.solve(qb_sum);
  // sum (B_i + P)^T Q_i (B_i + P) = sum B^T Q B + (sum Q B)^T P, as P = -(sum Q)^-1 sum Q B
  const Matrix9 omega = bqb_sum + qb_sum.transpose() * out->translation;
  out->omega = 0.5 * (omega + omega.transpose());
  return true;
}

inline Vector9 Flatten(const Matrix3& R) {
  Vector9 r;
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) r(3 * a + b) = R(a, b);
  return r;
}

inline Matrix3 Unflatten(const Vector9& r) {
  Matrix3 R;
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) R(a, b) = r(3 * a + b);
  return R;
}

// The rotation nearest (Frobenius) to M (3x3): U diag(1, 1, det(U V^T)) V^T.
inline Matrix3 NearestRotation(const Matrix3& M) {
  const Eigen::JacobiSVD<Matrix3> svd(M, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Matrix3 D = Matrix3::Identity();
  D(2, 2) = (svd.matrixU() * svd.matrixV().transpose()).determinant() < 0 ? -1.0 : 1.0;
  return svd.matrixU() * D * svd.matrixV().transpose();
}

inline Matrix3 Cross(const Eigen::Vector3d& w) {
  Matrix3 W;
  W << 0.0, -w(2), w(1), w(2), 0.0, -w(0), -w(1), w(0), 0.0;
  return W;
}

// exp([w]x) by Rodrigues' formula, with the series below 1e-8 rad (exact to rounding there).
inline Matrix3 ExpRotation(const Eigen::Vector3d& w) {
  const double theta = w.norm();
  const Matrix3 W = Cross(w);
  if (theta < 1e-8) return Matrix3::Identity() + W + 0.5 * W * W;
  return Matrix3::Identity() + std::sin(theta) / theta * W +
         (1.0 - std::cos(theta)) / (theta * theta) * W * W;
}

inline double Cost(const Matrix9& omega, const Matrix3& R) {
  const Vector9 r = Flatten(R);
  return r.dot(omega * r);
}

// Newton's method on SO(3) for r^T Omega r, perturbing R <- exp([w]x) R: gradient
// 2 J^T Omega r and Hessian 2 J^T Omega J + S + S^T with J's columns vec(G_k R) and
// S_kl = r^T Omega vec(G_k G_l R) (G_k the generators); the Gauss-Newton part alone
// where the Hessian is not positive definite (away from a minimum); steps halved until
// the cost does not rise.  Returns the rotation reached.
inline Matrix3 DescendOnRotations(const Matrix9& omega, Matrix3 R) {
  const std::array<Matrix3, 3> generators = {Cross(Eigen::Vector3d::UnitX()),
                                             Cross(Eigen::Vector3d::UnitY()),
                                             Cross(Eigen::Vector3d::UnitZ())};
  double cost = Cost(omega, R);
  for (int iteration = 0; iteration < 100; ++iteration) {
    const Vector9 r = Flatten(R);
    const Vector9 omega_r = omega * r;
    Eigen::Matrix<double, 9, 3> J;
    for (int k = 0; k < 3; ++k) J.col(k) = Flatten(generators[k] * R);
    const Eigen::Vector3d gradient = 2.0 * J.transpose() * omega_r;
    const Matrix3 gauss_newton = 2.0 * J.transpose() * omega * J;
    Matrix3 S;
    for (int k = 0; k < 3; ++k)
      for (int l = 0; l < 3; ++l) S(k, l) = omega_r.dot(Flatten(generators[k] * generators[l] * R));
    const Matrix3 hessian = gauss_newton + S + S.transpose();
    Eigen::LLT<Matrix3> newton(hessian);
    Eigen::Vector3d step;
    if (newton.info() == Eigen::Success) {
      step = -newton.solve(gradient);
    } else {
      const double damping = 1e-12 * std::max(gauss_newton.trace(), 1e-300);
      step = -(gauss_newton + damping * Matrix3::Identity()).ldlt().solve(gradient);
    }
    if (!step.allFinite()) break;
    double scale = 1.0;
    Matrix3 moved = ExpRotation(step) * R;
    double moved_cost = Cost(omega, moved);
    while (moved_cost > cost && scale > 1e-6) {
      scale *= 0.5;
      moved = ExpRotation(scale * step) * R;
      moved_cost = Cost(omega, moved);
    }
    if (moved_cost > cost) break;
    R = NearestRotation(moved);  // keeps R orthonormal over many steps
    cost = Cost(omega, R);
    if (scale * step.norm() < 1e-14) break;
  }
  return R;
}

// The start pose: R (3x3, row major) and t (3) in the frame of `points`.  Among the
// minima reached from the 18 starts, those that put more than half of the points in
// front of the camera (z > 0) compete by cost; false when none does (or the rays do
// not determine a translation).
inline bool GlobalStart(const double* points, const double* normalized, long n, double* R_out,
                        double* t_out) {
  CostMatrix cost_matrix;
  if (n < 3 || !BuildCostMatrix(points, normalized, n, &cost_matrix)) return false;
  const Eigen::SelfAdjointEigenSolver<Matrix9> eigen(cost_matrix.omega);
  if (eigen.info() != Eigen::Success) return false;
  double best_cost = std::numeric_limits<double>::infinity();
  Matrix3 best_R;
  Eigen::Vector3d best_t;
  for (int k = 0; k < 9; ++k) {
    for (double sign : {1.0, -1.0}) {
      const Vector9 e = sign * std::sqrt(3.0) * eigen.eigenvectors().col(k);
      const Matrix3 R = DescendOnRotations(cost_matrix.omega, NearestRotation(Unflatten(e)));
      const Eigen::Vector3d t = cost_matrix.translation * Flatten(R);
      long in_front = 0;
      for (long i = 0; i < n; ++i) {
        const Eigen::Vector3d X(points[3 * i], points[3 * i + 1], points[3 * i + 2]);
        if ((R * X + t)(2) > 0) ++in_front;
      }
      const double cost = Cost(cost_matrix.omega, R);
      if (2 * in_front > n && std::isfinite(cost) && cost < best_cost) {
        best_cost = cost;
        best_R = R;
        best_t = t;
      }
    }
  }
  if (!std::isfinite(best_cost)) return false;
  for (int a = 0; a < 3; ++a) {
    for (int b = 0; b < 3; ++b) R_out[3 * a + b] = best_R(a, b);
    t_out[a] = best_t(a);
  }
  return true;
}

}  // namespace pnp
}  // namespace rigcal
