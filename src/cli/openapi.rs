//! `jouleplan openapi`: prints the service's OpenAPI document.

use std::path::PathBuf;

use clap::Args;

use super::{CliError, io};

/// Prints the OpenAPI 3.1 document of the HTTP API (the one served at `/openapi.json`).
///
/// Regenerate the checked-in copy with `jouleplan openapi > openapi/openapi.json`.
#[derive(Debug, Args)]
pub struct OpenapiArgs {
    /// Write to this file instead of stdout.
    #[arg(long, short, value_name = "FILE")]
    output: Option<PathBuf>,
}

pub fn run(args: &OpenapiArgs) -> Result<(), CliError> {
    io::write_output(args.output.as_deref(), &crate::service::openapi_json())
}
