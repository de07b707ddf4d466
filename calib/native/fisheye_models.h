// Wide-angle and fisheye models of the registry (issue #22): central
// projections whose domain reaches and passes 90 deg from the optical axis, so
// a point with z <= 0 is valid for them.  Included by models.h (which lists
// them in RIGCAL_CAMERA_MODELS); include models.h, not this file.
//
// Each struct follows models.h's pattern (kName ... templated Project, exact
// derivatives by ceres::Jet) and adds its own exact inverse
//   static bool Unproject(const double* params, const double* pixel, double* ray)
// giving a unit ray: a closed form where the model has one (double sphere, EUCM,
// stereographic, Mei's sphere lift), a bracketed Newton on the angle from the
// axis for Kannala-Brandt, a Newton on the plane for Mei's tangential terms.
// It returns false outside the model's one-to-one domain, the only place it
// may.
//
// Notation: P = (X, Y, Z) the point in the camera frame, theta its angle from
// the axis, (mx, my) = ((u - cx)/fx, (v - cy)/fy).
#pragma once

#include <algorithm>
#include <array>
#include <cmath>

#include "model_caps.h"
#include "newton.h"

namespace rigcal {
namespace detail {

// ray = v / |v|; false for a zero or non-finite v.
inline bool SetUnitRay(double x, double y, double z, double* ray) {
  const double norm = std::sqrt(x * x + y * y + z * z);
  if (!(norm > 0.0) || !std::isfinite(norm)) return false;
  ray[0] = x / norm;
  ray[1] = y / norm;
  ray[2] = z / norm;
  return true;
}

// The normalized pixel (mx, my) of a model whose first parameters are fx fy cx cy.
inline void NormalizedPixel(const double* p, const double* pixel, double* mx, double* my) {
  *mx = (pixel[0] - p[2]) / p[0];
  *my = (pixel[1] - p[3]) / p[1];
}

// The unified (sphere) models' one-to-one bound w (Usenko et al. 2018, eq. for
// UCM; Mei's xi = alpha / (1 - alpha)): a point is imaged one-to-one when
// z > -w |P|, with w = xi for xi <= 1 and 1/xi beyond (the sphere seen from
// outside folds back past its tangent cone).
template <typename T>
T UnifiedBound(const T& xi) {
  return xi > T(1.0) ? T(1.0) / xi : xi;
}

// Usenko et al. 2018's w1 of the alpha-parametrized unified model (UCM, EUCM, and
// double sphere's first term): alpha/(1 - alpha) for alpha <= 0.5, else (1 - alpha)/alpha.
template <typename T>
T AlphaBound(const T& alpha) {
  return alpha > T(0.5) ? (T(1.0) - alpha) / alpha : alpha / (T(1.0) - alpha);
}

// pixel = (fx X, fy Y) / denominator + (cx, cy); false unless denominator > 0.
template <typename T>
bool SampleDivided(const T* p, const T* point, const T& denominator, T* pixel) {
  if (!(denominator > T(0.0))) return false;
  SamplePinhole(p, point[0] / denominator, point[1] / denominator, pixel);
  return true;
}

// The alpha-unified model's inverse on the ellipsoid (Usenko et al. 2018 eq. (22)):
// mz with alpha rho(mx, my, mz) + (1 - alpha) mz = 1, given beta_r2 = beta (mx^2 + my^2);
// false beyond beta_r2 = 1/(2 alpha - 1) (alpha > 0.5), where no ray images.
inline bool AlphaUnifiedZ(double alpha, double beta_r2, double* mz) {
  const double inner = 1.0 - (2.0 * alpha - 1.0) * beta_r2;
  if (!(inner >= 0.0)) return false;
  *mz = (1.0 - alpha * alpha * beta_r2) / (alpha * std::sqrt(inner) + 1.0 - alpha);
  return true;
}

}  // namespace detail

// ---------------------------------------------------------- kannala_brandt --
// Kannala & Brandt 2006, as cv2.fisheye and Kalibr's pinhole-equi:
//   theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
//   (u, v) = (fx theta_d X / r + cx, fy theta_d Y / r + cy),  r = |(X, Y)|,
// with theta = atan2(r, Z) in [0, pi], so z <= 0 is imaged.  One-to-one for
// theta in [0, theta_max], theta_max = min(pi, first zero of d theta_d/d theta).
struct KannalaBrandt {
  static constexpr const char* kName = "kannala_brandt";
  static constexpr const char* kDescription =
      "Kannala-Brandt equidistant fisheye (= cv2.fisheye, Kalibr pinhole-equi)";
  static constexpr const char* kFormula =
      "theta = atan2(|(X,Y)|, Z); theta_d = theta(1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + "
      "k4 theta^8); u = fx theta_d X/|(X,Y)| + cx, v = fy theta_d Y/|(X,Y)| + cy";
  static constexpr int kNumParams = 8;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy", "cx", "cy",
                                                                   "k1", "k2", "k3", "k4"};
  static constexpr ModelCaps kCaps{
      false, false, DistortionSpace::kAngular, "", -1, -1, true, "fisheye", "pinhole-equi"};

