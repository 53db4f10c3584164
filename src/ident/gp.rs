//! Semiparametric Gaussian-process torque models (thesis §5.4–5.5; Schearer et al.,
//! IROS 2014 and TNSRE; Rasmussen & Williams 2006, "R&W").
//!
//! One [`TorqueModel`] maps the configuration q (5 angles, rad) to the 4 joint torques
//! (3 shoulder + elbow, N·m) of one identified model: the passive p(q) or one muscle
//! group's R_j(q). Each output k is a GP
//!
//! ```text
//! τ_k(q) ~ GP( Φ(q) μ_k,  σ_f,k² exp(−½ Σ_d (q_d − q'_d)² / ℓ_d²) + Φ(q) Σ_k Φ(q')ᵀ )
//! y = τ_k(q) + ε,  ε ~ N(0, σ_n,k²)
//! ```
//!
//! with (μ_k, Σ_k) the Bayesian-linear-regression posterior of [`super::blr`] (R&W §2.7,
//! "explicit basis functions"; GPML `{covSum, {covSEard, covUNCERT}}`). The posterior
//! predictive mean and variance are R&W eq. 2.25–2.26 with this covariance and mean.
//!
//! # Hyperparameters and their sharing
//!
//! θ = (σ_f, ℓ_1 … ℓ_5, σ_n) maximises the log marginal likelihood (R&W eq. 2.30) with its
//! analytic gradient (R&W eq. 5.9) by L-BFGS (`argmin`), at most 100 likelihood evaluations
//! (GPML `minimize(…, -100, …)`). By default ([`HyperSharing::Shared`]) the four outputs of a
//! model share one θ in *standardised* units: output k is divided by its scale c_k (the RMS
//! of its residual after the parametric mean), so σ_f,k = c_k σ̃_f and σ_n,k = c_k σ̃_n and
//! all outputs share the length scales ℓ. The four covariance matrices then differ only in
//! their rank-m term ΦΣ_kΦᵀ, so one evaluation needs one n × n Cholesky factorisation
//! (A = σ̃_f² C + σ̃_n² I) and Woodbury/determinant-lemma updates for the rest (R&W eq.
//! A.9–A.10), and prediction evaluates the SE kernel once for all outputs. The trade-off: the
//! outputs must agree on which angles matter and on the signal-to-noise ratio of their
//! residuals, which holds for torques of one rigid arm loaded by one muscle group (and the
//! smoother ℓ fitted from 4 × n values is less prone to overfit 16–64 points).
//! [`HyperSharing::PerOutput`] fits four independent θ (four searches, ≈ 4× the cost).
//!
//! # Search space
//!
//! The search runs in log space, θ̃ = ln θ, with bounds (standardised units, range_d the
//! spread of angle d in the training set):
//! ln ℓ_d ∈ [ln(0.05 range_d), ln(20 range_d)], σ̃_f ∈ [10⁻³, 10], σ̃_n ∈ [10⁻³, 10].
//! The bounds are imposed by the smooth map θ̃ = c + h tanh(u / h) (c the centre, h the half
//! width), which has unit slope at the centre, so L-BFGS works on an unconstrained u that
//! is the log parameter in the interior. σ̃_n ≥ 10⁻³ bounds the condition number of A by
//! about n·10⁸. An angle that does not vary in the training set (range < 10⁻⁹ rad) has no
//! information on its length scale: it is held at 1 rad (or its warm-start value).
//!
//! Initial values: σ̃_f = 1 (the residual's own scale), σ̃_n = 0.1 (a small fraction of it),
//! ℓ_d = range_d / 2; or, for a warm start (re-identification between sessions), the given
//! θ converted to the standardised units of the new data. For GP-only fits the first
//! L-BFGS step is bounded so that it changes no log hyperparameter by more than 1 (see
//! `maximise`).
//!
//! # Cost of one evaluation (n points, m basis functions, k outputs)
//!
//! SE kernel from per-dimension squared distances computed once per search (n²/2
//! exponentials); one Cholesky factorisation of A (nalgebra); A⁻¹ = L⁻ᵀL⁻¹ from its factor
//! (a triangular inverse, then one dense product) for the trace term of eq. 5.9;
//! A⁻¹[r_1…r_k Φ] in one product; k small m × m capacitance factorisations; one
//! n × (m + k) × n product for the low-rank part of W; the traces as dot products over
//! the packed lower triangle. All buffers are allocated once per search, and L-BFGS asks
//! for the cost and the gradient at the same point separately, so the pair is cached.
//!
//! # Storage
//!
//! A model serialises as [`TorqueModelData`]: variant, basis name, training data, the BLR
//! posteriors and the hyperparameters. Everything else (Cholesky factors of K_k, α_k, the
//! prediction weights) is recomputed by [`TorqueModel::from_data`], which validates the
//! content and is also the last step of fitting, so a JSON round trip predicts
//! bit-identically.

use super::basis::{Basis, MAX_BASIS, N_Q};
use super::blr::{self, BlrError, BlrOptions, BlrPosterior, GaussianPrior};
use argmin::core::{CostFunction, Executor, Gradient};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;
use nalgebra::{Cholesky, DMatrix, DVector, Dyn};
use serde::{Deserialize, Serialize};
use std::cell::RefCell;

/// Number of torque outputs of a model (shoulder 3 + elbow).
pub const N_OUT: usize = 4;
/// Number of GP hyperparameters: σ_f, ℓ_1 … ℓ_5, σ_n.
pub const N_HYPER: usize = N_Q + 2;

const LN_2PI: f64 = 1.837_877_066_409_345_5;
/// Bounds of σ̃_f and σ̃_n (standardised units).
const SIGNAL_BOUNDS: [f64; 2] = [1e-3, 10.0];
const NOISE_BOUNDS: [f64; 2] = [1e-3, 10.0];
/// Bounds of ℓ_d as multiples of the training range of angle d.
const LENGTH_BOUNDS_REL: [f64; 2] = [0.05, 20.0];
/// Angles with a smaller training range have a fixed length scale.
const MIN_RANGE_RAD: f64 = 1e-9;
const FIXED_LENGTH_RAD: f64 = 1.0;
/// An output scale is at least this fraction of the largest output scale.
const REL_SCALE_FLOOR: f64 = 1e-6;

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum GpError {
    #[error("no training points")]
    Empty,
    #[error("`{what}` has length {found}, expected {expected}")]
    LengthMismatch {
        what: String,
        expected: usize,
        found: usize,
    },
    #[error("`{what}` is not finite")]
    NonFinite { what: String },
    #[error("the parametric (BLR) fit of output {output} failed: {source}")]
    Blr {
        output: usize,
        #[source]
        source: BlrError,
    },
    #[error("hyperparameter `{what}` = {value} is invalid: it must be finite and > 0")]
    Hyperparameter { what: String, value: f64 },
    #[error("the covariance matrix of {what} is not positive definite")]
    NotPositiveDefinite { what: String },
    #[error("the option `{field}` is invalid: {reason}")]
    Options { field: &'static str, reason: String },
    #[error("the hyperparameter search failed: {0}")]
    Optimiser(String),
    #[error("the stored model is inconsistent: {0}")]
    Corrupt(String),
}

fn non_finite(what: impl Into<String>) -> GpError {
    GpError::NonFinite { what: what.into() }
}

// ---------------------------------------------------------------------------------------
// Public configuration types
// ---------------------------------------------------------------------------------------

/// Which parts of the model are used (thesis §5.5 compares all three).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// Parametric mean Φβ plus SE-ARD GP with the BLR uncertainty in the covariance.
    #[default]
    Semiparametric,
    /// The BLR alone: mean φᵀμ, variance φᵀΣφ + s².
    ParametricOnly,
    /// Zero mean, SE-ARD covariance only.
    GpOnly,
}

