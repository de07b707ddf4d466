// Python bindings of the bundle adjuster, rigcal.calib._bundle: numpy arrays
// to bundle_problem.h's inputs and its output to a dict (private to
// calib/bundle.py, which validates the inputs and builds the typed
// BundleResult), and the residual blocks of one view for tests/test_bundle.py.
#include <glog/logging.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <cmath>
#include <map>
#include <memory>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "bundle_problem.h"

namespace py = pybind11;
using namespace pybind11::literals;  // "name"_a

namespace rigcal::bundle {
namespace {

using Array = py::array_t<double, py::array::c_style | py::array::forcecast>;
using IndexArray = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

template <typename T>
std::vector<T> ToVector(const py::array_t<T, py::array::c_style | py::array::forcecast>& a) {
  return std::vector<T>(a.data(), a.data() + a.size());
}

std::vector<PoseBlock> PosesFromArrays(const Array& R, const Array& t) {
  std::vector<PoseBlock> poses(static_cast<size_t>(t.shape(0)));
  for (size_t i = 0; i < poses.size(); ++i)
    poses[i] = PoseFromMatrix(R.data() + 9 * i, t.data() + 3 * i);
  return poses;
}

Array PosesRotations(const std::vector<PoseBlock>& poses) {
  Array R({static_cast<py::ssize_t>(poses.size()), py::ssize_t{3}, py::ssize_t{3}});
  for (size_t i = 0; i < poses.size(); ++i)
    ceres::QuaternionToRotation(poses[i].data(), R.mutable_data() + 9 * i);  // row major
  return R;
}

Array PosesTranslations(const std::vector<PoseBlock>& poses) {
  Array t({static_cast<py::ssize_t>(poses.size()), py::ssize_t{3}});
  for (size_t i = 0; i < poses.size(); ++i)
    std::copy(poses[i].begin() + 4, poses[i].end(), t.mutable_data() + 3 * i);
  return t;
}

Array ToArray(const std::vector<double>& values, std::vector<py::ssize_t> shape) {
  Array a(shape);
  std::copy(values.begin(), values.end(), a.mutable_data());
  return a;
}

py::dict OutputToPython(const SolveOutput& out, py::ssize_t num_obs, py::ssize_t num_positions) {
  py::dict d;  // private to calib/bundle.py, which builds the typed BundleResult
  py::list intrinsics;
  for (const auto& v : out.intrinsics)
    intrinsics.append(ToArray(v, {static_cast<py::ssize_t>(v.size())}));
  d["intrinsics"] = intrinsics;
  d["cam_from_rig_R"] = PosesRotations(out.cam_from_rig);
  d["cam_from_rig_t"] = PosesTranslations(out.cam_from_rig);
  d["rig_from_target_R"] = PosesRotations(out.rig_from_target);
  d["rig_from_target_t"] = PosesTranslations(out.rig_from_target);
  d["object_from_board_R"] = PosesRotations(out.object_from_board);
  d["object_from_board_t"] = PosesTranslations(out.object_from_board);
  d["target_warp"] = ToArray(out.warp, {static_cast<py::ssize_t>(out.warp.size())});
  d["residuals"] = ToArray(out.residuals, {num_obs, 2});
  d["outlier_round"] = py::array_t<int>(static_cast<py::ssize_t>(out.outlier_round.size()),
                                        out.outlier_round.data());
  d["iterations"] = out.iterations;
  d["rounds"] = out.rounds;
  d["termination"] = out.termination;
  d["message"] = out.message;
  d["linear_solver"] = out.linear_solver;
  d["report"] = out.report;
  const SolveProfile& p = out.profile;
  d["profile"] = py::dict(
      "solves"_a = p.solves, "successful_steps"_a = p.successful_steps,
      "unsuccessful_steps"_a = p.unsuccessful_steps, "residual_blocks"_a = p.residual_blocks,
      "parameter_blocks"_a = p.parameter_blocks, "preprocessor"_a = p.preprocessor,
      "residual_evaluation"_a = p.residual_evaluation,
      "jacobian_evaluation"_a = p.jacobian_evaluation, "linear_solver"_a = p.linear_solver,
      "minimizer"_a = p.minimizer, "postprocessor"_a = p.postprocessor, "total"_a = p.total,
      "seconds"_a = ToArray(p.seconds, {static_cast<py::ssize_t>(p.seconds.size())}),
      "cost"_a = ToArray(p.cost, {static_cast<py::ssize_t>(p.cost.size())}));
  d["initial_cost"] = out.initial_cost;
  d["final_cost"] = out.final_cost;
  d["covariance_status"] = out.covariance_status;
  py::list blocks;
  for (const auto& b : out.covariance_blocks)
    blocks.append(py::make_tuple(b.kind, b.camera, b.parameters));
  d["covariance_blocks"] = blocks;
  const auto size = static_cast<py::ssize_t>(std::lround(std::sqrt(out.camera_covariance.size())));
  d["camera_covariance"] = ToArray(out.camera_covariance, {size, size});
  d["motion_covariance"] = out.motion_covariance.empty()
                               ? py::object(py::none())
                               : py::object(ToArray(out.motion_covariance, {num_positions, 6, 6}));
  return d;
}

py::dict Solve(const std::vector<std::string>& models, const std::vector<Array>& intrinsics,
               const Array& cam_R, const Array& cam_t, const Array& pos_R, const Array& pos_t,
               const Array& points, const IndexArray& obs_camera, const IndexArray& obs_position,
               const IndexArray& obs_point, const Array& pixels, const Array& weights,
               const Array& warp, const Array& warp_basis, const SolveOptions& options,
               const Array& board_R, const Array& board_t, const IndexArray& point_board) {
  Parameters params;
  for (size_t c = 0; c < models.size(); ++c) {
    params.models.push_back(&FindModel(models[c]));
    params.intrinsics.push_back(ToVector(intrinsics[c]));
    if (static_cast<int>(params.intrinsics.back().size()) != params.models.back()->num_params)
      throw std::invalid_argument("intrinsics[" + std::to_string(c) + "] has the wrong length");
  }
  params.cam_from_rig = PosesFromArrays(cam_R, cam_t);
  params.rig_from_target = PosesFromArrays(pos_R, pos_t);
  params.points_in_target = ToVector(points);
  if (warp_basis.size() > 0) {  // shapes checked in Python: (kWarpSize,), (P, 3, kWarpSize)
    if (warp.size() != kWarpSize || warp_basis.size() != points.size() * kWarpSize)
      throw std::invalid_argument("target warp: inconsistent sizes");
    params.warp = ToVector(warp);
    params.warp_basis = ToVector(warp_basis);
  }
  if (board_t.size() > 0) {  // checked in Python: (B, 3, 3), (B, 3), (P,) in [0, B), no warp
    if (board_R.size() != 3 * board_t.size() || point_board.size() != points.size() / 3 ||
        warp_basis.size() > 0)
      throw std::invalid_argument("boards: inconsistent sizes, or a warped target");
    params.object_from_board = PosesFromArrays(board_R, board_t);
    params.point_board = ToVector(point_board);
    for (int64_t b : params.point_board)
      if (b < 0 || b >= static_cast<int64_t>(params.object_from_board.size()))
        throw std::invalid_argument("point_board: board index out of range");
  }
  Observations obs{ToVector(obs_camera), ToVector(obs_position), ToVector(obs_point),
                   ToVector(pixels), ToVector(weights)};
  if (options.fixed_intrinsics.size() != models.size())
    throw std::invalid_argument("fixed_intrinsics needs one entry per camera");
  if (!options.prior_index.empty() &&
      (options.prior_index.size() != models.size() ||
       options.prior_target.size() != models.size() || options.prior_scale.size() != models.size()))
    throw std::invalid_argument("intrinsics priors need one entry per camera");
  for (size_t c = 0; c < options.prior_index.size(); ++c) {
    const auto n = options.prior_index[c].size();
    if (options.prior_target[c].size() != n || options.prior_scale[c].size() != n)
      throw std::invalid_argument("intrinsics prior " + std::to_string(c) + ": inconsistent sizes");
    for (int i : options.prior_index[c])
      if (i < 0 || i >= params.models[c]->num_params)
        throw std::invalid_argument("intrinsics prior " + std::to_string(c) + ": index out of range");
    if (options.prior_partner.empty()) continue;
    if (options.prior_partner.size() != models.size() ||
        options.prior_partner_target.size() != models.size() ||
        options.prior_cross.size() != models.size() || options.prior_partner[c].size() != n ||
        options.prior_partner_target[c].size() != n || options.prior_cross[c].size() != n)
      throw std::invalid_argument("intrinsics prior " + std::to_string(c) +
                                  ": inconsistent partner sizes");
    for (int i : options.prior_partner[c])
      if (i < -1 || i >= params.models[c]->num_params)
        throw std::invalid_argument("intrinsics prior " + std::to_string(c) +
                                    ": partner out of range");
  }
  ceres::LinearSolverType solver_type;
  if (options.linear_solver != "auto" &&
      !ceres::StringToLinearSolverType(options.linear_solver, &solver_type))
    throw std::invalid_argument("unknown linear solver '" + options.linear_solver + "'");
  const auto num_obs = static_cast<py::ssize_t>(obs.size());
  const auto num_positions = static_cast<py::ssize_t>(params.rig_from_target.size());
  SolveOutput out;
  {
    py::gil_scoped_release release;  // AdjustBundle touches no Python object
    out = AdjustBundle(std::move(params), std::move(obs), options);
  }
  return OutputToPython(out, num_obs, num_positions);
}

// Test hook (tests/test_bundle.py): residuals (R,) and Jacobians [(R, N),
// (R, 7), (R, 7)] wrt (intrinsics, cam_from_rig, rig_from_target) of the
// observations of one view, poses as 7-vectors (qw, qx, qy, qz, t): from the
// view block the solver uses (R = 2P, or N + 7 rows when compressed: tangent-space
// rows, equal to the reference only after the PlusJacobian), or from
// the per-observation autodiff reference (R = 2P).
// A split model's view (bundle_patches.h): one block per patch of the points, each
// evaluated alone and scattered back to EvaluateView's dense layout (rows in the points'
// order, a block's intrinsics columns at its offset, zero elsewhere).
py::tuple EvaluateSplitView(const ModelOps& ops, const Array& intrinsics, const Array& cam_pose,
                            const Array& pos_pose, const Array& points, const Array& pixels,
                            const Array& sqrt_weights) {
  const auto count = static_cast<size_t>(sqrt_weights.size());
  const int n = ops.num_params;
  const auto rows = static_cast<py::ssize_t>(2 * count);
  std::map<int, std::vector<size_t>> by_patch;  // patch -> its points, in order
  for (size_t k = 0; k < count; ++k) {
    double in_rig[3], in_cam[3];
    TransformPoint(pos_pose.data(), points.data() + 3 * k, in_rig);
    TransformPoint(cam_pose.data(), in_rig, in_cam);
    by_patch[ops.split.patch_of(in_cam)].push_back(k);
  }
  Array residuals(rows), J0({rows, py::ssize_t{n}}), J1({rows, py::ssize_t{kPoseSize}}),
      J2({rows, py::ssize_t{kPoseSize}});
  std::fill(J0.mutable_data(), J0.mutable_data() + J0.size(), 0.0);
  bool ok = true;
  for (const auto& [patch, members] : by_patch) {
    BlockData data;
    for (size_t k : members) {
      data.points_in_target.insert(data.points_in_target.end(), points.data() + 3 * k,
                                   points.data() + 3 * k + 3);
      data.observed.insert(data.observed.end(), pixels.data() + 2 * k, pixels.data() + 2 * k + 2);
      data.sqrt_weights.push_back(sqrt_weights.data()[k]);
    }
    std::unique_ptr<ceres::CostFunction> cost(ops.split.make_patch_cost(patch, std::move(data)));
    const std::vector<int> blocks = ops.split.patch_blocks(patch);
    std::vector<const double*> parameters;
    for (int b : blocks) parameters.push_back(intrinsics.data() + ops.split.offsets[b]);
    parameters.push_back(cam_pose.data());
    parameters.push_back(pos_pose.data());
    const auto& sizes = cost->parameter_block_sizes();
    const size_t m = members.size();
    std::vector<std::vector<double>> buffers;
    std::vector<double*> jacobians;
    for (int size : sizes) {
      buffers.emplace_back(2 * m * size);
      jacobians.push_back(buffers.back().data());
    }
    std::vector<double> r(2 * m);
    ok = cost->Evaluate(parameters.data(), r.data(), jacobians.data()) && ok;
    for (size_t row = 0; row < 2 * m; ++row) {
      const size_t out = 2 * members[row / 2] + row % 2;
      residuals.mutable_data()[out] = r[row];
      for (size_t b = 0; b < blocks.size(); ++b)
        for (int col = 0; col < sizes[b]; ++col)
          J0.mutable_data()[out * n + ops.split.offsets[blocks[b]] + col] =
              buffers[b][row * sizes[b] + col];
      for (int col = 0; col < kPoseSize; ++col) {
        J1.mutable_data()[out * kPoseSize + col] = buffers[blocks.size()][row * kPoseSize + col];
        J2.mutable_data()[out * kPoseSize + col] =
            buffers[blocks.size() + 1][row * kPoseSize + col];
      }
    }
  }
  return py::make_tuple(ok, residuals, py::make_tuple(J0, J1, J2));
}

py::tuple EvaluateView(const std::string& model, const Array& intrinsics, const Array& cam_pose,
                       const Array& pos_pose, const Array& points, const Array& pixels,
                       const Array& sqrt_weights, bool autodiff) {
  const ModelOps& ops = FindModel(model);
  const auto count = static_cast<size_t>(sqrt_weights.size());
  if (intrinsics.size() != ops.num_params || cam_pose.size() != kPoseSize ||
      pos_pose.size() != kPoseSize || static_cast<size_t>(points.size()) != 3 * count ||
      static_cast<size_t>(pixels.size()) != 2 * count || count == 0)
    throw std::invalid_argument("evaluate_view: inconsistent sizes");
  if (!autodiff && !ops.split.empty())  // the solver's blocks for this model
    return EvaluateSplitView(ops, intrinsics, cam_pose, pos_pose, points, pixels, sqrt_weights);
  auto block = [&](size_t k, size_t size) {
    return BlockData{std::vector<double>(points.data() + 3 * k, points.data() + 3 * (k + size)),
                     std::vector<double>(pixels.data() + 2 * k, pixels.data() + 2 * (k + size)),
                     std::vector<double>(sqrt_weights.data() + k,
                                         sqrt_weights.data() + k + size),
                     {}};  // rigid target: no warp basis
  };
  std::vector<std::unique_ptr<ceres::CostFunction>> costs;
  if (autodiff)
    for (size_t k = 0; k < count; ++k) costs.emplace_back(ops.make_autodiff_cost(block(k, 1)));
  else
    costs.emplace_back(ops.make_view_cost(block(0, count)));
  py::ssize_t rows = 0;
  for (const auto& cost : costs) rows += cost->num_residuals();
  const int n = ops.num_params;
  Array residuals(rows), J0({rows, py::ssize_t{n}}), J1({rows, py::ssize_t{kPoseSize}}),
      J2({rows, py::ssize_t{kPoseSize}});
  const double* parameters[3] = {intrinsics.data(), cam_pose.data(), pos_pose.data()};
  bool ok = true;
  py::ssize_t first = 0;
  for (const auto& cost : costs) {
    double* jacobians[3] = {J0.mutable_data() + first * n, J1.mutable_data() + first * kPoseSize,
                            J2.mutable_data() + first * kPoseSize};
    ok = cost->Evaluate(parameters, residuals.mutable_data() + first, jacobians) && ok;
    first += cost->num_residuals();
  }
  return py::make_tuple(ok, residuals, py::make_tuple(J0, J1, J2));
}

}  // namespace
}  // namespace rigcal::bundle