  template <typename T>
  static T ThetaD(const T* k, const T& theta) {
    const T t2 = theta * theta;
    return theta * (T(1.0) + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))));
  }
  static double ThetaDSlope(const double* k, double theta) {
    const double t2 = theta * theta;
    return 1.0 + t2 * (3.0 * k[0] + t2 * (5.0 * k[1] + t2 * (7.0 * k[2] + t2 * 9.0 * k[3])));
  }

  template <typename T>
  static bool Project(const T* p, const T* point, T* pixel) {
    using std::atan2;  // ceres' versions for Jets are found by ADL
    using std::sqrt;
    const T r2 = point[0] * point[0] + point[1] * point[1];
    if (!(r2 > T(0.0))) {
      // On the axis theta_d / r -> 1/Z, which also gives the exact first
      // derivatives there; the negative axis (theta = pi) images to a circle.
      if (!(point[2] > T(0.0))) return false;
      detail::SamplePinhole(p, point[0] / point[2], point[1] / point[2], pixel);
      return true;
    }
    const T r = sqrt(r2);
    const T scale = ThetaD(p + 4, atan2(r, point[2])) / r;
    detail::SamplePinhole(p, scale * point[0], scale * point[1], pixel);
    return true;
  }

  // theta_max: pi, or the first zero of the slope, located on a 256-step scan
  // and refined by bisection (a slope that dips below zero and back between two
  // scan steps, < 0.7 deg, is not seen).
  static double ThetaMax(const double* k) {
    constexpr int kSteps = 256;
    const double step = M_PI / kSteps;
    for (int i = 1; i <= kSteps; ++i) {
      if (ThetaDSlope(k, i * step) > 0.0) continue;
      double lo = (i - 1) * step, hi = i * step;
      for (int b = 0; b < 60; ++b) {
        const double mid = 0.5 * (lo + hi);
        (ThetaDSlope(k, mid) > 0.0 ? lo : hi) = mid;
      }
      return lo;
    }
    return M_PI;
  }

  // theta in [0, theta_max] with ThetaD(theta) = theta_d: Newton kept inside a
  // shrinking bracket (bisection when a step leaves it), so it converges on
  // any increasing theta_d.
  static bool Theta(const double* k, double theta_d, double* theta) {
    double lo = 0.0, hi = ThetaMax(k);
    if (!(theta_d <= ThetaD(k, hi))) return false;  // beyond the image of the domain
    double t = std::min(theta_d, hi);
    for (int iteration = 0; iteration < 100; ++iteration) {
      const double g = ThetaD(k, t) - theta_d;
      if (std::abs(g) <= 1e-15 * (1.0 + theta_d)) break;
      (g < 0.0 ? lo : hi) = t;
      double next = t - g / ThetaDSlope(k, t);
      if (!(next > lo && next < hi)) next = 0.5 * (lo + hi);
      if (next == t) break;
      t = next;
    }
    *theta = t;
    return true;
  }

  static bool Unproject(const double* p, const double* pixel, double* ray) {
    double mx, my, theta;
    detail::NormalizedPixel(p, pixel, &mx, &my);
    const double theta_d = std::hypot(mx, my);
    if (theta_d == 0.0) return detail::SetUnitRay(0.0, 0.0, 1.0, ray);
    if (!Theta(p + 4, theta_d, &theta)) return false;
    const double s = std::sin(theta) / theta_d;
    return detail::SetUnitRay(s * mx, s * my, std::cos(theta), ray);
  }
};

