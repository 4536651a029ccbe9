use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::robot::RobotSpec;

const FIXTURE: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");
const PINOCCHIO: &str = include_str!("../../fixtures/reference/pinocchio-kinematics.json");

fn spec() -> RobotSpec {
    serde_json::from_str(FIXTURE).unwrap()
}

fn reference() -> Robot {
    Robot::from_json(FIXTURE).unwrap()
}

fn random_q(robot: &Robot, rng: &mut ChaCha8Rng) -> Vec<f64> {
    robot
        .joints()
        .iter()
        .map(|j| rng.random_range(j.limits.q_min..j.limits.q_max))
        .collect()
}

fn pose_of(value: &serde_json::Value) -> Pose {
    serde_json::from_value(value.clone()).unwrap()
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

#[test]
fn fk_of_the_zero_configuration_matches_a_hand_computation() {
    // With every angle zero each D-H transform is Tz(d) Tx(a) Rx(alpha). Frame 1 is Rx(90deg)
    // at (a1, 0, 0); joint 2 moves along x1 by a2 and z1 = -y by d2; joint 3 along x by a3,
    // turning to Rx(180deg); joint 4 along x by a4 and z3 = -z by d4; joint 5 along x by a5;
    // joint 6 along z5 = -z by d6. The flange ends at
    // (a1 + a2 + a3 + a4 + a5, -d2, -d4 - d6) turned by Rx(180deg).
    let robot = reference();
    let pose = fk(&robot, &[0.0; 6]).unwrap();
    let expected = Vector3::new(
        0.1172 + 0.5883 + 0.1452 + 0.0246 + 0.0541,
        -0.1447,
        -0.3376 - 0.2218,
    );
    assert!(
        (pose.position() - expected).norm() < 1e-15,
        "{:?}",
        pose.position()
    );
    let rx180 = Pose::new(
        Vector3::zeros(),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI),
    );
    assert!(pose.orientation_error(&rx180) < 1e-15);
    let [w, x, y, z] = pose.quaternion_wxyz();
    assert!(w.abs() < 1e-15 && (x - 1.0).abs() < 1e-15 && y.abs() < 1e-15 && z.abs() < 1e-15);
}

#[test]
fn fk_agrees_with_pinocchio() {
    let pinocchio: serde_json::Value = serde_json::from_str(PINOCCHIO).unwrap();
    let bare = reference();
    let mut s = spec();
    s.tool = Some(serde_json::from_value(pinocchio["tool"].clone()).unwrap());
    let tooled = Robot::from_spec(s).unwrap();
    let cases = pinocchio["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 50);
    for (k, case) in cases.iter().enumerate() {
        let q: Vec<f64> = serde_json::from_value(case["q"].clone()).unwrap();
        for (robot, key) in [(&bare, "flange"), (&tooled, "tcp")] {
            let ours = fk(robot, &q).unwrap();
            let theirs = pose_of(&case[key]);
            assert!(
                ours.position_error(&theirs) < 1e-12 && ours.orientation_error(&theirs) < 1e-12,
                "case {k} {key}: {ours:?} vs {theirs:?}"
            );
        }
    }
}

#[test]
fn fk_with_a_tool_is_fk_without_it_composed_with_the_tool() {
    let bare = reference();
    let tool = Pose::new(
        Vector3::new(0.02, -0.01, 0.15),
        UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1),
    );
    let mut s = spec();
    s.tool = Some(tool.to_spec());
    let tooled = Robot::from_spec(s).unwrap();
    assert_eq!(tooled.tool(), tool);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..20 {
        let q = random_q(&bare, &mut rng);
        let flange = fk(&bare, &q).unwrap();
        let tcp = fk(&tooled, &q).unwrap();
        let composed = flange.compose(&tool);
        assert!(tcp.position_error(&composed) < 1e-14);
        assert!(tcp.orientation_error(&composed) < 1e-14);
        // The TCP is where the tool's offset, turned by the flange, puts it.
        let by_hand = flange.position() + flange.rotation() * tool.position();
        assert!((tcp.position() - by_hand).norm() < 1e-14);
    }
}

#[test]
fn fk_checks_its_input() {
    let robot = reference();
    let err = fk(&robot, &[0.0; 5]).unwrap_err();
    assert!(matches!(&err, KinematicsError::Invalid { field, .. } if field.to_string() == "q"));
    assert!(err.to_string().contains("6 joints"), "{err}");
    let err = fk(&robot, &[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]).unwrap_err();
    assert_eq!(err.to_string(), "q[2]: must be a finite number, got NaN");
}

