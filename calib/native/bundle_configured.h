// The bundle adjuster's residual for the configured models (models.h
// RIGCAL_CONFIGURED_MODELS: mrcal's splined stereographic), whose parameter count
// is known only at run time: bundle_costs.h's ViewReprojectionCost with a dynamic
// intrinsics block, and its automatic-derivative reference.
//
//   ConfiguredViewCost<Model>        one view (camera c, position j): every
//                                    observation, analytic Jacobians (the model's
//                                    own d pixel / d (point, intrinsics): dense rows,
//                                    zero but for the core and one patch's knots);
//   ConfiguredReprojectionError<M>   one observation through Model::ProjectAny, for
//                                    ceres::DynamicAutoDiffCostFunction: the
//                                    specification tests/test_bundle.py checks against.
// A view block is never compressed (CompressedViewCost): with hundreds of
// parameters its N + 7 rows would outnumber a view's 2P.  The solver uses
// ConfiguredViewCost only for targets of several boards (BoardViewCost wraps one
// intrinsics block); otherwise the split of bundle_patches.h (ModelOps::split).
#pragma once

#include <ceres/dynamic_autodiff_cost_function.h>

#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "bundle_costs.h"
#include "bundle_patches.h"
#include "bundle_problem.h"
#include "models.h"

namespace rigcal::bundle {

template <class Model>
class ConfiguredViewCost final : public ceres::CostFunction {
 public:
  ConfiguredViewCost(SplinedConfig config, BlockData data)
      : config_(config), data_(std::move(data)) {
    set_num_residuals(2 * static_cast<int>(data_.sqrt_weights.size()));
    *mutable_parameter_block_sizes() = {config_.NumParams(), kPoseSize, kPoseSize};
    if (warped()) mutable_parameter_block_sizes()->push_back(kWarpSize);
  }

  bool Evaluate(double const* const* parameters, double* residuals,
                double** jacobians) const override {
    const int n = config_.NumParams();
    const RigidTransform cam_from_rig(parameters[1]), rig_from_target(parameters[2]);
    const double* warp = warped() ? parameters[3] : nullptr;
    double* dintrinsics = jacobians ? jacobians[0] : nullptr;
    const bool pose_jacobians =
        jacobians && (jacobians[1] || jacobians[2] || (warped() && jacobians[3]));
    for (size_t k = 0; k < data_.sqrt_weights.size(); ++k) {
      Vector3 point_in_target = Eigen::Map<const Vector3>(&data_.points_in_target[3 * k]);
      const Eigen::Map<const WarpBasis> basis(warped() ? &data_.warp_basis[3 * kWarpSize * k]
                                                       : nullptr);
      if (warp)
        for (int w = 0; w < kWarpSize; ++w) point_in_target += basis.col(w) * warp[w];
      const Vector3 point_in_rig = rig_from_target * point_in_target;
      const Vector3 point_in_cam = cam_from_rig * point_in_rig;
      double pixel[2];
      RowMajorMatrix<2, 3> dpixel_dpoint;
      double* drow = dintrinsics ? dintrinsics + 2 * k * n : nullptr;
      if (!Model::Project(config_, parameters[0], point_in_cam.data(), pixel,
                          pose_jacobians ? dpixel_dpoint.data() : nullptr, drow))
        return false;  // not imageable: Ceres rejects the step
      const double s = data_.sqrt_weights[k];
      residuals[2 * k] = s * (pixel[0] - data_.observed[2 * k]);
      residuals[2 * k + 1] = s * (pixel[1] - data_.observed[2 * k + 1]);
      if (drow)
        for (int i = 0; i < 2 * n; ++i) drow[i] *= s;
      if (!pose_jacobians) continue;
      const RowMajorMatrix<2, 3> dresidual_dpoint_in_cam = s * dpixel_dpoint;
      if (jacobians[1])
        PoseJacobian(dresidual_dpoint_in_cam, parameters[1], point_in_rig,
                     Eigen::Map<RowMajorMatrix<2, kPoseSize>>(jacobians[1] + 2 * k * kPoseSize));
      const RowMajorMatrix<2, 3> dresidual_dpoint_in_rig =
          dresidual_dpoint_in_cam * cam_from_rig.rotation;
      if (jacobians[2])
        PoseJacobian(dresidual_dpoint_in_rig, parameters[2], point_in_target,
                     Eigen::Map<RowMajorMatrix<2, kPoseSize>>(jacobians[2] + 2 * k * kPoseSize));
      if (warped() && jacobians[3])
        Eigen::Map<RowMajorMatrix<2, kWarpSize>>(jacobians[3] + 2 * k * kWarpSize) =
            dresidual_dpoint_in_rig * rig_from_target.rotation * basis;
    }
    return true;
  }

