//! The simulator against DAS3's own reference outputs (`../shared/reference/das3`).

use crate::common::*;
#[allow(unused_imports)]
use fesarm::sim::Plant;
use fesarm::sim::{Loads, Stepper};

#[test]
fn equilibrium_fk_lengths_and_moment_arms_match_fixtures() {
    let Some(dir) = das3_dir() else { return };
    let plant = das3_plant(&dir);
    let x = das3_equilibrium(&dir);
    let q = &x[..plant.ndof()];
    let vis = plant.visualization(q);
    let text = std::fs::read_to_string(dir.join("fixtures/equilibrium_visualization.csv")).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 13);
    assert_eq!(vis.len(), 13);
    let mut worst: f64 = 0.0;
    for (r, row) in rows.iter().enumerate() {
        for c in 0..12 {
            worst = worst.max((row[c] - vis[r][c]).abs());
        }
    }
    println!("visualization max |diff| = {worst:.2e}");
    assert!(worst <= 1e-4 + 1e-12, "visualization differs by {worst}");

    let lengths = plant.musculotendon_lengths(q);
    let (_, rows) = csv_rows(&dir.join("fixtures/equilibrium_musculotendon_lengths.csv"));
    let mut worst: f64 = 0.0;
    for r in &rows {
        let i: usize = r[0].parse().unwrap();
        assert_eq!(plant.model().muscles[i].name, r[1]);
        worst = worst.max((lengths[i] - r[2].parse::<f64>().unwrap()).abs());
    }
    println!("lengths max |diff| = {worst:.2e}");
    assert!(worst <= 1e-4 + 1e-12);

    let insp = plant.inspect(&x).unwrap();
    let (_, rows) = csv_rows(&dir.join("fixtures/equilibrium_momentarms.csv"));
    assert_eq!(rows.len(), 542);
    let mut worst: f64 = 0.0;
    for r in &rows {
        let arm = insp.moment_arms_m[&r[2]][&r[3]];
        worst = worst.max((arm - r[4].parse::<f64>().unwrap()).abs());
    }
    println!("moment arms max |diff| = {worst:.2e}");
    assert!(worst <= 1e-4 + 1e-12);
}

#[test]
fn shipped_equilibrium_residual_is_tiny() {
    let Some(dir) = das3_dir() else { return };
    let plant = das3_plant(&dir);
    let x = das3_equilibrium(&dir);
    let r = plant.full_residual_inf(&x);
    println!("‖f(x_eq, 0, 0)‖∞ = {r:.3e}");
    assert!(r < 1e-9, "residual {r}");
}

#[test]
fn equilibrium_finder_from_neutral_guess_lands_on_shipped_equilibrium() {
    let Some(dir) = das3_dir() else { return };
    let plant = das3_plant(&dir);
    let shipped = das3_equilibrium(&dir);
    let guess = das3_neutral_guess(&dir);
    let eq = plant
        .passive_equilibrium(Some(&guess))
        .expect("equilibrium");
    let mut worst: f64 = 0.0;
    for i in 0..plant.ndof() {
        worst = worst.max((eq.x[i] - shipped[i]).abs().to_degrees());
    }
    println!(
        "equilibrium: {} iterations, residual {:.2e}, max angle diff {worst:.4}°",
        eq.iterations, eq.residual_inf
    );
    assert!(eq.residual_inf < 1e-9);
    assert!(worst < 0.05, "lands {worst}° from the shipped equilibrium");
}

