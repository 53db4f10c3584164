//! Integration tests of the identification regression models (`ident::{basis, blr, gp}`).

use fesarm::ident::basis::{Basis, N_Q};
use fesarm::ident::blr::{self, BlrError, BlrOptions, GaussianPrior};
use fesarm::ident::gp::{
    FitOptions, GpError, HyperFit, HyperSharing, Hyperparameters, LmlObjective, N_HYPER, N_OUT,
    TorqueModel, TorqueModelData, Variant,
};
use nalgebra::{DMatrix, DVector};

// ---------------------------------------------------------------------------------------
// Synthetic data
// ---------------------------------------------------------------------------------------

/// Radical inverse of i in base b (Halton sequence): a deterministic space-filling design.
fn halton(mut i: usize, b: usize) -> f64 {
    let (mut f, mut r) = (1.0, 0.0);
    while i > 0 {
        f /= b as f64;
        r += f * (i % b) as f64;
        i /= b;
    }
    r
}

/// Angle ranges (rad) of plane, elevation, axial rotation, elbow flexion, pronation.
const RANGES: [[f64; 2]; N_Q] = [
    [-0.3, 1.2],
    [0.3, 1.6],
    [-0.6, 0.6],
    [0.2, 1.9],
    [-0.3, 0.9],
];

fn design(start: usize, count: usize) -> Vec<[f64; N_Q]> {
    const BASES: [usize; N_Q] = [2, 3, 5, 7, 11];
    (start..start + count)
        .map(|i| {
            std::array::from_fn(|d| {
                RANGES[d][0] + (RANGES[d][1] - RANGES[d][0]) * halton(i, BASES[d])
            })
        })
        .collect()
}

fn bump(q: &[f64; N_Q], centre: [f64; N_Q], width: f64) -> f64 {
    let d2: f64 = (0..N_Q).map(|d| ((q[d] - centre[d]) / width).powi(2)).sum();
    (-0.5 * d2).exp()
}

/// Joint torques (N·m) of a rigid two-link arm in the YZY shoulder angles: gravity from the
/// potential V = −a cos θ − b (cos θ cos ε − sin θ sin ε cos ψ), linear stiffness, and
/// what no basis function represents: the cos ψ couplings, exponential stiffening near the
/// ends of the range and a Gaussian "moment-arm" bump.
fn torque_field(q: &[f64; N_Q]) -> [f64; N_OUT] {
    let (pl, el, ax, eb) = (q[0], q[1], q[2], q[3]);
    let (a, b) = (7.4, 2.9);
    let (se, ce) = el.sin_cos();
    let (sb, cb) = eb.sin_cos();
    let (sa, ca) = ax.sin_cos();
    let bump = bump(q, [0.5, 1.0, 0.1, 1.0, 0.3], 0.6);
    [
        -0.6 * (pl - 0.4) + 0.3 * se * pl.sin() + 0.6 * bump,
        -a * se - b * (se * cb + ce * sb * ca) - 0.9 * (el - 0.8) - 0.2 * (5.0 * (el - 1.6)).exp()
            + 0.8 * bump,
        b * se * sb * sa - 0.5 * ax + 0.6 * bump,
        -b * (ce * sb + se * cb * ca) - 0.7 * (eb - 1.0) + 0.3 * (-4.0 * (eb - 0.2)).exp()
            - 0.5 * bump,
    ]
}

fn targets(xs: &[[f64; N_Q]]) -> Vec<[f64; N_OUT]> {
    xs.iter().map(torque_field).collect()
}

fn train_set() -> (Vec<[f64; N_Q]>, Vec<[f64; N_OUT]>) {
    let x = design(1, 64);
    let y = targets(&x);
    (x, y)
}

fn opts(variant: Variant) -> FitOptions {
    FitOptions {
        variant,
        ..FitOptions::default()
    }
}

fn rel_close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * a.abs().max(b.abs()).max(1e-300)
}

// ---------------------------------------------------------------------------------------
// (1) Gradient of the log marginal likelihood
// ---------------------------------------------------------------------------------------

