// Python bindings of the camera-model registry: rigcal.calib._native.
// Shapes are validated in Python (calib/models.py); here arrays arrive
// flattened and C-contiguous: points (K, 3), pixels (K, 2), params (K, N) or
// (1, N), one parameter vector shared by every row (not copied K times).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <functional>
#include <map>
#include <stdexcept>
#include <string>
#include <vector>

#include "models.h"
#include "pnp.h"
#include "projection.h"

namespace py = pybind11;
using Array = py::array_t<double, py::array::c_style | py::array::forcecast>;

namespace rigcal {
namespace {

const char* DistortionSpaceName(DistortionSpace space) {
  switch (space) {
    case DistortionSpace::kNone: return "none";
    case DistortionSpace::kNormalized: return "normalized";
    case DistortionSpace::kPixels: return "pixels";
    case DistortionSpace::kAngular: return "angular";
  }
  return "unknown";
}

struct ModelEntry {
  py::dict info;
  std::function<py::tuple(const Array&, const Array&, bool)> project;
  std::function<Array(const Array&, const Array&)> unproject;
};

void CheckRows(const Array& a, py::ssize_t cols, const char* what) {
  if (a.ndim() != 2 || a.shape(1) != cols)
    throw std::invalid_argument(std::string(what) + " must have shape (K, " +
                                std::to_string(cols) + ")");
}

// Distance between consecutive rows of params (K, N), or 0 for (1, N): one vector for all rows.
py::ssize_t ParamsStride(const Array& params, py::ssize_t rows, const char* data_name) {
  if (params.shape(0) == 1) return 0;
  if (params.shape(0) != rows)
    throw std::invalid_argument(std::string(data_name) +
                                " and params must have the same number of rows (or params one)");
  return params.shape(1);
}

template <class Model>
py::tuple ProjectBatch(const Array& points, const Array& params, bool with_gradients) {
  constexpr int kN = Model::kNumParams;
  CheckRows(points, 3, "points");
  CheckRows(params, kN, "params");
  const py::ssize_t count = points.shape(0);
  const py::ssize_t params_stride = ParamsStride(params, count, "points");
  Array pixels({count, py::ssize_t{2}});
  Array dpoint = with_gradients ? Array({count, py::ssize_t{2}, py::ssize_t{3}}) : Array();
  Array dparams = with_gradients ? Array({count, py::ssize_t{2}, py::ssize_t{kN}}) : Array();
  const double* p = params.data();
  const double* x = points.data();
  double* u = pixels.mutable_data();
  double* jx = with_gradients ? dpoint.mutable_data() : nullptr;
  double* jp = with_gradients ? dparams.mutable_data() : nullptr;
  {
    py::gil_scoped_release release;
    for (py::ssize_t k = 0; k < count; ++k)
      ProjectWithJacobians<Model>(p + params_stride * k, x + 3 * k, u + 2 * k,
                                  jx ? jx + 6 * k : nullptr, jp ? jp + 2 * kN * k : nullptr);
  }
  if (with_gradients) return py::make_tuple(pixels, dpoint, dparams);
  return py::make_tuple(pixels);
}

template <class Model>
Array UnprojectBatch(const Array& pixels, const Array& params) {
  constexpr int kN = Model::kNumParams;
  CheckRows(pixels, 2, "pixels");
  CheckRows(params, kN, "params");
  const py::ssize_t count = pixels.shape(0);
  const py::ssize_t params_stride = ParamsStride(params, count, "pixels");
  Array points({count, py::ssize_t{3}});
  const double* p = params.data();
  const double* u = pixels.data();
  double* x = points.mutable_data();
  {
    py::gil_scoped_release release;
    for (py::ssize_t k = 0; k < count; ++k)
      Unproject<Model>(p + params_stride * k, u + 2 * k, x + 3 * k);
  }
  return points;
}

template <class Model>
py::dict ModelInfoDict() {
  py::dict info;
  info["name"] = Model::kName;
  info["description"] = Model::kDescription;
  info["formula"] = Model::kFormula;
  std::vector<std::string> names(Model::kParamNames.begin(), Model::kParamNames.end());
  info["param_names"] = names;
  info["has_skew"] = Model::kCaps.has_skew;
  info["has_distortion_centre"] = Model::kCaps.has_distortion_centre;
  info["distortion_space"] = DistortionSpaceName(Model::kCaps.distortion_space);
  info["mrcal_lensmodel"] = Model::kCaps.mrcal_lensmodel;
  info["opencv_num_distortion"] = Model::kCaps.opencv_num_distortion;
  info["camcal_model_id"] = Model::kCaps.camcal_model_id;
  info["wide_angle"] = Model::kCaps.wide_angle;
  info["opencv_module"] = Model::kCaps.opencv_module;
  info["kalibr_model"] = Model::kCaps.kalibr_model;
  info["family"] = Model::kName;
  info["configuration"] = "";
  return info;
}

// ------------------------------------------------------ configured models --

// The info of a configured model (models.h RIGCAL_CONFIGURED_MODELS): as
// ModelInfoDict, its name carrying the configuration, plus the family and the
// configuration's text.
template <class Model, class Config>
py::dict ConfiguredInfoDict(const Config& config) {
  py::dict info;
  info["name"] = std::string(Model::kName) + "_" + SplinedConfigText(config);
  info["description"] = Model::kDescription;
  info["formula"] = Model::kFormula;
  std::vector<std::string> names;
  for (int i = 0; i < config.NumParams(); ++i) names.push_back(Model::ParamName(config, i));
  info["param_names"] = names;
  info["has_skew"] = Model::kCaps.has_skew;
  info["has_distortion_centre"] = Model::kCaps.has_distortion_centre;
  info["distortion_space"] = DistortionSpaceName(Model::kCaps.distortion_space);
  info["mrcal_lensmodel"] = std::string(Model::kCaps.mrcal_lensmodel) + "_" +
                            SplinedConfigText(config);
  info["opencv_num_distortion"] = Model::kCaps.opencv_num_distortion;
  info["camcal_model_id"] = Model::kCaps.camcal_model_id;
  info["wide_angle"] = Model::kCaps.wide_angle;
  info["opencv_module"] = Model::kCaps.opencv_module;
  info["kalibr_model"] = Model::kCaps.kalibr_model;
  info["family"] = Model::kName;
  info["configuration"] = SplinedConfigText(config);
  return info;
}

template <class Model, class Config>
ModelEntry ConfiguredEntry(const Config& config) {
  const int n = config.NumParams();
  auto project = [config, n](const Array& points, const Array& params, bool gradients) {
    CheckRows(points, 3, "points");
    CheckRows(params, n, "params");
    const py::ssize_t count = points.shape(0);
    const py::ssize_t stride = ParamsStride(params, count, "points");
    Array pixels({count, py::ssize_t{2}});
    Array dpoint = gradients ? Array({count, py::ssize_t{2}, py::ssize_t{3}}) : Array();
    Array dparams = gradients ? Array({count, py::ssize_t{2}, py::ssize_t{n}}) : Array();
    const double* p = params.data();
    const double* x = points.data();
    double* u = pixels.mutable_data();
    double* jx = gradients ? dpoint.mutable_data() : nullptr;
    double* jp = gradients ? dparams.mutable_data() : nullptr;
    {
      py::gil_scoped_release release;
      for (py::ssize_t k = 0; k < count; ++k) {
        double* jxk = jx ? jx + 6 * k : nullptr;
        double* jpk = jp ? jp + 2 * n * k : nullptr;
        if (Model::Project(config, p + stride * k, x + 3 * k, u + 2 * k, jxk, jpk)) continue;
        u[2 * k] = u[2 * k + 1] = kNaN;
        if (jxk) std::fill(jxk, jxk + 6, kNaN);
        if (jpk) std::fill(jpk, jpk + 2 * n, kNaN);
      }
    }
    if (gradients) return py::make_tuple(pixels, dpoint, dparams);
    return py::make_tuple(pixels);
  };
  auto unproject = [config, n](const Array& pixels, const Array& params) {
    CheckRows(pixels, 2, "pixels");
    CheckRows(params, n, "params");
    const py::ssize_t count = pixels.shape(0);
    const py::ssize_t stride = ParamsStride(params, count, "pixels");
    Array rays({count, py::ssize_t{3}});
    const double* p = params.data();
    const double* u = pixels.data();
    double* x = rays.mutable_data();
    {
      py::gil_scoped_release release;
      for (py::ssize_t k = 0; k < count; ++k)
        if (!Model::Unproject(config, p + stride * k, u + 2 * k, x + 3 * k))
          x[3 * k] = x[3 * k + 1] = x[3 * k + 2] = kNaN;
    }
    return rays;
  };
  return ModelEntry{ConfiguredInfoDict<Model>(config), project, unproject};
}

// The entry of a configured model's name ("<family>_<configuration text>"), made once
// and kept (the GIL serializes the calls; never destroyed, as the registry: its
// Python objects must not outlive the interpreter); nullptr when `name` is none.  A
// bad configuration of a known family is std::invalid_argument naming what is wrong.
const ModelEntry* ConfiguredLookup(const std::string& name) {
  static auto& made = *new std::map<std::string, ModelEntry>();
  if (auto found = made.find(name); found != made.end()) return &found->second;
  const ModelEntry* entry = nullptr;
#define RIGCAL_TRY(M)                                                                      \
  {                                                                                        \
    const std::string prefix = std::string(M::kName) + "_";                                \
    SplinedConfig config;                                                                  \
    if (!entry && name.rfind(prefix, 0) == 0 &&                                            \
        ParseSplinedConfig(name.substr(prefix.size()), &config)) {                         \
      if (const std::string why = config.Problem(); !why.empty())                          \
        throw std::invalid_argument("camera model '" + name + "': " + why);                \
      entry = &made.emplace(name, ConfiguredEntry<M>(config)).first->second;               \
    }                                                                                      \
  }
  RIGCAL_CONFIGURED_MODELS(RIGCAL_TRY)
#undef RIGCAL_TRY
  return entry;
}

// Registry in list order, built once from RIGCAL_CAMERA_MODELS, then the configured
// models' examples.
const std::vector<std::pair<std::string, ModelEntry>>& Registry() {
  static const auto* registry = [] {
    auto* r = new std::vector<std::pair<std::string, ModelEntry>>();
    ForEachModel([r](auto model) {
      using Model = decltype(model);
      r->emplace_back(Model::kName, ModelEntry{ModelInfoDict<Model>(), &ProjectBatch<Model>,
                                               &UnprojectBatch<Model>});
    });
#define RIGCAL_EXAMPLES(M)                                                          \
  for (const auto& config : M::kExamples) {                                         \
    ModelEntry entry = ConfiguredEntry<M>(config);                                  \
    r->emplace_back(py::cast<std::string>(entry.info["name"]), std::move(entry));   \
  }
    RIGCAL_CONFIGURED_MODELS(RIGCAL_EXAMPLES)
#undef RIGCAL_EXAMPLES
    return r;
  }();
  return *registry;
}

const ModelEntry& Lookup(const std::string& name) {
  for (const auto& [entry_name, entry] : Registry())
    if (entry_name == name) return entry;
  if (const ModelEntry* entry = ConfiguredLookup(name)) return *entry;
  throw py::key_error("unknown camera model '" + name + "'");
}

}  // namespace
}  // namespace rigcal

