// The bundle adjuster's sparse residual for the splined models (issue #22): a camera's
// N = 4 + 2 Nx Ny intrinsics are Ceres blocks of their own, the core (fx fy cx cy) and
// runs of kKnotsPerBlock knots along a knot row (dux, duy each), and a view's observations
// are grouped by the knot patch they project through (SplinedStereographic::PatchOf), one
// residual block per (view, patch) over
//   core (4), the knot blocks holding the patch's Width()^2 knots (row major),
//   cam_from_rig, rig_from_target [, the target's warp]
// so that a point's Jacobian row touches the core and a few knot runs of the N columns
// (mrcal's sparsity, up to the runs' zero columns) and the normal equations are block
// sparse, instead of ConfiguredViewCost's dense 2P x N rows.  The least-squares problem is the same: a point inside its block's
// patch is projected exactly as Project does (the same operations, the same bits).  A
// point that a step moves out of its patch is projected through its block's patch
// extrapolated (the B-spline pieces agree to C2 across the cell boundary) until the
// adjuster regroups it: the solve is cut when 1 % of the points moved, and resumed
// regrouped; when it ends, the rest are regrouped and it goes on (bundle_problem.cc
// Run, Repatch), so that at the end every point is in its own patch.
#pragma once

#include <ceres/ceres.h>

#include <algorithm>
#include <utility>
#include <vector>

#include "bundle_costs.h"
#include "splined_models.h"

namespace rigcal::bundle {

// Block layout of a split camera's intrinsics: block 0 the core [0, 4), then each knot row
// j in runs of kKnotsPerBlock knots along x (the last run of a row shorter): block
// 1 + j B + b (B = KnotBlocksPerRow) holds knots i in [b K, min(Nx, (b + 1) K)) of row j,
// parameters [4 + 2 (j Nx + b K), 4 + 2 (j Nx + min(Nx, (b + 1) K))): the full vector's own
// order, so the blocks are views into the one intrinsics vector.  Runs, not single knots:
// a patch's Width()^2 knots then sit in ~Width() (1.75 per row, order 3) blocks instead of
// 16, and Ceres' per-block-pair work (J^T J's product terms, sorted anew for every solve)
// drops ~4x for the price of a few zero Jacobian columns.
constexpr int kKnotsPerBlock = 4;

inline int KnotBlocksPerRow(const SplinedConfig& config) {
  return (config.nx + kKnotsPerBlock - 1) / kKnotsPerBlock;
}

inline std::vector<int> SplitOffsets(const SplinedConfig& config) {
  std::vector<int> offsets{0, 4};
  for (int j = 0; j < config.ny; ++j)
    for (int b = 0; b < KnotBlocksPerRow(config); ++b)
      offsets.push_back(4 + 2 * (j * config.nx + std::min(config.nx, (b + 1) * kKnotsPerBlock)));
  return offsets;
}

// The intrinsics blocks of patch `patch` (its first knot's index iy Nx + ix): the core,
// then the knot blocks holding its Width() x Width() knots, row (j) major.
inline std::vector<int> PatchBlocks(const SplinedConfig& config, int patch) {
  const int ix = patch % config.nx, iy = patch / config.nx, w = config.Width();
  std::vector<int> blocks{0};
  for (int j = 0; j < w; ++j)
    for (int b = ix / kKnotsPerBlock; b <= (ix + w - 1) / kKnotsPerBlock; ++b)
      blocks.push_back(1 + (iy + j) * KnotBlocksPerRow(config) + b);
  return blocks;
}

template <class Model>
class PatchViewCost final : public ceres::CostFunction {
 public:
  PatchViewCost(SplinedConfig config, int patch, BlockData data)
      : config_(config), ix_(patch % config.nx), iy_(patch / config.nx),
        data_(std::move(data)) {
    set_num_residuals(2 * static_cast<int>(data_.sqrt_weights.size()));
    auto* sizes = mutable_parameter_block_sizes();
    sizes->assign(1, 4);
    // PatchBlocks' knot blocks in order, and where each of the patch's knots sits in them.
    const int w = config.Width(), first_block = ix_ / kKnotsPerBlock;
    const int last_block = (ix_ + w - 1) / kKnotsPerBlock;
    for (int j = 0; j < w; ++j)
      for (int b = first_block; b <= last_block; ++b)
        sizes->push_back(2 * (std::min(config.nx, (b + 1) * kKnotsPerBlock) - b * kKnotsPerBlock));
    knot_blocks_ = static_cast<int>(sizes->size()) - 1;
    for (int j = 0; j < w; ++j)
      for (int i = 0; i < w; ++i) {
        const int b = (ix_ + i) / kKnotsPerBlock;
        slots_.push_back({1 + j * (last_block - first_block + 1) + b - first_block,
                          2 * ((ix_ + i) - b * kKnotsPerBlock)});
      }
    sizes->push_back(kPoseSize);
    sizes->push_back(kPoseSize);
    if (warped()) sizes->push_back(kWarpSize);
  }

