// Python bindings of libapriltag 3.3: rigcal.targets._apriltag.
//
// Pixel convention: libapriltag puts pixel (i, j)'s centre at (i + 0.5, j + 0.5)
// (it truncates coordinates to index pixels, and maps decimated corners with
// (p - 0.5) * d + 0.5).  rigcal puts it at (i, j), so every coordinate leaving
// this module is shifted by -0.5 here, at the boundary (tested in
// tests/test_apriltag.py against renders with known corners).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <memory>
#include <mutex>
#include <stdexcept>
#include <string>
#include <vector>

#include "families.h"

extern "C" {
#include "apriltag.h"
#include "common/image_u8.h"
#include "common/matd.h"
#include "common/zarray.h"
}

namespace py = pybind11;

namespace rigcal {
namespace {

constexpr double kLibapriltagToRigcalPixels = -0.5;

struct DetectorOptions {
  float quad_decimate = 2.0f;
  float quad_sigma = 0.0f;
  bool refine_edges = true;
  double decode_sharpening = 0.25;
  int nthreads = 1;
  int max_hamming = 1;
  int min_white_black_diff = 5;
};

// Detections of one image as plain arrays (N tags), rigcal pixel convention.
struct RawDetections {
  std::vector<int> ids, hamming;
  std::vector<float> decision_margin;
  std::vector<double> corners;       // N x 4 x 2, libapriltag's order (counter-clockwise
                                     // in the tag's own frame: (-1,1), (1,1), (1,-1), (-1,-1))
  std::vector<double> centres;       // N x 2
  std::vector<double> homographies;  // N x 3 x 3: tag coordinates [-1,1]^2 -> pixels
};

class Detector {
 public:
  Detector(const std::string& family, int black_border_bits, const DetectorOptions& options)
      : family_(family, black_border_bits), options_(options) {
    if (options.max_hamming < 0 || options.max_hamming > 3)
      throw std::invalid_argument("max_hamming must be 0..3, got " +
                                  std::to_string(options.max_hamming));
    if (!(options.quad_decimate >= 1.0f))
      throw std::invalid_argument("quad_decimate must be >= 1");
    if (!(options.quad_sigma >= 0.0f)) throw std::invalid_argument("quad_sigma must be >= 0");
    if (options.nthreads < 1) throw std::invalid_argument("nthreads must be >= 1");
    detector_ = apriltag_detector_create();
    detector_->quad_decimate = options.quad_decimate;
    detector_->quad_sigma = options.quad_sigma;
    detector_->refine_edges = options.refine_edges;
    detector_->decode_sharpening = options.decode_sharpening;
    detector_->nthreads = options.nthreads;
    detector_->qtp.min_white_black_diff = options.min_white_black_diff;
    apriltag_detector_add_family_bits(detector_, family_.get(), options.max_hamming);
  }
  ~Detector() { apriltag_detector_destroy(detector_); }
  Detector(const Detector&) = delete;
  Detector& operator=(const Detector&) = delete;

  // image: (H, W) uint8, C-contiguous.  Runs without the GIL.
  RawDetections Detect(const py::array_t<uint8_t, py::array::c_style | py::array::forcecast>& image) {
    if (image.ndim() != 2)
      throw std::invalid_argument("image must be a 2-D (H, W) uint8 array, got " +
                                  std::to_string(image.ndim()) + " dimensions");
    image_u8_t view{static_cast<int32_t>(image.shape(1)), static_cast<int32_t>(image.shape(0)),
                    static_cast<int32_t>(image.strides(0)),
                    const_cast<uint8_t*>(image.data())};
    RawDetections out;
    {
      py::gil_scoped_release release;
      std::lock_guard<std::mutex> lock(mutex_);  // one libapriltag detector is not reentrant
      zarray_t* found = apriltag_detector_detect(detector_, &view);
      for (int i = 0; i < zarray_size(found); ++i) {
        apriltag_detection_t* det;
        zarray_get(found, i, &det);
        Append(*det, &out);
      }
      apriltag_detections_destroy(found);
    }
    return out;
  }

  const std::string& family() const { return family_.name(); }
  int black_border_bits() const { return family_.black_border_bits(); }
  const DetectorOptions& options() const { return options_; }

 private:
  static void Append(const apriltag_detection_t& det, RawDetections* out) {
    const double s = kLibapriltagToRigcalPixels;
    out->ids.push_back(det.id);
    out->hamming.push_back(det.hamming);
    out->decision_margin.push_back(det.decision_margin);
    for (int k = 0; k < 4; ++k) {
      out->corners.push_back(det.p[k][0] + s);
      out->corners.push_back(det.p[k][1] + s);
    }
    out->centres.push_back(det.c[0] + s);
    out->centres.push_back(det.c[1] + s);
    // Shifted homography: translate(s) * H, so it maps straight to rigcal pixels.
    const matd_t* H = det.H;
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c)
        out->homographies.push_back(MATD_EL(H, r, c) + (r < 2 ? s * MATD_EL(H, 2, c) : 0.0));
  }