#[test]
#[allow(clippy::approx_constant)] // 0.7071: a rounded 1/sqrt(2) is the point
fn poses_round_trip_through_json_with_w_first_and_non_negative() {
    let text = r#"{"position_m": [0.1, -0.2, 0.3], "quaternion_wxyz": [-0.5, 0.5, -0.5, 0.5]}"#;
    let pose: Pose = serde_json::from_str(text).unwrap();
    assert_eq!(pose.quaternion_wxyz(), [0.5, -0.5, 0.5, -0.5]);
    let back = serde_json::to_value(pose).unwrap();
    assert_eq!(
        back,
        serde_json::json!({"position_m": [0.1, -0.2, 0.3], "quaternion_wxyz": [0.5, -0.5, 0.5, -0.5]})
    );
    // A quaternion written with four decimals is accepted and normalised.
    let rounded = PoseSpec {
        position_m: [0.0; 3],
        quaternion_wxyz: [0.7071, 0.0, 0.0, 0.7071],
    };
    let pose = Pose::from_spec(&rounded, &FieldPath::key("pose")).unwrap();
    let n: f64 = pose.quaternion_wxyz().iter().map(|v| v * v).sum();
    assert!((n - 1.0).abs() < 1e-15);
    let z90 = Pose::new(
        Vector3::zeros(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2),
    );
    assert!(pose.orientation_error(&z90) < 1e-15);
}

#[test]
fn bad_quaternions_are_errors_naming_the_field() {
    let at = FieldPath::key("pose");
    let bad = |q: [f64; 4]| {
        Pose::from_spec(
            &PoseSpec {
                position_m: [0.0; 3],
                quaternion_wxyz: q,
            },
            &at,
        )
        .unwrap_err()
        .to_string()
    };
    let e = bad([1.0, 1.0, 0.0, 0.0]);
    assert!(
        e.starts_with("pose.quaternion_wxyz: must be a unit quaternion"),
        "{e}"
    );
    assert!(e.contains("1.414"), "{e}");
    let e = bad([0.0, 0.0, 0.0, 0.0]);
    assert!(
        e.starts_with("pose.quaternion_wxyz: must be a unit quaternion"),
        "{e}"
    );
    let e = bad([1.0, 0.0, f64::INFINITY, 0.0]);
    assert!(
        e.starts_with("pose.quaternion_wxyz[2]: must be a finite"),
        "{e}"
    );
    // Degrees or x-first mistakes with norm near 1 cannot be told apart; a wrong component can.
    let e = bad([0.7, 0.0, 0.0, 0.7]);
    assert!(e.contains("0.98994"), "{e}");
    let e = Pose::from_spec(
        &PoseSpec {
            position_m: [0.0, f64::NAN, 0.0],
            quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
        },
        &at,
    )
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "pose.position_m[1]: must be a finite number, got NaN"
    );
    // Through serde: a pose document with a bad quaternion does not deserialise.
    let err = serde_json::from_str::<Pose>(
        r#"{"position_m": [0, 0, 0], "quaternion_wxyz": [2, 0, 0, 0]}"#,
    )
    .unwrap_err();
    assert!(err.to_string().contains("quaternion_wxyz"), "{err}");
}

#[test]
fn the_robot_tool_is_validated_and_round_trips() {
    // The fixture has no tool: the flange is the TCP, and the document is unchanged.
    let robot = reference();
    assert_eq!(robot.tool(), Pose::identity());
    assert!(robot.to_spec().tool.is_none());
    assert!(!serde_json::to_string(&robot).unwrap().contains("tool"));

    let mut s = spec();
    s.tool = Some(PoseSpec {
        position_m: [0.0, 0.0, 0.12],
        quaternion_wxyz: [0.0, 0.0, 0.0, 1.0002],
    });
    let robot = Robot::from_spec(s).unwrap();
    assert_eq!(robot.tool().quaternion_wxyz(), [0.0, 0.0, 0.0, 1.0]);
    assert_eq!(Robot::from_spec(robot.to_spec()).unwrap(), robot);
    let text = serde_json::to_string(&robot).unwrap();
    assert_eq!(Robot::from_json(&text).unwrap(), robot);

    let rejects = |tool: serde_json::Value, field: &str, part: &str| {
        let mut doc: serde_json::Value = serde_json::from_str(FIXTURE).unwrap();
        doc["tool"] = tool;
        let err = Robot::from_json(&doc.to_string()).unwrap_err();
        assert_eq!(err.field().to_string(), field, "{err}");
        assert!(err.to_string().contains(part), "{err}");
    };
    rejects(
        serde_json::json!({"position_m": [0, 0, 0.1], "quaternion_wxyz": [1, 0, 0, 0.1]}),
        "tool.quaternion_wxyz",
        "unit quaternion",
    );
    rejects(
        serde_json::json!({"position_m": [0, 0, 120.0], "quaternion_wxyz": [1, 0, 0, 0]}),
        "tool.position_m[2]",
        "physically meaningful",
    );
    rejects(
        serde_json::json!({"position_m": [0, 0], "quaternion_wxyz": [1, 0, 0, 0]}),
        "tool.position_m",
        "length 3",
    );
    rejects(
        serde_json::json!({"position": [0, 0, 0], "quaternion_wxyz": [1, 0, 0, 0]}),
        "tool.position",
        "unknown field",
    );
}

