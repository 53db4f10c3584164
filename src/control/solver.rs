//! The excitation solver (thesis §6.1; Wolf & Schearer 2019): the stimulation of each
//! muscle group that best produces a desired joint torque.
//!
//! Given the identified torque per unit excitation R (n_out × m, N·m; column j is R_j(q) of
//! stimulated group j), a desired torque τ_d (n_out, N·m), a regularisation weight λ ≥ 0
//! (N²·m²) and per-group upper bounds u_max ∈ [0, 1]^m, find
//!
//! ```text
//! u* = argmin  ‖R u − τ_d‖² + λ ‖u‖²   subject to  0 ≤ u ≤ u_max,
//! ```
//!
//! that is the bounded least-squares problem A u ≈ b with the augmented system
//! A = [R; √λ I], b = [τ_d; 0]. λ trades torque error for total stimulation (less
//! fatigue, a unique u when m > n_out); u_max lowers a group's ceiling (comfort limits,
//! fatigue, or 0 to switch a group off).
//!
//! # Method
//!
//! An exact bounded-variable least-squares active-set method: Lawson & Hanson's NNLS
//! (1974, ch. 23) generalised to two-sided bounds as in Stark & Parker's BVLS (1995). Each
//! variable is at its lower bound, at its upper bound or free. Starting from u = 0, the
//! outer loop frees the bound variable whose multiplier w = Aᵀ(b − A u) most strongly says
//! that moving it inward lowers the objective; the inner loop solves the least-squares
//! subproblem on the free variables (bound ones held) by Householder QR of the augmented
//! free columns (stacked as [√λ I; R_F] so that each reflection touches one row of the
//! triangular block and the n_out torque rows; no normal equations, whose condition number
//! is the square), and if that solution leaves the box, steps toward it only as
//! far as the box allows and binds the variables that reach a bound. The iteration stops
//! when the Karush–Kuhn–Tucker conditions hold: w_j ≤ 0 at a lower bound, w_j ≥ 0 at an
//! upper bound, w_j = 0 for free variables (to a tolerance scaled by the problem's size).
//! The objective decreases strictly at every outer step, so no free set repeats and the
//! method terminates in finitely many steps with the exact minimiser (up to round-off);
//! [`BoundStatus`] reports the final active set. This is *not* an unconstrained solve
//! followed by clipping, which is neither optimal nor, for correlated groups, close to it.
//!
//! Lawson & Hanson's guard is kept: a freshly freed variable whose subproblem solution does
//! not move inward (round-off, or a column numerically in the span of the free ones when
//! λ = 0 and m > n_out) is put back and skipped until the iterate next changes. In exact
//! arithmetic the free columns stay linearly independent (a freed column has a nonzero
//! inner product with the residual, which is orthogonal to the span of the free columns), so
//! the free subproblem has a unique solution even when R has more columns than rows.
//!
//! # Why hand-written and not `clarabel`
//!
//! The problem is tiny and dense (n_out = 4, m ≤ ~12) and is solved thousands of times per
//! second inside the controller, with a new R(q) and τ_d each time. A general conic
//! interior-point solver would spend more on setup (sparse CSC assembly, KKT factorisation
//! and its symbolic analysis, a dozen or more iterations to a tolerance) than the whole
//! active-set solve takes, and it returns an interior approximation rather than the exact
//! vertex of the active set. The active-set method needs a handful of ≤ (12 + 4) × 12 QR
//! factorisations, terminates exactly in finitely many steps, and with a reused
//! [`ExcitationSolver`] allocates only its result.

use nalgebra::{DMatrix, DVector};

/// Where a variable ended up relative to its bounds 0 ≤ u_j ≤ u_max,j.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoundStatus {
    /// u_j = 0 (also a group whose u_max is 0, which is fixed there).
    Lower,
    /// u_j = u_max,j.
    Upper,
    /// 0 < u_j < u_max,j, with zero gradient.
    Free,
}

/// The solution of one excitation problem.
#[derive(Debug, Clone, PartialEq)]
pub struct ExcitationSolution {
    /// Excitation of each stimulated group, in [0, u_max] (dimensionless).
    pub u: DVector<f64>,
    /// The torque error R u − τ_d (N·m): zero when τ_d is reachable, not otherwise.
    pub residual_nm: DVector<f64>,
    /// ‖R u − τ_d‖² + λ‖u‖² at `u` (N²·m²).
    pub objective: f64,
    /// Number of least-squares subproblems solved (the unit of work of the method).
    pub iterations: usize,
    /// The final active set, one entry per group.
    pub status: Vec<BoundStatus>,
}

