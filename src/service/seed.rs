//! What a new store starts with.
//!
//! [`seed_defaults`] runs at every start and is idempotent: each default is one step, recorded
//! in the store's `meta` table once done, so a step runs once per database even if the user
//! later deletes what it created. Add new defaults as new steps with their own key.

use crate::robot::{Robot, RobotSpec};
use crate::store::{RobotId, Store, StoreError};

/// The id of the reference robot registered on first start.
pub const REFERENCE_ROBOT_ID: &str = "food-robot-6dof";

/// The reference robot's document (the paper's D-H table with the project's inertial values).
const REFERENCE_ROBOT: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");

const STEP_REFERENCE_ROBOT: &str = "seed.robot.food-robot-6dof";

/// Registers the defaults a fresh store should have; returns the steps that ran.
///
/// Now: the reference robot `food-robot-6dof`, when the store has no robots yet. The
/// pre-trained model of the reference robot goes here too, as its own step (key
/// `seed.model.food-robot-6dof`), once the identification module exists.
pub fn seed_defaults(store: &dyn Store) -> Result<Vec<&'static str>, StoreError> {
    let mut ran = Vec::new();
    if store.get_meta(STEP_REFERENCE_ROBOT)?.is_none() {
        if store.list_robots()?.is_empty() {
            let id = RobotId::parse(REFERENCE_ROBOT_ID)
                .map_err(|e| StoreError::Backend(e.to_string()))?;
            store.create_robot(&id, &reference_robot()?)?;
            tracing::info!(robot = REFERENCE_ROBOT_ID, "registered the reference robot");
        }
        store.set_meta(STEP_REFERENCE_ROBOT, "done")?;
        ran.push(STEP_REFERENCE_ROBOT);
    }
    Ok(ran)
}

/// The reference robot's normalised document.
pub fn reference_robot() -> Result<RobotSpec, StoreError> {
    Robot::from_json(REFERENCE_ROBOT)
        .map(|r| r.to_spec())
        .map_err(|e| StoreError::Backend(format!("the embedded reference robot is invalid: {e}")))
}
