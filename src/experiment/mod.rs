//! The paper's experiment, redone on the reference robot whose true dynamics are known.
//!
//! 1. Simulate the identification dataset (2000 samples, 250 ms) and train `iwoa-rbf`,
//!    `woa-rbf`, `bp` and `physical`: **Table 2**.
//! 2. The optimiser benchmark on Sphere and Griewank: **Figure 2**.
//! 3. Plan a fixed set of point-to-point tasks ([`TASKS`]) with IWOA on the IWOA-RBF model, WOA
//!    on the WOA-RBF model, the cubic and quintic baselines, and IWOA on the true dynamics (the
//!    family's true optimum), several independent runs each: **Table 3**, with every energy both
//!    as the planning model predicts it and as the simulator measures it.
//! 4. Joint 5's position, velocity, acceleration and torque per method: **Figures 5-7**.
//!
//! The swarm methods plan without the coordinate polish (the paper's method is the swarm
//! alone); the true optimum uses it.

pub mod families;

use std::time::Instant;

use serde::Serialize;
use thiserror::Error;

use crate::dataset::{self, DatasetSummary, SimulationConfig};
use crate::dynamics::{InverseDynamics, RigidBodyModel};
use crate::energy::{EnergyModel, PowerModel};
use crate::identify::model::Method;
use crate::identify::pipeline::{self, Preset, TrainingRequest};
use crate::identify::{Errors, IdentifyError};
use crate::optim::{BenchConfig, BenchReport, run_benchmark};
use crate::planner::{
    self, AlgorithmName, DomainPolicy, DurationSpec, OptimizerSpec, PlanError, PlanRequest,
};
use crate::plot::{self, Panel, Series};
use crate::robot::Robot;
use crate::trajectory::Trajectory;
use crate::trajectory::{PolyFamily, RestToRest};

