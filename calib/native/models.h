// Camera-model registry: one templated struct per model, dispatched from one
// list (RIGCAL_CAMERA_MODELS).  Adding a model = writing its struct and adding
// one line to the list; every consumer (Python enum, project/unproject,
// metadata, tests) iterates the list, so a struct missing a member is a
// compile error and a model missing from a test is impossible.
//
// Conventions (README "Conventions"): camera frame x right, y down, z forward;
// pixel (0, 0) is the centre of the top-left pixel.  Every model's first four
// parameters are fx, fy, cx, cy (pixels), so that a generic linear inverse
// seeds the Newton unprojection.
//
// Each struct provides:
//   kName, kDescription, kFormula          strings shown by `rigcal models`
//   kNumParams, kParamNames                parameter vector layout
//   kCaps                                  capability table (see ModelCaps)
//   template <T> bool Project(const T* params, const T* point, T* pixel)
// Project is templated so that ceres::Jet gives exact derivatives.  Models of
// the form "pinhole after a normalized-plane distortion" derive from
// detail::NormalizedDistortionModel and provide Distort instead, and may add
// DistortionJacobians (analytic derivatives of Distort; projection.h uses a
// Jet over x, y and the coefficients when a model has none).  A model may add
// its own exact inverse, static bool Unproject(params, pixel, ray) returning a
// unit ray (fisheye_models.h); projection.h's Newton on the plane serves the rest.
#pragma once

#include <array>
#include <cmath>
#include <cstddef>

#include "model_caps.h"

namespace rigcal {

namespace detail {

// Pinhole sampling (CamCal manual §2.2): u = u0 + au x, v = v0 + av y.
template <typename T>
inline void SamplePinhole(const T* p, const T& x, const T& y, T* pixel) {
  pixel[0] = p[0] * x + p[2];
  pixel[1] = p[1] * y + p[3];
}

// Conic projection onto the normalized plane z = 1.  Points with z <= 0
// cannot be imaged by these (non-fisheye) models.
template <typename T>
inline bool Normalize(const T* point, T* x, T* y) {
  if (!(point[2] > T(0.0))) return false;
  *x = point[0] / point[2];
  *y = point[1] / point[2];
  return true;
}

// A model = pinhole + a polynomial distortion of the normalized plane.  The
// Distortion functor maps (x, y) -> (xd, yd) from the coefficients that follow
// fx, fy, cx, cy.
template <typename T, typename Distortion>
inline bool ProjectNormalizedDistortion(const T* p, const T* point, T* pixel,
                                        Distortion distort) {
  T x, y;
  if (!Normalize(point, &x, &y)) return false;
  T xd, yd;
  distort(p + 4, x, y, &xd, &yd);
  SamplePinhole(p, xd, yd, pixel);
  return true;
}

// Base of the models "pinhole after a distortion of the normalized plane"
// (CamCal §2.4, OpenCV): Derived::Distort(d, x, y, &xd, &yd) with d the
// coefficients after fx, fy, cx, cy.  Exposing Distort lets the bundle
// adjuster differentiate only the distortion (calib/native/bundle.cc).
template <class Derived>
struct NormalizedDistortionModel {
  template <typename T>
  static bool Project(const T* p, const T* point, T* pixel) {
    return ProjectNormalizedDistortion(p, point, pixel, [](const T* d, const T& x, const T& y,
                                                           T* xd, T* yd) {
      Derived::Distort(d, x, y, xd, yd);
    });
  }
};

}  // namespace detail

// ----------------------------------------------------------------- pinhole --
struct Pinhole {
  static constexpr const char* kName = "pinhole";
  static constexpr const char* kDescription = "ideal pinhole, square axes (CamCal §2.2)";
  static constexpr const char* kFormula = "u = fx*x/z + cx,  v = fy*y/z + cy";
  static constexpr int kNumParams = 4;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy", "cx", "cy"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNone, "LENSMODEL_PINHOLE", 0,
                                   -1};
  template <typename T>
  static bool Project(const T* p, const T* point, T* pixel) {
    T x, y;
    if (!detail::Normalize(point, &x, &y)) return false;
    detail::SamplePinhole(p, x, y, pixel);
    return true;
  }
};

