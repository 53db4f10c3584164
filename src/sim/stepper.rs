//! DAS3's first-order Rosenbrock step on the implicit model (thesis eq. 4.10,
//! `DAS3-PHYSICS.md` §9):
//!
//! (∂f/∂x + ∂f/∂ẋ / h)·Δx = ∂f/∂ẋ·ẋ_n − f − ∂f/∂u·(u_n − u_prev), with the Jacobians
//! taken at (x_n, ẋ_n, u_prev); then x += Δx, ẋ = Δx/h, u_prev = u_n.
//!
//! The 2(n+m) system is never formed. Activation rows are diagonal, contraction rows are
//! diagonal in s and couple to q only through ∂L/∂q, and the kinematic rows give
//! Δq̇ = r₁ + Δq/h. Eliminating Δa, Δs and Δq̇ leaves one n×n system (a Schur
//! complement whose muscle part is a sum of rank-1 terms), so a step costs O(n³ + m·n²)
//! instead of a dense (2n+2m)³ factorisation.
//!
//! [`Stepper::with_jacobian_reuse`] makes it a W-method (Steihaug & Wolfbrandt 1979;
//! Hairer & Wanner, *Solving ODEs II*, §IV.7): the skeleton's blocks (its part of
//! ∂f₂/∂q with Σ F ∇²L, ∂f₂/∂q̇ and M) are kept for up to k steps while the residual,
//! ∂L/∂q, the muscles' partials and the passive-joint and tendon stiffness are new at
//! every step (keeping those too diverged at a joint limit). A linearly implicit Euler
//! step is first-order for any such matrix and its fixed points are those of f, so
//! equilibria do not move; the 2n-direction dual-number pass it skips was the step's
//! largest cost.

use super::kernels::{add_couplings, all_finite, axpy};
use super::{Jacobians, Loads, Plant, SimError, input_error};
use crate::model::MAX_DOFS;
use nalgebra::{DMatrix, DVector};

/// A generalised force Q(q, q̇) on the DoFs, linearised at the step's start:
/// Q ≈ `force_nm` − `stiffness`·Δq − `damping`·Δq̇ (N·m, N·m/rad, N·m·s/rad; n×n).
#[derive(Debug, Clone)]
pub struct JointSpring {
    pub force_nm: Vec<f64>,
    pub stiffness: DMatrix<f64>,
    pub damping: DMatrix<f64>,
}

impl JointSpring {
    fn validate(&self, n: usize) -> Result<(), SimError> {
        let square = |m: &DMatrix<f64>| m.nrows() == n && m.ncols() == n;
        if self.force_nm.len() != n || !square(&self.stiffness) || !square(&self.damping) {
            return Err(input_error(
                "spring",
                format!("needs {n} forces and {n}×{n} stiffness and damping"),
            ));
        }
        let finite = all_finite(&self.force_nm)
            && all_finite(self.stiffness.as_slice())
            && all_finite(self.damping.as_slice());
        if !finite {
            return Err(input_error("spring", "values must be finite"));
        }
        Ok(())
    }
}

/// Integrator state carried between steps: x, ẋ and the previous excitation.
#[derive(Debug, Clone)]
pub struct Stepper {
    pub h_s: f64,
    pub t_s: f64,
    pub x: Vec<f64>,
    pub xdot: Vec<f64>,
    pub u_prev: Vec<f64>,
    jac: Jacobians,
    /// Per element: r3', the Δs divisor d = ∂g/∂s + ∂g/∂ṡ/h, Δa, and the weights of
    /// its terms in the Schur complement and its right-hand side.
    r3: Vec<f64>,
    d: Vec<f64>,
    da: Vec<f64>,
    k_weight: Vec<f64>,
    r_weight: Vec<f64>,
    /// Steps a linearisation of the skeleton may serve (1: every step, DAS3's method).
    reuse_steps: usize,
    /// Steps served by the one in `jac`; `None` when it must be taken anew.
    jac_age: Option<usize>,
    linearizations: u64,
}

