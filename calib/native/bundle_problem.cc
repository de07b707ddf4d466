// The bundle adjuster's problem and solver (declared in bundle_problem.h):
// residual blocks per view (or per observation with a robust loss), manifolds
// and constness by the LM / SLM choices of Personnaz §4.1, the linear solver by
// problem size (positions eliminated first), outlier rounds, and the
// covariance of the free blocks.
//
// Safety (Ceres CHECKs this usage can reach, and why they cannot fire):
//   - parameter blocks are preallocated and never reallocated (stable
//     pointers), each added with its final size; no block appears twice in a
//     residual (distinct buffers);
//   - manifolds/constness are set only on blocks that are in the problem;
//   - RemoveResidualBlock is called once per id (enable_fast_removal);
//   - the elimination ordering holds exactly the problem's parameter blocks;
//   - Covariance: only free blocks, no duplicate pairs, and blocks are read
//     only after Compute() succeeded (a rank-deficient problem returns false,
//     which is reported as a status).
#include "bundle_problem.h"

#include <ceres/ceres.h>
#include <ceres/rotation.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <functional>
#include <limits>
#include <map>
#include <memory>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "bundle_boards.h"
#include "bundle_configured.h"
#include "bundle_costs.h"

namespace rigcal::bundle {
namespace {

using PoseManifold = ceres::ProductManifold<ceres::QuaternionManifold, ceres::EuclideanManifold<3>>;

// The observations (indices k) of one residual block and its Ceres id
// (nullptr once every observation was rejected).
struct ResidualGroup {
  int64_t camera, position, board;  // board: 0 for a one-board target
  std::vector<size_t> observations;
  ceres::ResidualBlockId id;
  int patch = -1;  // a split camera's (ModelOps::split): the patch of its residual block
};

// Regroupings of split cameras' points per outlier round (Repatch), each a cut of the
// round's solve: a bound against points circling a cell boundary.
constexpr int kMaxRepatches = 100;
// The share of points out of their patch that cuts a solve: while the start is far, many
// cross at once, and a solve that went on with them would follow another function (on
// BoofCV's fisheye chessboard, into another minimum: 0.68 px instead of 0.646 px RMS);
// a few stragglers are regrouped when the solve ends.  Each cut costs a solve's setup
// (Ceres' preprocessing, a symbolic factorization).
constexpr double kCutFraction = 0.01;

// The function tolerance, on accepted steps only: a solve ends when a step it takes lowers
// the cost by less than tolerance x cost.  Ceres' own test ends a solve on any candidate
// whose cost change is that small, a rejected one too: a step a little uphill in a flat
// valley (a splined camera's knots) or a first step from a restored trust region, where
// the cost was still falling by more per step (on the cv::omnidir tutorial's odd views
// it stopped 2.7e-5 of the cost above the optimum, which then fell by ~4e-6 a step).
class FunctionTolerance final : public ceres::IterationCallback {
 public:
  explicit FunctionTolerance(double tolerance) : tolerance_(tolerance) {}
  ceres::CallbackReturnType operator()(const ceres::IterationSummary& summary) override {
    const double before = summary.cost + summary.cost_change;
    if (summary.iteration == 0 || !summary.step_is_successful ||
        std::abs(summary.cost_change) > tolerance_ * before)
      return ceres::SOLVER_CONTINUE;
    fired = true;
    return ceres::SOLVER_TERMINATE_SUCCESSFULLY;
  }
  bool fired = false;

 private:
  double tolerance_;
};

// Stops a solve at the first successful step after which `moved` (enough points of split
// cameras project through another patch than their block's).
class PatchWatch final : public ceres::IterationCallback {
 public:
  explicit PatchWatch(std::function<bool()> moved) : moved_(std::move(moved)) {}
  ceres::CallbackReturnType operator()(const ceres::IterationSummary& summary) override {
    if (summary.iteration == 0 || !summary.step_is_successful || !moved_())
      return ceres::SOLVER_CONTINUE;
    fired = true;
    return ceres::SOLVER_TERMINATE_SUCCESSFULLY;
  }
  bool fired = false;

 private:
  std::function<bool()> moved_;
};

// Records (seconds since `start`, cost) after every iteration of every solve of a run:
// the time a run takes to reach a given cost (bench/bundle.py --timings).
class CostTrajectory final : public ceres::IterationCallback {
 public:
  CostTrajectory(std::chrono::steady_clock::time_point start, SolveProfile* profile)
      : start_(start), profile_(profile) {}
  ceres::CallbackReturnType operator()(const ceres::IterationSummary& summary) override {
    const std::chrono::duration<double> elapsed = std::chrono::steady_clock::now() - start_;
    profile_->seconds.push_back(elapsed.count());
    profile_->cost.push_back(summary.cost);
    return ceres::SOLVER_CONTINUE;
  }

 private:
  std::chrono::steady_clock::time_point start_;
  SolveProfile* profile_;
};

class BundleAdjuster {
 public:
  BundleAdjuster(Parameters params, Observations obs, SolveOptions options)
      : p_(std::move(params)), obs_(std::move(obs)), options_(std::move(options)),
        problem_(ProblemOptions()) {}