impl Variant {
    fn uses_basis(self) -> bool {
        !matches!(self, Variant::GpOnly)
    }
    fn uses_gp(self) -> bool {
        !matches!(self, Variant::ParametricOnly)
    }
}

/// GP hyperparameters of one output, in physical units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hyperparameters {
    /// σ_f (N·m): prior standard deviation of the SE part.
    pub signal_std_nm: f64,
    /// ℓ_d (rad), one per configuration angle.
    pub length_scales_rad: [f64; N_Q],
    /// σ_n (N·m): standard deviation of the measurement noise.
    pub noise_std_nm: f64,
}

impl Hyperparameters {
    /// Every value finite and > 0.
    pub fn validate(&self, what: &str) -> Result<(), GpError> {
        let check = |name: String, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(GpError::Hyperparameter {
                    what: name,
                    value: v,
                })
            }
        };
        check(format!("{what}.signal_std_nm"), self.signal_std_nm)?;
        for (d, &l) in self.length_scales_rad.iter().enumerate() {
            check(format!("{what}.length_scales_rad[{d}]"), l)?;
        }
        check(format!("{what}.noise_std_nm"), self.noise_std_nm)
    }

    /// (ln σ_f, ln ℓ_1, …, ln ℓ_5, ln σ_n): the parametrisation of [`LmlObjective`].
    pub fn to_log(&self) -> [f64; N_HYPER] {
        let mut t = [0.0; N_HYPER];
        t[0] = self.signal_std_nm.ln();
        for d in 0..N_Q {
            t[1 + d] = self.length_scales_rad[d].ln();
        }
        t[N_HYPER - 1] = self.noise_std_nm.ln();
        t
    }

    /// Inverse of [`Hyperparameters::to_log`].
    pub fn from_log(t: &[f64; N_HYPER]) -> Self {
        let mut length_scales_rad = [0.0; N_Q];
        for d in 0..N_Q {
            length_scales_rad[d] = t[1 + d].exp();
        }
        Hyperparameters {
            signal_std_nm: t[0].exp(),
            length_scales_rad,
            noise_std_nm: t[N_HYPER - 1].exp(),
        }
    }
}

/// How the outputs of one model share hyperparameters (module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HyperSharing {
    /// One standardised θ for all four outputs: one search, one Cholesky per evaluation.
    #[default]
    Shared,
    /// An independent θ per output: four searches.
    PerOutput,
}

/// Where the hyperparameters come from.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum HyperFit {
    /// Maximise the marginal likelihood from the data-driven initial guess.
    #[default]
    Optimise,
    /// Maximise it starting from earlier hyperparameters (re-identification).
    WarmStart([Hyperparameters; N_OUT]),
    /// Use these hyperparameters as they are (no search).
    Fixed([Hyperparameters; N_OUT]),
}

/// Options of [`TorqueModel::fit`].
#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    pub variant: Variant,
    pub basis: Basis,
    pub sharing: HyperSharing,
    pub hyper: HyperFit,
    /// Prior N(μ₀, Σ₀) of the basis weights of each output; `None` is the flat prior.
    pub priors: Option<[GaussianPrior; N_OUT]>,
    pub blr: BlrOptions,
    /// Largest number of likelihood+gradient evaluations per search (GPML's −100).
    pub max_evaluations: usize,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            variant: Variant::Semiparametric,
            basis: Basis::ArmGravity,
            sharing: HyperSharing::Shared,
            hyper: HyperFit::Optimise,
            priors: None,
            blr: BlrOptions::default(),
            max_evaluations: 100,
        }
    }
}

/// Diagnostics of a fit (not serialised).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FitInfo {
    /// Likelihood evaluations used by each hyperparameter search (one entry per search).
    pub evaluations: Vec<usize>,
    /// The output scales c_k (N·m) of the standardisation.
    pub output_scales_nm: [f64; N_OUT],
}

// ---------------------------------------------------------------------------------------
// Serialised form
// ---------------------------------------------------------------------------------------

/// A BLR posterior as stored: μ, Σ (row by row) and s².
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoredPosterior {
    pub mean: Vec<f64>,
    pub cov: Vec<Vec<f64>>,
    /// s² (N²·m²).
    pub noise_var_nm2: f64,
}

impl StoredPosterior {
    fn from_blr(p: &BlrPosterior) -> Self {
        StoredPosterior {
            mean: p.mean.iter().copied().collect(),
            cov: p
                .cov
                .row_iter()
                .map(|r| r.iter().copied().collect())
                .collect(),
            noise_var_nm2: p.noise_var,
        }
    }
}

/// One output as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputData {
    /// The BLR posterior (`Semiparametric`, `ParametricOnly`).
    pub parametric: Option<StoredPosterior>,
    /// GP hyperparameters (`Semiparametric`, `GpOnly`).
    pub hyper: Option<Hyperparameters>,
}

/// Everything a [`TorqueModel`] needs to predict; its serialised form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TorqueModelData {
    pub variant: Variant,
    pub basis: Basis,
    pub inputs_rad: Vec<[f64; N_Q]>,
    pub torques_nm: Vec<[f64; N_OUT]>,
    pub outputs: [OutputData; N_OUT],
}

// ---------------------------------------------------------------------------------------
// Small dense kernels (column-major slices)
// ---------------------------------------------------------------------------------------

/// Dot product with four accumulators (vectorises; fixed order, so deterministic).
#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 4];
    let mut ca = a.chunks_exact(4);
    let mut cb = b.chunks_exact(4);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for l in 0..4 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        tail += x * y;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// X = L⁻¹ for a lower-triangular L (only its lower triangle is read); X is lower
/// triangular. Column j solves L x = e_j by forward substitution with axpy updates;
/// `inv_diag` is scratch for the reciprocals of the diagonal (a division per entry would
/// dominate the cost).
fn lower_inverse(l: &DMatrix<f64>, x: &mut DMatrix<f64>, inv_diag: &mut [f64]) {
    let n = l.nrows();
    let ls = l.as_slice();
    for (k, r) in inv_diag.iter_mut().enumerate().take(n) {
        *r = 1.0 / ls[k * n + k];
    }
    let xs = x.as_mut_slice();
    xs.fill(0.0);
    for j in 0..n {
        let col = &mut xs[j * n..(j + 1) * n];
        col[j] = 1.0;
        for k in j..n {
            let xk = col[k] * inv_diag[k];
            col[k] = xk;
            let lcol = &ls[k * n + k + 1..(k + 1) * n];
            for (c, lv) in col[k + 1..].iter_mut().zip(lcol) {
                *c -= xk * lv;
            }
        }
    }
}