 private:
  bool warped() const { return !data_.warp_basis.empty(); }

  SplinedConfig config_;
  BlockData data_;
};

// Personnaz eq. (5) for one observation through Model::ProjectAny (the reference).
template <class Model>
struct ConfiguredReprojectionError {
  template <typename T>
  bool operator()(T const* const* parameters, T* residual) const {
    const T point_in_target[3] = {T(point[0]), T(point[1]), T(point[2])};
    T point_in_rig[3], point_in_cam[3], pixel[2];
    TransformPoint(parameters[2], point_in_target, point_in_rig);
    TransformPoint(parameters[1], point_in_rig, point_in_cam);
    if (!Model::ProjectAny(config, parameters[0], point_in_cam, pixel)) return false;
    residual[0] = sqrt_weight * (pixel[0] - observed[0]);
    residual[1] = sqrt_weight * (pixel[1] - observed[1]);
    return true;
  }

  SplinedConfig config;
  double point[3], observed[2], sqrt_weight;
};

// What the solver needs of a configured model (bundle_problem.h ModelOps), or
// nullptr when `name` is none: "<kName>_<configuration text>", configuration valid.
template <class Model>
std::unique_ptr<ModelOps> ConfiguredOps(const std::string& name) {
  const std::string prefix = std::string(Model::kName) + "_";
  SplinedConfig config;
  if (name.rfind(prefix, 0) != 0 || !ParseSplinedConfig(name.substr(prefix.size()), &config) ||
      !config.Problem().empty())
    return nullptr;
  auto ops = std::make_unique<ModelOps>();
  ops->name = name;
  ops->num_params = config.NumParams();
  ops->make_view_cost = [config](BlockData data) -> ceres::CostFunction* {
    return new ConfiguredViewCost<Model>(config, std::move(data));
  };
  ops->make_autodiff_cost = [config](BlockData data) -> ceres::CostFunction* {
    auto* functor = new ConfiguredReprojectionError<Model>{
        config,
        {data.points_in_target[0], data.points_in_target[1], data.points_in_target[2]},
        {data.observed[0], data.observed[1]},
        data.sqrt_weights[0]};
    auto* cost = new ceres::DynamicAutoDiffCostFunction<ConfiguredReprojectionError<Model>, 8>(
        functor);
    cost->AddParameterBlock(config.NumParams());
    cost->AddParameterBlock(kPoseSize);
    cost->AddParameterBlock(kPoseSize);
    cost->SetNumResiduals(2);
    return cost;
  };
  ops->split.offsets = SplitOffsets(config);
  ops->split.patch_of = [config](const double* point_in_cam) {
    int patch = 0;
    return Model::PatchOf(config, point_in_cam, &patch) ? GroupOfPatch(config, patch) : 0;
  };
  ops->split.patch_blocks = [config](int patch) { return PatchBlocks(config, patch); };
  ops->split.make_patch_cost = [config](int patch, BlockData data) -> ceres::CostFunction* {
    return new PatchViewCost<Model>(config, patch, std::move(data));
  };
  ops->project = [config](const double* intrinsics, const double* cam_from_rig,
                          const double* rig_from_target, const double* point_in_target,
                          double* pixel) {
    double point_in_rig[3], point_in_cam[3];
    TransformPoint(rig_from_target, point_in_target, point_in_rig);
    TransformPoint(cam_from_rig, point_in_rig, point_in_cam);
    return Model::Project(config, intrinsics, point_in_cam, pixel);
  };
  return ops;
}

}  // namespace rigcal::bundle
