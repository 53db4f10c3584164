//! The implicit residual f(x, ẋ, u) and its exact Jacobians, kept in block form
//! (`DAS3-PHYSICS.md` §3.3, §7).
//!
//! Only three blocks are dense (∂f₂/∂q, ∂f₂/∂q̇ and M, all n×n). Every muscle couples to
//! the skeleton through a single vector ∂L/∂q, so the muscle blocks are stored as one row
//! per element plus diagonals; [`Jacobians::to_dense`] expands them for tests and users.

use super::dual::Dual;
use super::dual::Real;
use super::kernels::add_couplings;
use super::multibody::{MbScratch, generalized_forces};
use super::muscle::PathScratch;
use super::spatial::{dot, mat_vec, rotate_inertia};
use super::{Loads, Plant};
use crate::model::MAX_DOFS;
use nalgebra::{DMatrix, DVector};

/// f and its partial derivatives at one point.
#[derive(Debug, Clone)]
pub struct Jacobians {
    pub n: usize,
    pub m: usize,
    /// The residual f (length 2n + 2m).
    pub f: DVector<f64>,
    /// ∂f₂/∂q and ∂f₂/∂q̇ (n×n).
    pub f2_q: DMatrix<f64>,
    pub f2_qd: DMatrix<f64>,
    /// M(q): ∂f₂/∂q̈ = −M.
    pub mass: DMatrix<f64>,
    /// Musculotendon lengths (m).
    pub length_m: Vec<f64>,
    /// ∂L/∂q DoF-major: ∂L_j/∂q_a at `dl[a·m + j]` (see [`Jacobians::dl_dq`]), so that
    /// the muscle coupling terms are dot products over the elements
    /// ([`super::kernels`]).
    pub(crate) dl: Vec<f64>,
    /// SEE forces (N).
    pub force_n: Vec<f64>,
    /// ∂F_j/∂s_j (N): ∂f₂/∂s_j = −∂L_j/∂q · ∂F_j/∂s_j.
    pub dforce_ds: Vec<f64>,
    /// ∂F_j/∂L_j (N/m): ∂f₂/∂q = … − Σ_j ∂F_j/∂L_j ∂L_j∂L_jᵀ − Σ_j F_j ∇²L_j.
    pub dforce_dlm: Vec<f64>,
    /// ∂g_j/∂Lm: ∂f₃,j/∂q = ∂g_j/∂Lm · ∂L_j/∂q.
    pub dg_dlm: Vec<f64>,
    pub dg_ds: Vec<f64>,
    pub dg_dsdot: Vec<f64>,
    pub dg_da: Vec<f64>,
    /// ∂f₄/∂a (the activation rate) and ∂f₄/∂u.
    pub rate: Vec<f64>,
    pub df4_du: Vec<f64>,
    paths: PathScratch,
    skeleton: SkeletonScratch,
    /// ∂f₂/∂q without the passive joint moments and the muscles' ∂F/∂L terms, which
    /// change fast (a joint limit, a tendon going taut) and are cheap: what a W-method
    /// step keeps.
    f2_q_kept: DMatrix<f64>,
    /// The f64 skeleton pass of [`Plant::refresh`].
    skeleton_f64: MbScratch<f64>,
}

/// Reusable dual-number buffers for the skeleton pass, kept between evaluations so the
/// step does not allocate. Their type depends on the dual width, hence `Any`.
#[derive(Default)]
struct SkeletonScratch(Option<Box<dyn std::any::Any + Send + Sync>>);

impl Clone for SkeletonScratch {
    fn clone(&self) -> Self {
        SkeletonScratch(None)
    }
}

impl std::fmt::Debug for SkeletonScratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SkeletonScratch")
    }
}

impl Jacobians {
    pub fn new(plant: &Plant) -> Jacobians {
        let (n, m) = (plant.ndof(), plant.nmus());
        Jacobians {
            n,
            m,
            f: DVector::zeros(plant.nstates()),
            f2_q: DMatrix::zeros(n, n),
            f2_qd: DMatrix::zeros(n, n),
            mass: DMatrix::zeros(n, n),
            length_m: vec![0.0; m],
            dl: vec![0.0; n * m],
            force_n: vec![0.0; m],
            dforce_ds: vec![0.0; m],
            dforce_dlm: vec![0.0; m],
            dg_dlm: vec![0.0; m],
            dg_ds: vec![0.0; m],
            dg_dsdot: vec![0.0; m],
            dg_da: vec![0.0; m],
            rate: vec![0.0; m],
            df4_du: vec![0.0; m],
            paths: PathScratch::default(),
            skeleton: SkeletonScratch::default(),
            f2_q_kept: DMatrix::zeros(n, n),
            skeleton_f64: MbScratch::new(),
        }
    }