/// Σ v with four accumulators (vectorises; fixed order).
fn sum(v: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let mut c = v.chunks_exact(4);
    for x in &mut c {
        for l in 0..4 {
            acc[l] += x[l];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + c.remainder().iter().sum::<f64>()
}

fn cholesky_in_place(buf: &mut DMatrix<f64>) -> bool {
    let a = std::mem::replace(buf, DMatrix::zeros(0, 0));
    // `new_unchecked` reads only the lower triangle and keeps the buffer; positive
    // definiteness is checked on the diagonal of the factor.
    *buf = Cholesky::new_unchecked(a).unpack_dirty();
    (0..buf.nrows()).all(|j| {
        let d = buf[(j, j)];
        d.is_finite() && d > 0.0
    })
}

/// Squared scaled distances beyond which the SE correlation is taken as exactly 0:
/// exp(−40) ≈ 4·10⁻¹⁸ is below the rounding of the unit diagonal, and skipping the
/// exponential there avoids libm's slow path near underflow (subnormal results).
const SE_CUTOFF_D2: f64 = 80.0;

/// exp(−d²/2) with the cutoff above.
#[inline]
fn unit_se(d2: f64) -> f64 {
    if d2 < SE_CUTOFF_D2 {
        (-0.5 * d2).exp()
    } else {
        0.0
    }
}

fn log_det_from_factor(l: &DMatrix<f64>) -> f64 {
    2.0 * (0..l.nrows()).map(|j| l[(j, j)].ln()).sum::<f64>()
}

// ---------------------------------------------------------------------------------------
// The log marginal likelihood and its gradient
// ---------------------------------------------------------------------------------------

/// Buffers of one search, reused by every evaluation.
struct Workspace {
    /// Unit SE correlations C_ij, packed like `sqdist`.
    kern: Vec<f64>,
    /// W_ij C_ij, packed likewise.
    wk: Vec<f64>,
    a: DMatrix<f64>,
    x: DMatrix<f64>,
    xt: DMatrix<f64>,
    ainv: DMatrix<f64>,
    b: DMatrix<f64>,
    alpha: DMatrix<f64>,
    h: DMatrix<f64>,
    hg: DMatrix<f64>,
    c: DMatrix<f64>,
    xc: DMatrix<f64>,
    xct: DMatrix<f64>,
    f: DMatrix<f64>,
    ft: DMatrix<f64>,
    s: DMatrix<f64>,
    z: DVector<f64>,
    yz: DVector<f64>,
    sz: DVector<f64>,
    /// [U S | α] (n × (m + k)) and [Uᵀ; αᵀ]: their product is U S Uᵀ + Σ_k α_kα_kᵀ.
    left: DMatrix<f64>,
    right: DMatrix<f64>,
    lr: DMatrix<f64>,
    log_dets: Vec<f64>,
    inv_diag: Vec<f64>,
}

/// The log marginal likelihood Σ_k ln p(r_k | X, θ) of k outputs that share θ, with
/// covariances K_k = σ_f² C(ℓ) + σ_n² I + (ΦG_k)(ΦG_k)ᵀ (R&W eq. 2.30, summed), and its
/// gradient with respect to ln θ (R&W eq. 5.9, W = Σ_k (α_kα_kᵀ − K_k⁻¹)):
///
/// * ∂/∂ln σ_f = ½ tr(W · 2σ_f² C),
/// * ∂/∂ln ℓ_d = ½ tr(W · σ_f² C ∘ D_d / ℓ_d²)  (D_d the squared differences in angle d),
/// * ∂/∂ln σ_n = ½ tr(W · 2σ_n² I).
///
/// Σ_k = G_kG_kᵀ is held fixed (covUNCERT has no hyperparameters). With A = σ_f² C + σ_n² I
/// and U = A⁻¹Φ, the Woodbury identity gives K_k⁻¹ = A⁻¹ − U G_k C_k⁻¹ G_kᵀ Uᵀ with the
/// capacitance C_k = I + G_kᵀ (ΦᵀU) G_k, and ln|K_k| = ln|A| + ln|C_k| (R&W eq. A.9–A.10).
pub struct LmlObjective {
    n: usize,
    k: usize,
    m: usize,
    /// Squared differences per angle, packed lower triangle by columns (i > j).
    sqdist: [Vec<f64>; N_Q],
    /// n × (k + m): the targets, then Φ.
    rhs: DMatrix<f64>,
    g: Vec<DMatrix<f64>>,
    ws: Workspace,
}

impl LmlObjective {
    /// `targets` is n × k (one column per output: the residual after the mean);
    /// `low_rank` is Φ (n × m) and one m × m factor G_k of Σ_k per output, or `None` for
    /// a pure SE-ARD GP.
    pub fn new(
        inputs_rad: &[[f64; N_Q]],
        targets: &DMatrix<f64>,
        low_rank: Option<(&DMatrix<f64>, &[DMatrix<f64>])>,
    ) -> Result<Self, GpError> {
        let n = inputs_rad.len();
        if n == 0 {
            return Err(GpError::Empty);
        }
        let k = targets.ncols();
        if targets.nrows() != n {
            return Err(GpError::LengthMismatch {
                what: "targets (rows)".into(),
                expected: n,
                found: targets.nrows(),
            });
        }
        if k == 0 {
            return Err(GpError::LengthMismatch {
                what: "targets (columns)".into(),
                expected: 1,
                found: 0,
            });
        }
        if inputs_rad.iter().flatten().any(|v| !v.is_finite()) {
            return Err(non_finite("inputs_rad"));
        }
        if targets.iter().any(|v| !v.is_finite()) {
            return Err(non_finite("targets"));
        }
        let (m, g) = match low_rank {
            None => (0, Vec::new()),
            Some((phi, g)) => {
                let m = phi.ncols();
                if phi.nrows() != n {
                    return Err(GpError::LengthMismatch {
                        what: "basis matrix (rows)".into(),
                        expected: n,
                        found: phi.nrows(),
                    });
                }
                if g.len() != k {
                    return Err(GpError::LengthMismatch {
                        what: "covariance factors".into(),
                        expected: k,
                        found: g.len(),
                    });
                }
                if let Some(bad) = g.iter().find(|gk| gk.shape() != (m, m)) {
                    return Err(GpError::LengthMismatch {
                        what: "covariance factor (rows × columns)".into(),
                        expected: m * m,
                        found: bad.nrows() * bad.ncols(),
                    });
                }
                if phi.iter().chain(g.iter().flatten()).any(|v| !v.is_finite()) {
                    return Err(non_finite("basis matrix or covariance factors"));
                }
                (m, g.to_vec())
            }
        };
        let npairs = n * (n - 1) / 2;
        let sqdist: [Vec<f64>; N_Q] = std::array::from_fn(|d| {
            let mut v = Vec::with_capacity(npairs);
            for j in 0..n {
                for i in j + 1..n {
                    let diff = inputs_rad[i][d] - inputs_rad[j][d];
                    v.push(diff * diff);
                }
            }
            v
        });
        let mut rhs = DMatrix::zeros(n, k + m);
        rhs.columns_mut(0, k).copy_from(targets);
        if let Some((phi, _)) = low_rank {
            rhs.columns_mut(k, m).copy_from(phi);
        }
        let ws = Workspace {
            kern: vec![0.0; npairs],
            wk: vec![0.0; npairs],
            a: DMatrix::zeros(n, n),
            x: DMatrix::zeros(n, n),
            xt: DMatrix::zeros(n, n),
            ainv: DMatrix::zeros(n, n),
            b: DMatrix::zeros(n, k + m),
            alpha: DMatrix::zeros(n, k),
            h: DMatrix::zeros(m, m),
            hg: DMatrix::zeros(m, m),
            c: DMatrix::zeros(m, m),
            xc: DMatrix::zeros(m, m),
            xct: DMatrix::zeros(m, m),
            f: DMatrix::zeros(m, m),
            ft: DMatrix::zeros(m, m),
            s: DMatrix::zeros(m, m),
            z: DVector::zeros(m),
            yz: DVector::zeros(m),
            sz: DVector::zeros(m),
            left: DMatrix::zeros(n, m + k),
            right: DMatrix::zeros(m + k, n),
            lr: DMatrix::zeros(n, n),
            log_dets: vec![0.0; k],
            inv_diag: vec![0.0; n.max(m)],
        };
        Ok(LmlObjective {
            n,
            k,
            m,
            sqdist,
            rhs,
            g,
            ws,
        })
    }

    pub fn n_points(&self) -> usize {
        self.n
    }

    pub fn n_outputs(&self) -> usize {
        self.k
    }

    /// The log marginal likelihood and its gradient with respect to
    /// (ln σ_f, ln ℓ_1, …, ln ℓ_5, ln σ_n).
    pub fn value_and_gradient(
        &mut self,
        log_hyper: &[f64; N_HYPER],
    ) -> Result<(f64, [f64; N_HYPER]), GpError> {
        if log_hyper.iter().any(|v| !v.is_finite()) {
            return Err(non_finite("log hyperparameters"));
        }
        let (n, k, m) = (self.n, self.k, self.m);
        let sf2 = (2.0 * log_hyper[0]).exp();
        let sn2 = (2.0 * log_hyper[N_HYPER - 1]).exp();
        let inv_l2: [f64; N_Q] = std::array::from_fn(|d| (-2.0 * log_hyper[1 + d]).exp());
        let ws = &mut self.ws;

        // Unit SE correlations of all pairs.
        {
            let kern = &mut ws.kern;
            for (dst, &s) in kern.iter_mut().zip(&self.sqdist[0]) {
                *dst = inv_l2[0] * s;
            }
            for d in 1..N_Q {
                let w = inv_l2[d];
                for (dst, &s) in kern.iter_mut().zip(&self.sqdist[d]) {
                    *dst += w * s;
                }
            }
            for v in kern.iter_mut() {
                *v = unit_se(*v);
            }
        }
        // A = σ_f² C + σ_n² I (lower triangle).
        {
            let a = ws.a.as_mut_slice();
            let mut p = 0;
            for j in 0..n {
                a[j * n + j] = sf2 + sn2;
                for i in j + 1..n {
                    a[j * n + i] = sf2 * ws.kern[p];
                    p += 1;
                }
            }
        }
        if !cholesky_in_place(&mut ws.a) {
            return Err(GpError::NotPositiveDefinite {
                what: "the SE kernel plus noise".into(),
            });
        }
        let log_det_a = log_det_from_factor(&ws.a);
        // A⁻¹ = L⁻ᵀ L⁻¹ = Xᵀ X (a dense product: matrixmultiply beats a triangular one).
        lower_inverse(&ws.a, &mut ws.x, &mut ws.inv_diag);
        ws.x.transpose_to(&mut ws.xt);
        ws.ainv.gemm(1.0, &ws.xt, &ws.x, 0.0);
        // B = A⁻¹ [r_1 … r_k Φ].
        ws.b.gemm(1.0, &ws.ainv, &self.rhs, 0.0);
        ws.alpha.copy_from(&ws.b.columns(0, k));

        ws.log_dets.fill(log_det_a);
        if m > 0 {
            let u = ws.b.columns(k, m);
            let phi = self.rhs.columns(k, m);
            ws.h.gemm_tr(1.0, &phi, &u, 0.0);
            ws.s.fill(0.0);
            for t in 0..k {
                let g = &self.g[t];
                ws.hg.gemm(1.0, &ws.h, g, 0.0);
                ws.c.gemm_tr(1.0, g, &ws.hg, 0.0);
                for i in 0..m {
                    ws.c[(i, i)] += 1.0;
                }
                if !cholesky_in_place(&mut ws.c) {
                    return Err(GpError::NotPositiveDefinite {
                        what: format!("the capacitance matrix of output {t}"),
                    });
                }
                ws.log_dets[t] += log_det_from_factor(&ws.c);
                // C⁻¹ = X_cᵀX_c with X_c = L_c⁻¹, so G C⁻¹ Gᵀ = F Fᵀ with F = G X_cᵀ.
                lower_inverse(&ws.c, &mut ws.xc, &mut ws.inv_diag);
                ws.xc.transpose_to(&mut ws.xct);
                ws.f.gemm(1.0, g, &ws.xct, 0.0);
                ws.f.transpose_to(&mut ws.ft);
                ws.s.gemm(1.0, &ws.f, &ws.ft, 1.0);
                // α = A⁻¹r − U F Fᵀ (Uᵀ r).
                ws.z.gemv_tr(1.0, &u, &self.rhs.column(t), 0.0);
                ws.yz.gemv_tr(1.0, &ws.f, &ws.z, 0.0);
                ws.sz.gemv(1.0, &ws.f, &ws.yz, 0.0);
                ws.alpha.column_mut(t).gemv(-1.0, &u, &ws.sz, 1.0);
            }
            ws.left.columns_mut(0, m).gemm(1.0, &u, &ws.s, 0.0);
            u.transpose_to(&mut ws.right.rows_mut(0, m));
        }
        ws.left.columns_mut(m, k).copy_from(&ws.alpha);
        ws.alpha.transpose_to(&mut ws.right.rows_mut(m, k));
        // U S Uᵀ + Σ_k α_kα_kᵀ, so that W = lr − k A⁻¹.
        ws.lr.gemm(1.0, &ws.left, &ws.right, 0.0);

        let mut lml = 0.0;
        for t in 0..k {
            let quad = dot(ws.alpha.column(t).as_slice(), self.rhs.column(t).as_slice());
            lml += -0.5 * quad - 0.5 * ws.log_dets[t] - 0.5 * n as f64 * LN_2PI;
        }
        if !lml.is_finite() {
            return Err(non_finite("log marginal likelihood"));
        }

        // Traces of W ∂K/∂θ (module-level doc of this type).
        let kf = k as f64;
        let ainv = ws.ainv.as_slice();
        let lr = ws.lr.as_slice();
        let mut trace_w = 0.0;
        for i in 0..n {
            trace_w += lr[i * n + i] - kf * ainv[i * n + i];
        }
        {
            let mut p = 0;
            for j in 0..n {
                let len = n - j - 1;
                let col = j * n + j + 1..(j + 1) * n;
                for ((dst, (l, a)), e) in ws.wk[p..p + len]
                    .iter_mut()
                    .zip(lr[col.clone()].iter().zip(&ainv[col]))
                    .zip(&ws.kern[p..p + len])
                {
                    *dst = (l - kf * a) * e;
                }
                p += len;
            }
        }
        let s0 = sum(&ws.wk);
        let mut grad = [0.0; N_HYPER];
        grad[0] = sf2 * (trace_w + 2.0 * s0);
        for d in 0..N_Q {
            grad[1 + d] = sf2 * inv_l2[d] * dot(&ws.wk, &self.sqdist[d]);
        }
        grad[N_HYPER - 1] = sn2 * trace_w;
        Ok((lml, grad))
    }
}

// ---------------------------------------------------------------------------------------
// Bounded L-BFGS search
// ---------------------------------------------------------------------------------------

/// Box bounds in log space, imposed through θ̃ = c + h tanh(u / h).
#[derive(Debug, Clone, Copy)]
struct Bounds {
    lo: [f64; N_HYPER],
    hi: [f64; N_HYPER],
}

impl Bounds {
    fn centre_half(self, i: usize) -> (f64, f64) {
        (
            0.5 * (self.lo[i] + self.hi[i]),
            0.5 * (self.hi[i] - self.lo[i]),
        )
    }
    fn theta_of(self, i: usize, u: f64) -> (f64, f64) {
        let (c, h) = self.centre_half(i);
        let t = (u / h).tanh();
        (c + h * t, 1.0 - t * t)
    }
    fn u_of(self, i: usize, theta: f64) -> f64 {
        let (c, h) = self.centre_half(i);
        h * ((theta - c) / h).clamp(-0.999, 0.999).atanh()
    }
    fn clamp(self, i: usize, theta: f64) -> f64 {
        theta.clamp(self.lo[i], self.hi[i])
    }
}

struct Best {
    u: Vec<f64>,
    cost: f64,
}

struct Search<'a> {
    obj: &'a mut LmlObjective,
    bounds: Bounds,
    free: Vec<usize>,
    theta_base: [f64; N_HYPER],
    /// Cost = −LML · scale (per datum, so that gradients are O(1)).
    scale: f64,
    budget: usize,
    evaluations: usize,
    cache: Option<(Vec<f64>, f64, Vec<f64>)>,
    best: Option<Best>,
    first_error: Option<GpError>,
}

impl Search<'_> {
    fn theta(&self, u: &[f64]) -> ([f64; N_HYPER], Vec<f64>) {
        let mut theta = self.theta_base;
        let mut slope = vec![0.0; self.free.len()];
        for (j, &i) in self.free.iter().enumerate() {
            let (t, s) = self.bounds.theta_of(i, u[j]);
            theta[i] = t;
            slope[j] = s;
        }
        (theta, slope)
    }

    fn eval(&mut self, u: &[f64]) -> Result<(f64, Vec<f64>), argmin::core::Error> {
        if let Some((cu, cost, grad)) = &self.cache {
            if cu.as_slice() == u {
                return Ok((*cost, grad.clone()));
            }
        }
        if self.evaluations >= self.budget {
            return Err(argmin::core::Error::msg(
                "likelihood evaluation budget exhausted",
            ));
        }
        self.evaluations += 1;
        let (theta, slope) = self.theta(u);
        match self.obj.value_and_gradient(&theta) {
            Ok((lml, g)) => {
                let cost = -lml * self.scale;
                let grad: Vec<f64> = self
                    .free
                    .iter()
                    .zip(&slope)
                    .map(|(&i, s)| -g[i] * self.scale * s)
                    .collect();
                if !cost.is_finite() || grad.iter().any(|v| !v.is_finite()) {
                    return Err(argmin::core::Error::msg("non-finite likelihood"));
                }
                if self.best.as_ref().is_none_or(|b| cost < b.cost) {
                    self.best = Some(Best {
                        u: u.to_vec(),
                        cost,
                    });
                }
                self.cache = Some((u.to_vec(), cost, grad.clone()));
                Ok((cost, grad))
            }
            Err(e) => {
                let msg = e.to_string();
                self.first_error.get_or_insert(e);
                Err(argmin::core::Error::msg(msg))
            }
        }
    }
}