// -------------------------------------------------------------------- mei --
// Mei & Rives 2007 unified model, as cv2.omnidir and Kalibr's omni-radtan: the
// unit sphere seen from (0, 0, -xi), then OpenCV's k1 k2 p1 p2 distortion:
//   (x, y) = (X, Y) / (Z + xi |P|),  (xd, yd) = OpenCvDistortion<4>(x, y),
//   (u, v) = (fx xd + cx, fy yd + cy);  domain Z > -w |P|, w = min(xi, 1/xi).
struct Mei {
  static constexpr const char* kName = "mei";
  static constexpr const char* kDescription =
      "Mei unified omnidirectional + radial-tangential (= cv2.omnidir, Kalibr omni-radtan)";
  static constexpr const char* kFormula =
      "x = X/(Z + xi|P|), y = Y/(Z + xi|P|); r2 = x^2 + y^2; xd = x(1 + k1 r2 + k2 r2^2) + "
      "2p1xy + p2(r2 + 2x^2), yd = y(1 + k1 r2 + k2 r2^2) + p1(r2 + 2y^2) + 2p2xy; "
      "u = fx xd + cx, v = fy yd + cy; domain Z > -min(xi, 1/xi)|P|";
  static constexpr int kNumParams = 9;
  static constexpr std::array<const char*, kNumParams> kParamNames{
      "fx", "fy", "cx", "cy", "xi", "k1", "k2", "p1", "p2"};
  static constexpr ModelCaps kCaps{
      false, false, DistortionSpace::kNormalized, "", -1, -1, true, "omnidir", "omni-radtan"};

  template <typename T>
  static bool Project(const T* p, const T* point, T* pixel) {
    using std::sqrt;
    const T norm = sqrt(point[0] * point[0] + point[1] * point[1] + point[2] * point[2]);
    if (!(norm > T(0.0)) || !(point[2] > -detail::UnifiedBound(p[4]) * norm)) return false;
    const T denominator = point[2] + p[4] * norm;
    T xd, yd;
    OpenCvDistortion<4>{}(p + 5, point[0] / denominator, point[1] / denominator, &xd, &yd);
    detail::SamplePinhole(p, xd, yd, pixel);
    return true;
  }

  static bool Unproject(const double* p, const double* pixel, double* ray) {
    double mx, my;
    detail::NormalizedPixel(p, pixel, &mx, &my);
    // Undo the distortion: Newton on the plane, residual in pixels.
    const OpenCvDistortion<4> distortion;
    auto evaluate = [&](double x, double y, double* residual, double* jacobian) {
      double xd, yd, dcoeff[8];
      distortion(p + 5, x, y, &xd, &yd);
      distortion.Jacobians(p + 5, x, y, jacobian, dcoeff);
      residual[0] = p[0] * (xd - mx);
      residual[1] = p[1] * (yd - my);
      for (int i = 0; i < 2; ++i) jacobian[i] *= p[0], jacobian[2 + i] *= p[1];
      return std::isfinite(residual[0]) && std::isfinite(residual[1]);
    };
    double x = mx, y = my;
    if (!detail::DampedNewton2D(evaluate, 1e-11, std::abs(pixel[0]) + std::abs(pixel[1]), 60,
                                &x, &y))
      return false;
    // Lift (x, y) to the sphere: the root of |s (x, y, 1) - (0, 0, xi)| = 1 on
    // the side the model images.
    const double xi = p[4], r2 = x * x + y * y;
    const double discriminant = 1.0 + (1.0 - xi * xi) * r2;
    if (!(discriminant >= 0.0)) return false;
    const double s = (xi + std::sqrt(discriminant)) / (1.0 + r2);
    const double zs = s - xi;
    if (!(zs >= -detail::UnifiedBound(xi))) return false;
    return detail::SetUnitRay(s * x, s * y, zs, ray);
  }
};

