// One Levenberg-Marquardt loop for the detectors' small per-pixel fits (a side of a tag, a
// tag, a disk's ring): apriltag_refine.cc, tag_template_fit.cc and edges/intensity_fit.cc.
//
// Why not Ceres (linked by calib/ and recon/): these problems have 5-17 unknowns and a few
// hundred to a few thousand residuals, and are solved thousands of times per image.  Ceres
// builds a Problem per fit, stores the dense Jacobian and re-evaluates the model (and its
// Jacobian) at every accepted point; the fits here accumulate J^T W J while evaluating the
// model once per trial.  Measured on the per-side and per-tag step fits (same model, samples
// and start; Ceres with one analytic residual block, DENSE_QR or DENSE_NORMAL_CHOLESKY, the
// same accuracy): Ceres took 2.5-4x as long per fit (bench/lm_vs_ceres).  So the loop is
// hand-written, once, here.
//
// The loop (Minimize) minimizes a sum of squared (weighted) residuals over N unknowns
// (fixed N, or Eigen::Dynamic).  It only sees the normal equations: each fit computes
// A = J^T W J and g = J^T W r in its own pass over the pixels, without storing J.  The step
// solves (A + lambda diag(A)) s = -g (Marquardt's scaling of the diagonal: invariant to the
// units of each unknown, which here mix radians, pixels and grey levels).  The schedule
// (Schedule): lambda grows by `grow` after a step that does not lower the cost (or cannot be
// solved) and shrinks by `shrink` after one that does; growing fast (10x) reaches a descent in
// few wasted evaluations, shrinking slowly (0.3x) keeps the next step from overshooting, and
// the floor keeps the damped matrix well conditioned.  An iteration tries at most max_attempts
// damped steps.  With initial_lambda = 0 and max_attempts = 1 it is Gauss-Newton.  Each fit keeps its own stopping rule (Problem::Judge), usually "the step
// moves the fitted geometry by less than a tolerance in pixels", and the normal matrix of the
// last linearization is returned for the fit's covariance.
//
// A Problem P (duck-typed; the loop calls, in this order per step):
//   double P::Linearize(Matrix<N>* A, Vector<N>* g)
//       the cost at the current point and its normal equations A = J^T W J (full, symmetric)
//       and g = J^T W r (the problem may return what it computed in Try).
//   Verdict P::Judge(const Vector<N>& step, int iteration)
//       the stopping rule for a solved step at iteration `iteration` (0-based): see Verdict.
//       Called first for every step; the problem may keep what it computed (the moved point)
//       for the Try, Take or Accept that follows.
//   double P::Try(const Vector<N>& step)
//       the cost at the current point moved by step (kept as the trial point); +inf or NaN if
//       it cannot be evaluated there (the step is then rejected).
//   bool P::Accept(int iteration)
//       the trial point becomes the current point; true if that ends the fit (a rule on the
//       step actually taken).  The loop then calls Linearize.
//   void P::Take(const Vector<N>& step)
//       moves the current point by step without evaluating the cost there.
#pragma once

#include <Eigen/Dense>

#include <algorithm>

