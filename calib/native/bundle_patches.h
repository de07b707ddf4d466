// The bundle adjuster's sparse residual for the splined models (issue #22): a camera's
// N = 4 + 2 Nx Ny intrinsics are Ceres blocks of their own, the core (fx fy cx cy) and
// runs of kKnotsPerBlock knots along a knot row (dux, duy each), and a view's observations
// are grouped by the patch group they project through: kGroupWidth x kGroupHeight adjacent
// knot patches (SplinedStereographic::PatchOf), one residual block per (view, group) over
//   core (4), the knot blocks holding the group's knots (row major), cam_from_rig,
//   rig_from_target [, the target's warp]
// so that a point's Jacobian row touches the core and a few knot runs of the N columns
// (mrcal's sparsity, up to the runs' zero columns) and the normal equations are block
// sparse, instead of ConfiguredViewCost's dense 2P x N rows.  The least-squares problem is
// the same: a point is projected through its own patch as Project does (the same
// operations, the same bits) while that patch is in its block's group.  A point that a
// step moves out of the group is projected through the group's nearest patch extrapolated
// (the B-spline pieces agree to C2 across a cell boundary) until the adjuster regroups it:
// the solve is cut when 1 % of the points left their group, and resumed regrouped; when it
// ends, the rest are regrouped and it goes on (bundle_problem.cc Run, Repatch), so that at
// the end every point is projected through its own patch.  Groups of a row's 4 patches
// rather than single patches: Ceres' work per residual block and per pair of its
// parameter blocks (J^T J's product terms, sorted anew for every solve) dominated; on
// bench/bundle.py --model splined --positions 60, 5 288 blocks instead of 11 172 and 19
// solves instead of 27 (docs/camera-models.md has the times).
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

// A patch group: patches (ix, iy) with ix in [x0, x1], iy in [y0, y1] (x0 a multiple of
// kGroupWidth = kKnotsPerBlock, so that the group's knots span 2 runs a row), identified
// by its first patch y0 Nx + x0; its knots are rows [y0, y1 + Width()) and runs
// [x0 / K, (x1 + Width() - 1) / K].
constexpr int kGroupWidth = kKnotsPerBlock, kGroupHeight = 1;

struct PatchGroup {
  int x0, x1, y0, y1;
  PatchGroup(const SplinedConfig& config, int id)
      : x0(id % config.nx), x1(std::min(x0 + kGroupWidth - 1, config.nx - config.Width())),
        y0(id / config.nx), y1(std::min(y0 + kGroupHeight - 1, config.ny - config.Width())) {}
  int first_run() const { return x0 / kKnotsPerBlock; }
  int runs(const SplinedConfig& config) const {
    return (x1 + config.Width() - 1) / kKnotsPerBlock - first_run() + 1;
  }
  int rows(const SplinedConfig& config) const { return y1 - y0 + config.Width(); }
};

// The group of patch `patch` (iy Nx + ix): its id.
inline int GroupOfPatch(const SplinedConfig& config, int patch) {
  const int ix = patch % config.nx, iy = patch / config.nx;
  return (iy - iy % kGroupHeight) * config.nx + (ix - ix % kGroupWidth);
}

// The intrinsics blocks of group `id`: the core, then its knot blocks, row major.
inline std::vector<int> PatchBlocks(const SplinedConfig& config, int id) {
  const PatchGroup group(config, id);
  std::vector<int> blocks{0};
  for (int r = 0; r < group.rows(config); ++r)
    for (int b = 0; b < group.runs(config); ++b)
      blocks.push_back(1 + (group.y0 + r) * KnotBlocksPerRow(config) + group.first_run() + b);
  return blocks;
}

