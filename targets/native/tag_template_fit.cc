// Whole-tag template fit: AprilTag corners from every pixel of the tag and its surround.
//
// Why: the per-side step fits (apriltag_refine.cc) see a straight edge between two levels.
// Under steep tilt and blur the black border is only 2-3 px wide and the data bits beside it
// lie inside the blur, so the step model is wrong there (0.24 px corner RMS on the
// 60-degree, 1.5 px-blur render of tests/test_apriltag.py); and the bits' own edges, which
// carry most of a tag's geometric information, are not used at all.  Here the tag's code is
// known (its id was decoded, or is predicted by the grid), so the whole printed pattern is
// the model:
//
//   I(q) = b + (w - b) * P(q) + g . q'        (q' = (q - q0) / S, normalized pixel position)
//   P    = T_t * C                            (discrete Gaussian of variance t, separable)
//   C(q) = coverage of pixel q by the white part of the pattern warped by the homography H
//
// C is the pixel's box-integrated pattern: the pixel's footprint, mapped into tag cells by
// the local affine part of H^-1, projects on each tag axis to the exact distribution of u over
// the pixel (u_x X + u_y Y, X and Y uniform on [-1/2, 1/2]: a trapezoid, the convolution of
// boxes of widths |u_x| and |u_y|), and the two axes' overlaps with the cells are multiplied.
// That is exact along every edge; near a cell corner the product errs, evenly under point
// reflection through the corner.  (A box of equal variance instead of the trapezoid, the
// first version, is even about every edge too, but left a worst corner of 0.04-0.066 px on
// the noiseless 60-degree tags of tests/test_tag_template.py; the trapezoid leaves
// 0.016-0.023.)  Blurring the box-integrated image on the pixel grid is the renderer's and a
// camera's order (optics, then the pixel); the aliasing of that sampled blur is damped by
// exp(-2 pi^2 sigma^2) (7e-3 at sigma = 0.5 px, 3e-9 at 1 px) on top of the box's own
// roll-off.  The discrete Gaussian T_t(n) = e^-t I_n(t) (Lindeberg) obeys
// dT/dt = (T(n+1) - 2 T(n) + T(n-1)) / 2 exactly, so dP/dt is half the discrete Laplacian of
// P, and t >= 0 is allowed down to no blur.
//
// Parameters (13): 8 for H (a left-composed update (I + sum theta_k G_k) in normalized image
// coordinates: 2 translations, 4 affine, 2 projective generators, so d q / d theta is a
// polynomial in q' and the Jacobian is -(w - b) S grad P . dq/dtheta), b, w, t, g (2).
// Levenberg-Marquardt on the raw grey levels (no interpolation of the image), Huber-weighted
// after the first iterations.  The corners are H applied to the black square's corners.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <Eigen/Dense>
#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <exception>
#include <limits>
#include <mutex>
#include <stdexcept>
#include <thread>
#include <vector>

#include "levenberg_marquardt.h"

namespace py = pybind11;

namespace rigcal {
namespace {

constexpr int kGeom = 8;  // the homography's parameters come first
constexpr int kParams = 13;
enum : int { kBlack = 8, kWhite = 9, kVariance = 10, kGradX = 11, kGradY = 12 };
using Mat3 = Eigen::Matrix3d;
using Vec = Eigen::Matrix<double, kParams, 1>;
using Mat = Eigen::Matrix<double, kParams, kParams>;

constexpr int kMaxSpan = 8;            // cell intervals one pixel footprint may overlap
constexpr double kMaxVariance = 16.0;  // blur sigma <= 4 px
// The discrete Gaussian is truncated at ceil(3 sigma) px (0.27 % of its mass, renormalized: an
// even change of the kernel's shape, which moves no corner).  Each tap more widens the padded
// box the coverage is computed on by a pixel on every side.
constexpr double kKernelSigmas = 3.0;
constexpr int kRobustAfter = 1;        // unweighted iterations before the Huber weights
constexpr double kHuberSigmas = 3.0;
constexpr int kMaxPatchPixels = 250000;  // refuse absurdly large tags (a wrong quad)
constexpr Eigen::Index kBlock = 256;  // pixels per block of the normal equations (14 kB)

struct Grey {
  const uint8_t* data;
  int width, height;
  py::ssize_t stride;
  double at(int x, int y) const { return data[y * stride + x]; }
};

// The cell intervals of one axis: interval i is [edge i, edge i + 1) with edges -inf, the
// nb boundaries, +inf (i = 0 .. nb).
class CellIntervals {
 public:
  CellIntervals(const double* bounds, int nb) : nb_(nb) {
    const double inf = std::numeric_limits<double>::infinity();
    edges_.assign(1, -inf);
    edges_.insert(edges_.end(), bounds, bounds + nb);
    edges_.push_back(inf);
  }
  int count() const { return nb_ + 1; }
  const double* edges() const { return edges_.data(); }
  // The interval of x by binary search (the first boundary > x).
  int Find(double x) const {
    return static_cast<int>(std::upper_bound(edges_.begin() + 1, edges_.end() - 1, x) -
                            (edges_.begin() + 1));
  }

 private:
  int nb_;
  std::vector<double> edges_;  // -inf, bounds, +inf
};

// The interval [lo, hi) of a point moving along a row of pixels.  The interval changes every
// few pixels, so each pixel finds its interval from its neighbour's with two well-predicted
// comparisons on values held in registers (a binary search per pixel, and then per-call
// lookups of the edges, were a large part of the coverage pass).
struct AxisCell {
  const double* edges;
  int last;  // the last interval (unbounded above)
  int i;
  double lo, hi;
  AxisCell(const CellIntervals& cells, double x)
      : edges(cells.edges()), last(cells.count() - 1), i(cells.Find(x)), lo(edges[i]),
        hi(edges[i + 1]) {}
  void Follow(double x) {  // i stays in [0, last] even for x = +-inf
    while (x >= hi && i < last) lo = hi, hi = edges[++i + 1];
    while (x < lo && i > 0) hi = lo, lo = edges[--i];
  }
  // Whether [x - half, x + half] lies inside the interval (x inside it).
  bool Holds(double x, double half) const { return x - half > lo && x + half < hi; }
};

// The printed pattern around one tag, piecewise constant on a tensor grid of cell intervals.
struct Pattern {
  const CellIntervals* intervals;  // the same on both axes, in tag cells
  const float* values;   // count()^2 albedos in [0, 1], [v interval][u interval]
  double lo, hi;         // pixels whose tag coordinates lie in [lo, hi]^2 are fitted
};

// The distribution of c + p X + q Y (X, Y uniform on [-1/2, 1/2]): the pixel's footprint on
// one tag axis, p = |du/dx| and q = |du/dy|.  Its density is a trapezoid: rising over the
// narrower box's width, flat, falling.
class Trapezoid {
 public:
  Trapezoid(double c, double p, double q)
      : c_(c), wide_(std::max(p, q)), narrow_(std::min(p, q)) {
    if (narrow_ < 1e-6 * wide_) narrow_ = 0;  // a box: its one edge would divide by ~0
    half_ = 0.5 * (wide_ + narrow_);
    flat_ = 0.5 * (wide_ - narrow_);
  }
  double lo() const { return c_ - half_; }
  double hi() const { return c_ + half_; }
  double Cdf(double x) const {
    const double z = x - c_;
    if (z <= -half_) return 0.0;
    if (z >= half_) return 1.0;
    if (z < -flat_) return (z + half_) * (z + half_) / (2 * wide_ * narrow_);
    if (z > flat_) return 1.0 - (half_ - z) * (half_ - z) / (2 * wide_ * narrow_);
    return (z + half_ - 0.5 * narrow_) / wide_;
  }

