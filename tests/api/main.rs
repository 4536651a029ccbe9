//! The HTTP API as a client sees it: one test binary, a module per area, every test through
//! [`helpers::TestApp`] (the real router on a fresh store, no socket) except the ones in
//! `server` that bind a real port or reopen a database file. The store is SQLite in memory;
//! `JOULEPLAN_TEST_API_STORE=postgres` runs the same tests on PostgreSQL (see `helpers`). `jobs` and `datasets` drive the
//! training-job runner through `jobs::JobsApp`.

mod cycles;
mod datasets;
mod errors;
mod helpers;
mod jobs;
mod kinematics;
mod models;
mod openapi;
mod ops;
mod plans;
mod predict;
mod robots;
mod server;
mod simulate;
