//! The `jouleplan` binary: see `jouleplan --help`.

fn main() -> std::process::ExitCode {
    jouleplan::cli::main()
}