  SolveOutput Run() {
    SolveOutput out;
    const auto start = std::chrono::steady_clock::now();
    out.outlier_round.assign(obs_.size(), -1);
    AddResiduals();
    ConfigureBlocks();
    // A round's solve is cut into several when many of a split camera's points change
    // patch (PatchWatch, kCutFraction): regrouped, it resumes with the trust region it
    // had, within the round's iteration budget; when it ends, the points that moved since
    // are regrouped and it goes on, so that at the end every point is in its own patch
    // (bundle_patches.h).
    const bool split = AnySplitCamera();  // held intrinsics too: the poses move the points
    for (int round = 0, repatches = 0, used = 0;;) {
      // Options anew for every solve: Ceres removes the blocks no residual uses (a split
      // camera's unobserved knots) from the ordering it was given.
      ceres::Solver::Options solver_options = MakeSolverOptions();
      solver_options.max_num_iterations = std::max(0, options_.max_iterations - used);
      if (repatches > 0) solver_options.initial_trust_region_radius = resume_radius_;
      PatchWatch watch([this] { return ManyPointsLeftTheirPatch(); });
      CostTrajectory trajectory(start, &out.profile);
      solver_options.callbacks.push_back(&trajectory);
      FunctionTolerance tolerance(options_.function_tolerance);
      solver_options.callbacks.push_back(&tolerance);
      if (split && repatches < kMaxRepatches) {
        solver_options.callbacks.push_back(&watch);
        solver_options.update_state_every_iteration = true;  // the watch reads the poses
      }
      ceres::Solver::Summary summary;
      ceres::Solve(solver_options, &problem_, &summary);
      // summary.iterations holds iteration 0 (the start) too; empty when
      // nothing is free.
      const int iterations = std::max(0, static_cast<int>(summary.iterations.size()) - 1);
      out.iterations += iterations;
      used += iterations;
      if (out.rounds == 0) out.initial_cost = summary.initial_cost;
      out.rounds = round + 1;
      out.final_cost = summary.final_cost;
      out.termination = tolerance.fired ? "CONVERGENCE"
                                        : ceres::TerminationTypeToString(summary.termination_type);
      out.message = tolerance.fired ? "Function tolerance reached on an accepted step"
                                    : summary.message;
      out.linear_solver = ceres::LinearSolverTypeToString(summary.linear_solver_type_used);
      out.report = summary.FullReport();
      AddToProfile(summary, &out.profile);
      if (summary.termination_type == ceres::FAILURE) break;
      // Points that left their block's patch: regroup and go on (bundle_patches.h).
      if (split && repatches < kMaxRepatches && (watch.fired || Repatch() > 0)) {
        if (watch.fired) Repatch();
        if (!summary.iterations.empty())
          resume_radius_ = summary.iterations.back().trust_region_radius;
        ++repatches;
        continue;
      }
      if (round >= options_.max_outlier_rounds || UpdateOutliers(round, &out.outlier_round) == 0)
        break;
      ++round, repatches = 0, used = 0;
    }
    if (options_.compute_covariance) ComputeCovariance(&out);
    ComputeResiduals(&out.residuals);
    out.intrinsics = p_.intrinsics;
    out.cam_from_rig = p_.cam_from_rig;
    out.rig_from_target = p_.rig_from_target;
    out.object_from_board = p_.object_from_board;
    out.warp = p_.warp;
    return out;
  }

 private:
  static void AddToProfile(const ceres::Solver::Summary& s, SolveProfile* p) {
    ++p->solves;
    p->successful_steps += s.num_successful_steps;
    p->unsuccessful_steps += s.num_unsuccessful_steps;
    p->residual_blocks = s.num_residual_blocks;
    p->parameter_blocks = s.num_parameter_blocks;
    p->preprocessor += s.preprocessor_time_in_seconds;
    p->residual_evaluation += s.residual_evaluation_time_in_seconds;
    p->jacobian_evaluation += s.jacobian_evaluation_time_in_seconds;
    p->linear_solver += s.linear_solver_time_in_seconds;
    p->minimizer += s.minimizer_time_in_seconds;
    p->postprocessor += s.postprocessor_time_in_seconds;
    p->total += s.total_time_in_seconds;
  }

  static ceres::Problem::Options ProblemOptions() {
    ceres::Problem::Options o;
    o.enable_fast_removal = true;  // outlier rounds remove residual blocks
    return o;
  }

  ceres::LossFunction* MakeLoss() const {
    // Ceres' losses act on s = ||r||^2; a = the scale in px.
    if (options_.loss == "huber") return new ceres::HuberLoss(options_.loss_scale);
    if (options_.loss == "cauchy") return new ceres::CauchyLoss(options_.loss_scale);
    return nullptr;
  }

  int64_t BoardOf(size_t k) const { return p_.boarded() ? p_.point_board[obs_.point[k]] : 0; }

  // The observations of each residual block: per view (camera, position; and board,
  // for a target of several boards) in order of first appearance, or one per
  // observation (with a robust loss, which must act per point, or when asked).
  void GroupObservations() {
    const bool per_view = options_.group_views && options_.loss == "none";
    const size_t boards = std::max<size_t>(1, p_.object_from_board.size());
    std::vector<std::vector<int64_t>> slot(
        p_.intrinsics.size(), std::vector<int64_t>(p_.rig_from_target.size() * boards, -1));
    for (size_t k = 0; k < obs_.size(); ++k) {
      const int64_t board = BoardOf(k);
      int64_t& g = slot[obs_.camera[k]][obs_.position[k] * boards + board];
      if (!per_view || g < 0) {
        g = static_cast<int64_t>(groups_.size());
        groups_.push_back({obs_.camera[k], obs_.position[k], board, {}, nullptr});
      }
      groups_[g].observations.push_back(k);
    }
    groups_ = SplitByPatch(std::move(groups_));
  }

