//! A robot document, the way the CLI reads a robot file (`Robot::from_json`) and the way the
//! service reads `POST /v1/robots` (`parse_json`, then `Robot::from_spec`, stored as
//! `to_spec`). A robot that validates must validate again from its stored form (the service
//! rebuilds it from the store on every request), and its known dynamics must evaluate.
#![no_main]

use jouleplan::dynamics::RigidBodyModel;
use jouleplan::robot::{Robot, RobotSpec};
use jouleplan::service::ApiError;
use jouleplan::service::extract::parse_json;
use libfuzzer_sys::fuzz_target;

fn exercise(robot: &Robot) {
    let stored = robot.to_spec();
    let again = Robot::from_spec(stored.clone())
        .unwrap_or_else(|e| panic!("a valid robot's stored form is rejected: {e}"));
    assert_eq!(
        again.to_spec(),
        stored,
        "the stored form does not round-trip"
    );
    // A joint vector inside the limits: the middle of each range.
    let q: Vec<f64> = robot
        .joints()
        .iter()
        .map(|j| 0.5 * (j.limits.q_min + j.limits.q_max))
        .collect();
    let _ = robot.check_configuration(&jouleplan::field::FieldPath::key("q"), &q);
    if let Ok(model) = RigidBodyModel::new(robot) {
        let n = robot.dof();
        let mut tau = vec![0.0; n];
        model.torque(&q, &vec![0.5; n], &vec![1.0; n], &mut tau);
    }
}

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        match Robot::from_json(text) {
            Ok(robot) => exercise(&robot),
            Err(e) => drop(e.to_string()),
        }
    }
    if let Ok(spec) = parse_json::<RobotSpec>(data) {
        match Robot::from_spec(spec) {
            Ok(robot) => exercise(&robot),
            Err(e) => drop(ApiError::robot(&e, "/robot").problem()),
        }
    }
});