// ------------------------------------------------------------ pinhole_skew --
// Personnaz & Sturm 2002 eq. (1): K = [[ax, s, x0], [0, ay, y0], [0, 0, 1]].
struct PinholeSkew {
  static constexpr const char* kName = "pinhole_skew";
  static constexpr const char* kDescription = "pinhole with skew, K of Personnaz eq. 1";
  static constexpr const char* kFormula = "u = fx*x/z + s*y/z + cx,  v = fy*y/z + cy";
  static constexpr int kNumParams = 5;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy", "cx", "cy", "s"};
  static constexpr ModelCaps kCaps{true, false, DistortionSpace::kNone, "", -1, -1};
  template <typename T>
  static bool Project(const T* p, const T* point, T* pixel) {
    T x, y;
    if (!detail::Normalize(point, &x, &y)) return false;
    pixel[0] = p[0] * x + p[4] * y + p[2];
    pixel[1] = p[1] * y + p[3];
    return true;
  }
};

// ---------------------------------------------------- CamCal §2.4 #7..#16 --
// Distortions act on the normalized plane (x, y) = (x'/z', y'/z'), "after the
// conic projection and before sampling" (manual §2.4); r² = x² + y².
// The parameter letters follow the manual (alpha, beta, gamma, delta, epsilon).

struct CamcalRadial : detail::NormalizedDistortionModel<CamcalRadial> {  // model #7
  static constexpr const char* kName = "camcal7";
  static constexpr const char* kDescription = "CamCal #7 radial distortion";
  static constexpr const char* kFormula = "xd = x + a*x*r2,  yd = y + a*y*r2";
  static constexpr int kNumParams = 5;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy", "cx", "cy",
                                                                   "alpha"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, "", -1, 7};
  template <typename T>
  static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {
    const T r2 = x * x + y * y;
    *xd = x + d[0] * x * r2;
    *yd = y + d[0] * y * r2;
  }
};

struct CamcalRadialGap : detail::NormalizedDistortionModel<CamcalRadialGap> {  // model #8
  static constexpr const char* kName = "camcal8";
  static constexpr const char* kDescription =
      "CamCal #8 radial distortion with a gap between image and distortion centres";
  static constexpr const char* kFormula = "xd = x + a*x*r2 + b*x,  yd = y + a*y*r2 + g*y";
  static constexpr int kNumParams = 7;
  static constexpr std::array<const char*, kNumParams> kParamNames{
      "fx", "fy", "cx", "cy", "alpha", "beta", "gamma"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, "", -1, 8};
  template <typename T>
  static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {
    const T r2 = x * x + y * y;
    *xd = x + d[0] * x * r2 + d[1] * x;
    *yd = y + d[0] * y * r2 + d[2] * y;
  }
};

struct CamcalSpecialRadial : detail::NormalizedDistortionModel<CamcalSpecialRadial> {  // model #9
  static constexpr const char* kName = "camcal9";
  static constexpr const char* kDescription = "CamCal #9 special radial distortion";
  static constexpr const char* kFormula = "xd = x + a*x*r2,  yd = y + b*y*r2";
  static constexpr int kNumParams = 6;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy", "cx", "cy",
                                                                   "alpha", "beta"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, "", -1, 9};
  template <typename T>
  static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {
    const T r2 = x * x + y * y;
    *xd = x + d[0] * x * r2;
    *yd = y + d[1] * y * r2;
  }
};

// Decentering terms shared by #10, #14, #15.
template <typename T>
inline void CamcalDecentering(const T& a, const T& b, const T& x, const T& y, T* dx, T* dy) {
  *dx = a * (T(3.0) * x * x + y * y) + T(2.0) * b * x * y;
  *dy = b * (x * x + T(3.0) * y * y) + T(2.0) * a * x * y;
}

struct CamcalDecenter : detail::NormalizedDistortionModel<CamcalDecenter> {  // model #10
  static constexpr const char* kName = "camcal10";
  static constexpr const char* kDescription = "CamCal #10 decentering distortion";
  static constexpr const char* kFormula =
      "xd = x + a*(3x^2 + y^2) + 2b*x*y,  yd = y + b*(x^2 + 3y^2) + 2a*x*y";
  static constexpr int kNumParams = 6;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy", "cx", "cy",
                                                                   "alpha", "beta"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, "", -1, 10};
  template <typename T>
  static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {
    T dx, dy;
    CamcalDecentering(d[0], d[1], x, y, &dx, &dy);
    *xd = x + dx;
    *yd = y + dy;
  }
};

