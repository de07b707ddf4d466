// The Devernay problems of recon's least-squares engine (rigcal.recon._least_squares,
// registered by least_squares.cc through BindDevernay): §5's transfer, the Devernay
// bundle over L and the rig bundle with F free.  Inputs are checked as in
// least_squares.cc (solver.h).
#include <ceres/ceres.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <memory>
#include <string>
#include <vector>

#include "devernay_residuals.h"
#include "solver.h"

namespace rigcal {
namespace recon {
namespace {

// ------------------------------------------------------------ Devernay §5 --

// The optional rows on L, last and in this order: zero skew (2), square pixels (2).
template <typename Rig>
void AddIntrinsicConstraints(ceres::Problem& problem, const Rig& rig, double sign,
                             double skew_weight, double aspect_weight, double* lower) {
  if (skew_weight > 0)
    problem.AddResidualBlock(ZeroSkewError::Create(rig[0], rig[1], sign, skew_weight), nullptr,
                             lower);
  if (aspect_weight > 0)
    problem.AddResidualBlock(SquarePixelsError::Create(rig[0], rig[1], sign, aspect_weight),
                             nullptr, lower);
}

// points (R, 4) projective points at position k of pair[r]; targets (R, 4): the
// pixels at k+1 (camera 0 x, y, camera 1 x, y) for "image", the projective point
// at k+1 for "disparity"; pair (R,) indices into displacements (K, 6).
py::dict SolveTransfer(const Array& lower, double sign, const Array& displacements,
                       const Array& points, const Array& targets, const IndexArray& pair,
                       const std::string& space, const Array& cameras, double skew_weight,
                       double aspect_weight, int max_iterations) {
  RequireSize(lower, kLowerSize, "lower");
  Require(displacements.ndim() == 2 && displacements.shape(1) == kDisplacementSize,
          "displacements: expected shape (K, 6)");
  const py::ssize_t rows = pair.size(), count = displacements.shape(0);
  Require(rows > 0 && count > 0, "solve_transfer: needs rows and displacements");
  RequireSize(points, 4 * rows, "points");
  RequireSize(targets, 4 * rows, "targets");
  Require(space == "image" || space == "disparity", "space: 'image' or 'disparity'");
  Require(sign == 1.0 || sign == -1.0, "sign: +1 or -1");
  const auto rig = RigCameras(cameras);
  for (py::ssize_t r = 0; r < rows; ++r)
    Require(pair.data()[r] >= 0 && pair.data()[r] < count, "pair: index out of range");

  std::vector<double> L = Copy(lower), D = Copy(displacements);
  ceres::Problem problem;
  problem.AddParameterBlock(L.data(), kLowerSize);
  std::vector<double*> blocks = {L.data()};
  for (py::ssize_t k = 0; k < count; ++k) {
    problem.AddParameterBlock(D.data() + kDisplacementSize * k, kDisplacementSize);
    blocks.push_back(D.data() + kDisplacementSize * k);
  }
  for (py::ssize_t r = 0; r < rows; ++r) {
    const double* point = points.data() + 4 * r;
    const double* target = targets.data() + 4 * r;
    ceres::CostFunction* cost =
        space == "image" ? TransferImageError::Create(rig[0], rig[1], point, target, sign)
                         : TransferDisparityError::Create(point, target, sign);
    problem.AddResidualBlock(cost, nullptr, L.data(),
                             D.data() + kDisplacementSize * pair.data()[r]);
  }
  AddIntrinsicConstraints(problem, rig, sign, skew_weight, aspect_weight, L.data());
  Tolerances tolerances;
  tolerances.max_iterations = max_iterations;
  py::dict out = SolveAndEvaluate(problem, SolverOptions(tolerances, ceres::DENSE_QR), blocks,
                                  true);
  out["lower"] = Array(kLowerSize, L.data());
  out["displacements"] = Array({count, py::ssize_t{kDisplacementSize}}, D.data());
  return out;
}

// The bundles' motions (K, 6), points (M, 3) and observations (position in 0..K, 0:
// identity; point in 0..M-1; pixels (m, 4)): shapes and index ranges.
void CheckObservations(const Array& motions, const Array& points, const IndexArray& position,
                       const IndexArray& point, const Array& pixels, const std::string& name) {
  Require(motions.ndim() == 2 && motions.shape(1) == kDisplacementSize,
          "motions: expected shape (K, 6)");
  Require(points.ndim() == 2 && points.shape(1) == kPointSize, "points: expected shape (M, 3)");
  const py::ssize_t m = position.size(), moving = motions.shape(0), count = points.shape(0);
  Require(m > 0 && count > 0, name + ": needs observations and points");
  Require(point.size() == m, "point: one per observation");
  RequireSize(pixels, 4 * m, "pixels");
  for (py::ssize_t k = 0; k < m; ++k) {
    Require(position.data()[k] >= 0 && position.data()[k] <= moving,
            "position: index out of range");
    Require(point.data()[k] >= 0 && point.data()[k] < count, "point: index out of range");
  }
}

// The motions (6 each) and the points (3 each, eliminated first: Schur) as blocks.
void AddMotionsAndPoints(ceres::Problem& problem, ceres::ParameterBlockOrdering& ordering,
                         std::vector<double>& motions, std::vector<double>& points,
                         std::vector<double*>& blocks) {
  for (size_t k = 0; k < motions.size(); k += kDisplacementSize) {
    problem.AddParameterBlock(motions.data() + k, kDisplacementSize);
    ordering.AddElementToGroup(motions.data() + k, 1);
    blocks.push_back(motions.data() + k);
  }
  for (size_t i = 0; i < points.size(); i += kPointSize) {
    problem.AddParameterBlock(points.data() + i, kPointSize);
    ordering.AddElementToGroup(points.data() + i, 0);
    blocks.push_back(points.data() + i);
  }
}

// ------------------------------------------------------- Devernay bundle --

// motions (n-1, 6) D_0k for k = 1..n-1; points (M, 3) at position 0;
// observations: position (m,) in 0..n-1, point (m,) in 0..M-1, pixels (m, 4).
py::dict SolveBundle(const Array& lower, double sign, const Array& motions, const Array& points,
                     const IndexArray& position, const IndexArray& point,
                     const Array& pixels, const Array& cameras, double skew_weight,
                     double aspect_weight, int max_iterations) {
  RequireSize(lower, kLowerSize, "lower");
  CheckObservations(motions, points, position, point, pixels, "solve_bundle");
  Require(sign == 1.0 || sign == -1.0, "sign: +1 or -1");
  const auto rig = RigCameras(cameras);
  const py::ssize_t m = position.size(), moving = motions.shape(0), count = points.shape(0);

  std::vector<double> L = Copy(lower), D = Copy(motions), X = Copy(points);
  ceres::Problem problem;
  auto ordering = std::make_shared<ceres::ParameterBlockOrdering>();
  problem.AddParameterBlock(L.data(), kLowerSize);
  ordering->AddElementToGroup(L.data(), 1);
  std::vector<double*> blocks = {L.data()};
  AddMotionsAndPoints(problem, *ordering, D, X, blocks);
  for (py::ssize_t k = 0; k < m; ++k) {
    const int64_t at = position.data()[k];
    double* x = X.data() + kPointSize * point.data()[k];
    const double* observed = pixels.data() + 4 * k;
    if (at == 0)
      problem.AddResidualBlock(
          FirstPositionReprojectionError::Create(rig[0], rig[1], observed, sign), nullptr,
          L.data(), x);
    else
      problem.AddResidualBlock(
          EuclideanReprojectionError::Create(rig[0], rig[1], observed, sign), nullptr, L.data(),
          D.data() + kDisplacementSize * (at - 1), x);
  }
  AddIntrinsicConstraints(problem, rig, sign, skew_weight, aspect_weight, L.data());
  Tolerances tolerances;
  tolerances.max_iterations = max_iterations;
  ceres::Solver::Options options = SolverOptions(tolerances, ceres::DENSE_SCHUR);
  options.linear_solver_ordering = ordering;
  py::dict out = SolveAndEvaluate(problem, options, blocks, true);
  out["lower"] = Array(kLowerSize, L.data());
  out["motions"] = Array({moving, py::ssize_t{kDisplacementSize}}, D.data());
  out["points"] = Array({count, py::ssize_t{kPointSize}}, X.data());
  return out;
}

// --------------------------------------------------- Euclidean rig bundle --

// intrinsics (10), rotation (3), baseline (3, unit); motions (K, 6) of the positions
// labelled 1..K; points (M, 3); observations: position (m,) in 0..K (0: a reference),
// point (m,) in 0..M-1, pixels (m, 4); fixed: indices of intrinsics held constant.
py::dict SolveRigBundle(const Array& intrinsics, const Array& rotation, const Array& baseline,
                        const Array& motions, const Array& points, const IndexArray& position,
                        const IndexArray& point, const Array& pixels, const IndexArray& fixed,
                        int max_iterations) {
  RequireSize(intrinsics, 10, "intrinsics");
  RequireSize(rotation, 3, "rotation");
  RequireSize(baseline, 3, "baseline");
  CheckObservations(motions, points, position, point, pixels, "solve_rig_bundle");
  const py::ssize_t m = position.size(), moving = motions.shape(0), count = points.shape(0);
  std::vector<int> constant;
  for (py::ssize_t i = 0; i < fixed.size(); ++i) {
    Require(fixed.data()[i] >= 0 && fixed.data()[i] < 10, "fixed: index out of range");
    if (std::find(constant.begin(), constant.end(), fixed.data()[i]) == constant.end())
      constant.push_back(static_cast<int>(fixed.data()[i]));
  }
  Require(constant.size() < 10, "fixed: at least one intrinsic must be free");

  std::vector<double> K = Copy(intrinsics), R = Copy(rotation), b = Copy(baseline),
                      D = Copy(motions), X = Copy(points);
  ceres::Problem problem;
  auto ordering = std::make_shared<ceres::ParameterBlockOrdering>();
  if (constant.empty())
    problem.AddParameterBlock(K.data(), 10);
  else
    problem.AddParameterBlock(K.data(), 10, new ceres::SubsetManifold(10, constant));
  problem.AddParameterBlock(R.data(), 3);
  problem.AddParameterBlock(b.data(), 3, new ceres::SphereManifold<3>());
  std::vector<double*> blocks = {K.data(), R.data(), b.data()};
  for (double* block : blocks) ordering->AddElementToGroup(block, 1);
  AddMotionsAndPoints(problem, *ordering, D, X, blocks);
  for (py::ssize_t k = 0; k < m; ++k) {
    const int64_t at = position.data()[k];
    double* x = X.data() + kPointSize * point.data()[k];
    const double* observed = pixels.data() + 4 * k;
    if (at == 0)
      problem.AddResidualBlock(RigReferenceReprojectionError::Create(observed), nullptr,
                               K.data(), R.data(), b.data(), x);
    else
      problem.AddResidualBlock(RigReprojectionError::Create(observed), nullptr, K.data(),
                               R.data(), b.data(), D.data() + kDisplacementSize * (at - 1), x);
  }
  Tolerances tolerances;
  tolerances.max_iterations = max_iterations;
  ceres::Solver::Options options = SolverOptions(tolerances, ceres::DENSE_SCHUR);
  options.linear_solver_ordering = ordering;
  py::dict out = SolveAndEvaluate(problem, options, blocks, true);
  out["intrinsics"] = Array(10, K.data());
  out["rotation"] = Array(3, R.data());
  out["baseline"] = Array(3, b.data());
  out["motions"] = Array({moving, py::ssize_t{kDisplacementSize}}, D.data());
  out["points"] = Array({count, py::ssize_t{kPointSize}}, X.data());
  return out;
}

}  // namespace

void BindDevernay(py::module_& m) {
  m.def("solve_transfer", &SolveTransfer, py::arg("lower"), py::arg("sign"),
        py::arg("displacements"), py::arg("points"), py::arg("targets"), py::arg("pair"),
        py::arg("space"), py::arg("cameras"), py::arg("skew_weight"), py::arg("aspect_weight"),
        py::arg("max_iterations"));
  m.def("solve_bundle", &SolveBundle, py::arg("lower"), py::arg("sign"), py::arg("motions"),
        py::arg("points"), py::arg("position"), py::arg("point"), py::arg("pixels"),
        py::arg("cameras"), py::arg("skew_weight"), py::arg("aspect_weight"),
        py::arg("max_iterations"));
  m.def("solve_rig_bundle", &SolveRigBundle, py::arg("intrinsics"), py::arg("rotation"),
        py::arg("baseline"), py::arg("motions"), py::arg("points"), py::arg("position"),
        py::arg("point"), py::arg("pixels"), py::arg("fixed"), py::arg("max_iterations"));
}

}  // namespace recon
}  // namespace rigcal