struct SearchProblem<'s, 'a> {
    search: &'s RefCell<Search<'a>>,
}

impl CostFunction for SearchProblem<'_, '_> {
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, u: &Vec<f64>) -> Result<f64, argmin::core::Error> {
        self.search.borrow_mut().eval(u).map(|(c, _)| c)
    }
}

impl Gradient for SearchProblem<'_, '_> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;
    fn gradient(&self, u: &Vec<f64>) -> Result<Vec<f64>, argmin::core::Error> {
        self.search.borrow_mut().eval(u).map(|(_, g)| g)
    }
}

/// Maximise the LML over the `free` components of θ̃ from `theta0` with L-BFGS (More–
/// Thuente line search), at most `budget` evaluations. The search stops on convergence, on
/// the budget, or when a line search fails; the best point evaluated is returned with the
/// number of evaluations used.
fn maximise(
    obj: &mut LmlObjective,
    theta0: [f64; N_HYPER],
    free: [bool; N_HYPER],
    bounds: Bounds,
    budget: usize,
    bound_first_step: bool,
) -> Result<([f64; N_HYPER], usize), GpError> {
    let free: Vec<usize> = (0..N_HYPER).filter(|&i| free[i]).collect();
    if free.is_empty() || budget == 0 {
        return Ok((theta0, 0));
    }
    let u0: Vec<f64> = free.iter().map(|&i| bounds.u_of(i, theta0[i])).collect();
    let per_datum = 1.0 / (obj.n_points() * obj.n_outputs()) as f64;
    let search = RefCell::new(Search {
        obj,
        bounds,
        free,
        theta_base: theta0,
        scale: per_datum,
        budget,
        evaluations: 0,
        cache: None,
        best: None,
        first_error: None,
    });
    // The first L-BFGS step is −∇ (unit initial inverse Hessian, unit trial step), so its
    // length is the gradient's. With `bound_first_step` the cost is scaled so that this
    // step changes no log hyperparameter by more than 1, as GPML's `minimize` bounds its
    // first step (1 / (1 + |∇|²) times −∇); later steps are set by the curvature pairs,
    // which do not depend on the scale. Without it, a steep start (near noise-free data)
    // can jump to the box edge where the SE part has collapsed into noise, and a GP-only
    // model then predicts zero. Only GP-only fits use it: a semiparametric fit also starts
    // from the GP-only optimum and keeps the better start, and with the bound its
    // searches reach higher likelihoods on Table 5.2's data that generalise worse
    // (default-arm deltoids 34 → 45 % held out) and hold fewer reaches (issue 4's default
    // arm: 65 % success instead of ≥ 90 %).
    if bound_first_step {
        let mut s = search.borrow_mut();
        if let Ok((_, g0)) = s.eval(&u0) {
            let steepest = g0.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if steepest > 1.0 {
                let rescale = 1.0 / steepest;
                s.scale *= rescale;
                if let Some((_, cost, grad)) = s.cache.as_mut() {
                    *cost *= rescale;
                    grad.iter_mut().for_each(|v| *v *= rescale);
                }
                if let Some(best) = s.best.as_mut() {
                    best.cost *= rescale;
                }
            }
        }
    }
    let solver = LBFGS::new(MoreThuenteLineSearch::new(), 10)
        .with_tolerance_grad(1e-7)
        .and_then(|s| s.with_tolerance_cost(1e-11))
        .map_err(|e| GpError::Optimiser(e.to_string()))?;
    let problem = SearchProblem { search: &search };
    // An Err here is the budget running out or a failed line search: both end the search
    // and the best point so far is kept, as GPML's `minimize` does.
    let _ = Executor::new(problem, solver)
        .configure(|state| state.param(u0).max_iters(budget as u64))
        .timer(false)
        .run();
    let search = search.into_inner();
    match &search.best {
        Some(best) => Ok((search.theta(&best.u).0, search.evaluations)),
        None => Err(search
            .first_error
            .clone()
            .unwrap_or_else(|| GpError::Optimiser("no likelihood evaluation succeeded".into()))),
    }
}

