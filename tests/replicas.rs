//! Two `jouleplan serve` processes on one PostgreSQL database (issue 19): what one replica
//! stores the other serves, a model activated through one is what the other plans with, and a
//! training job whose replica is killed with SIGKILL is taken
//! over by the other once its lease expires, finished there and stored once.
//!
//! Needs the PostgreSQL server of the tests (`JOULEPLAN_TEST_POSTGRES`, by default the local
//! one; `skip` skips this test); works in a scratch database of its own and drops it.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Child, Command, Stdio};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use jouleplan::store::scratch::{self, ScratchDatabase};
use serde_json::{Value, json};

const CSV: &str = include_str!("../fixtures/datasets/food-robot-6dof-200.csv");

/// The lease the replicas take: short, so the takeover comes soon.
const LEASE_S: u64 = 2;

/// A `jouleplan serve` child process; killed when dropped.
struct Replica {
    child: Child,
    addr: SocketAddr,
    log: Option<JoinHandle<Vec<String>>>,
}

impl Replica {
    fn start(db: &str) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_jouleplan"))
            .args(["serve", "--addr", "127.0.0.1:0", "--db", db])
            .args(["--job-lease", &format!("{LEASE_S}s")])
            .args(["--train-workers", "1", "--plan-workers", "1"])
            .env("JOULEPLAN_LOG_FORMAT", "json")
            .env("RUST_LOG", "info")
            .env_remove("JOULEPLAN_API_KEYS")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let addr: SocketAddr = loop {
            let line = lines
                .next()
                .expect("the replica ended before listening")
                .unwrap();
            let Ok(event) = serde_json::from_str::<Value>(&line) else {
                continue;
            };
            if event["message"]
                .as_str()
                .is_some_and(|m| m.starts_with("listening"))
                && let Some(addr) = event["addr"].as_str()
            {
                break addr.parse().unwrap();
            }
        };
        // Keep draining the log so the child never blocks on a full pipe.
        let log = std::thread::spawn(move || lines.map_while(Result::ok).collect());
        Self {
            child,
            addr,
            log: Some(log),
        }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn call(&self, method: &str, path: &str, body: Option<(&str, &str)>) -> (u16, Value) {
        http(self.addr, method, path, body)
    }

    fn json(&self, method: &str, path: &str, body: &Value) -> (u16, Value) {
        self.call(method, path, Some(("application/json", &body.to_string())))
    }

    fn kill(mut self) -> Vec<String> {
        let _ = self.child.kill(); // SIGKILL
        let _ = self.child.wait();
        self.log
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One HTTP/1.1 request on a fresh connection; the status and the JSON body (`Null` if none).
fn http(addr: SocketAddr, method: &str, path: &str, body: Option<(&str, &str)>) -> (u16, Value) {
    let mut stream = TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(60)))
        .unwrap();
    let (content_type, body) = body.unwrap_or(("application/json", ""));
    write!(
        stream,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\
         Content-Type: {content_type}\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).unwrap();
    let status = response
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("not an HTTP response: {response:?}"));
    let body = response
        .split_once("\r\n\r\n")
        .map(|(_, b)| b)
        .unwrap_or_default();
    (status, serde_json::from_str(body).unwrap_or(Value::Null))
}

