// rigcal.targets._edges: the blurred-ellipse intensity fit of targets.ellipse
// (fit_intensity_batch), one ellipse after another in C++ (the numpy form spends ~70 ms
// per 1280x1024 image on its per-pixel arrays; this loop ~5 ms).
//
// Model of pixel p of ellipse k: I(p) = (1 + g . (p - c0) / a0) (in + (out - in)
// Phi(s(p) / sigma)), s the signed Sampson distance to the ellipse (positive outside),
// Phi the standard normal CDF, g a shading gain linear across the disk (c0, a0: the
// starting centre and major axis). Unknowns per ellipse: (cx, cy, a, b, theta, sigma,
// in, out, gx, gy); Gauss–Newton from the edge fit (lm::Minimize). Same formulas as targets/ellipse.py (_sampson, fit_intensity_batch): the
// Python version is the reference the tests compare against.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <Eigen/Dense>

#include "levenberg_marquardt.h"

#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>
#include <tuple>
#include <vector>
#include <algorithm>

namespace py = pybind11;
namespace lm = rigcal::lm;

namespace {

constexpr double kInvSqrt2Pi = 0.3989422804014327;
constexpr int kUnknowns = 10;   // ellipse (5), sigma, in, out, shading gain (2)
using Vector = Eigen::Matrix<double, kUnknowns, 1>;
using Matrix = Eigen::Matrix<double, kUnknowns, kUnknowns>;

struct Sampson {
  double r;        // signed Sampson distance, pixels
  double J[5];     // dr / d(cx, cy, a, b, theta)
};

// Per-ellipse constants of the Sampson distance (computed once per ellipse and step).
struct Frame {
  double cx, cy, c, s, ia, ib, ia2, ib2, ia4, ib4;
  explicit Frame(const double* e)
      : cx(e[0]), cy(e[1]), c(std::cos(e[4])), s(std::sin(e[4])), ia(1 / e[2]), ib(1 / e[3]),
        ia2(ia * ia), ib2(ib * ib), ia4(ia2 * ia2), ib4(ib2 * ib2) {}
};

// targets.ellipse._sampson for one point: r = f / |grad f|, f = (u/a)^2 + (v/b)^2 - 1,
// (u, v) = R(-theta) (p - c); the Jacobian only when asked (no divisions per point but
// one: this loop is the detector's hot spot).
inline Sampson SampsonOf(double x, double y, const Frame& e, bool jacobian) {
  const double dx = x - e.cx, dy = y - e.cy;
  const double u = e.c * dx + e.s * dy, v = -e.s * dx + e.c * dy;
  const double uu = u * u, vv = v * v;
  const double f = uu * e.ia2 + vv * e.ib2 - 1.0;
  const double root_h = std::max(std::sqrt(uu * e.ia4 + vv * e.ib4), 1e-12);
  const double inv_root_h = 1 / root_h;
  const double ig = 0.5 * inv_root_h;
  Sampson out;
  out.r = f * ig;
  if (!jacobian) return out;
  const double r = out.r;
  const double f_u = 2 * u * e.ia2, f_v = 2 * v * e.ib2;
  const double f_a = -2 * uu * e.ia2 * e.ia, f_b = -2 * vv * e.ib2 * e.ib;
  const double g_u = 2 * u * e.ia4 * inv_root_h, g_v = 2 * v * e.ib4 * inv_root_h;
  const double g_a = -4 * uu * e.ia4 * e.ia * inv_root_h;
  const double g_b = -4 * vv * e.ib4 * e.ib * inv_root_h;
  const double r_u = (f_u - r * g_u) * ig, r_v = (f_v - r * g_v) * ig;
  out.J[0] = -e.c * r_u + e.s * r_v;
  out.J[1] = -e.s * r_u - e.c * r_v;
  out.J[2] = (f_a - r * g_a) * ig;
  out.J[3] = (f_b - r * g_b) * ig;
  out.J[4] = v * r_u - u * r_v;
  return out;
}

// Standard normal CDF from the density phi(z) it shares with the Jacobian (one exp per
// pixel instead of exp + erfc): Zelen & Severo's polynomial (Abramowitz & Stegun 26.2.17),
// |error| < 7.5e-8; targets.ellipse._normal_cdf is the same formula.
inline double NormalCdf(double z, double phi) {
  const double t = 1 / (1 + 0.2316419 * std::abs(z));
  const double tail = phi * t * (0.319381530 + t * (-0.356563782 + t * (1.781477937 +
                      t * (-1.821255978 + t * 1.330274429))));
  return z >= 0 ? 1 - tail : tail;
}

struct Fit {
  double params[5];
  double sigma, in, out, gx = 0, gy = 0, rms;
  double centre_covariance[4] = {NAN, NAN, NAN, NAN};   // (cx, cy) block, px^2, row-major
  bool ok;
};

// One ellipse's pixels as a problem of lm::Minimize: Gauss-Newton (every step taken
// unevaluated, lm::Verdict::kTake) from the edge fit, which is within a few hundredths of a
// pixel, so no damping is needed.  The unknowns are fit->params, sigma, in, out, gx, gy.
class RingProblem {
 public:
  // pixels xy (n, 2) row-major, values (n,); initial: the edge fit (its centre and major
  // axis are the shading's origin and scale).
  RingProblem(const double* xy, const double* values, long n, const double* initial,
              double sigma, Fit* fit)
      : xy_(xy), values_(values), n_(n), start_sigma_(sigma), x0_(initial[0]), y0_(initial[1]),
        inv_a0_(1 / initial[2]), fit_(fit) {}