// ---------------------------------------------------------------------------------------
// The model
// ---------------------------------------------------------------------------------------

/// The SE part shared by the outputs that have the same length scales.
#[derive(Debug, Clone)]
struct SeGroup {
    inv_length: [f64; N_Q],
    /// x_i ⊙ (1/ℓ).
    scaled_inputs: Vec<[f64; N_Q]>,
    /// σ_f,k² α_ik for the outputs of the group, 0 for the others.
    weights: Vec<[f64; N_OUT]>,
}

#[derive(Debug, Clone)]
struct GpCache {
    group: usize,
    signal_var: f64,
    noise_var: f64,
    chol: Cholesky<f64, Dyn>,
    /// Σ Φᵀ (m × n) for the cross-covariance φ*ᵀΣΦᵀ.
    sigma_phi_t: DMatrix<f64>,
}

#[derive(Debug, Clone)]
struct OutputCache {
    /// φᵀγ is the parametric share of the mean: γ = μ + ΣΦᵀα (semiparametric), μ.
    gamma: [f64; MAX_BASIS],
    /// Cholesky factor of Σ (for φᵀΣφ), if parametric.
    cov_chol: Option<DMatrix<f64>>,
    /// s² of the BLR.
    blr_noise_var: f64,
    gp: Option<GpCache>,
    log_ml: Option<f64>,
}