  // A split camera's intrinsics block b (its first parameter); block 0 is the vector's start.
  bool Split(size_t c) const { return !p_.models[c]->split.empty() && !p_.boarded(); }
  int NumBlocks(size_t c) const {
    return Split(c) ? static_cast<int>(p_.models[c]->split.offsets.size()) - 1 : 1;
  }
  int BlockOffset(size_t c, int b) const { return Split(c) ? p_.models[c]->split.offsets[b] : 0; }
  int BlockSize(size_t c, int b) const {
    return Split(c) ? p_.models[c]->split.offsets[b + 1] - p_.models[c]->split.offsets[b]
                    : static_cast<int>(p_.intrinsics[c].size());
  }
  double* Block(size_t c, int b) { return p_.intrinsics[c].data() + BlockOffset(c, b); }

  // The target point i (3,) in the target's frame as currently estimated (warped, and
  // in the object frame for a target of several boards).
  void PointInTarget(int64_t i, double* X) const {
    for (int r = 0; r < 3; ++r) {
      X[r] = p_.points_in_target[3 * i + r];
      for (int w = 0; p_.warped() && w < kWarpSize; ++w)
        X[r] += p_.warp_basis[(3 * i + r) * kWarpSize + w] * p_.warp[w];
    }
    if (p_.boarded() && p_.point_board[i] > 0) {  // board frame -> object frame
      const double in_board[3] = {X[0], X[1], X[2]};
      TransformPoint(p_.object_from_board[p_.point_board[i]].data(), in_board, X);
    }
  }

  // The patch observation k projects through at the current estimate (split cameras).
  int CurrentPatch(size_t k) const {
    double X[3], in_rig[3], in_cam[3];
    PointInTarget(obs_.point[k], X);
    TransformPoint(p_.rig_from_target[obs_.position[k]].data(), X, in_rig);
    TransformPoint(p_.cam_from_rig[obs_.camera[k]].data(), in_rig, in_cam);
    return p_.models[obs_.camera[k]]->split.patch_of(in_cam);
  }

  // Each group of a split camera becomes one group per patch its observations project
  // through at the current estimate (patches in order of first appearance, so the
  // problem is built the same way every run); the others stay as they are.
  std::vector<ResidualGroup> SplitByPatch(std::vector<ResidualGroup> groups) const {
    std::vector<ResidualGroup> out;
    for (auto& group : groups) {
      if (!Split(group.camera)) {
        out.push_back(std::move(group));
        continue;
      }
      std::map<int, size_t> slot;  // patch -> index in out
      for (size_t k : group.observations) {
        const int patch = CurrentPatch(k);
        auto [it, added] = slot.emplace(patch, out.size());
        if (added) out.push_back({group.camera, group.position, group.board, {}, nullptr, patch});
        out[it->second].observations.push_back(k);
      }
    }
    return out;
  }

  // Whether a solve is worth cutting: at least kCutFraction of a split camera's inliers
  // project through another patch than their block's.
  bool ManyPointsLeftTheirPatch() const {
    size_t inliers = 0, moved = 0;
    for (const auto& group : groups_)
      for (size_t k : group.observations)
        if (group.patch >= 0 && !rejected_[k]) ++inliers, moved += CurrentPatch(k) != group.patch;
    return moved > 0 && moved >= kCutFraction * inliers;
  }

  // After a solve: each group of a split camera in which some observation (inlier or
  // not) now projects through another patch than its block's is split by patch anew, its
  // new blocks added before the old one is removed (the shared loss's reference count).
  // (A view may then hold two blocks of one patch: the same sum of squares.)  Returns how
  // many observations changed patch.
  int Repatch() {
    int moved = 0;
    std::vector<ResidualGroup> out;
    for (auto& group : groups_) {
      int changed = 0;
      for (size_t k : group.observations)
        changed += group.patch >= 0 && CurrentPatch(k) != group.patch;
      if (changed == 0) {
        out.push_back(std::move(group));
        continue;
      }
      moved += changed;
      const ceres::ResidualBlockId old_id = group.id;
      std::vector<ResidualGroup> one;
      one.push_back(std::move(group));
      for (auto& part : SplitByPatch(std::move(one))) {
        part.id = AddGroup(part);
        out.push_back(std::move(part));
      }
      if (old_id != nullptr) problem_.RemoveResidualBlock(old_id);
    }
    groups_ = std::move(out);
    return moved;
  }