struct CamcalThinPrism : detail::NormalizedDistortionModel<CamcalThinPrism> {  // model #11
  static constexpr const char* kName = "camcal11";
  static constexpr const char* kDescription = "CamCal #11 thin prism distortion";
  static constexpr const char* kFormula = "xd = x + a*r2,  yd = y + a*r2";
  static constexpr int kNumParams = 5;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy", "cx", "cy",
                                                                   "alpha"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, "", -1, 11};
  template <typename T>
  static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {
    const T r2 = x * x + y * y;
    *xd = x + d[0] * r2;
    *yd = y + d[0] * r2;
  }
};

struct CamcalSecondOrder : detail::NormalizedDistortionModel<CamcalSecondOrder> {  // model #12
  static constexpr const char* kName = "camcal12";
  static constexpr const char* kDescription = "CamCal #12 second-order distortion";
  static constexpr const char* kFormula = "xd = x + a*x^2 + b*y^2,  yd = y + g*x^2 + d*y^2";
  static constexpr int kNumParams = 8;
  static constexpr std::array<const char*, kNumParams> kParamNames{
      "fx", "fy", "cx", "cy", "alpha", "beta", "gamma", "delta"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, "", -1, 12};
  template <typename T>
  static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {
    *xd = x + d[0] * x * x + d[1] * y * y;
    *yd = y + d[2] * x * x + d[3] * y * y;
  }
};

struct CamcalSecondOrderRadial : detail::NormalizedDistortionModel<CamcalSecondOrderRadial> {  // model #13
  static constexpr const char* kName = "camcal13";
  static constexpr const char* kDescription = "CamCal #13 second-order + radial distortion";
  static constexpr const char* kFormula =
      "xd = x + a*x^2 + b*y^2 + e*x*r2,  yd = y + g*x^2 + d*y^2 + e*y*r2";
  static constexpr int kNumParams = 9;
  static constexpr std::array<const char*, kNumParams> kParamNames{
      "fx", "fy", "cx", "cy", "alpha", "beta", "gamma", "delta", "epsilon"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, "", -1, 13};
  template <typename T>
  static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {
    const T r2 = x * x + y * y;
    *xd = x + d[0] * x * x + d[1] * y * y + d[4] * x * r2;
    *yd = y + d[2] * x * x + d[3] * y * y + d[4] * y * r2;
  }
};

struct CamcalDecenterThinPrism : detail::NormalizedDistortionModel<CamcalDecenterThinPrism> {  // model #14
  static constexpr const char* kName = "camcal14";
  static constexpr const char* kDescription = "CamCal #14 decentering + thin prism distortion";
  static constexpr const char* kFormula =
      "xd = x + a*(3x^2 + y^2) + 2b*x*y + g*r2,  yd = y + b*(x^2 + 3y^2) + 2a*x*y + g*r2";
  static constexpr int kNumParams = 7;
  static constexpr std::array<const char*, kNumParams> kParamNames{
      "fx", "fy", "cx", "cy", "alpha", "beta", "gamma"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, "", -1, 14};
  template <typename T>
  static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {
    const T r2 = x * x + y * y;
    T dx, dy;
    CamcalDecentering(d[0], d[1], x, y, &dx, &dy);
    *xd = x + dx + d[2] * r2;
    *yd = y + dy + d[2] * r2;
  }
};

struct CamcalDecenterRadial : detail::NormalizedDistortionModel<CamcalDecenterRadial> {  // model #15
  static constexpr const char* kName = "camcal15";
  static constexpr const char* kDescription = "CamCal #15 decentering + radial distortion";
  static constexpr const char* kFormula =
      "xd = x + a*(3x^2 + y^2) + 2b*x*y + g*x*r2,  yd = y + b*(x^2 + 3y^2) + 2a*x*y + g*y*r2";
  static constexpr int kNumParams = 7;
  static constexpr std::array<const char*, kNumParams> kParamNames{
      "fx", "fy", "cx", "cy", "alpha", "beta", "gamma"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, "", -1, 15};
  template <typename T>
  static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {
    const T r2 = x * x + y * y;
    T dx, dy;
    CamcalDecentering(d[0], d[1], x, y, &dx, &dy);
    *xd = x + dx + d[2] * x * r2;
    *yd = y + dy + d[2] * y * r2;
  }
};

