// Generic projection with exact derivatives (ceres::Jet) and unprojection by a
// damped Newton iteration, for any model of the registry (models.h).
#pragma once

#include <ceres/jet.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <type_traits>

#include "models.h"
#include "newton.h"

namespace rigcal {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

namespace detail {

template <class Model, class = void>
struct HasDistortionJacobians : std::false_type {};
template <class Model>
struct HasDistortionJacobians<Model, std::void_t<decltype(&Model::DistortionJacobians)>>
    : std::true_type {};

// A model with its own exact inverse (fisheye_models.h) gives unit rays with it.
template <class Model, class = void>
struct HasUnproject : std::false_type {};
template <class Model>
struct HasUnproject<Model, std::void_t<decltype(&Model::Unproject)>> : std::true_type {};

// (xd, yd) = Model::Distort(d, x, y) with dxy = d(xd, yd)/d(x, y) (2x2) and
// dcoeff = d(xd, yd)/d d (2xD), row major: the model's analytic
// DistortionJacobians when it has one, else one Jet over (x, y, d).
template <class Model>
void DistortWithJacobians(const double* d, double x, double y, double* xd, double* yd,
                          double* dxy, double* dcoeff) {
  constexpr int kD = Model::kNumParams - 4;
  if constexpr (HasDistortionJacobians<Model>::value) {
    Model::Distort(d, x, y, xd, yd);  // the values of the gradient-free path, bit for bit
    Model::DistortionJacobians(d, x, y, dxy, dcoeff);
  } else {
    using Jet = ceres::Jet<double, 2 + kD>;
    Jet d_jet[kD > 0 ? kD : 1], xd_jet, yd_jet;
    for (int i = 0; i < kD; ++i) d_jet[i] = Jet(d[i], 2 + i);
    Model::Distort(d_jet, Jet(x, 0), Jet(y, 1), &xd_jet, &yd_jet);
    *xd = xd_jet.a;
    *yd = yd_jet.a;
    const Jet* rows[2] = {&xd_jet, &yd_jet};
    for (int r = 0; r < 2; ++r) {
      dxy[2 * r] = rows[r]->v[0];
      dxy[2 * r + 1] = rows[r]->v[1];
      for (int i = 0; i < kD; ++i) dcoeff[kD * r + i] = rows[r]->v[2 + i];
    }
  }
}

// Models "pinhole after a normalized-plane distortion" (CamCal §2.4, OpenCV):
// the chain rule through the normalized plane, only the distortion differentiated:
//   x = X/Z, y = Y/Z,  u = fx xd + cx,  v = fy yd + cy,
//   d(x, y)/d point = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]],
//   d(u, v)/d(fx, fy, cx, cy) = [[xd, 0, 1, 0], [0, yd, 0, 1]],
//   d(u, v)/d d = diag(fx, fy) d(xd, yd)/d d.
template <class Model>
bool ProjectNormalizedWithJacobians(const double* params, const double* point, double* pixel,
                                    double* dpixel_dpoint, double* dpixel_dparams) {
  constexpr int kN = Model::kNumParams, kD = kN - 4;
  if (!(point[2] > 0.0)) return false;
  const double inv_z = 1.0 / point[2];
  const double x = point[0] / point[2], y = point[1] / point[2];  // as Normalize, bit for bit
  double xd, yd, dxy[4], dcoeff[2 * (kD > 0 ? kD : 1)];
  DistortWithJacobians<Model>(params + 4, x, y, &xd, &yd, dxy, dcoeff);
  const double fx = params[0], fy = params[1];
  pixel[0] = fx * xd + params[2];
  pixel[1] = fy * yd + params[3];
  const double scale[2] = {fx, fy}, distorted[2] = {xd, yd};
  for (int r = 0; r < 2; ++r) {
    const double d_dx = scale[r] * dxy[2 * r] * inv_z, d_dy = scale[r] * dxy[2 * r + 1] * inv_z;
    if (dpixel_dpoint) {
      double* row = dpixel_dpoint + 3 * r;
      row[0] = d_dx, row[1] = d_dy, row[2] = -(d_dx * x + d_dy * y);
    }
    if (dpixel_dparams) {
      double* row = dpixel_dparams + kN * r;
      row[0] = r == 0 ? distorted[0] : 0.0, row[1] = r == 1 ? distorted[1] : 0.0;
      row[2] = r == 0 ? 1.0 : 0.0, row[3] = r == 1 ? 1.0 : 0.0;
      for (int i = 0; i < kD; ++i) row[4 + i] = scale[r] * dcoeff[kD * r + i];
    }
  }
  return true;
}

// Any other model: one Jet over the 3 point coordinates and the N parameters.
template <class Model>
bool ProjectGenericWithJacobians(const double* params, const double* point, double* pixel,
                                 double* dpixel_dpoint, double* dpixel_dparams) {
  constexpr int kN = Model::kNumParams;
  using Jet = ceres::Jet<double, 3 + kN>;
  Jet point_jet[3], params_jet[kN], pixel_jet[2];
  for (int i = 0; i < 3; ++i) point_jet[i] = Jet(point[i], i);
  for (int i = 0; i < kN; ++i) params_jet[i] = Jet(params[i], 3 + i);
  if (!Model::Project(params_jet, point_jet, pixel_jet)) return false;
  for (int r = 0; r < 2; ++r) {
    pixel[r] = pixel_jet[r].a;
    for (int i = 0; i < 3 && dpixel_dpoint; ++i) dpixel_dpoint[3 * r + i] = pixel_jet[r].v[i];
    for (int i = 0; i < kN && dpixel_dparams; ++i)
      dpixel_dparams[kN * r + i] = pixel_jet[r].v[3 + i];
  }
  return true;
}

}  // namespace detail

// pixel[2] = Model::Project(params, point[3]).  Optional Jacobians, row-major:
// dpixel_dpoint[2*3], dpixel_dparams[2*kNumParams].  Returns false (and NaN
// outputs) when the point cannot be imaged (e.g. behind the camera).
template <class Model>
bool ProjectWithJacobians(const double* params, const double* point, double* pixel,
                          double* dpixel_dpoint, double* dpixel_dparams) {
  constexpr int kN = Model::kNumParams;
  bool ok;
  if (dpixel_dpoint == nullptr && dpixel_dparams == nullptr)
    ok = Model::Project(params, point, pixel);
  else if constexpr (std::is_base_of_v<detail::NormalizedDistortionModel<Model>, Model>)
    ok = detail::ProjectNormalizedWithJacobians<Model>(params, point, pixel, dpixel_dpoint,
                                                       dpixel_dparams);
  else
    ok = detail::ProjectGenericWithJacobians<Model>(params, point, pixel, dpixel_dpoint,
                                                    dpixel_dparams);
  if (ok) return true;
  pixel[0] = pixel[1] = kNaN;
  for (int i = 0; i < 6 && dpixel_dpoint; ++i) dpixel_dpoint[i] = kNaN;
  for (int i = 0; i < 2 * kN && dpixel_dparams; ++i) dpixel_dparams[i] = kNaN;
  return false;
}

struct UnprojectOptions {
  int max_iterations = 60;
  double pixel_tolerance = 1e-11;  // |project(ray) - pixel|, px
};

// Finds the ray whose projection is `pixel`.  A model with its own inverse
// (Model::Unproject: the wide-angle models) gives a unit ray, any z.  Otherwise
// the ray is (x, y, 1), found by damped Newton on the normalized plane seeded by
// the linear inverse of fx, fy, cx, cy (every model's first four parameters).
// A step that does not reduce the residual is halved; a singular or
// orientation-reversing Jacobian (outside the model's valid, one-to-one region)
// fails.  On failure point = NaN and returns false.
template <class Model>
bool Unproject(const double* params, const double* pixel, double* point,
               const UnprojectOptions& options = {}) {
  if constexpr (detail::HasUnproject<Model>::value) {
    if (Model::Unproject(params, pixel, point)) return true;
    point[0] = point[1] = point[2] = kNaN;
    return false;
  }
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

  if (!detail::DampedNewton2D(evaluate, options.pixel_tolerance,
                              std::abs(pixel[0]) + std::abs(pixel[1]), options.max_iterations,
                              &x, &y))
    return fail();
  point[0] = x;
  point[1] = y;
  point[2] = 1.0;
  return true;
}

}  // namespace rigcal