/// Errors of the experiment.
#[derive(Debug, Error)]
pub enum ExperimentError {
    #[error("simulation: {0}")]
    Dataset(#[from] dataset::DatasetError),
    #[error("training: {0}")]
    Identify(#[from] IdentifyError),
    #[error("planning task {task}, {method}: {source}")]
    Plan {
        task: String,
        method: String,
        source: PlanError,
    },
    #[error("{0}")]
    Other(String),
}

/// A point-to-point task of the experiment.
#[derive(Debug, Clone, Serialize)]
pub struct Task {
    pub name: &'static str,
    pub start: [f64; 6],
    pub goal: [f64; 6],
    /// Move-time range searched by the planners, s.
    pub duration_range_s: [f64; 2],
}

/// The fixed task set: three pick-and-place moves across the reference robot's workspace, each
/// inside the joint limits, with a free move time between 1 and 8 s.
pub const TASKS: [Task; 3] = [
    Task {
        name: "T1 pick to place",
        start: [0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
        goal: [1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
        duration_range_s: [1.0, 8.0],
    },
    Task {
        name: "T2 palletise",
        start: [1.4, 0.0, -0.2, 0.8, 1.4, 2.0],
        goal: [-0.3, 1.2, -1.2, -0.9, 0.2, -2.0],
        duration_range_s: [1.0, 8.0],
    },
    Task {
        name: "T3 carry",
        start: [0.5, 1.4, -1.4, 0.0, 0.8, 0.0],
        goal: [0.2, -0.3, 0.3, 1.2, 0.1, 3.0],
        duration_range_s: [1.0, 8.0],
    },
];

/// Budgets of a reproduction.
#[derive(Debug, Clone, Serialize)]
pub struct Config {
    pub seed: u64,
    pub quick: bool,
    pub samples: usize,
    pub period_s: f64,
    /// RBF training overrides (`None` = the default preset).
    pub rbf_population: Option<usize>,
    pub rbf_iterations: Option<usize>,
    pub bp_epochs: Option<usize>,
    pub bench: BenchConfig,
    pub planner: OptimizerSpec,
    pub runs: usize,
}

impl Config {
    /// The full run: paper-sized planning (Q = 200, Tmax = 400, mu = 1.03, 20 runs).
    pub fn full(seed: u64) -> Self {
        Self {
            seed,
            quick: false,
            samples: 2000,
            period_s: 0.25,
            rbf_population: None,
            rbf_iterations: None,
            bp_epochs: None,
            bench: BenchConfig {
                seed,
                ..BenchConfig::default()
            },
            planner: OptimizerSpec {
                polish: false,
                ..OptimizerSpec::paper()
            },
            runs: 20,
        }
    }

    /// Small budgets and 3 runs: a smoke test of the whole pipeline.
    pub fn quick(seed: u64) -> Self {
        Self {
            quick: true,
            rbf_population: Some(8),
            rbf_iterations: Some(4),
            bp_epochs: Some(60),
            bench: BenchConfig {
                iterations: 100,
                runs: 3,
                seed,
                ..BenchConfig::default()
            },
            planner: OptimizerSpec {
                population: 12,
                iterations: 15,
                polish: false,
                ..OptimizerSpec::default()
            },
            runs: 3,
            ..Self::full(seed)
        }
    }
}

/// One row of Table 2.
#[derive(Debug, Clone, Serialize)]
pub struct IdentifierRow {
    pub method: Method,
    pub train: Errors,
    pub validation: Errors,
    pub test: Errors,
    pub training_time_s: f64,
}

/// One row of Table 3 (one method on one task, over the runs).
#[derive(Debug, Clone, Serialize)]
pub struct PlannerRow {
    pub method: String,
    pub runs: usize,
    pub mean_solve_time_s: f64,
    pub mean_move_time_s: f64,
    pub predicted_mean_j: f64,
    pub predicted_lowest_j: f64,
    pub true_mean_j: f64,
    pub true_lowest_j: f64,
    /// Every run's trajectory respects every limit on the true robot.
    pub within_limits: bool,
}

/// Table 3 for one task.
#[derive(Debug, Clone, Serialize)]
pub struct TaskResult {
    pub task: Task,
    pub rows: Vec<PlannerRow>,
}

/// Everything the reproduction measured.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub config: Config,
    pub dataset: DatasetSummary,
    pub table2: Vec<IdentifierRow>,
    pub figure2: BenchReport,
    pub table3: Vec<TaskResult>,
    /// The quartic against degrees 6, 8 and 10 on the tasks (true dynamics, true energy).
    pub families: families::FamilyComparison,
    pub total_time_s: f64,
    #[serde(skip)]
    pub figures: Vec<(String, String)>,
}

/// The methods of Table 3, in order.
pub const PLANNERS: [&str; 5] = ["IWOA-RBF", "WOA-RBF", "cubic", "quintic", "true optimum"];

struct Run {
    trajectory: Trajectory,
    solve_time_s: f64,
    predicted_j: f64,
    true_j: f64,
    within_limits: bool,
}

/// Runs the experiment; `progress` receives one line per step.
pub fn run(
    robot: &Robot,
    config: &Config,
    progress: &mut dyn FnMut(&str),
) -> Result<Report, ExperimentError> {
    let started = Instant::now();
    let truth = RigidBodyModel::new(robot).map_err(|e| ExperimentError::Other(e.to_string()))?;
    progress(&format!(
        "simulating {} samples every {} s",
        config.samples, config.period_s
    ));
    let data = dataset::simulate_robot(
        robot,
        &SimulationConfig {
            samples: config.samples,
            period: config.period_s,
            seed: config.seed,
            ..SimulationConfig::default()
        },
    )?;

    let mut table2 = Vec::new();
    let mut models = Vec::new();
    for method in [
        Method::IwoaRbf,
        Method::WoaRbf,
        Method::Bp,
        Method::Physical,
    ] {
        progress(&format!("training {method}"));
        let request = TrainingRequest {
            method: Some(method),
            preset: Preset::Default,
            seed: config.seed,
            population: config
                .rbf_population
                .filter(|_| matches!(method, Method::IwoaRbf | Method::WoaRbf)),
            iterations: match method {
                Method::IwoaRbf | Method::WoaRbf | Method::GreyBox => config.rbf_iterations,
                Method::Bp => config.bp_epochs,
                Method::Physical => None,
            },
            // The paper's experiment: its shuffled 0.8 / 0.1 / 0.1 split.
            split: Some(crate::identify::SplitKind::Random),
            ..TrainingRequest::default()
        };
        let doc = pipeline::train(robot, &data, &request, &mut |_| {}, None)?;
        table2.push(IdentifierRow {
            method,
            train: doc.metrics.train.clone(),
            validation: doc.metrics.validation.clone(),
            test: doc.metrics.test.clone(),
            training_time_s: doc.metrics.training_time_s,
        });
        models.push(doc);
    }
    let iwoa_model = &models[0];
    let woa_model = &models[1];

    progress("optimiser benchmark (Figure 2)");
    let figure2 =
        run_benchmark(&config.bench).map_err(|e| ExperimentError::Other(e.to_string()))?;
    let mut figures = vec![(
        "figure2.svg".to_owned(),
        plot::convergence_svg(&figure2).map_err(|e| ExperimentError::Other(e.to_string()))?,
    )];

    let power = PowerModel::new(robot, EnergyModel::Paper)
        .map_err(|e| ExperimentError::Other(e.to_string()))?;
    let score = |traj: &Trajectory,
                 model: &dyn InverseDynamics|
     -> Result<(f64, f64, bool), ExperimentError> {
        let predicted = planner::assess(robot, model, &power, traj)
            .map_err(|e| ExperimentError::Other(e.to_string()))?;
        let actual = planner::assess(robot, &truth, &power, traj)
            .map_err(|e| ExperimentError::Other(e.to_string()))?;
        Ok((predicted.energy_j, actual.energy_j, actual.within_limits))
    };

    let mut table3 = Vec::new();
    for (t, task) in TASKS.iter().enumerate() {
        progress(&format!(
            "planning {} ({} runs per method)",
            task.name, config.runs
        ));
        let mut runs: Vec<Vec<Run>> = (0..PLANNERS.len()).map(|_| Vec::new()).collect();
        for r in 0..config.runs {
            let seed = config.seed.wrapping_add(1000 * t as u64 + r as u64);
            let request = |algorithm: AlgorithmName, polish: bool| PlanRequest {
                start: task.start.to_vec(),
                goal: task.goal.to_vec(),
                duration: DurationSpec::Range(task.duration_range_s[0], task.duration_range_s[1]),
                energy_model: EnergyModel::Paper,
                optimizer: OptimizerSpec {
                    algorithm,
                    seed,
                    polish,
                    ..config.planner
                },
                sample_period_s: None,
                time_weight: 0.0,
                family: PolyFamily::paper(),
                control_period_s: None,
                // The paper plans from its identified models without a domain restriction.
                outside_model_domain: DomainPolicy::Allow,
            };
            let planned: [(&dyn InverseDynamics, AlgorithmName, bool, usize); 3] = [
                (iwoa_model, AlgorithmName::Iwoa, config.planner.polish, 0),
                (woa_model, AlgorithmName::Woa, config.planner.polish, 1),
                (&truth, AlgorithmName::Iwoa, true, 4),
            ];
            for (model, algorithm, polish, slot) in planned {
                let plan = planner::plan(robot, model, &request(algorithm, polish), None).map_err(
                    |source| ExperimentError::Plan {
                        task: task.name.into(),
                        method: PLANNERS[slot].into(),
                        source,
                    },
                )?;
                let trajectory = plan
                    .trajectory()
                    .map_err(|e| ExperimentError::Other(e.to_string()))?;
                let (predicted_j, true_j, within_limits) = score(&trajectory, model)?;
                runs[slot].push(Run {
                    trajectory,
                    solve_time_s: plan.solver.solve_time_s,
                    predicted_j,
                    true_j,
                    within_limits,
                });
            }
            // Baselines at the IWOA-RBF plan's move time, predicted by the IWOA-RBF model.
            let tf = runs[0]
                .last()
                .map(|r| r.trajectory.duration)
                .unwrap_or(task.duration_range_s[1]);
            for (slot, make) in [
                (2usize, Trajectory::cubic as fn(&[f64], &[f64], f64) -> _),
                (3, Trajectory::quintic),
            ] {
                let traj = make(&task.start, &task.goal, tf)
                    .map_err(|e| ExperimentError::Other(e.to_string()))?;
                let (predicted_j, true_j, within_limits) = score(&traj, iwoa_model)?;
                runs[slot].push(Run {
                    trajectory: traj,
                    solve_time_s: 0.0,
                    predicted_j,
                    true_j,
                    within_limits,
                });
            }
        }
        let rows = PLANNERS
            .iter()
            .zip(&runs)
            .map(|(name, rs)| summarise(name, rs))
            .collect();
        if t == 0 {
            figures.extend(joint5_figures(robot, &truth, &runs)?);
        }
        table3.push(TaskResult {
            task: task.clone(),
            rows,
        });
    }
    progress("comparing trajectory families on the tasks");
    let moves: Vec<families::Move> = TASKS
        .iter()
        .map(|t| families::Move {
            start: t.start.to_vec(),
            goal: t.goal.to_vec(),
            duration: DurationSpec::Range(t.duration_range_s[0], t.duration_range_s[1]),
        })
        .collect();
    let families = families::compare(
        robot,
        &truth,
        &truth,
        &moves,
        &[6, 8, 10],
        families::PlanSettings {
            energy_model: EnergyModel::Paper,
            optimizer: OptimizerSpec {
                seed: config.seed,
                ..config.planner
            },
            outside_model_domain: DomainPolicy::default(),
            rest_to_rest: RestToRest::Velocity,
        },
    )
    .map_err(|source| ExperimentError::Plan {
        task: "families".into(),
        method: "true dynamics".into(),
        source,
    })?;
    Ok(Report {
        config: config.clone(),
        dataset: data.summary(),
        table2,
        figure2,
        table3,
        families,
        total_time_s: started.elapsed().as_secs_f64(),
        figures,
    })
}

fn summarise(name: &str, runs: &[Run]) -> PlannerRow {
    let n = runs.len().max(1) as f64;
    let mean = |f: fn(&Run) -> f64| runs.iter().map(f).sum::<f64>() / n;
    let lowest = |f: fn(&Run) -> f64| runs.iter().map(f).fold(f64::INFINITY, f64::min);
    PlannerRow {
        method: name.to_owned(),
        runs: runs.len(),
        mean_solve_time_s: mean(|r| r.solve_time_s),
        mean_move_time_s: mean(|r| r.trajectory.duration),
        predicted_mean_j: mean(|r| r.predicted_j),
        predicted_lowest_j: lowest(|r| r.predicted_j),
        true_mean_j: mean(|r| r.true_j),
        true_lowest_j: lowest(|r| r.true_j),
        within_limits: runs.iter().all(|r| r.within_limits),
    }
}

/// Figures 5-7 (and the torque): joint 5 over time for the run of lowest true energy per method.
fn joint5_figures(
    robot: &Robot,
    truth: &RigidBodyModel,
    runs: &[Vec<Run>],
) -> Result<Vec<(String, String)>, ExperimentError> {
    let joint = 4;
    let names = [
        "position q5 (rad)",
        "velocity qd5 (rad/s)",
        "acceleration qdd5 (rad/s^2)",
        "torque tau5 (N*m)",
    ];
    let files = [
        "figure5-position.svg",
        "figure6-velocity.svg",
        "figure7-acceleration.svg",
        "figure7b-torque.svg",
    ];
    let n = robot.dof();
    let mut series: Vec<Vec<Series>> = vec![Vec::new(); 4];
    for (name, rs) in PLANNERS.iter().zip(runs) {
        let Some(best) = rs.iter().min_by(|a, b| a.true_j.total_cmp(&b.true_j)) else {
            continue;
        };
        let traj = &best.trajectory;
        let mut pts: Vec<Vec<(f64, f64)>> = vec![Vec::new(); 4];
        let (mut q, mut qd, mut qdd, mut tau) =
            (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for s in 0..=300 {
            let t = traj.duration * s as f64 / 300.0;
            if traj.eval(t, &mut q, &mut qd, &mut qdd).is_err() {
                continue;
            }
            truth.inverse_dynamics(&q, &qd, &qdd, &mut tau);
            for (k, v) in [q[joint], qd[joint], qdd[joint], tau[joint]]
                .into_iter()
                .enumerate()
            {
                pts[k].push((t, v));
            }
        }
        for (k, p) in pts.into_iter().enumerate() {
            series[k].push(Series {
                label: (*name).to_owned(),
                points: p,
            });
        }
    }
    let mut out = Vec::new();
    for k in 0..4 {
        let panel = Panel {
            title: format!(
                "Joint 5 {} (task T1, best run per method)",
                names[k].split(' ').next().unwrap_or("")
            ),
            x_label: "t (s)".into(),
            y_label: names[k].into(),
            series: std::mem::take(&mut series[k]),
        };
        let svg = plot::panels_svg(&format!("Joint 5 {}", names[k]), &[panel], 1)
            .map_err(|e| ExperimentError::Other(e.to_string()))?;
        out.push((files[k].to_owned(), svg));
    }
    Ok(out)
}

fn pct(e: &Errors) -> String {
    e.relative
        .map(|r| format!("{:.3} %", 100.0 * r))
        .unwrap_or_else(|| "-".into())
}

/// The report as Markdown: every table with the paper's figures beside ours.
pub fn render_markdown(report: &Report) -> String {
    let c = &report.config;
    let mut md = String::new();
    md += "# Reproduction of the paper's experiment\n\n";
    md += &format!(
        "Mode: {}. Seed {}. Total time {:.1} s on this machine.\n\n",
        if c.quick {
            "quick (small budgets, a smoke test: figures are not meaningful)"
        } else {
            "full"
        },
        c.seed,
        report.total_time_s
    );
    md += &format!(
        "Reference robot `food-robot-6dof` (the paper's D-H table, our inertial, friction and drive values). \
         Dataset: {} simulated samples every {} s (excitation by finite Fourier series, noise-free), split 0.8 / 0.1 / 0.1.\n\n",
        report.dataset.samples, c.period_s
    );
    md += "## Table 2: identification (torque RMSE, N*m; relative = RMSE / torque standard deviation)\n\n";
    md += "| method | train | validation | test | test relative | training time (s) |\n|---|---|---|---|---|---|\n";
    for r in &report.table2 {
        md += &format!(
            "| {} | {:.4e} | {:.4e} | {:.4e} | {} | {:.2} |\n",
            r.method,
            r.train.rmse,
            r.validation.rmse,
            r.test.rmse,
            pct(&r.test),
            r.training_time_s
        );
    }
    md += "\nThe paper's Table 2 (its robot, its data): BP 0.0123 / 0.0235 / 0.219; SAPSO-RBF 1.134e-2 / 3.412e-2 / 2.886e-2; \
           IWOA-RBF 2.134e-3 / 1.783e-3 / 1.063e-3 N*m. Their torque scale is not given, so only the ranking is comparable.\n\n";
    md += "## Figure 2: optimiser convergence\n\n![Figure 2](figure2.svg)\n\n```text\n";
    md += &report.figure2.to_text();
    md += "```\n\nThe paper reports IWOA converging best on both functions.\n\n";
    md += &format!(
        "## Table 3: planning ({} runs per method, Q = {}, Tmax = {}, mu = {}; energies in J, paper model `sum (U D / K) |tau|`)\n\n",
        c.runs, c.planner.population, c.planner.iterations, c.planner.mu
    );
    md += "Predicted = under the model the plan was made with (IWOA-RBF model for the baselines); true = measured on the simulator.\n\n";
    for t in &report.table3 {
        md += &format!(
            "### {}: start {:?}, goal {:?} rad, move time in [{}, {}] s\n\n",
            t.task.name,
            t.task.start,
            t.task.goal,
            t.task.duration_range_s[0],
            t.task.duration_range_s[1]
        );
        md += "| method | solve time (s) | mean move time (s) | predicted mean | predicted lowest | true mean | true lowest | limits respected |\n|---|---|---|---|---|---|---|---|\n";
        for r in &t.rows {
            md += &format!(
                "| {} | {:.3} | {:.3} | {:.1} | {:.1} | {:.1} | {:.1} | {} |\n",
                r.method,
                r.mean_solve_time_s,
                r.mean_move_time_s,
                r.predicted_mean_j,
                r.predicted_lowest_j,
                r.true_mean_j,
                r.true_lowest_j,
                if r.within_limits { "yes" } else { "no" }
            );
        }
        md += "\n";
    }
    md += "The paper's Table 3: IWOA-RBF 34.6 s solve, 27.1 s move, 2134.6 J mean, 2017.5 J lowest; \
           WOA-RBF 18.2 / 31.6 / 2755.3 / 2633.8; their ref. 6 37.8 / 30.4 / 2511.2 / 2217.4.\n\n";
    md += "## Beyond the paper: richer trajectory families on the tasks\n\n";
    md += "The quartic optimum against degree-6, -8 and -10 polynomials with the same boundary \
           conditions (true dynamics; moves in task order, free duration as in Table 3).\n\n";
    md += &families::render_markdown(&report.families);
    md += "\n";
    md += "## Figures 5-7: joint 5 on task T1\n\n";
    for (name, _) in report.figures.iter().skip(1) {
        md += &format!("![{name}]({name})\n");
    }
    md += "\n## Reading\n\n";
    md += &reading(report);
    md
}

/// A short, honest reading generated from the numbers.
fn reading(report: &Report) -> String {
    let mut out = String::new();
    let find = |m: Method| report.table2.iter().find(|r| r.method == m);
    if let (Some(i), Some(w), Some(b), Some(p)) = (
        find(Method::IwoaRbf),
        find(Method::WoaRbf),
        find(Method::Bp),
        find(Method::Physical),
    ) {
        let beats = |a: &IdentifierRow, b: &IdentifierRow| a.test.rmse < b.test.rmse;
        out += &format!(
            "- Identification: IWOA-RBF test RMSE {:.3e} N*m ({}); it {} WOA-RBF ({:.3e}) and {} BP ({:.3e}), as the paper claims where it does. \
             The classical physical model ({:.1e} N*m) recovers the noise-free torques almost exactly: with known kinematics, linear-in-parameters \
             identification is the bar any black-box model must be measured against.\n",
            i.test.rmse,
            pct(&i.test),
            if beats(i, w) {
                "beats"
            } else {
                "does not beat"
            },
            w.test.rmse,
            if beats(i, b) {
                "beats"
            } else {
                "does not beat"
            },
            b.test.rmse,
            p.test.rmse,
        );
    }
    let entries = &report.figure2.entries;
    for f in ["sphere", "griewank"] {
        let mean = |label: &str| {
            entries
                .iter()
                .find(|e| {
                    e.algorithm == label && format!("{:?}", e.function).eq_ignore_ascii_case(f)
                })
                .map(|e| e.mean)
        };
        if let (Some(iwoa), Some(woa)) = (mean("IWOA"), mean("WOA")) {
            out += &format!(
                "- Figure 2, {f}: IWOA mean {iwoa:.3e} vs WOA {woa:.3e}: IWOA is {} here.\n",
                if iwoa <= woa {
                    "no worse than WOA, as the paper reports"
                } else {
                    "worse than WOA, unlike the paper"
                }
            );
        }
    }
    for t in &report.table3 {
        let row = |name: &str| t.rows.iter().find(|r| r.method == name);
        if let (Some(i), Some(c), Some(o)) = (row("IWOA-RBF"), row("cubic"), row("true optimum")) {
            out += &format!(
                "- {}: IWOA-RBF plans use {:.1} J on the real robot on average ({:+.1} % vs the cubic at the same move time, {:+.1} % vs the true optimum); \
                 the model predicted {:.1} J.\n",
                t.task.name,
                i.true_mean_j,
                100.0 * (i.true_mean_j - c.true_mean_j) / c.true_mean_j,
                100.0 * (i.true_mean_j - o.true_mean_j) / o.true_mean_j,
                i.predicted_mean_j
            );
        }
    }
    out
}