template <class Model>
class PatchViewCost final : public ceres::CostFunction {
 public:
  PatchViewCost(SplinedConfig config, int group, BlockData data)
      : config_(config), group_(config, group), runs_(group_.runs(config)),
        knot_blocks_(group_.rows(config) * runs_), data_(std::move(data)) {
    set_num_residuals(2 * static_cast<int>(data_.sqrt_weights.size()));
    auto* sizes = mutable_parameter_block_sizes();
    sizes->assign(1, 4);
    for (int r = 0; r < group_.rows(config); ++r)
      for (int b = group_.first_run(); b < group_.first_run() + runs_; ++b)
        sizes->push_back(2 * (std::min(config.nx, (b + 1) * kKnotsPerBlock) - b * kKnotsPerBlock));
    sizes->push_back(kPoseSize);
    sizes->push_back(kPoseSize);
    if (warped()) sizes->push_back(kWarpSize);
  }

  bool Evaluate(double const* const* parameters, double* residuals,
                double** jacobians) const override {
    const int cam = 1 + knot_blocks_, pos = cam + 1, warp_block = pos + 1;
    const RigidTransform cam_from_rig(parameters[cam]), rig_from_target(parameters[pos]);
    const double* warp = warped() ? parameters[warp_block] : nullptr;
    int ix = 0, iy = 0;  // the point's patch (clamped to the group: extrapolated)
    auto knot = [&](int i, int j) {
      const Slot slot = SlotOf(ix + i, iy + j);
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
      int patch;
      if (!Model::PatchOf(config_, point_in_cam.data(), &patch)) return false;
      ix = std::clamp(patch % config_.nx, group_.x0, group_.x1);
      iy = std::clamp(patch / config_.nx, group_.y0, group_.y1);
      if (!Model::ProjectPatch(config_, parameters[0], ix, iy, knot, point_in_cam.data(), pixel,
                               pose_jacobians ? dpixel_dpoint.data() : nullptr,
                               intrinsics_jacobians ? dcore : nullptr,
                               intrinsics_jacobians ? weight : nullptr))
        return false;  // not imageable: Ceres rejects the step
      const double s = data_.sqrt_weights[k];
      residuals[2 * k] = s * (pixel[0] - data_.observed[2 * k]);
      residuals[2 * k + 1] = s * (pixel[1] - data_.observed[2 * k + 1]);
      if (intrinsics_jacobians)
        WriteIntrinsics(k, s, ix, iy, parameters[0], dcore, weight, jacobians);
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

  struct Slot {
    int block;   // the parameter index (1 + the knot block's rank in PatchBlocks)
    int column;  // the knot's dux column in that block
  };

  // Where knot (i, j) of the grid (inside the group's rows and runs) sits.
  Slot SlotOf(int i, int j) const {
    const int run = i / kKnotsPerBlock;
    return {1 + (j - group_.y0) * runs_ + run - group_.first_run(),
            2 * (i - run * kKnotsPerBlock)};
  }

  // Rows 2k, 2k+1 of the core's (2P x 4) and each knot block's (2P x its size) Jacobian,
  // weighted by s: the (dux, duy) columns of the knots of patch (ix, iy) hold (fx, fy)
  // times their B-spline weight, the group's other knots zero.
  void WriteIntrinsics(size_t k, double s, int ix, int iy, const double* core,
                       const double* dcore, const double* weight, double** jacobians) const {
    if (jacobians[0])
      for (int i = 0; i < 8; ++i) jacobians[0][8 * k + i] = s * dcore[i];
    for (int b = 1; b <= knot_blocks_; ++b)
      if (jacobians[b])
        std::fill(jacobians[b] + 2 * k * parameter_block_sizes()[b],
                  jacobians[b] + 2 * (k + 1) * parameter_block_sizes()[b], 0.0);
    const int w = config_.Width();
    for (int j = 0; j < w; ++j)
      for (int i = 0; i < w; ++i) {
        const Slot slot = SlotOf(ix + i, iy + j);
        double* J = jacobians[slot.block];
        if (!J) continue;
        const int size = parameter_block_sizes()[slot.block];
        J[2 * k * size + slot.column] = s * (core[0] * weight[j * w + i]);            // u, dux
        J[(2 * k + 1) * size + slot.column + 1] = s * (core[1] * weight[j * w + i]);  // v, duy
      }
  }

  SplinedConfig config_;
  PatchGroup group_;
  int runs_, knot_blocks_;
  BlockData data_;
};

}  // namespace rigcal::bundle
