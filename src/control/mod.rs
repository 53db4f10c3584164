//! FES control (thesis chapter 6): from an identified arm model to stimulation.
//!
//! Pure and synchronous like the rest of the core: no I/O, no async runtime, no clocks.
//!
//! * [`solver`]: the excitation solver (§6.1), the bounded regularised least-squares
//!   stimulation that best produces a desired joint torque.
//! * [`path`]: the path planner (§6.2, `find_path`), a chain of feasible wrist positions
//!   from a start to a target.
//!
//! The static controller, the feasibility map and the path follower build on these.

pub mod path;
pub mod solver;

pub use path::{FeasibleSet, Path, PathError, PathOptions, PathStart, find_path};
pub use solver::{
    BoundStatus, ExcitationSolution, ExcitationSolver, SolverError, solve_excitations,
};