/// An invalid input of the excitation solver or, in a numerically pathological case, a
/// solve that did not settle. Each input error names its field.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum SolverError {
    #[error("`{field}` has {found} entries, expected {expected} (to match `{against}`)")]
    DimensionMismatch {
        field: &'static str,
        against: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("`{field}` entry {index} is not finite")]
    NonFinite { field: &'static str, index: usize },
    #[error("`{field}` = {value} is invalid: it must be finite and ≥ 0")]
    BadRegularisation { field: &'static str, value: f64 },
    #[error("`{field}` entry {index} = {value} is not a valid bound: it must lie in [0, 1]")]
    BadBound {
        field: &'static str,
        index: usize,
        value: f64,
    },
    #[error("the active set did not settle after {iterations} subproblem solves")]
    NoConvergence { iterations: usize },
}

/// Multipliers smaller than this fraction of the problem's gradient scale count as zero.
/// Round-off in w = Rᵀ(τ_d − R u) − λ u is about m ε times that scale, far below this.
const KKT_RELATIVE_TOL: f64 = 1e-12;
/// A free column whose component outside the span of the free columns before it is below
/// this fraction of its norm is treated as dependent (condition number above ~1e10).
const RANK_RELATIVE_TOL: f64 = 1e-10;
/// A free variable within this distance of a bound after a step is bound there (the
/// bounds are O(1), so this is a few ulps).
const BOUND_SNAP: f64 = 8.0 * f64::EPSILON;
/// Subproblem solves allowed per variable before the solve is declared stuck. Exact
/// arithmetic needs no cap; it only guards against round-off cycling.
const SOLVES_PER_VARIABLE: usize = 30;

/// A reusable excitation solver: it keeps its work buffers between calls, so a control
/// loop that solves one problem per tick allocates only the returned solution.
#[derive(Debug, Clone, Default)]
pub struct ExcitationSolver {
    u: Vec<f64>,
    z: Vec<f64>,
    w: Vec<f64>,
    upper: Vec<f64>,
    status: Vec<BoundStatus>,
    rejected: Vec<bool>,
    /// Indices of the free variables, in the order they were freed (the QR column order).
    free: Vec<usize>,
    /// Residual τ_d − R u, or the subproblem's right-hand side (n_out).
    resid: Vec<f64>,
    /// ‖r_j‖² of each column of R.
    col_norm2: Vec<f64>,
    /// QR workspace of the free subproblem (see `solve_free`): the triangular block, the
    /// dense block and their right-hand sides.
    qr_t: Vec<f64>,
    qr_d: Vec<f64>,
    qr_y: Vec<f64>,
    qr_b: Vec<f64>,
}

/// Solves one excitation problem with a fresh [`ExcitationSolver`]. See the module
/// documentation for the problem and the method.
///
/// * `r_nm`: n_out × m torque per unit excitation of each group (N·m).
/// * `tau_d_nm`: the desired torque, n_out entries (N·m).
/// * `lambda`: the regularisation weight λ ≥ 0 (N²·m²).
/// * `u_max`: m upper bounds, each in [0, 1].
pub fn solve_excitations(
    r_nm: &DMatrix<f64>,
    tau_d_nm: &DVector<f64>,
    lambda: f64,
    u_max: &DVector<f64>,
) -> Result<ExcitationSolution, SolverError> {
    ExcitationSolver::new().solve(r_nm, tau_d_nm, lambda, u_max)
}

impl ExcitationSolver {
    pub fn new() -> Self {
        Self::default()
    }

    /// Solves min ‖R u − τ_d‖² + λ‖u‖² over 0 ≤ u ≤ u_max; arguments as for
    /// [`solve_excitations`]. The buffers grow to the largest problem seen and are reused.
    pub fn solve(
        &mut self,
        r_nm: &DMatrix<f64>,
        tau_d_nm: &DVector<f64>,
        lambda: f64,
        u_max: &DVector<f64>,
    ) -> Result<ExcitationSolution, SolverError> {
        validate(r_nm, tau_d_nm, lambda, u_max)?;
        let n_out = r_nm.nrows();
        let m = r_nm.ncols();
        // nalgebra stores a DMatrix column-major and contiguously: column j of R is
        // r[j * n_out..(j + 1) * n_out].
        let r = r_nm.as_slice();
        let tau = tau_d_nm.as_slice();
        self.reset(r, n_out, m, u_max.as_slice());

        let kkt_tol = KKT_RELATIVE_TOL * gradient_scale(&self.col_norm2, tau, lambda, &self.upper);
        let max_solves = SOLVES_PER_VARIABLE * (m + 1);
        let mut iterations = 0;

        loop {
            self.multipliers(r, n_out, tau, lambda);
            let Some(j) = self.entering_variable(kkt_tol) else {
                break;
            };
            let was = self.status[j];
            self.status[j] = BoundStatus::Free;
            self.free.push(j);
            let mut first = true;
            loop {
                if iterations >= max_solves {
                    return Err(SolverError::NoConvergence { iterations });
                }
                iterations += 1;
                let solved = self.solve_free(r, n_out, tau, lambda);
                if first {
                    first = false;
                    let inward = solved
                        && match was {
                            BoundStatus::Upper => self.z[j] < self.u[j],
                            _ => self.z[j] > self.u[j],
                        };
                    if !inward {
                        // Lawson & Hanson's guard: put j back and try the next candidate.
                        self.free.pop();
                        self.status[j] = was;
                        self.rejected[j] = true;
                        break;
                    }
                } else if !solved {
                    // A subset of a set of independent columns is independent, so this
                    // only happens through round-off.
                    return Err(SolverError::NoConvergence { iterations });
                }
                if self.step_toward_subproblem_solution() {
                    self.rejected.fill(false);
                    break;
                }
            }
        }

        Ok(self.solution(r_nm, tau_d_nm, lambda, iterations))
    }

    fn reset(&mut self, r: &[f64], n_out: usize, m: usize, u_max: &[f64]) {
        self.col_norm2.clear();
        self.col_norm2.extend((0..m).map(|j| {
            r[j * n_out..(j + 1) * n_out]
                .iter()
                .map(|x| x * x)
                .sum::<f64>()
        }));
        self.u.clear();
        self.u.resize(m, 0.0);
        self.z.clear();
        self.z.resize(m, 0.0);
        self.w.clear();
        self.w.resize(m, 0.0);
        self.upper.clear();
        self.upper.extend_from_slice(u_max);
        self.status.clear();
        self.status.resize(m, BoundStatus::Lower);
        self.rejected.clear();
        self.rejected.resize(m, false);
        self.free.clear();
        self.resid.clear();
        self.resid.resize(n_out, 0.0);
        self.qr_t.resize(m * m, 0.0);
        self.qr_d.resize(n_out * m, 0.0);
        self.qr_y.resize(m, 0.0);
        self.qr_b.resize(n_out, 0.0);
    }

    /// w = Aᵀ(b − A u) = Rᵀ(τ_d − R u) − λ u: minus half the objective's gradient.
    fn multipliers(&mut self, r: &[f64], n_out: usize, tau: &[f64], lambda: f64) {
        self.resid.copy_from_slice(tau);
        for (j, &uj) in self.u.iter().enumerate() {
            if uj != 0.0 {
                let col = &r[j * n_out..(j + 1) * n_out];
                for (ri, ci) in self.resid.iter_mut().zip(col) {
                    *ri -= ci * uj;
                }
            }
        }
        for j in 0..self.u.len() {
            let col = &r[j * n_out..(j + 1) * n_out];
            let dot: f64 = col.iter().zip(&self.resid).map(|(c, e)| c * e).sum();
            self.w[j] = dot - lambda * self.u[j];
        }
    }

    /// The bound variable whose release most decreases the objective, if any beats the
    /// tolerance. Groups with u_max = 0 are fixed; rejected ones wait for the next change.
    fn entering_variable(&self, kkt_tol: f64) -> Option<usize> {
        let mut best: Option<(usize, f64)> = None;
        for j in 0..self.u.len() {
            if self.rejected[j] || self.upper[j] <= 0.0 {
                continue;
            }
            let gain = match self.status[j] {
                BoundStatus::Free => continue,
                BoundStatus::Lower => self.w[j],
                BoundStatus::Upper => -self.w[j],
            };
            if gain > kkt_tol && best.is_none_or(|(_, g)| gain > g) {
                best = Some((j, gain));
            }
        }
        best.map(|(j, _)| j)
    }

    /// Solves min ‖R_F z − (τ_d − R_B u_B)‖² + λ‖z‖² for the free variables, writing z[F].
    /// Returns false if the free columns are numerically dependent.
    ///
    /// The augmented matrix is stacked with its regularisation rows first, [√λ I; R_F]
    /// (p + n_out rows, p = |F|), and triangularised by Householder reflections that each
    /// act on one row of the (upper triangular) top block and the n_out dense rows only:
    /// the top block starts diagonal and rows below step k are never touched, so the
    /// factor T (p × p) of [√λ I; R_F] = Q [T; 0] costs O(n_out p²) rather than
    /// O((n_out + p) p²). With λ = 0 the top block starts at zero and the same sweep is
    /// the QR factorisation of R_F.
    fn solve_free(&mut self, r: &[f64], n_out: usize, tau: &[f64], lambda: f64) -> bool {
        let p = self.free.len();
        let sqrt_lambda = lambda.sqrt();

        // Right-hand side [0; τ_d − R_B u_B]: `y` for the top rows, `b` for the dense ones.
        let b = &mut self.qr_b[..n_out];
        b.copy_from_slice(tau);
        for (j, &uj) in self.u.iter().enumerate() {
            if self.status[j] != BoundStatus::Free && uj != 0.0 {
                let col = &r[j * n_out..(j + 1) * n_out];
                for (bi, ci) in b.iter_mut().zip(col) {
                    *bi -= ci * uj;
                }
            }
        }
        let y = &mut self.qr_y[..p];
        y.fill(0.0);

        // T: p × p column-major, √λ on the diagonal; D: n_out × p, the free columns of R.
        let t = &mut self.qr_t[..p * p];
        t.fill(0.0);
        let d = &mut self.qr_d[..n_out * p];
        for (c, &j) in self.free.iter().enumerate() {
            t[c * p + c] = sqrt_lambda;
            d[c * n_out..(c + 1) * n_out].copy_from_slice(&r[j * n_out..(j + 1) * n_out]);
        }

        for k in 0..p {
            // The part of column k not yet eliminated: (T[k, k], D[·, k]).
            let tkk = t[k * p + k];
            let (head, tail) = d.split_at_mut((k + 1) * n_out);
            let v_tail = &head[k * n_out..];
            let norm2 = tkk * tkk + v_tail.iter().map(|x| x * x).sum::<f64>();
            let norm = norm2.sqrt();
            let own_norm = (self.col_norm2[self.free[k]] + lambda).sqrt();
            if norm <= RANK_RELATIVE_TOL * own_norm {
                return false;
            }
            // Reflect onto alpha e_k with alpha = −sign(T[k, k]) · norm (no cancellation);
            // v = (T[k, k] − alpha, D[·, k]), vᵀv = 2 (norm² − T[k, k] alpha).
            let alpha = if tkk > 0.0 { -norm } else { norm };
            let v_head = tkk - alpha;
            let vtv = 2.0 * (norm2 - tkk * alpha);
            t[k * p + k] = alpha;
            for (c, col) in tail.chunks_exact_mut(n_out).enumerate() {
                let tkj = &mut t[(k + 1 + c) * p + k];
                reflect(v_head, v_tail, vtv, tkj, col);
            }
            reflect(v_head, v_tail, vtv, &mut y[k], b);
        }

        // Back substitution T z = y.
        for k in (0..p).rev() {
            let mut s = y[k];
            for c in k + 1..p {
                s -= t[c * p + k] * self.z[self.free[c]];
            }
            self.z[self.free[k]] = s / t[k * p + k];
        }
        true
    }

    /// Moves the free variables from u toward the subproblem solution z. If z is inside
    /// the box, takes it and returns true; otherwise steps as far as the box allows, binds
    /// the variables that reached a bound and returns false.
    fn step_toward_subproblem_solution(&mut self) -> bool {
        let mut alpha = 1.0;
        let mut limiting: Option<(usize, BoundStatus)> = None;
        for &k in &self.free {
            let (zk, uk, hi) = (self.z[k], self.u[k], self.upper[k]);
            let hit = if zk <= 0.0 {
                Some(((0.0 - uk) / (zk - uk), BoundStatus::Lower))
            } else if zk >= hi {
                Some(((hi - uk) / (zk - uk), BoundStatus::Upper))
            } else {
                None
            };
            if let Some((ratio, side)) = hit {
                // z_k is outside and u_k inside or on the far bound, so ratio ∈ [0, 1].
                let ratio = ratio.clamp(0.0, 1.0);
                if limiting.is_none() || ratio < alpha {
                    alpha = ratio;
                    limiting = Some((k, side));
                }
            }
        }
        let Some((k_limit, side)) = limiting else {
            for &k in &self.free {
                self.u[k] = self.z[k];
            }
            return true;
        };
        for &k in &self.free {
            self.u[k] += alpha * (self.z[k] - self.u[k]);
        }
        self.status[k_limit] = side;
        let (u, upper, status) = (&mut self.u, &self.upper, &mut self.status);
        self.free.retain(|&k| {
            if status[k] == BoundStatus::Free {
                if u[k] <= BOUND_SNAP {
                    status[k] = BoundStatus::Lower;
                } else if u[k] >= upper[k] - BOUND_SNAP {
                    status[k] = BoundStatus::Upper;
                }
            }
            match status[k] {
                BoundStatus::Lower => u[k] = 0.0,
                BoundStatus::Upper => u[k] = upper[k],
                BoundStatus::Free => return true,
            }
            false
        });
        false
    }

    fn solution(
        &self,
        r_nm: &DMatrix<f64>,
        tau_d_nm: &DVector<f64>,
        lambda: f64,
        iterations: usize,
    ) -> ExcitationSolution {
        let u = DVector::from_column_slice(&self.u);
        let residual_nm = r_nm * &u - tau_d_nm;
        let objective = residual_nm.norm_squared() + lambda * u.norm_squared();
        ExcitationSolution {
            u,
            residual_nm,
            objective,
            iterations,
            status: self.status.clone(),
        }
    }
}

/// Applies the Householder reflection I − 2 v vᵀ / vᵀv, v = (v_head, v_tail), to the
/// vector (x_head, x_tail).
fn reflect(v_head: f64, v_tail: &[f64], vtv: f64, x_head: &mut f64, x_tail: &mut [f64]) {
    let dot = v_head * *x_head
        + v_tail
            .iter()
            .zip(x_tail.iter())
            .map(|(v, x)| v * x)
            .sum::<f64>();
    let f = 2.0 * dot / vtv;
    *x_head -= f * v_head;
    for (x, v) in x_tail.iter_mut().zip(v_tail) {
        *x -= f * v;
    }
}

/// An upper bound on |w_j| over the box: max_j ‖r_j‖ (‖τ_d‖ + Σ_j ‖r_j‖ u_max,j) + λ.
fn gradient_scale(col_norm2: &[f64], tau: &[f64], lambda: f64, upper: &[f64]) -> f64 {
    let tau_norm = tau.iter().map(|t| t * t).sum::<f64>().sqrt();
    let mut max_col = 0.0_f64;
    let mut reach = 0.0;
    for (&norm2, &hi) in col_norm2.iter().zip(upper) {
        let norm = norm2.sqrt();
        max_col = max_col.max(norm);
        reach += norm * hi;
    }
    max_col * (tau_norm + reach) + lambda
}

fn validate(
    r_nm: &DMatrix<f64>,
    tau_d_nm: &DVector<f64>,
    lambda: f64,
    u_max: &DVector<f64>,
) -> Result<(), SolverError> {
    if tau_d_nm.len() != r_nm.nrows() {
        return Err(SolverError::DimensionMismatch {
            field: "tau_d_nm",
            against: "rows of r_nm",
            expected: r_nm.nrows(),
            found: tau_d_nm.len(),
        });
    }
    if u_max.len() != r_nm.ncols() {
        return Err(SolverError::DimensionMismatch {
            field: "u_max",
            against: "columns of r_nm",
            expected: r_nm.ncols(),
            found: u_max.len(),
        });
    }
    let check_finite = |field, values: &[f64]| match values.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(SolverError::NonFinite { field, index }),
        None => Ok(()),
    };
    check_finite("r_nm", r_nm.as_slice())?;
    check_finite("tau_d_nm", tau_d_nm.as_slice())?;
    if !(lambda.is_finite() && lambda >= 0.0) {
        return Err(SolverError::BadRegularisation {
            field: "lambda",
            value: lambda,
        });
    }
    if let Some((index, &value)) = u_max
        .iter()
        .enumerate()
        .find(|(_, v)| !(0.0..=1.0).contains(*v))
    {
        return Err(SolverError::BadBound {
            field: "u_max",
            index,
            value,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::rng::SplitMix64 as Rng;

    struct Problem {
        r: DMatrix<f64>,
        tau: DVector<f64>,
        lambda: f64,
        u_max: DVector<f64>,
    }

    /// A random problem: R with entries in [−1, 1] (sometimes with two nearly equal columns,
    /// as for overlapping groups), bounds in [0.2, 1] (sometimes exactly 1 or 0), and a
    /// target that is either R u for a u in a box larger than the feasible one (reachable or
    /// just out of reach) or a large random torque (out of reach).
    fn random_problem(rng: &mut Rng, n_out: usize, m: usize, lambda: f64) -> Problem {
        let mut r = DMatrix::from_fn(n_out, m, |_, _| rng.uniform(-1.0, 1.0));
        if m >= 2 && rng.below(4) == 0 {
            let (a, b) = (rng.below(m), rng.below(m));
            if a != b {
                let col = r.column(a).clone_owned() * rng.uniform(0.5, 1.5);
                r.set_column(b, &col);
            }
        }
        let u_max = DVector::from_fn(m, |_, _| match rng.below(6) {
            0 => 1.0,
            1 => 0.0,
            _ => rng.uniform(0.2, 1.0),
        });
        let tau = if rng.below(3) == 0 {
            DVector::from_fn(n_out, |_, _| rng.uniform(-4.0, 4.0))
        } else {
            let u = DVector::from_fn(m, |_, _| rng.uniform(-0.3, 1.3));
            &r * u
        };
        Problem {
            r,
            tau,
            lambda,
            u_max,
        }
    }

    fn solve(p: &Problem) -> ExcitationSolution {
        solve_excitations(&p.r, &p.tau, p.lambda, &p.u_max).expect("valid problem")
    }

    fn objective(p: &Problem, u: &DVector<f64>) -> f64 {
        (&p.r * u - &p.tau).norm_squared() + p.lambda * u.norm_squared()
    }

    /// The exact optimum by enumeration: every assignment of {lower, upper, free} to the
    /// variables, the free subproblem solved by SVD, the best box-feasible candidate kept.
    /// Some optimum has linearly independent free columns (move along a null direction until
    /// a bound is hit), and for those the SVD solution is the unique subproblem solution, so
    /// the minimum over the candidates is the global minimum.
    fn brute_force(p: &Problem) -> (DVector<f64>, f64) {
        let (n_out, m) = p.r.shape();
        let mut best = (DVector::zeros(m), objective(p, &DVector::zeros(m)));
        let mut states = vec![0u8; m];
        let total = 3usize.pow(m as u32);
        for code in 0..total {
            let mut c = code;
            for s in states.iter_mut() {
                *s = (c % 3) as u8;
                c /= 3;
            }
            let mut u = DVector::zeros(m);
            let free: Vec<usize> = (0..m).filter(|&j| states[j] == 2).collect();
            for j in 0..m {
                if states[j] == 1 {
                    u[j] = p.u_max[j];
                }
            }
            if !free.is_empty() {
                let rows = n_out + free.len();
                let mut a = DMatrix::zeros(rows, free.len());
                let mut b = DVector::zeros(rows);
                let fixed = &p.r * &u;
                for i in 0..n_out {
                    b[i] = p.tau[i] - fixed[i];
                }
                for (c, &j) in free.iter().enumerate() {
                    for i in 0..n_out {
                        a[(i, c)] = p.r[(i, j)];
                    }
                    a[(n_out + c, c)] = p.lambda.sqrt();
                }
                let Ok(z) = a.svd(true, true).solve(&b, 1e-13) else {
                    continue;
                };
                for (c, &j) in free.iter().enumerate() {
                    u[j] = z[c];
                }
            }
            let feasible = (0..m).all(|j| u[j] >= -1e-12 && u[j] <= p.u_max[j] + 1e-12);
            if feasible {
                let f = objective(p, &u);
                if f < best.1 {
                    best = (u, f);
                }
            }
        }
        best
    }

    /// Checks feasibility, the reported fields and the KKT conditions of a solution.
    fn assert_kkt(p: &Problem, s: &ExcitationSolution) {
        let m = p.r.ncols();
        assert_eq!(s.u.len(), m);
        assert_eq!(s.status.len(), m);
        let residual = &p.r * &s.u - &p.tau;
        assert!((&residual - &s.residual_nm).norm() <= 1e-12 * (1.0 + residual.norm()));
        assert!((objective(p, &s.u) - s.objective).abs() <= 1e-12 * (1.0 + s.objective));
        // Half the gradient: Rᵀ(R u − τ_d) + λ u.
        let grad = p.r.transpose() * &residual + &s.u * p.lambda;
        let scale = 1.0 + p.r.norm() * (p.tau.norm() + p.r.norm()) + p.lambda;
        let tol = 1e-9 * scale;
        for j in 0..m {
            let (uj, hi, g) = (s.u[j], p.u_max[j], grad[j]);
            assert!(uj >= 0.0 && uj <= hi, "u[{j}] = {uj} outside [0, {hi}]");
            match s.status[j] {
                BoundStatus::Lower => {
                    assert_eq!(uj, 0.0);
                    // At the lower bound the objective must not decrease inward.
                    assert!(g >= -tol || hi == 0.0, "lower u[{j}]: gradient {g}");
                }
                BoundStatus::Upper => {
                    assert_eq!(uj, hi);
                    assert!(g <= tol, "upper u[{j}]: gradient {g}");
                }
                BoundStatus::Free => {
                    assert!(uj > 0.0 && uj < hi);
                    assert!(g.abs() <= tol, "free u[{j}]: gradient {g}");
                }
            }
        }
    }

    fn assert_matches_brute_force(p: &Problem) -> ExcitationSolution {
        let s = solve(p);
        assert_kkt(p, &s);
        let (_, best) = brute_force(p);
        assert!(
            (s.objective - best).abs() <= 1e-9 * (1.0 + best),
            "objective {} vs brute force {best}",
            s.objective
        );
        s
    }

    #[test]
    fn matches_brute_force_on_random_problems() {
        let mut rng = Rng(1);
        let mut unreachable = 0;
        for trial in 0..400 {
            let n_out = 1 + rng.below(4);
            let m = 1 + rng.below(6);
            let p = random_problem(&mut rng, n_out, m, 0.0);
            let s = assert_matches_brute_force(&p);
            if s.residual_nm.norm() > 1e-3 {
                unreachable += 1;
            }
            assert!(
                s.iterations > 0 || s.u.iter().all(|&u| u == 0.0),
                "trial {trial}"
            );
        }
        // The set must exercise out-of-reach targets (non-zero residual) too.
        assert!(unreachable > 50, "only {unreachable} unreachable targets");
    }

    #[test]
    fn matches_brute_force_with_regularisation() {
        let mut rng = Rng(2);
        for _ in 0..300 {
            let lambda = [1e-4, 0.01, 0.3, 3.0][rng.below(4)];
            let m = 1 + rng.below(6);
            let p = random_problem(&mut rng, 4, m, lambda);
            assert_matches_brute_force(&p);
        }
    }

    #[test]
    fn regularisation_shrinks_the_excitation() {
        let mut rng = Rng(3);
        for _ in 0..50 {
            let mut p = random_problem(&mut rng, 4, 6, 0.0);
            let plain = solve(&p);
            p.lambda = 1.0;
            let regularised = solve(&p);
            assert_kkt(&p, &regularised);
            assert!(regularised.u.norm() <= plain.u.norm() + 1e-9);
        }
    }

    #[test]
    fn kkt_conditions_hold_for_controller_sized_problems() {
        let mut rng = Rng(4);
        for _ in 0..500 {
            let m = [9, 12][rng.below(2)];
            let lambda = [0.0, 1e-3, 0.1][rng.below(3)];
            let p = random_problem(&mut rng, 4, m, lambda);
            assert_kkt(&p, &solve(&p));
        }
    }

    #[test]
    fn reachable_target_is_met_exactly() {
        let mut rng = Rng(5);
        for _ in 0..100 {
            let m = 1 + rng.below(4);
            let r = DMatrix::from_fn(4, m, |_, _| rng.uniform(-1.0, 1.0));
            let u_true = DVector::from_fn(m, |_, _| rng.uniform(0.1, 0.9));
            let p = Problem {
                tau: &r * &u_true,
                r,
                lambda: 0.0,
                u_max: DVector::from_element(m, 1.0),
            };
            let s = solve(&p);
            assert!((&s.u - &u_true).norm() <= 1e-9, "{} vs {}", s.u, u_true);
            assert!(s.residual_nm.norm() <= 1e-9);
            assert!(s.status.iter().all(|&b| b == BoundStatus::Free));
        }
    }

    #[test]
    fn unreachable_target_leaves_a_residual() {
        // Two groups that can only flex: an extension torque is out of reach, and the best
        // the solver can do is not to stimulate at all.
        let r = DMatrix::from_row_slice(2, 2, &[1.0, 0.5, 0.2, 1.0]);
        let p = Problem {
            r,
            tau: DVector::from_column_slice(&[-1.0, -1.0]),
            lambda: 0.0,
            u_max: DVector::from_element(2, 1.0),
        };
        let s = assert_matches_brute_force(&p);
        assert_eq!(s.u, DVector::zeros(2));
        assert_eq!(s.residual_nm, DVector::from_column_slice(&[1.0, 1.0]));
        assert_eq!(s.status, vec![BoundStatus::Lower; 2]);

        // A flexion torque beyond the groups' strength saturates them instead.
        let p = Problem {
            tau: DVector::from_column_slice(&[10.0, 10.0]),
            ..p
        };
        let s = assert_matches_brute_force(&p);
        assert_eq!(s.u, DVector::from_element(2, 1.0));
        assert!(s.residual_nm.norm() > 1.0);
    }

    #[test]
    fn upper_bounds_below_one_are_respected() {
        let mut rng = Rng(6);
        let mut saturated = 0;
        for _ in 0..200 {
            let m = 1 + rng.below(6);
            let mut p = random_problem(&mut rng, 4, m, 0.0);
            p.u_max = DVector::from_fn(m, |_, _| rng.uniform(0.05, 0.5));
            let s = assert_matches_brute_force(&p);
            for j in 0..m {
                assert!(s.u[j] <= p.u_max[j]);
                if s.status[j] == BoundStatus::Upper {
                    assert_eq!(s.u[j], p.u_max[j]);
                    saturated += 1;
                }
            }
        }
        assert!(saturated > 50, "only {saturated} saturated groups");
    }

    #[test]
    fn zero_bound_switches_a_group_off() {
        let r = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, 1.0]);
        let tau = DVector::from_column_slice(&[0.5, 0.5]);
        let u_max = DVector::from_column_slice(&[1.0, 0.0]);
        let s = solve_excitations(&r, &tau, 0.0, &u_max).expect("valid");
        assert_eq!(s.u, DVector::from_column_slice(&[0.5, 0.0]));
        assert_eq!(s.status, vec![BoundStatus::Free, BoundStatus::Lower]);
    }

    #[test]
    fn duplicate_columns_without_regularisation() {
        // Identical groups make R rank-deficient; the minimiser is not unique but the
        // objective is, and the guard keeps the free columns independent.
        let col = [0.3, -0.2, 0.8, 0.1];
        let r = DMatrix::from_fn(4, 3, |i, j| if j < 2 { col[i] } else { 0.5 - col[i] });
        let p = Problem {
            tau: &r * DVector::from_column_slice(&[0.6, 0.6, 0.2]),
            r,
            lambda: 0.0,
            u_max: DVector::from_element(3, 1.0),
        };
        let s = assert_matches_brute_force(&p);
        assert!(s.residual_nm.norm() <= 1e-9);
    }

    #[test]
    fn reused_solver_matches_fresh_solves() {
        let mut rng = Rng(7);
        let mut solver = ExcitationSolver::new();
        for _ in 0..100 {
            let (n_out, m) = (1 + rng.below(5), rng.below(10));
            let lambda = [0.0, 0.05][rng.below(2)];
            let p = random_problem(&mut rng, n_out, m, lambda);
            let reused = solver.solve(&p.r, &p.tau, p.lambda, &p.u_max).expect("ok");
            assert_eq!(reused, solve(&p));
        }
    }

    #[test]
    fn empty_and_zero_problems() {
        let tau = DVector::from_column_slice(&[1.0, -2.0]);
        let s = solve_excitations(&DMatrix::zeros(2, 0), &tau, 0.0, &DVector::zeros(0))
            .expect("no groups is valid");
        assert_eq!(s.u.len(), 0);
        assert_eq!(s.residual_nm, -&tau);
        assert_eq!(s.objective, 5.0);

        let s = solve_excitations(
            &DMatrix::zeros(4, 3),
            &DVector::zeros(4),
            0.0,
            &DVector::from_element(3, 1.0),
        )
        .expect("valid");
        assert_eq!(s.u, DVector::zeros(3));
        assert_eq!(s.iterations, 0);
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let r = DMatrix::from_element(4, 3, 0.5);
        let tau = DVector::from_element(4, 1.0);
        let u_max = DVector::from_element(3, 1.0);
        let err = |r: &DMatrix<f64>, tau: &DVector<f64>, lambda: f64, u_max: &DVector<f64>| {
            solve_excitations(r, tau, lambda, u_max).expect_err("must be rejected")
        };

        assert!(matches!(
            err(&r, &DVector::zeros(3), 0.0, &u_max),
            SolverError::DimensionMismatch {
                field: "tau_d_nm",
                expected: 4,
                found: 3,
                ..
            }
        ));
        assert!(matches!(
            err(&r, &tau, 0.0, &DVector::zeros(4)),
            SolverError::DimensionMismatch {
                field: "u_max",
                expected: 3,
                found: 4,
                ..
            }
        ));
        let mut bad_r = r.clone();
        bad_r[(2, 1)] = f64::NAN;
        assert_eq!(
            err(&bad_r, &tau, 0.0, &u_max),
            SolverError::NonFinite {
                field: "r_nm",
                index: 6
            }
        );
        let mut bad_tau = tau.clone();
        bad_tau[3] = f64::INFINITY;
        assert_eq!(
            err(&r, &bad_tau, 0.0, &u_max),
            SolverError::NonFinite {
                field: "tau_d_nm",
                index: 3
            }
        );
        for lambda in [-1e-9, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                err(&r, &tau, lambda, &u_max),
                SolverError::BadRegularisation {
                    field: "lambda",
                    ..
                }
            ));
        }
        for (index, value) in [(0, 1.5), (1, -0.1), (2, f64::NAN)] {
            let mut bad = u_max.clone();
            bad[index] = value;
            match err(&r, &tau, 0.0, &bad) {
                SolverError::BadBound {
                    field: "u_max",
                    index: i,
                    ..
                } => assert_eq!(i, index),
                other => panic!("unexpected {other:?}"),
            }
        }
        // The messages name the field.
        let message = err(&r, &tau, -1.0, &u_max).to_string();
        assert!(message.contains("lambda"), "{message}");
    }
}
