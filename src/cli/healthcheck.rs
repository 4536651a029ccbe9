//! `jouleplan healthcheck`: asks a running service whether it is alive (for container
//! `HEALTHCHECK`s, where no curl is installed).

use std::io::{Read, Write};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, TcpStream};
use std::time::Duration;

use clap::Args;

use super::CliError;

/// Sends `GET /healthz` to a service and exits 0 if it answers 200, 1 otherwise.
#[derive(Debug, Args)]
pub struct HealthcheckArgs {
    /// The service's address (an unspecified address such as 0.0.0.0 means this machine).
    #[arg(long, env = "JOULEPLAN_ADDR", default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 3.0)]
    timeout: f64,
}

pub fn run(args: &HealthcheckArgs) -> Result<(), CliError> {
    let timeout = Duration::try_from_secs_f64(args.timeout)
        .ok()
        .filter(|t| !t.is_zero())
        .ok_or_else(|| CliError::input("--timeout must be a positive number of seconds"))?;
    let mut addr = args.addr;
    if addr.ip().is_unspecified() {
        addr.set_ip(match addr.ip() {
            IpAddr::V4(_) => IpAddr::V4(Ipv4Addr::LOCALHOST),
            IpAddr::V6(_) => IpAddr::V6(Ipv6Addr::LOCALHOST),
        });
    }
    let status = get_status(addr, "/healthz", timeout)
        .map_err(|e| CliError::other(format!("{addr}: {e}")))?;
    if status == 200 {
        println!("ok");
        Ok(())
    } else {
        Err(CliError::other(format!(
            "{addr}: /healthz answered {status}"
        )))
    }
}

/// A minimal HTTP/1.1 GET returning the status code.
fn get_status(addr: SocketAddr, path: &str, timeout: Duration) -> std::io::Result<u16> {
    let mut stream = TcpStream::connect_timeout(&addr, timeout)?;
    stream.set_read_timeout(Some(timeout))?;
    stream.set_write_timeout(Some(timeout))?;
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )?;
    let mut head = [0u8; 64];
    let mut len = 0;
    while len < 12 {
        let n = stream.read(&mut head[len..])?;
        if n == 0 {
            break;
        }
        len += n;
    }
    let line = String::from_utf8_lossy(&head[..len]);
    line.split(' ')
        .nth(1)
        .and_then(|code| code.parse().ok())
        .ok_or_else(|| std::io::Error::other(format!("not an HTTP answer: {line:?}")))
}