  double Linearize(Matrix* normal, Vector* gradient) const {
    const Fit& fit = *fit_;
    const Frame frame(fit.params);
    const double contrast = fit.out - fit.in;
    normal->setZero();
    gradient->setZero();
    double cost = 0;
    const double inv_sigma = 1 / fit.sigma;
    for (long p = 0; p < n_; ++p) {
      const double x = xy_[2 * p], y = xy_[2 * p + 1];
      const Sampson d = SampsonOf(x, y, frame, true);
      const double z = d.r * inv_sigma;
      const double phi = std::exp(-0.5 * z * z) * kInvSqrt2Pi;
      const double cdf = NormalCdf(z, phi);
      const double sx = (x - x0_) * inv_a0_, sy = (y - y0_) * inv_a0_;  // shading coordinates
      const double gain = 1 + fit.gx * sx + fit.gy * sy;
      const double radiance = fit.in + contrast * cdf;
      const double residual = gain * radiance - values_[p];
      cost += residual * residual;
      const double slope = gain * contrast * phi * inv_sigma;
      double D[kUnknowns];
      for (int i = 0; i < 5; ++i) D[i] = slope * d.J[i];
      D[5] = -slope * z;
      D[6] = gain * (1 - cdf);
      D[7] = gain * cdf;
      D[8] = radiance * sx;
      D[9] = radiance * sy;
      for (int i = 0; i < kUnknowns; ++i) {   // lower triangle of the normal equations
        for (int j = 0; j <= i; ++j) (*normal)(i, j) += D[i] * D[j];
        (*gradient)[i] += D[i] * residual;
      }
    }
    *normal = normal->selfadjointView<Eigen::Lower>();
    return cost;
  }
  // A step that drove sigma to <= 0 failed the fit: it stops at the next point.
  lm::Verdict Judge(const Vector&, int) const {
    return fit_->ok ? lm::Verdict::kTake : lm::Verdict::kConverged;
  }
  void Take(const Vector& step) {
    Fit& fit = *fit_;
    for (int i = 0; i < 5; ++i) fit.params[i] += step[i];
    fit.sigma += step[5];
    fit.in += step[6];
    fit.out += step[7];
    fit.gx += step[8];
    fit.gy += step[9];
    if (!(fit.sigma > 0)) { fit.ok = false; fit.sigma = start_sigma_; }
  }
  // Never called: every step is taken (kTake).
  double Try(const Vector&) const { return std::numeric_limits<double>::quiet_NaN(); }
  bool Accept(int) const { return true; }

