//! File and stream helpers shared by the commands.

use std::fs;
use std::io::Write;
use std::path::Path;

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