struct CamcalThinPrismRadial : detail::NormalizedDistortionModel<CamcalThinPrismRadial> {  // model #16
  static constexpr const char* kName = "camcal16";
  static constexpr const char* kDescription = "CamCal #16 thin prism + radial distortion";
  static constexpr const char* kFormula = "xd = x + a*r2 + b*x*r2,  yd = y + a*r2 + b*y*r2";
  static constexpr int kNumParams = 6;
  static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy", "cx", "cy",
                                                                   "alpha", "beta"};
  static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, "", -1, 16};
  template <typename T>
  static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {
    const T r2 = x * x + y * y;
    *xd = x + d[0] * r2 + d[1] * x * r2;
    *yd = y + d[0] * r2 + d[1] * y * r2;
  }
};

// --------------------------------------------------------------- personnaz --
// Personnaz & Sturm 2002 §2.1: K of eq. (1), then radial distortion in pixels
// about its own centre (xc, yc), eq. (2):
//   (xd - xc, yd - yc) = L(r) (x~ - xc, y~ - yc),  L(r) = 1 + k1 r + k2 r²,
//   r = |x~ - c|, with x~ = K (x/z, y/z, 1) the linear (undistorted) image.
// k1 is in 1/px and k2 in 1/px².  r is a square root: its derivative at r = 0
// is undefined, so the r-term is written k1 * r with r = sqrt(r2) only when
// r2 > 0 (at r2 = 0 the term and its derivative wrt k1 vanish; the derivative
// wrt position is that of the limit along the ray, which is 0).
struct Personnaz {
  static constexpr const char* kName = "personnaz";
  static constexpr const char* kDescription =
      "Personnaz & Sturm eq. 1-2: K with skew + pixel-space radial distortion with own centre";
  static constexpr const char* kFormula =
      "p~ = K (x/z, y/z, 1);  pd - c = (1 + k1*r + k2*r^2)(p~ - c),  r = |p~ - c|";
  static constexpr int kNumParams = 9;
  static constexpr std::array<const char*, kNumParams> kParamNames{
      "fx", "fy", "cx", "cy", "s", "k1", "k2", "xc", "yc"};
  static constexpr ModelCaps kCaps{true, true, DistortionSpace::kPixels, "", -1, -1};
  template <typename T>
  static bool Project(const T* p, const T* point, T* pixel) {
    using std::sqrt;  // ceres::sqrt for Jets is found by ADL
    T linear[2];
    if (!PinholeSkew::Project(p, point, linear)) return false;
    const T dx = linear[0] - p[7];
    const T dy = linear[1] - p[8];
    const T r2 = dx * dx + dy * dy;
    T L = T(1.0) + p[6] * r2;
    if (r2 > T(0.0)) L += p[5] * sqrt(r2);
    pixel[0] = p[7] + L * dx;
    pixel[1] = p[8] + L * dy;
    return true;
  }
};

// ----------------------------------------------------------------- OpenCV --
// OpenCV's rational + tangential + thin-prism model, parameters in mrcal's
// order: fx fy cx cy k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4]]].
//   radial = (1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6)
//   xd = x radial + 2 p1 x y + p2 (r2 + 2x²) + s1 r2 + s2 r4
//   yd = y radial + p1 (r2 + 2y²) + 2 p2 x y + s3 r2 + s4 r4
// Like mrcal and cv2.projectPoints, points with z <= 0 are refused here.
template <int kNumDistortion>
struct OpenCvDistortion {
  // Which optional groups the model has (mrcal's order): k3, the rational
  // denominator k4..k6, the thin prism s1..s4.  Absent groups are skipped at
  // compile time rather than evaluated on zeros: the result is bit-identical
  // (the skipped terms are exact zeros and a division by exactly 1), only
  // cheaper, which matters inside the bundle adjuster's Jacobians.
  static constexpr bool kHasK3 = kNumDistortion >= 5;
  static constexpr bool kHasRational = kNumDistortion >= 8;
  static constexpr bool kHasThinPrism = kNumDistortion >= 12;

  template <typename T>
  void operator()(const T* d, const T& x, const T& y, T* xd, T* yd) const {
    const T r2 = x * x + y * y;
    const T r4 = r2 * r2;
    T radial = T(1.0) + d[0] * r2 + d[1] * r4;
    if constexpr (kHasK3) radial += d[4] * (r4 * r2);
    if constexpr (kHasRational) {
      const T r6 = r4 * r2;
      radial /= T(1.0) + d[5] * r2 + d[6] * r4 + d[7] * r6;
    }
    const T p1 = d[2], p2 = d[3];
    *xd = x * radial + T(2.0) * p1 * x * y + p2 * (r2 + T(2.0) * x * x);
    *yd = y * radial + p1 * (r2 + T(2.0) * y * y) + T(2.0) * p2 * x * y;
    if constexpr (kHasThinPrism) {
      // same association as one expression: ((xd + s1 r2) + s2 r4)
      *xd = *xd + d[8] * r2 + d[9] * r4;
      *yd = *yd + d[10] * r2 + d[11] * r4;
    }
  }