 private:
  double c_, wide_, narrow_, half_, flat_;
};

// Fractions of the footprint in each cell interval, from interval *first on (the centre's
// interval is `centre`); returns their count, or -1 if more than kMaxSpan.
int Footprint(const AxisCell& centre, const Trapezoid& foot, double frac[kMaxSpan], int* first) {
  const double* edges = centre.edges;
  int i = centre.i;
  const double lo = foot.lo(), hi = foot.hi();
  while (edges[i] > lo) --i;  // edges[0] = -inf ends the walk
  *first = i;
  double prev = 0;
  int n = 0;
  while (true) {
    if (n == kMaxSpan) return -1;
    const double upper = edges[i + 1];  // +inf for the last interval
    if (i == centre.last || upper >= hi) {
      frac[n++] = 1.0 - prev;
      return n;
    }
    const double cdf = foot.Cdf(upper);
    frac[n++] = cdf - prev;
    prev = cdf;
    ++i;
  }
}

// Footprint for the common case of a footprint over at most two intervals (one crossed edge):
// one CDF, no walk; the same fractions as Footprint, which handles the rest.
inline int FootprintFew(const AxisCell& centre, const Trapezoid& foot, double frac[kMaxSpan],
                        int* first) {
  const double* edges = centre.edges;
  const int i = centre.i;
  const double lo = foot.lo(), hi = foot.hi();
  if (centre.lo > lo) {  // crosses the lower edge: intervals i - 1 and i (edges[0] = -inf)
    if (edges[i - 1] <= lo && centre.hi >= hi && centre.lo < hi) {
      const double cdf = foot.Cdf(centre.lo);
      frac[0] = cdf, frac[1] = 1.0 - cdf, *first = i - 1;
      return 2;
    }
  } else if (i == centre.last || centre.hi >= hi) {  // inside interval i
    frac[0] = 1.0, *first = i;
    return 1;
  } else if (i + 1 == centre.last || edges[i + 2] >= hi) {  // crosses the upper edge only
    const double cdf = foot.Cdf(centre.hi);
    frac[0] = cdf, frac[1] = 1.0 - cdf, *first = i;
    return 2;
  }
  return Footprint(centre, foot, frac, first);
}

// Discrete Gaussian e^-t I_n(t), n = 0..radius, normalized over -radius..radius.
std::vector<float> DiscreteGaussian(double t, int radius) {
  std::vector<double> k(radius + 1, 0.0);
  if (t < 1e-12) {
    k[0] = 1.0;
  } else {
    double sum = 0;
    for (int n = 0; n <= radius; ++n) {
      k[n] = std::exp(-t) * std::cyl_bessel_i(static_cast<double>(n), t);
      sum += n == 0 ? k[n] : 2 * k[n];
    }
    for (double& v : k) v /= sum;
  }
  return std::vector<float>(k.begin(), k.end());
}

// Per-pixel quantities of the blurred pattern at the fitted pixels.
struct Primitives {
  std::vector<float> P, Px, Py, Lap;
};

struct RowRange {  // columns [begin, end] of one image row; empty if begin > end
  int begin = std::numeric_limits<int>::max(), end = std::numeric_limits<int>::min();
  bool empty() const { return begin > end; }
  void Add(const RowRange& o) {
    if (!o.empty()) begin = std::min(begin, o.begin), end = std::max(end, o.end);
  }
};

struct Pixels {
  std::vector<int> x, y;
  std::vector<float> xs, ys;    // normalized coordinates q' (see Frame)
  std::vector<float> value;
  std::vector<RowRange> rows;   // the fitted columns of rows y0..y1
  bool runs;                    // each row's fitted pixels are all the columns of its range
  std::vector<RowRange> reach;  // rows y0 - 1 .. y1 + 1: the fitted pixels and the neighbours
                                // their central differences read
  int x0, x1, y0, y1;           // bounding box (inclusive)
};

struct Frame {  // normalized image coordinates q' = (q - centre) / scale
  double cx, cy, scale;
};

// Buffers reused across evaluations and tags (no allocation and zeroing per evaluation).
struct Workspace {
  std::vector<float> cover, rows, blurred;           // C, C blurred along x, then along y
  // A block of rows of the Jacobian and residual, scaled by sqrt(weight) (NormalEquations).
  Eigen::Matrix<float, kBlock, kParams + 1> jacobian_block;
};

// Rows [k - reach, k + reach] of `in` united, widened by `widen` columns; row k of the result
// is row k - reach of `in`.
std::vector<RowRange> Dilate(const std::vector<RowRange>& in, int reach, int widen) {
  const int n = static_cast<int>(in.size());
  std::vector<RowRange> out(n + 2 * reach);
  for (int k = 0; k < n + 2 * reach; ++k) {
    for (int j = std::max(0, k - 2 * reach); j <= std::min(n - 1, k); ++j) out[k].Add(in[j]);
    if (!out[k].empty()) out[k].begin -= widen, out[k].end += widen;
  }
  return out;
}

struct RowBounds {
  double u, v;  // no footprint of the row has a larger half extent on u (v); inf if unknown
};

// Bounds on the footprints' half extents 0.5 (|du/dx| + |du/dy|) (likewise v) over the pixels
// x0..x1 of row y.  du/dx = (g00 - u g20) / h: along the row h is affine and u monotone (h
// keeps its sign), so |g00 - u g20| is largest and |h| smallest at an end.  Inflated well
// beyond rounding, so that a footprint inside a cell with the bound is inside it exactly.
RowBounds HalfExtentBounds(const Mat3& G, int y, int x0, int x1) {
  const double inf = std::numeric_limits<double>::infinity();
  auto at = [&](int row, int x) { return G(row, 0) * x + G(row, 1) * y + G(row, 2); };
  const double a0 = at(0, x0), a1 = at(0, x1), b0 = at(1, x0), b1 = at(1, x1);
  const double h0 = at(2, x0), h1 = at(2, x1);
  if (!(h0 * h1 > 0)) return {inf, inf};
  const double inv = 1.0 / std::min(std::abs(h0), std::abs(h1));
  // w0, w1: the coordinate at the row's ends; gx, gy: its row of G.
  auto bound = [&](double w0, double w1, double gx, double gy) {
    const double ex = std::max(std::abs(gx - w0 * G(2, 0)), std::abs(gx - w1 * G(2, 0)));
    const double ey = std::max(std::abs(gy - w0 * G(2, 1)), std::abs(gy - w1 * G(2, 1)));
    const double half = 0.5 * (ex + ey) * inv;
    return std::isfinite(half) ? half * (1 + 1e-6) + 1e-9 : inf;
  };
  return {bound(a0 / h0, a1 / h1, G(0, 0), G(0, 1)), bound(b0 / h0, b1 / h1, G(1, 0), G(1, 1))};
}

// Coverage C (see the header) of the pixels x0..x1 of row y into out[0 .. x1 - x0]; false if
// a footprint spans more than kMaxSpan intervals.
bool CoverageRow(const Pattern& pat, const Mat3& G, int y, int x0, int x1, float* out) {
  // The homogeneous tag coordinates (a, b, h) = G (x, y, 1) are affine along the row.
  double a = G(0, 0) * x0 + G(0, 1) * y + G(0, 2);
  double b = G(1, 0) * x0 + G(1, 1) * y + G(1, 2);
  double h = G(2, 0) * x0 + G(2, 1) * y + G(2, 2);
  const double g00 = G(0, 0), g01 = G(0, 1), g10 = G(1, 0), g11 = G(1, 1), g20 = G(2, 0),
               g21 = G(2, 1);
  double fu[kMaxSpan], fv[kMaxSpan];
  const int stride = pat.intervals->count();
  AxisCell cu(*pat.intervals, a / h), cv(*pat.intervals, b / h);
  const RowBounds bound = HalfExtentBounds(G, y, x0, x1);
  for (int x = x0; x <= x1; ++x, a += g00, b += g10, h += g20) {
    const double inv = 1.0 / h, u = a * inv, v = b * inv;
    // Inside one cell even with the row's largest footprint: the exact extents are not needed.
    if (cu.Holds(u, bound.u) && cv.Holds(v, bound.v)) {
      out[x - x0] = pat.values[cv.i * stride + cu.i];
      continue;
    }
    // The footprint's extent along u is |du/dx| + |du/dy| (likewise v).
    const double ax = std::abs(inv), ux = std::abs(g00 - u * g20) * ax,
                 uy = std::abs(g01 - u * g21) * ax;
    const double vx = std::abs(g10 - v * g20) * ax, vy = std::abs(g11 - v * g21) * ax;
    // A footprint inside the previous pixel's interval needs no tracking (its centre is there).
    const double half_u = 0.5 * (ux + uy), half_v = 0.5 * (vx + vy);
    bool inside_u = cu.Holds(u, half_u), inside_v = cv.Holds(v, half_v);
    if (!inside_u) cu.Follow(u), inside_u = cu.Holds(u, half_u);
    if (!inside_v) cv.Follow(v), inside_v = cv.Holds(v, half_v);
    // Most footprints lie inside one cell on both axes: the cell's albedo.
    if (inside_u && inside_v) {
      out[x - x0] = pat.values[cv.i * stride + cu.i];
      continue;
    }
    int iu = cu.i, iv = cv.i, nu = 1, nv = 1;
    fu[0] = fv[0] = 1.0;
    if (!inside_u) nu = FootprintFew(cu, Trapezoid(u, ux, uy), fu, &iu);
    if (!inside_v) nv = FootprintFew(cv, Trapezoid(v, vx, vy), fv, &iv);
    if (nu < 0 || nv < 0) return false;
    // Mostly one crossed edge per axis (nu, nv <= 2): sums without loops (a one-interval
    // axis has fraction 1).
    const float* row = pat.values + iv * stride + iu;
    auto row_sum = [&](const float* r) {
      if (nu == 1) return static_cast<double>(r[0]);
      if (nu == 2) return fu[0] * r[0] + fu[1] * r[1];
      double s = 0;
      for (int i = 0; i < nu; ++i) s += fu[i] * r[i];
      return s;
    };
    double cover;
    if (nv == 1) {
      cover = row_sum(row);
    } else if (nv == 2) {
      cover = fv[0] * row_sum(row) + fv[1] * row_sum(row + stride);
    } else {
      cover = 0;
      for (int j = 0; j < nv; ++j) cover += fv[j] * row_sum(row + j * stride);
    }
    out[x - x0] = static_cast<float>(cover);
  }
  return true;
}

// One pass of the separable blur: dst[c] = sum_j k[|j|] src[c + j * tap], c = 0 .. n - 1.
// The loop over c is innermost so that it vectorizes.
void Convolve(const float* src, std::ptrdiff_t tap, int n, const std::vector<float>& k,
              float* dst) {
  for (int c = 0; c < n; ++c) dst[c] = k[0] * src[c];
  for (size_t j = 1; j < k.size(); ++j) {
    const float* lo = src - static_cast<std::ptrdiff_t>(j) * tap;
    const float* hi = src + static_cast<std::ptrdiff_t>(j) * tap;
    const float kj = k[j];
    for (int c = 0; c < n; ++c) dst[c] += kj * (lo[c] + hi[c]);
  }
}

// P = m[c], its central differences and its discrete Laplacian at c = 0 .. n - 1 of an image
// row (row stride `stride`).
void Differences(const float* __restrict m, std::ptrdiff_t stride, int n, float* __restrict P,
                 float* __restrict Px, float* __restrict Py, float* __restrict Lap) {
  for (int c = 0; c < n; ++c) {
    const float l = m[c - 1], rr = m[c + 1], up = m[c - stride], dn = m[c + stride];
    P[c] = m[c];
    Px[c] = 0.5f * (rr - l);
    Py[c] = 0.5f * (dn - up);
    Lap[c] = l + rr + up + dn - 4 * m[c];
  }
}

// P, its central differences and its discrete Laplacian at `pixels` for homography H
// (tag cells -> pixels) and blur variance t.  False if a footprint spans too many cells.
bool Evaluate(const Pattern& pat, const Mat3& H, double t, const Pixels& pixels, Workspace* ws,
              Primitives* out) {
  const int radius = std::max(1, static_cast<int>(std::ceil(kKernelSigmas * std::sqrt(t))));
  // C, its x-blur and its blur share the layout of the fitted box padded by the kernel radius
  // and the differences' 1 px.  Only what the fitted pixels reach is computed: a tag at 45
  // degrees fills half of its box.
  const int pad = radius + 1;
  const int bx = pixels.x0 - pad, by = pixels.y0 - pad;
  const int bw = pixels.x1 - pixels.x0 + 1 + 2 * pad, bh = pixels.y1 - pixels.y0 + 1 + 2 * pad;
  const std::vector<RowRange>& blurred_rows = pixels.reach;  // box rows 1 ..
  const std::vector<RowRange> x_blurred_rows = Dilate(blurred_rows, radius, 0);  // box rows 0 ..
  const size_t size = static_cast<size_t>(bw) * bh;
  ws->cover.resize(size), ws->rows.resize(size), ws->blurred.resize(size);
  auto at = [&](std::vector<float>& image, int x, int r) {
    return &image[static_cast<size_t>(r) * bw + (x - bx)];
  };
  const Mat3 G = H.inverse();
  const std::vector<float> k = DiscreteGaussian(t, radius);
  for (int r = 0; r < bh; ++r) {
    const RowRange& cols = x_blurred_rows[r];
    if (cols.empty()) continue;
    if (!CoverageRow(pat, G, by + r, cols.begin - radius, cols.end + radius,
                     at(ws->cover, cols.begin - radius, r)))
      return false;
    Convolve(at(ws->cover, cols.begin, r), 1, cols.end - cols.begin + 1, k,
             at(ws->rows, cols.begin, r));
  }
  for (int m = 0; m < static_cast<int>(blurred_rows.size()); ++m) {
    const RowRange& cols = blurred_rows[m];
    if (cols.empty()) continue;
    Convolve(at(ws->rows, cols.begin, m + radius), bw, cols.end - cols.begin + 1, k,
             at(ws->blurred, cols.begin, m + radius));
  }
  const size_t n = pixels.x.size();
  out->P.resize(n), out->Px.resize(n), out->Py.resize(n), out->Lap.resize(n);
  auto gather = [&](size_t i, int x, int r, int count) {
    Differences(at(ws->blurred, x, r), bw, count, &out->P[i], &out->Px[i], &out->Py[i],
                &out->Lap[i]);
  };
  if (pixels.runs) {  // a row's pixels at once (vectorized)
    size_t i = 0;
    for (size_t k = 0; k < pixels.rows.size(); ++k) {
      const RowRange& cols = pixels.rows[k];
      if (cols.empty()) continue;
      gather(i, cols.begin, static_cast<int>(k) + pad, cols.end - cols.begin + 1);
      i += cols.end - cols.begin + 1;
    }
  } else {
    for (size_t i = 0; i < n; ++i) gather(i, pixels.x[i], pixels.y[i] - by, 1);
  }
  return true;
}

struct Levels {
  double black, white, variance, gx, gy;
};

// Residuals model - image at the fitted pixels (in double: their sum of squares decides the
// LM steps); returns their weighted sum of squares, formed in the same pass as eight
// interleaved partial sums (one chain of additions bounded the pass's time; the sum differs
// from a single chain's by rounding, ~1e-15 relative).  The model's fused multiply-adds are
// spelled out as the compiler contracted the pass this replaced (the same residuals).
__attribute__((optimize("fp-contract=off")))
double Residuals(const Primitives& p, const Pixels& px, const Levels& lv,
                 const std::vector<double>& weight, std::vector<double>* r) {
  constexpr size_t kParts = 8;
  const double kappa = lv.white - lv.black;
  const size_t n = px.x.size();
  r->resize(n);
  auto term = [&](size_t i) {
    const double model =
        std::fma(lv.gy, px.ys[i], std::fma(lv.gx, px.xs[i], std::fma(kappa, p.P[i], lv.black)));
    const double ri = model - px.value[i];
    (*r)[i] = ri;
    return weight[i] * ri * ri;
  };
  double part[kParts] = {};
  size_t i = 0;
  for (; i + kParts <= n; i += kParts)
    for (size_t k = 0; k < kParts; ++k) part[k] += term(i + k);
  for (; i < n; ++i) part[0] += term(i);
  return ((part[0] + part[1]) + (part[2] + part[3])) + ((part[4] + part[5]) + (part[6] + part[7]));
}

// J^T W J (A) and J^T W r (g).  The Jacobian's 13 columns and the residual are formed as
// float arrays scaled by sqrt(w), a block of rows at a time small enough for L1, and the sums
// are dot products of those columns (Eigen's SYRK on the whole n x 13 Jacobian spent about as
// long packing its thin columns as multiplying them).  Float sums over a few hundred pixels,
// accumulated in double, are far more accurate than the noise's effect on the solution.
void NormalEquations(const Primitives& p, const Pixels& px, const Frame& f, const Levels& lv,
                     const std::vector<double>& residual, const Eigen::ArrayXf& sqrt_weight,
                     Workspace* ws, Mat* A, Vec* g) {
  constexpr int kResidual = kParams;    // the block's last column
  const Eigen::Index n = static_cast<Eigen::Index>(px.x.size());
  const float kappa = static_cast<float>(lv.white - lv.black);
  const float s = -kappa * static_cast<float>(f.scale);  // d model / d q' = -(w - b) S grad P
  auto& J = ws->jacobian_block;
  A->setZero(), g->setZero();
  for (Eigen::Index r0 = 0; r0 < n; r0 += kBlock) {
    const Eigen::Index len = std::min(kBlock, n - r0);
    using Column = Eigen::Map<const Eigen::ArrayXf>;
    const Column P(p.P.data() + r0, len), Px(p.Px.data() + r0, len), Py(p.Py.data() + r0, len),
        Lap(p.Lap.data() + r0, len), xs(px.xs.data() + r0, len), ys(px.ys.data() + r0, len),
        sw(sqrt_weight.data() + r0, len);
    auto col = [&](int c) { return J.col(c).head(len).array(); };
    col(0) = s * Px * sw;  // gx
    col(1) = s * Py * sw;  // gy
    col(2) = col(0) * xs;
    col(3) = col(0) * ys;
    col(4) = col(1) * xs;
    col(5) = col(1) * ys;
    col(6) = (col(2) + col(5)) * xs;  // radial gx xs + gy ys
    col(7) = (col(2) + col(5)) * ys;
    col(kBlack) = (1.0f - P) * sw;
    col(kWhite) = P * sw;
    col(kVariance) = (0.5f * kappa) * Lap * sw;
    col(kGradX) = xs * sw;
    col(kGradY) = ys * sw;
    col(kResidual) = Eigen::Map<const Eigen::ArrayXd>(residual.data() + r0, len).cast<float>() * sw;
    for (int a = 0; a < kParams; ++a) {
      const auto ca = J.col(a).head(len);
      for (int b = 0; b <= a; ++b) (*A)(a, b) += ca.dot(J.col(b).head(len));
      (*g)(a) += ca.dot(J.col(kResidual).head(len));
    }
  }
  *A = A->selfadjointView<Eigen::Lower>();
}

// Levels b, w, g by linear least squares with P fixed (the start, and after a refresh).
void FitLevels(const Primitives& p, const Pixels& px, Levels* lv) {
  // The design's columns are (1 - P, P, xs, ys): its normal equations from float sums (one
  // pass, vectorizable; a per-pixel 4 x 4 outer product in double showed in the profile).
  using Column = Eigen::Map<const Eigen::ArrayXf>;
  const Eigen::Index n = static_cast<Eigen::Index>(px.x.size());
  const Column P(p.P.data(), n), xs(px.xs.data(), n), ys(px.ys.data(), n), v(px.value.data(), n);
  const Eigen::ArrayXf Q = 1.0f - P;
  Eigen::Matrix4d A;
  A << (Q * Q).sum(), (Q * P).sum(), (Q * xs).sum(), (Q * ys).sum(),  //
      0, (P * P).sum(), (P * xs).sum(), (P * ys).sum(),                //
      0, 0, (xs * xs).sum(), (xs * ys).sum(),                          //
      0, 0, 0, (ys * ys).sum();
  A = A.selfadjointView<Eigen::Upper>();
  const Eigen::Vector4d y((Q * v).sum(), (P * v).sum(), (xs * v).sum(), (ys * v).sum());
  const Eigen::Vector4d s = A.ldlt().solve(y);
  if (s.allFinite()) lv->black = s(0), lv->white = s(1), lv->gx = s(2), lv->gy = s(3);
}

Mat3 Normalizer(const Frame& f) {
  Mat3 N;
  N << 1 / f.scale, 0, -f.cx / f.scale, 0, 1 / f.scale, -f.cy / f.scale, 0, 0, 1;
  return N;
}

Mat3 GeometricUpdate(const double* theta) {
  Mat3 U;
  U << 1 + theta[2], theta[3], theta[0], theta[4], 1 + theta[5], theta[1], -theta[6],
      -theta[7], 1;
  return U;
}

std::array<Eigen::Vector2d, 4> Corners(const Mat3& H, const double tag[4][2]) {
  std::array<Eigen::Vector2d, 4> out;
  for (int k = 0; k < 4; ++k) {
    const Eigen::Vector3d p = H * Eigen::Vector3d(tag[k][0], tag[k][1], 1.0);
    out[k] = p.head<2>() / p(2);
  }
  return out;
}

double MaxShift(const std::array<Eigen::Vector2d, 4>& a, const std::array<Eigen::Vector2d, 4>& b) {
  double m = 0;
  for (int k = 0; k < 4; ++k) m = std::max(m, (a[k] - b[k]).norm());
  return m;
}

// Homography mapping the 4 tag points to the 4 pixels (DLT, h33 = 1).
bool HomographyFrom4(const double tag[4][2], const double img[4][2], Mat3* H) {
  Eigen::Matrix<double, 8, 8> A;
  Eigen::Matrix<double, 8, 1> b;
  for (int k = 0; k < 4; ++k) {
    const double u = tag[k][0], v = tag[k][1], x = img[k][0], y = img[k][1];
    A.row(2 * k) << u, v, 1, 0, 0, 0, -u * x, -v * x;
    A.row(2 * k + 1) << 0, 0, 0, u, v, 1, -u * y, -v * y;
    b(2 * k) = x, b(2 * k + 1) = y;
  }
  const Eigen::Matrix<double, 8, 1> h = A.fullPivLu().solve(b);
  if (!h.allFinite()) return false;
  *H << h(0), h(1), h(2), h(3), h(4), h(5), h(6), h(7), 1.0;
  return true;
}

// Columns first..last of row y enter the selection: their columns, row and grey levels.
void AddPixels(const Grey& im, int first, int last, int y, Pixels* px) {
  const size_t n = px->x.size(), count = last - first + 1;
  px->x.resize(n + count), px->y.resize(n + count, y), px->value.resize(n + count);
  const uint8_t* row = im.data + y * im.stride;
  for (size_t k = 0; k < count; ++k) px->x[n + k] = first + k, px->value[n + k] = row[first + k];
}

// The selection's own test on columns from..to of row y: u = a / h, v = b / h with (a, b, h)
// = G (x, y, 1) accumulated along the row from column x0 (the test that defines the
// selection; SelectRow decides most columns without it).  The row's start is rounded as the
// compiler contracted G(r, 0) * x0 + G(r, 1) * y + G(r, 2) in the per-pixel scan this
// replaced, so that pixel centres on the region's boundary are decided as before.
void ScanRow(const Grey& im, const Pattern& pat, const Mat3& G, int y, int x0, int from, int to,
             Pixels* px) {
  auto start = [&](int r) { return std::fma(G(r, 1), y, G(r, 0) * x0) + G(r, 2); };
  double a = start(0), b = start(1), h = start(2);
  for (int x = x0; x <= to; ++x, a += G(0, 0), b += G(1, 0), h += G(2, 0)) {
    if (x < from) continue;
    const double u = a / h, v = b / h;
    if (u < pat.lo || u > pat.hi || v < pat.lo || v > pat.hi) continue;
    AddPixels(im, x, x, y, px);
  }
}

struct Columns {  // [first, last]; empty if first > last
  int first, last;
  void Intersect(const Columns& o) {
    first = std::max(first, o.first), last = std::min(last, o.last);
  }
};

// The columns x of [x0, x1] with slope * x + offset > margin.
Columns Where(double slope, double offset, double margin, int x0, int x1) {
  const double edge = (margin - offset) / slope;  // x > edge (slope > 0) or x < edge (< 0)
  if (slope > 0) {
    if (!(edge < x1)) return {x1 + 1, x1};
    return {edge < x0 ? x0 : static_cast<int>(std::floor(edge)) + 1, x1};
  }
  if (slope < 0) {
    if (!(edge > x0)) return {x0, x0 - 1};
    return {x0, edge > x1 ? x1 : static_cast<int>(std::ceil(edge)) - 1};
  }
  return offset > margin ? Columns{x0, x1} : Columns{x0, x0 - 1};
}

// The selected pixels of row y, columns x0..x1, in column order.  Where h > 0, u in [lo, hi]
// is a - lo h >= 0 and hi h - a >= 0 (likewise v): four affine functions of x, so the
// selection is an interval of columns (the row's chord of the region's convex image) found
// without a division per pixel.  The scan's rounding (of (a, b, h) accumulated over the row
// and of the quotients) is below 1e-10 of the terms' magnitude S; columns where a function is
// within E = 1e-9 S of 0 (a pixel centre on the region's boundary, as on axis-aligned renders)
// are decided by the scan's own test, so the selection is exactly the scan's.
void SelectRow(const Grey& im, const Pattern& pat, const Mat3& G, int y, int x0, int x1,
               Pixels* px) {
  const double xm = std::max(std::abs(x0), std::abs(x1));
  auto terms = [&](int r) {
    return std::abs(G(r, 0)) * xm + std::abs(G(r, 1) * y) + std::abs(G(r, 2));
  };
  const double extent = std::max(std::abs(pat.lo), std::abs(pat.hi));
  const double S = terms(0) + terms(1) + 2 * extent * terms(2);
  const double E = 1e-9 * S;
  auto at = [&](int r, int x) { return G(r, 0) * x + G(r, 1) * y + G(r, 2); };
  if (!(std::isfinite(S) && pat.lo < pat.hi && at(2, x0) > E && at(2, x1) > E))
    return ScanRow(im, pat, G, y, x0, x0, x1, px);  // h may be <= 0: the scan decides
  // f = c * (G row r - bound * G row 2) . (x, y, 1) >= 0 for the four bounds.
  const struct { int r; double bound, c; } sides[4] = {
      {0, pat.lo, 1}, {0, pat.hi, -1}, {1, pat.lo, 1}, {1, pat.hi, -1}};
  Columns surely{x0, x1}, maybe{x0, x1};
  for (const auto& s : sides) {
    const double slope = s.c * (G(s.r, 0) - s.bound * G(2, 0));
    const double offset = s.c * (G(s.r, 1) * y + G(s.r, 2) - s.bound * (G(2, 1) * y + G(2, 2)));
    surely.Intersect(Where(slope, offset, E, x0, x1));
    maybe.Intersect(Where(slope, offset, -E, x0, x1));
  }
  if (maybe.first > maybe.last) return;
  if (surely.first != maybe.first || surely.last != maybe.last)
    return ScanRow(im, pat, G, y, x0, maybe.first, maybe.last, px);
  AddPixels(im, surely.first, surely.last, y, px);
}

// The image pixels whose tag coordinates under H lie in [lo, hi]^2 (inside the image).
bool SelectPixels(const Grey& im, const Pattern& pat, const Mat3& H, Pixels* px) {
  const double box[4][2] = {{pat.lo, pat.lo}, {pat.hi, pat.lo}, {pat.hi, pat.hi}, {pat.lo, pat.hi}};
  double xmin = 1e300, xmax = -1e300, ymin = 1e300, ymax = -1e300;
  for (const auto& c : box) {
    const Eigen::Vector3d p = H * Eigen::Vector3d(c[0], c[1], 1.0);
    if (!(p(2) > 0)) return false;  // the region crosses the horizon: not a tag
    xmin = std::min(xmin, p(0) / p(2)), xmax = std::max(xmax, p(0) / p(2));
    ymin = std::min(ymin, p(1) / p(2)), ymax = std::max(ymax, p(1) / p(2));
  }
  const int x0 = std::max(0, static_cast<int>(std::floor(xmin)));
  const int x1 = std::min(im.width - 1, static_cast<int>(std::ceil(xmax)));
  const int y0 = std::max(0, static_cast<int>(std::floor(ymin)));
  const int y1 = std::min(im.height - 1, static_cast<int>(std::ceil(ymax)));
  if (x1 < x0 || y1 < y0) return false;
  if (static_cast<double>(x1 - x0 + 1) * (y1 - y0 + 1) > kMaxPatchPixels) return false;
  const Mat3 G = H.inverse();
  px->x.clear(), px->y.clear(), px->value.clear();
  const size_t area = static_cast<size_t>(x1 - x0 + 1) * (y1 - y0 + 1);
  px->x.reserve(area), px->y.reserve(area), px->value.reserve(area);  // no regrowth in the scan
  px->x0 = x1, px->x1 = x0, px->y0 = y1, px->y1 = y0;
  px->rows.clear();
  px->runs = true;
  for (int y = y0; y <= y1; ++y) {
    const size_t before = px->x.size();
    SelectRow(im, pat, G, y, x0, x1, px);
    if (px->x.size() == before) continue;
    px->runs &= static_cast<int>(px->x.size() - before) == px->x.back() - px->x[before] + 1;
    if (px->rows.empty()) px->y0 = y;
    px->rows.resize(y - px->y0 + 1);  // a row between selected ones (none in a convex region)
                                      // stays empty
    px->rows.back() = {px->x[before], px->x.back()};
    px->x0 = std::min(px->x0, px->x[before]), px->x1 = std::max(px->x1, px->x.back());
    px->y1 = y;
  }
  if (px->x.size() < kParams * 4) return false;
  px->reach = Dilate(px->rows, 1, 1);  // the same for every evaluation of the fit
  return true;
}

void Normalize(const Frame& f, Pixels* px) {
  px->xs.resize(px->x.size()), px->ys.resize(px->x.size());
  for (size_t i = 0; i < px->x.size(); ++i)
    px->xs[i] = static_cast<float>((px->x[i] - f.cx) / f.scale),
    px->ys[i] = static_cast<float>((px->y[i] - f.cy) / f.scale);
}

// The (n / 2)-th smallest |r| (what nth_element places there).  Selection within the window
// of values between two quantiles of an even sample: most values are only compared and
// counted, not partitioned; the whole set is partitioned only if the window misses.
double MiddleAbs(const std::vector<double>& r) {
  const size_t n = r.size(), m = n / 2;
  std::vector<double> a(n);
  constexpr size_t kSample = 255, kHalfWindow = 24;  // +-3 standard errors of the sample's median
  if (n >= 4 * kSample) {
    std::array<double, kSample> sample;
    for (size_t k = 0; k < kSample; ++k) sample[k] = std::abs(r[k * n / kSample]);
    // The window's ends: two order statistics of the sample (selected, not sorted).
    const auto lo_at = sample.begin() + (kSample / 2 - kHalfWindow);
    const auto hi_at = sample.begin() + (kSample / 2 + kHalfWindow);
    std::nth_element(sample.begin(), lo_at, sample.end());
    std::nth_element(lo_at + 1, hi_at, sample.end());
    const double lo = *lo_at, hi = *hi_at;
    size_t below = 0, kept = 0;
    for (size_t i = 0; i < n; ++i) {  // branch-free: keep the window's values in a[0 .. kept)
      const double x = std::abs(r[i]);
      a[kept] = x;
      below += x < lo;
      kept += (x >= lo) & (x <= hi);
    }
    if (below <= m && m < below + kept) {
      std::nth_element(a.begin(), a.begin() + (m - below), a.begin() + kept);
      return a[m - below];
    }
  }
  for (size_t i = 0; i < n; ++i) a[i] = std::abs(r[i]);
  std::nth_element(a.begin(), a.begin() + m, a.end());
  return a[m];
}

// The fitted pixels' weights: 1 (least squares) until Huber's replace them.
struct Weights {
  std::vector<double> w;
  Eigen::ArrayXf root;  // sqrt(w) (the normal equations' scaling)
  double sum;
  explicit Weights(size_t n)
      : w(n, 1.0), root(Eigen::ArrayXf::Ones(n)), sum(static_cast<double>(n)) {}
};

// Huber weights for the residuals r, with their roots and sum; returns the weighted sum of
// squares (one pass for all; rounded as Residuals).
__attribute__((optimize("fp-contract=off")))
double SetHuberWeights(const std::vector<double>& r, Weights* wt) {
  const double k = kHuberSigmas * std::max(1.4826 * MiddleAbs(r), 0.5);
  double sum = 0, cost = 0;
  for (size_t i = 0; i < r.size(); ++i) {
    const double w = std::abs(r[i]) <= k ? 1.0 : k / std::abs(r[i]);
    wt->w[i] = w;
    wt->root[i] = static_cast<float>(std::sqrt(w));
    sum += w;
    cost += w * r[i] * r[i];
  }
  wt->sum = sum;
  return cost;
}

// The grey levels' sum of squared deviations from their mean (the squares rounded before the
// sum, as before).  The levels are integers, so their sum is exact in any order: summed as
// integers (vectorized).
__attribute__((optimize("fp-contract=off")))
double GreyScatter(const std::vector<float>& value) {
  int64_t total = 0;
  for (float v : value) total += static_cast<int64_t>(v);
  const double mean = static_cast<double>(total) / value.size();
  double ss = 0;
  for (float v : value) ss += (v - mean) * (v - mean);
  return ss;
}

struct FitOptions {
  double initial_variance;
  int max_iterations;
  double converged_px;
  double unchecked_px;  // a robust step moving no corner this far is taken unevaluated
};

struct FitResult {
  std::array<Eigen::Vector2d, 4> corners;
  Eigen::Matrix<double, 8, 8> covariance = Eigen::Matrix<double, 8, 8>::Constant(NAN);
  double sigma = NAN, contrast = NAN, rms = NAN, explained = NAN;
  int iterations = 0;
  bool ok = false;
};

// d corners / d theta at theta = 0 (8 x 8), for the covariance of the corners.
Eigen::Matrix<double, 8, 8> CornerJacobian(const std::array<Eigen::Vector2d, 4>& corners,
                                           const Frame& f) {
  Eigen::Matrix<double, 8, 8> T;
  for (int k = 0; k < 4; ++k) {
    const double xs = (corners[k](0) - f.cx) / f.scale, ys = (corners[k](1) - f.cy) / f.scale;
    const double dx[8] = {1, 0, xs, ys, 0, 0, xs * xs, xs * ys};
    const double dy[8] = {0, 1, 0, 0, xs, ys, xs * ys, ys * ys};
    for (int j = 0; j < 8; ++j) T(2 * k, j) = f.scale * dx[j], T(2 * k + 1, j) = f.scale * dy[j];
  }
  return T;
}

// One tag's fit as a problem of lm::Minimize: the homography H (updated on the left in
// normalized coordinates, GeometricUpdate) and the levels lv.  A step is judged by how far it
// moves the corners; Huber weights replace unit weights once the first step is taken.
class TemplateProblem {
 public:
  TemplateProblem(const Pattern& pat, const double (*tag)[2], const Pixels& px, const Frame& f,
                  const FitOptions& opt, const Mat3& start_H, const Levels& start_lv,
                  Workspace* ws, Primitives* start_prim)
      : pat_(pat), tag_(tag), px_(px), f_(f), opt_(opt), N_(Normalizer(f)), Ninv_(N_.inverse()),
        ws_(ws), H(start_H), lv(start_lv), weight(px.x.size()) {
    std::swap(prim_, *start_prim);  // the primitives at start_H, start_lv.variance
    cost_ = Residuals(prim_, px_, lv, weight.w, &residual_);
  }
  double Linearize(Mat* A, Vec* g) {
    // The accepted point's linearization is the next iteration's (and the covariance's).
    NormalEquations(prim_, px_, f_, lv, residual_, weight.root, ws_, A, g);
    return cost_;
  }
  lm::Verdict Judge(const Vec& step, int iteration) {
    trial_H_ = Ninv_ * GeometricUpdate(step.data()) * N_ * H;
    const double shift = MaxShift(Corners(H, tag_), Corners(trial_H_, tag_));
    // A step that moves no corner by converged_px is not worth an evaluation: done.
    if (shift < opt_.converged_px) return lm::Verdict::kConverged;
    trial_lv_ = Levels{lv.black + step(kBlack), lv.white + step(kWhite),
                       std::clamp(lv.variance + step(kVariance), 0.0, kMaxVariance),
                       lv.gx + step(kGradX), lv.gy + step(kGradY)};
    // Close to the minimum of the robust cost the Gauss-Newton model is accurate: the step is
    // taken without the evaluation that would check it (which costs as much as an
    // iteration), and the fit ends there (its cost is the model's, lm::PredictedCost).
    if (iteration >= kRobustAfter && shift < opt_.unchecked_px) return lm::Verdict::kTakeLast;
    return lm::Verdict::kEvaluate;
  }
  void Take(const Vec&) { MoveToTrial(); }
  double Try(const Vec&) {
    if (!Evaluate(pat_, trial_H_, trial_lv_.variance, px_, ws_, &trial_prim_))
      return std::numeric_limits<double>::infinity();
    trial_cost_ = Residuals(trial_prim_, px_, trial_lv_, weight.w, &trial_residual_);
    return trial_cost_;
  }
  bool Accept(int iteration) {
    const auto before = Corners(H, tag_);
    MoveToTrial();
    cost_ = trial_cost_;
    std::swap(prim_, trial_prim_), std::swap(residual_, trial_residual_);
    const bool converged = MaxShift(before, Corners(H, tag_)) < opt_.converged_px;
    if (!converged && iteration + 1 == kRobustAfter && iteration + 1 < opt_.max_iterations) {
      // Iteration kRobustAfter starts Huber-weighted: switch now, before linearizing (saves
      // forming the normal equations twice at this point).
      cost_ = SetHuberWeights(residual_, &weight);
    }
    return converged;
  }

