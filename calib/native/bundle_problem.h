// Bundle adjustment of "cameras of a rig observe a known target at several
// positions" (rigcal.calib._bundle): the problem's inputs and outputs, and
// AdjustBundle, which builds the Ceres problem from bundle_costs.h's residuals
// and solves it.  Python (calib/bundle.py) validates every input before it
// reaches this code, so nothing here can trip a glog CHECK of Ceres (which
// would abort the interpreter); see "Safety" in bundle_problem.cc.
//
// Parameterization (Personnaz & Sturm 2002 §2.1-2.2: rotations by unit
// quaternions, translations by 3-vectors):
//   intrinsics[c]        (N_c,) the camera model's parameters (models.h); a
//                        per-camera mask of fixed entries uses SubsetManifold
//   cam_from_rig[c]      (7,) = (qw, qx, qy, qz, tx, ty, tz), x_cam = R(q) x_rig + t
//                        (Personnaz eq. 3, X' = R X + t)
//   rig_from_target[j]   (7,) likewise, x_rig = R(q) x_target + t (position j; eq. 4)
// Each pose is ONE parameter block on ProductManifold<QuaternionManifold,
// EuclideanManifold<3>>, so a position is the single block b_j = (q_j, t_j) of
// eq. 10 and one Schur e-block (tangent 6); the camera blocks form a.  Eq. 12
// (position j's measurements do not depend on b_k, k != j) is what makes J
// block-arrowhead (eq. 13) and the positions eliminable first.
// Ceres' QuaternionManifold updates q <- [cos|d|, sin|d| d/|d|] * q: a left
// perturbation by the rotation vector 2d.  Covariances are returned in the
// tangent (w, t) with w = 2d (radians), i.e. R <- Exp(w) R, t <- t + dt.
//
// Residual blocks: one per VIEW (camera c, position j) holding all its
// observations (bundle_costs.h); a robust loss acts on a block's whole squared
// norm, so with a loss (and when asked, group_views = false) each observation
// is its own block instead.  A splined camera's view is one block per knot patch
// of its points instead (bundle_patches.h, ModelOps::split).
#pragma once

#include <cstdint>
#include <functional>
#include <limits>
#include <string>
#include <vector>

#include "bundle_costs.h"