impl Stepper {
    /// Start from x with ẋ = 0 and u_prev = 0, as DAS3 does. The start is clean when x is
    /// a passive equilibrium.
    pub fn new(plant: &Plant, x: Vec<f64>, h_s: f64) -> Result<Stepper, SimError> {
        if !(h_s.is_finite() && h_s > 0.0) {
            return Err(input_error(
                "h_s",
                format!("step size must be finite and > 0, got {h_s}"),
            ));
        }
        if h_s > 0.1 {
            return Err(input_error(
                "h_s",
                format!("step size {h_s} s is above the 0.1 s limit"),
            ));
        }
        plant.check_state(&x, "initial_state")?;
        Ok(Stepper {
            h_s,
            t_s: 0.0,
            xdot: vec![0.0; x.len()],
            u_prev: vec![0.0; plant.nmus()],
            x,
            jac: Jacobians::new(plant),
            r3: vec![0.0; plant.nmus()],
            d: vec![0.0; plant.nmus()],
            da: vec![0.0; plant.nmus()],
            k_weight: vec![0.0; plant.nmus()],
            r_weight: vec![0.0; plant.nmus()],
            reuse_steps: 1,
            jac_age: None,
            linearizations: 0,
        })
    }

    /// Let one linearisation of the skeleton serve up to `steps` steps (see the module
    /// doc); 0 and 1 mean every step. [`Stepper::expire_jacobians`] forces a new one
    /// earlier, for example where the excitation jumps.
    pub fn with_jacobian_reuse(mut self, steps: usize) -> Stepper {
        self.reuse_steps = steps.max(1);
        self
    }

    /// Take the next step's Jacobians anew.
    pub fn expire_jacobians(&mut self) {
        self.jac_age = None;
    }

    /// Full linearisations taken so far (one per step without reuse).
    pub fn linearizations(&self) -> u64 {
        self.linearizations
    }

    pub fn q(&self, plant: &Plant) -> &[f64] {
        &self.x[plant.layout().q()]
    }

    /// Jacobians from the last step's linearisation point (with reuse, the skeleton's
    /// blocks may be those of an earlier step).
    pub fn last_jacobians(&self) -> &Jacobians {
        &self.jac
    }

    /// Advance one step with excitation u (held over the step) and loads.
    pub fn step(&mut self, plant: &Plant, u: &[f64], loads: &Loads) -> Result<(), SimError> {
        self.step_impl(plant, u, loads, None)
    }

    /// [`Stepper::step`] with a generalised spring–damper on top of `loads`, taken into
    /// the step's linearisation so that a stiff one stays stable at h = 1 ms, where the
    /// same force applied as a load held over the step diverges.
    pub fn step_with_spring(
        &mut self,
        plant: &Plant,
        u: &[f64],
        loads: &Loads,
        spring: &JointSpring,
    ) -> Result<(), SimError> {
        spring.validate(plant.ndof())?;
        self.step_impl(plant, u, loads, Some(spring))
    }

