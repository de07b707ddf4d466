// mrcal's LENSMODEL_SPLINED_STEREOGRAPHIC (issue #22): a stereographic core whose
// normalized image u is corrected by two B-spline surfaces, one per image axis,
// on a fixed grid of knots.  Unlike the other models of the registry its
// parameter count is not fixed: it follows the configuration (order, Nx, Ny,
// fov_x_deg), so it is a *configured* model, listed in RIGCAL_CONFIGURED_MODELS
// (models.h) and dispatched at run time by its name with the configuration,
// e.g. "splined_stereographic_order=3_Nx=16_Ny=12_fov_x_deg=100" (mrcal's spelling
// after its LENSMODEL_SPLINED_STEREOGRAPHIC_ prefix).
//
// The definition (mrcal's docs, lensmodels.html and splined-models.html; the knot
// layout as mrcal's C sources place it), written out:
//   u   = 2 (X, Y) / (|P| + Z)                     stereographic, f = 1
//   q   = (fx (ux + dux(u)) + cx, fy (uy + duy(u)) + cy)
//   knots: Nx x Ny, evenly spaced by 1/k in both axes, centred on u = 0, where
//   k = (Nx - 1 - margin) / (2 u_edge),  u_edge = 2 tan(fov_x_deg / 4)
//   (the field's half-width in u), margin = 2 knots (cubic: one whole
//   interval past each edge) or 1 (quadratic: half an interval each side).
//   Knot (i, j) sits at u = ((i - (Nx-1)/2) / k, (j - (Ny-1)/2) / k); its two
//   values (dux, duy) are parameters 4 + 2 (j Nx + i) and 4 + 2 (j Nx + i) + 1.
//   A sample at grid coordinates (gx, gy) = u k + ((Nx-1)/2, (Ny-1)/2) uses the
//   4 x 4 (cubic) or 3 x 3 (quadratic) knots of its patch: uniform B-spline
//   weights along x times those along y.  Past the outermost patches the
//   nearest patch is extrapolated (continuous, as mrcal; meaningless far out).
// Projection is defined for every point but the origin and the negative axis.
#pragma once

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <string>

#include "model_caps.h"
#include "newton.h"

namespace rigcal {

// The configuration of a splined model: not optimized, it sets the parameter layout.
struct SplinedConfig {
  int order = 3;        // 2 (quadratic, C1) or 3 (cubic, C2)
  int nx = 16, ny = 12; // knots along u_x and u_y
  int fov_x_deg = 100;  // the field the knots span horizontally, degrees

