//! A plan body (`POST /v1/robots/{id}/plans`) for the reference robot: `PlanBody::from_json`
//! (`parse_json` and the split into the service's members and the plan document), the
//! service's request (`plans::task_of`), then the planner's checks against the robot and
//! its dynamics (`planner::check_request`), the power model and the shortest feasible duration
//! the search starts from. No search runs.
#![no_main]

use std::sync::LazyLock;

use jouleplan::dynamics::RigidBodyModel;
use jouleplan::energy::PowerModel;
use jouleplan::planner::{self, JointRatings};
use jouleplan::robot::Robot;
use jouleplan::service::plans::{PlanBody, task_of};
use jouleplan::trajectory::shortest_feasible_duration_joints;
use libfuzzer_sys::fuzz_target;

static REFERENCE: LazyLock<(Robot, RigidBodyModel)> = LazyLock::new(|| {
    let robot = Robot::from_json(include_str!("../../fixtures/robots/food-robot-6dof.json"))
        .expect("the reference robot is valid");
    let model = RigidBodyModel::new(&robot).expect("the reference robot has known dynamics");
    (robot, model)
});

fuzz_target!(|data: &[u8]| {
    let (robot, model) = &*REFERENCE;
    let Ok(body) = PlanBody::from_json(data) else {
        return;
    };
    // A pose end leaves the request's joint vector empty (IK runs when planning): the checks
    // below then reject it.
    let Ok(task) = task_of(&body, "") else {
        return;
    };
    let request = task.request;
    if planner::check_request(robot, model, &request).is_err() {
        return;
    }
    if PowerModel::new(robot, request.energy_model).is_err() {
        return;
    }
    let ratings = JointRatings::of(robot);
    let _ = shortest_feasible_duration_joints(&request.start, &request.goal, &ratings.limits);
});
