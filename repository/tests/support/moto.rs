//! moto's S3 server on a loopback port, for the tests of prr-repository and of prrd (the tests
//! crate includes this file with `#[path]`).
#![allow(dead_code)]
use std::io::{Read as _, Write as _};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use prr_repository::{Options, Repository};

/// The bucket every S3 test uses.
pub const BUCKET: &str = "models";

/// `moto_server` from scripts/setup.sh (`.deps/moto`), or `PRR_MOTO_SERVER`.
fn moto_binary() -> PathBuf {
    let path = std::env::var_os("PRR_MOTO_SERVER")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/moto/bin/moto_server"));
    assert!(
        path.is_file(),
        "{} is missing: scripts/setup.sh installs moto's S3 server (or set PRR_MOTO_SERVER)",
        path.display()
    );
    path
}

/// moto's S3 server on 127.0.0.1, killed when dropped.
pub struct Moto {
    child: Option<Child>,
    /// Its port.
    pub port: u16,
}

impl Moto {
    /// Starts a server on a free port, with the bucket [`BUCKET`].
    pub fn start() -> Moto {
        let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let mut moto = Moto { child: None, port };
        moto.restart();
        moto
    }

    /// `http://127.0.0.1:<port>`.
    pub fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// Kills the server; its port stops answering.
    pub fn stop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    /// Freezes the server (SIGSTOP): the kernel still accepts connections, nothing answers them,
    /// and its objects are kept for [`Moto::resume`].
    pub fn pause(&self) {
        self.signal("STOP");
    }

    /// Lets a paused server go on (SIGCONT), with the objects it had.
    pub fn resume(&self) {
        self.signal("CONT");
    }

    fn signal(&self, name: &str) {
        let pid = self.child.as_ref().expect("moto_server runs").id().to_string();
        let status = Command::new("kill").args(["-s", name, &pid]).status().expect("kill runs");
        assert!(status.success(), "kill -s {name} {pid}");
    }

    /// Starts the server again on the same port (moto keeps no state: the bucket is created
    /// again, empty) and waits until it answers.
    pub fn restart(&mut self) {
        self.stop();
        let child = Command::new(moto_binary())
            .args(["-H", "127.0.0.1", "-p", &self.port.to_string()])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("starting moto_server");
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Ok(status) = self.request(&format!("PUT /{BUCKET} HTTP/1.1")) {
                assert!(status.starts_with("HTTP/1.1 200"), "creating the bucket: {status}");
                return;
            }
            assert!(Instant::now() < deadline, "moto_server did not answer on port {} within 30 s", self.port);
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Sends one bodiless request line and returns the status line.
    fn request(&self, line: &str) -> std::io::Result<String> {
        let mut s = TcpStream::connect(("127.0.0.1", self.port))?;
        s.set_read_timeout(Some(Duration::from_secs(10)))?;
        write!(s, "{line}\r\nHost: 127.0.0.1:{}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n", self.port)?;
        let mut response = String::new();
        s.read_to_string(&mut response)?;
        Ok(response.lines().next().unwrap_or_default().to_string())
    }

    /// object_store's options that reach this server.
    pub fn store_options(&self) -> Vec<(String, String)> {
        [
            ("aws_endpoint", self.endpoint().as_str()),
            ("aws_allow_http", "true"),
            ("aws_region", "us-east-1"),
            ("aws_access_key_id", "test"),
            ("aws_secret_access_key", "test"),
        ]
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
    }

    /// A repository on `s3://models/<prefix>` through this server, with a fresh client.
    pub fn repository(&self, prefix: &str) -> Repository {
        self.repository_with(prefix, &[])
    }

    /// [`Moto::repository`] with extra store options.
    pub fn repository_with(&self, prefix: &str, extra: &[(&str, &str)]) -> Repository {
        let mut store = self.store_options();
        store.extend(extra.iter().map(|(k, v)| (k.to_string(), v.to_string())));
        let options = Options {
            store,
            max_retries: 1,
            retry_timeout: Duration::from_secs(2),
            connect_timeout: Duration::from_secs(1),
            ..Options::default()
        };
        Repository::open(&format!("s3://{BUCKET}/{prefix}"), options).unwrap()
    }
}

impl Drop for Moto {
    fn drop(&mut self) {
        self.stop();
    }
}