// ---------------------------------------------------------- double_sphere --
// Usenko, Demmel & Cremers 2018, eq. (40)-(47):
//   d1 = |P|,  d2 = |(X, Y, xi d1 + Z)|,
//   (u, v) = (fx X, fy Y) / (alpha d2 + (1 - alpha)(xi d1 + Z)) + (cx, cy);
//   domain Z > -w2 d1, w2 = (w1 + xi)/sqrt(2 w1 xi + xi^2 + 1),
//   w1 = alpha/(1 - alpha) if alpha <= 0.5 else (1 - alpha)/alpha.
struct DoubleSphere {
  static constexpr const char* kName = "double_sphere";
  static constexpr const char* kDescription =
      "double sphere (Usenko, Demmel, Cremers 2018; Kalibr ds-none)";
  static constexpr const char* kFormula =
      "d1 = |P|, d2 = |(X, Y, xi d1 + Z)|; u = fx X/(alpha d2 + (1-alpha)(xi d1 + Z)) + cx, "
      "v likewise; domain Z > -w2 d1";
  static constexpr int kNumParams = 6;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy",  "cx",
                                                                   "cy", "xi", "alpha"};
  static constexpr ModelCaps kCaps{
      false, false, DistortionSpace::kNone, "", -1, -1, true, "", "ds-none"};

  template <typename T>
  static T DomainBound(const T& xi, const T& alpha) {  // w2
    using std::sqrt;
    const T w1 = detail::AlphaBound(alpha);
    return (w1 + xi) / sqrt(T(2.0) * w1 * xi + xi * xi + T(1.0));
  }

  template <typename T>
  static bool Project(const T* p, const T* point, T* pixel) {
    using std::sqrt;
    const T &xi = p[4], &alpha = p[5];
    const T r2 = point[0] * point[0] + point[1] * point[1];
    const T d1 = sqrt(r2 + point[2] * point[2]);
    if (!(d1 > T(0.0)) || !(point[2] > -DomainBound(xi, alpha) * d1)) return false;
    const T zeta = xi * d1 + point[2];
    return detail::SampleDivided(p, point, alpha * sqrt(r2 + zeta * zeta) +
                                               (T(1.0) - alpha) * zeta, pixel);
  }

  // The paper's closed form, eq. (49)-(51).
  static bool Unproject(const double* p, const double* pixel, double* ray) {
    double mx, my;
    detail::NormalizedPixel(p, pixel, &mx, &my);
    const double xi = p[4], alpha = p[5], r2 = mx * mx + my * my;
    double mz;
    if (!detail::AlphaUnifiedZ(alpha, r2, &mz)) return false;
    const double discriminant = mz * mz + (1.0 - xi * xi) * r2;
    if (!(discriminant >= 0.0)) return false;
    const double s = (mz * xi + std::sqrt(discriminant)) / (mz * mz + r2);
    const double x = s * mx, y = s * my, z = s * mz - xi;
    if (!(z >= -DomainBound(xi, alpha) * std::sqrt(x * x + y * y + z * z))) return false;
    return detail::SetUnitRay(x, y, z, ray);
  }
};

