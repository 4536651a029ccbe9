use super::*;

const FIXTURE: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");

fn spec() -> RobotSpec {
    serde_json::from_str(FIXTURE).unwrap()
}

fn rejects(spec: RobotSpec, field: &str, reason_part: &str) {
    let err = Robot::from_spec(spec).unwrap_err();
    assert_eq!(err.field().to_string(), field, "{err}");
    assert!(err.to_string().contains(reason_part), "{err}");
}

#[test]
fn reference_robot_loads_and_round_trips() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    assert_eq!(robot.dof(), 6);
    assert_eq!(robot.name(), "food-robot-6dof");
    assert!(robot.has_known_dynamics());
    assert!((robot.joints()[4].limits.q_max - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
    let again = Robot::from_spec(robot.to_spec()).unwrap();
    assert_eq!(again, robot);
    let text = serde_json::to_string(&robot).unwrap();
    assert_eq!(serde_json::from_str::<Robot>(&text).unwrap(), robot);
}

#[test]
fn power_factor_is_u_d_over_k() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    assert!((robot.joints()[0].drive.power_factor() - 48.0 * 0.01 / 0.12).abs() < 1e-12);
}

#[test]
fn rejects_inverted_position_limits() {
    let mut s = spec();
    s.joints[3].q_max = s.joints[3].q_min;
    rejects(s, "joints[3].q_max", "greater than q_min");
}

#[test]
fn rejects_non_finite_numbers() {
    let mut s = spec();
    s.joints[1].a = f64::NAN;
    rejects(s, "joints[1].a", "finite");
    let mut s = spec();
    s.gravity[2] = f64::NEG_INFINITY;
    rejects(s, "gravity[2]", "finite");
    let mut s = spec();
    s.known_dynamics.as_mut().unwrap().links[0].inertia[1] = f64::INFINITY;
    rejects(s, "known_dynamics.links[0].inertia[1]", "finite");
}

#[test]
fn rejects_angles_beyond_a_turn() {
    let mut s = spec();
    s.joints[5].q_max = 7.0;
    rejects(s, "joints[5].q_max", "physically meaningful");
    let mut s = spec();
    s.joints[0].alpha = 90.0; // degrees typed where radians belong
    rejects(s, "joints[0].alpha", "physically meaningful");
}

#[test]
fn rejects_mismatched_link_count() {
    let mut s = spec();
    s.known_dynamics.as_mut().unwrap().links.pop();
    rejects(s, "known_dynamics.links", "5 links for 6 joints");
}

#[test]
fn rejects_non_positive_mass() {
    let mut s = spec();
    s.known_dynamics.as_mut().unwrap().links[2].mass = 0.0;
    rejects(s, "known_dynamics.links[2].mass", "positive");
}

#[test]
fn rejects_inertia_not_positive_definite() {
    let mut s = spec();
    s.known_dynamics.as_mut().unwrap().links[1].inertia = [0.01, 0.01, -0.01, 0.0, 0.0, 0.0];
    rejects(s, "known_dynamics.links[1].inertia", "positive-definite");
    let mut s = spec();
    // Large product of inertia: eigenvalues 0.01 +- 0.05.
    s.known_dynamics.as_mut().unwrap().links[1].inertia = [0.01, 0.01, 0.01, 0.05, 0.0, 0.0];
    rejects(s, "known_dynamics.links[1].inertia", "positive-definite");
}

#[test]
fn rejects_inertia_breaking_triangle_inequality() {
    let mut s = spec();
    s.known_dynamics.as_mut().unwrap().links[4].inertia = [0.001, 0.001, 0.01, 0.0, 0.0, 0.0];
    rejects(s, "known_dynamics.links[4].inertia", "triangle inequality");
}