 private:
  void MoveToTrial() { H = trial_H_ / trial_H_(2, 2), lv = trial_lv_; }

  const Pattern& pat_;
  const double (*tag_)[2];
  const Pixels& px_;
  const Frame f_;
  const FitOptions& opt_;
  const Mat3 N_, Ninv_;
  Workspace* ws_;
  Primitives prim_, trial_prim_;
  std::vector<double> residual_, trial_residual_;
  double cost_, trial_cost_ = 0;
  Mat3 trial_H_;
  Levels trial_lv_{};

 public:  // the current point
  Mat3 H;
  Levels lv;
  Weights weight;
};

FitResult FitTag(const Grey& im, const Pattern& pat, const double tag[4][2],
                 const double start[4][2], const FitOptions& opt, Workspace* ws) {
  FitResult res;
  Mat3 H;
  for (int k = 0; k < 4; ++k) res.corners[k] = Eigen::Vector2d(start[k][0], start[k][1]);
  if (!HomographyFrom4(tag, start, &H)) return res;
  Pixels px;
  if (!SelectPixels(im, pat, H, &px)) return res;
  const Frame f{0.5 * (px.x0 + px.x1), 0.5 * (px.y0 + px.y1),
                std::max(1.0, 0.5 * std::max(px.x1 - px.x0, px.y1 - px.y0))};
  Normalize(f, &px);
  Levels lv{0, 1, opt.initial_variance, 0, 0};
  Primitives prim;
  if (!Evaluate(pat, H, lv.variance, px, ws, &prim)) return res;
  FitLevels(prim, px, &lv);
  TemplateProblem problem(pat, tag, px, f, opt, H, lv, ws, &prim);
  lm::Schedule schedule;
  schedule.max_iterations = opt.max_iterations;
  schedule.max_attempts = 8;
  schedule.min_lambda = 1e-9;
  schedule.solver = lm::Solver::kLdlt;
  const lm::Result<kParams> fit = lm::Minimize<kParams>(problem, schedule);
  const Mat& A = fit.normal;
  const double cost =
      fit.took_unevaluated_step ? std::max(0.0, lm::PredictedCost(fit)) : fit.cost;
  H = problem.H, lv = problem.lv;
  const Weights& weight = problem.weight;
  res.iterations = fit.iterations;
  res.corners = Corners(H, tag);
  // Covariance of the corners: s^2 (J^T W J)^-1 restricted to the geometry, mapped to corners.
  const double dof = std::max(1.0, static_cast<double>(px.x.size()) - kParams);
  const double s2 = cost / dof;
  const Mat cov = s2 * A.ldlt().solve(Mat::Identity());
  const auto T = CornerJacobian(res.corners, f);
  res.covariance = T * cov.topLeftCorner<kGeom, kGeom>() * T.transpose();
  res.sigma = std::sqrt(lv.variance);
  res.contrast = lv.white - lv.black;
  res.rms = std::sqrt(cost / weight.sum);
  const double ss = GreyScatter(px.value);
  // A featureless patch (no grey-level variance) has nothing to explain: 0, not 1 - 0/0.
  res.explained = ss > 1e-9 * px.value.size() ? 1.0 - cost / ss : 0.0;
  res.ok = std::isfinite(cost) && res.contrast > 0 && lv.variance < kMaxVariance &&
           res.covariance.allFinite();
  return res;
}

// fit(i, workspace) for i = 0 .. n - 1 on up to `threads` threads (this one included), each
// with its own Workspace; the first exception is rethrown here, after every thread joined
// (one escaping a std::thread would terminate the interpreter).
template <typename Fit>
void ForEachInParallel(py::ssize_t n, int threads, const Fit& fit) {
  std::atomic<py::ssize_t> next{0};
  std::exception_ptr error;
  std::mutex error_mutex;
  auto work = [&] {
    Workspace ws;
    try {
      for (py::ssize_t i = next++; i < n; i = next++) fit(i, &ws);
    } catch (...) {
      const std::lock_guard<std::mutex> lock(error_mutex);
      if (!error) error = std::current_exception();
      next = n;  // the others stop at their next tag
    }
  };
  const int helpers = static_cast<int>(std::min<py::ssize_t>(threads, n)) - 1;
  std::vector<std::thread> pool;
  for (int t = 0; t < helpers; ++t) pool.emplace_back(work);
  work();
  for (std::thread& t : pool) t.join();
  if (error) std::rethrow_exception(error);
}

}  // namespace

void BindTemplateFit(py::module_& m) {
  m.def(
      "fit_tag_templates",
      [](const py::array_t<uint8_t, py::array::c_style | py::array::forcecast>& image,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& corners,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& tag_corners,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& bounds,
         const py::array_t<float, py::array::c_style | py::array::forcecast>& values,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& region,
         double initial_sigma, int max_iterations, double converged_px,
         double unchecked_step_px, int threads) {
        if (image.ndim() != 2) throw std::invalid_argument("image must be (H, W) uint8");
        if (corners.ndim() != 3 || corners.shape(1) != 4 || corners.shape(2) != 2)
          throw std::invalid_argument("corners must have shape (N, 4, 2)");
        const py::ssize_t n = corners.shape(0);
        if (tag_corners.ndim() != 2 || tag_corners.shape(0) != 4 || tag_corners.shape(1) != 2)
          throw std::invalid_argument("tag_corners must have shape (4, 2)");
        if (bounds.ndim() != 1 || bounds.shape(0) < 1)
          throw std::invalid_argument("bounds must have shape (B,), B >= 1");
        const py::ssize_t nb = bounds.shape(0);
        for (py::ssize_t i = 1; i < nb; ++i)
          if (!(bounds.at(i) > bounds.at(i - 1)))
            throw std::invalid_argument("bounds must be strictly increasing");
        if (values.ndim() != 3 || values.shape(0) != n || values.shape(1) != nb + 1 ||
            values.shape(2) != nb + 1)
          throw std::invalid_argument("values must have shape (N, B + 1, B + 1)");
        if (region.ndim() != 2 || region.shape(0) != n || region.shape(1) != 2)
          throw std::invalid_argument("region must have shape (N, 2)");
        if (!(initial_sigma >= 0 && initial_sigma <= 4))
          throw std::invalid_argument("initial_sigma must be in [0, 4] px");
        if (max_iterations < 1) throw std::invalid_argument("max_iterations must be >= 1");
        if (!(unchecked_step_px >= 0))
          throw std::invalid_argument("unchecked_step_px must be >= 0");
        if (threads < 1) throw std::invalid_argument("threads must be >= 1");
        const Grey im{image.data(), static_cast<int>(image.shape(1)),
                      static_cast<int>(image.shape(0)), image.strides(0)};
        double tag[4][2];
        for (int k = 0; k < 4; ++k) tag[k][0] = tag_corners.at(k, 0), tag[k][1] = tag_corners.at(k, 1);
        py::array_t<double> out_corners({n, py::ssize_t{4}, py::ssize_t{2}});
        py::array_t<double> covariance({n, py::ssize_t{8}, py::ssize_t{8}});
        py::array_t<double> sigma(n), contrast(n), rms(n), explained(n);
        py::array_t<int> iterations(n);
        py::array_t<bool> ok(n);
        const double* c = corners.data();
        const double* reg = region.data();
        const float* val = values.data();
        auto oc = out_corners.mutable_unchecked<3>();
        auto ov = covariance.mutable_unchecked<3>();
        auto os = sigma.mutable_unchecked<1>(), ot = contrast.mutable_unchecked<1>();
        auto orr = rms.mutable_unchecked<1>(), oe = explained.mutable_unchecked<1>();
        auto oi = iterations.mutable_unchecked<1>();
        auto ook = ok.mutable_unchecked<1>();
        const FitOptions opt{initial_sigma * initial_sigma, max_iterations, converged_px,
                             unchecked_step_px};
        const CellIntervals intervals(bounds.data(), static_cast<int>(nb));
        auto fit_one = [&](py::ssize_t i, Workspace* ws) {
          double start[4][2];
          for (int k = 0; k < 4; ++k)
            start[k][0] = c[i * 8 + 2 * k], start[k][1] = c[i * 8 + 2 * k + 1];
          const Pattern pat{&intervals, val + i * (nb + 1) * (nb + 1), reg[2 * i],
                            reg[2 * i + 1]};
          const FitResult r = FitTag(im, pat, tag, start, opt, ws);
          for (int k = 0; k < 4; ++k) oc(i, k, 0) = r.corners[k](0), oc(i, k, 1) = r.corners[k](1);
          for (int a = 0; a < 8; ++a)
            for (int b = 0; b < 8; ++b) ov(i, a, b) = r.covariance(a, b);
          os(i) = r.sigma, ot(i) = r.contrast, orr(i) = r.rms, oe(i) = r.explained;
          oi(i) = r.iterations, ook(i) = r.ok;
        };
        {
          py::gil_scoped_release release;
          ForEachInParallel(n, threads, fit_one);
        }
        return py::make_tuple(out_corners, ok, sigma, contrast, rms, explained, covariance,
                              iterations);
      },
      py::arg("image"), py::arg("corners"), py::arg("tag_corners"), py::arg("bounds"),
      py::arg("values"), py::arg("region"), py::kw_only(), py::arg("initial_sigma") = 1.0,
      py::arg("max_iterations") = 10, py::arg("converged_px") = 3e-3,
      py::arg("unchecked_step_px") = 0.0, py::arg("threads") = 1,
      "Whole-tag template fits (homography, levels, shading gradient, blur) on raw grey levels.\n"
      "image (H, W) uint8; corners (N, 4, 2) start corners; tag_corners (4, 2) the same corners\n"
      "in tag cells; bounds (B,) cell-interval boundaries (tag cells, both axes); values\n"
      "(N, B + 1, B + 1) float32 albedo per interval pair [v][u] (0 black, 1 white); region\n"
      "(N, 2) [lo, hi]: pixels whose tag coordinates lie in [lo, hi]^2 are fitted.\n"
      "Returns (corners (N, 4, 2), ok (N,), sigma (N,) px, contrast (N,), rms (N,) grey levels,\n"
      "explained (N,) fraction of the grey-level variance, covariance (N, 8, 8) of the corners'\n"
      "coordinates (px^2), iterations (N,)); releases the GIL; threads fit tags in parallel.\n"
      "converged_px: a step moving no corner this far ends the fit untaken; unchecked_step_px:\n"
      "from the first Huber-weighted iteration on, a step moving no corner this far is taken\n"
      "without evaluating it and ends the fit (0: every step is checked).");
}

}  // namespace rigcal