    /// ∂L_j/∂q_a (m/rad).
    pub fn dl_dq(&self, j: usize, a: usize) -> f64 {
        self.dl[a * self.m + j]
    }

    /// Dense (∂f/∂x, ∂f/∂ẋ, ∂f/∂u), as DAS3's `Dynamics` returns them.
    pub fn to_dense(&self) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
        let (n, m) = (self.n, self.m);
        let ns = 2 * n + 2 * m;
        let mut dx = DMatrix::zeros(ns, ns);
        let mut dxd = DMatrix::zeros(ns, ns);
        let mut du = DMatrix::zeros(ns, m);
        for i in 0..n {
            dx[(i, n + i)] = 1.0;
            dxd[(i, i)] = -1.0;
            for j in 0..n {
                dx[(n + i, j)] = self.f2_q[(i, j)];
                dx[(n + i, n + j)] = self.f2_qd[(i, j)];
                dxd[(n + i, n + j)] = -self.mass[(i, j)];
            }
        }
        for j in 0..m {
            let (rs, ra) = (2 * n + j, 2 * n + m + j);
            for i in 0..n {
                let dl = self.dl_dq(j, i);
                dx[(n + i, rs)] = -dl * self.dforce_ds[j];
                dx[(rs, i)] = self.dg_dlm[j] * dl;
            }
            dx[(rs, rs)] = self.dg_ds[j];
            dx[(rs, ra)] = self.dg_da[j];
            dxd[(rs, rs)] = self.dg_dsdot[j];
            dx[(ra, ra)] = self.rate[j];
            dxd[(ra, ra)] = 1.0;
            du[(ra, j)] = self.df4_du[j];
        }
        (dx, dxd, du)
    }
}

/// Run the generic multibody routine with N dual directions (N ≥ 2n): the first n seed
/// q, the next n seed q̇.
fn skeleton_linearized<const N: usize>(
    plant: &Plant,
    q: &[f64],
    qd: &[f64],
    qdd: &[f64],
    loads: &Loads,
    jac: &mut Jacobians,
) {
    let n = q.len();
    let mut scratch = jac.skeleton.0.take();
    let buffers = match scratch
        .as_mut()
        .and_then(|b| b.downcast_mut::<SkeletonBuffers<N>>())
    {
        Some(b) => b,
        None => {
            scratch = Some(Box::new(SkeletonBuffers::<N>::default()));
            scratch
                .as_mut()
                .and_then(|b| b.downcast_mut::<SkeletonBuffers<N>>())
                .expect("just created")
        }
    };
    let SkeletonBuffers {
        q: qv,
        qd: qdv,
        out,
        mb,
    } = buffers;
    qv.clear();
    qv.extend((0..n).map(|i| Dual::variable(q[i], i)));
    qdv.clear();
    qdv.extend((0..n).map(|i| Dual::variable(qd[i], n + i)));
    out.clear();
    out.resize(n, Dual::from_f64(0.0));
    generalized_forces(plant, qv, qdv, qdd, loads, mb, out);
    mass_from_pass(plant, mb, n, &mut jac.mass);
    for (i, o) in out.iter().enumerate() {
        jac.f[n + i] = o.re;
        for j in 0..n {
            jac.f2_q_kept[(i, j)] = o.eps[j];
            jac.f2_qd[(i, j)] = o.eps[n + j];
        }
    }
    jac.skeleton.0 = scratch;
}

