//! The real `prrd serve` process: address from its log, metrics endpoint, resident memory, SIGHUP
//! rescans, SIGTERM exiting 0, and configuration errors exiting 64.
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use prr_proto::v1 as pb;
use prr_tests::{OBS, SHIPPED, observations, root_with_test_model, save_test_model};

use crate::policy::request;

fn prrd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_prrd-under-test"))
}

/// A running `prrd serve` and its log lines.
pub(crate) struct Prrd {
    child: Child,
    lines: mpsc::Receiver<String>,
    log: Vec<String>,
}

impl Prrd {
    pub(crate) fn start(models: &Path, data: &Path) -> Prrd {
        Prrd::start_with(models, data, &[])
    }

    /// [`Prrd::start`] with more environment variables.
    pub(crate) fn start_with(models: &Path, data: &Path, env: &[(&str, &str)]) -> Prrd {
        let mut child = prrd()
            .env_remove("PRRD_CONFIG")
            .env("PRRD_LOG", "info")
            .envs(env.iter().copied())
            .args(["serve", "--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0", "--models"])
            .arg(models)
            .arg("--data-dir")
            .arg(data)
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .expect("prrd starts");
        let stderr = child.stderr.take().expect("piped stderr");
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        Prrd { child, lines, log: Vec::new() }
    }

    /// Waits for a log line containing `what` and returns the value of `key=` on it.
    pub(crate) fn wait_for(&mut self, what: &str, key: &str) -> String {
        let value = |line: &str| {
            let at = line.find(&format!("{key}=")).unwrap_or_else(|| panic!("no {key}= in {line}"));
            line[at + key.len() + 1..].split_whitespace().next().unwrap_or_default().to_string()
        };
        if let Some(line) = self.log.iter().find(|l| l.contains(what)) {
            return value(line);
        }
        let until = Instant::now() + Duration::from_secs(60);
        while Instant::now() < until {
            let Ok(line) = self.lines.recv_timeout(Duration::from_millis(100)) else { continue };
            self.log.push(line.clone());
            if line.contains(what) {
                return value(&line);
            }
        }
        panic!("no `{what}` in the log:\n{}", self.log.join("\n"));
    }

    /// Whether a log line read so far, or arriving within 100 ms, contains `what`.
    pub(crate) fn log_contains(&mut self, what: &str) -> bool {
        while let Ok(line) = self.lines.recv_timeout(Duration::from_millis(100)) {
            self.log.push(line);
        }
        self.log.iter().any(|l| l.contains(what))
    }

    pub(crate) fn signal(&self, name: &str) {
        let ok = Command::new("kill").args(["-s", name, &self.child.id().to_string()]).status().expect("kill runs");
        assert!(ok.success());
    }

    pub(crate) fn wait_exit(&mut self, limit: Duration) -> i32 {
        let until = Instant::now() + limit;
        loop {
            if let Some(s) = self.child.try_wait().expect("waitpid") {
                return s.code().unwrap_or(-1);
            }
            assert!(Instant::now() < until, "prrd did not exit in {limit:?}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Whether the process is still running (not exited, not killed).
    pub(crate) fn is_alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Sends SIGKILL at once (no `kill` process in between: a save lasts milliseconds).
    pub(crate) fn kill_9(&mut self) {
        self.child.kill().expect("SIGKILL is sent");
    }

    /// The process id.
    pub(crate) fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The log lines read so far.
    pub(crate) fn log(&mut self) -> &[String] {
        while let Ok(line) = self.lines.try_recv() {
            self.log.push(line);
        }
        &self.log
    }

    pub(crate) fn rss_mb(&self) -> f64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).expect("/proc status");
        let line = status.lines().find(|l| l.starts_with("VmRSS:")).expect("VmRSS");
        let kb: f64 = line.split_whitespace().nth(1).and_then(|v| v.parse().ok()).expect("a number");
        kb / 1024.0
    }
}

impl Drop for Prrd {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub(crate) fn http_get(addr: &str, path: &str) -> String {
    let mut s = TcpStream::connect(addr).expect("metrics endpoint connects");
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prrd_serves_exports_metrics_rescans_on_sighup_and_exits_0_on_sigterm() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let mut d = Prrd::start(root.path(), &data.path().join("state"));
    let metrics = d.wait_for("metrics", "endpoint");
    let addr: SocketAddr = d.wait_for("prrd serving", "listen").parse().expect("an address");
    assert!(data.path().join("state").is_dir(), "the data folder is created");
    // The admin token is written on the first start; the log says where, never what.
    let token_file = d.wait_for("wrote a new admin token", "file");
    assert_eq!(Path::new(&token_file), data.path().join("state/admin.token"));
    let token = std::fs::read_to_string(&token_file).expect("the token file").trim().to_string();
    assert!(!d.log.iter().any(|l| l.contains(&token)), "the log shows the token");
    let channel = prr_client::connect(&addr.to_string()).await.unwrap();
    let mut p = prr_proto::v1::policy_client::PolicyClient::new(channel.clone());
    let obs = observations(1, 1, OBS);
    for _ in 0..20 {
        p.get_action(request("key1", &obs)).await.unwrap();
    }
    assert!(p.get_action(request("key9", &obs)).await.is_err());
    let rss = d.rss_mb();
    assert!(rss < 300.0, "prrd's resident memory is {rss:.0} MB with one model loaded");

