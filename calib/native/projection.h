// Generic projection with exact derivatives (ceres::Jet) and unprojection by a
// damped Newton iteration, for any model of the registry (models.h).
#pragma once

#include <ceres/jet.h>

#include <algorithm>
#include <cmath>
#include <limits>

#include "models.h"

namespace rigcal {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

// pixel[2] = Model::Project(params, point[3]).  Optional Jacobians, row-major:
// dpixel_dpoint[2*3], dpixel_dparams[2*kNumParams].  Returns false (and NaN
// outputs) when the point cannot be imaged (e.g. behind the camera).
template <class Model>
bool ProjectWithJacobians(const double* params, const double* point, double* pixel,
                          double* dpixel_dpoint, double* dpixel_dparams) {
  constexpr int kN = Model::kNumParams;
  if (dpixel_dpoint == nullptr && dpixel_dparams == nullptr) {
    if (Model::Project(params, point, pixel)) return true;
    pixel[0] = pixel[1] = kNaN;
    return false;
  }
  using Jet = ceres::Jet<double, 3 + kN>;
  Jet point_jet[3], params_jet[kN], pixel_jet[2];
  for (int i = 0; i < 3; ++i) point_jet[i] = Jet(point[i], i);
  for (int i = 0; i < kN; ++i) params_jet[i] = Jet(params[i], 3 + i);
  const bool ok = Model::Project(params_jet, point_jet, pixel_jet);
  for (int r = 0; r < 2; ++r) {
    pixel[r] = ok ? pixel_jet[r].a : kNaN;
    for (int i = 0; i < 3 && dpixel_dpoint; ++i)
      dpixel_dpoint[3 * r + i] = ok ? pixel_jet[r].v[i] : kNaN;
    for (int i = 0; i < kN && dpixel_dparams; ++i)
      dpixel_dparams[kN * r + i] = ok ? pixel_jet[r].v[3 + i] : kNaN;
  }
  return ok;
}

struct UnprojectOptions {
  int max_iterations = 60;
  double pixel_tolerance = 1e-11;  // |project(ray) - pixel|, px
};

// Finds the ray (x, y, 1) whose projection is `pixel`, by damped Newton on the
// normalized plane seeded by the linear inverse of fx, fy, cx, cy (every
// model's first four parameters).  A step that does not reduce the residual is
// halved; a singular or orientation-reversing Jacobian (outside the model's
// valid, one-to-one region) fails.  On failure point = NaN and returns false.
template <class Model>
bool Unproject(const double* params, const double* pixel, double* point,
               const UnprojectOptions& options = {}) {
  using Jet = ceres::Jet<double, 2>;
  double x = (pixel[0] - params[2]) / params[0];
  double y = (pixel[1] - params[3]) / params[1];
  Jet params_jet[Model::kNumParams];
  for (int i = 0; i < Model::kNumParams; ++i) params_jet[i] = Jet(params[i]);

  auto evaluate = [&](double xi, double yi, double* residual, double* jacobian) {
    const Jet ray[3] = {Jet(xi, 0), Jet(yi, 1), Jet(1.0)};
    Jet projected[2];
    if (!Model::Project(params_jet, ray, projected)) return false;
    for (int r = 0; r < 2; ++r) {
      residual[r] = projected[r].a - pixel[r];
      jacobian[2 * r] = projected[r].v[0];
      jacobian[2 * r + 1] = projected[r].v[1];
    }
    return std::isfinite(residual[0]) && std::isfinite(residual[1]);
  };
  auto fail = [point]() {
    point[0] = point[1] = point[2] = kNaN;
    return false;
  };

  double residual[2], jacobian[4];
  if (!evaluate(x, y, residual, jacobian)) return fail();
  double cost = std::hypot(residual[0], residual[1]);
  for (int iteration = 0; iteration < options.max_iterations; ++iteration) {
    if (cost <= options.pixel_tolerance) break;
    const double det = jacobian[0] * jacobian[3] - jacobian[1] * jacobian[2];
    if (!(det > 0.0)) return fail();
    const double step_x = (jacobian[3] * residual[0] - jacobian[1] * residual[1]) / det;
    const double step_y = (-jacobian[2] * residual[0] + jacobian[0] * residual[1]) / det;
    double scale = 1.0, trial_residual[2], trial_jacobian[4];
    bool improved = false;
    for (int halving = 0; halving < 30 && !improved; ++halving, scale *= 0.5) {
      const double tx = x - scale * step_x, ty = y - scale * step_y;
      if (evaluate(tx, ty, trial_residual, trial_jacobian) &&
          std::hypot(trial_residual[0], trial_residual[1]) < cost) {
        x = tx;
        y = ty;
        improved = true;
      }
    }
    if (!improved) break;  // stalled: judged by the final tolerance test below
    std::copy(trial_residual, trial_residual + 2, residual);
    std::copy(trial_jacobian, trial_jacobian + 4, jacobian);
    cost = std::hypot(residual[0], residual[1]);
  }
  const double det = jacobian[0] * jacobian[3] - jacobian[1] * jacobian[2];
  // A fixed-point tolerance relative to the pixel magnitude absorbs round-off.
  const double tolerance =
      std::max(options.pixel_tolerance, 1e-13 * (1.0 + std::abs(pixel[0]) + std::abs(pixel[1])));
  if (!(cost <= 1e3 * tolerance) || !(det > 0.0)) return fail();
  point[0] = x;
  point[1] = y;
  point[2] = 1.0;
  return true;
}

}  // namespace rigcal