  TagFamily family_;  // declared first: must outlive detector_
  DetectorOptions options_;
  apriltag_detector_t* detector_ = nullptr;
  std::mutex mutex_;
};

template <class T>
py::array_t<T> ToArray(const std::vector<T>& values, std::vector<py::ssize_t> shape) {
  py::array_t<T> array(shape);
  std::copy(values.begin(), values.end(), array.mutable_data());
  return array;
}

}  // namespace

void BindRefinement(py::module_& m);   // apriltag_refine.cc
void BindTemplateFit(py::module_& m);  // tag_template_fit.cc
void BindMarkerCorrelation(py::module_& m);  // marker_correlation.cc

}  // namespace rigcal

PYBIND11_MODULE(_apriltag, m) {
  using namespace rigcal;
  m.doc() = "libapriltag 3.3 bound for rigcal (pixel centres at integer coordinates)";
  m.attr("LIBAPRILTAG_VERSION") = "3.3";
  BindRefinement(m);
  BindTemplateFit(m);
  BindMarkerCorrelation(m);
  m.def("stock_families", &TagFamily::StockNames, "names of libapriltag's stock families");
  m.def(
      "tag_image",
      [](const std::string& family, int black_border_bits, int tag_id) {
        TagFamily fam(family, black_border_bits);
        if (tag_id < 0 || static_cast<uint32_t>(tag_id) >= fam.get()->ncodes)
          throw std::invalid_argument("tag_id must be 0.." + std::to_string(fam.get()->ncodes - 1) +
                                      " for " + family + ", got " + std::to_string(tag_id));
        image_u8_t* im = apriltag_to_image(fam.get(), tag_id);
        py::array_t<uint8_t> out({py::ssize_t{im->height}, py::ssize_t{im->width}});
        for (int r = 0; r < im->height; ++r)
          std::copy(im->buf + r * im->stride, im->buf + r * im->stride + im->width,
                    out.mutable_data(r, 0));
        image_u8_destroy(im);
        return out;
      },
      py::arg("family"), py::arg("black_border_bits"), py::arg("tag_id"),
      "libapriltag's rendering of one tag (1 cell = 1 pixel, 0 black / 255 white, outer white "
      "ring included), with the black border widened to black_border_bits cells");
  m.def(
      "num_codes", [](const std::string& family) { return TagFamily(family, 1).get()->ncodes; },
      py::arg("family"), "number of tag ids in a family");

  py::class_<DetectorOptions>(m, "DetectorOptions")
      .def(py::init<>())
      .def_readwrite("quad_decimate", &DetectorOptions::quad_decimate)
      .def_readwrite("quad_sigma", &DetectorOptions::quad_sigma)
      .def_readwrite("refine_edges", &DetectorOptions::refine_edges)
      .def_readwrite("decode_sharpening", &DetectorOptions::decode_sharpening)
      .def_readwrite("nthreads", &DetectorOptions::nthreads)
      .def_readwrite("max_hamming", &DetectorOptions::max_hamming)
      .def_readwrite("min_white_black_diff", &DetectorOptions::min_white_black_diff);

  py::class_<Detector>(m, "Detector")
      .def(py::init<const std::string&, int, const DetectorOptions&>(), py::arg("family"),
           py::arg("black_border_bits"), py::arg("options"))
      .def_property_readonly("family", &Detector::family)
      .def_property_readonly("black_border_bits", &Detector::black_border_bits)
      .def(
          "detect",
          [](Detector& self,
             const py::array_t<uint8_t, py::array::c_style | py::array::forcecast>& image) {
            RawDetections raw = self.Detect(image);
            const auto n = static_cast<py::ssize_t>(raw.ids.size());
            return py::make_tuple(ToArray(raw.ids, {n}), ToArray(raw.hamming, {n}),
                                  ToArray(raw.decision_margin, {n}),
                                  ToArray(raw.corners, {n, 4, 2}), ToArray(raw.centres, {n, 2}),
                                  ToArray(raw.homographies, {n, 3, 3}));
          },
          py::arg("image"),
          "image (H, W) uint8 -> (ids (N,), hamming (N,), decision_margin (N,), corners "
          "(N, 4, 2), centres (N, 2), homographies (N, 3, 3)); releases the GIL");
}