 private:
  const double *xy_, *values_;
  long n_;
  double start_sigma_, x0_, y0_, inv_a0_;
  Fit* fit_;
};

// One ellipse: pixels xy (n, 2) row-major, values (n,); `iterations` Gauss-Newton steps.
Fit FitOne(const double* xy, const double* values, long n, const double* initial,
           double sigma, int iterations) {
  Fit fit;
  for (int i = 0; i < 5; ++i) fit.params[i] = initial[i];
  fit.sigma = sigma;
  fit.ok = n >= 12;
  // starting levels: the means of the pixels well inside and well outside the edge
  {
    const Frame frame(initial);
    double sum_in = 0, sum_out = 0;
    long n_in = 0, n_out = 0;
    for (long p = 0; p < n; ++p) {
      const double r = SampsonOf(xy[2 * p], xy[2 * p + 1], frame, false).r;
      if (r < -0.5 * sigma) { sum_in += values[p]; ++n_in; }
      if (r > 0.5 * sigma) { sum_out += values[p]; ++n_out; }
    }
    fit.in = sum_in / std::max(n_in, 1L);
    fit.out = sum_out / std::max(n_out, 1L);
  }
  if (iterations < 1) {
    fit.rms = 0;
    return fit;
  }
  RingProblem problem(xy, values, n, initial, sigma, &fit);
  if (!fit.ok) {  // too few pixels: the start's residuals only
    Matrix normal;
    Vector gradient;
    fit.rms = std::sqrt(problem.Linearize(&normal, &gradient) / std::max(n, 1L));
    return fit;
  }
  lm::Schedule gauss_newton;
  gauss_newton.initial_lambda = 0;
  gauss_newton.max_attempts = 1;
  gauss_newton.max_iterations = iterations;
  gauss_newton.solver = lm::Solver::kLu;
  const lm::Result<kUnknowns> result = lm::Minimize<kUnknowns>(problem, gauss_newton);
  // a singular system or a non-finite step stops the fit (lm::Status::kStalled)
  if (result.status == lm::Status::kStalled) fit.ok = false;
  // s^2 (D^T D)^-1 at the last linearization: independent pixel noise, so the ML covariance
  const Eigen::FullPivLU<Matrix> lu(result.normal);
  if (lu.isInvertible()) {
    const Matrix covariance = lu.inverse() * (result.cost / std::max(n - kUnknowns, 1L));
    for (int i = 0; i < 4; ++i) fit.centre_covariance[i] = covariance(i / 2, i % 2);
  }
  fit.rms = std::sqrt(result.cost / std::max(n, 1L));
  return fit;
}

// The pixels of grey (h, w) within Sampson distance hw of ellipse e (as
// targets.disks._ring_pixel_sets: row-major), scanned over the bounding box of the
// concentric ellipse scaled by t + sqrt(t^2 + 1), t = (hw + 1) / b, that contains them.
void RingPixels(const float* grey, long h, long w, const double* e, double hw,
                std::vector<double>* xy, std::vector<double>* values) {
  xy->clear();
  values->clear();
  if (!(e[2] > 0 && e[3] > 0 && hw > 0)) return;
  const Frame frame(e);
  const double t = (hw + 1) / e[3];
  const double scale = t + std::sqrt(t * t + 1);
  const double half_x = scale * std::hypot(e[2] * frame.c, e[3] * frame.s);
  const double half_y = scale * std::hypot(e[2] * frame.s, e[3] * frame.c);
  const long x0 = std::max(0L, static_cast<long>(std::ceil(e[0] - half_x)));
  const long x1 = std::min(w - 1, static_cast<long>(std::floor(e[0] + half_x)));
  const long y0 = std::max(0L, static_cast<long>(std::ceil(e[1] - half_y)));
  const long y1 = std::min(h - 1, static_cast<long>(std::floor(e[1] + half_y)));
  for (long y = y0; y <= y1; ++y) {
    for (long x = x0; x <= x1; ++x) {
      const double dx = x - frame.cx, dy = y - frame.cy;
      const double u = frame.c * dx + frame.s * dy, v = -frame.s * dx + frame.c * dy;
      const double f = u * u * frame.ia2 + v * v * frame.ib2 - 1.0;
      const double root_h = std::sqrt(u * u * frame.ia4 + v * v * frame.ib4);
      if (std::abs(f) <= 2 * hw * root_h) {
        xy->push_back(x);
        xy->push_back(y);
        values->push_back(grey[y * w + x]);
      }
    }
  }
}

template <typename T>
const T* Data(const py::array_t<T, py::array::c_style | py::array::forcecast>& a,
              std::initializer_list<long> shape, const char* name) {
  if (a.ndim() != static_cast<long>(shape.size()))
    throw std::invalid_argument(std::string(name) + ": wrong number of dimensions");
  long i = 0;
  for (long want : shape) {
    if (want >= 0 && a.shape(i) != want)
      throw std::invalid_argument(std::string(name) + ": wrong shape");
    ++i;
  }
  return a.data();
}

py::tuple FitIntensity(py::array_t<double, py::array::c_style | py::array::forcecast> pixels,
                       py::array_t<double, py::array::c_style | py::array::forcecast> values,
                       py::array_t<long, py::array::c_style | py::array::forcecast> starts,
                       py::array_t<double, py::array::c_style | py::array::forcecast> initial,
                       double sigma, int iterations) {
  const long n = pixels.ndim() == 2 ? pixels.shape(0) : -1;
  const double* xy = Data(pixels, {n, 2}, "pixels");
  const double* v = Data(values, {n}, "values");
  const long k = starts.ndim() == 1 ? starts.shape(0) - 1 : -1;
  if (k < 0) throw std::invalid_argument("starts: must be (K+1,)");
  const long* st = Data(starts, {k + 1}, "starts");
  const double* init = Data(initial, {k, 5}, "initial");
  if (st[0] != 0 || st[k] != n) throw std::invalid_argument("starts: must run from 0 to N");
  for (long i = 0; i < k; ++i)
    if (st[i + 1] < st[i]) throw std::invalid_argument("starts: must not decrease");
  if (!(sigma > 0)) throw std::invalid_argument("sigma: must be > 0");
  py::array_t<double> params({k, 5L}), blur({k}), levels({k, 2L}), rms({k}), cov({k, 2L, 2L});
  py::array_t<bool> ok({k});
  double *P = params.mutable_data(), *B = blur.mutable_data(), *L = levels.mutable_data(),
         *R = rms.mutable_data(), *V = cov.mutable_data();
  bool* O = ok.mutable_data();
  {
    py::gil_scoped_release release;
    for (long i = 0; i < k; ++i) {
      const Fit fit = FitOne(xy + 2 * st[i], v + st[i], st[i + 1] - st[i], init + 5 * i, sigma,
                             iterations);
      for (int j = 0; j < 5; ++j) P[5 * i + j] = fit.params[j];
      B[i] = fit.sigma;
      L[2 * i] = fit.in;
      L[2 * i + 1] = fit.out;
      R[i] = fit.rms;
      for (int j = 0; j < 4; ++j) V[4 * i + j] = fit.centre_covariance[j];
      O[i] = fit.ok;
    }
  }
  return py::make_tuple(params, blur, levels, rms, ok, cov);
}

py::tuple FitIntensityImage(py::array_t<float, py::array::c_style | py::array::forcecast> grey,
                            py::array_t<double, py::array::c_style | py::array::forcecast> initial,
                            py::array_t<double, py::array::c_style | py::array::forcecast> zones,
                            double sigma, int iterations) {
  if (grey.ndim() != 2) throw std::invalid_argument("grey: must be (H, W)");
  const long h = grey.shape(0), w = grey.shape(1);
  const long k = initial.ndim() == 2 ? initial.shape(0) : -1;
  const double* init = Data(initial, {k, 5}, "initial");
  const double* hw = Data(zones, {k}, "half_widths");
  if (!(sigma > 0)) throw std::invalid_argument("sigma: must be > 0");
  const float* g = grey.data();
  py::array_t<double> params({k, 5L}), blur({k}), levels({k, 2L}), rms({k}), cov({k, 2L, 2L});
  py::array_t<bool> ok({k});
  py::array_t<long> counts({k});
  double *P = params.mutable_data(), *B = blur.mutable_data(), *L = levels.mutable_data(),
         *R = rms.mutable_data(), *V = cov.mutable_data();
  bool* O = ok.mutable_data();
  long* C = counts.mutable_data();
  {
    py::gil_scoped_release release;
    std::vector<double> xy, values;
    for (long i = 0; i < k; ++i) {
      RingPixels(g, h, w, init + 5 * i, hw[i], &xy, &values);
      const long n = static_cast<long>(values.size());
      const Fit fit = FitOne(xy.data(), values.data(), n, init + 5 * i, sigma, iterations);
      for (int j = 0; j < 5; ++j) P[5 * i + j] = fit.params[j];
      B[i] = fit.sigma;
      L[2 * i] = fit.in;
      L[2 * i + 1] = fit.out;
      R[i] = fit.rms;
      for (int j = 0; j < 4; ++j) V[4 * i + j] = fit.centre_covariance[j];
      O[i] = fit.ok;
      C[i] = n;
    }
  }
  return py::make_tuple(params, blur, levels, rms, ok, cov, counts);
}

}  // namespace

PYBIND11_MODULE(_edges, m) {
  m.doc() = "rigcal.targets._edges: per-pixel kernels of the disk detector (targets.ellipse)";
  m.def("fit_intensity", &FitIntensity, py::arg("pixels"), py::arg("values"), py::arg("starts"),
        py::arg("initial"), py::arg("sigma"), py::arg("iterations"),
        "Blurred-ellipse Gauss-Newton fits of K pixel sets: pixels (N, 2), values (N,), "
        "starts (K+1,), initial (K, 5); returns (params (K, 5), sigma (K,), levels (K, 2), "
        "rms (K,), ok (K,) bool, centre covariances (K, 2, 2)), unconverted params (the caller "
        "canonicalises).");
  m.def("fit_intensity_image", &FitIntensityImage, py::arg("grey"), py::arg("initial"),
        py::arg("half_widths"), py::arg("sigma"), py::arg("iterations"),
        "fit_intensity on the ring pixels of each ellipse: grey (H, W) float32, initial "
        "(K, 5), half_widths (K,) Sampson distance; returns fit_intensity's tuple and the "
        "pixel counts (K,).");
}