// ------------------------------------------------------------------- eucm --
// Khomutenko, Garcia & Martinet 2016 (enhanced unified model), in Usenko et
// al.'s notation:  rho = sqrt(beta (X^2 + Y^2) + Z^2),
//   (u, v) = (fx X, fy Y) / (alpha rho + (1 - alpha) Z) + (cx, cy);
//   domain Z > -w rho, w = alpha/(1 - alpha) if alpha <= 0.5 else (1 - alpha)/alpha
// (the unified model on the ellipsoid: w as Mei's with xi = alpha/(1 - alpha)).
struct Eucm {
  static constexpr const char* kName = "eucm";
  static constexpr const char* kDescription =
      "enhanced unified model (Khomutenko et al. 2016; Kalibr eucm-none)";
  static constexpr const char* kFormula =
      "rho = sqrt(beta(X^2 + Y^2) + Z^2); u = fx X/(alpha rho + (1-alpha) Z) + cx, v likewise; "
      "domain Z > -w rho";
  static constexpr int kNumParams = 6;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy",    "cx",
                                                                   "cy", "alpha", "beta"};
  static constexpr ModelCaps kCaps{
      false, false, DistortionSpace::kNone, "", -1, -1, true, "", "eucm-none"};

  template <typename T>
  static bool Project(const T* p, const T* point, T* pixel) {
    using std::sqrt;
    const T &alpha = p[4], &beta = p[5];
    const T rho2 = beta * (point[0] * point[0] + point[1] * point[1]) + point[2] * point[2];
    if (!(rho2 > T(0.0))) return false;
    const T rho = sqrt(rho2);
    if (!(point[2] > -detail::AlphaBound(alpha) * rho)) return false;
    return detail::SampleDivided(p, point, alpha * rho + (T(1.0) - alpha) * point[2], pixel);
  }

  // Usenko et al. 2018 eq. (22)-(24): the ray (mx, my, mz), normalized.
  static bool Unproject(const double* p, const double* pixel, double* ray) {
    double mx, my;
    detail::NormalizedPixel(p, pixel, &mx, &my);
    const double alpha = p[4], beta = p[5], r2 = mx * mx + my * my;
    double mz;
    if (!detail::AlphaUnifiedZ(alpha, beta * r2, &mz)) return false;
    if (!(mz >= -detail::AlphaBound(alpha) * std::sqrt(beta * r2 + mz * mz))) return false;
    return detail::SetUnitRay(mx, my, mz, ray);
  }
};

// ---------------------------------------------------------- stereographic --
// mrcal's LENSMODEL_STEREOGRAPHIC: (u, v) = (fx, fy) 2 tan(theta/2) (X, Y)/r + (cx, cy),
// with 2 tan(theta/2) / r = 2 / (|P| + Z); every point but the negative axis.
struct Stereographic {
  static constexpr const char* kName = "stereographic";
  static constexpr const char* kDescription = "stereographic (= mrcal LENSMODEL_STEREOGRAPHIC)";
  static constexpr const char* kFormula =
      "u = fx 2X/(|P| + Z) + cx, v = fy 2Y/(|P| + Z) + cy  (2 tan(theta/2) along (X, Y))";
  static constexpr int kNumParams = 4;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy", "cx", "cy"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNone,
                                   "LENSMODEL_STEREOGRAPHIC", -1, -1, true, "", ""};

  template <typename T>
  static bool Project(const T* p, const T* point, T* pixel) {
    using std::sqrt;
    const T r2 = point[0] * point[0] + point[1] * point[1];
    const T norm = sqrt(r2 + point[2] * point[2]);
    // |P| + Z without cancellation behind the camera: r2 / (|P| - Z) there.
    const T denominator = point[2] >= T(0.0) ? norm + point[2] : r2 / (norm - point[2]);
    if (!(denominator > T(0.0))) return false;
    const T scale = T(2.0) / denominator;
    detail::SamplePinhole(p, scale * point[0], scale * point[1], pixel);
    return true;
  }

  // The inverse stereographic projection: ray ~ (mx, my, 1 - (mx^2 + my^2)/4).
  static bool Unproject(const double* p, const double* pixel, double* ray) {
    double mx, my;
    detail::NormalizedPixel(p, pixel, &mx, &my);
    return detail::SetUnitRay(mx, my, 1.0 - 0.25 * (mx * mx + my * my), ray);
  }
};

}  // namespace rigcal
