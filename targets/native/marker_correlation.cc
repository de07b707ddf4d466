// ChArUco markers' patterns correlated with the grey levels of a board's white cells
// (targets/charuco_pattern.py, module docstring step 3: the view where cv2.aruco reads no
// marker is placed by the bits of all of them at once).
//
// For every cell: each pixel's 2 x 2 (supersample^2) samples, mapped into the cell by
// cell_from_pixel, are binned into the marker's data bits, the white gap around the marker
// (the black border and squares carry albedo 0, so they add nothing), and "elsewhere";
// the per-bit shares are blurred by a Gaussian (as cv2.GaussianBlur: kernel of
// round(8 sigma + 1) | 1 taps, reflect-101 border) and each marker m in each turn t is the
// linear combination values[m, t] of them.  Pearson's correlation with the grey levels over
// the pixels whose centre lies on the marker is the maximum-likelihood match under
// Gaussian noise with unknown gain and offset.  The blur: every sigma on the first
// sigma_cells cells scored, then the one whose best matches summed highest.
//
// Native because the per-cell work (a few hundred pixels, 26 channels, three blurs) is
// small and numpy's per-call overhead dominated it: ~55 ms a view in Python.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <vector>

namespace py = pybind11;

namespace rigcal {
namespace {

struct Homography {
  double h[9];
  void Apply(double x, double y, double* u, double* v) const {
    const double w = 1.0 / (h[6] * x + h[7] * y + h[8]);
    *u = (h[0] * x + h[1] * y + h[2]) * w;
    *v = (h[3] * x + h[4] * y + h[5]) * w;
  }
};

// cv2.getGaussianKernel(ksize, sigma, CV_64F) for a float image: ksize = round(8 sigma + 1) | 1.
std::vector<double> GaussianKernel(double sigma) {
  const int n = static_cast<int>(std::lround(sigma * 8 + 1)) | 1;
  std::vector<double> k(n);
  double sum = 0;
  for (int i = 0; i < n; ++i) {
    const double x = i - (n - 1) * 0.5;
    k[i] = std::exp(-x * x / (2 * sigma * sigma));
    sum += k[i];
  }
  for (double& v : k) v /= sum;
  return k;
}

// OpenCV's BORDER_REFLECT_101 (gfedcb|abcdefgh|gfedcba), for any n >= 1.
int Reflect101(int i, int n) {
  if (n == 1) return 0;
  while (i < 0 || i >= n) i = i < 0 ? -i : 2 * n - 2 - i;
  return i;
}

struct Cell {
  // The cell's box of pixels; per pixel the channels its samples fall in [y][x][entry]
  // (-1: none of the model's), each with its share of the pixel; the pixels on the marker.
  int x0, y0, w, h, samples;
  std::vector<int> channel;
  std::vector<double> share;
  std::vector<int> on_marker;  // y * w + x
};

// Blurred shares at the marker's pixels: (P, channels), separable: along rows from the
// samples' channels (a pixel has a few of the channels), then along columns; the row pass
// only where the column pass reads it (the marker's columns, the rows its kernel reaches).
Eigen::MatrixXf Blurred(const Cell& cell, int channels, const std::vector<double>& kernel) {
  const int r = static_cast<int>(kernel.size()) / 2;
  const int w = cell.w, h = cell.h, n = cell.samples;
  int x_lo = w, x_hi = -1;
  std::vector<char> row_needed(h, 0);
  for (int index : cell.on_marker) {
    const int y = index / w, x = index % w;
    x_lo = std::min(x_lo, x), x_hi = std::max(x_hi, x);
    for (int k = -r; k <= r; ++k) row_needed[Reflect101(y + k, h)] = 1;
  }
  std::vector<int> column(static_cast<size_t>(std::max(x_hi - x_lo + 1, 0)) * (2 * r + 1));
  for (int x = x_lo; x <= x_hi; ++x)
    for (int k = -r; k <= r; ++k) column[(x - x_lo) * (2 * r + 1) + k + r] = Reflect101(x + k, w);
  std::vector<double> rows(static_cast<size_t>(w) * h * channels, 0.0);
  for (int y = 0; y < h; ++y) {
    if (!row_needed[y]) continue;
    for (int x = x_lo; x <= x_hi; ++x) {
      double* out = &rows[(static_cast<size_t>(y) * w + x) * channels];
      const int* from = &column[(x - x_lo) * (2 * r + 1)];
      for (int k = 0; k <= 2 * r; ++k) {
        const size_t at = (static_cast<size_t>(y) * w + from[k]) * n;
        const int* in = &cell.channel[at];
        const double* share = &cell.share[at];
        for (int s = 0; s < n && in[s] >= 0; ++s) out[in[s]] += kernel[k] * share[s];
      }
    }
  }
  // Accumulated in double, stored as float: the Gram matrix below runs twice as wide.
  Eigen::MatrixXf out(static_cast<Eigen::Index>(cell.on_marker.size()), channels);
  std::vector<double> sum(channels);
  for (size_t p = 0; p < cell.on_marker.size(); ++p) {
    const int y = cell.on_marker[p] / w, x = cell.on_marker[p] % w;
    std::fill(sum.begin(), sum.end(), 0.0);
    for (int k = -r; k <= r; ++k) {
      const double* in = &rows[(static_cast<size_t>(Reflect101(y + k, h)) * w + x) * channels];
      const double g = kernel[k + r];
      for (int c = 0; c < channels; ++c) sum[c] += g * in[c];
    }
    for (int c = 0; c < channels; ++c)
      out(static_cast<Eigen::Index>(p), c) = static_cast<float>(sum[c]);
  }
  return out;
}

// (M * 4,) Pearson correlations of the models (rows v of values, (M * 4, channels)) with
// seen: through the centred shares' Gram matrix G and B^T seen, v . B^T seen / |v|_G |seen|.
Eigen::VectorXd Correlations(const Eigen::MatrixXf& blurred, const Eigen::MatrixXd& values,
                             const Eigen::VectorXd& seen_centred) {
  const Eigen::RowVectorXf mean = blurred.colwise().mean();
  const Eigen::MatrixXf centred = blurred.rowwise() - mean;             // (P, channels)
  Eigen::MatrixXf gram_f = Eigen::MatrixXf::Zero(centred.cols(), centred.cols());
  gram_f.selfadjointView<Eigen::Lower>().rankUpdate(centred.transpose());
  const Eigen::MatrixXd gram = gram_f.selfadjointView<Eigen::Lower>().toDenseMatrix().cast<double>();
  const Eigen::VectorXd along =
      values * (centred.transpose() * seen_centred.cast<float>()).cast<double>();
  const Eigen::VectorXd norms =
      ((values * gram).cwiseProduct(values)).rowwise().sum().cwiseMax(0.0).cwiseSqrt();
  const double seen_norm = seen_centred.norm();
  Eigen::VectorXd rho(values.rows());
  for (Eigen::Index j = 0; j < values.rows(); ++j)
    rho(j) = along(j) / std::max(norms(j) * seen_norm, 1e-12);
  return rho;
}

}  // namespace

void BindMarkerCorrelation(py::module_& m) {
  m.def(
      "marker_correlations",
      [](const py::array_t<uint8_t, py::array::c_style | py::array::forcecast>& image,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& pixel_from_cell,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& cells,
         const py::array_t<double, py::array::c_style | py::array::forcecast>& values,
         double gap, double size, int bits, const std::vector<double>& sigmas,
         int supersample, int sigma_cells) {
        if (image.ndim() != 2) throw std::invalid_argument("image must be (H, W) uint8");
        if (pixel_from_cell.ndim() != 2 || pixel_from_cell.shape(0) != 3 ||
            pixel_from_cell.shape(1) != 3)
          throw std::invalid_argument("pixel_from_cell must have shape (3, 3)");
        if (cells.ndim() != 2 || cells.shape(1) != 2)
          throw std::invalid_argument("cells must have shape (C, 2)");
        if (bits < 3) throw std::invalid_argument("bits must be >= 3 (border included)");
        const int data = bits - 2, channels = data * data + 1;
        if (values.ndim() != 3 || values.shape(1) != 4 || values.shape(2) != channels)
          throw std::invalid_argument("values must have shape (M, 4, (bits - 2)^2 + 1)");
        if (sigmas.empty()) throw std::invalid_argument("sigmas must not be empty");
        for (double s : sigmas)
          if (!(s > 0 && s < 10)) throw std::invalid_argument("sigmas must be in (0, 10) px");
        if (supersample < 1) throw std::invalid_argument("supersample must be >= 1");
        if (!(gap >= 0 && size > 0 && gap + size <= 1))
          throw std::invalid_argument("gap and size must lie in the unit cell");
        const py::ssize_t nc = cells.shape(0), nm = values.shape(0);
        const int width = static_cast<int>(image.shape(1)), height = static_cast<int>(image.shape(0));

        Homography forward, inverse;
        Eigen::Matrix3d H;
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j) H(i, j) = pixel_from_cell.at(i, j);
        const Eigen::Matrix3d Hi = H.inverse();
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j) forward.h[3 * i + j] = H(i, j), inverse.h[3 * i + j] = Hi(i, j);
        Eigen::MatrixXd model_values(nm * 4, channels);
        for (py::ssize_t k = 0; k < nm; ++k)
          for (int t = 0; t < 4; ++t)
            for (int c = 0; c < channels; ++c) model_values(k * 4 + t, c) = values.at(k, t, c);
        std::vector<std::vector<double>> kernels;
        double widest = 0;
        for (double s : sigmas) kernels.push_back(GaussianKernel(s)), widest = std::max(widest, s);
        const int margin = static_cast<int>(std::ceil(3 * widest));
        const double bits_per_cell = bits / size;   // marker bits per cell unit

        py::array_t<double> out({nc, nm, py::ssize_t{4}});
        double* o = out.mutable_data();
        std::fill(o, o + nc * nm * 4, std::numeric_limits<double>::quiet_NaN());
        const uint8_t* grey = image.data();
        const py::ssize_t stride = image.strides(0);
        {
          py::gil_scoped_release release;
          int sigma_fit = -1, scored = 0;
          std::vector<double> votes(sigmas.size(), 0.0);
          const double unit[4][2] = {{0, 0}, {1, 0}, {1, 1}, {0, 1}};
          const double step = 1.0 / supersample, weight = step * step;
          for (py::ssize_t ci = 0; ci < nc; ++ci) {
            const double ca = cells.at(ci, 0), cb = cells.at(ci, 1);
            // The marker's corners inside the image, all finite.
            double lo[2] = {1e300, 1e300}, hi[2] = {-1e300, -1e300};
            bool inside = true;
            for (const auto& q : unit) {
              double x, y;
              forward.Apply(ca + gap + size * q[0], cb + gap + size * q[1], &x, &y);
              if (!std::isfinite(x) || !std::isfinite(y) || x < 0 || y < 0 || x > width - 1 ||
                  y > height - 1)
                inside = false;
              lo[0] = std::min(lo[0], x), lo[1] = std::min(lo[1], y);
              hi[0] = std::max(hi[0], x), hi[1] = std::max(hi[1], y);
            }
            if (!inside) continue;
            Cell cell;
            cell.x0 = std::max(static_cast<int>(std::floor(lo[0])) - margin, 0);
            cell.y0 = std::max(static_cast<int>(std::floor(lo[1])) - margin, 0);
            const int x1 = std::min(static_cast<int>(std::ceil(hi[0])) + margin, width - 1);
            const int y1 = std::min(static_cast<int>(std::ceil(hi[1])) + margin, height - 1);
            cell.w = x1 - cell.x0 + 1, cell.h = y1 - cell.y0 + 1;
            cell.samples = supersample * supersample;
            cell.channel.assign(static_cast<size_t>(cell.w) * cell.h * cell.samples, -1);
            cell.share.assign(cell.channel.size(), 0.0);
            for (int y = 0; y < cell.h; ++y)
              for (int x = 0; x < cell.w; ++x) {
                // The pixel's samples merged by channel: entries 0.. until the first -1.
                const size_t at = (static_cast<size_t>(y) * cell.w + x) * cell.samples;
                int* channel = &cell.channel[at];
                double* share = &cell.share[at];
                for (int sy = 0; sy < supersample; ++sy)
                  for (int sx = 0; sx < supersample; ++sx) {
                    double u, v;
                    inverse.Apply(cell.x0 + x + (sx + 0.5) * step - 0.5,
                                  cell.y0 + y + (sy + 0.5) * step - 0.5, &u, &v);
                    u -= ca, v -= cb;
                    const double bu = std::floor((u - gap) * bits_per_cell);
                    const double bv = std::floor((v - gap) * bits_per_cell);
                    int c = -1;
                    if (bu >= 1 && bu <= data && bv >= 1 && bv <= data) {
                      c = (static_cast<int>(bv) - 1) * data + static_cast<int>(bu) - 1;
                    } else {
                      const bool in_marker = bu >= 0 && bu < bits && bv >= 0 && bv < bits;
                      const bool in_square = u >= 0 && u < 1 && v >= 0 && v < 1;
                      if (in_square && !in_marker) c = channels - 1;   // the gap
                    }
                    if (c < 0) continue;
                    int e = 0;
                    while (channel[e] >= 0 && channel[e] != c) ++e;
                    channel[e] = c, share[e] += weight;
                  }
                double u, v;
                inverse.Apply(cell.x0 + x, cell.y0 + y, &u, &v);
                u -= ca, v -= cb;
                if (u >= gap && u <= gap + size && v >= gap && v <= gap + size)
                  cell.on_marker.push_back(y * cell.w + x);
              }
            const Eigen::Index np = static_cast<Eigen::Index>(cell.on_marker.size());
            if (np < 8) continue;
            Eigen::VectorXd seen(np);
            for (Eigen::Index p = 0; p < np; ++p) {
              const int y = cell.on_marker[p] / cell.w, x = cell.on_marker[p] % cell.w;
              seen(p) = grey[(cell.y0 + y) * stride + cell.x0 + x];
            }
            seen.array() -= seen.mean();
            // Every blur until the blur is chosen; the one whose best match is highest.
            Eigen::VectorXd best;
            double best_max = -std::numeric_limits<double>::infinity();
            for (size_t s = 0; s < sigmas.size(); ++s) {
              if (sigma_fit >= 0 && static_cast<int>(s) != sigma_fit) continue;
              const Eigen::VectorXd rho =
                  Correlations(Blurred(cell, channels, kernels[s]), model_values, seen);
              const double top = rho.maxCoeff();
              if (sigma_fit < 0) votes[s] += top;
              if (top > best_max) best_max = top, best = rho;
            }
            if (sigma_fit < 0 && ++scored >= sigma_cells)
              sigma_fit = static_cast<int>(std::max_element(votes.begin(), votes.end()) -
                                           votes.begin());
            std::copy(best.data(), best.data() + nm * 4, o + ci * nm * 4);
          }
        }
        return out;
      },
      py::arg("image"), py::arg("pixel_from_cell"), py::arg("cells"), py::arg("values"),
      py::kw_only(), py::arg("gap"), py::arg("size"), py::arg("bits"), py::arg("sigmas"),
      py::arg("supersample") = 2, py::arg("sigma_cells") = 4,
      "Pearson correlations (C, M, 4) of the grey levels in lattice cells (C, 2) (their\n"
      "top-left corners, cell units) with M markers in 4 turns, each the combination values\n"
      "(M, 4, (bits - 2)^2 + 1) of its data bits (row-major) and the white gap, integrated\n"
      "over supersample^2 samples a pixel and Gaussian-blurred (sigmas, px; the best of all on\n"
      "the first sigma_cells cells scored, then that one).  The marker is the square\n"
      "[gap, gap + size]^2 of a cell, bits cells across (border included); pixel_from_cell\n"
      "(3, 3) maps cells to pixels ((0, 0) = centre of the top-left pixel).  nan where the\n"
      "marker is not wholly inside the image or covers fewer than 8 pixel centres.");
}

}  // namespace rigcal