  bool Evaluate(double const* const* parameters, double* residuals,
                double** jacobians) const override {
    const int w = config_.Width(), cam = 1 + knot_blocks_, pos = cam + 1, warp_block = pos + 1;
    const RigidTransform cam_from_rig(parameters[cam]), rig_from_target(parameters[pos]);
    const double* warp = warped() ? parameters[warp_block] : nullptr;
    auto knot = [&](int i, int j) {
      const Slot& slot = slots_[j * w + i];
      return parameters[slot.block] + slot.column;
    };
    const bool intrinsics_jacobians =
        jacobians && std::any_of(jacobians, jacobians + cam, [](double* J) { return J; });
    const bool pose_jacobians =
        jacobians && (jacobians[cam] || jacobians[pos] || (warp && jacobians[warp_block]));
    for (size_t k = 0; k < data_.sqrt_weights.size(); ++k) {
      Vector3 point_in_target = Eigen::Map<const Vector3>(&data_.points_in_target[3 * k]);
      const Eigen::Map<const WarpBasis> basis(warp ? &data_.warp_basis[3 * kWarpSize * k]
                                                   : nullptr);
      if (warp)
        for (int v = 0; v < kWarpSize; ++v) point_in_target += basis.col(v) * warp[v];
      const Vector3 point_in_rig = rig_from_target * point_in_target;
      const Vector3 point_in_cam = cam_from_rig * point_in_rig;
      double pixel[2], dcore[8], weight[16];
      RowMajorMatrix<2, 3> dpixel_dpoint;
      if (!Model::ProjectPatch(config_, parameters[0], ix_, iy_, knot, point_in_cam.data(), pixel,
                               pose_jacobians ? dpixel_dpoint.data() : nullptr,
                               intrinsics_jacobians ? dcore : nullptr,
                               intrinsics_jacobians ? weight : nullptr))
        return false;  // not imageable: Ceres rejects the step
      const double s = data_.sqrt_weights[k];
      residuals[2 * k] = s * (pixel[0] - data_.observed[2 * k]);
      residuals[2 * k + 1] = s * (pixel[1] - data_.observed[2 * k + 1]);
      if (intrinsics_jacobians) WriteIntrinsics(k, s, parameters[0], dcore, weight, jacobians);
      if (!pose_jacobians) continue;
      const RowMajorMatrix<2, 3> dresidual_dpoint_in_cam = s * dpixel_dpoint;
      if (jacobians[cam])
        PoseJacobian(dresidual_dpoint_in_cam, parameters[cam], point_in_rig,
                     Eigen::Map<RowMajorMatrix<2, kPoseSize>>(jacobians[cam] + 2 * k * kPoseSize));
      const RowMajorMatrix<2, 3> dresidual_dpoint_in_rig =
          dresidual_dpoint_in_cam * cam_from_rig.rotation;
      if (jacobians[pos])
        PoseJacobian(dresidual_dpoint_in_rig, parameters[pos], point_in_target,
                     Eigen::Map<RowMajorMatrix<2, kPoseSize>>(jacobians[pos] + 2 * k * kPoseSize));
      if (warp && jacobians[warp_block])
        Eigen::Map<RowMajorMatrix<2, kWarpSize>>(jacobians[warp_block] + 2 * k * kWarpSize) =
            dresidual_dpoint_in_rig * rig_from_target.rotation * basis;
    }
    return true;
  }

 private:
  bool warped() const { return !data_.warp_basis.empty(); }

  // Rows 2k, 2k+1 of the core's (2P x 4) and each knot block's (2P x its size) Jacobian,
  // weighted by s: a knot's (dux, duy) columns hold (fx, fy) times its B-spline weight,
  // the block's other knots (outside the patch) zero.
  void WriteIntrinsics(size_t k, double s, const double* core, const double* dcore,
                       const double* weight, double** jacobians) const {
    if (jacobians[0])
      for (int i = 0; i < 8; ++i) jacobians[0][8 * k + i] = s * dcore[i];
    for (int b = 1; b <= knot_blocks_; ++b)
      if (jacobians[b])
        std::fill(jacobians[b] + 2 * k * parameter_block_sizes()[b],
                  jacobians[b] + 2 * (k + 1) * parameter_block_sizes()[b], 0.0);
    for (size_t q = 0; q < slots_.size(); ++q) {
      double* J = jacobians[slots_[q].block];
      if (!J) continue;
      const int size = parameter_block_sizes()[slots_[q].block], col = slots_[q].column;
      J[2 * k * size + col] = s * (core[0] * weight[q]);             // row u, dux
      J[(2 * k + 1) * size + col + 1] = s * (core[1] * weight[q]);   // row v, duy
    }
  }

  struct Slot {
    int block;   // the parameter index (1 + the knot block's rank in PatchBlocks)
    int column;  // the knot's dux column in that block
  };

  SplinedConfig config_;
  int ix_, iy_, knot_blocks_ = 0;
  std::vector<Slot> slots_;  // (Width()^2,) j major: where knot (ix + i, iy + j) sits
  BlockData data_;
};

}  // namespace rigcal::bundle
