// The least-squares engine of recon (Ceres): rigcal.recon._least_squares.
// Python (recon/least_squares.py) validates every input before it reaches this
// file (shapes, finite values, index ranges, counts), and each function here
// checks sizes and indices again and throws std::invalid_argument (ValueError)
// rather than let a glog CHECK of Ceres abort the interpreter.
//
// Problems (residuals.h and devernay_residuals.h have the functors and the parameter
// blocks; the three Devernay ones live in devernay_problems.cc, solver.h the shared
// checks and solve):
//   solve_transfer       Devernay & Faugeras 1995 §5: L (8) and the displacements
//                        D_{k,k+1} (6 each), transfer distance in image or disparity
//                        space, optional zero-skew and square-pixel rows
//   solve_bundle         the Devernay bundle: L, D_0k (k >= 1) and the Euclidean
//                        points at position 0, every observed pixel
//   solve_rig_bundle     the Devernay bundle with F free: both cameras' intrinsics,
//                        camera 1's pose (baseline on a sphere), the motions and points
//   projective_bundle    Faugeras et al. 1995 §2.5.2: cameras (12) and points (4),
//                        each on a sphere (the scales are gauges)
//   epipolar_adjust      §2.5.1: the cameras only, distances to epipolar lines
//   refine_fundamental   the rank-2 F (7 parameters), Sampson or symmetric distance
//   refine_collineation  H (16, on a sphere) between two projective reconstructions
//   fit_orthogonality    Faugeras et al. 1995 §3.3: the affine change (5) making
//                        pairs of directions orthogonal (the Euclidean upgrade)
//   fit_scaled_rotations the plane at infinity (3) making normalized cameras scaled
//                        rotations (the known-K upgrade of fountain.py)
//   fit_square_pixels    the correction (8) of a Euclidean frame making cameras'
//                        pixels square and unskewed (self_calibration.py)
// Each returns the solution, its residuals and (where asked) the Jacobian at it,
// residuals in the order the rows were given, constraint rows last.
//
// Safety (Ceres CHECKs this usage can reach, and why they cannot fire):
//   - parameter blocks live in vectors sized once before any is added (stable
//     pointers), each added with its final size; no residual uses a block twice;
//   - manifolds and orderings name only blocks of the problem;
//   - every index into the blocks is range-checked before the problem is built;
//   - Problem::Evaluate runs after Solve, on the same blocks.
#include <ceres/ceres.h>
#include <glog/logging.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "residuals.h"
#include "solver.h"

