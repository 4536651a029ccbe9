//! A JSON dataset upload (`POST /v1/robots/{id}/datasets` with `application/json`) for the reference
//! robot: the service's parse (UTF-8, then `dataset::parse_json` with the robot's joint count,
//! errors as 422 problems), then the summary and quality report it stores with the dataset.
#![no_main]

use std::sync::LazyLock;

use jouleplan::identify::quality;
use jouleplan::robot::Robot;
use jouleplan::service::datasets::parse_upload;
use jouleplan::store::DatasetFormat;
use libfuzzer_sys::fuzz_target;

static ROBOT: LazyLock<Robot> = LazyLock::new(|| {
    Robot::from_json(include_str!("../../fixtures/robots/food-robot-6dof.json"))
        .expect("the reference robot is valid")
});

fuzz_target!(|data: &[u8]| {
    if let Ok(dataset) = parse_upload(data, DatasetFormat::Json, ROBOT.dof()) {
        let _ = dataset.summary();
        let _ = quality::assess_dataset(&ROBOT, &dataset, None);
    }
});