/// The identified torque model of p(q) or one R_j(q) (module doc). Serialises as
/// [`TorqueModelData`]; deserialising validates and rebuilds it.
#[derive(Debug, Clone, Deserialize)]
#[serde(try_from = "TorqueModelData")]
pub struct TorqueModel {
    data: TorqueModelData,
    m: usize,
    outputs: Vec<OutputCache>,
    groups: Vec<SeGroup>,
}

impl Serialize for TorqueModel {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.data.serialize(serializer)
    }
}

impl PartialEq for TorqueModel {
    fn eq(&self, other: &Self) -> bool {
        self.data == other.data
    }
}

impl TryFrom<TorqueModelData> for TorqueModel {
    type Error = GpError;
    fn try_from(data: TorqueModelData) -> Result<Self, GpError> {
        TorqueModel::from_data(data)
    }
}

fn validate_training(inputs: &[[f64; N_Q]], torques: &[[f64; N_OUT]]) -> Result<(), GpError> {
    if inputs.is_empty() {
        return Err(GpError::Empty);
    }
    if torques.len() != inputs.len() {
        return Err(GpError::LengthMismatch {
            what: "torques_nm".into(),
            expected: inputs.len(),
            found: torques.len(),
        });
    }
    if let Some(i) = inputs.iter().position(|q| q.iter().any(|v| !v.is_finite())) {
        return Err(non_finite(format!("inputs_rad[{i}]")));
    }
    if let Some(i) = torques
        .iter()
        .position(|t| t.iter().any(|v| !v.is_finite()))
    {
        return Err(non_finite(format!("torques_nm[{i}]")));
    }
    Ok(())
}

fn se(qs: &[f64; N_Q], x: &[f64; N_Q]) -> f64 {
    let mut d2 = 0.0;
    for d in 0..N_Q {
        let t = qs[d] - x[d];
        d2 += t * t;
    }
    unit_se(d2)
}

fn scale_input(q: &[f64; N_Q], inv_length: &[f64; N_Q]) -> [f64; N_Q] {
    std::array::from_fn(|d| q[d] * inv_length[d])
}

/// Validated Σ of a stored posterior, symmetrised, and its Cholesky factor.
fn stored_cov(
    p: &StoredPosterior,
    m: usize,
    k: usize,
) -> Result<(DMatrix<f64>, DMatrix<f64>), GpError> {
    let what = format!("outputs[{k}].parametric");
    if p.mean.len() != m {
        return Err(GpError::LengthMismatch {
            what: format!("{what}.mean"),
            expected: m,
            found: p.mean.len(),
        });
    }
    if p.cov.len() != m {
        return Err(GpError::LengthMismatch {
            what: format!("{what}.cov"),
            expected: m,
            found: p.cov.len(),
        });
    }
    for (i, row) in p.cov.iter().enumerate() {
        if row.len() != m {
            return Err(GpError::LengthMismatch {
                what: format!("{what}.cov[{i}]"),
                expected: m,
                found: row.len(),
            });
        }
    }
    if p.mean
        .iter()
        .chain(p.cov.iter().flatten())
        .any(|v| !v.is_finite())
    {
        return Err(non_finite(format!("{what} (mean or cov)")));
    }
    if !(p.noise_var_nm2.is_finite() && p.noise_var_nm2 > 0.0) {
        return Err(GpError::Corrupt(format!(
            "{what}.noise_var_nm2 = {} is not finite and > 0",
            p.noise_var_nm2
        )));
    }
    let mut cov = DMatrix::from_fn(m, m, |i, j| p.cov[i][j]);
    for i in 0..m {
        for j in 0..i {
            let (a, b) = (cov[(i, j)], cov[(j, i)]);
            let scale = (cov[(i, i)] * cov[(j, j)]).abs().sqrt();
            if (a - b).abs() > 1e-10 * scale {
                return Err(GpError::Corrupt(format!(
                    "{what}.cov is not symmetric at ({i}, {j})"
                )));
            }
            cov[(i, j)] = b;
        }
    }
    let l = Cholesky::new(cov.clone())
        .ok_or_else(|| GpError::NotPositiveDefinite {
            what: format!("{what}.cov"),
        })?
        .l();
    Ok((cov, l))
}

impl TorqueModel {
    /// Fit one model on n training configurations and their 4 torques: the BLR per output,
    /// then (unless `ParametricOnly`) the GP hyperparameters, then [`TorqueModel::from_data`].
    pub fn fit(
        inputs_rad: &[[f64; N_Q]],
        torques_nm: &[[f64; N_OUT]],
        opts: &FitOptions,
    ) -> Result<TorqueModel, GpError> {
        Self::fit_with_info(inputs_rad, torques_nm, opts).map(|(m, _)| m)
    }

    /// [`TorqueModel::fit`] that also returns the search diagnostics.
    pub fn fit_with_info(
        inputs_rad: &[[f64; N_Q]],
        torques_nm: &[[f64; N_OUT]],
        opts: &FitOptions,
    ) -> Result<(TorqueModel, FitInfo), GpError> {
        validate_training(inputs_rad, torques_nm)?;
        let n = inputs_rad.len();
        let variant = opts.variant;
        let basis = opts.basis;
        let phi = basis.design_matrix(inputs_rad);

        let mut posts: Vec<BlrPosterior> = Vec::new();
        if variant.uses_basis() {
            for k in 0..N_OUT {
                let y = DVector::from_iterator(n, torques_nm.iter().map(|t| t[k]));
                let prior = opts.priors.as_ref().map(|p| &p[k]);
                let post = blr::fit(&phi, &y, prior, &opts.blr)
                    .map_err(|source| GpError::Blr { output: k, source })?;
                posts.push(post);
            }
        }

        let mut info = FitInfo::default();
        let mut hyper: Option<[Hyperparameters; N_OUT]> = None;
        if variant.uses_gp() {
            // Residuals after the parametric mean and their scales c_k.
            let resid = DMatrix::from_fn(n, N_OUT, |i, k| {
                let mean = posts.get(k).map_or(0.0, |p| {
                    (0..p.len()).map(|j| phi[(i, j)] * p.mean[j]).sum::<f64>()
                });
                torques_nm[i][k] - mean
            });
            let rms: [f64; N_OUT] =
                std::array::from_fn(|k| (resid.column(k).norm_squared() / n as f64).sqrt());
            let rms_max = rms.iter().copied().fold(0.0, f64::max);
            let scales: [f64; N_OUT] = std::array::from_fn(|k| {
                let c = rms[k].max(REL_SCALE_FLOOR * rms_max);
                if c > 0.0 { c } else { 1.0 }
            });
            info.output_scales_nm = scales;
            hyper = Some(match opts.hyper {
                HyperFit::Fixed(h) => {
                    for (k, hk) in h.iter().enumerate() {
                        hk.validate(&format!("hyper[{k}]"))?;
                    }
                    h
                }
                HyperFit::Optimise | HyperFit::WarmStart(_) => {
                    let warm = match opts.hyper {
                        HyperFit::WarmStart(h) => {
                            for (k, hk) in h.iter().enumerate() {
                                hk.validate(&format!("warm_start[{k}]"))?;
                            }
                            Some(h)
                        }
                        _ => None,
                    };
                    let groups: Vec<Vec<usize>> = match opts.sharing {
                        HyperSharing::Shared => vec![(0..N_OUT).collect()],
                        HyperSharing::PerOutput => (0..N_OUT).map(|k| vec![k]).collect(),
                    };
                    let (bounds, free, init) = search_space(inputs_rad);
                    let mut out = [Hyperparameters::from_log(&init); N_OUT];
                    for group in &groups {
                        let targets = DMatrix::from_fn(n, group.len(), |i, t| {
                            resid[(i, group[t])] / scales[group[t]]
                        });
                        let factors: Vec<DMatrix<f64>> = group
                            .iter()
                            .filter_map(|&k| posts.get(k).map(|p| &p.cov_factor / scales[k]))
                            .collect();
                        let low_rank = variant.uses_basis().then_some((&phi, factors.as_slice()));
                        let mut obj = LmlObjective::new(inputs_rad, &targets, low_rank)?;
                        let theta0 = match &warm {
                            Some(h) => warm_theta(h, group, &scales, &bounds, &free, init),
                            None => init,
                        };
                        let (theta, evals) = maximise(
                            &mut obj,
                            theta0,
                            free,
                            bounds,
                            opts.max_evaluations,
                            variant == Variant::GpOnly,
                        )?;
                        info.evaluations.push(evals);
                        for &k in group {
                            let mut t = theta;
                            t[0] += scales[k].ln();
                            t[N_HYPER - 1] += scales[k].ln();
                            out[k] = Hyperparameters::from_log(&t);
                        }
                    }
                    out
                }
            });
        }

        let outputs: [OutputData; N_OUT] = std::array::from_fn(|k| OutputData {
            parametric: posts.get(k).map(StoredPosterior::from_blr),
            hyper: hyper.map(|h| h[k]),
        });
        let data = TorqueModelData {
            variant,
            basis,
            inputs_rad: inputs_rad.to_vec(),
            torques_nm: torques_nm.to_vec(),
            outputs,
        };
        Ok((TorqueModel::from_data(data)?, info))
    }