namespace rigcal {
namespace recon {
namespace {

// ------------------------------------------------ projective problems (§2.5) --

// Levenberg's damping mu I (no Jacobi scaling), mu starting at 1e-4 of the mean
// curvature (the mean of diag J^T J), as the paper's LM.  The 15 directions of the
// projective gauge are flat: Ceres' default (Marquardt's diag(J^T J) on a
// Jacobi-scaled problem) let the frame drift to an ill-conditioned one (VGG house,
// block 5..8: points' singular-value ratio 0.25 -> 0.07), and the linear steps
// after it (intersections, gluing) lost accuracy (3-D error 1.0 % -> 4.2 %);
// mu I keeps each step shortest in the parameters themselves.
// (A start that cannot be evaluated fails in Solve, reported as `evaluated`.)
void UseLevenbergDamping(ceres::Problem& problem, ceres::Solver::Options& options) {
  double start_cost = 0.0;
  ceres::CRSMatrix start_jacobian;
  problem.Evaluate(ceres::Problem::EvaluateOptions(), &start_cost, nullptr, nullptr,
                   &start_jacobian);
  double squares = 0.0;
  for (double v : start_jacobian.values) squares += v * v;
  const double mean_curvature = squares / std::max(start_jacobian.num_cols, 1);
  options.jacobi_scaling = false;
  options.min_lm_diagonal = options.max_lm_diagonal = 1.0;
  if (std::isfinite(mean_curvature) && mean_curvature > 0)
    options.initial_trust_region_radius = 1.0 / (1e-4 * mean_curvature);
}

// cameras (V, 12), unit norm; pairs (K, 2) of views; per pair, its tracks' normalized
// coordinates, consecutive in xa (M, 2) (in view a) and xb (M, 2) (in view b), counts
// (K,) of them; scales (V,) > 0.  Residuals: per pair, per track, 2 (epipolar_line).
py::dict EpipolarAdjust(const Array& cameras, const IndexArray& pairs, const IndexArray& counts,
                        const Array& xa, const Array& xb, const Array& scales,
                        int max_iterations, double function_tolerance) {
  Require(cameras.ndim() == 2 && cameras.shape(1) == 12, "cameras: expected shape (V, 12)");
  const py::ssize_t V = cameras.shape(0), K = counts.size();
  Require(V > 1 && K > 0, "epipolar_adjust: needs 2 views and a pair");
  RequireSize(pairs, 2 * K, "pairs");
  RequireSize(scales, V, "scales");
  py::ssize_t total = 0;
  for (py::ssize_t k = 0; k < K; ++k) {
    Require(counts.data()[k] > 0, "counts: must be positive");
    total += counts.data()[k];
    for (int e = 0; e < 2; ++e)
      Require(pairs.data()[2 * k + e] >= 0 && pairs.data()[2 * k + e] < V,
              "pairs: view index out of range");
    Require(pairs.data()[2 * k] != pairs.data()[2 * k + 1], "pairs: two different views");
  }
  RequireSize(xa, 2 * total, "xa");
  RequireSize(xb, 2 * total, "xb");
  for (py::ssize_t v = 0; v < V; ++v) Require(scales.data()[v] > 0, "scales: must be positive");
  std::vector<double> P = Copy(cameras);
  ceres::Problem problem;
  for (py::ssize_t v = 0; v < V; ++v)
    problem.AddParameterBlock(P.data() + 12 * v, 12, new ceres::SphereManifold<12>());
  py::ssize_t first = 0;
  for (py::ssize_t k = 0; k < K; ++k) {
    const int64_t a = pairs.data()[2 * k], b = pairs.data()[2 * k + 1];
    const py::ssize_t m = counts.data()[k];
    std::vector<double> in_a(xa.data() + 2 * first, xa.data() + 2 * (first + m)),
        in_b(xb.data() + 2 * first, xb.data() + 2 * (first + m));
    problem.AddResidualBlock(
        EpipolarLineErrors::Create(in_a, in_b, scales.data()[a], scales.data()[b]), nullptr,
        P.data() + 12 * a, P.data() + 12 * b);
    first += m;
  }
  Tolerances tolerances;
  tolerances.max_iterations = max_iterations;
  tolerances.function_tolerance = function_tolerance;
  tolerances.parameter_tolerance = 1e-8;
  tolerances.gradient_tolerance = 1e-10;
  ceres::Solver::Options options = SolverOptions(tolerances, ceres::DENSE_QR);
  UseLevenbergDamping(problem, options);
  py::dict out = SolveAndEvaluate(problem, options, {}, false);
  out["cameras"] = Array({V, py::ssize_t{12}}, P.data());
  return out;
}

// ----------------------------------------------- projective bundle (§2.5.2) --

// cameras (V, 12), points (T, 4), both of unit norm; observations: view (m,),
// track (m,) into points, xn (m, 2) normalized coordinates, scale (m,) > 0.
py::dict ProjectiveBundle(const Array& cameras, const Array& points, const IndexArray& view,
                          const IndexArray& track, const Array& xn, const Array& scale,
                          int max_iterations, double function_tolerance) {
  Require(cameras.ndim() == 2 && cameras.shape(1) == 12, "cameras: expected shape (V, 12)");
  Require(points.ndim() == 2 && points.shape(1) == 4, "points: expected shape (T, 4)");
  const py::ssize_t V = cameras.shape(0), T = points.shape(0), m = view.size();
  Require(V > 0 && T > 0 && m > 0, "projective_bundle: needs cameras, points, observations");
  Require(track.size() == m && scale.size() == m, "track, scale: one per observation");
  RequireSize(xn, 2 * m, "xn");
  for (py::ssize_t k = 0; k < m; ++k) {
    Require(view.data()[k] >= 0 && view.data()[k] < V, "view: index out of range");
    Require(track.data()[k] >= 0 && track.data()[k] < T, "track: index out of range");
    Require(scale.data()[k] > 0, "scale: must be positive");
  }
  std::vector<double> P = Copy(cameras), X = Copy(points);
  ceres::Problem problem;
  auto ordering = std::make_shared<ceres::ParameterBlockOrdering>();
  for (py::ssize_t v = 0; v < V; ++v) {
    problem.AddParameterBlock(P.data() + 12 * v, 12, new ceres::SphereManifold<12>());
    ordering->AddElementToGroup(P.data() + 12 * v, 1);
  }
  for (py::ssize_t i = 0; i < T; ++i) {
    problem.AddParameterBlock(X.data() + 4 * i, 4, new ceres::SphereManifold<4>());
    ordering->AddElementToGroup(X.data() + 4 * i, 0);
  }
  for (py::ssize_t k = 0; k < m; ++k)
    problem.AddResidualBlock(
        ProjectiveReprojectionError::Create(xn.data() + 2 * k, scale.data()[k]), nullptr,
        P.data() + 12 * view.data()[k], X.data() + 4 * track.data()[k]);
  Tolerances tolerances;
  tolerances.max_iterations = max_iterations;
  tolerances.function_tolerance = function_tolerance;
  tolerances.parameter_tolerance = 1e-8;
  tolerances.gradient_tolerance = 1e-10;
  const bool sparse = ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::SUITE_SPARSE) ||
                      ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::EIGEN_SPARSE);
  // Dense Schur complement up to a few hundred camera parameters, sparse beyond.
  ceres::Solver::Options options = SolverOptions(
      tolerances, 11 * V <= 500 || !sparse ? ceres::DENSE_SCHUR : ceres::SPARSE_SCHUR);
  options.linear_solver_ordering = ordering;
  UseLevenbergDamping(problem, options);
  py::dict out = SolveAndEvaluate(problem, options, {}, false);
  out["cameras"] = Array({V, py::ssize_t{12}}, P.data());
  out["points"] = Array({T, py::ssize_t{4}}, X.data());
  return out;
}

// ---------------------------------------------------- F and collineation --

// rank2 (7) start; U0, V0, T0, T1 (3, 3); x0, x1 (N, 2) pixels; distance
// "sampson" (N residuals) or "symmetric" (2N: per match, to the line in image 1
// then in image 0).  Jacobian (rows, 7) at the solution.
py::dict RefineFundamental(const Array& rank2, const Array& U0, const Array& V0,
                           const Array& T0, const Array& T1, const Array& x0, const Array& x1,
                           const std::string& distance, int max_iterations) {
  RequireSize(rank2, 7, "rank2");
  Require(x0.ndim() == 2 && x0.shape(1) == 2, "x0: expected shape (N, 2)");
  const py::ssize_t n = x0.shape(0);
  Require(n > 0, "x0: needs matches");
  RequireSize(x1, 2 * n, "x1");
  Require(distance == "sampson" || distance == "symmetric", "distance: 'sampson' or 'symmetric'");
  const Mat33 u0 = Matrix33(U0, "U0"), v0 = Matrix33(V0, "V0"), t0 = Matrix33(T0, "T0"),
              t1 = Matrix33(T1, "T1");
  std::vector<double> params = Copy(rank2);
  ceres::Problem problem;
  problem.AddParameterBlock(params.data(), 7);
  std::vector<double> a(x0.data(), x0.data() + 2 * n), b(x1.data(), x1.data() + 2 * n);
  problem.AddResidualBlock(distance == "sampson"
                               ? EpipolarErrors<1>::Create(u0, v0, t0, t1, a, b)
                               : EpipolarErrors<2>::Create(u0, v0, t0, t1, a, b),
                           nullptr, params.data());
  Tolerances tolerances;
  tolerances.max_iterations = max_iterations;
  tolerances.function_tolerance = 1e-14;
  tolerances.parameter_tolerance = 1e-14;
  tolerances.gradient_tolerance = 1e-16;
  py::dict out = SolveAndEvaluate(problem, SolverOptions(tolerances, ceres::DENSE_QR),
                                  {params.data()}, true);
  out["rank2"] = Array(7, params.data());
  return out;
}

// H (16) start, unit norm; points (N, 4) at position 1; pixels (N, 4) at
// position 2 (camera 0 x, y, camera 1 x, y); cameras (2, 3, 4).
py::dict RefineCollineation(const Array& H, const Array& points, const Array& pixels,
                            const Array& cameras, int max_iterations) {
  RequireSize(H, 16, "H");
  Require(points.ndim() == 2 && points.shape(1) == 4, "points: expected shape (N, 4)");
  const py::ssize_t n = points.shape(0);
  Require(n > 0, "points: needs points");
  RequireSize(pixels, 4 * n, "pixels");
  const auto rig = RigCameras(cameras);
  std::vector<double> h = Copy(H);
  ceres::Problem problem;
  problem.AddParameterBlock(h.data(), 16, new ceres::SphereManifold<16>());
  for (py::ssize_t k = 0; k < n; ++k)
    problem.AddResidualBlock(
        CollineationImageError::Create(rig[0], rig[1], points.data() + 4 * k,
                                       pixels.data() + 4 * k),
        nullptr, h.data());
  Tolerances tolerances;
  tolerances.max_iterations = max_iterations;
  py::dict out = SolveAndEvaluate(problem, SolverOptions(tolerances, ceres::DENSE_QR), {}, false);
  out["H"] = Array(16, h.data());
  return out;
}

// ------------------------------------------------- Euclidean upgrades (§3) --

// A problem of the one block `params` (dense QR, the default tolerances): the dict of
// SolveAndEvaluate with the Jacobian, and the solution under `name`.
py::dict SolveOneBlock(ceres::Problem& problem, std::vector<double>& params, const char* name,
                       int max_iterations) {
  Tolerances tolerances;
  tolerances.max_iterations = max_iterations;
  py::dict out = SolveAndEvaluate(problem, SolverOptions(tolerances, ceres::DENSE_QR),
                                  {params.data()}, true);
  out[name] = Array(static_cast<py::ssize_t>(params.size()), params.data());
  return out;
}

// affine (5) start; directions (D, 3) in the base affine frame; pairs (Q, 2) of
// orthogonal directions.  Residuals (Q,): the cosines; Jacobian (Q, 5).
py::dict FitOrthogonality(const Array& affine, const Array& directions, const IndexArray& pairs,
                          int max_iterations) {
  RequireSize(affine, 5, "affine");
  Require(directions.ndim() == 2 && directions.shape(1) == 3,
          "directions: expected shape (D, 3)");
  const py::ssize_t count = directions.shape(0), q = pairs.size() / 2;
  Require(q > 0 && pairs.size() == 2 * q, "pairs: expected shape (Q, 2), Q >= 1");
  for (py::ssize_t k = 0; k < 2 * q; ++k)
    Require(pairs.data()[k] >= 0 && pairs.data()[k] < count, "pairs: index out of range");
  std::vector<double> params = Copy(affine);
  ceres::Problem problem;
  problem.AddParameterBlock(params.data(), 5);
  for (py::ssize_t k = 0; k < q; ++k)
    problem.AddResidualBlock(
        OrthogonalDirectionsError::Create(directions.data() + 3 * pairs.data()[2 * k],
                                          directions.data() + 3 * pairs.data()[2 * k + 1]),
        nullptr, params.data());
  return SolveOneBlock(problem, params, "affine", max_iterations);
}

// One parameter block of N, x its start, and one residual block per camera of
// cameras (V, 3, 4) (Cost::Create(camera)): the fits below.
template <int N, class Cost>
py::dict FitPerCamera(const Array& x, const Array& cameras, const char* name,
                      int max_iterations) {
  RequireSize(x, N, name);
  Require(cameras.ndim() == 3 && cameras.shape(1) == 3 && cameras.shape(2) == 4,
          "cameras: expected shape (V, 3, 4)");
  const py::ssize_t count = cameras.shape(0);
  Require(count > 0, "cameras: needs cameras");
  std::vector<double> params = Copy(x);
  ceres::Problem problem;
  problem.AddParameterBlock(params.data(), N);
  for (py::ssize_t j = 0; j < count; ++j)
    problem.AddResidualBlock(Cost::Create(cameras.data() + 12 * j), nullptr, params.data());
  return SolveOneBlock(problem, params, name, max_iterations);
}

// v (3) start; cameras (V, 3, 4) K^-1 P_j in the frame where K^-1 P_0 = [I | 0].
// Residuals (6 V,): per camera, the upper triangle of N N^T / (tr / 3) - I;
// Jacobian (6 V, 3).
py::dict FitScaledRotations(const Array& v, const Array& cameras, int max_iterations) {
  return FitPerCamera<3, ScaledRotationError>(v, cameras, "v", max_iterations);
}

// x (8) start: a01 a02 a11 a12 a22 q0 q1 q2; cameras (V, 3, 4) E_j of the start frame.
// Residuals (2 V,): per camera skew and fy / fx - 1; Jacobian (2 V, 8).
py::dict FitSquarePixels(const Array& x, const Array& cameras, int max_iterations) {
  return FitPerCamera<8, SelfCalibrationError>(x, cameras, "x", max_iterations);
}

}  // namespace
}  // namespace recon
}  // namespace rigcal

