//! Hot reload: new versions are added and reloaded while clients run steady load, and no request
//! fails; "latest" moves from one version to the next exactly once.
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use prr_proto::v1 as pb;
use prr_tests::{OBS, SHIPPED, TestDaemon, observations, root_with_test_model, save_test_model};

use crate::policy::request;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reload_under_steady_load_fails_no_request() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let stop = Arc::new(AtomicBool::new(false));
    let obs = observations(1, 1, OBS);
    let clients: Vec<_> = (0..8)
        .map(|i| {
            let (mut p, stop, obs) = (d.policy(), stop.clone(), obs.clone());
            tokio::spawn(async move {
                let mut versions = Vec::new();
                while !stop.load(Ordering::SeqCst) {
                    let task = if i % 2 == 0 { "key1" } else { "key2" };
                    let r = p.get_action(request(task, &obs)).await.expect("no request fails during a reload");
                    versions.push(r.into_inner().version);
                }
                versions
            })
        })
        .collect();
    let mut m = d.models();
    tokio::time::sleep(Duration::from_millis(200)).await;
    save_test_model(root.path(), SHIPPED, 2, 2).unwrap();
    let r = m.reload_model(pb::ReloadModelRequest { name: SHIPPED.into() }).await.unwrap().into_inner();
    assert_eq!((r.models[0].latest_version, r.models[0].loaded.clone()), (2, vec![2]));
    tokio::time::sleep(Duration::from_millis(200)).await;
    // A broken version 3 is reported while 2 goes on serving.
    let dir = save_test_model(root.path(), SHIPPED, 3, 3).unwrap();
    std::fs::write(dir.join("prr.json"), b"{").unwrap();
    let r = m.reload_model(pb::ReloadModelRequest { name: String::new() }).await.unwrap().into_inner();
    assert_eq!(r.models[0].latest_version, 2);
    assert_eq!(r.models[0].failures.len(), 1);
    tokio::time::sleep(Duration::from_millis(200)).await;
    stop.store(true, Ordering::SeqCst);
    for c in clients {
        let versions = c.await.expect("a client task panicked");
        assert!(versions.len() > 10, "only {} requests", versions.len());
        assert_eq!(versions.first(), Some(&1));
        assert_eq!(versions.last(), Some(&2));
        // Never back to an older version once a newer one answered.
        assert!(versions.windows(2).all(|w| w[0] <= w[1]), "latest went backwards");
    }
}
