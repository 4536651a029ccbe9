//! `jouleplan reproduce --quick` as CI's smoke test of the whole experiment.

use std::process::Command;

#[test]
fn quick_reproduction_writes_a_consistent_report() {
    let out = std::env::temp_dir().join(format!("jouleplan-reproduce-{}", std::process::id()));
    let status = Command::new(env!("CARGO_BIN_EXE_jouleplan"))
        .args(["reproduce", "--quick", "--out"])
        .arg(&out)
        .status()
        .expect("run jouleplan reproduce");
    assert!(status.success());
    for file in [
        "REPORT.md",
        "report.json",
        "figure2.svg",
        "figure5-position.svg",
        "figure6-velocity.svg",
        "figure7-acceleration.svg",
        "figure7b-torque.svg",
    ] {
        let path = out.join(file);
        assert!(path.is_file(), "{file} missing");
        let text = std::fs::read_to_string(&path).unwrap();
        if file.ends_with(".svg") {
            assert!(
                text.starts_with("<svg") && text.contains("</svg>"),
                "{file} is not SVG"
            );
        }
    }
    let md = std::fs::read_to_string(out.join("REPORT.md")).unwrap();
    for heading in [
        "## Table 2",
        "## Figure 2",
        "## Table 3",
        "## Figures 5-7",
        "## Reading",
        "The paper's Table 3",
    ] {
        assert!(md.contains(heading), "REPORT.md lacks {heading}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let table2 = report["table2"].as_array().unwrap();
    assert_eq!(table2.len(), 4);
    for row in table2 {
        for set in ["train", "validation", "test"] {
            let rmse = row[set]["rmse"].as_f64().unwrap();
            assert!(rmse.is_finite() && rmse >= 0.0, "{row}");
        }
    }
    let tasks = report["table3"].as_array().unwrap();
    assert_eq!(tasks.len(), 3);
    for task in tasks {
        let rows = task["rows"].as_array().unwrap();
        let get = |name: &str| rows.iter().find(|r| r["method"] == name).unwrap();
        for name in ["IWOA-RBF", "WOA-RBF", "true optimum", "cubic"] {
            let r = get(name);
            assert_eq!(r["runs"], 3);
            assert_eq!(r["within_limits"], true, "{name} broke a limit: {r}");
            for key in ["predicted_mean_j", "true_mean_j", "mean_move_time_s"] {
                assert!(
                    r[key].as_f64().unwrap().is_finite() && r[key].as_f64().unwrap() > 0.0,
                    "{name}.{key}"
                );
            }
            let lowest = r["true_lowest_j"].as_f64().unwrap();
            assert!(lowest <= r["true_mean_j"].as_f64().unwrap() + 1e-9);
        }
        // IWOA-RBF's plan is no worse than the cubic at the same move time, under the model it
        // was planned with (the cubic is a member of the family the swarm searched).
        let iwoa = get("IWOA-RBF")["predicted_mean_j"].as_f64().unwrap();
        let cubic = get("cubic")["predicted_mean_j"].as_f64().unwrap();
        assert!(
            iwoa <= cubic * (1.0 + 1e-6),
            "IWOA-RBF {iwoa} J vs cubic {cubic} J"
        );
        // The true optimum is the best on the true robot, up to the swarm's tolerance.
        let optimum = get("true optimum")["true_mean_j"].as_f64().unwrap();
        assert!(optimum <= cubic);
    }
    std::fs::remove_dir_all(&out).ok();
}