/// Polls `f` every 50 ms until it returns something, at most `timeout`.
fn wait_until<T>(timeout: Duration, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn model_versions(replica: &Replica, robot: &str) -> Vec<i64> {
    let (status, body) = replica.call("GET", &format!("/v1/robots/{robot}/models"), None);
    assert_eq!(status, 200, "{body}");
    body["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["version"].as_i64().unwrap())
        .collect()
}

#[test]
fn two_replicas_share_everything_and_a_killed_replicas_job_is_finished_by_the_other() {
    let Some(server) = scratch::test_server() else {
        eprintln!("skipped: JOULEPLAN_TEST_POSTGRES=skip");
        return;
    };
    let db = ScratchDatabase::create(&server).unwrap();
    // Both start at once: migrations and seeding run once, under the advisory lock.
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| Replica::start(db.url()));
        let b = s.spawn(|| Replica::start(db.url()));
        (a.join().unwrap(), b.join().unwrap())
    });

    // A robot registered through A is planned through B, and B's plan is read through A.
    let (status, reference) = a.call("GET", "/v1/robots/food-robot-6dof", None);
    assert_eq!(status, 200, "{reference}");
    let (status, created) = a.json(
        "POST",
        "/v1/robots",
        &json!({"id": "line-2", "robot": reference["robot"]}),
    );
    assert_eq!(status, 201, "{created}");
    let plan = json!({
        "start": [0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
        "goal": [1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
        "duration_s": 3.0,
        "dynamics": "known",
        "optimizer": {"population": 8, "iterations": 5},
    });
    let (status, planned) = b.json("POST", "/v1/robots/line-2/plans", &plan);
    assert_eq!(status, 200, "{planned}");
    let plan_id = planned["id"].as_str().unwrap();
    let (status, read) = a.call("GET", &format!("/v1/robots/line-2/plans/{plan_id}"), None);
    assert_eq!(status, 200, "{read}");
    assert_eq!(read["energy_j"], planned["energy_j"]);

    // A model trained through A, then activated through A, is used by B's next plan.
    let (status, accepted) = a.call(
        "POST",
        "/v1/robots/food-robot-6dof/datasets?method=physical&seed=1",
        Some(("text/csv", CSV)),
    );
    assert_eq!(status, 202, "{accepted}");
    let physical = format!("/v1/jobs/{}", accepted["id"].as_str().unwrap());
    let trained = wait_until(Duration::from_secs(60), "the physical model", || {
        let (_, job) = b.call("GET", &physical, None);
        (job["status"] == "succeeded").then_some(job)
    });
    let version = trained["result"]["model_version"].as_i64().unwrap();
    assert!(version > 1, "{trained}");
    let with_model = json!({
        "start": [0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
        "goal": [1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
        "duration_s": 3.0,
        "optimizer": {"population": 8, "iterations": 5},
    });
    let (status, planned) = b.json("POST", "/v1/robots/food-robot-6dof/plans", &with_model);
    assert_eq!(status, 200, "{planned}");
    assert_eq!(planned["model_version"], version);
    let (status, active) = a.call("POST", "/v1/robots/food-robot-6dof/models/1/activate", None);
    assert_eq!(status, 200, "{active}");
    let (status, planned) = b.json("POST", "/v1/robots/food-robot-6dof/plans", &with_model);
    assert_eq!(status, 200, "{planned}");
    assert_eq!(
        planned["model_version"], 1,
        "B planned with a stale active model"
    );

    // A training job uploaded through A: long enough to be killed while it runs (its time
    // budget ends it, succeeded, a few seconds after it starts on the survivor).
    let models_before = model_versions(&a, "food-robot-6dof");
    let (status, accepted) = a.call(
        "POST",
        "/v1/robots/food-robot-6dof/datasets?method=iwoa-rbf&population=4&iterations=100000\
         &time_budget_s=3&seed=3",
        Some(("text/csv", CSV)),
    );
    assert_eq!(status, 202, "{accepted}");
    let job_id = accepted["job"]["id"]
        .as_str()
        .or_else(|| accepted["id"].as_str())
        .unwrap()
        .to_owned();
    let job_path = format!("/v1/jobs/{job_id}");
    let running = wait_until(Duration::from_secs(30), "the job to start", || {
        let (_, job) = b.call("GET", &job_path, None);
        (job["status"] == "running").then_some(job)
    });
    assert_eq!(running["attempt"], 1, "{running}");
    let runner = running["runner"].as_str().unwrap().to_owned();
    let holder_pid: u32 = runner.split(':').nth(1).unwrap().parse().unwrap();
    let (victim, survivor) = if holder_pid == a.pid() {
        (a, b)
    } else {
        assert_eq!(holder_pid, b.pid(), "runner {runner} is neither replica");
        (b, a)
    };
    // Let it train a little, then kill its replica without a chance to clean up.
    std::thread::sleep(Duration::from_millis(500));
    let killed = Instant::now();
    let victim_log = victim.kill();
    assert!(
        victim_log.iter().any(|l| l.contains("job started")),
        "the victim's log does not show the job: {victim_log:#?}"
    );

    // The survivor takes it over once the lease has expired, and finishes it.
    let restarted = wait_until(Duration::from_secs(60), "the takeover", || {
        let (_, job) = survivor.call("GET", &job_path, None);
        (job["attempt"].as_i64() == Some(2)).then_some(job)
    });
    let takeover = killed.elapsed();
    assert_eq!(
        restarted["runner"].as_str().unwrap().split(':').nth(1),
        Some(survivor.pid().to_string().as_str()),
        "{restarted}"
    );
    let ended = wait_until(Duration::from_secs(120), "the job to end", || {
        let (_, job) = survivor.call("GET", &job_path, None);
        (job["status"] != "running" && job["status"] != "queued").then_some(job)
    });
    assert_eq!(ended["status"], "succeeded", "{ended}");
    assert_eq!(ended["attempt"], 2);
    // Within the lease and 5 s (the target), measured from the kill.
    assert!(
        takeover < Duration::from_secs(LEASE_S + 5),
        "taken over after {takeover:?}"
    );

    // Exactly one model version was stored for the job, and it is the one its result names.
    let models_after = model_versions(&survivor, "food-robot-6dof");
    assert_eq!(
        models_after.len(),
        models_before.len() + 1,
        "{models_after:?}"
    );
    let version = ended["result"]["model_version"].as_i64().unwrap();
    assert!(models_after.contains(&version) && !models_before.contains(&version));
    // Nothing else was lost: the robot and the plan made through the two replicas are there.
    let (status, _) = survivor.call("GET", "/v1/robots/line-2", None);
    assert_eq!(status, 200);
    let (status, _) = survivor.call("GET", &format!("/v1/robots/line-2/plans/{plan_id}"), None);
    assert_eq!(status, 200);
    eprintln!(
        "taken over {:.1} s after the SIGKILL (lease {LEASE_S} s); the job ended {} s after it",
        takeover.as_secs_f64(),
        killed.elapsed().as_secs()
    );
    drop(survivor);
}