  void AddResiduals() {
    // One loss shared by all residuals; the problem reference-counts and
    // deletes it once its last block is gone.
    loss_ = MakeLoss();
    rejected_.assign(obs_.size(), false);
    SetErrorScales();
    GroupObservations();
    for (auto& group : groups_) group.id = AddGroup(group);
    // Every block of an observed split camera, touched by a patch or not, is in the
    // problem from the start: regrouping may reach any knot, and the ordering and the
    // covariance see the same blocks as one dense block would hold.
    for (size_t c = 0; c < p_.intrinsics.size(); ++c)
      if (Split(c) && problem_.HasParameterBlock(p_.intrinsics[c].data()))
        for (int b = 1; b < NumBlocks(c); ++b) problem_.AddParameterBlock(Block(c, b), BlockSize(c, b));
    AddPriors();
  }

  // The intrinsics priors, on the cameras that are observed (a prior alone does
  // not determine a camera).
  // A split camera's prior rows go to the blocks holding them, one prior block each
  // (the same sum of squares: a row's partner is in its block, as a knot's two values).
  void AddPriors() {
    for (size_t c = 0; c < options_.prior_index.size() && c < p_.intrinsics.size(); ++c) {
      if (options_.prior_index[c].empty() || !problem_.HasParameterBlock(p_.intrinsics[c].data()))
        continue;
      const bool coupled = !options_.prior_partner.empty();
      for (int b = 0; b < NumBlocks(c); ++b) {
        const int first = BlockOffset(c, b), size = BlockSize(c, b);
        PriorRows rows;
        for (size_t e = 0; e < options_.prior_index[c].size(); ++e) {
          const int i = options_.prior_index[c][e];
          if (i < first || i >= first + size) continue;
          const int partner = coupled ? options_.prior_partner[c][e] : -1;
          if (partner >= 0 && (partner < first || partner >= first + size))
            throw std::invalid_argument("intrinsics prior " + std::to_string(c) + ": row of " +
                                        std::to_string(i) + " couples another parameter block");
          rows.index.push_back(i - first);
          rows.target.push_back(options_.prior_target[c][e]);
          rows.scale.push_back(options_.prior_scale[c][e]);
          rows.partner.push_back(partner < 0 ? -1 : partner - first);
          rows.partner_target.push_back(coupled ? options_.prior_partner_target[c][e] : 0.0);
          rows.cross.push_back(coupled ? options_.prior_cross[c][e] : 0.0);
        }
        if (rows.index.empty()) continue;
        priors_.push_back(problem_.AddResidualBlock(new IntrinsicsPriorCost(size, std::move(rows)),
                                                    nullptr, Block(c, b)));
      }
    }
  }

  // Adds the group's not-rejected observations as one residual block;
  // nullptr when none is left.
  ceres::ResidualBlockId AddGroup(const ResidualGroup& group) {
    BlockData data;
    for (size_t k : group.observations) {
      if (rejected_[k]) continue;
      const double* X = &p_.points_in_target[3 * obs_.point[k]];
      data.points_in_target.insert(data.points_in_target.end(), X, X + 3);
      if (p_.warped()) {
        const double* B = &p_.warp_basis[3 * kWarpSize * obs_.point[k]];
        data.warp_basis.insert(data.warp_basis.end(), B, B + 3 * kWarpSize);
      }
      data.observed.insert(data.observed.end(), &obs_.pixels[2 * k], &obs_.pixels[2 * k + 2]);
      data.sqrt_weights.push_back(std::sqrt(obs_.weights[k]));
    }
    if (data.sqrt_weights.empty()) return nullptr;
    data.compress = options_.compress_views;
    const auto c = group.camera;
    std::vector<double*> blocks;
    if (group.patch >= 0)
      for (int b : p_.models[c]->split.patch_blocks(group.patch)) blocks.push_back(Block(c, b));
    else
      blocks.push_back(p_.intrinsics[c].data());
    blocks.push_back(p_.cam_from_rig[c].data());
    blocks.push_back(p_.rig_from_target[group.position].data());
    if (p_.warped()) blocks.push_back(p_.warp.data());
    ceres::CostFunction* cost = group.patch >= 0
                                    ? p_.models[c]->split.make_patch_cost(group.patch, std::move(data))
                                    : p_.models[c]->make_view_cost(std::move(data));
    if (group.board > 0) {  // board 0's frame is the object's: no transform
      cost = new BoardViewCost(cost);
      blocks.push_back(p_.object_from_board[group.board].data());
    }
    return problem_.AddResidualBlock(cost, loss_, blocks);
  }

  bool IntrinsicsFree(size_t c) const {
    return options_.vary_intrinsics &&
           options_.fixed_intrinsics[c].size() < p_.intrinsics[c].size();
  }
  bool ExtrinsicsFree(size_t c) const {
    return options_.vary_extrinsics && static_cast<int>(c) != options_.reference_camera;
  }

  // Manifolds and constness (the LM / SLM block choices of Personnaz §4.1).
  void ConfigureBlocks() {
    for (size_t c = 0; c < p_.intrinsics.size(); ++c) {
      if (problem_.HasParameterBlock(p_.intrinsics[c].data()))
        for (int b = 0; b < NumBlocks(c); ++b) ConfigureIntrinsicsBlock(c, b);
      double* pose = p_.cam_from_rig[c].data();
      if (problem_.HasParameterBlock(pose)) {
        problem_.SetManifold(pose, new PoseManifold());
        if (!ExtrinsicsFree(c)) problem_.SetParameterBlockConstant(pose);
      }
    }
    for (auto& position : p_.rig_from_target) {
      if (!problem_.HasParameterBlock(position.data())) continue;
      problem_.SetManifold(position.data(), new PoseManifold());
      if (!options_.vary_motion) problem_.SetParameterBlockConstant(position.data());
    }
    for (auto& board : p_.object_from_board)
      if (problem_.HasParameterBlock(board.data()))
        problem_.SetManifold(board.data(), new PoseManifold());
  }

