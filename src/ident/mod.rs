//! Patient arm identification (thesis chapter 5): the PI wrist-force protocol, joint
//! torques τ = Jᵀ F, and semiparametric Gaussian-process models of p(q) and R_j(q).

pub mod basis;
pub mod blr;
pub mod config;
pub mod gp;
pub mod identify;
pub mod protocol;
pub mod reident;
pub mod targets;
