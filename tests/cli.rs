//! The command line as a user runs it.

use std::io::Write;
use std::process::{Command, Output, Stdio};

const ROBOT: &str = "fixtures/robots/food-robot-6dof.json";

fn jouleplan(args: &[&str], stdin: Option<&str>) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_jouleplan"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run jouleplan");
    let input = stdin.unwrap_or("").to_owned();
    let mut pipe = child.stdin.take().expect("stdin");
    let writer = std::thread::spawn(move || {
        let _ = pipe.write_all(input.as_bytes());
    });
    let out = child.wait_with_output().expect("wait");
    writer.join().expect("writer");
    out
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn simulate_writes_2000_rows_that_dynamics_reproduces_exactly() {
    let csv = jouleplan(&["simulate", "--robot", ROBOT], None);
    assert!(csv.status.success(), "{}", stderr(&csv));
    let text = String::from_utf8(csv.stdout).unwrap();
    assert_eq!(text.lines().count(), 2001, "header + 2000 rows");
    assert!(text.starts_with("t,q1,q2,q3,q4,q5,q6,qd1,"));

    let lines = jouleplan(&["simulate", "--robot", ROBOT, "--format", "jsonl"], None);
    assert!(lines.status.success(), "{}", stderr(&lines));
    let lines = String::from_utf8(lines.stdout).unwrap();
    let tau = jouleplan(&["dynamics", "--robot", ROBOT], Some(&lines));
    assert!(tau.status.success(), "{}", stderr(&tau));
    let tau = String::from_utf8(tau.stdout).unwrap();
    let mut count = 0;
    for (sample, answer) in lines.lines().zip(tau.lines()) {
        let sample: serde_json::Value = serde_json::from_str(sample).unwrap();
        let answer: serde_json::Value = serde_json::from_str(answer).unwrap();
        let a: Vec<f64> = serde_json::from_value(sample["tau"].clone()).unwrap();
        let b: Vec<f64> = serde_json::from_value(answer["tau"].clone()).unwrap();
        assert_eq!(a.len(), 6);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.to_bits(), y.to_bits(), "sample {count}: {x} vs {y}");
        }
        count += 1;
    }
    assert_eq!(count, 2000);
}

#[test]
fn simulate_is_seeded() {
    let a = jouleplan(
        &[
            "simulate",
            "--robot",
            ROBOT,
            "--samples",
            "200",
            "--seed",
            "1",
        ],
        None,
    );
    let fixture = std::fs::read_to_string("fixtures/datasets/food-robot-6dof-200.csv").unwrap();
    assert_eq!(String::from_utf8(a.stdout).unwrap(), fixture);
    let b = jouleplan(
        &[
            "simulate",
            "--robot",
            ROBOT,
            "--samples",
            "200",
            "--seed",
            "2",
        ],
        None,
    );
    assert_ne!(String::from_utf8(b.stdout).unwrap(), fixture);
}

#[test]
fn dynamics_rigid_drops_armature_and_friction() {
    let state = r#"{"q":[0,0.3,0,0,0.5,0],"qd":[0.5,0,0,0,0,0],"qdd":[0,0,0,0,0,0]}"#;
    let full = jouleplan(&["dynamics", "--robot", ROBOT], Some(state));
    let rigid = jouleplan(&["dynamics", "--robot", ROBOT, "--rigid"], Some(state));
    let tau = |o: &Output| -> Vec<f64> {
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        serde_json::from_value(v["tau"].clone()).unwrap()
    };
    // Joint 1 moves at 0.5 rad/s: friction Fv qd + Fc = 1.5 * 0.5 + 2.0.
    assert!((tau(&full)[0] - tau(&rigid)[0] - 2.75).abs() < 1e-12);
}

#[test]
fn bad_input_exits_non_zero_naming_the_place() {
    let bad_line = "{\"q\":[0,0,0,0,0,0],\"qd\":[0,0,0,0,0,0],\"qdd\":[0,0,0,0,0,0]}\n\n{\"q\":[0,0],\"qd\":[0,0,0,0,0,0],\"qdd\":[0,0,0,0,0,0]}\n";
    let out = jouleplan(&["dynamics", "--robot", ROBOT], Some(bad_line));
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("line 3: q has 2 entries"),
        "{}",
        stderr(&out)
    );

    let out = jouleplan(
        &["dynamics", "--robot", ROBOT],
        Some("{\"q\": [0,0,0,0,0,0], \"qd\": 1}\n"),
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("line 1:"), "{}", stderr(&out));

    let dir = std::env::temp_dir().join(format!("jouleplan-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let robot =
        std::fs::read_to_string(ROBOT)
            .unwrap()
            .replacen("\"mass\": 8.0", "\"mass\": -8.0", 1);
    let path = dir.join("bad-robot.json");
    std::fs::write(&path, robot).unwrap();
    let out = jouleplan(&["simulate", "--robot", path.to_str().unwrap()], None);
    assert_eq!(out.status.code(), Some(2));
    let msg = stderr(&out);
    assert!(
        msg.contains("known_dynamics.links[1].mass: must be positive"),
        "{msg}"
    );
    assert_eq!(msg.lines().count(), 1, "one-line message: {msg}");

    let out = jouleplan(&["simulate", "--robot", ROBOT, "--period=-1"], None);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("period"), "{}", stderr(&out));
    std::fs::remove_dir_all(&dir).ok();
}

/// The README's example: a duration range given as `TMIN,TMAX`, in degrees.
#[test]
fn plan_with_a_duration_range_as_documented() {
    let out = jouleplan(
        &[
            "plan",
            "--robot",
            ROBOT,
            "--known-dynamics",
            "--start",
            "0,10,-45,-30,20,-60",
            "--goal",
            "70,60,0,35,70,90",
            "--degrees",
            "--duration-range",
            "1,8",
            "--population",
            "8",
            "--iterations",
            "5",
        ],
        None,
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).expect("plan JSON");
    let t = plan["duration_s"].as_f64().expect("duration_s");
    assert!((1.0..=8.0).contains(&t), "duration {t}");

    let out = jouleplan(
        &[
            "plan",
            "--robot",
            ROBOT,
            "--known-dynamics",
            "--start",
            "0,0,0,0,0,0",
            "--goal",
            "0.1,0,0,0,0,0",
            "--duration-range",
            "1",
        ],
        None,
    );
    assert_eq!(out.status.code(), Some(2));
    let msg = stderr(&out);
    assert!(
        msg.contains("--duration-range") && msg.contains("two values"),
        "{msg}"
    );
}