PYBIND11_MODULE(_bundle, m) {
  // Ceres logs through glog: its WARNINGs (e.g. a rank-deficient covariance,
  // a linear solver falling back) are facts the result reports itself
  // (covariance_status, warnings), so only errors reach stderr.
  FLAGS_minloglevel = google::GLOG_ERROR;
  using rigcal::bundle::SolveOptions;
  m.doc() = "rigcal bundle adjuster (Ceres); use rigcal.calib.bundle instead";
  // module_local: another build of this module (bench/bundle.py --baseline-native) can be
  // loaded beside it without a clash of registered types.
  py::class_<SolveOptions>(m, "SolveOptions", py::module_local())
      .def(py::init<>())
      .def_readwrite("vary_intrinsics", &SolveOptions::vary_intrinsics)
      .def_readwrite("vary_extrinsics", &SolveOptions::vary_extrinsics)
      .def_readwrite("vary_motion", &SolveOptions::vary_motion)
      .def_readwrite("reference_camera", &SolveOptions::reference_camera)
      .def_readwrite("fixed_intrinsics", &SolveOptions::fixed_intrinsics)
      .def_readwrite("loss", &SolveOptions::loss)
      .def_readwrite("loss_scale", &SolveOptions::loss_scale)
      .def_readwrite("max_iterations", &SolveOptions::max_iterations)
      .def_readwrite("function_tolerance", &SolveOptions::function_tolerance)
      .def_readwrite("gradient_tolerance", &SolveOptions::gradient_tolerance)
      .def_readwrite("parameter_tolerance", &SolveOptions::parameter_tolerance)
      .def_readwrite("outlier_threshold", &SolveOptions::outlier_threshold)
      .def_readwrite("max_outlier_rounds", &SolveOptions::max_outlier_rounds)
      .def_readwrite("linear_solver", &SolveOptions::linear_solver)
      .def_readwrite("compute_covariance", &SolveOptions::compute_covariance)
      .def_readwrite("num_threads", &SolveOptions::num_threads)
      .def_readwrite("group_views", &SolveOptions::group_views)
      .def_readwrite("compress_views", &SolveOptions::compress_views)
      .def_readwrite("initial_trust_region_radius", &SolveOptions::initial_trust_region_radius)
      .def_readwrite("prior_index", &SolveOptions::prior_index)
      .def_readwrite("prior_target", &SolveOptions::prior_target)
      .def_readwrite("prior_scale", &SolveOptions::prior_scale)
      .def_readwrite("prior_partner", &SolveOptions::prior_partner)
      .def_readwrite("prior_partner_target", &SolveOptions::prior_partner_target)
      .def_readwrite("prior_cross", &SolveOptions::prior_cross);
  m.def("solve", &rigcal::bundle::Solve, py::arg("models"), py::arg("intrinsics"), py::arg("cam_R"),
        py::arg("cam_t"), py::arg("pos_R"), py::arg("pos_t"), py::arg("points"),
        py::arg("obs_camera"), py::arg("obs_position"), py::arg("obs_point"), py::arg("pixels"),
        py::arg("weights"), py::arg("warp"), py::arg("warp_basis"), py::arg("options"),
        py::arg("board_R") = rigcal::bundle::Array(std::vector<py::ssize_t>{0, 3, 3}),
        py::arg("board_t") = rigcal::bundle::Array(std::vector<py::ssize_t>{0, 3}),
        py::arg("point_board") = rigcal::bundle::IndexArray(std::vector<py::ssize_t>{0}));
  m.def("evaluate_view", &rigcal::bundle::EvaluateView, py::arg("model"), py::arg("intrinsics"),
        py::arg("cam_pose"), py::arg("pos_pose"), py::arg("points"), py::arg("pixels"),
        py::arg("sqrt_weights"), py::arg("autodiff"));
  m.def("sparse_available", [] {
    return ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::SUITE_SPARSE) ||
           ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::EIGEN_SPARSE);
  });
}