/// The cheapest budget that still finds every branch of the test poses (tests stay fast).
fn small_budget() -> IkSettings {
    IkSettings {
        starts: 24,
        ..IkSettings::default()
    }
}

fn check_solutions(robot: &Robot, pose: &Pose, solutions: &[IkSolution]) {
    let (lo, hi) = robot.position_limits();
    for s in solutions {
        assert!(
            s.position_error_m <= 1e-9 && s.orientation_error_rad <= 1e-9,
            "{s:?}"
        );
        let again = fk(robot, &s.q).unwrap();
        assert!((again.position_error(pose) - s.position_error_m).abs() < 1e-15);
        assert!(again.position_error(pose) <= 1e-9 && again.orientation_error(pose) <= 1e-9);
        assert!(
            s.q.iter()
                .zip(&lo)
                .zip(&hi)
                .all(|((q, l), h)| q >= l && q <= h)
        );
    }
    for (i, a) in solutions.iter().enumerate() {
        for b in &solutions[i + 1..] {
            assert!(!close(&a.q, &b.q, 1e-6), "duplicate {a:?} {b:?}");
        }
    }
}

#[test]
fn ik_finds_the_source_configuration_of_random_poses() {
    let robot = reference();
    let arm = Arm::new(&robot);
    let settings = IkSettings::default();
    let mut rng = ChaCha8Rng::seed_from_u64(18);
    let mut branches = 0;
    for k in 0..200 {
        let q = random_q(&robot, &mut rng);
        let pose = arm.fk(&q).unwrap();
        let solutions = arm.ik(&pose, None, &settings).unwrap();
        check_solutions(&robot, &pose, &solutions);
        assert!(
            solutions.iter().any(|s| close(&s.q, &q, 1e-7)),
            "pose {k} from {q:?}: {solutions:?}"
        );
        branches += solutions.len();
    }
    // The reference robot's limits admit more than one branch for many poses.
    assert!(branches > 200, "{branches}");
}

#[test]
fn ik_is_deterministic_and_ordered_by_the_seed() {
    let robot = reference();
    let q = [0.4, 0.6, -0.5, 0.3, 0.8, -1.2];
    let pose = fk(&robot, &q).unwrap();
    let a = ik(&robot, &pose, None, &small_budget()).unwrap();
    let b = ik(&robot, &pose, None, &small_budget()).unwrap();
    assert_eq!(a, b);
    // Without a seed: lexicographic.
    for w in a.windows(2) {
        assert!(w[0].q < w[1].q, "{a:?}");
    }
    // With the source as seed it comes first; with another solution as seed, that one does.
    let seeded = ik(&robot, &pose, Some(&q), &small_budget()).unwrap();
    assert!(close(&seeded[0].q, &q, 1e-9), "{seeded:?}");
    assert_eq!(seeded.len(), a.len());
    if let Some(other) = a.iter().find(|s| !close(&s.q, &q, 1e-6)) {
        let reseeded = ik(&robot, &pose, Some(&other.q), &small_budget()).unwrap();
        assert!(close(&reseeded[0].q, &other.q, 1e-9));
    }
}

#[test]
fn joints_spanning_more_than_a_turn_report_every_whole_turn_variant() {
    let mut s = spec();
    s.joints[5].q_min = -TAU;
    s.joints[5].q_max = TAU;
    s.joints[3].q_min = -4.0;
    s.joints[3].q_max = 4.0;
    let robot = Robot::from_spec(s).unwrap();
    let q = [0.4, 0.6, -0.5, 2.5, 0.8, 2.0];
    let pose = fk(&robot, &q).unwrap();
    let solutions = ik(&robot, &pose, None, &small_budget()).unwrap();
    check_solutions(&robot, &pose, &solutions);
    let has = |v: &[f64]| solutions.iter().any(|s| close(&s.q, v, 1e-7));
    // Joint 6 spans two turns: 2.0 and 2.0 - 2 pi; joint 4 spans 8 rad: 2.5 and 2.5 - 2 pi.
    for (d4, d6) in [(0.0, 0.0), (0.0, -TAU), (-TAU, 0.0), (-TAU, -TAU)] {
        let v = [q[0], q[1], q[2], q[3] + d4, q[4], q[5] + d6];
        assert!(has(&v), "{v:?} missing from {solutions:?}");
    }
    // Every solution comes with its whole-turn variants that fit the limits.
    let (lo, hi) = robot.position_limits();
    for sol in &solutions {
        for joint in [3, 5] {
            for turn in [-TAU, TAU] {
                let mut v = sol.q.clone();
                v[joint] += turn;
                if v[joint] >= lo[joint] && v[joint] <= hi[joint] {
                    assert!(has(&v), "{v:?} missing from {solutions:?}");
                }
            }
        }
    }
    // On the reference robot (joint 6 spans exactly one turn) a variant needs q6 = +-pi.
    let robot = reference();
    let q = [0.4, 0.6, -0.5, 0.3, 0.8, PI];
    let pose = fk(&robot, &q).unwrap();
    let solutions = ik(&robot, &pose, None, &small_budget()).unwrap();
    assert!(
        solutions.iter().any(|s| close(&s.q, &q, 1e-7)),
        "{solutions:?}"
    );
}