    fn step_impl(
        &mut self,
        plant: &Plant,
        u: &[f64],
        loads: &Loads,
        spring: Option<&JointSpring>,
    ) -> Result<(), SimError> {
        let (n, m) = (plant.ndof(), plant.nmus());
        if u.len() != m {
            return Err(input_error(
                "u",
                format!("{} excitations for {m} muscle elements", u.len()),
            ));
        }
        if !all_finite(u) {
            let i = u.iter().position(|v| !v.is_finite()).unwrap_or(0);
            return Err(input_error(format!("u[{i}]"), "excitation is not finite"));
        }
        loads.validate()?;
        let h = self.h_s;
        let (is, ia) = (2 * n, 2 * n + m);
        // A spring changes the skeleton's blocks, and another plant their sizes.
        let age = self.jac_age.filter(|&age| {
            age < self.reuse_steps && spring.is_none() && self.jac.n == n && self.jac.m == m
        });
        match age {
            Some(_) => plant.refresh(&self.x, &self.xdot, &self.u_prev, loads, &mut self.jac),
            None => {
                plant.linearize(&self.x, &self.xdot, &self.u_prev, loads, &mut self.jac);
                self.linearizations += 1;
            }
        }
        // Blocks changed by a spring serve this step only.
        self.jac_age = match spring {
            Some(_) => None,
            None => Some(age.map_or(1, |a| a + 1)),
        };
        if let Some(sp) = spring {
            // f₂ is "applied minus inertial": Q adds to it, and ∂Q/∂q = −K, ∂Q/∂q̇ = −D.
            for i in 0..n {
                self.jac.f[n + i] += sp.force_nm[i];
            }
            self.jac.f2_q -= &sp.stiffness;
            self.jac.f2_qd -= &sp.damping;
        }
        let j = &self.jac;
        // A plant built for another model may have changed the element count.
        for v in [
            &mut self.r3,
            &mut self.d,
            &mut self.da,
            &mut self.k_weight,
            &mut self.r_weight,
        ] {
            v.resize(m, 0.0);
        }
        let (da, d, r3) = (&mut self.da[..m], &mut self.d[..m], &mut self.r3[..m]);
        let (k_weight, r_weight) = (&mut self.k_weight[..m], &mut self.r_weight[..m]);
        let inv_h = 1.0 / h;

        // Right-hand side blocks r = B·ẋ − f − C·du, on the stack (n ≤ MAX_DOFS).
        // r1 = −ẋ_q − (q̇ − ẋ_q) = −q̇.
        let mut r1 = [0.0; MAX_DOFS];
        for i in 0..n {
            r1[i] = -self.x[n + i];
        }
        // r2 = −M·q̈ − f₂ (M column-major).
        let mut r2 = [0.0; MAX_DOFS];
        for i in 0..n {
            r2[i] = -j.f[n + i];
        }
        let mass = j.mass.as_slice();
        for (c, &qdd) in self.xdot[n..2 * n].iter().enumerate() {
            for (r, &mv) in r2[..n].iter_mut().zip(&mass[c * n..(c + 1) * n]) {
                *r -= mv * qdd;
            }
        }
        // Schur complement in Δq (column-major n×n on the stack):
        // K = f2_q + (f2_qd − M/h)/h + Σ_j (∂F/∂s·g_Lm/d)_j ∂L_j∂L_jᵀ
        // K·Δq = r2 − (f2_qd − M/h)·r1 + Σ_j ∂L_j·∂F/∂s_j·r3'_j/d_j
        let mut kk = [0.0; MAX_DOFS * MAX_DOFS];
        let (fq, fqd) = (j.f2_q.as_slice(), j.f2_qd.as_slice());
        for c in 0..n {
            for r in 0..n {
                let i = c * n + r;
                let a = fqd[i] - mass[i] * inv_h;
                kk[i] = fq[i] + a * inv_h;
                r2[r] -= a * r1[c];
            }
        }
        // Per element (loops over the elements, which vectorise):
        // activation: Δa = r4 / (rate + 1/h) with r4 = ẋ_a − f₄ − ∂f₄/∂u·(u − u_prev);
        // contraction: r3' = g_ṡ·ṡ − g − g_a·Δa and Δs = (r3' − g_Lm·∂L/∂q·Δq) / d with
        // d = ∂g/∂s + ∂g/∂ṡ/h; and the weights of the element's terms in K and in the
        // right-hand side, ∂F/∂s·g_Lm/d and ∂F/∂s·r3'/d.
        // Every slice has exactly m entries, so the loops index without checks.
        let (xd_s, xd_a) = (&self.xdot[is..is + m], &self.xdot[ia..ia + m]);
        let (f_s, f_a) = (&j.f.as_slice()[is..is + m], &j.f.as_slice()[ia..ia + m]);
        let (u, u_prev) = (&u[..m], &self.u_prev[..m]);
        let (rate, df4_du, dg_da) = (&j.rate[..m], &j.df4_du[..m], &j.dg_da[..m]);
        let (dg_ds, dg_dsdot) = (&j.dg_ds[..m], &j.dg_dsdot[..m]);
        let (dforce_ds, dg_dlm) = (&j.dforce_ds[..m], &j.dg_dlm[..m]);
        for k in 0..m {
            let r4 = xd_a[k] - f_a[k] - df4_du[k] * (u[k] - u_prev[k]);
            da[k] = r4 / (rate[k] + inv_h);
            d[k] = dg_ds[k] + dg_dsdot[k] * inv_h;
            r3[k] = dg_dsdot[k] * xd_s[k] - f_s[k] - dg_da[k] * da[k];
            let scale = dforce_ds[k] / d[k];
            k_weight[k] = scale * dg_dlm[k];
            r_weight[k] = scale * r3[k];
        }
        add_couplings(&j.dl, n, k_weight, r_weight, &mut kk[..n * n], &mut r2[..n]);
        if !lu_solve(&mut kk[..n * n], n, &mut r2[..n]) {
            return Err(self.diverged("the step matrix is singular"));
        }
        let dq = &r2[..n];

        // Back-substitute and update.
        for i in 0..n {
            let dqd = r1[i] + dq[i] * inv_h;
            self.x[i] += dq[i];
            self.xdot[i] = dq[i] * inv_h;
            self.x[n + i] += dqd;
            self.xdot[n + i] = dqd * inv_h;
        }
        // ∂L/∂q·Δq for every element, as axpys over the DoF-major ∂L/∂q.
        let gq = &mut *k_weight;
        gq.fill(0.0);
        for (a, &dqa) in dq.iter().enumerate() {
            axpy(dqa, &j.dl[a * m..(a + 1) * m], gq);
        }
        let (x_s, x_a) = self.x[is..is + 2 * m].split_at_mut(m);
        let (xd_s, xd_a) = self.xdot[is..is + 2 * m].split_at_mut(m);
        for k in 0..m {
            let ds = (r3[k] - dg_dlm[k] * gq[k]) / d[k];
            x_s[k] += ds;
            xd_s[k] = ds * inv_h;
            x_a[k] += da[k];
            xd_a[k] = da[k] * inv_h;
        }
        self.u_prev.copy_from_slice(u);
        self.t_s += h;
        if !all_finite(&self.x) {
            let i = self.x.iter().position(|v| !v.is_finite()).unwrap_or(0);
            return Err(SimError::Diverged {
                t_s: self.t_s,
                field: plant.state_name(i),
            });
        }
        Ok(())
    }

