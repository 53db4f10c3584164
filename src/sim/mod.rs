//! Implicit musculoskeletal dynamics f(x, ẋ, u) = 0, its exact Jacobians, the first-order
//! Rosenbrock stepper, the passive equilibrium finder and DAS3's outputs.
//!
//! The equations are those of `DAS3-PHYSICS.md` (§3–§9). The dynamics are written here
//! rather than taken from a physics crate because DAS3's formulation is specific: an
//! implicit residual with Hill muscles whose state is the projected fibre length, a hand
//! that has inertia but no weight, and a stepper that carries ẋ and the previous u.
//!
//! * [`Plant`]: a [`Model`](crate::model::Model) compiled into index-resolved form.
//! * [`dynamics`]: the residual and its structured Jacobians.
//! * [`stepper`]: DAS3's Rosenbrock step, solved through an n×n Schur complement.
//! * [`equilibrium`]: solve f(x, 0, 0) = 0.
//! * [`outputs`]: joint moments, forces, lengths, moment arms, poses, qTH.

pub mod dual;
pub mod dynamics;
pub mod equilibrium;
pub mod isometric;
pub(crate) mod kernels;
pub mod kinematics;
pub mod multibody;
pub mod muscle;
pub mod outputs;
pub mod scenario;
pub mod spatial;
pub mod stepper;
pub mod strength;

use crate::model::{Model, ModelError};
pub use dynamics::Jacobians;
pub use muscle::CompiledPolynomial;
pub use stepper::{JointSpring, Stepper};

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum SimError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("`{field}` is invalid: {reason}")]
    Input { field: String, reason: String },
    #[error("the simulation diverged at t = {t_s:.4} s: `{field}` became non-finite")]
    Diverged { t_s: f64, field: String },
    #[error("the passive equilibrium search did not converge: {0}")]
    NoEquilibrium(String),
}

pub(crate) fn input_error(field: impl Into<String>, reason: impl Into<String>) -> SimError {
    SimError::Input {
        field: field.into(),
        reason: reason.into(),
    }
}

/// Optional external loads, with DAS3's meanings (`DAS3-PHYSICS.md` §3.2, §4.7).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Loads {
    /// M: thorax–humerus Y, floating Z, Y moments; elbow flexion; pronation (N·m).
    pub moments_nm: [f64; 5],
    /// exF: [distance from the elbow along the ulna (m), upward force (N)].
    pub arm_support: [f64; 2],
    /// handF: force at the hand load point, thorax frame (N).
    pub hand_force_n: [f64; 3],
}

impl Loads {
    pub fn validate(&self) -> Result<(), SimError> {
        let all = self
            .moments_nm
            .iter()
            .chain(self.arm_support.iter())
            .chain(self.hand_force_n.iter());
        if all.clone().any(|v| !v.is_finite()) {
            let field = if self.moments_nm.iter().any(|v| !v.is_finite()) {
                "moments_nm"
            } else if self.arm_support.iter().any(|v| !v.is_finite()) {
                "arm_support"
            } else {
                "hand_force_n"
            };
            return Err(input_error(field, "values must be finite"));
        }
        Ok(())
    }
}

