//! TLS on the gRPC listener with a self-signed certificate for `localhost` made at test time:
//! a client trusting it is served; a plain-text client and one trusting no CA are not; bad PEM
//! files are configuration errors; the metrics endpoint stays plain HTTP.
use std::io::{Read as _, Write as _};
use std::path::{Path, PathBuf};
use std::time::Duration;

use clap::Parser as _;
use prr_proto::v1::policy_client::PolicyClient;
use prr_server::api::tls::TlsFiles;
use prr_tests::{OBS, TestDaemon, observations, root_with_test_model};
use tonic::transport::{ClientTlsConfig, Endpoint};

use crate::policy::request;

/// Writes a self-signed certificate for `localhost` and its key into `dir`.
pub(crate) fn self_signed(dir: &Path) -> TlsFiles {
    let made = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).expect("a certificate");
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, made.cert.pem()).unwrap();
    std::fs::write(&key, made.signing_key.serialize_pem()).unwrap();
    TlsFiles { cert, key }
}

/// Why a Policy call over `endpoint` fails (at connecting or at the call); panics if it works.
async fn call_error(endpoint: Endpoint) -> String {
    let obs = observations(1, 1, OBS);
    let call = async {
        let channel = endpoint.connect().await.map_err(|e| format!("{e:?}"))?;
        PolicyClient::new(channel).get_action(request("key1", &obs)).await.map_err(|e| format!("{e:?}"))
    };
    match tokio::time::timeout(Duration::from_secs(20), call).await {
        Ok(r) => r.expect_err("the call is served"),
        Err(_) => panic!("the call neither failed nor succeeded in 20 s"),
    }
}

fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).expect("metrics endpoint connects");
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_clients_that_trust_the_certificate_only() {
    let root = root_with_test_model();
    let dir = tempfile::tempdir().unwrap();
    let files = self_signed(dir.path());
    let d = TestDaemon::start(root.path(), |c| {
        c.tls = Some(files.clone());
        c.metrics_listen = Some("127.0.0.1:0".parse().unwrap());
    })
    .await;
    // TestDaemon's channel trusts the certificate.
    let obs = observations(1, 1, OBS);
    assert_eq!(d.policy().get_action(request("key1", &obs)).await.unwrap().into_inner().version, 1);
    let port = d.addr.port();

    let plain = Endpoint::from_shared(format!("http://127.0.0.1:{port}")).unwrap();
    call_error(plain.connect_timeout(Duration::from_secs(5))).await;
    let no_ca = Endpoint::from_shared(format!("https://localhost:{port}"))
        .unwrap()
        .tls_config(ClientTlsConfig::new().domain_name("localhost"))
        .unwrap();
    let e = call_error(no_ca).await;
    assert!(e.contains("InvalidCertificate(UnknownIssuer)"), "{e}");
    // The system's roots do not hold a self-signed certificate either.
    let system = Endpoint::from_shared(format!("https://localhost:{port}"))
        .unwrap()
        .tls_config(ClientTlsConfig::new().with_native_roots())
        .unwrap();
    let e = call_error(system).await;
    assert!(e.contains("InvalidCertificate(UnknownIssuer)"), "{e}");

    // prrctl with --tls-ca: `host:port` then means https://, and --tls-domain names the host.
    let ca = files.cert.display().to_string();
    let obs_arg: Vec<String> = obs.iter().map(|x| x.to_string()).collect();
    let obs_arg = obs_arg.join(",");
    let act = ["act", "--model", "fetch-the-key", "--task", "key1", "--obs", obs_arg.as_str()];
    for (addr, extra) in [
        (format!("localhost:{port}"), vec![]),
        (format!("https://localhost:{port}"), vec![]),
        (format!("127.0.0.1:{port}"), vec!["--tls-domain", "localhost"]),
    ] {
        let mut argv = vec!["prrctl", "--addr", addr.as_str(), "--tls-ca", ca.as_str()];
        argv.extend(extra);
        argv.extend(act);
        let cli = prrctl::Cli::try_parse_from(argv).unwrap();
        let mut out = Vec::new();
        assert_eq!(prrctl::run(cli, &mut out).await.unwrap(), 0, "{addr}");
        assert!(String::from_utf8_lossy(&out).contains("version 1"));
    }
    let mut argv = vec!["prrctl", "--addr"];
    let https = format!("https://localhost:{port}");
    argv.push(&https);
    argv.extend(act);
    let cli = prrctl::Cli::try_parse_from(argv).unwrap();
    assert!(prrctl::run(cli, &mut Vec::new()).await.is_err(), "prrctl without --tls-ca is served");

    // The metrics endpoint stays plain HTTP.
    let metrics = d.metrics_addr.expect("metrics enabled");
    let text = tokio::task::spawn_blocking(move || http_get(metrics, "/metrics")).await.unwrap();
    assert!(text.starts_with("HTTP/1.") && text.contains("prrd_models_loaded 1"), "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unreadable_or_invalid_pem_files_are_configuration_errors() {
    let root = root_with_test_model();
    let dir = tempfile::tempdir().unwrap();
    let good = self_signed(dir.path());
    let absent = PathBuf::from("/nonexistent/cert.pem");
    let e =
        TestDaemon::config_error(root.path(), |c| c.tls = Some(TlsFiles { cert: absent, key: good.key.clone() })).await;
    assert!(e.contains("/nonexistent/cert.pem"), "{e}");
    let garbage = dir.path().join("garbage.pem");
    std::fs::write(&garbage, "not a certificate\n").unwrap();
    let e = TestDaemon::config_error(root.path(), |c| {
        c.tls = Some(TlsFiles { cert: garbage.clone(), key: good.key.clone() })
    })
    .await;
    assert!(e.contains("garbage.pem"), "{e}");
    let e = TestDaemon::config_error(root.path(), |c| c.tls = Some(TlsFiles { cert: good.cert.clone(), key: garbage }))
        .await;
    assert!(e.contains("garbage.pem"), "{e}");
    // A PEM block that is not valid base64 DER.
    let broken = dir.path().join("broken.pem");
    std::fs::write(&broken, "-----BEGIN CERTIFICATE-----\n!!!!\n-----END CERTIFICATE-----\n").unwrap();
    let e =
        TestDaemon::config_error(root.path(), |c| c.tls = Some(TlsFiles { cert: broken, key: good.key.clone() })).await;
    assert!(e.contains("broken.pem"), "{e}");
    // The key of another certificate.
    let other = tempfile::tempdir().unwrap();
    let other = self_signed(other.path());
    let e = TestDaemon::config_error(root.path(), |c| c.tls = Some(TlsFiles { cert: good.cert, key: other.key })).await;
    assert!(e.contains("key.pem"), "{e}");
}