  int NumParams() const { return 4 + 2 * nx * ny; }
  int Width() const { return order + 1; }  // knots per patch along each axis
  // Knots per unit of u (mrcal's segments_per_u).
  double KnotsPerU() const {
    const int margin = order == 2 ? 1 : 2;
    const double u_edge = 2.0 * std::tan(fov_x_deg * M_PI / 180.0 / 4.0);
    return (nx - 1 - margin) / (2.0 * u_edge);
  }
  // "" when usable, else why not.
  std::string Problem() const {
    if (order != 2 && order != 3) return "order must be 2 or 3";
    if (nx < order + 1 || ny < order + 1)
      return "Nx and Ny must be at least order + 1 (" + std::to_string(order + 1) + ")";
    if (nx > 1000 || ny > 1000) return "Nx and Ny must be at most 1000";
    if (fov_x_deg <= 0 || fov_x_deg >= 360) return "fov_x_deg must be in (0, 360)";
    return "";
  }
};

// "order=3_Nx=16_Ny=12_fov_x_deg=100" (mrcal's configuration string).
inline std::string SplinedConfigText(const SplinedConfig& c) {
  return "order=" + std::to_string(c.order) + "_Nx=" + std::to_string(c.nx) +
         "_Ny=" + std::to_string(c.ny) + "_fov_x_deg=" + std::to_string(c.fov_x_deg);
}

// Parses SplinedConfigText's form exactly (the Python face canonicalizes other
// spellings first); false when `text` is not it.
inline bool ParseSplinedConfig(const std::string& text, SplinedConfig* config) {
  int order, nx, ny, fov, end = 0;
  if (std::sscanf(text.c_str(), "order=%d_Nx=%d_Ny=%d_fov_x_deg=%d%n", &order, &nx, &ny, &fov,
                  &end) != 4 ||
      end != static_cast<int>(text.size()))
    return false;
  *config = SplinedConfig{order, nx, ny, fov};
  return SplinedConfigText(*config) == text;  // no leading zeros, signs or spaces
}

namespace detail {

// Uniform B-spline weights (and their derivatives) of the knots of one patch
// along one axis at local coordinate t: cubic, t in [0, 1) between the 2nd and
// 3rd of 4 knots; quadratic, t in [-1/2, 1/2) about the middle of 3 knots.
inline void BsplineWeights(int order, double t, double* w, double* dw) {
  if (order == 3) {
    const double s = 1.0 - t, t2 = t * t, t3 = t2 * t;
    w[0] = s * s * s / 6.0;
    w[1] = (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0;
    w[2] = (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0;
    w[3] = t3 / 6.0;
    dw[0] = -0.5 * s * s;
    dw[1] = 1.5 * t2 - 2.0 * t;
    dw[2] = -1.5 * t2 + t + 0.5;
    dw[3] = 0.5 * t2;
  } else {
    const double a = 0.5 - t, b = 0.5 + t;
    w[0] = 0.5 * a * a;
    w[1] = 0.75 - t * t;
    w[2] = 0.5 * b * b;
    dw[0] = -a;
    dw[1] = -2.0 * t;
    dw[2] = b;
  }
}

// The patch of grid coordinate g along an axis of n knots: its first knot and the
// local coordinate (mrcal's: the cubic patch [i0, i0 + 1) uses knots i0-1 .. i0+2,
// the quadratic one centred on knot i0 uses i0-1 .. i0+1; clamped to the grid).
inline void PatchOf(int order, int n, double g, int* first, double* t) {
  const double lowest = 1.0, highest = order == 3 ? n - 3 : n - 2;
  double i0 = std::floor(order == 3 ? g : g + 0.5);
  i0 = std::min(std::max(i0, lowest), highest);
  *first = static_cast<int>(i0) - 1;
  *t = g - i0;
}

// Weight i of a patch at local coordinate t, any scalar T: BsplineWeights' polynomials.
template <typename T>
T BsplineWeight(int order, int i, const T& t) {
  if (order == 3) {
    const T s = T(1.0) - t;
    switch (i) {
      case 0: return s * s * s / 6.0;
      case 1: return (3.0 * t * t * t - 6.0 * t * t + 4.0) / 6.0;
      case 2: return (-3.0 * t * t * t + 3.0 * t * t + 3.0 * t + 1.0) / 6.0;
      default: return t * t * t / 6.0;
    }
  }
  switch (i) {
    case 0: return 0.5 * (0.5 - t) * (0.5 - t);
    case 1: return 0.75 - t * t;
    default: return 0.5 * (0.5 + t) * (0.5 + t);
  }
}

inline double ValueOf(double x) { return x; }
template <typename Jet>
double ValueOf(const Jet& x) { return x.a; }

}  // namespace detail

// The spline correction at u: delta (2,), d delta / d u (2x2 row major), and the
// patch: its first knot (ix, iy) and the weights wx, wy (Width() each) whose
// products weigh the knots' values.
struct SplineSample {
  double delta[2], ddelta_du[4];
  int ix, iy;
  double wx[4], wy[4];
};

// The spline sampled through the patch whose first knot is (ix, iy), at local coordinates
// (tx, ty) (detail::PatchOf's); knot(i, j) -> the (2,) values of knot (ix + i, iy + j).
// Outside its own cell a patch's polynomials are extrapolated.
template <class Knot>
SplineSample SampleSplineIn(const SplinedConfig& c, int ix, int iy, double tx, double ty,
                            Knot knot) {
  const double k = c.KnotsPerU();
  SplineSample s;
  double dwx[4], dwy[4];
  s.ix = ix, s.iy = iy;
  detail::BsplineWeights(c.order, tx, s.wx, dwx);
  detail::BsplineWeights(c.order, ty, s.wy, dwy);
  const int w = c.Width();
  double value[2] = {0, 0}, along_x[2] = {0, 0}, along_y[2] = {0, 0};
  for (int j = 0; j < w; ++j) {
    double r[2] = {0, 0}, dr[2] = {0, 0};  // this row sampled along x, and its slope
    for (int i = 0; i < w; ++i) {
      const double* values = knot(i, j);
      for (int a = 0; a < 2; ++a) r[a] += s.wx[i] * values[a], dr[a] += dwx[i] * values[a];
    }
    for (int a = 0; a < 2; ++a) {
      value[a] += s.wy[j] * r[a];
      along_x[a] += s.wy[j] * dr[a];
      along_y[a] += dwy[j] * r[a];
    }
  }
  for (int a = 0; a < 2; ++a) {
    s.delta[a] = value[a];
    s.ddelta_du[2 * a] = along_x[a] * k;
    s.ddelta_du[2 * a + 1] = along_y[a] * k;
  }
  return s;
}

// Grid coordinates (gx, gy) of u (the knots' index units).
inline void GridOf(const SplinedConfig& c, double ux, double uy, double* gx, double* gy) {
  const double k = c.KnotsPerU();
  *gx = ux * k + 0.5 * (c.nx - 1);
  *gy = uy * k + 0.5 * (c.ny - 1);
}

inline SplineSample SampleSpline(const SplinedConfig& c, const double* p, double ux, double uy) {
  double gx, gy, tx, ty;
  int ix, iy;
  GridOf(c, ux, uy, &gx, &gy);
  detail::PatchOf(c.order, c.nx, gx, &ix, &tx);
  detail::PatchOf(c.order, c.ny, gy, &iy, &ty);
  return SampleSplineIn(c, ix, iy, tx, ty, [&](int i, int j) {
    return p + 4 + 2 * ((iy + j) * c.nx + ix + i);
  });
}

// --------------------------------------------------- splined_stereographic --
struct SplinedStereographic {
  static constexpr const char* kName = "splined_stereographic";
  static constexpr const char* kDescription =
      "mrcal's splined stereographic: stereographic + B-spline corrections on a knot grid "
      "(= mrcal LENSMODEL_SPLINED_STEREOGRAPHIC_order=.._Nx=.._Ny=.._fov_x_deg=..)";
  static constexpr const char* kFormula =
      "u = 2(X, Y)/(|P| + Z); u += (dux(u), duy(u)), B-splines of the knots' values; "
      "q = (fx ux + cx, fy uy + cy)";
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kAngular,
                                   "LENSMODEL_SPLINED_STEREOGRAPHIC", -1, -1, true, "", ""};
  // The registry's examples (models.h): what `rigcal models` lists and the tests iterate.
  static constexpr std::array<SplinedConfig, 2> kExamples{SplinedConfig{3, 12, 12, 230},
                                                          SplinedConfig{2, 12, 12, 230}};

  // Parameter i's name: fx fy cx cy, then "dux_i_j", "duy_i_j" for knot (i, j).
  static std::string ParamName(const SplinedConfig& c, int index) {
    static const char* core[4] = {"fx", "fy", "cx", "cy"};
    if (index < 4) return core[index];
    const int knot = (index - 4) / 2;
    return std::string(index % 2 == 0 ? "dux_" : "duy_") + std::to_string(knot % c.nx) + "_" +
           std::to_string(knot / c.nx);
  }

  // u = 2 (X, Y) / (|P| + Z) of point (3,), and scale = 2 / (|P| + Z), |P|; false for
  // the origin and the negative axis.
  static bool StereographicU(const double* point, double* u, double* scale, double* norm) {
    const double x = point[0], y = point[1], z = point[2];
    const double r2 = x * x + y * y;
    *norm = std::sqrt(r2 + z * z);
    // |P| + Z without cancellation behind the camera (as Stereographic)
    const double denominator = z >= 0.0 ? *norm + z : r2 / (*norm - z);
    if (!(denominator > 0.0) || !std::isfinite(denominator)) return false;
    *scale = 2.0 / denominator;
    u[0] = *scale * x, u[1] = *scale * y;
    return true;
  }

  // The patch a point (3,) projects through: the index iy Nx + ix of its first knot
  // (ix, iy); false (nothing written) where Project is.
  static bool PatchOf(const SplinedConfig& c, const double* point, int* patch) {
    double u[2], scale, norm, gx, gy, t;
    if (!StereographicU(point, u, &scale, &norm)) return false;
    int ix, iy;
    GridOf(c, u[0], u[1], &gx, &gy);
    detail::PatchOf(c.order, c.nx, gx, &ix, &t);
    detail::PatchOf(c.order, c.ny, gy, &iy, &t);
    *patch = iy * c.nx + ix;
    return true;
  }

  // Project through the patch whose first knot is (ix, iy), the core p (4,) and that
  // patch's knots, knot(i, j) -> (2,) values of knot (ix + i, iy + j): Project itself for
  // the point's own patch (bundle_patches.h's blocks hold one patch's knots), that
  // patch's polynomials extrapolated for another.  Optional dpixel_dpoint (2x3),
  // dpixel_dcore (2x4, row major) and knot_weight (Width()^2, j major): d pixel_a /
  // d knot(i, j)_a = f_a knot_weight[j Width() + i], zero across axes.
  template <class Knot>
  static bool ProjectPatch(const SplinedConfig& c, const double* p, int ix, int iy, Knot knot,
                           const double* point, double* pixel, double* dpixel_dpoint = nullptr,
                           double* dpixel_dcore = nullptr, double* knot_weight = nullptr) {
    double u[2], scale, norm, gx, gy;
    if (!StereographicU(point, u, &scale, &norm)) return false;
    const double ux = u[0], uy = u[1];
    GridOf(c, ux, uy, &gx, &gy);
    // detail::PatchOf's local coordinates: t = g - i0, i0 = first + 1
    const SplineSample s = SampleSplineIn(c, ix, iy, gx - (ix + 1.0), gy - (iy + 1.0), knot);
    const double fx = p[0], fy = p[1];
    const double mx = ux + s.delta[0], my = uy + s.delta[1];
    pixel[0] = fx * mx + p[2];
    pixel[1] = fy * my + p[3];
    if (dpixel_dpoint) {
      const double x = point[0], y = point[1], z = point[2];
      // d scale / d P = -(scale^2 / 2) (P/|P| + e_z);  d u_a / d P_b = scale I + P_a dscale_b
      const double g = -0.5 * scale * scale;
      const double dscale[3] = {g * x / norm, g * y / norm, g * (z / norm + 1.0)};
      double du[2][3];
      for (int b = 0; b < 3; ++b) {
        du[0][b] = x * dscale[b] + (b == 0 ? scale : 0.0);
        du[1][b] = y * dscale[b] + (b == 1 ? scale : 0.0);
      }
      const double f[2] = {fx, fy};
      for (int a = 0; a < 2; ++a)
        for (int b = 0; b < 3; ++b)
          dpixel_dpoint[3 * a + b] =
              f[a] * (du[a][b] + s.ddelta_du[2 * a] * du[0][b] + s.ddelta_du[2 * a + 1] * du[1][b]);
    }
    if (dpixel_dcore) {
      const double rows[8] = {mx, 0.0, 1.0, 0.0, 0.0, my, 0.0, 1.0};
      std::copy(rows, rows + 8, dpixel_dcore);
    }
    if (knot_weight) {
      const int w = c.Width();
      for (int j = 0; j < w; ++j)
        for (int i = 0; i < w; ++i) knot_weight[j * w + i] = s.wy[j] * s.wx[i];
    }
    return true;
  }

  // pixel (2,); optional dpixel_dpoint (2x3) and dpixel_dparams (2 x NumParams, dense,
  // row major: zero but for the core and the patch's knots).  False (nothing
  // written) for the origin and the negative axis.
  static bool Project(const SplinedConfig& c, const double* p, const double* point,
                      double* pixel, double* dpixel_dpoint = nullptr,
                      double* dpixel_dparams = nullptr) {
    int patch;
    if (!PatchOf(c, point, &patch)) return false;
    const int ix = patch % c.nx, iy = patch / c.nx;
    double dcore[8], weight[16];
    auto knot = [&](int i, int j) { return p + 4 + 2 * ((iy + j) * c.nx + ix + i); };
    if (!ProjectPatch(c, p, ix, iy, knot, point, pixel, dpixel_dpoint,
                      dpixel_dparams ? dcore : nullptr, dpixel_dparams ? weight : nullptr))
      return false;
    if (dpixel_dparams) {
      const int n = c.NumParams();
      std::fill(dpixel_dparams, dpixel_dparams + 2 * n, 0.0);
      double* row_u = dpixel_dparams;
      double* row_v = dpixel_dparams + n;
      std::copy(dcore, dcore + 4, row_u);
      std::copy(dcore + 4, dcore + 8, row_v);
      const int w = c.Width();
      for (int j = 0; j < w; ++j)
        for (int i = 0; i < w; ++i) {
          const int index = 4 + 2 * ((iy + j) * c.nx + ix + i);
          row_u[index] = p[0] * weight[j * w + i];
          row_v[index + 1] = p[1] * weight[j * w + i];
        }
    }
    return true;
  }

  // The same projection for any scalar T (ceres::Jet: the bundle's automatic-derivative
  // reference, bundle_configured.h), written as the definition reads: no analytic
  // derivatives; the patch is chosen by the value part of u (piecewise, as floor).
  template <typename T>
  static bool ProjectAny(const SplinedConfig& c, const T* p, const T* point, T* pixel) {
    using std::sqrt;
    const T r2 = point[0] * point[0] + point[1] * point[1];
    const T norm = sqrt(r2 + point[2] * point[2]);
    const T denominator = point[2] >= T(0.0) ? norm + point[2] : r2 / (norm - point[2]);
    if (!(denominator > T(0.0))) return false;
    const T u[2] = {T(2.0) * point[0] / denominator, T(2.0) * point[1] / denominator};
    const double k = c.KnotsPerU();
    const int n[2] = {c.nx, c.ny}, w = c.Width();
    int first[2];
    T weights[2][4];
    for (int a = 0; a < 2; ++a) {
      const T g = u[a] * k + T(0.5 * (n[a] - 1));
      double t_value;
      detail::PatchOf(c.order, n[a], detail::ValueOf(g), &first[a], &t_value);
      const T t = g - T(first[a] + 1);  // the patch's local coordinate, with derivatives
      for (int i = 0; i < w; ++i) weights[a][i] = detail::BsplineWeight(c.order, i, t);
    }
    T delta[2] = {T(0.0), T(0.0)};
    for (int j = 0; j < w; ++j)
      for (int i = 0; i < w; ++i) {
        const T* knot = p + 4 + 2 * ((first[1] + j) * c.nx + first[0] + i);
        for (int a = 0; a < 2; ++a) delta[a] += weights[1][j] * weights[0][i] * knot[a];
      }
    pixel[0] = p[0] * (u[0] + delta[0]) + p[2];
    pixel[1] = p[1] * (u[1] + delta[1]) + p[3];
    return true;
  }

  // The unit ray of `pixel`: Newton on u + delta(u) = ((u - cx)/fx, (v - cy)/fy)
  // from the plain stereographic inverse, then the inverse stereographic
  // projection ray ~ (ux, uy, 1 - |u|^2/4).  False where Newton finds no
  // orientation-keeping solution (the spline folds there).
  static bool Unproject(const SplinedConfig& c, const double* p, const double* pixel,
                        double* ray) {
    const double mx = (pixel[0] - p[2]) / p[0], my = (pixel[1] - p[3]) / p[1];
    auto evaluate = [&](double ux, double uy, double* residual, double* jacobian) {
      const SplineSample s = SampleSpline(c, p, ux, uy);
      residual[0] = p[0] * (ux + s.delta[0] - mx);
      residual[1] = p[1] * (uy + s.delta[1] - my);
      jacobian[0] = p[0] * (1.0 + s.ddelta_du[0]);
      jacobian[1] = p[0] * s.ddelta_du[1];
      jacobian[2] = p[1] * s.ddelta_du[2];
      jacobian[3] = p[1] * (1.0 + s.ddelta_du[3]);
      return std::isfinite(residual[0]) && std::isfinite(residual[1]);
    };
    double ux = mx, uy = my;
    if (!detail::DampedNewton2D(evaluate, 1e-11, std::abs(pixel[0]) + std::abs(pixel[1]), 60,
                                &ux, &uy))
      return false;
    const double x = ux, y = uy, z = 1.0 - 0.25 * (ux * ux + uy * uy);
    const double norm = std::sqrt(x * x + y * y + z * z);
    if (!(norm > 0.0) || !std::isfinite(norm)) return false;
    ray[0] = x / norm, ray[1] = y / norm, ray[2] = z / norm;
    return true;
  }
};

}  // namespace rigcal
