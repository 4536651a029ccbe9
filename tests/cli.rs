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

/// `--safety` is the share of every joint's position range the excitation may use: 1 reaches
/// the limits (the binding one per joint, up to the bounds' small slack), the default 0.9.
#[test]
fn simulate_safety_sets_how_much_of_the_ranges_the_excitation_uses() {
    let robot: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ROBOT).unwrap()).unwrap();
    let limits: Vec<(f64, f64)> = robot["joints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| (j["q_min"].as_f64().unwrap(), j["q_max"].as_f64().unwrap()))
        .collect();
    // Per joint, the largest |q - centre| of the record over the half range.
    let reach = |safety: Option<&str>| -> Vec<f64> {
        let mut args = vec!["simulate", "--robot", ROBOT, "--seed", "3"];
        if let Some(k) = safety {
            args.extend(["--safety", k]);
        }
        let out = jouleplan(&args, None);
        assert!(out.status.success(), "{}", stderr(&out));
        let text = String::from_utf8(out.stdout).unwrap();
        let mut reach = vec![0.0f64; limits.len()];
        for line in text.lines().skip(1) {
            let row: Vec<f64> = line.split(',').map(|v| v.parse().unwrap()).collect();
            for (j, (lo, hi)) in limits.iter().enumerate() {
                let x = (row[1 + j] - 0.5 * (lo + hi)).abs() / (0.5 * (hi - lo));
                reach[j] = reach[j].max(x);
            }
        }
        reach
    };
    let (default, full) = (reach(None), reach(Some("1")));
    for (j, (d, f)) in default.iter().zip(&full).enumerate() {
        assert!(*d <= 0.9 + 1e-9, "joint {j}: default reaches {d}");
        assert!(
            *f <= 1.0 + 1e-9 && f > d,
            "joint {j}: --safety 1 reaches {f}, default {d}"
        );
    }
    assert!(full.iter().any(|f| *f > 0.97), "{full:?}");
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

    for kappa in ["1.5", "0", "NaN"] {
        let out = jouleplan(&["simulate", "--robot", ROBOT, "--safety", kappa], None);
        assert_eq!(out.status.code(), Some(2), "--safety {kappa}");
        let msg = stderr(&out);
        assert!(msg.contains("safety") && msg.contains("(0, 1]"), "{msg}");
        assert_eq!(msg.lines().count(), 1, "one-line message: {msg}");
    }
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

/// `--refine-iterations` sets the richer family's refinement budget, 0 keeping the quartic
/// optimum; a budget beyond the planner's cap is refused naming the field.
#[test]
fn plan_takes_the_refinement_budget() {
    let plan = |budget: &str| {
        jouleplan(
            &[
                "plan",
                "--robot",
                ROBOT,
                "--known-dynamics",
                "--start",
                "0,0.2,-0.8,-0.5,0.3,-1.0",
                "--goal",
                "1.2,1.0,0,0.6,1.2,1.5",
                "--duration",
                "3",
                "--population",
                "8",
                "--iterations",
                "5",
                "--polynomial-degree",
                "8",
                "--refine-iterations",
                budget,
            ],
            None,
        )
    };
    let report = |out: &Output| -> (f64, serde_json::Value) {
        assert!(out.status.success(), "{}", stderr(out));
        let plan: serde_json::Value = serde_json::from_slice(&out.stdout).expect("plan JSON");
        (
            plan["energy_j"].as_f64().expect("energy_j"),
            plan["solver"]["refinement"].clone(),
        )
    };
    let (kept, none) = report(&plan("0"));
    assert_eq!(none["iterations"], 0, "{none}");
    assert_eq!(none["accepted"], false, "{none}");
    assert_eq!(none["start_energy_j"].as_f64(), Some(kept), "{none}");
    let (refined, some) = report(&plan("12"));
    let iterations = some["iterations"].as_u64().expect("iterations");
    assert!((1..=14).contains(&iterations), "{some}");
    assert!(refined < kept, "{refined} J refined against {kept} J kept");

    let out = plan("20000");
    assert_eq!(out.status.code(), Some(2));
    let msg = stderr(&out);
    assert!(
        msg.contains("refine_iterations") && msg.contains("20000"),
        "{msg}"
    );
}

/// `bench-families --rest-to-rest acceleration` plans the richer degrees with zero end
/// accelerations too and keeps the paper's quartic as the first column.
#[test]
fn bench_families_compares_acceleration_rest() {
    let run = |extra: &[&str]| {
        let mut args = vec![
            "bench-families",
            "--robot",
            ROBOT,
            "--moves",
            "1",
            "--refine-iterations",
            "8",
            "--json",
        ];
        args.extend_from_slice(extra);
        jouleplan(&args, None)
    };
    let out = run(&["--degrees", "6", "--rest-to-rest", "acceleration"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let c: serde_json::Value = serde_json::from_slice(&out.stdout).expect("comparison JSON");
    let results = c["moves"][0]["results"].as_array().expect("results");
    let rests: Vec<&str> = results
        .iter()
        .map(|r| r["rest_to_rest"].as_str().expect("rest_to_rest"))
        .collect();
    assert_eq!(rests, ["velocity", "acceleration"]);
    assert_eq!(results[1]["polynomial_degree"], 6);
    for r in results {
        assert_eq!(r["within_limits_true"], true, "{r}");
        assert!(r["true_energy_j"].as_f64().is_some_and(|e| e > 0.0), "{r}");
    }

    let out = run(&["--degrees", "5", "--rest-to-rest", "acceleration"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("polynomial_degree"),
        "{}",
        stderr(&out)
    );
    let out = run(&["--rest-to-rest", "jerk"]);
    assert_eq!(out.status.code(), Some(2));
    let msg = stderr(&out);
    assert!(
        msg.contains("--rest-to-rest") && msg.contains("acceleration"),
        "{msg}"
    );
}

#[test]
fn fk_and_ik_round_trip_through_json_lines() {
    let qs = [
        [0.4, 0.6, -0.5, 0.3, 0.8, -1.2],
        [1.0, 0.2, -1.0, -1.5, 1.5, 3.0],
    ];
    let input: String = qs
        .iter()
        .map(|q| format!("{}\n\n", serde_json::json!({ "q": q })))
        .collect();
    let out = jouleplan(&["fk", "--robot", ROBOT], Some(&input));
    assert!(out.status.success(), "{}", stderr(&out));
    let poses: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(poses.len(), 2);
    assert!(poses[0]["pose"]["position_m"].as_array().unwrap().len() == 3);

    // ik of those poses (the second with a seed) contains the joint vectors they came from.
    let input = format!(
        "{}\n{}\n",
        serde_json::json!({"pose": poses[0]["pose"]}),
        serde_json::json!({"pose": poses[1]["pose"], "seed": qs[1]})
    );
    let out = jouleplan(&["ik", "--robot", ROBOT], Some(&input));
    assert!(out.status.success(), "{}", stderr(&out));
    let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    for (line, q) in lines.iter().zip(&qs) {
        let solutions = line["solutions"].as_array().unwrap();
        assert!(
            solutions.iter().any(|s| {
                let got: Vec<f64> = serde_json::from_value(s["q"].clone()).unwrap();
                got.iter().zip(q).all(|(a, b)| (a - b).abs() < 1e-7)
            }),
            "{line}"
        );
        for s in solutions {
            assert!(s["position_error_m"].as_f64().unwrap() <= 1e-9);
            assert!(s["orientation_error_rad"].as_f64().unwrap() <= 1e-9);
        }
    }
    // With the seed, its own solution comes first.
    let first: Vec<f64> = serde_json::from_value(lines[1]["solutions"][0]["q"].clone()).unwrap();
    assert!(first.iter().zip(&qs[1]).all(|(a, b)| (a - b).abs() < 1e-9));

    // An unreachable pose is an answer, not an error.
    let far = r#"{"pose": {"position_m": [4, 0, 0], "quaternion_wxyz": [1, 0, 0, 0]}}"#;
    let out = jouleplan(&["ik", "--robot", ROBOT], Some(far));
    assert!(out.status.success(), "{}", stderr(&out));
    let line: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(line["solutions"], serde_json::json!([]));
    assert!(
        line["unreachable"]["distance_m"].as_f64().unwrap() > 2.0,
        "{line}"
    );
}

#[test]
fn fk_and_ik_name_the_bad_line_and_field() {
    let out = jouleplan(
        &["fk", "--robot", ROBOT],
        Some("{\"q\": [0,0,0,0,0,0]}\n{\"q\": [0,0]}\n"),
    );
    assert_eq!(out.status.code(), Some(2));
    let err = stderr(&out);
    assert!(err.contains("line 2: q: has 2 entries"), "{err}");
    assert_eq!(String::from_utf8(out.stdout).unwrap().lines().count(), 1);

    let bad_quaternion =
        r#"{"pose": {"position_m": [0.9, 0, -0.5], "quaternion_wxyz": [1, 1, 0, 0]}}"#;
    let out = jouleplan(&["ik", "--robot", ROBOT], Some(bad_quaternion));
    assert_eq!(out.status.code(), Some(2));
    let err = stderr(&out);
    assert!(
        err.contains("line 1: pose.quaternion_wxyz: must be a unit quaternion"),
        "{err}"
    );
    assert_eq!(err.lines().count(), 1, "{err}");

    let short = r#"{"pose": {"position_m": [0.9, 0], "quaternion_wxyz": [1, 0, 0, 0]}}"#;
    let out = jouleplan(&["ik", "--robot", ROBOT], Some(short));
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("line 1: pose.position_m"),
        "{}",
        stderr(&out)
    );

    let seed =
        r#"{"pose": {"position_m": [0.9, 0, -0.5], "quaternion_wxyz": [1, 0, 0, 0]}, "seed": [0]}"#;
    let out = jouleplan(&["ik", "--robot", ROBOT], Some(seed));
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("line 1: seed: has 1 entries"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn bench_ik_reports_recall_and_time() {
    let out = jouleplan(
        &[
            "bench-ik", "--robot", ROBOT, "--poses", "5", "--starts", "8,24",
        ],
        None,
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let runs = report.as_array().unwrap();
    assert_eq!(runs.len(), 2);
    assert_eq!(runs[1]["starts"], 24);
    assert_eq!(runs[1]["poses"], 5);
    assert!(runs[1]["recall"].as_f64().unwrap() <= 1.0);
    assert!(runs[1]["median_ms"].as_f64().unwrap() > 0.0);
    assert!(runs[1]["worst_position_error_m"].as_f64().unwrap() <= 1e-9);
}

/// `bench-cycle`'s overrides: every waypoint a stop gives the stop plan (no fly-by search),
/// and a bad policy or energy model is a one-line error naming the field.
#[test]
fn bench_cycle_overrides_the_cycle_file() {
    let cycle = "fixtures/cycles/pick-and-place.json";
    let args = [
        "bench-cycle",
        "--robot",
        ROBOT,
        "--cycle",
        cycle,
        "--repeats",
        "1",
    ];
    let stops = jouleplan(&[&args[..], &["--all-stops"]].concat(), None);
    assert!(stops.status.success(), "{}", stderr(&stops));
    let text = String::from_utf8(stops.stdout).unwrap();
    let row: Vec<&str> = text
        .lines()
        .find(|l| l.starts_with("known"))
        .expect("a row for the known dynamics")
        .split_whitespace()
        .collect();
    // Columns: model, solve_ms, energy_J, true_J, vs_equal, vs_stop, vs_trap, fly_by.
    assert_eq!(row.len(), 8, "{text}");
    assert_eq!(
        row[5], "0.00",
        "a stop plan saves nothing against itself: {text}"
    );
    assert_eq!(row[7], "-", "no fly-by point, no fly-by search: {text}");
    assert_eq!(
        row[2], row[3],
        "known dynamics: planned energy is the true energy"
    );
    for (flag, value, field) in [
        ("--outside-model-domain", "bogus", "outside_model_domain"),
        ("--energy-model", "nope", "energy_model"),
    ] {
        let out = jouleplan(&[&args[..], &[flag, value]].concat(), None);
        assert!(!out.status.success());
        let message = stderr(&out);
        assert_eq!(message.trim().lines().count(), 1, "{message}");
        assert!(message.contains(field), "{message}");
    }
}
