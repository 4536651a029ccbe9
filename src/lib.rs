//! # jouleplan
//!
//! Energy-optimal point-to-point joint trajectories for industrial robots whose dynamics
//! parameters are unknown (see the README and the method's description in `PAPER.md` of the
//! reference material).
//!
//! The numeric core is one module per concept and knows nothing of HTTP, async runtimes or
//! storage:
//!
//! * [`robot`]: the validated robot description (D-H kinematics, limits, drives, optional
//!   known dynamics);
//! * [`kinematics`]: tool poses, forward kinematics and every inverse-kinematics branch;
//! * [`dynamics`]: the recursive Newton-Euler ground truth (on the D-H frames of [`kinematics`]);
//! * [`dataset`]: logged samples, their CSV/JSON formats and the excitation simulator;
//! * [`identify`]: RBF, BP and physical identifiers trained from datasets;
//! * [`optim`]: WOA, the paper's IWOA and Cuckoo Search over box bounds;
//! * [`trajectory`]: the quartic point-to-point family, its baselines and exact limits;
//! * [`energy`]: the paper's and two physical energy models, with accurate quadrature;
//! * [`planner`]: the IWOA search for the energy-optimal member of the family;
//! * [`plot`]: SVG figures;
//! * [`experiment`]: the paper's experiment (Tables 2 and 3, Figures 2 and 5-7) on the reference robot.
//!
//! Around the core, and not used by it:
//!
//! * [`store`]: persistence (SQLite, or PostgreSQL for several replicas) of robots, models,
//!   plans, datasets and jobs;
//! * [`service`]: the HTTP API (axum) over the core and the store, with its background runner
//!   of training jobs ([`service::runner`]: bounded worker pool, leases, restart recovery);
//! * [`cli`]: the `jouleplan` command line, including `jouleplan serve`.

#![allow(clippy::needless_range_loop)] // index loops read like the equations they implement

pub mod cli;
pub mod dataset;
pub mod dynamics;
pub mod energy;
pub mod experiment;
pub mod field;
pub mod identify;
pub mod kinematics;
pub mod optim;
pub mod planner;
pub mod plot;
pub mod robot;
pub mod service;
pub mod store;
pub mod trajectory;