PYBIND11_MODULE(_native, m) {
  m.doc() = "rigcal camera-model registry (C++); use rigcal.calib instead";
  m.def("model_infos", [] {
    py::list out;
    for (const auto& [name, entry] : rigcal::Registry()) out.append(entry.info);
    return out;
  });
  m.def(
      "model_info",
      [](const std::string& model) { return rigcal::Lookup(model).info; }, py::arg("model"),
      "The info dict of `model`, a registered or configured name (KeyError: none)");
  m.def(
      "project",
      [](const std::string& model, const Array& points, const Array& params, bool gradients) {
        return rigcal::Lookup(model).project(points, params, gradients);
      },
      py::arg("model"), py::arg("points"), py::arg("params"), py::arg("get_gradients"));
  m.def(
      "unproject",
      [](const std::string& model, const Array& pixels, const Array& params) {
        return rigcal::Lookup(model).unproject(pixels, params);
      },
      py::arg("model"), py::arg("pixels"), py::arg("params"));
  m.def(
      "pnp_start",
      [](const Array& points, const Array& normalized) -> py::object {
        rigcal::CheckRows(points, 3, "points");
        rigcal::CheckRows(normalized, 2, "normalized");
        if (points.shape(0) != normalized.shape(0))
          throw std::invalid_argument("points and normalized must have the same number of rows");
        Array R({py::ssize_t{3}, py::ssize_t{3}});
        Array t({py::ssize_t{3}});
        bool ok;
        {
          py::gil_scoped_release release;
          ok = rigcal::pnp::GlobalStart(points.data(), normalized.data(), points.shape(0),
                                        R.mutable_data(), t.mutable_data());
        }
        if (!ok) return py::none();
        return py::make_tuple(R, t);
      },
      py::arg("points"), py::arg("normalized"),
      "Start pose (R (3, 3), t (3,)) of points (N, 3) seen at normalized image points "
      "(N, 2), or None (calib/native/pnp.h)");
}
