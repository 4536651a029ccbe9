//! `jouleplan simulate`: an identification dataset from a robot's known dynamics.

use std::fmt::Write as _;
use std::path::PathBuf;

use clap::{Args, ValueEnum};

use super::{CliError, io};
use crate::dataset::{self, Dataset, SimulationConfig};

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
    #[arg(long, default_value_t = 2000)]
    samples: usize,
    /// Sampling period, s.
    #[arg(long, default_value_t = 0.25)]
    period: f64,
    /// Harmonics of the excitation per joint.
    #[arg(long, default_value_t = 5)]
    harmonics: usize,
    /// Standard deviation of Gaussian torque noise, N*m.
    #[arg(long, default_value_t = 0.0, value_name = "SIGMA")]
    noise_tau: f64,
    /// Standard deviation of Gaussian noise on the recorded positions, rad.
    #[arg(long, default_value_t = 0.0, value_name = "SIGMA")]
    noise_q: f64,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output format (default: from the output file's extension, `.json` or `.jsonl`, else CSV).
    #[arg(long, value_enum)]
    format: Option<SimFormat>,
    /// Output file (default: stdout).
    #[arg(short = 'o', long, value_name = "FILE")]
    output: Option<PathBuf>,
}

pub fn run(args: &SimulateArgs) -> Result<(), CliError> {
    let robot = io::load_robot(&args.robot)?;
    let config = SimulationConfig {
        samples: args.samples,
        period: args.period,
        harmonics: args.harmonics,
        noise_tau: args.noise_tau,
        noise_q: args.noise_q,
        seed: args.seed,
        ..SimulationConfig::default()
    };
    let data = dataset::simulate_robot(&robot, &config).map_err(CliError::input)?;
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

    use super::*;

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
