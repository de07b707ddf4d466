// Shared by recon's least-squares problems (least_squares.cc, devernay_problems.cc):
// the array types, input checks that throw std::invalid_argument (ValueError) before
// Ceres sees an input, the solver options and the solve-then-evaluate step.
#pragma once

#include <ceres/ceres.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <array>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

#include "residuals.h"

namespace py = pybind11;
using Array = py::array_t<double, py::array::c_style | py::array::forcecast>;
using IndexArray = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

namespace rigcal {
namespace recon {


constexpr int kLowerSize = 8, kDisplacementSize = 6, kPointSize = 3;

struct Tolerances {
  int max_iterations = 100;
  double function_tolerance = 1e-10;
  double gradient_tolerance = 1e-12;
  double parameter_tolerance = 1e-10;
};

inline void Require(bool condition, const std::string& message) {
  if (!condition) throw std::invalid_argument(message);
}

inline void RequireSize(const Array& a, py::ssize_t size, const std::string& name) {
  Require(a.size() == size, name + ": expected " + std::to_string(size) + " values, got " +
                                std::to_string(a.size()));
}

inline std::vector<double> Copy(const Array& a) {
  return std::vector<double>(a.data(), a.data() + a.size());
}

// The two rig cameras (2, 3, 4) as row-major 3x4 matrices.
inline std::array<Mat34, 2> RigCameras(const Array& cameras) {
  RequireSize(cameras, 24, "cameras");
  std::array<Mat34, 2> out;
  for (int c = 0; c < 2; ++c)
    for (int i = 0; i < 12; ++i) out[c][i] = cameras.data()[12 * c + i];
  return out;
}

inline Mat33 Matrix33(const Array& a, const std::string& name) {
  RequireSize(a, 9, name);
  Mat33 out;
  for (int i = 0; i < 9; ++i) out[i] = a.data()[i];
  return out;
}

inline ceres::Solver::Options SolverOptions(const Tolerances& tolerances,
                                     ceres::LinearSolverType linear_solver) {
  ceres::Solver::Options o;
  o.minimizer_type = ceres::TRUST_REGION;
  o.trust_region_strategy_type = ceres::LEVENBERG_MARQUARDT;
  o.linear_solver_type = linear_solver;
  o.max_num_iterations = tolerances.max_iterations;
  o.function_tolerance = tolerances.function_tolerance;
  o.gradient_tolerance = tolerances.gradient_tolerance;
  o.parameter_tolerance = tolerances.parameter_tolerance;
  o.num_threads = 1;
  o.logging_type = ceres::SILENT;
  o.minimizer_progress_to_stdout = false;
  return o;
}

// Solve (without the GIL), then the residuals and, if asked, the Jacobian with
// columns in the order of `blocks` (their tangent sizes): a dict for Python.
inline py::dict SolveAndEvaluate(ceres::Problem& problem, ceres::Solver::Options options,
                          const std::vector<double*>& blocks, bool with_jacobian) {
  ceres::Solver::Summary summary;
  if (options.max_num_iterations > 0) {
    py::gil_scoped_release release;
    ceres::Solve(options, &problem, &summary);
  }
  ceres::Problem::EvaluateOptions evaluate;
  evaluate.parameter_blocks = blocks;
  double cost = 0.0;
  std::vector<double> residuals;
  ceres::CRSMatrix jacobian;
  const bool evaluated =
      problem.Evaluate(evaluate, &cost, &residuals, nullptr, with_jacobian ? &jacobian : nullptr);
  if (!evaluated) {  // a non-finite residual (a point at infinity): NaN rows, no Jacobian
    residuals.assign(problem.NumResiduals(), std::numeric_limits<double>::quiet_NaN());
    cost = std::numeric_limits<double>::quiet_NaN();
    with_jacobian = false;
  }
  py::dict out;
  out["evaluated"] = evaluated;
  out["residuals"] = Array(static_cast<py::ssize_t>(residuals.size()), residuals.data());
  out["cost"] = cost;
  const int steps = static_cast<int>(summary.iterations.size()) - 1;  // iteration 0: the start
  out["iterations"] = steps > 0 ? steps : 0;
  out["initial_cost"] = options.max_num_iterations > 0 ? summary.initial_cost : cost;
  out["termination"] = options.max_num_iterations > 0
                           ? std::string(ceres::TerminationTypeToString(summary.termination_type))
                           : std::string("NOT_RUN");
  out["message"] = summary.message;
  if (with_jacobian) {
    out["jacobian"] = py::make_tuple(
        Array(static_cast<py::ssize_t>(jacobian.values.size()), jacobian.values.data()),
        py::array_t<int>(static_cast<py::ssize_t>(jacobian.cols.size()), jacobian.cols.data()),
        py::array_t<int>(static_cast<py::ssize_t>(jacobian.rows.size()), jacobian.rows.data()),
        py::make_tuple(jacobian.num_rows, jacobian.num_cols));
  }
  return out;
}

// Registers the Devernay problems (devernay_problems.cc) in the module.
void BindDevernay(py::module_& m);

}  // namespace recon
}  // namespace rigcal
