//! `jouleplan simulate`: an identification dataset from a robot's known dynamics.

use std::fmt::Write as _;
use std::path::PathBuf;

use clap::{Args, ValueEnum};

use super::{CliError, io};
use crate::dataset::{self, CycleConfig, Dataset, SimulationConfig};

/// Output format of `simulate`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum SimFormat {
    /// Header `t,q1..qN,qd1..qdN,qdd1..qdN,tau1..tauN`, one sample per row.
    Csv,
    /// `{"samples": [{"t", "q", "qd", "qdd", "tau"}, ...]}`.
    Json,
    /// One JSON object per sample per line (pipe into `jouleplan dynamics`).
    Jsonl,
}

/// Simulates the paper's identification experiment on a robot with known dynamics.
///
/// Each joint follows a finite Fourier series (Swevers et al. 1997) kept inside its position
/// limits and velocity/acceleration ratings; torques come from the ground-truth Newton-Euler
/// model with armature and friction. Sampled every `--period` seconds; Gaussian noise can be
/// added to the recorded torques and positions. The same seed gives the same dataset.
#[derive(Debug, Args)]
#[command(
    after_help = "Example:\n  jouleplan simulate --robot fixtures/robots/food-robot-6dof.json --samples 2000 --seed 7 -o data.csv"
)]
pub struct SimulateArgs {
    /// Robot description (JSON) with known_dynamics.
    #[arg(long, value_name = "FILE")]
    robot: PathBuf,
    /// Number of samples.
    #[arg(long, default_value_t = SimulationConfig::default().samples)]
    samples: usize,
    /// Sampling period, s.
    #[arg(long, default_value_t = SimulationConfig::default().period)]
    period: f64,
    /// Harmonics of the excitation per joint.
    #[arg(long, default_value_t = SimulationConfig::default().harmonics)]
    harmonics: usize,
    /// Standard deviation of Gaussian torque noise, N*m.
    #[arg(long, default_value_t = SimulationConfig::default().noise_tau, value_name = "SIGMA")]
    noise_tau: f64,
    /// Standard deviation of Gaussian noise on the recorded positions, rad.
    #[arg(long, default_value_t = SimulationConfig::default().noise_q, value_name = "SIGMA")]
    noise_q: f64,
    /// Seed of every random choice.
    #[arg(long, default_value_t = SimulationConfig::default().seed)]
    seed: u64,
    /// Base period of the excitation, s (joint 1's; the others in fixed ratios), whatever the
    /// record's length. Default: a whole number of periods in the record (so a short record
    /// barely moves); e.g. `--samples 2500 --period 0.004 --base-period 10` is a 10 s log that
    /// moves every joint through its range.
    #[arg(long, value_name = "SECONDS")]
    base_period: Option<f64>,
    /// Share of every position range and rating the excitation may use, in (0, 1]: 1 reaches
    /// each joint's limits and ratings, the default keeps a tenth of each in reserve.
    #[arg(long, default_value_t = SimulationConfig::default().safety, value_name = "KAPPA")]
    safety: f64,
    /// Record qd and qdd estimated from the (noisy) recorded positions, as a logger does,
    /// instead of the exact ones.
    #[arg(long)]
    estimate_derivatives: bool,
    /// With --estimate-derivatives: half-width in samples of a Savitzky-Golay (local quadratic)
    /// estimate; 0 = three-point finite differences of the raw positions.
    #[arg(long, default_value_t = SimulationConfig::default().derivative_window, value_name = "SAMPLES")]
    derivative_window: usize,
    /// Unmodelled Stribeck friction added to every joint's torque, N*m (the break-away excess
    /// over Coulomb friction, `S exp(-(qd/vs)^2) sign(qd)`).
    #[arg(long, default_value_t = SimulationConfig::default().stribeck, value_name = "N*m")]
    stribeck: f64,
    /// Velocity over which the Stribeck excess decays, rad/s.
    #[arg(long, default_value_t = SimulationConfig::default().stribeck_velocity, value_name = "RAD/S")]
    stribeck_velocity: f64,
    /// A production-like log instead of the Fourier excitation: the robot repeats a cycle of
    /// cubic moves between taught points, with dwells and per-visit jitter.
    #[arg(long)]
    cycle: bool,
    /// Taught points of --cycle.
    #[arg(long, default_value_t = CycleConfig::default().points, value_name = "N")]
    cycle_points: usize,
    /// Move durations of --cycle, s: shortest,longest (lengthened to respect the ratings;
    /// the default is `CycleConfig::default()`'s, a test holds them equal).
    #[arg(long, default_value = "1.5,2.5", value_name = "MIN,MAX", value_parser = parse_pair)]
    cycle_move: (f64, f64),
    /// Dwell durations of --cycle, s: shortest,longest (as for --cycle-move).
    #[arg(long, default_value = "0.2,1.0", value_name = "MIN,MAX", value_parser = parse_pair)]
    cycle_dwell: (f64, f64),
    /// Per-visit jitter of --cycle (standard deviation per joint), rad.
    #[arg(long, default_value_t = CycleConfig::default().jitter, value_name = "RAD")]
    cycle_jitter: f64,
    /// Output format (default: from the output file's extension, `.json` or `.jsonl`, else CSV).
    #[arg(long, value_enum)]
    format: Option<SimFormat>,
    /// Output file (default: stdout).
    #[arg(short = 'o', long, value_name = "FILE")]
    output: Option<PathBuf>,
}