/// M(q) = Σ_b m_b J_vᵀJ_v + J_ωᵀ I_w J_ω (`DAS3-PHYSICS.md` §4.3) from the skeleton
/// pass itself: the q-partials of a body's centre of mass are its J_v, and the
/// q̇-partials of its angular velocity are its J_ω (ω = J_ω q̇). No second sweep and no
/// point Jacobians are needed.
fn mass_from_pass<const N: usize>(
    plant: &Plant,
    mb: &MbScratch<Dual<N>>,
    n: usize,
    mass: &mut DMatrix<f64>,
) {
    mass.fill(0.0);
    let ms = mass.as_mut_slice(); // column-major n×n
    for (k, f) in plant.frames.iter().enumerate() {
        let Some(b) = &f.body else { continue };
        let (s, c) = (&mb.frames[k], &mb.com[k]);
        let rot = s.rot.map(|row| row.map(|v| v.re));
        let iw = rotate_inertia(&rot, &b.inertia_kgm2);
        let column = |d: usize| {
            let jv = [c[0].eps[d], c[1].eps[d], c[2].eps[d]];
            let w = &s.omega;
            let jw = [w[0].eps[n + d], w[1].eps[n + d], w[2].eps[n + d]];
            (jv, jw)
        };
        // The Jacobian columns of DoFs that do not move the body are zero.
        let dofs = &plant.frame_dofs[k];
        for (jj, &j) in dofs.iter().enumerate() {
            let (jvj, jwj) = column(j);
            let iwj = mat_vec(&iw, jwj);
            for &i in &dofs[..=jj] {
                let (jvi, jwi) = column(i);
                let v = b.mass_kg * dot(jvi, jvj) + dot(jwi, iwj);
                ms[i + j * n] += v;
                if i != j {
                    ms[j + i * n] += v;
                }
            }
        }
    }
}

struct SkeletonBuffers<const N: usize> {
    q: Vec<Dual<N>>,
    qd: Vec<Dual<N>>,
    out: Vec<Dual<N>>,
    mb: MbScratch<Dual<N>>,
}

impl<const N: usize> Default for SkeletonBuffers<N> {
    fn default() -> Self {
        SkeletonBuffers {
            q: Vec::new(),
            qd: Vec::new(),
            out: Vec::new(),
            mb: MbScratch::new(),
        }
    }
}

impl Plant {
    /// Passive joint moment of DoF i and its ∂/∂q (`DAS3-PHYSICS.md` §4.4).
    #[inline]
    pub(crate) fn passive_moment(&self, i: usize, q: f64, qd: f64) -> (f64, f64) {
        let (lo, hi) = (self.lo[i], self.hi[i]);
        let mid = 0.5 * (lo + hi);
        let mut tau = -self.k1_nm * (q - mid) - self.b_nms * qd;
        let mut dtau = -self.k1_nm;
        if q < lo {
            tau += self.k2_nm * (lo - q) * (lo - q);
            dtau -= 2.0 * self.k2_nm * (lo - q);
        } else if q > hi {
            tau -= self.k2_nm * (q - hi) * (q - hi);
            dtau -= 2.0 * self.k2_nm * (q - hi);
        }
        (tau, dtau)
    }

    /// The residual f(x, ẋ, u) only: [`Plant::refresh`]'s rows on a fresh workspace.
    pub fn residual(&self, x: &[f64], xdot: &[f64], u: &[f64], loads: &Loads) -> DVector<f64> {
        let mut jac = Jacobians::new(self);
        self.refresh(x, xdot, u, loads, &mut jac);
        jac.f
    }

    /// f₃, f₄, the lengths and ∂L/∂q, and every element's partials at (x, ẋ, u).
    fn muscle_rows(&self, x: &[f64], xdot: &[f64], u: &[f64], jac: &mut Jacobians) {
        let (n, m) = (self.ndof(), self.nmus());
        let l = self.layout();
        let q = &x[l.q()];
        self.paths
            .lengths(q, &mut jac.paths, &mut jac.length_m, &mut jac.dl);
        // Every slice has exactly m entries, so the loop indexes without checks.
        let (s, a) = (&x[l.s()][..m], &x[l.a()][..m]);
        let (sdot, adot) = (&xdot[l.s()][..m], &xdot[l.a()][..m]);
        let (u, lm) = (&u[..m], &jac.length_m[..m]);
        let (f3, f4) = jac.f.as_mut_slice()[2 * n..2 * n + 2 * m].split_at_mut(m);
        let (force, dforce_dlm) = (&mut jac.force_n[..m], &mut jac.dforce_dlm[..m]);
        let (dforce_ds, dg_dlm) = (&mut jac.dforce_ds[..m], &mut jac.dg_dlm[..m]);
        let (dg_ds, dg_dsdot) = (&mut jac.dg_ds[..m], &mut jac.dg_dsdot[..m]);
        let (dg_da, rate, df4_du) = (
            &mut jac.dg_da[..m],
            &mut jac.rate[..m],
            &mut jac.df4_du[..m],
        );
        for j in 0..m {
            let c = self.contraction(j, lm[j], s[j], sdot[j], a[j]);
            force[j] = c.force_n;
            dforce_dlm[j] = c.dforce_dlm;
            dforce_ds[j] = c.dforce_ds;
            dg_dlm[j] = c.dg_dlm;
            dg_ds[j] = c.dg_ds;
            dg_dsdot[j] = c.dg_dsdot;
            dg_da[j] = c.dg_da;
            f3[j] = c.g;
            (f4[j], rate[j], df4_du[j]) = self.activation(j, a[j], adot[j], u[j]);
        }
    }