    /// Validate stored content and precompute what prediction needs: per output the
    /// Cholesky factor of K = σ_f² C + σ_n² I + ΦΣΦᵀ, α = K⁻¹(y − Φμ), γ = μ + ΣΦᵀα and the
    /// SE weights σ_f² α. Errors (never panics) on wrong lengths, non-finite values,
    /// inconsistent variants or covariances that are not positive definite.
    pub fn from_data(data: TorqueModelData) -> Result<TorqueModel, GpError> {
        validate_training(&data.inputs_rad, &data.torques_nm)?;
        let n = data.inputs_rad.len();
        let variant = data.variant;
        let m = if variant.uses_basis() {
            data.basis.len()
        } else {
            0
        };
        let phi = data.basis.design_matrix(&data.inputs_rad);

        let mut outputs = Vec::with_capacity(N_OUT);
        let mut group_keys: Vec<[u64; N_Q]> = Vec::new();
        let mut groups: Vec<SeGroup> = Vec::new();
        for (k, od) in data.outputs.iter().enumerate() {
            match (variant.uses_basis(), od.parametric.is_some()) {
                (true, false) => {
                    return Err(GpError::Corrupt(format!(
                        "outputs[{k}].parametric is missing for variant {variant:?}"
                    )));
                }
                (false, true) => {
                    return Err(GpError::Corrupt(format!(
                        "outputs[{k}].parametric must be absent for variant {variant:?}"
                    )));
                }
                _ => {}
            }
            match (variant.uses_gp(), od.hyper.is_some()) {
                (true, false) => {
                    return Err(GpError::Corrupt(format!(
                        "outputs[{k}].hyper is missing for variant {variant:?}"
                    )));
                }
                (false, true) => {
                    return Err(GpError::Corrupt(format!(
                        "outputs[{k}].hyper must be absent for variant {variant:?}"
                    )));
                }
                _ => {}
            }

            let mut gamma = [0.0; MAX_BASIS];
            let mut cov = None;
            let mut cov_chol = None;
            let mut blr_noise_var = 0.0;
            if let Some(p) = &od.parametric {
                let (c, l) = stored_cov(p, m, k)?;
                gamma[..m].copy_from_slice(&p.mean);
                cov = Some(c);
                cov_chol = Some(l);
                blr_noise_var = p.noise_var_nm2;
            }
            let mut gp = None;
            let mut log_ml = None;
            if let Some(h) = &od.hyper {
                h.validate(&format!("outputs[{k}].hyper"))?;
                let inv_length: [f64; N_Q] = std::array::from_fn(|d| 1.0 / h.length_scales_rad[d]);
                let key: [u64; N_Q] = std::array::from_fn(|d| h.length_scales_rad[d].to_bits());
                let group = match group_keys.iter().position(|g| *g == key) {
                    Some(g) => g,
                    None => {
                        group_keys.push(key);
                        groups.push(SeGroup {
                            inv_length,
                            scaled_inputs: data
                                .inputs_rad
                                .iter()
                                .map(|q| scale_input(q, &inv_length))
                                .collect(),
                            weights: vec![[0.0; N_OUT]; n],
                        });
                        groups.len() - 1
                    }
                };
                let sf2 = h.signal_std_nm * h.signal_std_nm;
                let sn2 = h.noise_std_nm * h.noise_std_nm;
                let xs = &groups[group].scaled_inputs;
                let mut kmat = DMatrix::from_fn(n, n, |i, j| {
                    if i == j {
                        sf2 + sn2
                    } else {
                        sf2 * se(&xs[i], &xs[j])
                    }
                });
                let mut resid = DVector::from_iterator(n, data.torques_nm.iter().map(|t| t[k]));
                let phi_m = phi.columns(0, m);
                let mut sigma_phi_t = DMatrix::zeros(m, n);
                if let Some(c) = &cov {
                    sigma_phi_t = c * phi_m.transpose();
                    let low = phi_m * &sigma_phi_t;
                    for j in 0..n {
                        for i in 0..n {
                            // Mirror so that K is exactly symmetric.
                            let v = if i >= j { low[(i, j)] } else { low[(j, i)] };
                            kmat[(i, j)] += v;
                        }
                    }
                    resid -= phi_m * DVector::from_column_slice(&gamma[..m]);
                }
                let chol = Cholesky::new(kmat).ok_or_else(|| GpError::NotPositiveDefinite {
                    what: format!("output {k} (K = SE + noise + ΦΣΦᵀ)"),
                })?;
                let alpha = chol.solve(&resid);
                if alpha.iter().any(|v| !v.is_finite()) {
                    return Err(non_finite(format!("output {k}: K⁻¹ r")));
                }
                let l = chol.l_dirty();
                let log_det: f64 = 2.0 * (0..n).map(|i| l[(i, i)].ln()).sum::<f64>();
                log_ml = Some(-0.5 * resid.dot(&alpha) - 0.5 * log_det - 0.5 * n as f64 * LN_2PI);
                if m > 0 {
                    let corr = &sigma_phi_t * &alpha;
                    for j in 0..m {
                        gamma[j] += corr[j];
                    }
                }
                for (w, a) in groups[group].weights.iter_mut().zip(alpha.iter()) {
                    w[k] = sf2 * a;
                }
                gp = Some(GpCache {
                    group,
                    signal_var: sf2,
                    noise_var: sn2,
                    chol,
                    sigma_phi_t,
                });
            }
            outputs.push(OutputCache {
                gamma,
                cov_chol,
                blr_noise_var,
                gp,
                log_ml,
            });
        }
        Ok(TorqueModel {
            data,
            m,
            outputs,
            groups,
        })
    }

    /// The stored content (what serialises).
    pub fn data(&self) -> &TorqueModelData {
        &self.data
    }