namespace rigcal::bundle {

// What the solver needs of a camera model, one row per registered model.
// (std::function: a configured model's operations carry its configuration,
// bundle_configured.h.)
// A model whose observations each touch few of its parameters (the splined models: the
// core and one patch of knots, bundle_patches.h): its intrinsics as several Ceres
// blocks, contiguous views into the one vector, and one residual block per (view,
// patch).  offsets empty (every registered model): one block, one residual per view.
struct IntrinsicsSplit {
  std::vector<int> offsets;  // (B + 1,) block b holds parameters [offsets[b], offsets[b+1])
  // The patch group (bundle_patches.h) of the patch a point in the camera frame (3,)
  // projects through (0 where not imageable); "patch" below is such a group's id.
  std::function<int(const double* point_in_cam)> patch_of;
  std::function<std::vector<int>(int patch)> patch_blocks;  // the blocks its residuals use
  std::function<ceres::CostFunction*(int patch, BlockData data)> make_patch_cost;  // over
  // patch_blocks(patch), cam_from_rig, rig_from_target [, warp]
  bool empty() const { return offsets.empty(); }
};

struct ModelOps {
  std::string name;
  int num_params;
  std::function<ceres::CostFunction*(BlockData data)> make_view_cost;      // the solver's block
  std::function<ceres::CostFunction*(BlockData data)> make_autodiff_cost;  // the reference
  std::function<bool(const double* intrinsics, const double* cam_from_rig,
                     const double* rig_from_target, const double* point_in_target,
                     double* pixel)> project;
  IntrinsicsSplit split;
};

// The model called `name` (a configured model's name with its configuration, e.g.
// splined_stereographic_order=3_Nx=16_Ny=12_fov_x_deg=100, too); std::invalid_argument
// if there is none.
const ModelOps& FindModel(const std::string& name);

// Options, already validated in Python (calib/bundle.py BundleOptions).
struct SolveOptions {
  bool vary_intrinsics = true;
  bool vary_extrinsics = true;
  bool vary_motion = true;
  int reference_camera = 0;  // its cam_from_rig is held fixed; -1: none
  std::vector<std::vector<int>> fixed_intrinsics;  // per camera: indices held fixed
  std::string loss = "none";                       // none | huber | cauchy
  double loss_scale = 1.0;                         // px (of the weighted residual)
  int max_iterations = 100;
  double function_tolerance = 1e-10;
  double gradient_tolerance = 1e-12;
  double parameter_tolerance = 1e-10;
  double outlier_threshold = std::numeric_limits<double>::infinity();  // px
  int max_outlier_rounds = 10;
  std::string linear_solver = "auto";  // or a Ceres name, e.g. "DENSE_SCHUR" (checked)
  bool compute_covariance = false;
  int num_threads = 1;
  bool group_views = true;  // one residual block per view (without a robust loss)
  bool compress_views = true;  // a view block as the R of its QR (CompressedViewCost)
  double initial_trust_region_radius = 1e6;
  // Per camera (empty: none): a prior r_i = scale_i (x[index_i] - target_i)
  // + cross_i (x[partner_i] - partner_target_i) on its intrinsics (IntrinsicsPriorCost;
  // partner_i -1 and cross_i 0 where a row weights one parameter; prior_partner and
  // the two others may be empty for none); indices checked in Python.
  std::vector<std::vector<int>> prior_index, prior_partner;
  std::vector<std::vector<double>> prior_target, prior_scale, prior_partner_target, prior_cross;
};

// K observations: observation k is target point point[k] seen by camera
// camera[k] at position position[k].
struct Observations {
  std::vector<int64_t> camera, position, point;
  std::vector<double> pixels;   // (K, 2)
  std::vector<double> weights;  // (K,)
  size_t size() const { return camera.size(); }
};

// All parameter blocks, preallocated: their addresses are Ceres' block ids.
struct Parameters {
  std::vector<const ModelOps*> models;
  std::vector<std::vector<double>> intrinsics;
  std::vector<PoseBlock> cam_from_rig;
  std::vector<PoseBlock> rig_from_target;
  std::vector<double> points_in_target;  // (P, 3)
  // The target's warp (kWarpSize,) and its basis (P, 3, kWarpSize): point i is
  // point_in_target_i + B_i warp.  warp_basis empty: the target is rigid as given.
  std::vector<double> warp, warp_basis;
  bool warped() const { return !warp_basis.empty(); }
  // A target of several boards (MC-Calib's calibration object): point i lies on board
  // point_board[i] and is given in that board's frame; object_from_board[b] (B,) places
  // board b in the target ("object") frame, board 0's (its block stays the identity and
  // out of the problem: the gauge).  Empty: one rigid target.
  std::vector<PoseBlock> object_from_board;
  std::vector<int64_t> point_board;  // (P,) in [0, B)
  bool boarded() const { return !object_from_board.empty(); }
};

// The pose block (unit quaternion, translation) of R (3x3, row major) and t (3,).
PoseBlock PoseFromMatrix(const double* R, const double* t);

struct CovarianceBlock {  // one free block's rows in the camera covariance matrix
  std::string kind;       // "intrinsics" | "cam_from_rig" | "target_warp" (camera -1)
                          // | "object_from_board" (camera = the board)
  int camera;
  std::vector<int> parameters;  // intrinsics: free parameter indices; pose: 0..5 tangent
};

// Ceres' time split summed over every solve of a run (outlier rounds and the cuts of a
// split camera's solve, Run): where a solve's time goes (bench/bundle.py --timings).
struct SolveProfile {
  int solves = 0;
  int successful_steps = 0, unsuccessful_steps = 0;
  int residual_blocks = 0, parameter_blocks = 0;  // of the last solve
  double preprocessor = 0.0, residual_evaluation = 0.0, jacobian_evaluation = 0.0,
         linear_solver = 0.0, minimizer = 0.0, postprocessor = 0.0, total = 0.0;  // s
  // After each iteration of each solve (iteration 0, the start, of every solve too): the
  // seconds since the run began and Ceres' cost then.  (I,) each
  std::vector<double> seconds, cost;
};

struct SolveOutput {
  std::vector<std::vector<double>> intrinsics;
  std::vector<PoseBlock> cam_from_rig, rig_from_target;
  std::vector<PoseBlock> object_from_board;  // (B,) or empty
  std::vector<double> warp;        // (kWarpSize,) or empty
  std::vector<double> residuals;   // (K, 2) unweighted pixel - observed, px
  std::vector<int> outlier_round;  // (K,) -1 inlier, else the round that rejected it
  int iterations = 0;
  int rounds = 0;
  std::string termination, message, linear_solver, report;
  SolveProfile profile;
  double initial_cost = 0.0, final_cost = 0.0;
  std::string covariance_status = "not requested";
  std::vector<CovarianceBlock> covariance_blocks;
  std::vector<double> camera_covariance;  // (F, F) tangent, unscaled (J^T W J)^-1
  std::vector<double> motion_covariance;  // (M, 6, 6), NaN where not free
};

// Solves the problem (outlier rounds, then the covariance when asked) and
// returns the estimate.  Touches no Python object: callers release the GIL.
SolveOutput AdjustBundle(Parameters params, Observations obs, const SolveOptions& options);

}  // namespace rigcal::bundle
