// Sub-pixel AprilTag corners: a blurred-step model fitted to the pixels along each side.
//
// Why a model fit and not a mid-level crossing of interpolated profiles: a bilinear
// profile across a sharp (box-filtered) edge crosses the mid-level up to ~0.1 px off the
// edge, depending on the edge's sub-pixel phase; on an axis-aligned side every profile has
// the same phase, so the error does not average out along the side (measured: 0.10 px RMS
// at tilt 0, roll 0, no blur, no noise).  Here every pixel centre p in a band along the
// side is a sample of
//     v(p) = b + (w - b) * Phi(d(p) / s),     d(p) = n . (p - c) - rho
// (n the outward unit normal at angle phi, c the side's midpoint, Phi the normal CDF): a
// straight step between black b and white w blurred by a Gaussian of width s (a pixel's box
// footprint adds ~1/12 px^2 to s^2).  (phi, rho, b, w, s) are fitted by Levenberg-Marquardt
// on the raw pixel values: the maximum-likelihood line under Gaussian noise, with no
// interpolation and no phase bias.  The corners are the intersections of adjacent sides'
// lines; the band is re-selected around the fitted lines and the fit repeated.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

#include "levenberg_marquardt.h"

namespace py = pybind11;

namespace rigcal {
namespace {

constexpr int kParams = 5;  // phi, rho, black, white, sigma
constexpr double kMinSigmaPx = 0.1;   // blur beyond the pixel footprint
// A blur wider than the band cannot be told from the band's other structure (a fit
// that slides onto the neighbouring bits or the board's edge): the side is refused.
constexpr double kMaxSigmaBandFraction = 1.0;
constexpr double kMinMaxSigmaPx = 2.0;
constexpr int kMaxLmIterations = 15;
// LM stops when the line moves by less than this at the side's ends (px): far below the
// noise in the final fit; coarse in the fits whose line only places the next band (the
// first iteration).  (The unweighted fit that gives the Huber weights must converge: weights
// from a coarse line moved sharp near-axis-aligned corners by 0.016 px in
// tests/test_apriltag_refine.py.)
constexpr double kConvergedPx = 1e-3;
constexpr double kCoarseConvergedPx = 0.02;
constexpr int kMinBandPixels = 12;

struct Sample {
  double x, y, value;
};

struct Image {
  const uint8_t* data;
  int width, height;
  py::ssize_t stride;
  double at(int x, int y) const { return data[y * stride + x]; }
};

struct EdgeFit {
  double phi = 0, rho = 0, black = 0, white = 0, sigma = 1;
  double cx = 0, cy = 0;  // reference point of rho
  double rms = 0;         // residual RMS (grey levels)
  bool ok = false;
};

struct BandGeometry {
  double inner, outer;   // reach inside the black square / into the white surround (px)
  double end_margin;     // length left out at each end of a side (px)
};

// Pixels whose centre lies in the band [-inner, outer] across side a->b, away from its ends.
std::vector<Sample> BandSamples(const Image& im, const double a[2], const double b[2],
                                const BandGeometry& band) {
  std::vector<Sample> out;
  const double dx = b[0] - a[0], dy = b[1] - a[1];
  const double length = std::hypot(dx, dy);
  if (!(length > 2 * band.end_margin + 1.0)) return out;
  const double ux = dx / length, uy = dy / length;
  const double nx = uy, ny = -ux;  // outward for a clockwise-on-screen quad (y down)
  double xmin = 1e300, xmax = -1e300, ymin = 1e300, ymax = -1e300;
  for (double t : {band.end_margin, length - band.end_margin})
    for (double d : {-band.inner, band.outer}) {
      const double x = a[0] + t * ux + d * nx, y = a[1] + t * uy + d * ny;
      xmin = std::min(xmin, x), xmax = std::max(xmax, x);
      ymin = std::min(ymin, y), ymax = std::max(ymax, y);
    }
  const int x0 = std::max(0, static_cast<int>(std::floor(xmin)));
  const int x1 = std::min(im.width - 1, static_cast<int>(std::ceil(xmax)));
  const int y0 = std::max(0, static_cast<int>(std::floor(ymin)));
  const int y1 = std::min(im.height - 1, static_cast<int>(std::ceil(ymax)));
  for (int y = y0; y <= y1; ++y)
    for (int x = x0; x <= x1; ++x) {
      const double px = x - a[0], py = y - a[1];
      const double t = px * ux + py * uy, d = px * nx + py * ny;
      if (t >= band.end_margin && t <= length - band.end_margin && d >= -band.inner &&
          d <= band.outer)
        out.push_back({static_cast<double>(x), static_cast<double>(y), im.at(x, y)});
    }
  return out;
}

double NormalPdf(double z) { return 0.3989422804014327 * std::exp(-0.5 * z * z); }
// Normal CDF from its pdf: Abramowitz & Stegun 26.2.17 (|error| < 7.5e-8, i.e. < 2e-5 grey
// levels at full contrast), so that one exp gives both Phi and phi.
double NormalCdfFromPdf(double z, double pdf) {
  const double t = 1.0 / (1.0 + 0.2316419 * std::abs(z));
  const double poly =
      t * (0.319381530 + t * (-0.356563782 + t * (1.781477937 + t * (-1.821255978 +
                                                                     t * 1.330274429))));
  const double tail = pdf * poly;
  return z >= 0 ? 1.0 - tail : tail;
}
double NormalCdf(double z) { return NormalCdfFromPdf(z, NormalPdf(z)); }
double NormalPdfCdf(double z, double* cdf) {
  const double pdf = NormalPdf(z);
  *cdf = NormalCdfFromPdf(z, pdf);
  return pdf;
}
// (G(z) = z Phi + phi and H(z) = ((z^2 + 1) Phi + z phi) / 2 are Phi's first and second
// antiderivatives, used in PixelFraction.)

// Fraction of white seen by a unit square pixel whose centre is at signed distance d from a
// straight step edge blurred by a Gaussian sigma; n = (nx, ny) the edge's unit normal.
// The pixel's box, projected on the normal, is the convolution of two boxes of widths |nx|
// and |ny|, so the fraction is the Gaussian-blurred step convolved with both boxes, in
// closed form through the antiderivatives above (F(x) = s^2 H(x / s)):
//   E(d) = [F(d + p) - F(d + q) - F(d - q) + F(d - p)] / (|nx| |ny|),
//   p = (|nx| + |ny|) / 2, q = (|nx| - |ny|) / 2.
// Returns E and its derivatives dE/dd and dE/dsigma.  Below a 0.05 width the narrower box
// is dropped (its variance, < 2e-4 px^2, is negligible) to avoid the cancellation.
struct PixelStep {
  double value, d_dist, d_sigma;
};
// Once the blur dominates the pixel's box footprint, the box (variance (nx^2 + ny^2) / 12 =
// 1/12 px^2 across any edge) is folded into one Gaussian of variance sigma^2 + 1/12: one exp
// instead of four.  Both models are even in d, so their mismatch (at most 2.1e-3 of the
// contrast at sigma = 0.5, 4e-4 at 0.8, 4e-5 at 1.5 over all edge angles, by numerical
// integration over the pixel) shifts no edge to first order.  Corners and blur on both sides
// of the switch: test_blur_is_recovered_and_corners_stay_unbiased (0.4..2.5 px).
constexpr double kGaussianModelMinSigmaPx = 0.5;
constexpr double kBoxVariancePx2 = 1.0 / 12.0;
PixelStep PixelFraction(double d, double sigma, double nx, double ny) {
  double a = std::abs(nx), c = std::abs(ny);
  if (a < c) std::swap(a, c);
  // Beyond 7 sigmas past the footprint the fraction is 0 or 1 to 1e-12: skip the erfc's.
  const double reach = 0.5 * (a + c) + 7.0 * sigma;
  if (d >= reach) return {1.0, 0.0, 0.0};
  if (d <= -reach) return {0.0, 0.0, 0.0};
  if (c < 0.05) {  // one box of width a: [G-ish(d + a/2) - (d - a/2)] / a with F1 = s G(x/s)
    const double h = 0.5 * a;
    const double zp = (d + h) / sigma, zm = (d - h) / sigma;
    double cp, cm;
    const double pp = NormalPdfCdf(zp, &cp), pm = NormalPdfCdf(zm, &cm);
    const double value = sigma * ((zp * cp + pp) - (zm * cm + pm)) / a;
    const double d_dist = (cp - cm) / a;
    // d/ds [s G(x/s)] = G(x/s) - (x/s) Phi(x/s) = phi(x/s)
    const double d_sigma = (pp - pm) / a;
    return {value, d_dist, d_sigma};
  }
  const double p = 0.5 * (a + c), q = 0.5 * (a - c);
  const double xs[4] = {d + p, d + q, d - q, d - p};
  const double sign[4] = {1, -1, -1, 1};
  double value = 0, d_dist = 0, d_sigma = 0;
  for (int i = 0; i < 4; ++i) {
    const double z = xs[i] / sigma;
    double cdf;
    const double pdf = NormalPdfCdf(z, &cdf);
    const double G = z * cdf + pdf, H = 0.5 * ((z * z + 1) * cdf + z * pdf);
    value += sign[i] * sigma * sigma * H;
    d_dist += sign[i] * sigma * G;
    d_sigma += sign[i] * (2 * sigma * H - xs[i] * G);
  }
  const double area = a * c;
  return {value / area, d_dist / area, d_sigma / area};
}

// Gauss-Newton normal equations J^T W J (upper triangle filled by Cost, JointCost: contiguous
// in Eigen's column-major order, so the accumulation vectorizes) and J^T W r.
template <int N>
struct NormalEquations {
  lm::Matrix<N> A = lm::Matrix<N>::Zero();
  lm::Vector<N> g = lm::Vector<N>::Zero();
};

// One pixel's model value and its derivatives, for the fixed (sigma, normal) of one
// evaluation: the Gaussian form's width is computed once per evaluation, not per pixel.
struct StepModel {
  double sigma, nx, ny;
  bool gaussian;
  double s_eff, d_sigma_scale;  // gaussian: sqrt(sigma^2 + 1/12), sigma / s_eff^2
  StepModel(double sigma_, double nx_, double ny_)
      : sigma(sigma_), nx(nx_), ny(ny_), gaussian(sigma_ >= kGaussianModelMinSigmaPx) {
    s_eff = std::sqrt(sigma * sigma + kBoxVariancePx2);
    d_sigma_scale = sigma / (s_eff * s_eff);
  }
  PixelStep operator()(double d) const {
    if (!gaussian) return PixelFraction(d, sigma, nx, ny);
    const double z = d / s_eff;
    if (z >= 8.0) return {1.0, 0.0, 0.0};
    if (z <= -8.0) return {0.0, 0.0, 0.0};
    double cdf;
    const double pdf = NormalPdfCdf(z, &cdf);
    return {cdf, pdf / s_eff, -pdf * z * d_sigma_scale};  // dz/dsigma = -z sigma / s_eff^2
  }
};

// Weighted cost sum w (model - value)^2 at p; with `normal`, also its normal equations;
// with `residuals`, the unweighted residuals.
double Cost(const std::vector<Sample>& s, const std::vector<double>& weight,
            const double p[kParams], double cx, double cy, NormalEquations<kParams>* normal,
            std::vector<double>* residuals = nullptr) {
  const double c = std::cos(p[0]), sn = std::sin(p[0]);
  const StepModel model(p[4], c, sn);
  const double contrast = p[3] - p[2];
  double cost = 0;
  if (normal) *normal = NormalEquations<kParams>{};
  for (size_t i = 0; i < s.size(); ++i) {
    const double px = s[i].x - cx, py = s[i].y - cy;
    const double d = c * px + sn * py - p[1];
    const PixelStep e = model(d);
    const double res = p[2] + contrast * e.value - s[i].value;
    const double w = weight[i];
    cost += w * res * res;
    if (residuals) (*residuals)[i] = res;
    if (normal) {
      const double g = contrast * e.d_dist;  // d model / d d
      const double J[kParams] = {g * (-sn * px + c * py), -g, 1.0 - e.value, e.value,
                                 contrast * e.d_sigma};
      for (int j = 0; j < kParams; ++j) {
        const double wj = w * J[j];
        normal->g[j] += wj * res;
        for (int k = 0; k <= j; ++k) normal->A(k, j) += wj * J[k];
      }
    }
  }
  return cost;
}

// Huber weights (k = kHuberSigmas robust sigmas) of the residuals at p.
constexpr double kHuberSigmas = 2.0;
std::vector<double> HuberWeights(const std::vector<Sample>& s, const double p[kParams],
                                 double cx, double cy) {
  std::vector<double> ones(s.size(), 1.0), r(s.size());
  Cost(s, ones, p, cx, cy, nullptr, &r);
  std::vector<double> absr(s.size());
  for (size_t i = 0; i < s.size(); ++i) absr[i] = std::abs(r[i]);
  std::nth_element(absr.begin(), absr.begin() + absr.size() / 2, absr.end());
  const double k = kHuberSigmas * std::max(1.4826 * absr[absr.size() / 2], 0.5);
  for (size_t i = 0; i < s.size(); ++i) ones[i] = std::abs(r[i]) <= k ? 1.0 : k / std::abs(r[i]);
  return ones;
}

// Levenberg-Marquardt on the weighted residuals, from p (updated); returns the cost.
double Minimize(const std::vector<Sample>& s, const std::vector<double>& weight,
                double p[kParams], double cx, double cy, double length, double max_sigma,
                double converged_px);

// robust: a second, Huber-weighted fit from the first (used in the last iteration only).
// previous: this side's fit in the previous iteration (its levels and blur start this one).
// converged_px: LM's stopping step (kConvergedPx or kCoarseConvergedPx).
EdgeFit FitEdge(const std::vector<Sample>& s, const double a[2], const double b[2],
               double max_sigma, bool robust, double converged_px, const EdgeFit& previous) {
  EdgeFit fit;
  if (static_cast<int>(s.size()) < kMinBandPixels) return fit;
  fit.cx = 0.5 * (a[0] + b[0]);
  fit.cy = 0.5 * (a[1] + b[1]);
  const double dx = b[0] - a[0], dy = b[1] - a[1], length = std::hypot(dx, dy);
  std::vector<double> values(s.size());
  for (size_t i = 0; i < s.size(); ++i) values[i] = s[i].value;
  std::sort(values.begin(), values.end());
  double p[kParams] = {std::atan2(-dx / length, dy / length), 0.0,
                       values[values.size() / 10], values[values.size() * 9 / 10], 1.0};
  if (previous.ok) p[2] = previous.black, p[3] = previous.white, p[4] = std::min(previous.sigma, max_sigma);
  std::vector<double> weight(s.size(), 1.0);
  double cost = Minimize(s, weight, p, fit.cx, fit.cy, length, max_sigma, converged_px);
  if (robust) {
    weight = HuberWeights(s, p, fit.cx, fit.cy);
    cost = Minimize(s, weight, p, fit.cx, fit.cy, length, max_sigma, converged_px);
  }
  fit.phi = p[0], fit.rho = p[1], fit.black = p[2], fit.white = p[3], fit.sigma = p[4];
  double wsum = 0;
  for (double w : weight) wsum += w;
  fit.rms = std::sqrt(cost / wsum);
  fit.ok = std::isfinite(cost) && fit.white > fit.black && fit.sigma < 0.999 * max_sigma;
  return fit;
}

// A step fit (one side, or a tag's four sides) as a problem of lm::Minimize: parameters p
// (updated), the last one the blur, kept in [kMinSigmaPx, max_sigma].  cost(p, normal): the
// weighted cost at p and, with normal, its normal equations in the same pass (so a trial's
// are kept for the linearization if it is accepted); moved(step): how far the step moves
// the fitted lines at the sides' ends (px), which below converged_px ends the fit unevaluated.
template <int N, class CostFn, class MovedFn>
class StepProblem {
 public:
  StepProblem(double* p, double max_sigma, double converged_px, CostFn cost, MovedFn moved)
      : p_(p), max_sigma_(max_sigma), converged_px_(converged_px), cost_fn_(cost),
        moved_(moved) {
    cost_ = cost_fn_(p_, &normal_);
  }
  double Linearize(lm::Matrix<N>* A, lm::Vector<N>* g) const {
    *A = normal_.A.template selfadjointView<Eigen::Upper>();
    *g = normal_.g;
    return cost_;
  }
  lm::Verdict Judge(const lm::Vector<N>& step, int) const {
    return moved_(step) < converged_px_ ? lm::Verdict::kConverged : lm::Verdict::kEvaluate;
  }
  double Try(const lm::Vector<N>& step) {
    for (int j = 0; j < N; ++j) trial_[j] = p_[j] + step[j];
    trial_[N - 1] = std::clamp(trial_[N - 1], kMinSigmaPx, max_sigma_);
    trial_cost_ = cost_fn_(trial_, &trial_normal_);
    return trial_cost_;
  }
  bool Accept(int) {
    std::copy(trial_, trial_ + N, p_);
    normal_ = trial_normal_;
    cost_ = trial_cost_;
    return false;
  }
  void Take(const lm::Vector<N>&) {}  // never called: every step is evaluated

