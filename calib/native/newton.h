// The damped Newton iterations that invert the registry's projections
// (projection.h's generic Unproject, the Mei model's tangential distortion).
#pragma once

#include <algorithm>
#include <cmath>

namespace rigcal::detail {

// Solves residual(x, y) = 0 for a map R^2 -> R^2 from (x, y) by Newton steps,
// each halved until the residual's norm drops.  evaluate(x, y, residual[2],
// jacobian[4] row major) returns false where the map is undefined.  A singular
// or orientation-reversing Jacobian (det <= 0: outside the map's one-to-one,
// orientation-keeping region) fails.  Returns true, (x, y) updated, when the
// residual ends below 1e3 * tolerance (tolerance = max(tolerance_px, 1e-13 *
// (1 + scale)): a fixed point relative to the magnitude `scale` absorbs
// round-off).
template <class Evaluate>
bool DampedNewton2D(Evaluate evaluate, double tolerance_px, double scale, int max_iterations,
                    double* x, double* y) {
  double residual[2], jacobian[4];
  if (!evaluate(*x, *y, residual, jacobian)) return false;
  double cost = std::hypot(residual[0], residual[1]);
  for (int iteration = 0; iteration < max_iterations; ++iteration) {
    if (cost <= tolerance_px) break;
    const double det = jacobian[0] * jacobian[3] - jacobian[1] * jacobian[2];
    if (!(det > 0.0)) return false;
    const double step_x = (jacobian[3] * residual[0] - jacobian[1] * residual[1]) / det;
    const double step_y = (-jacobian[2] * residual[0] + jacobian[0] * residual[1]) / det;
    double step = 1.0, trial_residual[2], trial_jacobian[4];
    bool improved = false;
    for (int halving = 0; halving < 30 && !improved; ++halving, step *= 0.5) {
      const double tx = *x - step * step_x, ty = *y - step * step_y;
      if (evaluate(tx, ty, trial_residual, trial_jacobian) &&
          std::hypot(trial_residual[0], trial_residual[1]) < cost) {
        *x = tx;
        *y = ty;
        improved = true;
      }
    }
    if (!improved) break;  // stalled: judged by the final tolerance test below
    std::copy(trial_residual, trial_residual + 2, residual);
    std::copy(trial_jacobian, trial_jacobian + 4, jacobian);
    cost = std::hypot(residual[0], residual[1]);
  }
  const double det = jacobian[0] * jacobian[3] - jacobian[1] * jacobian[2];
  const double tolerance = std::max(tolerance_px, 1e-13 * (1.0 + scale));
  return cost <= 1e3 * tolerance && det > 0.0;
}

}  // namespace rigcal::detail