  // The derivatives of (xd, yd) above, written out (projection with gradients needs
  // them for every point; a Jet over x, y and 12 coefficients costs ~3x more):
  //   dxy    (2x2, row major)  d(xd, yd)/d(x, y)
  //   dcoeff (2xN, row major)  d(xd, yd)/d(k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4]]])
  // With num = 1 + k1 r2 + k2 r4 + k3 r6, den = 1 + k4 r2 + k5 r4 + k6 r6:
  //   d radial/d r2 = (num' - radial den') / den,  d r2/d(x, y) = (2x, 2y),
  //   d xd/d k_i = x r^(2i)/den (numerator), -x radial r^(2i)/den (denominator).
  void Jacobians(const double* d, double x, double y, double* dxy, double* dcoeff) const {
    const double r2 = x * x + y * y, r4 = r2 * r2, r6 = r4 * r2;
    double num = 1.0 + d[0] * r2 + d[1] * r4, dnum = d[0] + 2.0 * d[1] * r2;
    if constexpr (kHasK3) num += d[4] * r6, dnum += 3.0 * d[4] * r4;
    double den = 1.0, dden = 0.0;
    if constexpr (kHasRational) {
      den += d[5] * r2 + d[6] * r4 + d[7] * r6;
      dden = d[5] + 2.0 * d[6] * r2 + 3.0 * d[7] * r4;
    }
    const double radial = num / den, dradial = (dnum - radial * dden) / den;
    const double p1 = d[2], p2 = d[3];
    double gx = x * dradial, gy = y * dradial;  // d(xd, yd)/d r2 from radial + thin prism
    if constexpr (kHasThinPrism) gx += d[8] + 2.0 * d[9] * r2, gy += d[10] + 2.0 * d[11] * r2;
    dxy[0] = radial + 2.0 * x * gx + 2.0 * p1 * y + 6.0 * p2 * x;
    dxy[1] = 2.0 * y * gx + 2.0 * p1 * x + 2.0 * p2 * y;
    dxy[2] = 2.0 * x * gy + 2.0 * p1 * x + 2.0 * p2 * y;
    dxy[3] = radial + 2.0 * y * gy + 6.0 * p1 * y + 2.0 * p2 * x;
    double* du = dcoeff;
    double* dv = dcoeff + kNumDistortion;
    const double xd_num = x / den, yd_num = y / den;
    du[0] = xd_num * r2, dv[0] = yd_num * r2;
    du[1] = xd_num * r4, dv[1] = yd_num * r4;
    du[2] = 2.0 * x * y, dv[2] = r2 + 2.0 * y * y;
    du[3] = r2 + 2.0 * x * x, dv[3] = 2.0 * x * y;
    if constexpr (kHasK3) du[4] = xd_num * r6, dv[4] = yd_num * r6;
    if constexpr (kHasRational) {
      const double powers[3] = {r2, r4, r6};
      for (int i = 0; i < 3; ++i)
        du[5 + i] = -xd_num * radial * powers[i], dv[5 + i] = -yd_num * radial * powers[i];
    }
    if constexpr (kHasThinPrism) {
      du[8] = r2, du[9] = r4, du[10] = 0.0, du[11] = 0.0;
      dv[8] = 0.0, dv[9] = 0.0, dv[10] = r2, dv[11] = r4;
    }
  }
};