#[test]
fn jacobians_match_central_differences_at_random_states() {
    let Some(dir) = das3_dir() else { return };
    let plant = das3_plant(&dir);
    let eq = das3_equilibrium(&dir);
    let (n, m) = (plant.ndof(), plant.nmus());
    let ns = plant.nstates();
    let mut rng = TestRng(7);
    let mut jac = fesarm::sim::Jacobians::new(&plant);
    let mut worst: f64 = 0.0;
    for trial in 0..20 {
        let mut x = eq.clone();
        let mut xdot = vec![0.0; ns];
        for i in 0..n {
            x[i] += rng.uniform(-0.03, 0.03);
            x[n + i] = rng.uniform(-1.0, 1.0);
            xdot[i] = rng.uniform(-1.0, 1.0);
            xdot[n + i] = rng.uniform(-5.0, 5.0);
        }
        for j in 0..m {
            x[2 * n + j] *= rng.uniform(0.98, 1.02);
            x[2 * n + m + j] = rng.uniform(0.0, 1.0);
            xdot[2 * n + j] = rng.uniform(-2.0, 2.0);
            xdot[2 * n + m + j] = rng.uniform(-5.0, 5.0);
        }
        let u: Vec<f64> = (0..m).map(|_| rng.uniform(0.0, 1.0)).collect();
        let loads = Loads {
            moments_nm: [0.3, -0.2, 0.1, 0.5, -0.4],
            arm_support: [0.1, 5.0],
            hand_force_n: [1.0, -2.0, 3.0],
        };
        plant.linearize(&x, &xdot, &u, &loads, &mut jac);
        let f0 = plant.residual(&x, &xdot, &u, &loads);
        assert!((&f0 - &jac.f).amax() < 1e-9 * f0.amax().max(1.0));
        let (dfdx, dfdxd, dfdu) = jac.to_dense();
        // Central differences at three step sizes, keeping the best agreement: the model is
        // only C¹ at a slack tendon or a joint limit, where a large step straddles a jump
        // in curvature, and a small step loses digits to the round-off of |f| ~ 1e3.
        let check = |analytic: &nalgebra::DMatrix<f64>, which: u8, worst: &mut f64| {
            for c in 0..analytic.ncols() {
                let scale = match which {
                    0 => x[c].abs().max(1.0),
                    1 => xdot[c].abs().max(1.0),
                    _ => 1.0,
                };
                let fd_at = |h: f64| {
                    let eval = |delta: f64| {
                        let (mut xx, mut xd, mut uu) = (x.clone(), xdot.clone(), u.clone());
                        match which {
                            0 => xx[c] += delta * scale,
                            1 => xd[c] += delta * scale,
                            _ => uu[c] += delta,
                        }
                        plant.residual(&xx, &xd, &uu, &loads)
                    };
                    (eval(h) - eval(-h)) / (2.0 * h * scale)
                };
                let fds = [fd_at(1e-5), fd_at(1e-6), fd_at(1e-7)];
                for r in 0..analytic.nrows() {
                    let a = analytic[(r, c)];
                    let err = fds
                        .iter()
                        .map(|fd| (a - fd[r]).abs() / (a.abs().max(fd[r].abs()).max(1.0)))
                        .fold(f64::INFINITY, f64::min);
                    *worst = worst.max(err);
                    assert!(
                        err < 1e-5,
                        "trial {trial} d f[{r}] / d {which}[{c}]: analytic {a}, FD {}",
                        fds[0][r]
                    );
                }
            }
        };
        check(&dfdx, 0, &mut worst);
        check(&dfdxd, 1, &mut worst);
        check(&dfdu, 2, &mut worst);
    }
    println!("worst relative Jacobian error {worst:.2e}");
}

/// DAS3's `das3test('simulate')` protocol (`DAS3-PHYSICS.md` §9): from the equilibrium,
/// u = t/0.5 on every element; step results at t = k·h are linearly interpolated (with
/// extrapolation at the end) onto the reference times. Returns per-DoF RMS (deg) and the
/// overall RMS.
fn rosenbrock_vs_reference(h: f64, reference: &str) -> Option<(Vec<f64>, f64)> {
    let dir = das3_dir()?;
    let plant = das3_plant(&dir);
    let x0 = das3_equilibrium(&dir);
    let n = plant.ndof();
    let m = plant.nmus();
    let mut stepper = Stepper::new(&plant, x0, h).unwrap();
    let steps = (0.5 / h).round() as usize;
    let mut times = vec![0.0];
    let mut qs = vec![stepper.x[..n].to_vec()];
    let mut t = 0.0;
    for _ in 0..steps {
        let u = vec![t / 0.5; m];
        stepper.step(&plant, &u, &Loads::default()).unwrap();
        t += h;
        times.push(t);
        qs.push(stepper.x[..n].to_vec());
    }
    let (header, rows) = csv_numeric(&dir.join(reference));
    assert_eq!(header[1], "q_SC_y");
    let mut sq = vec![0.0; n];
    for row in &rows {
        let tr = row[0];
        let k = ((tr / h).floor() as usize).min(times.len() - 2);
        let w = (tr - times[k]) / (times[k + 1] - times[k]);
        for i in 0..n {
            let q = qs[k][i] + w * (qs[k + 1][i] - qs[k][i]);
            sq[i] += (q - row[1 + i]).to_degrees().powi(2);
        }
    }
    let per: Vec<f64> = sq.iter().map(|s| (s / rows.len() as f64).sqrt()).collect();
    let overall = (sq.iter().sum::<f64>() / (rows.len() * n) as f64).sqrt();
    Some((per, overall))
}

