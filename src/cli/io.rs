//! File and stream helpers shared by the commands.

use std::fs;
use std::io::{BufRead, BufWriter, Write};
use std::path::Path;

use serde::Deserialize;

use super::CliError;
use crate::robot::Robot;

/// Reads a file, naming it in the error.
pub fn read_text(path: &Path) -> Result<String, CliError> {
    fs::read_to_string(path)
        .map_err(|e| CliError::input(format!("cannot read {}: {e}", path.display())))
}

/// Loads and validates a robot description.
pub fn load_robot(path: &Path) -> Result<Robot, CliError> {
    let text = read_text(path)?;
    Robot::from_json(&text).map_err(|e| CliError::input(format!("{}: {e}", path.display())))
}

/// Writes `text` to `path`, or to stdout when `path` is `None` or `-`.
pub fn write_output(path: Option<&Path>, text: &str) -> Result<(), CliError> {
    match path {
        Some(p) if p != Path::new("-") => fs::write(p, text)
            .map_err(|e| CliError::other(format!("cannot write {}: {e}", p.display()))),
        _ => {
            let mut out = std::io::stdout().lock();
            match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
                // A reader that stopped early (`| head`) is not an error.
                Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
                    Err(CliError::other(format!("cannot write to stdout: {e}")))
                }
                _ => Ok(()),
            }
        }
    }
}

/// One input line of `jouleplan dynamics` and `jouleplan predict`: a state (rad, rad/s,
/// rad/s^2). Extra `t` and `tau` fields are accepted and ignored, so the output of `jouleplan
/// simulate --format jsonl` can be piped in.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateLine {
    pub q: Vec<f64>,
    pub qd: Vec<f64>,
    pub qdd: Vec<f64>,
    #[serde(default, rename = "t")]
    _t: Option<f64>,
    #[serde(default, rename = "tau")]
    _tau: Option<Vec<f64>>,
}

/// Reads one state of `n` joints per line from stdin and writes `answer`'s JSON for it as one
/// line on stdout. Blank lines are skipped; the first bad line (not JSON, a vector not of `n`
/// entries, a value not finite) stops with an error naming the line and the field, and
/// `owner` (`"the robot"`, `"the model"`) in a length mismatch.
pub fn answer_state_lines(
    n: usize,
    owner: &str,
    mut answer: impl FnMut(&StateLine) -> serde_json::Value,
) -> Result<(), CliError> {
    let write_error = |e: std::io::Error| CliError::other(format!("cannot write to stdout: {e}"));
    let mut out = BufWriter::new(std::io::stdout().lock());
    for (index, line) in std::io::stdin().lock().lines().enumerate() {
        let number = index + 1;
        let line =
            line.map_err(|e| CliError::other(format!("line {number}: cannot read stdin: {e}")))?;
        if line.trim().is_empty() {
            continue;
        }
        let state: StateLine = serde_json::from_str(&line)
            .map_err(|e| CliError::input(format!("line {number}: {e}")))?;
        for (name, v) in [("q", &state.q), ("qd", &state.qd), ("qdd", &state.qdd)] {
            if v.len() != n {
                return Err(CliError::input(format!(
                    "line {number}: {name} has {} entries, {owner} has {n} joints",
                    v.len()
                )));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(CliError::input(format!(
                    "line {number}: {name}[{i}] is not finite"
                )));
            }
        }
        writeln!(out, "{}", answer(&state)).map_err(write_error)?;
    }
    out.flush().map_err(write_error)
}