fn check_gradient(obj: &mut LmlObjective, theta: [f64; N_HYPER]) {
    let (_, grad) = obj.value_and_gradient(&theta).expect("evaluates");
    let gmax = grad.iter().fold(0.0f64, |a, g| a.max(g.abs()));
    let h = 1e-5;
    for i in 0..N_HYPER {
        let mut tp = theta;
        let mut tm = theta;
        tp[i] += h;
        tm[i] -= h;
        let fp = obj.value_and_gradient(&tp).expect("evaluates").0;
        let fm = obj.value_and_gradient(&tm).expect("evaluates").0;
        let fd = (fp - fm) / (2.0 * h);
        let denom = grad[i].abs().max(1e-3 * gmax).max(1e-8);
        let rel = (fd - grad[i]).abs() / denom;
        assert!(
            rel < 1e-5,
            "θ = {theta:?}, component {i}: analytic {} vs finite difference {fd} (rel {rel:e})",
            grad[i]
        );
    }
}

const THETAS: [[f64; N_HYPER]; 3] = [
    [0.0, -0.7, -0.5, -1.0, -0.4, 0.0, -2.3],
    [0.5, 0.3, -1.2, 0.2, -0.9, 1.0, -1.0],
    [-1.0, -1.5, 0.5, -0.3, 0.0, -0.6, -3.5],
];

#[test]
fn lml_gradient_matches_finite_differences_gp_only() {
    let (x, y) = train_set();
    let t = DMatrix::from_fn(x.len(), 1, |i, _| y[i][1]);
    let mut obj = LmlObjective::new(&x, &t, None).expect("objective");
    for theta in THETAS {
        check_gradient(&mut obj, theta);
    }
}

#[test]
fn lml_gradient_matches_finite_differences_semiparametric_four_outputs() {
    let (x, y) = train_set();
    let n = x.len();
    let phi = Basis::ArmGravity.design_matrix(&x);
    let mut factors = Vec::new();
    let mut resid = DMatrix::zeros(n, N_OUT);
    for k in 0..N_OUT {
        let yk = DVector::from_iterator(n, y.iter().map(|t| t[k]));
        let post = blr::fit(&phi, &yk, None, &BlrOptions::default()).expect("blr");
        let r = &yk - &phi * &post.mean;
        let c = (r.norm_squared() / n as f64).sqrt();
        resid.set_column(k, &(r / c));
        factors.push(&post.cov_factor / c);
    }
    let mut obj = LmlObjective::new(&x, &resid, Some((&phi, &factors))).expect("objective");
    for theta in THETAS {
        check_gradient(&mut obj, theta);
    }
}

#[test]
fn objective_agrees_with_the_direct_model_likelihood() {
    // The Woodbury-based objective and the model's full-Cholesky likelihood are the same
    // number for one output.
    let (x, y) = train_set();
    let n = x.len();
    let hyper = Hyperparameters {
        signal_std_nm: 0.7,
        length_scales_rad: [0.6, 0.5, 0.4, 0.9, 1.1],
        noise_std_nm: 0.05,
    };
    let model = TorqueModel::fit(
        &x,
        &y,
        &FitOptions {
            hyper: HyperFit::Fixed([hyper; N_OUT]),
            ..FitOptions::default()
        },
    )
    .expect("fit");
    let lml = model.log_marginal_likelihood().expect("GP variant");
    let phi = Basis::ArmGravity.design_matrix(&x);
    for k in 0..N_OUT {
        let yk = DVector::from_iterator(n, y.iter().map(|t| t[k]));
        let post = blr::fit(&phi, &yk, None, &BlrOptions::default()).expect("blr");
        let r = DMatrix::from_column_slice(n, 1, (&yk - &phi * &post.mean).as_slice());
        let mut obj =
            LmlObjective::new(&x, &r, Some((&phi, std::slice::from_ref(&post.cov_factor))))
                .expect("objective");
        let (v, _) = obj.value_and_gradient(&hyper.to_log()).expect("evaluates");
        assert!(rel_close(v, lml[k], 1e-9), "output {k}: {v} vs {}", lml[k]);
    }
}

