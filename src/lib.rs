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
//!
//! Around the core, and not used by it:
//!
//! * [`store`]: persistence (SQLite) of robots, models, plans, datasets and jobs;
//! * [`service`]: the HTTP API (axum) over the core and the store;
//! * [`cli`]: the `jouleplan` command line, including `jouleplan serve`.

pub mod cli;
pub mod dynamics;
pub mod field;
pub mod robot;
pub mod service;
pub mod store;