namespace rigcal {
namespace lm {

template <int N>
using Vector = Eigen::Matrix<double, N, 1>;
template <int N>
using Matrix = Eigen::Matrix<double, N, N>;

// How the damped normal equations are solved.  A solve that fails, or gives a non-finite
// step, counts as a rejected step.
enum class Solver {
  kCholesky,  // LLT: fails unless A + lambda diag(A) is positive definite
  kLdlt,      // LDLT: robust pivoting; only a non-finite step fails
  kLu,        // full-pivot LU: fails when the matrix is numerically singular
};

struct Schedule {
  double initial_lambda = 1e-3;  // damping of the first step (0: Gauss-Newton)
  double grow = 10;              // lambda *= grow after a rejected or unsolvable step
  double shrink = 0.3;           // lambda = max(lambda * shrink, min_lambda) after an accepted one
  double min_lambda = 1e-7;
  int max_iterations = 15;       // steps taken
  int max_attempts = 6;          // damped solves per iteration before the fit stalls
  Solver solver = Solver::kCholesky;
};

// A problem's verdict on a solved step (Problem::Judge).
enum class Verdict {
  kEvaluate,   // evaluate it (Try); taken if it lowers the cost (Accept)
  kConverged,  // too small to be worth taking: the fit ends where it is
  kTake,       // take it unevaluated and go on (Gauss-Newton); the next iteration linearizes there
  kTakeLast,   // take it unevaluated and end the fit (the model is trusted this close)
};

enum class Status {
  kConverged,      // Judge said kConverged or kTakeLast, or Accept ended the fit
  kMaxIterations,  // max_iterations steps taken
  kStalled,        // max_attempts steps in a row rejected or unsolvable
};

template <int N>
struct Result {
  // At the last point linearized (the current point, unless a step was taken after it
  // unevaluated): the cost and the normal equations, e.g. for s^2 A^-1.
  double cost = 0;
  Matrix<N> normal;
  Vector<N> gradient;
  bool took_unevaluated_step = false;  // the last step (kTake, kTakeLast) was not evaluated
  Vector<N> unevaluated_step;          // that step, if so
  int iterations = 0;                  // steps taken
  Status status = Status::kMaxIterations;
};

// The Gauss-Newton model's cost after the result's unevaluated step s: cost + 2 g.s + s.A s.
template <int N>
double PredictedCost(const Result<N>& r) {
  const Vector<N>& s = r.unevaluated_step;
  return r.cost + 2 * r.gradient.dot(s) + s.dot(r.normal * s);
}

// s = -(A + lambda diag(A))^-1 g; false if the solve fails or s is not finite.
template <int N>
bool DampedStep(const Matrix<N>& A, const Vector<N>& g, double lambda, Solver solver,
                Vector<N>* s) {
  Matrix<N> damped = A;
  damped.diagonal() *= 1.0 + lambda;
  switch (solver) {
    case Solver::kCholesky: {
      const Eigen::LLT<Matrix<N>> llt(damped);
      if (llt.info() != Eigen::Success) return false;
      *s = -llt.solve(g);
      break;
    }
    case Solver::kLdlt:
      *s = -damped.ldlt().solve(g);
      break;
    case Solver::kLu: {
      const Eigen::FullPivLU<Matrix<N>> lu(damped);
      if (!lu.isInvertible()) return false;
      *s = -lu.solve(g);
      break;
    }
  }
  return s->allFinite();
}

// Minimizes problem's cost from its current point (see the header for Problem).
template <int N, class Problem>
Result<N> Minimize(Problem& problem, const Schedule& schedule) {
  Result<N> r;
  r.cost = problem.Linearize(&r.normal, &r.gradient);
  double lambda = schedule.initial_lambda;
  while (r.iterations < schedule.max_iterations) {
    const int iteration = r.iterations;
    for (int attempt = 0; attempt < schedule.max_attempts && r.iterations == iteration;
         ++attempt) {
      Vector<N> step;
      if (!DampedStep<N>(r.normal, r.gradient, lambda, schedule.solver, &step)) {
        lambda *= schedule.grow;
        continue;
      }
      const Verdict verdict = problem.Judge(step, iteration);
      if (verdict == Verdict::kConverged) {
        r.status = Status::kConverged;
        return r;
      }
      if (verdict == Verdict::kTake || verdict == Verdict::kTakeLast) {
        problem.Take(step);
        ++r.iterations;
        if (verdict == Verdict::kTakeLast || r.iterations == schedule.max_iterations) {
          r.took_unevaluated_step = true;  // (the last linearization stays the result's)
          r.unevaluated_step = step;
          r.status = verdict == Verdict::kTakeLast ? Status::kConverged : Status::kMaxIterations;
          return r;
        }
        r.cost = problem.Linearize(&r.normal, &r.gradient);
        continue;
      }
      const double trial_cost = problem.Try(step);
      if (!(trial_cost < r.cost)) {  // (NaN: not evaluable)
        lambda *= schedule.grow;
        continue;
      }
      const bool done = problem.Accept(iteration);
      r.cost = problem.Linearize(&r.normal, &r.gradient);
      lambda = std::max(lambda * schedule.shrink, schedule.min_lambda);
      ++r.iterations;
      if (done) {
        r.status = Status::kConverged;
        return r;
      }
    }
    if (r.iterations == iteration) {
      r.status = Status::kStalled;
      return r;
    }
  }
  return r;
}

}  // namespace lm
}  // namespace rigcal