PYBIND11_MODULE(_least_squares, m) {
  // Ceres logs through glog; its warnings are facts the results report themselves.
  FLAGS_minloglevel = google::GLOG_ERROR;
  namespace r = rigcal::recon;
  m.doc() = "recon's least-squares problems (Ceres); use rigcal.recon.least_squares instead";
  r::BindDevernay(m);
  m.def("projective_bundle", &r::ProjectiveBundle, py::arg("cameras"), py::arg("points"),
        py::arg("view"), py::arg("track"), py::arg("xn"), py::arg("scale"),
        py::arg("max_iterations"), py::arg("function_tolerance"));
  m.def("epipolar_adjust", &r::EpipolarAdjust, py::arg("cameras"), py::arg("pairs"),
        py::arg("counts"), py::arg("xa"), py::arg("xb"), py::arg("scales"),
        py::arg("max_iterations"), py::arg("function_tolerance"));
  m.def("refine_fundamental", &r::RefineFundamental, py::arg("rank2"), py::arg("U0"),
        py::arg("V0"), py::arg("T0"), py::arg("T1"), py::arg("x0"), py::arg("x1"),
        py::arg("distance"), py::arg("max_iterations"));
  m.def("refine_collineation", &r::RefineCollineation, py::arg("H"), py::arg("points"),
        py::arg("pixels"), py::arg("cameras"), py::arg("max_iterations"));
  m.def("fit_orthogonality", &r::FitOrthogonality, py::arg("affine"), py::arg("directions"),
        py::arg("pairs"), py::arg("max_iterations"));
  m.def("fit_scaled_rotations", &r::FitScaledRotations, py::arg("v"), py::arg("cameras"),
        py::arg("max_iterations"));
  m.def("fit_square_pixels", &r::FitSquarePixels, py::arg("x"), py::arg("cameras"),
        py::arg("max_iterations"));
}
