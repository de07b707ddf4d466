// Targets made of several boards (MC-Calib's calibration object): the view block
// of board b's points, given in board b's frame, seen by camera c at position j.
//   rig_from_board = rig_from_object[j] * object_from_board[b]
//   pixel          = Project(intrinsics[c], cam_from_rig[c] * rig_from_board * X)
// BoardViewCost wraps any view cost of bundle_costs.h / bundle_configured.h (blocks
// intrinsics, cam_from_rig, rig_from_target) evaluated at the composed pose, and maps
// its pose Jacobian onto the two factors by the chain rule in the tangent spaces of
// Ceres' QuaternionManifold x R^3 (q <- [cos|d|, sin|d| d/|d|] q: R <- Exp(2d) R,
// t <- t + dt).  With g = (g_d, g_t) the composed pose's tangent rows (the wrapped
// block's ambient rows times its PlusJacobian: exact for the compressed block too,
// whose ambient rows are right only after that product):
//   object: q = e(d_o) q_o q_b, t = Exp(2 d_o) R_o t_b + t_o + dt_o
//           -> d r / d (d_o, dt_o) = (g_d - 2 g_t [R_o t_b]x, g_t)
//   board:  q = q_o e(d_b) q_b = e(R_o d_b) q_o q_b, t = R_o (t_b + dt_b) + t_o
//           -> d r / d (d_b, dt_b) = (g_d R_o, g_t R_o)
// and each tangent row is returned as the ambient row (g_d P_q^T / |q|^2, g_t) of its
// block (P_q^T P_q = |q|^2 I), as CompressedViewCost does.
#pragma once

#include <Eigen/Core>
#include <ceres/ceres.h>
#include <ceres/rotation.h>

#include <memory>
#include <vector>

#include "bundle_costs.h"

namespace rigcal::bundle {

// a_from_c = a_from_b * b_from_c for pose blocks (unit quaternions, renormalized).
inline PoseBlock ComposePoses(const double* a_from_b, const double* b_from_c) {
  PoseBlock out;
  ceres::QuaternionProduct(a_from_b, b_from_c, out.data());
  const double norm = std::sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2] +
                                out[3] * out[3]);
  for (int i = 0; i < 4; ++i) out[i] /= norm;
  TransformPoint(a_from_b, b_from_c + 4, out.data() + 4);
  return out;
}

class BoardViewCost final : public ceres::CostFunction {
 public:
  using Rows3 = Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::RowMajor>;

  // `view`: a block over (intrinsics, cam_from_rig, rig_from_target), no target warp.
  explicit BoardViewCost(ceres::CostFunction* view) : view_(view) {
    set_num_residuals(view_->num_residuals());
    *mutable_parameter_block_sizes() = view_->parameter_block_sizes();
    mutable_parameter_block_sizes()->push_back(kPoseSize);  // object_from_board[b]
  }

  bool Evaluate(double const* const* parameters, double* residuals,
                double** jacobians) const override {
    const double* rig_from_object = parameters[2];
    const double* object_from_board = parameters[3];
    const PoseBlock rig_from_board = ComposePoses(rig_from_object, object_from_board);
    const double* inner[3] = {parameters[0], parameters[1], rig_from_board.data()};
    const bool pose = jacobians && (jacobians[2] || jacobians[3]);
    if (!jacobians || (!jacobians[0] && !jacobians[1] && !pose))
      return view_->Evaluate(inner, residuals, nullptr);
    const int rows = num_residuals();
    thread_local std::vector<double> composed;
    composed.resize(static_cast<size_t>(rows) * kPoseSize);
    double* inner_jacobians[3] = {jacobians[0], jacobians[1], pose ? composed.data() : nullptr};
    if (!view_->Evaluate(inner, residuals, inner_jacobians)) return false;
    if (!pose) return true;
    // Tangent rows of the composed pose: g = J (blockdiag(P_q, I3)).
    const Eigen::Map<const RowMajorMatrix<Eigen::Dynamic, kPoseSize>> J(composed.data(), rows,
                                                                         kPoseSize);
    RowMajorMatrix<4, 3> P_q;
    ceres::QuaternionManifold().PlusJacobian(rig_from_board.data(), P_q.data());
    const Rows3 g_d = J.leftCols<4>() * P_q;
    const Rows3 g_t = J.rightCols<3>();
    const Matrix3 R_object = RotationFromUnitQuaternion(rig_from_object);
    if (jacobians[2]) {
      const Vector3 moved = R_object * Eigen::Map<const Vector3>(object_from_board + 4);
      WriteAmbient(g_d - 2 * g_t * Skew(moved), g_t, rig_from_object, jacobians[2]);
    }
    if (jacobians[3]) WriteAmbient(g_d * R_object, g_t * R_object, object_from_board, jacobians[3]);
    return true;
  }

 private:
  // Tangent rows (g_d, g_t) of a pose block as ambient rows (g_d P_q^T / |q|^2, g_t).
  static void WriteAmbient(const Rows3& g_d, const Rows3& g_t, const double* pose, double* out) {
    RowMajorMatrix<4, 3> P_q;
    ceres::QuaternionManifold().PlusJacobian(pose, P_q.data());
    const double norm2 =
        pose[0] * pose[0] + pose[1] * pose[1] + pose[2] * pose[2] + pose[3] * pose[3];
    Eigen::Map<RowMajorMatrix<Eigen::Dynamic, kPoseSize>> A(out, g_d.rows(), kPoseSize);
    A.leftCols<4>() = g_d * P_q.transpose() / norm2;
    A.rightCols<3>() = g_t;
  }

  std::unique_ptr<ceres::CostFunction> view_;
};

}  // namespace rigcal::bundle