    /// The residual f at (x, ẋ, u) with everything but the skeleton's blocks new: ∂L/∂q,
    /// the muscles' partials, the passive joint stiffness and the muscles' ∂F/∂L terms of
    /// ∂f₂/∂q; the skeleton's part of ∂f₂/∂q (with Σ_j F_j ∇²L_j), ∂f₂/∂q̇ and M stay those
    /// of the last [`Plant::linearize`]. What a W-method step needs
    /// ([`super::Stepper::with_jacobian_reuse`]): the skeleton pass runs in f64, not in
    /// 2n-direction dual numbers.
    pub(crate) fn refresh(
        &self,
        x: &[f64],
        xdot: &[f64],
        u: &[f64],
        loads: &Loads,
        jac: &mut Jacobians,
    ) {
        let n = self.ndof();
        let l = self.layout();
        let (q, qd, qdd) = (&x[l.q()], &x[l.qdot()], &xdot[l.qdot()]);
        let f2 = &mut jac.f.as_mut_slice()[n..2 * n];
        generalized_forces(self, q, qd, qdd, loads, &mut jac.skeleton_f64, f2);
        self.muscle_rows(x, xdot, u, jac);
        self.assemble(q, qd, xdot, jac);
    }

    /// The rows every step takes anew on top of the skeleton pass's f₂ and the kept
    /// ∂f₂/∂q: f₁, the passive joint moments, Σ_j F_j ∂L_j and Σ_j ∂F_j/∂Lm ∂L_j∂L_jᵀ.
    fn assemble(&self, q: &[f64], qd: &[f64], xdot: &[f64], jac: &mut Jacobians) {
        let n = self.ndof();
        jac.f2_q.copy_from(&jac.f2_q_kept);
        for i in 0..n {
            jac.f[i] = qd[i] - xdot[i];
            let (tau, dtau) = self.passive_moment(i, q[i], qd[i]);
            jac.f[n + i] += tau;
            jac.f2_q[(i, i)] += dtau;
        }
        // f₂ −= Σ_j F_j ∂L_j and ∂f₂/∂q −= Σ_j ∂F_j/∂Lm ∂L_j∂L_jᵀ.
        let mut force_sum = [0.0; MAX_DOFS];
        let mut stiffness = [0.0; MAX_DOFS * MAX_DOFS];
        add_couplings(
            &jac.dl,
            n,
            &jac.dforce_dlm,
            &jac.force_n,
            &mut stiffness[..n * n],
            &mut force_sum[..n],
        );
        for (fq, s) in jac.f2_q.as_mut_slice().iter_mut().zip(&stiffness[..n * n]) {
            *fq -= s;
        }
        for (f2, s) in jac.f.as_mut_slice()[n..2 * n].iter_mut().zip(&force_sum) {
            *f2 -= s;
        }
    }