    let hostport = metrics.trim_start_matches("http://").trim_end_matches("/metrics").to_string();
    let text = tokio::task::spawn_blocking(move || http_get(&hostport, "/metrics")).await.unwrap();
    for want in [
        "prrd_requests_total{method=\"prr.v1.Policy/GetAction\",code=\"OK\"} 20",
        "prrd_requests_total{method=\"prr.v1.Policy/GetAction\",code=\"NOT_FOUND\"} 1",
        "prrd_models_loaded 1",
        "prrd_batch_rows_bucket",
        "prrd_request_duration_seconds_bucket{method=\"prr.v1.Policy/GetAction\"",
    ] {
        assert!(text.contains(want), "`{want}` not in:\n{text}");
    }

    save_test_model(root.path(), SHIPPED, 2, 2).unwrap();
    d.signal("HUP");
    let mut m = prr_proto::v1::models_client::ModelsClient::new(channel);
    let until = Instant::now() + Duration::from_secs(20);
    loop {
        let list = m.list_models(pb::ListModelsRequest {}).await.unwrap().into_inner();
        if list.models[0].latest_version == 2 {
            break;
        }
        assert!(Instant::now() < until, "SIGHUP did not load version 2");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    d.signal("TERM");
    let code = tokio::task::block_in_place(|| d.wait_exit(Duration::from_secs(20)));
    assert_eq!(code, 0, "log:\n{}", d.log.join("\n"));
}

#[test]
fn configuration_errors_exit_64() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let bad_toml = data.path().join("prrd.toml");
    std::fs::write(&bad_toml, "max_batch = 3\n").unwrap();
    let empty_token = data.path().join("empty.token");
    std::fs::write(&empty_token, "\n").unwrap();
    let (empty_token, cert) = (empty_token.display().to_string(), bad_toml.display().to_string());
    let models = root.path().to_string_lossy().into_owned();
    let cases: Vec<Vec<String>> = vec![
        vec!["serve".into(), "--models".into(), "/nonexistent/prr-models".into()],
        vec!["serve".into(), "--models".into(), models.clone(), "--max-batch-rows".into(), "0".into()],
        vec!["serve".into(), "--models".into(), models.clone(), "--config".into(), bad_toml.display().to_string()],
        vec!["serve".into(), "--models".into(), models.clone(), "--listen".into(), "not-an-address".into()],
        vec!["serve".into(), "--no-such-flag".into()],
        vec!["serve".into(), "--models".into(), models.clone(), "--admin-token-file".into(), empty_token],
        vec!["serve".into(), "--models".into(), models.clone(), "--policy-token-file".into(), "/nonexistent/t".into()],
        vec!["serve".into(), "--models".into(), models.clone(), "--tls-cert".into(), cert.clone()],
        ["serve", "--models", &models, "--tls-cert", &cert, "--tls-key", &cert].map(String::from).to_vec(),
        // Transport limits and model loading.
        ["serve", "--models", &models, "--http2-keepalive-secs=-1"].map(String::from).to_vec(),
        ["serve", "--models", &models, "--http2-keepalive-timeout-secs", "0"].map(String::from).to_vec(),
        ["serve", "--models", &models, "--idle-timeout-secs", "NaN"].map(String::from).to_vec(),
        ["serve", "--models", &models, "--tcp-keepalive-secs", "99999"].map(String::from).to_vec(),
        ["serve", "--models", &models, "--http2-max-concurrent-streams", "0"].map(String::from).to_vec(),
        ["serve", "--models", &models, "--max-action-streams", "0"].map(String::from).to_vec(),
        ["serve", "--models", &models, "--max-action-streams-per-connection", "300"].map(String::from).to_vec(),
        ["serve", "--models", &models, "--max-model-file-mb", "0"].map(String::from).to_vec(),
    ];
    for args in cases {
        let out = prrd()
            .args(&args)
            .arg("--data-dir")
            .arg(data.path())
            .args(["--metrics-listen", "off"])
            .env_remove("PRRD_CONFIG")
            .output()
            .expect("prrd runs");
        assert_eq!(out.status.code(), Some(64), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        assert!(!out.stderr.is_empty(), "{args:?} says nothing");
    }
    // PRRD_* variables are read, and beat the file.
    let good_toml = data.path().join("good.toml");
    std::fs::write(&good_toml, "max_batch_rows = 64\n").unwrap();
    let out = prrd()
        .args(["serve", "--models", &models, "--metrics-listen", "off", "--config"])
        .arg(&good_toml)
        .arg("--data-dir")
        .arg(data.path())
        .env("PRRD_MAX_BATCH_ROWS", "0")
        .output()
        .expect("prrd runs");
    assert_eq!(out.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&out.stderr).contains("max_batch_rows"));
}

#[test]
fn a_second_daemon_on_one_data_folder_exits_64_naming_the_first() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let mut first = Prrd::start(root.path(), data.path());
    first.wait_for("prrd serving", "listen");
    let out = prrd()
        .args(["serve", "--listen", "127.0.0.1:0", "--metrics-listen", "off", "--models"])
        .arg(root.path())
        .arg("--data-dir")
        .arg(data.path())
        .env_remove("PRRD_CONFIG")
        .output()
        .expect("prrd runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(64), "{stderr}");
    assert!(stderr.contains(&format!("pid {}", first.child.id())), "{stderr}");
    first.signal("TERM");
    assert_eq!(first.wait_exit(Duration::from_secs(20)), 0);
    // The lock goes with the process: a new daemon starts.
    let mut again = Prrd::start(root.path(), data.path());
    again.wait_for("prrd serving", "listen");
}

#[test]
fn json_logs_are_one_object_per_line() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let mut child = prrd()
        .args(["serve", "--listen", "127.0.0.1:0", "--metrics-listen", "off", "--log-format", "json", "--models"])
        .arg(root.path())
        .arg("--data-dir")
        .arg(data.path())
        .env_remove("PRRD_CONFIG")
        .stderr(Stdio::piped())
        .spawn()
        .expect("prrd starts");
    let stderr = child.stderr.take().expect("piped stderr");
    let mut lines = BufReader::new(stderr).lines().map_while(Result::ok);
    let serving = lines.find(|l| l.contains("prrd serving")).expect("a serving line");
    let v: serde_json::Value = serde_json::from_str(&serving).unwrap_or_else(|e| panic!("{e}: {serving}"));
    assert_eq!(v["level"], "INFO", "{v}");
    assert!(v["fields"]["listen"].as_str().is_some_and(|a| a.starts_with("127.0.0.1:")), "{v}");
    let _ = Command::new("kill").args(["-s", "INT", &child.id().to_string()]).status();
    assert_eq!(child.wait().expect("waitpid").code(), Some(0));
}