  // Block b of camera c's intrinsics: constant when the intrinsics are held or all its
  // entries are fixed, else a SubsetManifold over its fixed entries.
  void ConfigureIntrinsicsBlock(size_t c, int b) {
    const int first = BlockOffset(c, b), size = BlockSize(c, b);
    std::vector<int> fixed;
    for (int i : options_.fixed_intrinsics[c])
      if (i >= first && i < first + size) fixed.push_back(i - first);
    if (!IntrinsicsFree(c) || static_cast<int>(fixed.size()) == size)
      problem_.SetParameterBlockConstant(Block(c, b));
    else if (!fixed.empty())
      problem_.SetManifold(Block(c, b), new ceres::SubsetManifold(size, fixed));
  }

  int FreeBoardTangentSize() {
    int size = 0;
    for (auto& board : p_.object_from_board)
      if (problem_.HasParameterBlock(board.data())) size += kPoseTangent;
    return size;
  }

  int FreeCameraTangentSize() {
    int size = 0;
    for (size_t c = 0; c < p_.intrinsics.size(); ++c) {
      if (IntrinsicsFree(c))
        size += static_cast<int>(p_.intrinsics[c].size() - options_.fixed_intrinsics[c].size());
      if (ExtrinsicsFree(c)) size += kPoseTangent;
    }
    return size + (p_.warped() ? kWarpSize : 0) + FreeBoardTangentSize();
  }

  // Linear solver by problem size: with free motion, the positions are
  // eliminated first (Personnaz eq. 13's block structure, Schur complement on
  // the camera blocks); a dense Schur complement up to a few hundred camera
  // parameters, sparse beyond, iterative for very large rigs.
  //
  // Split cameras (bundle_patches.h) with free intrinsics, beyond a few hundred camera
  // parameters: each position sees most knots, so eliminating the positions first leaves
  // a dense reduced system of every knot; a sparse Cholesky factorization of the whole
  // normal equations, knots first (SplitOrdering), keeps the knots' band (measured with
  // bench/bundle.py --model splined, 2 cameras of 16 x 12 knots: 1.6-2.3x faster than
  // DENSE_SCHUR at 20-60 positions; the same speed on 2 x 8 x 6 knots).
  ceres::LinearSolverType ChooseLinearSolver() {
    const int camera_size = FreeCameraTangentSize();
    const bool sparse = ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::SUITE_SPARSE) ||
                        ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::EIGEN_SPARSE);
    if (sparse && camera_size > 500 && AnySplitIntrinsicsFree())
      return ceres::SPARSE_NORMAL_CHOLESKY;
    if (options_.vary_motion && camera_size > 0) {
      if (camera_size <= 500 || !sparse) return ceres::DENSE_SCHUR;
      return camera_size <= 20000 ? ceres::SPARSE_SCHUR : ceres::ITERATIVE_SCHUR;
    }
    if (options_.vary_motion) return sparse ? ceres::SPARSE_NORMAL_CHOLESKY : ceres::DENSE_QR;
    // Motion fixed ("LM"): few, dense camera columns over many rows.
    return camera_size <= 500 || !sparse ? ceres::DENSE_NORMAL_CHOLESKY
                                         : ceres::SPARSE_NORMAL_CHOLESKY;
  }

  ceres::Solver::Options MakeSolverOptions() {
    ceres::Solver::Options o;
    o.max_num_iterations = options_.max_iterations;
    o.function_tolerance = 0.0;  // FunctionTolerance applies options_.function_tolerance
    o.gradient_tolerance = options_.gradient_tolerance;
    o.parameter_tolerance = options_.parameter_tolerance;
    o.num_threads = options_.num_threads;
    o.initial_trust_region_radius = options_.initial_trust_region_radius;
    o.logging_type = ceres::SILENT;
    o.minimizer_progress_to_stdout = false;
    if (options_.linear_solver == "auto")
      o.linear_solver_type = ChooseLinearSolver();
    else  // the name was checked by Solve() before the GIL was released
      ceres::StringToLinearSolverType(options_.linear_solver, &o.linear_solver_type);
    if (o.linear_solver_type == ceres::ITERATIVE_SCHUR) o.preconditioner_type = ceres::SCHUR_JACOBI;
    if (IsSchurType(o.linear_solver_type)) o.linear_solver_ordering = PositionsFirstOrdering();
    if (o.linear_solver_type == ceres::SPARSE_NORMAL_CHOLESKY && AnySplitIntrinsicsFree())
      o.linear_solver_ordering = SplitOrdering();
    return o;
  }

  bool AnySplitCamera() const {
    for (size_t c = 0; c < p_.intrinsics.size(); ++c)
      if (Split(c)) return true;
    return false;
  }

  bool AnySplitIntrinsicsFree() const {
    for (size_t c = 0; c < p_.intrinsics.size(); ++c)
      if (Split(c) && IntrinsicsFree(c)) return true;
    return false;
  }