#[test]
fn rejects_bad_drive_constants_and_ratings() {
    let mut s = spec();
    s.joints[2].drive.torque_constant = -0.1;
    rejects(s, "joints[2].drive.torque_constant", "positive");
    let mut s = spec();
    s.joints[2].qd_max = Some(0.0);
    rejects(s, "joints[2].qd_max", "positive");
    let mut s = spec();
    s.known_dynamics.as_mut().unwrap().links[3].coulomb_friction = -1.0;
    rejects(s, "known_dynamics.links[3].coulomb_friction", "negative");
}

#[test]
fn rejects_joint_counts_out_of_range_and_duplicates() {
    let mut s = spec();
    s.joints.clear();
    s.known_dynamics = None;
    rejects(s, "joints", "1 to 12 joints, got 0");
    let mut s = spec();
    s.known_dynamics = None;
    let j = s.joints[0].clone();
    s.joints = vec![j; 13];
    for (i, j) in s.joints.iter_mut().enumerate() {
        j.name = Some(format!("x{i}"));
    }
    rejects(s, "joints", "got 13");
    let mut s = spec();
    s.joints[1].name = Some("j1".into());
    rejects(s, "joints[1].name", "duplicate");
}

#[test]
fn rejects_lengths_beyond_reason() {
    let mut s = spec();
    s.joints[1].a = 588.3; // millimetres typed where metres belong
    rejects(s, "joints[1].a", "physically meaningful");
}

#[test]
fn syntax_errors_name_the_field() {
    let text = FIXTURE.replacen("\"d_m\": 0.1447", "\"d_m\": \"0.1447\"", 1);
    assert_ne!(text, FIXTURE);
    let err = Robot::from_json(&text).unwrap_err();
    assert_eq!(err.field().to_string(), "joints[1].d_m", "{err}");
    assert!(matches!(err, RobotError::Syntax { .. }));

    let text = FIXTURE.replacen("\"qd_max\": 2.0,", "\"qd_max\": 2.0, \"qd_maks\": 3.0,", 1);
    let err = Robot::from_json(&text).unwrap_err();
    assert!(err.to_string().contains("unknown field `qd_maks`"), "{err}");
    assert_eq!(err.field().to_string(), "joints[0].qd_maks", "{err}");

    let err = Robot::from_json("{\"name\": \"x\"").unwrap_err();
    assert!(matches!(err, RobotError::Syntax { .. }), "{err}");

    let text = FIXTURE.replacen("\"q_min\": -0.5235987755982988,", "", 1);
    let err = Robot::from_json(&text).unwrap_err();
    assert!(err.to_string().contains("missing field `q_min`"), "{err}");
}

#[test]
fn robot_without_known_dynamics_is_the_papers_case() {
    let mut s = spec();
    s.known_dynamics = None;
    let robot = Robot::from_spec(s).unwrap();
    assert!(!robot.has_known_dynamics());
    assert!(robot.links().is_none());
}

#[test]
fn configuration_checks_name_the_entry() {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let field = FieldPath::key("start");
    robot.check_configuration(&field, &[0.0; 6]).unwrap();
    let err = robot.check_configuration(&field, &[0.0; 5]).unwrap_err();
    assert!(err.to_string().contains("5 entries"), "{err}");
    let err = robot
        .check_configuration(&field, &[0.0, 0.0, 0.0, 0.0, -0.1, 0.0])
        .unwrap_err();
    assert_eq!(err.field().json_pointer(), "/start/4");
    let err = robot
        .check_configuration(&field, &[0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err();
    assert!(err.to_string().contains("finite"), "{err}");
}

#[test]
fn rejects_names_and_descriptions_beyond_their_bounds() {
    let mut s = spec();
    s.joints[2].name = Some("n".repeat(MAX_JOINT_NAME_CHARS + 1));
    rejects(s, "joints[2].name", "at most 64 characters");
    let mut s = spec();
    s.joints[2].name = Some("é".repeat(MAX_JOINT_NAME_CHARS));
    Robot::from_spec(s).unwrap();
    let mut s = spec();
    s.description = Some("d".repeat(MAX_DESCRIPTION_CHARS + 1));
    rejects(s, "description", "at most 4096 characters");
}