/// One elementary joint motion: a rotation about, or translation along, a unit axis by
/// c0 + c1·q[dof].
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Axis {
    pub axis: [f64; 3],
    pub dof: Option<usize>,
    pub c0: f64,
    pub c1: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Body {
    pub mass_kg: f64,
    pub com_m: [f64; 3],
    pub inertia_kgm2: [[f64; 3]; 3],
    pub gravity: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Frame {
    pub parent: Option<usize>,
    pub translations: Vec<Axis>,
    pub rotations: Vec<Axis>,
    pub body: Option<Body>,
    /// The joint's offset from the parent origin, in the parent frame.
    pub offset: Offset,
}

/// A joint's offset d from the parent origin (parent frame): the location plus the
/// constant part of every translation, plus the q-driven translations if any.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Offset {
    /// d = 0: the frame shares its parent's origin.
    Zero,
    /// d constant (no translation is driven by a DoF).
    Fixed([f64; 3]),
    /// d = the constant part plus DoF-driven translations.
    Moving([f64; 3]),
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Point {
    pub frame: usize,
    pub point_m: [f64; 3],
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Contact {
    pub frame: usize,
    pub points: Vec<[f64; 3]>,
    pub radii_m: [f64; 3],
    pub center_m: [f64; 3],
    pub stiffness: f64,
    pub eps: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Conoid {
    pub origin: Point,
    pub insertion: Point,
    pub stiffness: f64,
    pub slack_m: f64,
    pub eps_m: f64,
}

/// Per-element muscle constants, precomputed from the model.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Muscle {
    pub fmax_n: f64,
    pub lceopt_m: f64,
    pub lslack_m: f64,
    /// sin²φ0 when the element is pennated (φ0 ≥ 0.01 rad), else `None` (`DAS3-PHYSICS.md` §5.1).
    pub sin2_penn: Option<f64>,
    pub vmax: f64,
    pub inv_tact: f64,
    pub inv_tdeact: f64,
    pub pee_slack: f64,
    /// Linear PEE stiffness k1 (units of Fmax per Lceopt).
    pub k1_pee: f64,
    /// Linear SEE stiffness (units of Fmax per m).
    pub k1_see: f64,
    /// Quadratic SEE stiffness kSEE = 1/(umax·lslack)² (per m²).
    pub k_see: f64,
    pub path: CompiledPolynomial,
    /// min..max+1 of the path's DoFs: ∂L/∂q is zero outside it.
    pub span: std::ops::Range<usize>,
    pub gh_direction: Option<[CompiledPolynomial; 3]>,
}

/// A model compiled for evaluation: every name resolved to an index, axes normalised.
#[derive(Debug, Clone)]
pub struct Plant {
    model: Model,
    pub(crate) frames: Vec<Frame>,
    pub(crate) muscles: Vec<Muscle>,
    pub(crate) gravity: [f64; 3],
    pub(crate) contact: Option<Contact>,
    pub(crate) conoid: Option<Conoid>,
    pub(crate) wrist: Point,
    pub(crate) hand_load: Point,
    pub(crate) arm_support_frame: usize,
    pub(crate) humerus_frame: usize,
    pub(crate) shoulder_frame: usize,
    pub(crate) elbow_dof: usize,
    pub(crate) pronation_dof: usize,
    pub(crate) thorax_humerus_dofs: Option<[usize; 3]>,
    /// Hill constants A, gmax, W², kPEE, damping.
    pub(crate) hill_a: f64,
    pub(crate) gmax: f64,
    pub(crate) width: f64,
    pub(crate) k_pee: f64,
    pub(crate) damping: f64,
    pub(crate) k1_nm: f64,
    pub(crate) k2_nm: f64,
    pub(crate) b_nms: f64,
    pub(crate) lo: Vec<f64>,
    pub(crate) hi: Vec<f64>,
    /// Frames on the path from each frame to the root, the frame itself first.
    pub(crate) ancestors: Vec<Vec<usize>>,
    /// The muscle paths over shared monomials, for the hot path.
    pub(crate) paths: muscle::PathTable,
    /// Per frame, the DoFs (ascending) of the joints on its path to the root: the only
    /// non-zero columns of its Jacobians.
    pub(crate) frame_dofs: Vec<Vec<usize>>,
    /// Total number of joint rotations (the forward sweep's world axes).
    pub(crate) naxes: usize,
    /// Frames whose subtree carries a body, a load point or a contact point; the others
    /// exert no force and the dynamics skip them.
    pub(crate) dynamic_frame: Vec<bool>,
}

fn unit(v: &[f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

impl Plant {
    /// Compile a model. The model is validated first, so nothing here can fail on a
    /// reference that `validate` accepted.
    pub fn new(model: Model) -> Result<Plant, SimError> {
        model.validate()?;
        let frame_names: Vec<&str> = model.joints.iter().map(|j| j.child.as_str()).collect();
        let frame_of = |name: &str, field: &str| -> Result<usize, SimError> {
            frame_names
                .iter()
                .position(|f| *f == name)
                .ok_or_else(|| input_error(field, format!("unknown frame `{name}`")))
        };
        let dof_of = |name: &str| model.dof_index(name);
        let mut frames = Vec::new();
        for j in &model.joints {
            let parent = if j.parent == "ground" {
                None
            } else {
                Some(frame_of(&j.parent, "joints.parent")?)
            };
            let conv = |a: &crate::model::JointAxis| Axis {
                axis: unit(&a.axis),
                dof: a.dof.as_deref().and_then(dof_of),
                c0: a.coefs[0],
                c1: if a.dof.is_some() { a.coefs[1] } else { 0.0 },
            };
            let translations: Vec<Axis> = j.translations.iter().map(conv).collect();
            let mut d0 = j.location_m;
            for t in &translations {
                for i in 0..3 {
                    d0[i] += t.axis[i] * t.c0;
                }
            }
            let offset = if translations.iter().any(|t| t.dof.is_some()) {
                Offset::Moving(d0)
            } else if d0 == [0.0; 3] {
                Offset::Zero
            } else {
                Offset::Fixed(d0)
            };
            frames.push(Frame {
                parent,
                offset,
                translations,
                rotations: j.rotations.iter().map(conv).collect(),
                body: j.body.as_ref().map(|b| Body {
                    mass_kg: b.mass_kg,
                    com_m: b.com_m,
                    inertia_kgm2: b.inertia_kgm2,
                    gravity: b.gravity,
                }),
            });
        }
        let ancestors: Vec<Vec<usize>> = (0..frames.len())
            .map(|mut k| {
                let mut path = vec![k];
                while let Some(p) = frames[k].parent {
                    path.push(p);
                    k = p;
                }
                path
            })
            .collect();
        let frame_dofs = ancestors
            .iter()
            .map(|path| {
                let mut dofs: Vec<usize> = path
                    .iter()
                    .flat_map(|&a| frames[a].translations.iter().chain(&frames[a].rotations))
                    .filter_map(|axis| axis.dof)
                    .collect();
                dofs.sort_unstable();
                dofs.dedup();
                dofs
            })
            .collect();
        let h = &model.hill;
        let muscles = model
            .muscles
            .iter()
            .map(|m| {
                let compile = |p| CompiledPolynomial::new(p, &model);
                let path = compile(&m.path)?;
                let lo = path.dofs.iter().copied().min().unwrap_or(0);
                let hi = path.dofs.iter().copied().max().map_or(0, |d| d + 1);
                Ok(Muscle {
                    span: lo..hi,
                    fmax_n: m.fmax_n,
                    lceopt_m: m.lceopt_m,
                    lslack_m: m.lslack_m,
                    sin2_penn: (m.pennation_rad >= 0.01).then(|| m.pennation_rad.sin().powi(2)),
                    vmax: m.vmax_per_s,
                    inv_tact: 1.0 / m.tact_s,
                    inv_tdeact: 1.0 / m.tdeact_s,
                    pee_slack: m.pee_slack,
                    k1_pee: h.linear_stiffness_n_per_m * m.lceopt_m / m.fmax_n,
                    k1_see: h.linear_stiffness_n_per_m / m.fmax_n,
                    k_see: 1.0 / (h.see_strain_at_fmax * m.lslack_m).powi(2),
                    path,
                    gh_direction: match &m.gh_direction {
                        Some([x, y, z]) => Some([compile(x)?, compile(y)?, compile(z)?]),
                        None => None,
                    },
                })
            })
            .collect::<Result<Vec<_>, SimError>>()?;
        let point = |p: &crate::model::FramePoint, field: &str| -> Result<Point, SimError> {
            Ok(Point {
                frame: frame_of(&p.frame, field)?,
                point_m: p.point_m,
            })
        };
        let l = &model.landmarks;
        let dof_req = |name: &str, field: &str| {
            dof_of(name).ok_or_else(|| input_error(field, format!("unknown DoF `{name}`")))
        };
        let plant = Plant {
            frames,
            muscles,
            gravity: model.gravity_mps2,
            contact: match &model.scapula_contact {
                Some(c) => Some(Contact {
                    frame: frame_of(&c.frame, "scapula_contact.frame")?,
                    points: c.points.iter().map(|p| p.point_m).collect(),
                    radii_m: c.radii_m,
                    center_m: c.center_m,
                    stiffness: c.stiffness,
                    eps: c.eps,
                }),
                None => None,
            },
            conoid: match &model.conoid {
                Some(c) => Some(Conoid {
                    origin: point(&c.origin, "conoid.origin")?,
                    insertion: point(&c.insertion, "conoid.insertion")?,
                    stiffness: c.stiffness_n_per_m,
                    slack_m: c.slack_length_m,
                    eps_m: c.eps_m,
                }),
                None => None,
            },
            wrist: point(&l.wrist, "landmarks.wrist")?,
            hand_load: point(&l.hand_load, "landmarks.hand_load")?,
            arm_support_frame: frame_of(&l.arm_support_frame, "landmarks.arm_support_frame")?,
            humerus_frame: frame_of(&l.humerus_frame, "landmarks.humerus_frame")?,
            shoulder_frame: frame_of(&l.shoulder_frame, "landmarks.shoulder_frame")?,
            elbow_dof: dof_req(&l.elbow_flexion_dof, "landmarks.elbow_flexion_dof")?,
            pronation_dof: dof_req(&l.pronation_dof, "landmarks.pronation_dof")?,
            thorax_humerus_dofs: match &l.thorax_humerus_dofs {
                Some([a, b, c]) => Some([
                    dof_req(a, "landmarks.thorax_humerus_dofs")?,
                    dof_req(b, "landmarks.thorax_humerus_dofs")?,
                    dof_req(c, "landmarks.thorax_humerus_dofs")?,
                ]),
                None => None,
            },
            hill_a: h.hill_a,
            gmax: h.gmax,
            width: h.width,
            k_pee: h.krel / (h.width * h.width),
            damping: h.damping,
            k1_nm: model.passive_joints.k1_nm_per_rad,
            k2_nm: model.passive_joints.k2_nm_per_rad2,
            b_nms: model.passive_joints.damping_nms_per_rad,
            lo: model.dofs.iter().map(|d| d.range_rad[0]).collect(),
            hi: model.dofs.iter().map(|d| d.range_rad[1]).collect(),
            ancestors,
            frame_dofs,
            paths: muscle::PathTable::new(&[], 0),
            dynamic_frame: Vec::new(),
            naxes: 0,
            model,
        };
        let paths: Vec<&CompiledPolynomial> = plant.muscles.iter().map(|m| &m.path).collect();
        let table = muscle::PathTable::new(&paths, plant.ndof());
        let mut plant = plant;
        plant.paths = table;
        let mut dynamic: Vec<bool> = plant.frames.iter().map(|f| f.body.is_some()).collect();
        let mut mark = |k: usize| dynamic[k] = true;
        mark(plant.hand_load.frame);
        mark(plant.arm_support_frame);
        mark(plant.humerus_frame);
        if let Some(c) = &plant.contact {
            mark(c.frame);
        }
        if let Some(l) = &plant.conoid {
            mark(l.origin.frame);
            mark(l.insertion.frame);
        }
        for k in (0..plant.frames.len()).rev() {
            if let (true, Some(p)) = (dynamic[k], plant.frames[k].parent) {
                dynamic[p] = true;
            }
        }
        plant.dynamic_frame = dynamic;
        plant.naxes = plant.frames.iter().map(|f| f.rotations.len()).sum();
        Ok(plant)
    }

    pub fn model(&self) -> &Model {
        &self.model
    }
    /// Number of DoFs n.
    pub fn ndof(&self) -> usize {
        self.lo.len()
    }
    /// Number of muscle elements m.
    pub fn nmus(&self) -> usize {
        self.muscles.len()
    }
    /// State length 2n + 2m: x = [q; q̇; s; a] (`DAS3-PHYSICS.md` §3.1).
    pub fn nstates(&self) -> usize {
        2 * self.ndof() + 2 * self.nmus()
    }
    pub fn path_monomials(&self) -> usize {
        self.paths.monomial_count()
    }
    pub fn nframes(&self) -> usize {
        self.frames.len()
    }
    pub fn elbow_dof(&self) -> usize {
        self.elbow_dof
    }
    /// The first DoF of joint angles `q` further than `margin_rad` outside its range,
    /// as a message naming it, or `None` if every DoF is within.
    pub fn dof_outside_range(&self, q: &[f64], margin_rad: f64) -> Option<String> {
        let (d, v) = self.model().dofs.iter().zip(q).find(|(d, v)| {
            **v < d.range_rad[0] - margin_rad || **v > d.range_rad[1] + margin_rad
        })?;
        Some(format!(
            "{} ({:.1}°) left its range [{:.1}°, {:.1}°]",
            d.name,
            v.to_degrees(),
            d.range_rad[0].to_degrees(),
            d.range_rad[1].to_degrees()
        ))
    }
    pub fn pronation_dof(&self) -> usize {
        self.pronation_dof
    }
    pub fn thorax_humerus_dofs(&self) -> Option<[usize; 3]> {
        self.thorax_humerus_dofs
    }
    pub fn humerus_frame(&self) -> usize {
        self.humerus_frame
    }
    pub fn shoulder_frame(&self) -> usize {
        self.shoulder_frame
    }
    pub fn hand_load_point(&self) -> (usize, [f64; 3]) {
        (self.hand_load.frame, self.hand_load.point_m)
    }
    pub fn layout(&self) -> StateLayout {
        StateLayout {
            ndof: self.ndof(),
            nmus: self.nmus(),
        }
    }

    /// Check a state vector's length and finiteness, naming the offending entry.
    pub fn check_state(&self, x: &[f64], field: &str) -> Result<(), SimError> {
        if x.len() != self.nstates() {
            return Err(input_error(
                field,
                format!(
                    "{} values, the model has {} states",
                    x.len(),
                    self.nstates()
                ),
            ));
        }
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            return Err(input_error(
                format!("{field}[{i}] ({})", self.state_name(i)),
                "not finite",
            ));
        }
        Ok(())
    }

    /// Name of state i: `q_<dof>`, `qdot_<dof>`, `Lce_<element>` or `act_<element>`
    /// (the names of DAS3's `equilibrium_state.csv`).
    pub fn state_name(&self, i: usize) -> String {
        let (n, m) = (self.ndof(), self.nmus());
        let dof = |k: usize| self.model.dofs[k].name.as_str();
        let mus = |k: usize| self.model.muscles[k].name.as_str();
        if i < n {
            format!("q_{}", dof(i))
        } else if i < 2 * n {
            format!("qdot_{}", dof(i - n))
        } else if i < 2 * n + m {
            format!("Lce_{}", mus(i - 2 * n))
        } else if i < 2 * n + 2 * m {
            format!("act_{}", mus(i - 2 * n - m))
        } else {
            format!("x[{i}]")
        }
    }
}

/// Index ranges of the state blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateLayout {
    pub ndof: usize,
    pub nmus: usize,
}

impl StateLayout {
    pub fn q(&self) -> std::ops::Range<usize> {
        0..self.ndof
    }
    pub fn qdot(&self) -> std::ops::Range<usize> {
        self.ndof..2 * self.ndof
    }
    pub fn s(&self) -> std::ops::Range<usize> {
        2 * self.ndof..2 * self.ndof + self.nmus
    }
    pub fn a(&self) -> std::ops::Range<usize> {
        2 * self.ndof + self.nmus..2 * self.ndof + 2 * self.nmus
    }
}