pub fn run(args: &SimulateArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let data = dataset::simulate_robot(&robot, &config(args)).map_err(CliError::input)?;
    let format = args
        .format
        .unwrap_or_else(|| format_for(args.output.as_deref()));
    let text = match format {
        SimFormat::Csv => dataset::to_csv(&data),
        SimFormat::Json => dataset::to_json(&data),
        SimFormat::Jsonl => to_json_lines(&data),
    };
    io::write_output(args.output.as_deref(), &text)
}

/// The simulation the arguments ask for.
fn config(args: &SimulateArgs) -> SimulationConfig {
    SimulationConfig {
        samples: args.samples,
        period: args.period,
        harmonics: args.harmonics,
        noise_tau: args.noise_tau,
        noise_q: args.noise_q,
        seed: args.seed,
        base_period: args.base_period,
        safety: args.safety,
        estimate_derivatives: args.estimate_derivatives,
        derivative_window: args.derivative_window,
        stribeck: args.stribeck,
        stribeck_velocity: args.stribeck_velocity,
        cycle: args.cycle.then_some(CycleConfig {
            points: args.cycle_points,
            move_min: args.cycle_move.0,
            move_max: args.cycle_move.1,
            dwell_min: args.cycle_dwell.0,
            dwell_max: args.cycle_dwell.1,
            jitter: args.cycle_jitter,
        }),
        ..SimulationConfig::default()
    }
}

/// `MIN,MAX`, two finite numbers.
fn parse_pair(s: &str) -> Result<(f64, f64), String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [a, b] = parts.as_slice() else {
        return Err(format!("expected MIN,MAX, got {s:?}"));
    };
    let num = |v: &str| {
        v.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("{v:?} is not a finite number"))
    };
    Ok((num(a)?, num(b)?))
}

/// The format an output path's extension names: `train` reads a dataset by its extension, so
/// `-o data.json` must write JSON.
fn format_for(path: Option<&std::path::Path>) -> SimFormat {
    match path.and_then(|p| p.extension()).and_then(|e| e.to_str()) {
        Some(e) if e.eq_ignore_ascii_case("json") => SimFormat::Json,
        Some(e) if e.eq_ignore_ascii_case("jsonl") => SimFormat::Jsonl,
        _ => SimFormat::Csv,
    }
}

fn to_json_lines(data: &Dataset) -> String {
    let mut out = String::new();
    for i in 0..data.len() {
        let line = serde_json::json!({
            "t": data.t()[i],
            "q": data.q(i),
            "qd": data.qd(i),
            "qdd": data.qdd(i),
            "tau": data.tau(i),
        });
        let _ = writeln!(out, "{line}");
    }
    out
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: SimulateArgs,
    }

    /// Every flag left out is the library's default, `--cycle` included.
    #[test]
    fn the_flags_defaults_are_the_librarys() {
        let parse = |extra: &[&str]| {
            let mut argv = vec!["simulate", "--robot", "r.json"];
            argv.extend_from_slice(extra);
            config(&Cli::try_parse_from(argv).unwrap().args)
        };
        assert_eq!(parse(&[]), SimulationConfig::default());
        assert_eq!(
            parse(&["--cycle"]),
            SimulationConfig {
                cycle: Some(CycleConfig::default()),
                ..SimulationConfig::default()
            }
        );
    }

    #[test]
    fn the_output_extension_picks_the_format() {
        assert!(matches!(format_for(None), SimFormat::Csv));
        assert!(matches!(
            format_for(Some(Path::new("d.csv"))),
            SimFormat::Csv
        ));
        assert!(matches!(
            format_for(Some(Path::new("d.JSON"))),
            SimFormat::Json
        ));
        assert!(matches!(
            format_for(Some(Path::new("d.jsonl"))),
            SimFormat::Jsonl
        ));
        assert!(matches!(
            format_for(Some(Path::new("data"))),
            SimFormat::Csv
        ));
    }
}
