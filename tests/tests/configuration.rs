//! `docs/configuration.md` against the binary: the page is what `prrd config-reference` prints,
//! every option of `prrd serve --help` is in it; duration options through flags, variables and
//! the file; `prrd --version` names the build's revision and features.
use std::process::Command;
use std::time::Duration;

use prr_tests::{root_with_test_model, workspace};

use crate::process::Prrd;

fn prrd(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_prrd-under-test"))
        .args(args)
        .env_remove("PRRD_CONFIG")
        .output()
        .expect("prrd runs");
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    (out.status.code().unwrap_or(-1), text(&out.stdout), text(&out.stderr))
}

fn committed_page() -> String {
    let path = workspace().join("docs/configuration.md");
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn the_configuration_page_is_what_prrd_prints() {
    let (code, printed, stderr) = prrd(&["config-reference"]);
    assert_eq!(code, 0, "{stderr}");
    let page = committed_page();
    if page != printed {
        let first = page.lines().zip(printed.lines()).position(|(a, b)| a != b);
        let line = first.unwrap_or(page.lines().count().min(printed.lines().count()));
        panic!(
            "docs/configuration.md differs from `prrd config-reference` at line {}:\n  page:   {:?}\n  binary: {:?}\n\
             Regenerate it: cargo run -p prr-server --bin prrd -- config-reference > docs/configuration.md",
            line + 1,
            page.lines().nth(line).unwrap_or("<end>"),
            printed.lines().nth(line).unwrap_or("<end>"),
        );
    }
}

#[test]
fn every_option_of_serve_help_is_in_the_page() {
    let (code, help, stderr) = prrd(&["serve", "--help"]);
    assert_eq!(code, 0, "{stderr}");
    let flags: Vec<&str> = help
        .lines()
        .filter_map(|l| l.trim_start().strip_prefix("--"))
        .filter_map(|l| l.split([' ', '=']).next())
        .filter(|f| *f != "help")
        .collect();
    assert!(flags.len() > 30 && flags.contains(&"grace-period-secs"), "{flags:?} from:\n{help}");
    let page = committed_page();
    for flag in flags {
        assert!(
            page.contains(&format!("| `--{flag} ")),
            "--{flag} of `prrd serve --help` is not in docs/configuration.md"
        );
    }
}

#[test]
fn version_prints_the_revision_and_the_features_of_the_build() {
    let (code, out, _) = prrd(&["--version"]);
    assert_eq!(code, 0);
    let revision = prr_engine::artifact::GIT_REVISION;
    assert_eq!(out.trim(), format!("prrd {} ({revision}; features: train)", env!("CARGO_PKG_VERSION")));
    let hex = revision.len() == 40 && revision.chars().all(|c| c.is_ascii_hexdigit());
    assert!(hex || revision == "unknown", "{revision}");
}

#[test]
fn durations_are_humantime_or_plain_numbers_and_bad_ones_name_the_option() {
    let data = tempfile::tempdir().unwrap();
    let data_dir = data.path().to_string_lossy().into_owned();
    let base = ["serve", "--models", "/nonexistent/prr-models", "--metrics-listen", "off", "--data-dir", &data_dir];
    let refused = |extra: &[&str], want: &[&str]| {
        let (code, _, stderr) = prrd(&[&base[..], extra].concat());
        assert_eq!(code, 64, "{extra:?}: {stderr}");
        for w in want {
            assert!(stderr.contains(w), "`{w}` not in: {stderr}");
        }
    };
    refused(&["--grace-period-secs", "2x"], &["--grace-period-secs", "`2x`", "500ms"]);
    refused(&["--remote-step-timeout-ms", "1500us"], &["remote_step_timeout_ms is 1ms 500us"]);
    refused(&["--job-retention", "30"], &["--job-retention", "no unit"]);
    let file = data.path().join("prrd.toml");
    std::fs::write(&file, "idle_timeout_secs = \"soon\"\n").unwrap();
    let file = file.to_string_lossy().into_owned();
    refused(&["--config", &file], &["idle_timeout_secs = \"soon\"", "`soon`"]);
    std::fs::write(&file, "config = \"other.toml\"\n").unwrap();
    refused(&["--config", &file], &["unknown field `config`"]);

    // Humantime in a variable, in the file and as a flag, plain numbers too: the daemon starts.
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let file = data.path().join("prrd.toml");
    std::fs::write(&file, "job_checkpoint_secs = \"1m\"\nidle_timeout_secs = 90\nremote_wait_secs = 1.5\n").unwrap();
    let file = file.to_string_lossy().into_owned();
    let env = [("PRRD_GRACE_PERIOD_SECS", "1s 500ms"), ("PRRD_CONFIG", file.as_str()), ("PRRD_JOB_RETENTION", "12h")];
    let mut p = Prrd::start_with(root.path(), data.path(), &env);
    p.wait_for("prrd serving", "listen");
    p.signal("TERM");
    assert_eq!(p.wait_exit(Duration::from_secs(20)), 0);
}