#[test]
fn an_unreachable_pose_names_the_distance_it_is_missed_by() {
    let robot = reference();
    // Far outside the workspace: the reach is about 1.5 m from the base.
    let far = Pose::new(Vector3::new(4.0, 0.0, 0.0), UnitQuaternion::identity());
    match ik(&robot, &far, None, &small_budget()) {
        Err(IkError::Unreachable {
            distance_m,
            angle_rad,
            closest_q,
        }) => {
            assert!(distance_m > 2.0 && distance_m < 4.0, "{distance_m}");
            assert!(angle_rad.is_finite());
            // The residual is that of the joint vector returned with it.
            let at = fk(&robot, &closest_q).unwrap();
            assert!((at.position_error(&far) - distance_m).abs() < 1e-12);
            let err = IkError::Unreachable {
                distance_m,
                angle_rad,
                closest_q,
            };
            assert!(err.to_string().contains("unreachable"), "{err}");
        }
        other => panic!("{other:?}"),
    }
    // A reachable position with the tool turned half a turn about its x axis: unreachable.
    let q = [0.4, 0.6, -0.5, 0.3, 0.8, -1.2];
    let p = fk(&robot, &q).unwrap();
    let flipped = Pose::new(
        p.position(),
        p.rotation() * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI),
    );
    match ik(&robot, &flipped, None, &small_budget()) {
        Err(IkError::Unreachable {
            distance_m,
            angle_rad,
            ..
        }) => assert!(
            distance_m > 1e-3 || angle_rad > 1e-3,
            "{distance_m} {angle_rad}"
        ),
        other => panic!("{other:?}"),
    }
    // Beyond any meaningful distance: an error naming the coordinate, not an overflow.
    let absurd = Pose::new(Vector3::new(0.0, 2e6, 0.0), UnitQuaternion::identity());
    let err = ik(&robot, &absurd, None, &small_budget()).unwrap_err();
    assert!(err.to_string().starts_with("pose.position_m[1]:"), "{err}");
}

#[test]
fn ik_checks_its_input() {
    let robot = reference();
    let pose = fk(&robot, &[0.1; 6]).unwrap();
    let err = ik(&robot, &pose, Some(&[0.0; 4]), &small_budget()).unwrap_err();
    assert!(matches!(&err, IkError::Invalid { field, .. } if field.to_string() == "seed"));
    let err = ik(
        &robot,
        &pose,
        Some(&[0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0]),
        &small_budget(),
    )
    .unwrap_err();
    assert!(err.to_string().starts_with("seed[1]:"), "{err}");
    // A seed outside the limits is a start moved inside them.
    let seeded = ik(&robot, &pose, Some(&[7.0; 6]), &small_budget()).unwrap();
    assert!(seeded.iter().any(|s| close(&s.q, &[0.1; 6], 1e-7)));
    // No start at all is an error, not an unreachable pose.
    let none = IkSettings {
        starts: 0,
        ..IkSettings::default()
    };
    assert!(matches!(
        ik(&robot, &pose, None, &none),
        Err(IkError::Invalid { field, .. }) if field.to_string() == "starts"
    ));
    assert!(
        !ik(&robot, &pose, Some(&[0.1; 6]), &none)
            .unwrap()
            .is_empty()
    );
    // Inverse kinematics is for 6-joint robots.
    let mut s = spec();
    s.joints.truncate(2);
    s.known_dynamics = None;
    let two = Robot::from_spec(s).unwrap();
    let pose = fk(&two, &[0.1, 0.2]).unwrap();
    assert!(matches!(
        ik(&two, &pose, None, &small_budget()),
        Err(IkError::Unsupported(_))
    ));
}