    pub fn into_data(self) -> TorqueModelData {
        self.data
    }

    pub fn variant(&self) -> Variant {
        self.data.variant
    }

    pub fn basis(&self) -> Basis {
        self.data.basis
    }

    pub fn n_train(&self) -> usize {
        self.data.inputs_rad.len()
    }

    /// The GP hyperparameters of each output (`None` for `ParametricOnly`): the warm start
    /// of a later re-identification.
    pub fn hyperparameters(&self) -> Option<[Hyperparameters; N_OUT]> {
        let h: Vec<Hyperparameters> = self.data.outputs.iter().filter_map(|o| o.hyper).collect();
        h.try_into().ok()
    }

    /// The BLR posteriors N(μ_k, Σ_k) as priors for a later fit (`None` for `GpOnly`).
    pub fn posterior_priors(&self) -> Option<[GaussianPrior; N_OUT]> {
        let m = self.m;
        let priors: Vec<GaussianPrior> = self
            .data
            .outputs
            .iter()
            .filter_map(|o| o.parametric.as_ref())
            .map(|p| GaussianPrior {
                mean: DVector::from_column_slice(&p.mean),
                cov: DMatrix::from_fn(m, m, |i, j| p.cov[i][j]),
            })
            .collect();
        priors.try_into().ok()
    }

    /// ln p(y_k | X, θ_k) of each output at the stored hyperparameters, in physical units
    /// (`None` for `ParametricOnly`).
    pub fn log_marginal_likelihood(&self) -> Option<[f64; N_OUT]> {
        let v: Vec<f64> = self.outputs.iter().filter_map(|o| o.log_ml).collect();
        v.try_into().ok()
    }

    /// Posterior mean of the 4 torques (N·m) at q: kernel evaluations and dot products only.
    pub fn predict_mean(&self, q_rad: &[f64; N_Q]) -> [f64; N_OUT] {
        let mut mean = [0.0; N_OUT];
        if self.m > 0 {
            let phi = self.data.basis.eval(q_rad);
            for (k, o) in self.outputs.iter().enumerate() {
                mean[k] = dot(&phi[..self.m], &o.gamma[..self.m]);
            }
        }
        for g in &self.groups {
            let qs = scale_input(q_rad, &g.inv_length);
            for (x, w) in g.scaled_inputs.iter().zip(&g.weights) {
                let e = se(&qs, x);
                for k in 0..N_OUT {
                    mean[k] += e * w[k];
                }
            }
        }
        mean
    }

    /// Posterior mean (N·m) and variance of the latent torque (N²·m², measurement noise
    /// excluded) at q (R&W eq. 2.25–2.26 with the basis terms of §2.7).
    pub fn predict_latent(&self, q_rad: &[f64; N_Q]) -> ([f64; N_OUT], [f64; N_OUT]) {
        let mean = self.predict_mean(q_rad);
        let phi = self.data.basis.eval(q_rad);
        let m = self.m;
        let n = self.n_train();
        let mut var = [0.0; N_OUT];
        let mut kstar = vec![0.0; n];
        for (k, o) in self.outputs.iter().enumerate() {
            let mut prior_var = 0.0;
            if let Some(l) = &o.cov_chol {
                // φᵀΣφ = ‖Lᵀφ‖².
                for j in 0..m {
                    let t: f64 = (j..m).map(|i| l[(i, j)] * phi[i]).sum();
                    prior_var += t * t;
                }
            }
            let mut explained = 0.0;
            if let Some(gp) = &o.gp {
                prior_var += gp.signal_var;
                let g = &self.groups[gp.group];
                let qs = scale_input(q_rad, &g.inv_length);
                for (i, x) in g.scaled_inputs.iter().enumerate() {
                    let mut c = gp.signal_var * se(&qs, x);
                    for j in 0..m {
                        c += phi[j] * gp.sigma_phi_t[(j, i)];
                    }
                    kstar[i] = c;
                }
                // v = L⁻¹k*; k*ᵀK⁻¹k* = ‖v‖².
                let l = gp.chol.l_dirty();
                for i in 0..n {
                    let mut s = kstar[i];
                    for j in 0..i {
                        s -= l[(i, j)] * kstar[j];
                    }
                    kstar[i] = s / l[(i, i)];
                    explained += kstar[i] * kstar[i];
                }
            }
            var[k] = (prior_var - explained).max(0.0);
        }
        (mean, var)
    }

    /// Posterior mean (N·m) and predictive variance of a new measurement (N²·m²): the latent
    /// variance plus σ_n² (GP variants) or s² (`ParametricOnly`, i.e. φᵀΣφ + s²).
    pub fn predict(&self, q_rad: &[f64; N_Q]) -> ([f64; N_OUT], [f64; N_OUT]) {
        let (mean, mut var) = self.predict_latent(q_rad);
        for (v, o) in var.iter_mut().zip(&self.outputs) {
            *v += match &o.gp {
                Some(gp) => gp.noise_var,
                None => o.blr_noise_var,
            };
        }
        (mean, var)
    }
}

/// Bounds, free components and default initial value of θ̃ in standardised units
/// (module doc).
fn search_space(inputs: &[[f64; N_Q]]) -> (Bounds, [bool; N_HYPER], [f64; N_HYPER]) {
    let mut lo = [0.0; N_HYPER];
    let mut hi = [0.0; N_HYPER];
    let mut free = [true; N_HYPER];
    let mut init = [0.0; N_HYPER];
    lo[0] = SIGNAL_BOUNDS[0].ln();
    hi[0] = SIGNAL_BOUNDS[1].ln();
    init[0] = 0.0;
    lo[N_HYPER - 1] = NOISE_BOUNDS[0].ln();
    hi[N_HYPER - 1] = NOISE_BOUNDS[1].ln();
    init[N_HYPER - 1] = 0.1f64.ln();
    for d in 0..N_Q {
        let (mn, mx) = inputs
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), q| {
                (a.min(q[d]), b.max(q[d]))
            });
        let range = mx - mn;
        if range > MIN_RANGE_RAD {
            lo[1 + d] = (LENGTH_BOUNDS_REL[0] * range).ln();
            hi[1 + d] = (LENGTH_BOUNDS_REL[1] * range).ln();
            init[1 + d] = (0.5 * range).ln();
        } else {
            free[1 + d] = false;
            lo[1 + d] = FIXED_LENGTH_RAD.ln();
            hi[1 + d] = FIXED_LENGTH_RAD.ln();
            init[1 + d] = FIXED_LENGTH_RAD.ln();
        }
    }
    (Bounds { lo, hi }, free, init)
}

/// A warm start in the standardised units of the new data: geometric means over the
/// group of σ_f,k / c_k, ℓ and σ_n,k / c_k, clamped into the bounds.
fn warm_theta(
    h: &[Hyperparameters; N_OUT],
    group: &[usize],
    scales: &[f64; N_OUT],
    bounds: &Bounds,
    free: &[bool; N_HYPER],
    init: [f64; N_HYPER],
) -> [f64; N_HYPER] {
    let mut theta = [0.0; N_HYPER];
    for &k in group {
        let mut t = h[k].to_log();
        t[0] -= scales[k].ln();
        t[N_HYPER - 1] -= scales[k].ln();
        for i in 0..N_HYPER {
            theta[i] += t[i] / group.len() as f64;
        }
    }
    for i in 0..N_HYPER {
        theta[i] = if free[i] {
            bounds.clamp(i, theta[i])
        } else if (1..=N_Q).contains(&i) {
            theta[i]
        } else {
            init[i]
        };
    }
    theta
}