#define RIGCAL_OPENCV_MODEL(STRUCT, N, NAME, MRCAL, ...)                                    \
  struct STRUCT : detail::NormalizedDistortionModel<STRUCT> {                               \
    static constexpr const char* kName = NAME;                                              \
    static constexpr const char* kDescription =                                             \
        "OpenCV " #N "-coefficient distortion, mrcal parameter order";                      \
    static constexpr const char* kFormula =                                                 \
        "radial = (1 + k1 r2 + k2 r4 + k3 r6)/(1 + k4 r2 + k5 r4 + k6 r6); "                \
        "xd = x*radial + 2p1xy + p2(r2 + 2x^2) + s1 r2 + s2 r4; "                           \
        "yd = y*radial + p1(r2 + 2y^2) + 2p2xy + s3 r2 + s4 r4 (absent terms are 0)";       \
    static constexpr int kNumParams = 4 + N;                                                \
    static constexpr std::array<const char*, kNumParams> kParamNames{"fx", "fy", "cx", "cy", \
                                                                     __VA_ARGS__};           \
    static constexpr ModelCaps kCaps{false, false, DistortionSpace::kNormalized, MRCAL, N,  \
                                     -1, false, "", N == 4 ? "pinhole-radtan" : ""};        \
    template <typename T>                                                                   \
    static void Distort(const T* d, const T& x, const T& y, T* xd, T* yd) {                 \
      OpenCvDistortion<N>{}(d, x, y, xd, yd);                                               \
    }                                                                                       \
    /* analytic d(xd, yd)/d(x, y) (2x2) and /d(coefficients) (2xN), see projection.h */   \
    static void DistortionJacobians(const double* d, double x, double y, double* dxy,      \
                                    double* dcoeff) {                                       \
      OpenCvDistortion<N>{}.Jacobians(d, x, y, dxy, dcoeff);                                \
    }                                                                                       \
  };

RIGCAL_OPENCV_MODEL(OpenCv4, 4, "opencv4", "LENSMODEL_OPENCV4", "k1", "k2", "p1", "p2")
RIGCAL_OPENCV_MODEL(OpenCv5, 5, "opencv5", "LENSMODEL_OPENCV5", "k1", "k2", "p1", "p2", "k3")
RIGCAL_OPENCV_MODEL(OpenCv8, 8, "opencv8", "LENSMODEL_OPENCV8", "k1", "k2", "p1", "p2", "k3",
                    "k4", "k5", "k6")
RIGCAL_OPENCV_MODEL(OpenCv12, 12, "opencv12", "LENSMODEL_OPENCV12", "k1", "k2", "p1", "p2",
                    "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")
#undef RIGCAL_OPENCV_MODEL

}  // namespace rigcal

// The wide-angle and fisheye models (Kannala-Brandt, Mei, double sphere, EUCM,
// stereographic) live in their own header; they are listed below like the others.
#include "fisheye_models.h"
// mrcal's splined stereographic model: its parameter count follows its
// configuration, so it is listed apart (RIGCAL_CONFIGURED_MODELS below).
#include "splined_models.h"

namespace rigcal {

// ------------------------------------------------------------ the one list --
#define RIGCAL_CAMERA_MODELS(X)                                                              \
  X(Pinhole)                                                                                 \
  X(PinholeSkew)                                                                             \
  X(CamcalRadial)                                                                            \
  X(CamcalRadialGap)                                                                         \
  X(CamcalSpecialRadial)                                                                     \
  X(CamcalDecenter)                                                                          \
  X(CamcalThinPrism)                                                                         \
  X(CamcalSecondOrder)                                                                       \
  X(CamcalSecondOrderRadial)                                                                 \
  X(CamcalDecenterThinPrism)                                                                 \
  X(CamcalDecenterRadial)                                                                    \
  X(CamcalThinPrismRadial)                                                                   \
  X(Personnaz)                                                                               \
  X(OpenCv4)                                                                                 \
  X(OpenCv5)                                                                                 \
  X(OpenCv8)                                                                                 \
  X(OpenCv12)                                                                                \
  X(KannalaBrandt)                                                                           \
  X(Mei)                                                                                     \
  X(DoubleSphere)                                                                            \
  X(Eucm)                                                                                    \
  X(Stereographic)

// The configured models: a struct with kName, kDescription, kFormula, kCaps, a
// SplinedConfig-like configuration and kExamples (configurations the registry lists),
// ParamName(config, i), Project(config, params, point, pixel, dpoint, dparams) with
// analytic derivatives and Unproject(config, params, pixel, ray).  Their names carry
// the configuration: "<kName>_<configuration text>".
#define RIGCAL_CONFIGURED_MODELS(X) X(SplinedStereographic)

// ForEachModel(f) calls f(Model{}) for every registered model, in list order.
template <typename F>
void ForEachModel(F&& f) {
#define RIGCAL_CALL(M) f(M{});
  RIGCAL_CAMERA_MODELS(RIGCAL_CALL)
#undef RIGCAL_CALL
}

}  // namespace rigcal
