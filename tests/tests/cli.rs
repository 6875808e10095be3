//! prrctl against a running daemon: models ls/show/reload, act (text and JSON), health, bench.
use clap::Parser;
use prr_tests::{TestDaemon, observations, root_with_test_model, save_test_model};
use prrctl::Cli;

async fn prrctl(d: &TestDaemon, args: &[&str]) -> (i32, String) {
    let (addr, token_file) = (d.addr.to_string(), d.admin_token_file.display().to_string());
    let mut argv = vec!["prrctl", "--addr", addr.as_str(), "--token-file", token_file.as_str()];
    argv.extend_from_slice(args);
    let cli = Cli::try_parse_from(argv).expect("valid prrctl arguments");
    let mut out = Vec::new();
    let code = prrctl::run(cli, &mut out).await.expect("prrctl succeeds");
    (code, String::from_utf8(out).expect("utf-8 output"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prrctl_models_act_and_health() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let (code, ls) = prrctl(&d, &["models", "ls"]).await;
    assert_eq!(code, 0);
    assert!(ls.starts_with("NAME") && ls.contains("fetch-the-key") && ls.contains("key1,key2"), "{ls}");
    let (_, json) = prrctl(&d, &["--json", "models", "ls"]).await;
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v[0]["latest_version"], 1);
    let (_, show) = prrctl(&d, &["models", "show", "fetch-the-key"]).await;
    for want in ["level 0", "L1.2", "mask [key2]", "key1", "w_hat", "provenance"] {
        assert!(show.contains(want), "`{want}` not in:\n{show}");
    }
    let (_, show) = prrctl(&d, &["models", "show", "fetch-the-key", "--json"]).await;
    let v: serde_json::Value = serde_json::from_str(&show).unwrap();
    assert_eq!(v["tasks"][1]["name"], "key2");
    let obs: Vec<String> = observations(1, 1, 27).iter().map(|x| x.to_string()).collect();
    let obs = obs.join(",");
    let (code, act) = prrctl(&d, &["act", "--model", "fetch-the-key", "--task", "key1", "--obs", &obs]).await;
    assert_eq!(code, 0);
    assert!(act.starts_with("action ") && act.contains("log_prob") && act.contains("version 1"), "{act}");
    let args = ["--json", "act", "--model", "fetch-the-key", "--task", "key2", "--greedy", "--obs", &obs];
    let (_, act) = prrctl(&d, &args).await;
    let v: serde_json::Value = serde_json::from_str(&act).unwrap();
    assert!(v["action"].as_u64().is_some_and(|a| a < 4), "{v}");
    // One observation per line makes one GetActions call.
    let file = root.path().join("obs.txt");
    std::fs::write(&file, format!("{obs}\n{obs}\n{obs}\n")).unwrap();
    let file = file.to_string_lossy().into_owned();
    let (_, many) = prrctl(&d, &["act", "--model", "fetch-the-key", "--task", "key1", "--obs-file", &file]).await;
    assert_eq!(many.lines().count(), 4, "{many}");
    let (code, health) = prrctl(&d, &["health"]).await;
    assert_eq!((code, health.trim()), (0, "SERVING"));
    save_test_model(root.path(), "fetch-the-key", 2, 2).unwrap();
    let (code, reload) = prrctl(&d, &["models", "reload"]).await;
    assert_eq!(code, 0);
    assert!(reload.contains("latest 2"), "{reload}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prrctl_bench_reports_the_floor_and_the_load() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    for args in [
        vec!["bench", "--concurrency", "4", "--duration", "0.3", "--warmup", "0"],
        vec!["bench", "--concurrency", "2", "--duration", "0.3", "--warmup", "0", "--batch", "16"],
        vec!["bench", "--concurrency", "2", "--duration", "0.3", "--warmup", "0", "--stream"],
    ] {
        let (code, out) = prrctl(&d, &args).await;
        assert_eq!(code, 0);
        assert!(out.contains("Health/Check") && out.contains("p50"), "{out}");
        let mut json_args = vec!["--json"];
        json_args.extend(&args);
        let (_, out) = prrctl(&d, &json_args).await;
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert!(v["load"]["calls"].as_u64().unwrap() > 0, "{v}");
        assert!(v["floor"]["calls"].as_u64().unwrap() > 0, "{v}");
        assert_eq!(v["load"]["errors"], serde_json::json!({}), "{v}");
        assert!(v["load"]["p50_us"].as_f64().unwrap() > 0.0);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prrctl_eval_plays_a_served_task_on_the_recorded_or_given_environment() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    // The test model's provenance records no environment: --env is needed, and the error says so.
    let addr = d.addr.to_string();
    let argv = ["prrctl", "--addr", &addr, "eval", "--model", "fetch-the-key", "--task", "key1", "--episodes", "2"];
    let err = prrctl::run(Cli::try_parse_from(argv).unwrap(), &mut Vec::new()).await.unwrap_err().to_string();
    assert!(err.contains("--env"), "{err}");
    let args = ["eval", "--model", "fetch-the-key", "--task", "key1", "--episodes", "2", "--env", "fetch-the-key"];
    let (code, out) = prrctl(&d, &[&args[..], &["--param", "keys=1", "--param", "max_steps=30"]].concat()).await;
    assert_eq!(code, 0);
    assert!(
        out.contains("fetch-the-key v1 at") && out.contains("task key1") && out.contains("2 greedy episodes"),
        "{out}"
    );
    assert!(out.contains("\"max_steps\": \"30\""), "{out}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn prrctl_bench_remote_trains_with_its_own_games_against_the_daemon() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let args = ["--json", "bench", "remote", "--episodes", "3", "--steps", "1024"];
    let (code, out) = prrctl(&d, &args).await;
    assert_eq!(code, 0);
    let rows: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 2, "{out}");
    for (row, connections) in rows.iter().zip([1, 4]) {
        assert_eq!((row["connections"].as_u64(), row["instances"].as_u64()), (Some(connections), Some(8)), "{row}");
        assert!(
            row["remote_steps"].as_u64().unwrap() > 0 && row["in_process_steps_per_second"].as_f64().unwrap() > 0.0
        );
    }
    // Without the admin token the job cannot be submitted, and the error says what is missing.
    let addr = d.addr.to_string();
    let argv = ["prrctl", "--addr", &addr, "--token", "wrong", "bench", "remote", "--episodes", "1", "--steps", "8"];
    let err = prrctl::run(Cli::try_parse_from(argv).unwrap(), &mut Vec::new()).await.unwrap_err().to_string();
    assert!(err.contains("SubmitJob") && err.contains("admin token"), "{err}");
}