  // The elimination order of a sparse Cholesky factorization with split cameras, every
  // block its own group (so that it is followed exactly, the same every run: Ceres
  // would order one group's blocks by address): each split camera's knots in the grid's
  // order (a point couples only knots of one patch: a band of Width() rows of the grid),
  // then the cameras' other blocks, the shared ones, and the positions last (each is
  // coupled to most knots: eliminated early, it would fill the knots' band).
  std::shared_ptr<ceres::ParameterBlockOrdering> SplitOrdering() {
    auto ordering = std::make_shared<ceres::ParameterBlockOrdering>();
    int group = 0;
    auto add = [&](double* block) {
      if (problem_.HasParameterBlock(block)) ordering->AddElementToGroup(block, group++);
    };
    for (size_t c = 0; c < p_.intrinsics.size(); ++c)
      for (int b = 1; Split(c) && b < NumBlocks(c); ++b) add(Block(c, b));
    for (size_t c = 0; c < p_.intrinsics.size(); ++c) {
      add(Block(c, 0));
      add(p_.cam_from_rig[c].data());
    }
    if (p_.warped()) add(p_.warp.data());
    for (auto& board : p_.object_from_board) add(board.data());
    for (auto& position : p_.rig_from_target) add(position.data());
    return ordering;
  }

  // Group 0 (eliminated first): the positions; then every camera-side block in
  // a group of its own, in the problem's order.  Ceres orders the blocks of one
  // group by their addresses, which vary run to run (the intrinsics are separate
  // allocations); the reduced camera system's order then varies, and with it its
  // rounding, which a nearly flat problem (opencv8's rational terms) amplifies
  // into another solution each run.  The positions are one array: in order.
  // Every block of the problem, constant or not, must be in the ordering.
  std::shared_ptr<ceres::ParameterBlockOrdering> PositionsFirstOrdering() {
    auto ordering = std::make_shared<ceres::ParameterBlockOrdering>();
    for (auto& position : p_.rig_from_target)
      if (problem_.HasParameterBlock(position.data()))
        ordering->AddElementToGroup(position.data(), 0);
    int group = 1;
    auto add = [&](double* block) {
      if (problem_.HasParameterBlock(block)) ordering->AddElementToGroup(block, group++);
    };
    for (size_t c = 0; c < p_.intrinsics.size(); ++c) {
      for (int b = 0; b < NumBlocks(c); ++b) add(Block(c, b));  // a split camera's in order
      add(p_.cam_from_rig[c].data());
    }
    if (p_.warped()) add(p_.warp.data());  // shared by every view, like a camera
    for (auto& board : p_.object_from_board) add(board.data());  // shared like a camera
    return ordering;
  }

  double PixelError(size_t k, double* residual) const {
    const auto c = obs_.camera[k], j = obs_.position[k], i = obs_.point[k];
    double pixel[2], X[3];  // the target point as currently estimated
    PointInTarget(i, X);
    if (!p_.models[c]->project(p_.intrinsics[c].data(), p_.cam_from_rig[c].data(),
                               p_.rig_from_target[j].data(), X, pixel))
      pixel[0] = pixel[1] = std::numeric_limits<double>::quiet_NaN();
    residual[0] = pixel[0] - obs_.pixels[2 * k];
    residual[1] = pixel[1] - obs_.pixels[2 * k + 1];
    return std::hypot(residual[0], residual[1]);
  }

  void ComputeResiduals(std::vector<double>* residuals) const {
    residuals->resize(2 * obs_.size());
    for (size_t k = 0; k < obs_.size(); ++k) PixelError(k, residuals->data() + 2 * k);
  }

  // An observation of weight w has pixel noise sigma_0 / sqrt(w / w_max): the outlier
  // test treats every observation alike on its weighted error sqrt(w / w_max) |r|, a
  // threshold in pixels of the best-weighted observations (mrcal's corners of level 0),
  // as mrcal tests its weighted residuals.  Uniform weights: the pixel error itself.
  void SetErrorScales() {
    double largest = 0.0;
    for (double w : obs_.weights) largest = std::max(largest, w);
    error_scale_.assign(obs_.size(), 1.0);
    for (size_t k = 0; k < obs_.size() && largest > 0.0; ++k)
      error_scale_[k] = std::sqrt(obs_.weights[k] / largest);
  }

  // Marks the observations whose weighted pixel error exceeds the threshold (NaN, i.e.
  // no longer imageable, counts as exceeding) as outliers and readmits earlier
  // outliers that the current solution now explains: the first rounds solve
  // with every gross error still in, and a good point rejected then must not
  // stay out.  A group whose membership changed is rebuilt from its inliers
  // (the new block is added before the old is removed, so that the shared
  // loss's reference count never drops to zero while in use).  Returns how
  // many observations changed side.
  int UpdateOutliers(int round, std::vector<int>* outlier_round) {
    if (!std::isfinite(options_.outlier_threshold)) return 0;
    int changed_total = 0;
    for (auto& group : groups_) {
      bool changed = false;
      for (size_t k : group.observations) {
        double residual[2];
        const bool outlier =
            !(error_scale_[k] * PixelError(k, residual) <= options_.outlier_threshold);
        if (outlier == rejected_[k]) continue;
        rejected_[k] = outlier;
        (*outlier_round)[k] = outlier ? round : -1;
        changed = true;
        ++changed_total;
      }
      if (!changed) continue;
      ceres::ResidualBlockId old_id = group.id;
      group.id = AddGroup(group);
      if (old_id != nullptr) problem_.RemoveResidualBlock(old_id);  // nullptr: was empty
    }
    return changed_total;
  }

