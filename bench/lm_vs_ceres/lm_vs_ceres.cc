// Ceres vs a hand-written LM on the per-side / per-tag blurred-step fits of
// targets/native/apriltag_refine.cc (the same model, Gaussian branch, samples and start for
// both), the measurement behind targets/native/levenberg_marquardt.h's choice.  Sizes: one
// side (5 unknowns, 189 px), four sides jointly (17, 756 px), and a template-sized problem
// (17, 2436 px).  Not part of the build (from the repository root):
//   cmake -S bench/lm_vs_ceres -B /tmp/lm_vs_ceres && cmake --build /tmp/lm_vs_ceres &&
//   /tmp/lm_vs_ceres/lm_vs_ceres
#include <ceres/ceres.h>
#include <Eigen/Dense>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <random>
#include <vector>

struct Sample { double x, y, v; int side; };
constexpr double kBox = 1.0 / 12.0;

double Pdf(double z) { return 0.3989422804014327 * std::exp(-0.5 * z * z); }
double Cdf(double z) { return 0.5 * std::erfc(-z / std::sqrt(2.0)); }

// Residual and Jacobian row of sample s for params p (side k uses p[4k..4k+3], sigma last).
template <int P>
double Row(const Sample& s, const double* p, double* J) {
  const int k = P == 5 ? 0 : s.side;
  const double phi = p[4 * k], rho = p[4 * k + 1], b = p[4 * k + 2], w = p[4 * k + 3];
  const double sigma = p[P - 1];
  const double c = std::cos(phi), sn = std::sin(phi);
  const double se = std::sqrt(sigma * sigma + kBox);
  const double d = c * s.x + sn * s.y - rho, z = d / se;
  const double pdf = Pdf(z), cdf = Cdf(z), contrast = w - b;
  if (J) {
    for (int j = 0; j < P; ++j) J[j] = 0;
    const double g = contrast * pdf / se;
    J[4 * k] = g * (-sn * s.x + c * s.y);
    J[4 * k + 1] = -g;
    J[4 * k + 2] = 1 - cdf;
    J[4 * k + 3] = cdf;
    J[P - 1] = contrast * (-pdf * z * sigma / (se * se));
  }
  return b + contrast * cdf - s.v;
}

template <int P>
class StepCost : public ceres::CostFunction {
 public:
  explicit StepCost(const std::vector<Sample>* s) : s_(s) {
    set_num_residuals(static_cast<int>(s->size()));
    mutable_parameter_block_sizes()->push_back(P);
  }
  bool Evaluate(double const* const* params, double* residuals, double** jac) const override {
    for (size_t i = 0; i < s_->size(); ++i)
      residuals[i] = Row<P>((*s_)[i], params[0], jac && jac[0] ? jac[0] + i * P : nullptr);
    return true;
  }
 private:
  const std::vector<Sample>* s_;
};

template <int P>
double Cost(const std::vector<Sample>& s, const double* p, Eigen::Matrix<double, P, P>* A,
            Eigen::Matrix<double, P, 1>* g) {
  double cost = 0, J[P];
  if (A) A->setZero(), g->setZero();
  for (const Sample& q : s) {
    const double r = Row<P>(q, p, A ? J : nullptr);
    cost += r * r;
    if (!A) continue;
    for (int j = 0; j < P; ++j) {
      if (J[j] == 0) continue;
      (*g)(j) += J[j] * r;
      for (int m = 0; m <= j; ++m) (*A)(j, m) += J[j] * J[m];
    }
  }
  if (A) *A = A->template selfadjointView<Eigen::Lower>();
  return cost;
}

// The loop of apriltag_refine.cc (Minimize), convergence by the line's move < 1e-3 px.
template <int P>
int HandLm(const std::vector<Sample>& s, double* p, double length) {
  using Mat = Eigen::Matrix<double, P, P>;
  using Vec = Eigen::Matrix<double, P, 1>;
  Mat A, At; Vec g, gt;
  double lambda = 1e-3, cost = Cost<P>(s, p, &A, &g);
  int it = 0;
  for (; it < 15; ++it) {
    bool improved = false;
    for (int attempt = 0; attempt < 6 && !improved; ++attempt) {
      Mat damped = A;
      damped.diagonal() *= 1 + lambda;
      Eigen::LLT<Mat> llt(damped);
      if (llt.info() != Eigen::Success) { lambda *= 10; continue; }
      const Vec step = -llt.solve(g);
      double moved = 0;
      for (int k = 0; k < (P == 5 ? 1 : 4); ++k)
        moved = std::max(moved, std::abs(step(4 * k + 1)) + 0.5 * std::abs(step(4 * k)) * length);
      if (moved < 1e-3) return it;
      double trial[P];
      for (int j = 0; j < P; ++j) trial[j] = p[j] + step(j);
      trial[P - 1] = std::clamp(trial[P - 1], 0.1, 3.0);
      const double tc = Cost<P>(s, trial, &At, &gt);
      if (tc < cost) {
        std::copy(trial, trial + P, p); A = At; g = gt; cost = tc;
        lambda = std::max(lambda * 0.3, 1e-7); improved = true;
      } else {
        lambda *= 10;
      }
    }
    if (!improved) break;
  }
  return it;
}