#[test]
fn ode15s_test_at_3ms_against_shipped_trajectory() {
    let Some((per, overall)) = rosenbrock_vs_reference(0.003, "data/ode15s_trajectory.csv") else {
        return;
    };
    println!("h = 3 ms vs shipped ode15s: per DoF {per:.3?} overall {overall:.4}°");
    assert!(overall <= 0.12, "overall RMS {overall}°");
    assert!(
        per.iter().all(|e| *e <= 0.3),
        "a DoF above 0.3° RMS: {per:?}"
    );
}

#[test]
fn ode15s_test_against_converged_spec_solution() {
    let Some((per3, overall3)) =
        rosenbrock_vs_reference(0.003, "data/derived/spec_model_bdf_tight.csv")
    else {
        return;
    };
    let Some((per1, overall1)) =
        rosenbrock_vs_reference(0.001, "data/derived/spec_model_bdf_tight.csv")
    else {
        return;
    };
    println!("h = 3 ms vs converged BDF: per DoF {per3:.3?} overall {overall3:.4}°");
    println!("h = 1 ms vs converged BDF: per DoF {per1:.3?} overall {overall1:.4}°");
    assert!(overall3 <= 0.07, "h = 3 ms: {overall3}°");
    assert!(overall1 <= 0.03, "h = 1 ms: {overall1}°");
}

#[test]
fn two_seconds_passive_from_equilibrium_drifts_under_a_tenth_of_a_millimetre() {
    let Some(dir) = das3_dir() else { return };
    let plant = das3_plant(&dir);
    let x0 = das3_equilibrium(&dir);
    let n = plant.ndof();
    let w0 = plant.wrist_position(&x0[..n]);
    let mut stepper = Stepper::new(&plant, x0, 0.001).unwrap();
    let u = vec![0.0; plant.nmus()];
    let mut worst: f64 = 0.0;
    for _ in 0..2000 {
        stepper.step(&plant, &u, &Loads::default()).unwrap();
        let w = plant.wrist_position(&stepper.x[..n]);
        let d = ((w[0] - w0[0]).powi(2) + (w[1] - w0[1]).powi(2) + (w[2] - w0[2]).powi(2)).sqrt();
        worst = worst.max(d);
    }
    println!("2 s passive: largest wrist drift {:.3e} m", worst);
    assert!(worst < 1e-4, "wrist drifted {worst} m");
}

#[test]
fn structured_step_equals_dense_lu_step() {
    let Some(dir) = das3_dir() else { return };
    let plant = das3_plant(&dir);
    let x0 = das3_equilibrium(&dir);
    let mut a = Stepper::new(&plant, x0.clone(), 0.003).unwrap();
    let mut b = Stepper::new(&plant, x0, 0.003).unwrap();
    let m = plant.nmus();
    let loads = Loads {
        hand_force_n: [2.0, 5.0, -1.0],
        ..Loads::default()
    };
    for k in 0..50 {
        let u: Vec<f64> = (0..m)
            .map(|i| 0.5 * (1.0 + ((k + i) as f64 * 0.3).sin()))
            .collect();
        a.step(&plant, &u, &loads).unwrap();
        b.step_dense(&plant, &u, &loads).unwrap();
    }
    let diff =
        a.x.iter()
            .zip(&b.x)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
    println!("structured vs dense after 50 steps: {diff:.2e}");
    assert!(diff < 1e-9, "{diff}");
}