    fn diverged(&self, why: &str) -> SimError {
        SimError::Diverged {
            t_s: self.t_s,
            field: format!("state ({why})"),
        }
    }
}

impl Stepper {
    /// The same step solved by a dense LU of the full (2n+2m)² matrix: the reference for
    /// tests and the baseline for `fesarm bench step`.
    pub fn step_dense(&mut self, plant: &Plant, u: &[f64], loads: &Loads) -> Result<(), SimError> {
        let m = plant.nmus();
        if u.len() != m || u.iter().any(|v| !v.is_finite()) {
            return Err(input_error("u", format!("needs {m} finite excitations")));
        }
        loads.validate()?;
        let h = self.h_s;
        plant.linearize(&self.x, &self.xdot, &self.u_prev, loads, &mut self.jac);
        self.jac_age = None;
        let (dfdx, dfdxd, dfdu) = self.jac.to_dense();
        let a = &dfdx + &dfdxd / h;
        let du = DVector::from_iterator(m, u.iter().zip(&self.u_prev).map(|(a, b)| a - b));
        let rhs = &dfdxd * DVector::from_column_slice(&self.xdot) - &self.jac.f - dfdu * du;
        let dx = a
            .lu()
            .solve(&rhs)
            .ok_or_else(|| self.diverged("the step matrix is singular"))?;
        for i in 0..self.x.len() {
            self.x[i] += dx[i];
            self.xdot[i] = dx[i] / h;
        }
        self.u_prev.copy_from_slice(u);
        self.t_s += h;
        if let Some(i) = self.x.iter().position(|v| !v.is_finite()) {
            return Err(SimError::Diverged {
                t_s: self.t_s,
                field: plant.state_name(i),
            });
        }
        Ok(())
    }
}