template <int P>
int CeresLm(const std::vector<Sample>& s, double* p, ceres::LinearSolverType solver) {
  StepCost<P> cost(&s);
  ceres::Problem::Options po;
  po.cost_function_ownership = ceres::DO_NOT_TAKE_OWNERSHIP;
  ceres::Problem problem(po);
  problem.AddResidualBlock(&cost, nullptr, p);
  problem.SetParameterLowerBound(p, P - 1, 0.1);
  problem.SetParameterUpperBound(p, P - 1, 3.0);
  ceres::Solver::Options o;
  o.linear_solver_type = solver;
  o.max_num_iterations = 15;
  o.num_threads = 1;
  o.logging_type = ceres::SILENT;
  o.minimizer_progress_to_stdout = false;
  o.parameter_tolerance = 1e-5;   // ~1e-3 px on a 30 px side's line parameters
  ceres::Solver::Summary summary;
  ceres::Solve(o, &problem, &summary);
  return static_cast<int>(summary.iterations.size()) - 1;
}

// Samples of the four sides of a square tag of side `length` px (band +-3 px), true blur 1.
std::vector<Sample> Tag(std::mt19937& rng, double length, int sides, double* truth) {
  std::normal_distribution<double> noise(0, 3.0);
  std::uniform_real_distribution<double> u(-0.5, 0.5);
  std::vector<Sample> out;
  for (int k = 0; k < sides; ++k) {
    const double phi = k * M_PI / 2 + 0.1 + 0.05 * u(rng), rho = 0.3 * u(rng);
    truth[4 * k] = phi, truth[4 * k + 1] = rho, truth[4 * k + 2] = 40, truth[4 * k + 3] = 200;
    const double c = std::cos(phi), sn = std::sin(phi);
    for (double t = -length / 2 + 2; t <= length / 2 - 2; t += 1)
      for (double d = -3; d <= 3; d += 1) {
        const double x = c * (d + rho) - sn * t + 0.3 * u(rng), y = sn * (d + rho) + c * t + 0.3 * u(rng);
        const double dd = c * x + sn * y - rho;
        const double v = 40 + 160 * Cdf(dd / std::sqrt(1 + kBox)) + noise(rng);
        out.push_back({x, y, v, k});
      }
  }
  return out;
}

template <int P>
void Run(const char* name, double length, int tags) {
  std::mt19937 rng(1);
  std::vector<std::vector<Sample>> data;
  std::vector<std::array<double, P>> truth(tags), start(tags);
  for (int i = 0; i < tags; ++i) {
    double t[17];
    data.push_back(Tag(rng, length, P == 5 ? 1 : 4, t));
    for (int j = 0; j < P - 1; ++j) truth[i][j] = t[j];
    truth[i][P - 1] = 1.0;
    start[i] = truth[i];
    for (int k = 0; k < (P == 5 ? 1 : 4); ++k)
      start[i][4 * k] += 0.02, start[i][4 * k + 1] += 0.5, start[i][4 * k + 2] = 60,
          start[i][4 * k + 3] = 180;
    start[i][P - 1] = 1.5;
  }
  auto time = [&](auto fit, double* err, double* its) {
    double best = 1e30;
    for (int rep = 0; rep < 5; ++rep) {
      double e = 0, n = 0;
      const auto t0 = std::chrono::steady_clock::now();
      for (int i = 0; i < tags; ++i) {
        auto p = start[i];
        n += fit(data[i], p.data());
        e = std::max(e, std::abs(p[1] - truth[i][1]));
      }
      const double us = std::chrono::duration<double, std::micro>(
                            std::chrono::steady_clock::now() - t0).count() / tags;
      best = std::min(best, us);
      *err = e, *its = n / tags;
    }
    return best;
  };
  double e1, e2, e3, i1, i2, i3;
  const double t1 = time([&](auto& s, double* p) { return HandLm<P>(s, p, length); }, &e1, &i1);
  const double t2 = time([&](auto& s, double* p) { return CeresLm<P>(s, p, ceres::DENSE_QR); },
                         &e2, &i2);
  const double t3 = time([&](auto& s, double* p) {
    return CeresLm<P>(s, p, ceres::DENSE_NORMAL_CHOLESKY); }, &e3, &i3);
  std::printf("| %s | %zu | %d | %.1f us (%.1f it) | %.1f us (%.1f it) | %.1f us (%.1f it) | "
              "%.1fx | %.2g / %.2g / %.2g |\n", name, data[0].size(), P, t1, i1, t2, i2, t3, i3,
              std::min(t2, t3) / t1, e1, e2, e3);
}

int main() {
  std::printf("| problem | residuals | params | hand-written LM | Ceres DENSE_QR | "
              "Ceres DENSE_NORMAL_CHOLESKY | Ceres / hand | max |rho err| px |\n"
              "|---|---|---|---|---|---|---|---|\n");
  Run<5>("one side, 30 px", 30, 400);
  Run<17>("tag, 4 sides of 30 px", 30, 200);
  Run<17>("tag, 4 sides of 90 px", 90, 100);
}
