//! A real `prrd` process (the binary `prrd-under-test`) and its log lines, for the tests that
//! kill, signal and restart daemons, and for the cluster of [`crate::cluster`].
use std::ffi::OsStr;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The `prrd-under-test` binary: `PRRD_UNDER_TEST`, or the one cargo built next to the running
/// test or benchmark (`target/<profile>/`, test binaries being in its `deps/`).
pub fn prrd_under_test() -> PathBuf {
    if let Some(path) = std::env::var_os("PRRD_UNDER_TEST") {
        return PathBuf::from(path);
    }
    let exe = std::env::current_exe().expect("the running binary's path");
    let mut dir = exe.parent().expect("a folder").to_path_buf();
    if dir.ends_with("deps") {
        dir.pop();
    }
    dir.join("prrd-under-test")
}

/// A running `prrd` and its log lines.
pub struct Prrd {
    child: Child,
    lines: mpsc::Receiver<String>,
    log: Vec<String>,
}

impl Prrd {
    /// `prrd serve` on ephemeral ports over the folder `models`, its data in `data`.
    pub fn start(models: &Path, data: &Path) -> Prrd {
        Prrd::start_with(models, data, &[])
    }

    /// [`Prrd::start`] with more environment variables.
    pub fn start_with(models: &Path, data: &Path, env: &[(&str, &str)]) -> Prrd {
        let mut args: Vec<&OsStr> =
            ["serve", "--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"].iter().map(OsStr::new).collect();
        args.extend([OsStr::new("--models"), models.as_os_str(), OsStr::new("--data-dir"), data.as_os_str()]);
        Prrd::spawn(&args, env)
    }

    /// `prrd <args>` with the log at `info`, no configuration file from the environment and
    /// `env` added.
    pub fn spawn<S: AsRef<OsStr>>(args: &[S], env: &[(&str, &str)]) -> Prrd {
        let mut child = Command::new(prrd_under_test())
            .env_remove("PRRD_CONFIG")
            .env("PRRD_LOG", "info")
            .envs(env.iter().copied())
            .args(args)
            .stdin(Stdio::null())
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
    pub fn wait_for(&mut self, what: &str, key: &str) -> String {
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
    pub fn log_contains(&mut self, what: &str) -> bool {
        while let Ok(line) = self.lines.recv_timeout(Duration::from_millis(100)) {
            self.log.push(line);
        }
        self.log.iter().any(|l| l.contains(what))
    }

    /// Sends the signal `name` (`HUP`, `TERM`, `KILL`...) with `kill`.
    pub fn signal(&self, name: &str) {
        let ok = Command::new("kill").args(["-s", name, &self.child.id().to_string()]).status().expect("kill runs");
        assert!(ok.success());
    }

    /// Waits at most `limit` for the process to exit and returns its exit code (-1 if killed).
    pub fn wait_exit(&mut self, limit: Duration) -> i32 {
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
    pub fn is_alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Sends SIGKILL at once (no `kill` process in between: a save lasts milliseconds).
    pub fn kill_9(&mut self) {
        self.child.kill().expect("SIGKILL is sent");
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The log lines read so far.
    pub fn log(&mut self) -> &[String] {
        while let Ok(line) = self.lines.try_recv() {
            self.log.push(line);
        }
        &self.log
    }

    /// Resident memory in MB.
    pub fn rss_mb(&self) -> f64 {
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

/// `GET path` over HTTP/1.0 to `addr` (`host:port`): the whole response, status line first.
pub fn http_get(addr: &str, path: &str) -> std::io::Result<String> {
    let mut s = TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n")?;
    let mut out = String::new();
    s.read_to_string(&mut out)?;
    Ok(out)
}
