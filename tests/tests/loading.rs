//! Loading model folders: careful reading (FIFOs, links out of the root, size limits), loads that
//! hold up nothing but their own model, and `--keep-versions`.
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prr_engine::artifact;
use prr_proto::v1 as pb;
use prr_tests::{OBS, SHIPPED, TestDaemon, observations, root_with_test_model, save_test_model};
use tonic::Code;

use crate::policy::request;

fn load(name: &str, version: u32) -> pb::LoadModelRequest {
    pb::LoadModelRequest { name: name.into(), version }
}

fn reload(name: &str) -> pb::ReloadModelRequest {
    pb::ReloadModelRequest { name: name.into() }
}

fn served(d: &TestDaemon, name: &str) -> Vec<u32> {
    d.state.registry.snapshot().models.get(name).map(|v| v.keys().copied().collect()).unwrap_or_default()
}

fn mkfifo(path: &std::path::Path) {
    let status = std::process::Command::new("mkfifo").arg(path).status().expect("mkfifo runs");
    assert!(status.success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fifos_links_out_of_the_root_and_big_files_are_refused_naming_the_file() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let mut models = d.models();
    // Version 2's manifest is a FIFO that nobody writes: refused at once, not a hung loader.
    let dir = save_test_model(root.path(), SHIPPED, 2, 2).unwrap();
    std::fs::remove_file(dir.join(artifact::MANIFEST)).unwrap();
    mkfifo(&dir.join(artifact::MANIFEST));
    let e = tokio::time::timeout(Duration::from_secs(10), models.load_model(load(SHIPPED, 2)))
        .await
        .expect("the load does not hang on the FIFO")
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("prr.json") && e.message().contains("is a FIFO"), "{}", e.message());
    // Version 3 is a link to a folder outside the models root.
    let outside = tempfile::tempdir().unwrap();
    let elsewhere = save_test_model(outside.path(), SHIPPED, 3, 3).unwrap();
    std::os::unix::fs::symlink(&elsewhere, artifact::version_dir(root.path(), SHIPPED, 3)).unwrap();
    let e = models.load_model(load(SHIPPED, 3)).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("outside the models root"), "{}", e.message());
    // A rescan reports both and serves what it served.
    let r = models.reload_model(reload(SHIPPED)).await.unwrap().into_inner();
    assert_eq!(r.models[0].versions, vec![1]);
    assert_eq!(served(&d, SHIPPED), vec![1]);

    // Files over the size limit.
    let small = TestDaemon::start(root.path(), |c| c.loading.max_file_bytes = 4096).await;
    assert!(served(&small, SHIPPED).is_empty());
    let e = small.models().load_model(load(SHIPPED, 1)).await.unwrap_err();
    assert!(e.message().contains("L0.onnx") && e.message().contains("--max-model-file-mb"), "{}", e.message());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_load_holds_up_nothing_but_its_own_model() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    // Reads of model `slow` block until released, as a file on a stalled disk would.
    let (entered_tx, entered) = std::sync::mpsc::channel::<()>();
    let (release, released) = std::sync::mpsc::channel::<()>();
    let (entered_tx, released) = (Mutex::new(entered_tx), Arc::new(Mutex::new(released)));
    d.state.registry.set_read_hook(Some(Arc::new(move |label: &str, _| {
        if label.starts_with("slow/") {
            let _ = entered_tx.lock().unwrap().send(());
            let _ = released.lock().unwrap().recv();
        }
    })));
    save_test_model(root.path(), "slow", 1, 9).unwrap();
    let mut models = d.models();
    let slow = tokio::spawn({
        let mut models = d.models();
        async move { models.load_model(load("slow", 0)).await }
    });
    tokio::task::spawn_blocking(move || entered.recv_timeout(Duration::from_secs(10)))
        .await
        .unwrap()
        .expect("the slow load started");
    let quickly = Duration::from_secs(10);
    // A job's save (a new version loaded by number) and a reload of another model go through.
    save_test_model(root.path(), SHIPPED, 2, 2).unwrap();
    let s = tokio::time::timeout(quickly, models.load_model(load(SHIPPED, 2))).await.expect("not held up").unwrap();
    assert_eq!(s.into_inner().versions, vec![1, 2]);
    save_test_model(root.path(), SHIPPED, 3, 3).unwrap();
    tokio::time::timeout(quickly, models.reload_model(reload(SHIPPED))).await.expect("not held up").unwrap();
    assert_eq!(served(&d, SHIPPED), vec![1, 2, 3]);
    // A rescan of every model (ReloadModel without a name, as SIGHUP) loads the others at once
    // and waits only for the slow one.
    save_test_model(root.path(), SHIPPED, 4, 4).unwrap();
    let all = tokio::spawn({
        let mut models = d.models();
        async move { models.reload_model(reload("")).await }
    });
    let until = Instant::now() + quickly;
    while !served(&d, SHIPPED).contains(&4) {
        assert!(Instant::now() < until, "the rescan of every model was held up by the slow one");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(!all.is_finished() && !slow.is_finished());
    // Requests are answered meanwhile, and unloads are not held up either.
    let obs = observations(1, 1, OBS);
    let r = d.policy().get_action(pb::GetActionRequest { version: 4, ..request("key1", &obs) }).await.unwrap();
    assert_eq!(r.into_inner().version, 4);
    let unload = pb::UnloadModelRequest { name: SHIPPED.into(), version: 1 };
    tokio::time::timeout(quickly, models.unload_model(unload)).await.expect("not held up").unwrap();
    // Released, the slow load finishes and so does the rescan.
    d.state.registry.set_read_hook(None);
    release.send(()).unwrap();
    let s = slow.await.unwrap().expect("the slow model loads").into_inner();
    assert_eq!(s.versions, vec![1]);
    all.await.unwrap().unwrap();
    assert_eq!(served(&d, "slow"), vec![1]);
    assert_eq!(served(&d, SHIPPED), vec![2, 3, 4]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keep_versions_unloads_all_but_the_newest() {
    let root = tempfile::tempdir().unwrap();
    for v in 1..=4 {
        save_test_model(root.path(), SHIPPED, v, u64::from(v)).unwrap();
    }
    let d = TestDaemon::start(root.path(), |c| c.loading.keep_versions = 2).await;
    let mut models = d.models();
    let mut policy = d.policy();
    assert_eq!(served(&d, SHIPPED), vec![3, 4], "only the newest 2 are loaded at start");
    let obs = observations(1, 1, OBS);
    let ask = |version: u32| pb::GetActionRequest { version, ..request("key1", &obs) };
    let e = policy.get_action(ask(1)).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    assert!(
        e.message().contains("version 1 is not loaded") && e.message().contains("--keep-versions 2"),
        "{}",
        e.message()
    );
    // A job's save: a new version loaded by number.
    save_test_model(root.path(), SHIPPED, 5, 5).unwrap();
    let s = models.load_model(load(SHIPPED, 5)).await.unwrap().into_inner();
    assert_eq!(s.versions, vec![4, 5]);
    // A reload (and SIGHUP) of a new version.
    save_test_model(root.path(), SHIPPED, 6, 6).unwrap();
    models.reload_model(reload("")).await.unwrap();
    assert_eq!(served(&d, SHIPPED), vec![5, 6]);
    let e = policy.get_action(ask(4)).await.unwrap_err();
    assert!(e.message().contains("--keep-versions 2"), "{}", e.message());
    // A rescan does not bring the old ones back.
    models.reload_model(reload(SHIPPED)).await.unwrap();
    assert_eq!(served(&d, SHIPPED), vec![5, 6]);
    // An old version loaded by number stays besides them until a newer version arrives.
    let s = models.load_model(load(SHIPPED, 2)).await.unwrap().into_inner();
    assert_eq!(s.versions, vec![2, 5, 6]);
    assert_eq!(policy.get_action(ask(2)).await.unwrap().into_inner().version, 2);
    save_test_model(root.path(), SHIPPED, 7, 7).unwrap();
    models.reload_model(reload(SHIPPED)).await.unwrap();
    assert_eq!(served(&d, SHIPPED), vec![6, 7]);
    // Nothing was deleted from disk.
    assert_eq!(artifact::versions(root.path(), SHIPPED).unwrap(), (1..=7).collect::<Vec<_>>());
    // A version unloaded on purpose says so.
    models.unload_model(pb::UnloadModelRequest { name: SHIPPED.into(), version: 7 }).await.unwrap();
    let e = policy.get_action(ask(7)).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().contains("unloaded with UnloadModel"), "{}", e.message());
    // A version that never existed is just not there.
    let e = policy.get_action(ask(99)).await.unwrap_err();
    assert!(!e.message().contains("--keep-versions"), "{}", e.message());
}
