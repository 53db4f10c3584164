//! FES control (thesis chapter 6): from an identified arm model to stimulation.
//!
//! Pure and synchronous like the rest of the core: no I/O, no async runtime, no clocks.
//!
//! * [`solver`]: the excitation solver (§6.1), the bounded regularised least-squares
//!   stimulation that best produces a desired joint torque.
//! * [`path`]: the path planner (§6.2, `find_path`), a chain of feasible wrist positions
//!   from a start to a target.
//!
//! * [`statics`]: the static controller (§6.1), p̂(q_d) plus wrist PID through Jᵀ, then
//!   the solver.
//! * [`treatment`]: the one treatment loop, EMG → controller → EMG layer → recruitment →
//!   safety limiter → patient → plant, one update at a time, with the stimulation policy
//!   and the patient's intent as plug-ins; every path that stimulates runs it.
//! * [`ik`]: wrist inverse kinematics for the controller's goals.
//! * [`feasibility`]: the map of wrist positions the static controller can hold (§6.1).
//! * [`follower`]: quasi-static path following at the stimulation rate (§6.2) and its metrics.
//! * [`assist`]: the EMG-influenced layer (§6.3), stimulation only for what the patient's
//!   own effort lacks; [`therapy`]: the demo's virtual patient (healthy intent, EMG
//!   electrodes) as the loop's plug-ins.

pub mod assist;
pub mod feasibility;
pub mod follower;
pub mod ik;
pub mod path;
pub mod rehab;
pub mod solver;
pub mod statics;
pub mod therapy;
pub mod treatment;

pub use path::{FeasibleSet, Path, PathError, PathOptions, PathStart, find_path};
pub use solver::{
    BoundStatus, ExcitationSolution, ExcitationSolver, SolverError, solve_excitations,
};
pub use statics::{
    ArmKnowledge, ControlError, ControllerSettings, Goal, Linearization, LoopSettings,
    StaticController,
};
pub use treatment::{
    PatientSide, Stimulation, Tick, TreatmentError, TreatmentLoop, TreatmentParts,
};