    /// The residual and all Jacobians at (x, ẋ, u), written into `jac`.
    pub fn linearize(
        &self,
        x: &[f64],
        xdot: &[f64],
        u: &[f64],
        loads: &Loads,
        jac: &mut Jacobians,
    ) {
        let (n, m) = (self.ndof(), self.nmus());
        if jac.n != n || jac.m != m {
            *jac = Jacobians::new(self); // built for another plant
        }
        let l = self.layout();
        let (q, qd, qdd) = (&x[l.q()], &x[l.qdot()], &xdot[l.qdot()]);
        // One dual direction per q and per q̇ (N = 2n), up to MAX_DOFS = 12.
        match n {
            0..=2 => skeleton_linearized::<4>(self, q, qd, qdd, loads, jac),
            3..=4 => skeleton_linearized::<8>(self, q, qd, qdd, loads, jac),
            5 => skeleton_linearized::<10>(self, q, qd, qdd, loads, jac),
            6 => skeleton_linearized::<12>(self, q, qd, qdd, loads, jac),
            7..=8 => skeleton_linearized::<16>(self, q, qd, qdd, loads, jac),
            9..=10 => skeleton_linearized::<20>(self, q, qd, qdd, loads, jac),
            11 => skeleton_linearized::<22>(self, q, qd, qdd, loads, jac),
            _ => skeleton_linearized::<24>(self, q, qd, qdd, loads, jac),
        }
        for i in 0..n {
            jac.f2_qd[(i, i)] -= self.b_nms;
        }
        self.muscle_rows(x, xdot, u, jac);
        // −Σ_j F_j ∇²L_j, summed over the shared monomials.
        self.paths
            .add_weighted_hessian(&mut jac.paths, &jac.force_n, -1.0, &mut jac.f2_q_kept);
        self.assemble(q, qd, xdot, jac);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::default_arm::default_model;

    fn plant() -> Plant {
        Plant::new(default_model()).expect("default arm compiles")
    }

    /// A state near the hanging equilibrium with every rate and activation non-zero.
    fn state(plant: &Plant, seed: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (n, m) = (plant.ndof(), plant.nmus());
        let wave = |i: usize, a: f64| a * ((i as f64 + 1.0) * seed).sin();
        let mut x = plant.state_at(&plant.neutral_q(), true);
        let mut xdot = vec![0.0; x.len()];
        for i in 0..n {
            x[i] += wave(i, 0.2);
            x[n + i] = wave(i + 7, 1.0);
            xdot[i] = wave(i + 3, 1.0);
            xdot[n + i] = wave(i + 5, 4.0);
        }
        for j in 0..m {
            x[2 * n + j] *= 1.0 + wave(j, 0.02);
            x[2 * n + m + j] = 0.5 + wave(j + 11, 0.4);
            xdot[2 * n + j] = wave(j + 13, 2.0);
            xdot[2 * n + m + j] = wave(j + 17, 4.0);
        }
        let u = (0..m).map(|j| 0.5 + wave(j + 19, 0.5)).collect();
        (x, xdot, u)
    }

    /// M from the skeleton pass's partials equals M from the point Jacobians.
    #[test]
    fn mass_matrix_from_the_pass_equals_the_jacobian_form() {
        let plant = plant();
        let mut jac = Jacobians::new(&plant);
        for seed in [0.3, 1.1, 2.9] {
            let (x, xdot, u) = state(&plant, seed);
            plant.linearize(&x, &xdot, &u, &Loads::default(), &mut jac);
            let n = plant.ndof();
            let reference = plant.mass_matrix(&plant.pose(&x[..n]));
            let scale = reference.amax();
            assert!((&jac.mass - &reference).amax() < 1e-12 * scale);
        }
    }

    /// On the default arm (five DoFs, paths over three to five of them) the structured
    /// Jacobians equal central differences of the residual, as the DAS3 test checks
    /// on its model.
    #[test]
    fn default_arm_jacobians_match_central_differences() {
        let plant = plant();
        let mut jac = Jacobians::new(&plant);
        let loads = Loads {
            moments_nm: [0.3, -0.2, 0.1, 0.5, -0.4],
            arm_support: [0.1, 5.0],
            hand_force_n: [1.0, -2.0, 3.0],
        };
        for seed in [0.7, 1.9] {
            let (x, xdot, u) = state(&plant, seed);
            plant.linearize(&x, &xdot, &u, &loads, &mut jac);
            let f0 = plant.residual(&x, &xdot, &u, &loads);
            assert!((&f0 - &jac.f).amax() < 1e-9 * f0.amax().max(1.0));
            let (dfdx, dfdxd, _) = jac.to_dense();
            for (analytic, wrt_x) in [(&dfdx, true), (&dfdxd, false)] {
                for c in 0..x.len() {
                    let h = 1e-6 * if wrt_x { x[c] } else { xdot[c] }.abs().max(1.0);
                    let eval = |delta: f64| {
                        let (mut xx, mut xd) = (x.clone(), xdot.clone());
                        if wrt_x {
                            xx[c] += delta;
                        } else {
                            xd[c] += delta;
                        }
                        plant.residual(&xx, &xd, &u, &loads)
                    };
                    let fd = (eval(h) - eval(-h)) / (2.0 * h);
                    let col = analytic.column(c);
                    let err = (&fd - col).amax();
                    let tol = 1e-5 * col.amax().max(fd.amax()).max(1.0);
                    assert!(err < tol, "column {c} (x: {wrt_x}): {err:e} > {tol:e}");
                }
            }
        }
    }
}