  // A free block whose observations were all rejected has zero Jacobian
  // columns; it is held constant for the covariance (its std stays NaN) so
  // that the others can still be computed.
  bool StillObserved(double* block) {
    if (!problem_.HasParameterBlock(block)) return false;
    std::vector<ceres::ResidualBlockId> residuals;
    problem_.GetResidualBlocksForParameterBlock(block, &residuals);
    for (auto id : residuals)
      if (std::find(priors_.begin(), priors_.end(), id) == priors_.end()) return true;
    problem_.SetParameterBlockConstant(block);
    return false;
  }

  // (J^T W J)^-1 of the free blocks in the tangent space (Ceres SPARSE_QR,
  // which detects rank deficiency and then returns false instead of a matrix).
  // One Ceres block's rows in the camera covariance matrix (a split camera's intrinsics
  // entry is several blocks, each its tangent's rows of the entry's free parameters).
  struct CovarianceSource {
    const double* block;
    int first_row, size;
    bool pose;  // tangent (d, dt): rows scaled by diag(2, 2, 2, 1, 1, 1)
  };

  // The sources of camera c's free intrinsics (`first_row` their first row); a split
  // camera whose core is no longer observed is held whole, as one dense block would be.
  void IntrinsicsSources(size_t c, int first_row, std::vector<CovarianceSource>* sources) {
    for (int b = 0; b < NumBlocks(c); ++b) {
      double* block = Block(c, b);
      if (problem_.IsParameterBlockConstant(block)) continue;
      const int tangent = problem_.ParameterBlockTangentSize(block);
      sources->push_back({block, first_row, tangent, false});
      first_row += tangent;
    }
  }

  void HoldIntrinsics(size_t c) {
    for (int b = 0; b < NumBlocks(c); ++b)
      if (problem_.HasParameterBlock(Block(c, b))) problem_.SetParameterBlockConstant(Block(c, b));
  }

  void ComputeCovariance(SolveOutput* out) {
    std::vector<CovarianceSource> sources;
    int rows = 0;
    auto add_pose = [&](const double* block, const char* kind, int index) {
      sources.push_back({block, rows, kPoseTangent, true});
      out->covariance_blocks.push_back({kind, index, {0, 1, 2, 3, 4, 5}});
      rows += kPoseTangent;
    };
    for (size_t c = 0; c < p_.intrinsics.size(); ++c) {
      if (IntrinsicsFree(c) && StillObserved(p_.intrinsics[c].data())) {
        IntrinsicsSources(c, rows, &sources);
        out->covariance_blocks.push_back({"intrinsics", static_cast<int>(c), FreeIndices(c)});
        rows += static_cast<int>(out->covariance_blocks.back().parameters.size());
      } else if (IntrinsicsFree(c)) {
        HoldIntrinsics(c);
      }
      if (ExtrinsicsFree(c) && StillObserved(p_.cam_from_rig[c].data()))
        add_pose(p_.cam_from_rig[c].data(), "cam_from_rig", static_cast<int>(c));
    }
    if (p_.warped() && StillObserved(p_.warp.data())) {
      sources.push_back({p_.warp.data(), rows, kWarpSize, false});
      out->covariance_blocks.push_back({"target_warp", -1, {0, 1}});
      rows += kWarpSize;
    }
    for (size_t b = 1; b < p_.object_from_board.size(); ++b)
      if (StillObserved(p_.object_from_board[b].data()))
        add_pose(p_.object_from_board[b].data(), "object_from_board", static_cast<int>(b));
    std::vector<const double*> motion_blocks;
    if (options_.vary_motion)
      for (auto& position : p_.rig_from_target)
        if (StillObserved(position.data())) motion_blocks.push_back(position.data());

    std::vector<std::pair<const double*, const double*>> pairs;
    for (size_t a = 0; a < sources.size(); ++a)
      for (size_t b = a; b < sources.size(); ++b)
        pairs.emplace_back(sources[a].block, sources[b].block);
    for (const double* block : motion_blocks) pairs.emplace_back(block, block);

    ceres::Covariance::Options covariance_options;
    covariance_options.num_threads = options_.num_threads;
    ceres::Covariance covariance(covariance_options);
    if (pairs.empty()) {
      out->covariance_status = "no free parameter is observed";
      return;
    }
    if (!covariance.Compute(pairs, &problem_)) {
      out->covariance_status =
          "failed: the Jacobian is rank deficient (some free parameters are not determined "
          "by the observations)";
      out->covariance_blocks.clear();
      return;
    }
    out->covariance_status = "ok";
    ExtractCameraCovariance(covariance, sources, rows, out);
    ExtractMotionCovariance(covariance, motion_blocks, out);
  }

  std::vector<int> FreeIndices(size_t c) const {
    std::vector<int> free;
    const auto& fixed = options_.fixed_intrinsics[c];
    for (int i = 0; i < static_cast<int>(p_.intrinsics[c].size()); ++i)
      if (std::find(fixed.begin(), fixed.end(), i) == fixed.end()) free.push_back(i);
    return free;
  }

