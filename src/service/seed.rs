//! What a new store starts with.
//!
//! [`seed_defaults`] runs at every start and is idempotent: each default is one step, recorded
//! in the store's `meta` table once done, so a step runs once per database even if the user
//! later deletes what it created. Add new defaults as new steps with their own key.

use super::models::new_model;
use crate::identify::model::ModelDocument;
use crate::robot::{Robot, RobotSpec};
use crate::store::{NewModel, RobotId, Store, StoreError};

/// The id of the reference robot registered on first start.
pub const REFERENCE_ROBOT_ID: &str = "food-robot-6dof";

/// The reference robot's document (the paper's D-H table with the project's inertial values).
const REFERENCE_ROBOT: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");

/// The pre-trained model of the reference robot (`fixtures/README.md` says how it is made).
/// Everything about it (method, metrics) is read from the document itself, so regenerating the
/// file with a changed trainer needs no code change here.
pub const REFERENCE_MODEL: &str = include_str!("../../fixtures/models/food-robot-6dof.json");

const STEP_REFERENCE_ROBOT: &str = "seed.robot.food-robot-6dof";
const STEP_REFERENCE_MODEL: &str = "seed.model.food-robot-6dof";

/// Registers the defaults a fresh store should have; returns the steps that ran.
///
/// 1. The reference robot `food-robot-6dof`, when the store has no robots yet.
/// 2. Its pre-trained model as version 1, active, when that robot exists and has no models yet
///    (also on a store seeded by an older build, which had no model step). If this build
///    cannot read the embedded document, the step is logged and left undone (the service
///    still starts; a later build retries it).
///
/// Replicas on one database that start at once seed it once: the steps run under
/// [`Store::with_startup_lock`].
pub fn seed_defaults(store: &dyn Store) -> Result<Vec<&'static str>, StoreError> {
    let mut ran = Vec::new();
    store.with_startup_lock(&mut || {
        ran = seed_steps(store)?;
        Ok(())
    })?;
    Ok(ran)
}

fn seed_steps(store: &dyn Store) -> Result<Vec<&'static str>, StoreError> {
    let mut ran = Vec::new();
    if store.get_meta(STEP_REFERENCE_ROBOT)?.is_none() {
        if store.list_robots()?.is_empty() {
            let id = RobotId::parse(REFERENCE_ROBOT_ID)
                .map_err(|e| StoreError::Backend(e.to_string()))?;
            match store.create_robot(&id, &reference_robot()?) {
                Ok(_) => {
                    tracing::info!(robot = REFERENCE_ROBOT_ID, "registered the reference robot");
                }
                // Another replica on the same database registered it first.
                Err(StoreError::Conflict(_)) => {}
                Err(e) => return Err(e),
            }
        }
        store.set_meta(STEP_REFERENCE_ROBOT, "done")?;
        ran.push(STEP_REFERENCE_ROBOT);
    }
    if store.get_meta(STEP_REFERENCE_MODEL)?.is_none() {
        let id =
            RobotId::parse(REFERENCE_ROBOT_ID).map_err(|e| StoreError::Backend(e.to_string()))?;
        let wanted = match store.get_robot(&id)? {
            Some(robot) if store.list_models(&id)?.is_empty() => Some(robot),
            _ => None,
        };
        match wanted.map(|robot| reference_model(&id, robot.spec.joints.len())) {
            Some(Err(reason)) => {
                tracing::error!(%reason, "the embedded reference model was not registered");
                return Ok(ran);
            }
            Some(Ok(model)) => {
                let info = store.insert_model(&model)?;
                tracing::info!(
                    robot = REFERENCE_ROBOT_ID,
                    version = info.version,
                    method = %info.method,
                    "registered the reference robot's pre-trained model"
                );
            }
            None => {}
        }
        store.set_meta(STEP_REFERENCE_MODEL, "done")?;
        ran.push(STEP_REFERENCE_MODEL);
    }
    Ok(ran)
}

/// The embedded reference model as a store row for robot `id` with `dof` joints, checked the
/// way an import is.
pub fn reference_model(id: &RobotId, dof: usize) -> Result<NewModel, String> {
    let document = ModelDocument::from_json(REFERENCE_MODEL).map_err(|e| e.to_string())?;
    if document.dof != dof {
        return Err(format!(
            "the model has {} joints, the robot {dof}",
            document.dof
        ));
    }
    new_model(id, REFERENCE_MODEL.to_owned(), &document, true).map_err(|e| e.to_string())
}

/// The reference robot's normalised document.
pub fn reference_robot() -> Result<RobotSpec, StoreError> {
    Robot::from_json(REFERENCE_ROBOT)
        .map(|r| r.to_spec())
        .map_err(|e| StoreError::Backend(format!("the embedded reference robot is invalid: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::SqliteStore;

    fn reference_id() -> RobotId {
        RobotId::parse(REFERENCE_ROBOT_ID).unwrap()
    }

    #[test]
    fn a_fresh_store_gets_the_robot_and_its_active_model() {
        let store = SqliteStore::in_memory().unwrap();
        let ran = seed_defaults(&store).unwrap();
        assert_eq!(ran, [STEP_REFERENCE_ROBOT, STEP_REFERENCE_MODEL]);
        let robot = store.get_robot(&reference_id()).unwrap().unwrap();
        assert_eq!(robot.active_model_version, Some(1));
        let model = store.get_model(&reference_id(), 1).unwrap().unwrap();
        assert_eq!(model.document, REFERENCE_MODEL, "stored verbatim");
        let document = ModelDocument::from_json(REFERENCE_MODEL).unwrap();
        assert_eq!(model.method, document.method.name());
        assert_eq!(
            model.metrics,
            serde_json::to_value(&document.metrics).unwrap()
        );
        // Idempotent.
        assert!(seed_defaults(&store).unwrap().is_empty());
        assert_eq!(store.list_models(&reference_id()).unwrap().len(), 1);
    }

    #[test]
    fn a_store_seeded_before_models_existed_gets_the_model_once() {
        let store = SqliteStore::in_memory().unwrap();
        store
            .create_robot(&reference_id(), &reference_robot().unwrap())
            .unwrap();
        store.set_meta(STEP_REFERENCE_ROBOT, "done").unwrap();
        assert_eq!(seed_defaults(&store).unwrap(), [STEP_REFERENCE_MODEL]);
        assert_eq!(store.list_models(&reference_id()).unwrap().len(), 1);
        // Deleting it sticks.
        assert!(store.delete_model(&reference_id(), 1).unwrap());
        assert!(seed_defaults(&store).unwrap().is_empty());
        assert!(store.list_models(&reference_id()).unwrap().is_empty());
    }

    #[test]
    fn a_robot_that_already_has_models_or_a_missing_robot_gets_none() {
        let store = SqliteStore::in_memory().unwrap();
        store.set_meta(STEP_REFERENCE_ROBOT, "done").unwrap();
        assert_eq!(seed_defaults(&store).unwrap(), [STEP_REFERENCE_MODEL]);
        assert!(store.get_robot(&reference_id()).unwrap().is_none());
        // The embedded model does not fit another joint count.
        assert!(reference_model(&reference_id(), 2).is_err());
    }
}