 private:
  double* p_;
  double max_sigma_, converged_px_;
  CostFn cost_fn_;
  MovedFn moved_;
  NormalEquations<N> normal_, trial_normal_;
  double cost_, trial_cost_ = 0, trial_[N];
};

template <int N, class CostFn, class MovedFn>
double MinimizeSteps(double* p, double max_sigma, double converged_px, CostFn cost,
                     MovedFn moved) {
  StepProblem<N, CostFn, MovedFn> problem(p, max_sigma, converged_px, cost, moved);
  // lm's default schedule, Cholesky: the damped normal matrix of sides with contrast is
  // positive definite (a failed solve raises the damping).
  lm::Schedule schedule;
  schedule.max_iterations = kMaxLmIterations;
  return lm::Minimize<N>(problem, schedule).cost;
}

double Minimize(const std::vector<Sample>& s, const std::vector<double>& weight,
                double p[kParams], double cx, double cy, double length, double max_sigma,
                double converged_px) {
  return MinimizeSteps<kParams>(
      p, max_sigma, converged_px,
      [&](const double* q, NormalEquations<kParams>* normal) {
        return Cost(s, weight, q, cx, cy, normal);
      },
      [&](const lm::Vector<kParams>& step) {  // phi turns the line about the side's midpoint
        return std::abs(step[1]) + 0.5 * std::abs(step[0]) * length;
      });
}

// ---- joint fit of a tag's four sides with a shared blur
//
// On steep views the bands across the foreshortened sides are only ~2 px deep on each side
// of the edge while the blur is 1-1.5 px: the blur cannot be told apart from the levels
// there, and the data bits a band's depth inside bias both.  The optical blur is the same
// on all four sides of a tag, so it is fitted once per tag (the well-sampled sides determine
// it): parameters (phi_k, rho_k, black_k, white_k) k = 0..3, then sigma.  (Sharing black and
// white too was measured on rig/bench_tags.py's renders: better at 0 deg, 0.134 -> 0.142 px
// worse at 60 deg with 2-bit borders; the levels also vary with shading, so they stay per
// side.)
constexpr int kJointParams = 17;
constexpr int kSigmaIndex = 16;
static_assert(kSigmaIndex == kJointParams - 1, "StepProblem clamps the last parameter");
int BlackIndex(int k) { return 4 * k + 2; }
int WhiteIndex(int k) { return 4 * k + 3; }

struct SideData {
  std::vector<Sample> samples;
  std::vector<double> weight;
  double cx, cy, length;
};

double JointCost(const std::array<SideData, 4>& sides, const double p[kJointParams],
                 NormalEquations<kJointParams>* normal) {
  const double sigma = p[kSigmaIndex];
  double cost = 0;
  if (normal) *normal = NormalEquations<kJointParams>{};
  for (int k = 0; k < 4; ++k) {
    const SideData& side = sides[k];
    const double c = std::cos(p[4 * k]), sn = std::sin(p[4 * k]);
    const StepModel model(sigma, c, sn);
    const double black = p[BlackIndex(k)], contrast = p[WhiteIndex(k)] - black;
    const int index[5] = {4 * k, 4 * k + 1, BlackIndex(k), WhiteIndex(k), kSigmaIndex};
    for (size_t i = 0; i < side.samples.size(); ++i) {
      const Sample& q = side.samples[i];
      const double px = q.x - side.cx, py = q.y - side.cy;
      const PixelStep e = model(c * px + sn * py - p[4 * k + 1]);
      const double res = black + contrast * e.value - q.value;
      const double w = side.weight[i];
      cost += w * res * res;
      if (!normal) continue;
      const double g = contrast * e.d_dist;
      const double J[5] = {g * (-sn * px + c * py), -g, 1.0 - e.value, e.value,
                           contrast * e.d_sigma};
      for (int j = 0; j < 5; ++j) {
        const double wj = w * J[j];
        normal->g[index[j]] += wj * res;
        for (int m = 0; m <= j; ++m) normal->A(index[m], index[j]) += wj * J[m];
      }
    }
  }
  return cost;
}

// Levenberg-Marquardt on the joint parameters p (updated); returns the cost.
double JointMinimize(const std::array<SideData, 4>& sides, double p[kJointParams],
                     double max_sigma) {
  return MinimizeSteps<kJointParams>(
      p, max_sigma, kConvergedPx,
      [&](const double* q, NormalEquations<kJointParams>* normal) {
        return JointCost(sides, q, normal);
      },
      [&](const lm::Vector<kJointParams>& step) {  // the largest move over the four sides
        double moved = 0;
        for (int k = 0; k < 4; ++k)
          moved = std::max(moved, std::abs(step[4 * k + 1]) +
                                      0.5 * std::abs(step[4 * k]) * sides[k].length);
        return moved;
      });
}

// The four sides' per-side fits `fits` (unweighted, converged) refitted jointly, with the
// Huber weights of the per-side residuals.  Returns false (fits unchanged) if it fails.
bool JointRefit(std::array<SideData, 4>& sides, std::array<EdgeFit, 4>* fits,
                double max_sigma) {
  double p[kJointParams];
  double sigma = 0, total = 0;
  for (int k = 0; k < 4; ++k) {
    const EdgeFit& f = (*fits)[k];
    double fp[kParams] = {f.phi, f.rho, f.black, f.white, f.sigma};
    sides[k].weight = HuberWeights(sides[k].samples, fp, sides[k].cx, sides[k].cy);
    p[4 * k] = f.phi, p[4 * k + 1] = f.rho, p[BlackIndex(k)] = f.black, p[WhiteIndex(k)] = f.white;
    const double n = static_cast<double>(sides[k].samples.size());
    sigma += n * f.sigma, total += n;
  }
  p[kSigmaIndex] = std::min(sigma / total, max_sigma);
  const double cost = JointMinimize(sides, p, max_sigma);
  bool ok = std::isfinite(cost) && p[kSigmaIndex] < 0.999 * max_sigma;
  for (int k = 0; k < 4; ++k) ok = ok && p[WhiteIndex(k)] > p[BlackIndex(k)];
  if (!ok) return false;
  for (int k = 0; k < 4; ++k) {
    EdgeFit& f = (*fits)[k];
    f.phi = p[4 * k], f.rho = p[4 * k + 1];
    f.black = p[BlackIndex(k)], f.white = p[WhiteIndex(k)], f.sigma = p[kSigmaIndex];
    double fp[kParams] = {f.phi, f.rho, f.black, f.white, f.sigma};
    double wsum = 0;
    for (double w : sides[k].weight) wsum += w;
    f.rms = std::sqrt(Cost(sides[k].samples, sides[k].weight, fp, f.cx, f.cy, nullptr) / wsum);
  }
  return true;
}

// Homogeneous line (a, b, c), a x + b y + c = 0, of a fit.
std::array<double, 3> Line(const EdgeFit& f) {
  const double c = std::cos(f.phi), s = std::sin(f.phi);
  return {c, s, -(c * f.cx + s * f.cy + f.rho)};
}

struct TagRefinement {
  double corners[4][2];
  double sigma[4], contrast[4], rms[4];
  bool ok;
};

// Refines one clockwise-on-screen quad (corners[k] -> corners[k+1] is side k).
// first[k] / later[k]: side k's band in the first / later iterations.
// joint: the last iteration fits the four sides with a shared blur (JointRefit).
TagRefinement RefineTag(const Image& im, const double in[4][2], const BandGeometry first[4],
                        const BandGeometry later[4], int iterations, bool joint) {
  TagRefinement out{};
  for (int k = 0; k < 4; ++k) out.corners[k][0] = in[k][0], out.corners[k][1] = in[k][1];
  out.ok = false;
  std::array<EdgeFit, 4> previous{};
  for (int iter = 0; iter < iterations; ++iter) {
    std::array<std::array<double, 3>, 4> lines;
    std::array<EdgeFit, 4> fits;
    std::array<SideData, 4> sides;
    double joint_max_sigma = 1e300;
    const bool last = iter == iterations - 1;
    for (int k = 0; k < 4; ++k) {
      const double* a = out.corners[k];
      const double* b = out.corners[(k + 1) % 4];
      const BandGeometry& band = iter == 0 ? first[k] : later[k];
      const double max_sigma =
          std::max(kMinMaxSigmaPx, kMaxSigmaBandFraction * (band.inner + band.outer));
      // Only the last iteration's lines are returned: the earlier ones, which only place the
      // next band, stop coarsely.  (Fitting them to every other pixel lost 0.006 px RMS at
      // 60 deg in rig/bench_tags.py: the next band's placement matters there.)
      // The last iteration's per-side fits start the joint fit (JointRefit), which weights
      // their residuals robustly.
      sides[k].samples = BandSamples(im, a, b, band);
      const EdgeFit fit = FitEdge(sides[k].samples, a, b, max_sigma, last && !joint,
                                  last ? kConvergedPx : kCoarseConvergedPx, previous[k]);
      fits[k] = fit;
      if (!fit.ok) return out;
      sides[k].cx = fit.cx, sides[k].cy = fit.cy;
      sides[k].length = std::hypot(b[0] - a[0], b[1] - a[1]);
      joint_max_sigma = std::min(joint_max_sigma, max_sigma);
    }
    if (last && joint && !JointRefit(sides, &fits, joint_max_sigma)) return out;
    for (int k = 0; k < 4; ++k) {
      lines[k] = Line(fits[k]);
      out.sigma[k] = fits[k].sigma, out.contrast[k] = fits[k].white - fits[k].black;
      out.rms[k] = fits[k].rms;
    }
    double next[4][2];
    for (int k = 0; k < 4; ++k) {  // corner k = side k-1 x side k
      const auto& l1 = lines[(k + 3) % 4];
      const auto& l2 = lines[k];
      const double w = l1[0] * l2[1] - l1[1] * l2[0];
      if (!(std::abs(w) > 1e-9)) return out;
      next[k][0] = (l1[1] * l2[2] - l1[2] * l2[1]) / w;
      next[k][1] = (l1[2] * l2[0] - l1[0] * l2[2]) / w;
    }
    for (int k = 0; k < 4; ++k) out.corners[k][0] = next[k][0], out.corners[k][1] = next[k][1];
    previous = fits;
  }
  out.ok = true;
  return out;
}

}  // namespace

void BindRefinement(py::module_& m) {
  m.def(
      "refine_quads_by_edge_model",
      [](const py::array_t<uint8_t, py::array::c_style | py::array::forcecast>& image,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& corners,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& inner,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& outer,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& end_margin,
         double initial_error_px, int iterations, bool joint) {
        if (image.ndim() != 2) throw std::invalid_argument("image must be (H, W) uint8");
        if (corners.ndim() != 3 || corners.shape(1) != 4 || corners.shape(2) != 2)
          throw std::invalid_argument("corners must have shape (N, 4, 2)");
        const py::ssize_t n = corners.shape(0);
        for (const auto* a : {&inner, &outer, &end_margin})
          if (a->ndim() != 2 || a->shape(0) != n || a->shape(1) != 4)
            throw std::invalid_argument("inner, outer and end_margin must have shape (N, 4)");
        if (iterations < 1) throw std::invalid_argument("iterations must be >= 1");
        if (!(initial_error_px >= 0)) throw std::invalid_argument("initial_error_px must be >= 0");
        const Image im{image.data(), static_cast<int>(image.shape(1)),
                       static_cast<int>(image.shape(0)), image.strides(0)};
        py::array_t<double> out_corners({n, py::ssize_t{4}, py::ssize_t{2}});
        py::array_t<double> sigma({n, py::ssize_t{4}}), contrast({n, py::ssize_t{4}}),
            rms({n, py::ssize_t{4}});
        py::array_t<bool> ok(n);
        const double* c = corners.data();
        const double *in = inner.data(), *ou = outer.data(), *em = end_margin.data();
        double* oc = out_corners.mutable_data();
        double *os = sigma.mutable_data(), *ot = contrast.mutable_data(),
               *orr = rms.mutable_data();
        bool* ook = ok.mutable_data();
        {
          py::gil_scoped_release release;
          for (py::ssize_t i = 0; i < n; ++i) {
            double quad[4][2];
            for (int k = 0; k < 4; ++k)
              quad[k][0] = c[i * 8 + 2 * k], quad[k][1] = c[i * 8 + 2 * k + 1];
            BandGeometry first[4], later[4];
            for (int k = 0; k < 4; ++k) {
              const py::ssize_t j = i * 4 + k;
              first[k] = {in[j] + initial_error_px, ou[j] + initial_error_px,
                          em[j] + initial_error_px};
              later[k] = {in[j], ou[j], em[j]};
            }
            const TagRefinement t = RefineTag(im, quad, first, later, iterations, joint);
            for (int k = 0; k < 4; ++k) {
              oc[i * 8 + 2 * k] = t.corners[k][0], oc[i * 8 + 2 * k + 1] = t.corners[k][1];
              os[i * 4 + k] = t.sigma[k], ot[i * 4 + k] = t.contrast[k], orr[i * 4 + k] = t.rms[k];
            }
            ook[i] = t.ok;
          }
        }
        return py::make_tuple(out_corners, ok, sigma, contrast, rms);
      },
      py::arg("image"), py::arg("corners"), py::arg("inner"), py::arg("outer"),
      py::arg("end_margin"), py::arg("initial_error_px"), py::arg("iterations"),
      py::kw_only(), py::arg("joint") = true,
      "Blurred-step line fits along each side of clockwise-on-screen quads.\n"
      "image (H, W) uint8; corners (N, 4, 2); inner, outer, end_margin (N, 4): side k's band\n"
      "(side k runs from corner k to k+1) reach inside, outside and left out at each side's ends (px); the first iteration widens all three\n"
      "by initial_error_px; joint: the last iteration fits one blur for all four sides.\n"
      "Returns (corners (N, 4, 2), ok (N,), sigma (N, 4) px,\n"
      "contrast (N, 4) grey levels, rms (N, 4) residual grey levels); releases the GIL.");
}

}  // namespace rigcal