  // The (F, F) camera covariance from its sources' blocks; a pose's tangent (d, dt) ->
  // (w = 2 d, dt): the Jacobian diag(2, 2, 2, 1, 1, 1).
  void ExtractCameraCovariance(const ceres::Covariance& covariance,
                               const std::vector<CovarianceSource>& sources, int size,
                               SolveOutput* out) {
    out->camera_covariance.assign(static_cast<size_t>(size) * size, 0.0);
    auto scale = [](const CovarianceSource& source, int r) {
      return source.pose && r < 3 ? 2.0 : 1.0;
    };
    std::vector<double> buffer;
    for (size_t a = 0; a < sources.size(); ++a) {
      const auto& A = sources[a];
      for (size_t b = a; b < sources.size(); ++b) {
        const auto& B = sources[b];
        buffer.resize(static_cast<size_t>(A.size) * B.size);
        covariance.GetCovarianceBlockInTangentSpace(A.block, B.block, buffer.data());
        for (int r = 0; r < A.size; ++r)
          for (int s = 0; s < B.size; ++s) {
            const double value = buffer[r * B.size + s] * scale(A, r) * scale(B, s);
            out->camera_covariance[(A.first_row + r) * size + B.first_row + s] = value;
            out->camera_covariance[(B.first_row + s) * size + A.first_row + r] = value;
          }
      }
    }
  }

  void ExtractMotionCovariance(const ceres::Covariance& covariance,
                               const std::vector<const double*>& motion_blocks,
                               SolveOutput* out) {
    const size_t count = p_.rig_from_target.size();
    constexpr int kBlock = kPoseTangent * kPoseTangent;
    out->motion_covariance.assign(count * kBlock, std::numeric_limits<double>::quiet_NaN());
    if (!options_.vary_motion) return;
    const double scale[kPoseTangent] = {2, 2, 2, 1, 1, 1};
    for (size_t j = 0; j < count; ++j) {
      const double* block = p_.rig_from_target[j].data();
      if (std::find(motion_blocks.begin(), motion_blocks.end(), block) == motion_blocks.end())
        continue;
      double buffer[kBlock];
      covariance.GetCovarianceBlockInTangentSpace(block, block, buffer);
      for (int r = 0; r < kPoseTangent; ++r)
        for (int s = 0; s < kPoseTangent; ++s)
          out->motion_covariance[j * kBlock + r * kPoseTangent + s] =
              buffer[r * kPoseTangent + s] * scale[r] * scale[s];
    }
  }

  Parameters p_;
  Observations obs_;
  SolveOptions options_;
  ceres::Problem problem_;
  std::vector<ResidualGroup> groups_;
  std::vector<bool> rejected_;             // (K,) removed by the outlier loop
  std::vector<double> error_scale_;        // (K,) sqrt(w / w_max) (SetErrorScales)
  std::vector<ceres::ResidualBlockId> priors_;  // AddPriors' blocks
  ceres::LossFunction* loss_ = nullptr;    // owned by problem_
  double resume_radius_ = 0.0;  // the trust region a cut solve ended with (Run)
};

// One row per registered model (models.h's list).
const std::vector<ModelOps>& ModelTable() {
  static const auto* table = [] {
    auto* t = new std::vector<ModelOps>();
    ForEachModel([t](auto model) {
      using Model = decltype(model);
      t->push_back({Model::kName, Model::kNumParams, &MakeViewCost<Model>,
                    &MakeAutoDiffCost<Model>, &ProjectTargetPoint<Model, double>});
    });
    return t;
  }();
  return *table;
}

}  // namespace

const ModelOps& FindModel(const std::string& name) {
  for (const auto& ops : ModelTable())
    if (ops.name == name) return ops;
  // A configured model's operations, made once per name and kept (callers hold the GIL).
  static auto& configured = *new std::map<std::string, std::unique_ptr<ModelOps>>();
  if (auto found = configured.find(name); found != configured.end()) return *found->second;
  std::unique_ptr<ModelOps> ops;
#define RIGCAL_TRY(M) \
  if (!ops) ops = ConfiguredOps<M>(name);
  RIGCAL_CONFIGURED_MODELS(RIGCAL_TRY)
#undef RIGCAL_TRY
  if (ops) return *configured.emplace(name, std::move(ops)).first->second;
  throw std::invalid_argument("unknown camera model '" + name + "'");
}

PoseBlock PoseFromMatrix(const double* R, const double* t) {
  PoseBlock pose;
  ceres::RotationMatrixToQuaternion(ceres::RowMajorAdapter3x3(R), pose.data());
  const double norm = std::sqrt(pose[0] * pose[0] + pose[1] * pose[1] + pose[2] * pose[2] +
                                pose[3] * pose[3]);
  for (int i = 0; i < 4; ++i) pose[i] /= norm;
  for (int i = 0; i < 3; ++i) pose[4 + i] = t[i];
  return pose;
}

SolveOutput AdjustBundle(Parameters params, Observations obs, const SolveOptions& options) {
  BundleAdjuster adjuster(std::move(params), std::move(obs), options);
  return adjuster.Run();
}

}  // namespace rigcal::bundle