/// Solve A·x = b in place for a column-major n×n `a` by Gaussian elimination with
/// partial pivoting (Golub & Van Loan, *Matrix Computations*, Alg. 3.4.1); `b` becomes x.
/// Returns false when a pivot is exactly zero (A singular), as nalgebra's LU does.
///
/// Written out rather than taken from nalgebra because the step's system is at most
/// 12×12: nalgebra's `lu()` allocates its factors and permutation on every call.
fn lu_solve(a: &mut [f64], n: usize, b: &mut [f64]) -> bool {
    for k in 0..n {
        // Pivot: the largest |a_ik| for i ≥ k.
        let col = &a[k * n..(k + 1) * n];
        let mut p = k;
        for i in k + 1..n {
            if col[i].abs() > col[p].abs() {
                p = i;
            }
        }
        if col[p] == 0.0 {
            return false;
        }
        if p != k {
            for c in k..n {
                a.swap(c * n + k, c * n + p);
            }
            b.swap(k, p);
        }
        let inv = 1.0 / a[k * n + k];
        for i in k + 1..n {
            a[k * n + i] *= inv;
        }
        // Trailing update a_ij −= l_ik·u_kj, column by column.
        let (left, right) = a.split_at_mut((k + 1) * n);
        let lk = &left[k * n..];
        for c in 0..n - k - 1 {
            let col = &mut right[c * n..(c + 1) * n];
            let u = col[k];
            if u != 0.0 {
                for i in k + 1..n {
                    col[i] -= lk[i] * u;
                }
            }
        }
        let bk = b[k];
        for i in k + 1..n {
            b[i] -= lk[i] * bk;
        }
    }
    // Back substitution with U.
    for k in (0..n).rev() {
        b[k] /= a[k * n + k];
        let bk = b[k];
        for i in 0..k {
            b[i] -= a[k * n + i] * bk;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::lu_solve;

    #[test]
    fn lu_solve_pivots_and_detects_singularity() {
        // Column-major [[0, 2, 1], [1, 1, 0], [3, 0, 1]] needs a row swap at once.
        let a = [0.0, 1.0, 3.0, 2.0, 1.0, 0.0, 1.0, 0.0, 1.0];
        let x = [0.5, -1.0, 2.0];
        let mut b = [0.0; 3];
        for c in 0..3 {
            for r in 0..3 {
                b[r] += a[c * 3 + r] * x[c];
            }
        }
        let mut lu = a;
        assert!(lu_solve(&mut lu, 3, &mut b));
        for i in 0..3 {
            assert!((b[i] - x[i]).abs() < 1e-14);
        }
        let mut singular = [1.0, 2.0, 2.0, 4.0];
        assert!(!lu_solve(&mut singular, 2, &mut [1.0, 1.0]));
    }
}

#[cfg(test)]
mod default_arm_tests {
    use crate::model::default_arm::default_model;
    use crate::sim::{Loads, Plant, Stepper};

    /// The structured step equals the dense-LU step on the default arm too (the DAS3
    /// test needs `../shared`; this one runs everywhere).
    #[test]
    fn structured_step_equals_dense_lu_step_on_the_default_arm() {
        let plant = Plant::new(default_model()).expect("default arm compiles");
        let x0 = plant.passive_equilibrium(None).expect("equilibrium").x;
        let mut a = Stepper::new(&plant, x0.clone(), 0.001).expect("stepper");
        let mut b = Stepper::new(&plant, x0, 0.001).expect("stepper");
        let m = plant.nmus();
        let loads = Loads {
            hand_force_n: [2.0, 5.0, -1.0],
            ..Loads::default()
        };
        for k in 0..50 {
            let u: Vec<f64> = (0..m)
                .map(|i| 0.5 * (1.0 + ((k + i) as f64 * 0.3).sin()))
                .collect();
            a.step(&plant, &u, &loads).expect("structured step");
            b.step_dense(&plant, &u, &loads).expect("dense step");
        }
        let diff =
            a.x.iter()
                .zip(&b.x)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max);
        assert!(diff < 1e-9, "{diff}");
    }

    /// The W-method (one linearisation per 11 steps of 3 ms, the excitation held over
    /// each 11, as the treatment loop steps) keeps the passive equilibrium, follows an
    /// h/10 every-step reference as closely as the every-step method does, and
    /// linearises anew for every spring step.
    #[test]
    fn jacobian_reuse_keeps_equilibria_and_the_accuracy_of_the_every_step_method() {
        use crate::sim::JointSpring;
        use nalgebra::DMatrix;
        let plant = Plant::new(default_model()).expect("default arm compiles");
        let (n, m) = (plant.ndof(), plant.nmus());
        let x0 = plant.passive_equilibrium(None).expect("equilibrium").x;
        let loads = Loads::default();
        let h = 0.003;
        let mut rest = Stepper::new(&plant, x0.clone(), h)
            .expect("stepper")
            .with_jacobian_reuse(11);
        for _ in 0..300 {
            rest.step(&plant, &vec![0.0; m], &loads).expect("step");
        }
        let drift = (0..n)
            .map(|i| (rest.x[i] - x0[i]).abs())
            .fold(0.0, f64::max);
        assert!(drift < 1e-6, "the equilibrium moved by {drift} rad");
        assert_eq!(rest.linearizations(), 300_u64.div_ceil(11));

        let mut reuse = Stepper::new(&plant, x0.clone(), h)
            .expect("stepper")
            .with_jacobian_reuse(11);
        let mut every = Stepper::new(&plant, x0.clone(), h).expect("stepper");
        let mut fine = Stepper::new(&plant, x0.clone(), h / 10.0).expect("stepper");
        let (mut err_reuse_m, mut err_every_m) = (0.0_f64, 0.0_f64);
        for update in 0..60 {
            // 2 s at 30 Hz: a new excitation per update, held, as stimulation is.
            let u: Vec<f64> = (0..m)
                .map(|i| 0.25 + 0.2 * ((update as f64) * 0.2 + i as f64 * 0.37).sin())
                .collect();
            reuse.expire_jacobians();
            for _ in 0..11 {
                reuse.step(&plant, &u, &loads).expect("reuse step");
                every.step(&plant, &u, &loads).expect("every step");
                for _ in 0..10 {
                    fine.step(&plant, &u, &loads).expect("fine step");
                }
                let w = plant.wrist_position(&fine.x[..n]);
                let d = |x: &[f64]| {
                    let v = plant.wrist_position(&x[..n]);
                    (0..3).map(|i| (v[i] - w[i]).powi(2)).sum::<f64>().sqrt()
                };
                err_reuse_m = err_reuse_m.max(d(&reuse.x));
                err_every_m = err_every_m.max(d(&every.x));
            }
        }
        assert_eq!(reuse.linearizations(), 60);
        assert!(
            err_reuse_m <= 1.25 * err_every_m + 5e-4,
            "reuse {err_reuse_m} m against every step {err_every_m} m"
        );

        let spring = JointSpring {
            force_nm: vec![1.0; n],
            stiffness: DMatrix::identity(n, n) * 50.0,
            damping: DMatrix::identity(n, n),
        };
        let mut a = Stepper::new(&plant, x0.clone(), h)
            .expect("stepper")
            .with_jacobian_reuse(11);
        let mut b = Stepper::new(&plant, x0, h).expect("stepper");
        for _ in 0..5 {
            a.step_with_spring(&plant, &vec![0.2; m], &loads, &spring)
                .expect("spring step");
            b.step_with_spring(&plant, &vec![0.2; m], &loads, &spring)
                .expect("spring step");
        }
        assert_eq!(a.x, b.x);
        assert_eq!(a.linearizations(), 5);
    }

    /// A spring far stiffer than an explicit 1 ms step survives (K·h²/I ≫ 4 for the
    /// forearm) holds the arm against a hand force, because it enters the linearisation;
    /// a zero spring is the plain step, and a misshapen one is an input error.
    #[test]
    fn a_stiff_joint_spring_holds_the_arm_and_a_zero_one_changes_nothing() {
        use crate::sim::JointSpring;
        use nalgebra::DMatrix;
        let plant = Plant::new(default_model()).expect("default arm compiles");
        let n = plant.ndof();
        let x0 = plant.passive_equilibrium(None).expect("equilibrium").x;
        let q0 = x0[..n].to_vec();
        let loads = Loads {
            hand_force_n: [0.0, 20.0, 10.0],
            ..Loads::default()
        };
        let u = vec![0.0; plant.nmus()];
        let k_nm_per_rad = 1e5;
        let mut held = Stepper::new(&plant, x0.clone(), 0.001).expect("stepper");
        for _ in 0..300 {
            let spring = JointSpring {
                force_nm: (0..n).map(|i| k_nm_per_rad * (q0[i] - held.x[i])).collect(),
                stiffness: DMatrix::identity(n, n) * k_nm_per_rad,
                damping: DMatrix::identity(n, n) * 10.0,
            };
            held.step_with_spring(&plant, &u, &loads, &spring)
                .expect("held step");
        }
        let moved = (0..n)
            .map(|i| (held.x[i] - q0[i]).abs())
            .fold(0.0, f64::max);
        assert!(moved < 1e-3, "{moved}");

        let zero = JointSpring {
            force_nm: vec![0.0; n],
            stiffness: DMatrix::zeros(n, n),
            damping: DMatrix::zeros(n, n),
        };
        let mut a = Stepper::new(&plant, x0.clone(), 0.001).expect("stepper");
        let mut b = Stepper::new(&plant, x0.clone(), 0.001).expect("stepper");
        for _ in 0..20 {
            a.step(&plant, &u, &loads).expect("step");
            b.step_with_spring(&plant, &u, &loads, &zero).expect("step");
        }
        assert_eq!(a.x, b.x);

        let misshapen = JointSpring {
            force_nm: vec![0.0; n + 1],
            ..zero
        };
        let err = b
            .step_with_spring(&plant, &u, &loads, &misshapen)
            .expect_err("wrong size");
        assert!(err.to_string().contains("spring"), "{err}");
    }
}