// ---------------------------------------------------------------------------------------
// (2) Noise-free interpolation
// ---------------------------------------------------------------------------------------

#[test]
fn tiny_noise_reproduces_training_data() {
    let (x, y) = train_set();
    let rms: f64 = (y.iter().flatten().map(|v| v * v).sum::<f64>() / (4.0 * 64.0)).sqrt();
    let hyper = Hyperparameters {
        signal_std_nm: 1.0,
        length_scales_rad: [0.5; N_Q],
        noise_std_nm: 1e-6,
    };
    for variant in [Variant::Semiparametric, Variant::GpOnly] {
        let model = TorqueModel::fit(
            &x,
            &y,
            &FitOptions {
                variant,
                hyper: HyperFit::Fixed([hyper; N_OUT]),
                ..FitOptions::default()
            },
        )
        .expect("fit");
        for (q, t) in x.iter().zip(&y) {
            let (mean, var) = model.predict_latent(q);
            for k in 0..N_OUT {
                assert!(
                    (mean[k] - t[k]).abs() < 1e-6 * rms,
                    "{variant:?} output {k}: {} vs {}",
                    mean[k],
                    t[k]
                );
                assert!(
                    var[k] < 1e-9 * rms * rms,
                    "{variant:?}: latent variance {}",
                    var[k]
                );
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// (3) BLR closed form
// ---------------------------------------------------------------------------------------

#[test]
fn blr_one_basis_function_matches_closed_form() {
    let phi_v = [0.5, -1.0, 2.0, 1.5, 0.25];
    let y_v = [1.1, -1.9, 4.2, 2.9, 0.4];
    let phi = DMatrix::from_column_slice(5, 1, &phi_v);
    let y = DVector::from_column_slice(&y_v);
    let sxx: f64 = phi_v.iter().map(|p| p * p).sum();
    let sxy: f64 = phi_v.iter().zip(&y_v).map(|(p, y)| p * y).sum();

    // Known prior and noise: Σ = 1/(1/σ₀² + Σφ²/s²), μ = Σ(Σφy/s² + μ₀/σ₀²).
    let (mu0, var0, s2) = (0.7, 0.3, 0.04);
    let prior = GaussianPrior {
        mean: DVector::from_element(1, mu0),
        cov: DMatrix::from_element(1, 1, var0),
    };
    let opts = BlrOptions {
        known_noise_var: Some(s2),
        ..BlrOptions::default()
    };
    let post = blr::fit(&phi, &y, Some(&prior), &opts).expect("fit");
    let cov = 1.0 / (1.0 / var0 + sxx / s2);
    let mean = cov * (sxy / s2 + mu0 / var0);
    assert!(
        rel_close(post.cov[(0, 0)], cov, 1e-14),
        "{} vs {cov}",
        post.cov[(0, 0)]
    );
    assert!(
        rel_close(post.mean[0], mean, 1e-14),
        "{} vs {mean}",
        post.mean[0]
    );
    assert_eq!(post.noise_var, s2);
    // Predictive variance φ²Σ + s².
    let (pm, pv) = post.predict(&[2.0]).expect("one entry");
    assert!(post.predict(&[]).is_err());
    assert!(rel_close(pm, 2.0 * mean, 1e-14));
    assert!(rel_close(pv, 4.0 * cov + s2, 1e-14));

    // Flat prior, estimated noise: β = Σφy/Σφ², s² = RSS/n, Σ = s²/Σφ².
    let post = blr::fit(&phi, &y, None, &BlrOptions::default()).expect("fit");
    let beta = sxy / sxx;
    let rss: f64 = phi_v
        .iter()
        .zip(&y_v)
        .map(|(p, y)| (y - beta * p).powi(2))
        .sum();
    let s2 = rss / 5.0;
    assert!(rel_close(post.mean[0], beta, 1e-14));
    assert!(rel_close(post.noise_var, s2, 1e-13));
    assert!(rel_close(post.cov[(0, 0)], s2 / sxx, 1e-13));
    // Unbiased variant divides by n − m.
    let post = blr::fit(
        &phi,
        &y,
        None,
        &BlrOptions {
            dof_corrected: true,
            ..BlrOptions::default()
        },
    )
    .expect("fit");
    assert!(rel_close(post.noise_var, rss / 4.0, 1e-13));
}

#[test]
fn blr_prior_posterior_matches_precision_form() {
    // eq. 5.12–5.13 computed naively with explicit inverses (fine for a 3 × 3 test).
    let x = design(1, 20);
    let phi = DMatrix::from_fn(20, 3, |i, j| match j {
        0 => 1.0,
        1 => x[i][1],
        _ => x[i][1].sin(),
    });
    let y = DVector::from_fn(20, |i, _| {
        0.3 + 2.0 * x[i][1] - 1.5 * x[i][1].sin() + 0.01 * halton(i + 3, 13)
    });
    let prior = GaussianPrior {
        mean: DVector::from_column_slice(&[0.1, 1.0, -1.0]),
        cov: DMatrix::from_row_slice(3, 3, &[1.0, 0.2, 0.0, 0.2, 2.0, 0.3, 0.0, 0.3, 1.5]),
    };
    let post = blr::fit(&phi, &y, Some(&prior), &BlrOptions::default()).expect("fit");
    let s2 = post.noise_var;
    let p0 = prior.cov.clone().try_inverse().expect("invertible");
    let cov = (&p0 + phi.transpose() * &phi / s2)
        .try_inverse()
        .expect("invertible");
    let mean = &cov * (phi.transpose() * &y / s2 + &p0 * &prior.mean);
    for i in 0..3 {
        assert!(rel_close(post.mean[i], mean[i], 1e-9));
        for j in 0..3 {
            assert!((post.cov[(i, j)] - cov[(i, j)]).abs() < 1e-9 * cov[(i, i)].abs());
        }
    }
    // The least-squares noise estimate is the thesis's mean squared residual.
    let ls = post.least_squares.as_ref().expect("well posed");
    assert!(rel_close(s2, (&y - &phi * ls).norm_squared() / 20.0, 1e-12));
}

// ---------------------------------------------------------------------------------------
// (4) Hand-computed two-point GP
// ---------------------------------------------------------------------------------------

fn inv2(a: [[f64; 2]; 2]) -> [[f64; 2]; 2] {
    let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
    [
        [a[1][1] / det, -a[0][1] / det],
        [-a[1][0] / det, a[0][0] / det],
    ]
}

fn quad2(u: [f64; 2], a: [[f64; 2]; 2], v: [f64; 2]) -> f64 {
    (0..2)
        .map(|i| (0..2).map(|j| u[i] * a[i][j] * v[j]).sum::<f64>())
        .sum()
}

#[test]
fn two_point_gp_matches_hand_computation() {
    let x = vec![[0.0, 0.5, 0.0, 1.0, 0.0], [0.4, 0.9, -0.2, 1.3, 0.1]];
    let y = vec![[1.0, -2.0, 0.5, 0.0], [3.0, -1.0, 0.25, 2.0]];
    let q = [0.1, 0.6, 0.1, 1.2, 0.0];
    let (sf, l, sn) = (1.5f64, [0.5, 0.7, 0.9, 1.1, 1.3], 0.2f64);
    let hyper = Hyperparameters {
        signal_std_nm: sf,
        length_scales_rad: l,
        noise_std_nm: sn,
    };
    let corr = |a: &[f64; N_Q], b: &[f64; N_Q]| {
        (-0.5
            * (0..N_Q)
                .map(|d| ((a[d] - b[d]) / l[d]).powi(2))
                .sum::<f64>())
        .exp()
    };
    let (sf2, sn2) = (sf * sf, sn * sn);
    let e12 = corr(&x[0], &x[1]);
    let es = [corr(&q, &x[0]), corr(&q, &x[1])];

    // Zero-mean GP: mean = k*ᵀK⁻¹y, var = σ_f² − k*ᵀK⁻¹k* (+ σ_n²).
    let kinv = inv2([[sf2 + sn2, sf2 * e12], [sf2 * e12, sf2 + sn2]]);
    let ks = [sf2 * es[0], sf2 * es[1]];
    let model = TorqueModel::fit(
        &x,
        &y,
        &FitOptions {
            variant: Variant::GpOnly,
            hyper: HyperFit::Fixed([hyper; N_OUT]),
            ..FitOptions::default()
        },
    )
    .expect("fit");
    let (mean, var) = model.predict(&q);
    let var_expected = sf2 - quad2(ks, kinv, ks) + sn2;
    for k in 0..N_OUT {
        let mean_expected = quad2(ks, kinv, [y[0][k], y[1][k]]);
        assert!(
            rel_close(mean[k], mean_expected, 1e-12),
            "{} vs {mean_expected}",
            mean[k]
        );
        assert!(
            rel_close(var[k], var_expected, 1e-12),
            "{} vs {var_expected}",
            var[k]
        );
    }

    // Semiparametric with the offset basis and a known BLR noise variance: β = ȳ,
    // Σ = s²/2, K = σ_f²C + σ_n²I + Σ·11ᵀ, mean = ȳ + k*ᵀK⁻¹(y − ȳ) with
    // k* = σ_f²e* + Σ, var = σ_f² + Σ − k*ᵀK⁻¹k* (+ σ_n²).
    let s2 = 0.09;
    let model = TorqueModel::fit(
        &x,
        &y,
        &FitOptions {
            variant: Variant::Semiparametric,
            basis: Basis::Offset,
            hyper: HyperFit::Fixed([hyper; N_OUT]),
            blr: BlrOptions {
                known_noise_var: Some(s2),
                ..BlrOptions::default()
            },
            ..FitOptions::default()
        },
    )
    .expect("fit");
    let sig = s2 / 2.0;
    let kinv = inv2([
        [sf2 + sn2 + sig, sf2 * e12 + sig],
        [sf2 * e12 + sig, sf2 + sn2 + sig],
    ]);
    let ks = [sf2 * es[0] + sig, sf2 * es[1] + sig];
    let (mean, var) = model.predict(&q);
    let var_expected = sf2 + sig - quad2(ks, kinv, ks) + sn2;
    for k in 0..N_OUT {
        let ybar = 0.5 * (y[0][k] + y[1][k]);
        let mean_expected = ybar + quad2(ks, kinv, [y[0][k] - ybar, y[1][k] - ybar]);
        assert!(
            rel_close(mean[k], mean_expected, 1e-12),
            "{} vs {mean_expected}",
            mean[k]
        );
        assert!(
            rel_close(var[k], var_expected, 1e-12),
            "{} vs {var_expected}",
            var[k]
        );
    }
}

// ---------------------------------------------------------------------------------------
// (5) Serialisation, (6) determinism
// ---------------------------------------------------------------------------------------

fn assert_same_predictions(a: &TorqueModel, b: &TorqueModel) {
    for q in design(200, 25) {
        let (ma, va) = a.predict(&q);
        let (mb, vb) = b.predict(&q);
        let fa = a.predict_mean(&q);
        let fb = b.predict_mean(&q);
        for k in 0..N_OUT {
            assert_eq!(ma[k].to_bits(), mb[k].to_bits(), "mean {k} at {q:?}");
            assert_eq!(va[k].to_bits(), vb[k].to_bits(), "variance {k} at {q:?}");
            assert_eq!(fa[k].to_bits(), fb[k].to_bits(), "fast mean {k} at {q:?}");
            assert_eq!(fa[k].to_bits(), ma[k].to_bits(), "fast vs full mean {k}");
        }
    }
}

#[test]
fn json_round_trip_predicts_identically() {
    let (x, y) = train_set();
    for variant in [
        Variant::Semiparametric,
        Variant::ParametricOnly,
        Variant::GpOnly,
    ] {
        let model = TorqueModel::fit(&x, &y, &opts(variant)).expect("fit");
        let json = serde_json::to_string(&model).expect("serialises");
        let back: TorqueModel = serde_json::from_str(&json).expect("deserialises");
        assert_eq!(back, model);
        assert_same_predictions(&model, &back);
        assert_eq!(
            back.log_marginal_likelihood(),
            model.log_marginal_likelihood()
        );
        // The stored form names the basis and the variant.
        assert!(json.contains("\"basis\":\"arm_gravity\""));
    }
}

#[test]
fn fitting_is_deterministic() {
    let (x, y) = train_set();
    for sharing in [HyperSharing::Shared, HyperSharing::PerOutput] {
        let o = FitOptions {
            sharing,
            ..FitOptions::default()
        };
        let a = TorqueModel::fit(&x, &y, &o).expect("fit");
        let b = TorqueModel::fit(&x, &y, &o).expect("fit");
        assert_eq!(
            serde_json::to_string(&a).expect("serialises"),
            serde_json::to_string(&b).expect("serialises")
        );
        assert_same_predictions(&a, &b);
    }
}

// ---------------------------------------------------------------------------------------
// (7) Accuracy on a synthetic torque field
// ---------------------------------------------------------------------------------------

/// Held-out RMS error / RMS of the held-out (noise-free) targets, averaged over the 4
/// outputs.
fn held_out_error(model: &TorqueModel) -> f64 {
    let xt = design(300, 27);
    let yt = targets(&xt);
    let mut total = 0.0;
    for k in 0..N_OUT {
        let (mut se, mut ss) = (0.0, 0.0);
        for (q, t) in xt.iter().zip(&yt) {
            se += (model.predict_mean(q)[k] - t[k]).powi(2);
            ss += t[k] * t[k];
        }
        total += (se / ss).sqrt();
    }
    total / N_OUT as f64
}

/// Deterministic N(0, 1) samples (64-bit LCG, Box–Muller).
struct Normal(u64);

impl Normal {
    fn uniform(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn sample(&mut self) -> f64 {
        let (u1, u2) = (self.uniform(), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

fn compare_variants(n_train: usize, noise_nm: f64) -> [f64; 3] {
    let x = design(1, n_train);
    let mut rng = Normal(7);
    let y: Vec<[f64; N_OUT]> = targets(&x)
        .iter()
        .map(|t| std::array::from_fn(|k| t[k] + noise_nm * rng.sample()))
        .collect();
    let err = |v| held_out_error(&TorqueModel::fit(&x, &y, &opts(v)).expect("fit"));
    let e = [
        err(Variant::Semiparametric),
        err(Variant::ParametricOnly),
        err(Variant::GpOnly),
    ];
    eprintln!(
        "{n_train} points, noise {noise_nm} N·m: held-out relative RMS semiparametric {:.4}, \
         parametric {:.4}, GP only {:.4}",
        e[0], e[1], e[2]
    );
    e
}

#[test]
fn semiparametric_beats_both_ablations_on_held_out_points() {
    // The thesis's protocol: 64 training points with force-sensor-like noise (0.03 N·m),
    // 27 held-out points.
    let [es, ep, eg] = compare_variants(64, 0.03);
    assert!(es < 0.10, "semiparametric error {es}");
    assert!(es <= ep, "semiparametric {es} worse than parametric {ep}");
    assert!(es <= eg, "semiparametric {es} worse than GP only {eg}");
    // Fewer points: the parametric structure matters more.
    let [es, ep, eg] = compare_variants(32, 0.0);
    assert!(es < 0.10, "semiparametric error {es}");
    assert!(
        es <= ep && es <= eg,
        "semiparametric {es}, parametric {ep}, GP only {eg}"
    );
}

#[test]
fn per_output_hyperparameters_fit_too() {
    let (x, y) = train_set();
    let (model, info) = TorqueModel::fit_with_info(
        &x,
        &y,
        &FitOptions {
            sharing: HyperSharing::PerOutput,
            ..FitOptions::default()
        },
    )
    .expect("fit");
    assert_eq!(info.evaluations.len(), N_OUT);
    let h = model.hyperparameters().expect("GP");
    assert!(h[0].length_scales_rad != h[1].length_scales_rad);
    let e = held_out_error(&model);
    assert!(e < 0.10, "per-output error {e}");
}

#[test]
fn evaluation_budget_and_warm_start() {
    let (x, y) = train_set();
    let (first, info) = TorqueModel::fit_with_info(&x, &y, &FitOptions::default()).expect("fit");
    assert_eq!(info.evaluations.len(), 1);
    assert!(
        info.evaluations[0] >= 2 && info.evaluations[0] <= 100,
        "{:?}",
        info.evaluations
    );
    let (_, info) = TorqueModel::fit_with_info(
        &x,
        &y,
        &FitOptions {
            max_evaluations: 5,
            ..FitOptions::default()
        },
    )
    .expect("fit");
    assert!(info.evaluations[0] <= 5, "{:?}", info.evaluations);

    // Re-identification on a second session: previous hyperparameters and posterior as
    // warm start and prior; the optimum is already close, so the search is short and the
    // hyperparameters move little.
    let x2 = design(120, 32);
    let y2 = targets(&x2);
    let h0 = first.hyperparameters().expect("GP");
    let (second, info) = TorqueModel::fit_with_info(
        &x2,
        &y2,
        &FitOptions {
            hyper: HyperFit::WarmStart(h0),
            priors: first.posterior_priors(),
            ..FitOptions::default()
        },
    )
    .expect("fit");
    assert!(info.evaluations[0] <= 100);
    let h1 = second.hyperparameters().expect("GP");
    for d in 0..N_Q {
        let r = h1[0].length_scales_rad[d] / h0[0].length_scales_rad[d];
        assert!(r > 0.05 && r < 20.0, "length scale {d} moved by {r}");
    }
    assert!(held_out_error(&second) < 0.10);
    // Fixed hyperparameters are kept exactly.
    let fixed = TorqueModel::fit(
        &x2,
        &y2,
        &FitOptions {
            hyper: HyperFit::Fixed(h0),
            ..FitOptions::default()
        },
    )
    .expect("fit");
    assert_eq!(fixed.hyperparameters(), Some(h0));
}

// ---------------------------------------------------------------------------------------
// (8) Bad input
// ---------------------------------------------------------------------------------------

#[test]
fn mismatched_lengths_and_non_finite_data_are_errors() {
    let (x, y) = train_set();
    let o = FitOptions::default();
    assert!(matches!(
        TorqueModel::fit(&x, &y[..63], &o),
        Err(GpError::LengthMismatch { .. })
    ));
    assert!(matches!(
        TorqueModel::fit(&[], &[], &o),
        Err(GpError::Empty)
    ));
    let mut xn = x.clone();
    xn[7][2] = f64::NAN;
    assert!(matches!(
        TorqueModel::fit(&xn, &y, &o),
        Err(GpError::NonFinite { .. })
    ));
    let mut yn = y.clone();
    yn[3][1] = f64::INFINITY;
    let err = TorqueModel::fit(&x, &yn, &o).expect_err("non-finite torque");
    assert!(err.to_string().contains("torques_nm[3]"), "{err}");

    // Fewer points than basis functions without a prior.
    let err = TorqueModel::fit(&x[..8], &y[..8], &o).expect_err("underdetermined");
    assert!(
        matches!(
            err,
            GpError::Blr {
                source: BlrError::Underdetermined { .. },
                ..
            }
        ),
        "{err}"
    );
    // ... but fine with a proper prior and a known noise variance.
    let prior = GaussianPrior {
        mean: DVector::zeros(Basis::ArmGravity.len()),
        cov: DMatrix::identity(Basis::ArmGravity.len(), Basis::ArmGravity.len()),
    };
    let with_prior = FitOptions {
        priors: Some(std::array::from_fn(|_| prior.clone())),
        blr: BlrOptions {
            known_noise_var: Some(0.01),
            ..BlrOptions::default()
        },
        ..FitOptions::default()
    };
    assert!(TorqueModel::fit(&x[..8], &y[..8], &with_prior).is_ok());
    // Identical configurations: the basis cannot be separated.
    let xs = vec![x[0]; 20];
    let ys = vec![y[0]; 20];
    let err = TorqueModel::fit(&xs, &ys, &o).expect_err("ill-conditioned");
    assert!(
        matches!(
            err,
            GpError::Blr {
                source: BlrError::IllConditioned { .. },
                ..
            }
        ),
        "{err}"
    );
    // Invalid fixed hyperparameters.
    let bad = Hyperparameters {
        signal_std_nm: -1.0,
        length_scales_rad: [1.0; N_Q],
        noise_std_nm: 0.1,
    };
    assert!(matches!(
        TorqueModel::fit(
            &x,
            &y,
            &FitOptions {
                hyper: HyperFit::Fixed([bad; N_OUT]),
                ..FitOptions::default()
            }
        ),
        Err(GpError::Hyperparameter { .. })
    ));
    // BLR-level checks.
    let phi = DMatrix::from_element(3, 1, 1.0);
    assert!(matches!(
        blr::fit(&phi, &DVector::zeros(4), None, &BlrOptions::default()),
        Err(BlrError::LengthMismatch { .. })
    ));
    assert!(matches!(
        blr::fit(
            &phi,
            &DVector::from_column_slice(&[1.0, f64::NAN, 0.0]),
            None,
            &BlrOptions::default()
        ),
        Err(BlrError::NonFinite { .. })
    ));
    let not_pd = GaussianPrior {
        mean: DVector::zeros(1),
        cov: DMatrix::from_element(1, 1, -1.0),
    };
    assert!(matches!(
        blr::fit(
            &phi,
            &DVector::zeros(3),
            Some(&not_pd),
            &BlrOptions::default()
        ),
        Err(BlrError::Prior(_))
    ));
}

#[test]
fn corrupt_stored_models_are_errors() {
    let (x, y) = train_set();
    let model = TorqueModel::fit(&x, &y, &FitOptions::default()).expect("fit");
    let good: TorqueModelData = model.data().clone();
    let json = |d: &TorqueModelData| serde_json::to_string(d).expect("serialises");
    let load = |s: &str| serde_json::from_str::<TorqueModel>(s);
    assert!(load(&json(&good)).is_ok());

    let mut d = good.clone();
    d.torques_nm.pop();
    assert!(load(&json(&d)).is_err());
    assert!(matches!(
        TorqueModel::from_data(d),
        Err(GpError::LengthMismatch { .. })
    ));

    let mut d = good.clone();
    if let Some(p) = d.outputs[1].parametric.as_mut() {
        p.mean.pop();
    }
    assert!(matches!(
        TorqueModel::from_data(d),
        Err(GpError::LengthMismatch { .. })
    ));

    let mut d = good.clone();
    if let Some(p) = d.outputs[2].parametric.as_mut() {
        p.cov[3][3] = -5.0;
    }
    assert!(matches!(
        TorqueModel::from_data(d),
        Err(GpError::NotPositiveDefinite { .. })
    ));

    let mut d = good.clone();
    if let Some(p) = d.outputs[2].parametric.as_mut() {
        p.cov[0][1] += 1.0;
    }
    assert!(matches!(
        TorqueModel::from_data(d),
        Err(GpError::Corrupt(_))
    ));

    let mut d = good.clone();
    if let Some(h) = d.outputs[0].hyper.as_mut() {
        h.noise_std_nm = 0.0;
    }
    assert!(load(&json(&d)).is_err());

    let mut d = good.clone();
    d.outputs[3].hyper = None;
    assert!(matches!(
        TorqueModel::from_data(d),
        Err(GpError::Corrupt(_))
    ));

    let mut d = good.clone();
    d.variant = Variant::GpOnly;
    assert!(matches!(
        TorqueModel::from_data(d),
        Err(GpError::Corrupt(_))
    ));

    // Non-finite values cannot be written as JSON numbers; a null or a string is rejected.
    let s = json(&good).replacen("\"noise_std_nm\":", "\"noise_std_nm\":null,\"x\":", 1);
    assert!(load(&s).is_err());
    // Truncated and unknown-field documents.
    let s = json(&good);
    assert!(load(&s[..s.len() / 2]).is_err());
    assert!(load(&s.replacen("{", "{\"extra\":1,", 1)).is_err());
    // An unknown basis name.
    assert!(load(&s.replace("arm_gravity", "quadratic")).is_err());
}
