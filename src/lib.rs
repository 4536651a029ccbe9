//! # jouleplan
//!
//! Energy-optimal point-to-point joint trajectories for industrial robots whose dynamics
//! parameters are unknown (see `PAPER.md` of the reference material and the README).
//!
//! The numeric core is organised as one module per concept and knows nothing of HTTP, async
//! runtimes or storage:
//!
//! * [`robot`]: the validated robot description (D-H kinematics, limits, drives, optional
//!   known dynamics);
//! * [`dynamics`]: forward kinematics and the recursive Newton-Euler ground truth;
//! * [`dataset`]: logged samples, their CSV/JSON formats and the excitation simulator;
//! * [`optim`]: WOA, the paper's IWOA and Cuckoo Search over box bounds;
//! * [`trajectory`]: the quartic point-to-point family and its baselines.

pub mod optim;
pub mod plot;
