//! The repository against a real S3-compatible server (moto, from scripts/setup.sh) and against a
//! local folder: publish, list, fetch, racing writers, interrupted uploads, corruption, the sweep,
//! an outage of the store, and the cost of an idle poll.
mod support;

use std::collections::BTreeSet;
use std::path::Path;
use std::time::Duration;

use prr_repository::{Error, Repository, VersionRef, Watcher};
use support::{Backend, version_folder};

fn v(model: &str, version: u32) -> VersionRef {
    VersionRef { model: model.into(), version }
}

fn shipped(model: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models").join(model).join("1")
}

/// Runs `case` on a moto bucket and on a local folder, as two tests.
macro_rules! on_both {
    ($case:ident, $s3:ident, $local:ident) => {
        #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
        async fn $s3() {
            $case(&Backend::s3()).await;
        }
        #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
        async fn $local() {
            $case(&Backend::local()).await;
        }
    };
}

async fn publish_list_fetch(backend: &Backend) {
    let repo = backend.repository();
    let src = shipped("duel");
    assert_eq!(repo.publish("duel", &src).await.unwrap(), 1);
    assert_eq!(repo.publish("duel", &src).await.unwrap(), 2);
    let listing = repo.list().await.unwrap();
    assert_eq!(listing.served, vec![v("duel", 1), v("duel", 2)]);
    assert!(listing.refused.is_empty(), "{:?}", listing.refused);

    let out = tempfile::tempdir().unwrap();
    let dest = out.path().join("duel").join("2");
    let fetched = repo.fetch("duel", 2, &dest).await.unwrap();
    assert_eq!(fetched.files, 4);
    for file in ["L0.onnx", "L1.1.onnx", "L1.2.onnx", "L1.3.onnx"] {
        assert_eq!(std::fs::read(dest.join(file)).unwrap(), std::fs::read(src.join(file)).unwrap(), "{file}");
    }
    // The manifest is the source's, its version set to the one published.
    let read = |p: &Path| -> serde_json::Value { serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap() };
    let (mut source, fetched_manifest) = (read(&src.join("prr.json")), read(&dest.join("prr.json")));
    source["version"] = 2.into();
    assert_eq!(fetched_manifest, source);
    // Only the version folder is left in the parent: the temporary folder was renamed.
    let names: Vec<_> = std::fs::read_dir(out.path().join("duel")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names, vec![std::ffi::OsString::from("2")]);
    assert!(matches!(repo.fetch("duel", 2, &dest).await, Err(Error::DestinationExists { .. })));
    let missing = repo.fetch("duel", 3, &out.path().join("3")).await.unwrap_err();
    assert!(missing.to_string().contains("duel/3/prr.json: no manifest"), "{missing}");
}
on_both!(publish_list_fetch, publish_list_fetch_on_s3, publish_list_fetch_on_local_folder);

/// Two writers (separate clients) publish 8 versions each at once: versions 1 to 16, each one
/// writer's complete files.
async fn racing_writers(backend: &Backend) {
    let src = tempfile::tempdir().unwrap();
    let mut tasks = Vec::new();
    let mut writers = Vec::new();
    // Each round starts both publishes at once, so that they collide.
    let barrier = std::sync::Arc::new(tokio::sync::Barrier::new(2));
    for writer in 0..2 {
        let barrier = barrier.clone();
        let repo = backend.repository();
        writers.push(repo.clone());
        let folders: Vec<_> = (0..8)
            .map(|round| {
                let l0 = format!("writer {writer} round {round} L0");
                let l1 = format!("writer {writer} round {round} L1.1");
                version_folder(
                    &src.path().join(format!("w{writer}-r{round}")),
                    "race",
                    &[("L0", l0.as_bytes()), ("L1.1", l1.as_bytes())],
                )
            })
            .collect();
        tasks.push(tokio::spawn(async move {
            let mut got = Vec::new();
            for folder in folders {
                barrier.wait().await;
                got.push(repo.publish("race", &folder).await.unwrap());
            }
            got
        }));
    }
    let mut numbers = Vec::new();
    for t in tasks {
        numbers.extend(t.await.unwrap());
    }
    numbers.sort();
    assert_eq!(numbers, (1..=16).collect::<Vec<_>>(), "each publish got its own number, none lost");
    // The writers did collide: some claims found their number taken and moved on.
    let lost: u64 = writers.iter().map(|w| w.counters().lost_creates).sum();
    assert!(lost > 0, "no collision in 16 racing publishes: the race was not exercised");

    let repo = backend.repository();
    let listing = repo.list().await.unwrap();
    assert_eq!(listing.served, (1..=16).map(|n| v("race", n)).collect::<Vec<_>>());
    let out = tempfile::tempdir().unwrap();
    let mut authors = BTreeSet::new();
    for n in 1..=16 {
        let dest = out.path().join(n.to_string());
        repo.fetch("race", n, &dest).await.unwrap();
        let l0 = std::fs::read_to_string(dest.join("L0.onnx")).unwrap();
        let l1 = std::fs::read_to_string(dest.join("L1.1.onnx")).unwrap();
        let author = l0.strip_suffix(" L0").unwrap().to_string();
        assert_eq!(l1, format!("{author} L1.1"), "version {n} mixes two writers' files");
        assert!(authors.insert(author), "version {n} repeats a publish");
    }
    assert_eq!(authors.len(), 16);
}
on_both!(racing_writers, racing_writers_on_s3, racing_writers_on_local_folder);

/// A writer killed mid-upload: files up and no manifest (version 2), or a manifest whose file is
/// missing (version 3). Neither is served, the next publish takes 4, and the sweep removes version
/// 2 after its grace period and not before.
async fn interrupted_upload(backend: &Backend) {
    let repo = backend.repository();
    let src = tempfile::tempdir().unwrap();
    let folder = version_folder(src.path(), "cart", &[("L0", b"weights")]);
    assert_eq!(repo.publish("cart", &folder).await.unwrap(), 1);
    backend.put_raw("cart/2/.claim", b"{}").await;
    backend.put_raw("cart/2/L0.onnx", b"half").await;
    let manifest =
        std::fs::read_to_string(folder.join("prr.json")).unwrap().replace("\"version\": 1", "\"version\": 3");
    backend.put_raw("cart/3/.claim", b"{}").await;
    backend.put_raw("cart/3/prr.json", manifest.as_bytes()).await;

    let listing = repo.list().await.unwrap();
    assert_eq!(listing.served, vec![v("cart", 1)]);
    let reasons: Vec<_> = listing.refused.iter().map(|r| (r.version, r.to_string())).collect();
    assert_eq!(reasons.len(), 2, "{reasons:?}");
    assert!(reasons[0].1.ends_with("cart/2/prr.json: no manifest prr.json: an upload in progress or interrupted (the sweep removes it after its grace period)"), "{reasons:?}");
    assert!(
        reasons[1].1.ends_with("cart/3/L0.onnx: module file of `L0` is missing (the manifest lists it)"),
        "{reasons:?}"
    );
    let out = tempfile::tempdir().unwrap();
    let err = repo.fetch("cart", 3, &out.path().join("3")).await.unwrap_err();
    assert!(matches!(&err, Error::Refused(r) if r.object.ends_with("cart/3/L0.onnx")), "{err}");
    assert!(!out.path().join("3").exists());

    assert_eq!(repo.publish("cart", &folder).await.unwrap(), 4);

    // Store times may have one-second resolution.
    let grace = Duration::from_secs(4);
    let early = repo.sweep(grace).await.unwrap();
    assert_eq!((early.removed.len(), early.kept.clone()), (0, vec![v("cart", 2)]));
    tokio::time::sleep(grace + Duration::from_millis(1100)).await;
    let swept = repo.sweep(grace).await.unwrap();
    assert_eq!((swept.removed, swept.objects, swept.kept), (vec![v("cart", 2)], 2, vec![]));
    let listing = repo.list().await.unwrap();
    assert_eq!(listing.served, vec![v("cart", 1), v("cart", 4)]);
    assert_eq!(listing.refused.iter().map(|r| r.version).collect::<Vec<_>>(), vec![3], "committed versions stay");
}
on_both!(interrupted_upload, interrupted_upload_on_s3, interrupted_upload_on_local_folder);

/// A module file altered in the store: fetch refuses it naming the object, leaves nothing behind,
/// and the previous version still fetches. An unparsable manifest is refused by the listing.
async fn corrupted_object(backend: &Backend) {
    let repo = backend.repository();
    let src = tempfile::tempdir().unwrap();
    let folder = version_folder(src.path(), "cart", &[("L0", b"weights one")]);
    assert_eq!(repo.publish("cart", &folder).await.unwrap(), 1);
    assert_eq!(repo.publish("cart", &folder).await.unwrap(), 2);
    backend.put_raw("cart/2/L0.onnx", b"weights two").await;
    backend.put_raw("cart/3/prr.json", b"{\"format_version\": 1, \"name\": ").await;

    let mut watcher = Watcher::new(backend.repository());
    let changes = watcher.poll().await.unwrap();
    assert_eq!(changes.added, vec![v("cart", 1), v("cart", 2)]);
    assert_eq!(changes.refused.len(), 1);
    assert!(changes.refused[0].to_string().contains("cart/3/prr.json: unparsable manifest"), "{:?}", changes.refused);

    let out = tempfile::tempdir().unwrap();
    let err = repo.fetch("cart", 2, &out.path().join("2")).await.unwrap_err();
    let Error::Refused(refusal) = &err else { panic!("{err}") };
    assert!(refusal.object.ends_with("cart/2/L0.onnx"), "{err}");
    let expected = prr_repository::manifest::sha256_hex(b"weights one");
    assert!(refusal.reason.starts_with(&format!("sha256 mismatch: the manifest says {expected}")), "{err}");
    assert_eq!(std::fs::read_dir(out.path()).unwrap().count(), 0, "nothing left at or next to dest");
    repo.fetch("cart", 1, &out.path().join("1")).await.unwrap();
    assert_eq!(std::fs::read(out.path().join("1/L0.onnx")).unwrap(), b"weights one");
}
on_both!(corrupted_object, corrupted_object_on_s3, corrupted_object_on_local_folder);

/// With 100 versions present, an idle poll is one LIST (one HTTP request on S3) and no GET.
async fn idle_poll_cost(backend: &Backend) {
    let repo = backend.repository();
    let src = tempfile::tempdir().unwrap();
    let folder = version_folder(src.path(), "cart", &[("L0", b"weights")]);
    for n in 1..=100 {
        assert_eq!(repo.publish("cart", &folder).await.unwrap(), n);
    }
    let mut watcher = Watcher::new(repo.clone());
    let before = repo.counters();
    assert_eq!(watcher.poll().await.unwrap().added.len(), 100);
    let first = repo.counters().since(&before);
    assert_eq!((first.lists, first.gets), (1, 100), "the first poll reads every manifest once");

    let before = repo.counters();
    assert!(watcher.poll().await.unwrap().is_empty());
    let idle = repo.counters().since(&before);
    let http = if matches!(backend, Backend::S3(_)) { 1 } else { 0 };
    assert_eq!(
        (idle.lists, idle.gets, idle.puts, idle.deletes, idle.errors, idle.http_requests),
        (1, 0, 0, 0, 0, http),
        "{idle:?}"
    );

    // One new version costs one GET more.
    repo.publish("cart", &folder).await.unwrap();
    let before = repo.counters();
    assert_eq!(watcher.poll().await.unwrap().added, vec![v("cart", 101)]);
    assert_eq!(repo.counters().since(&before).gets, 1);
    assert_eq!(watcher.served().len(), 101);

    // A version whose manifest is deleted is reported removed, at no GET.
    use object_store::ObjectStoreExt as _;
    repo.object_store().delete(&v("cart", 7).path("prr.json")).await.unwrap();
    let before = repo.counters();
    let changes = watcher.poll().await.unwrap();
    assert_eq!((changes.added, changes.removed), (vec![], vec![v("cart", 7)]));
    assert_eq!(changes.refused.len(), 1, "{:?}", changes.refused);
    assert_eq!(repo.counters().since(&before).gets, 0);
    assert_eq!(watcher.served().len(), 100);
}
on_both!(idle_poll_cost, idle_poll_cost_on_s3, idle_poll_cost_on_local_folder);

/// The S3 server stopped: the poll fails (counted) and the watcher keeps what it had; after a
/// restart on the same port (moto starts empty: the versions are written again, same bytes) a
/// version published later arrives, and nothing else is reported.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn store_outage_on_s3() {
    let mut moto = support::Moto::start();
    let repo = moto.repository("m");
    let src = tempfile::tempdir().unwrap();
    let one = version_folder(&src.path().join("1"), "cart", &[("L0", b"one")]);
    let two = version_folder(&src.path().join("2"), "cart", &[("L0", b"two")]);
    repo.publish("cart", &one).await.unwrap();
    let mut watcher = Watcher::new(repo.clone());
    assert_eq!(watcher.poll().await.unwrap().added, vec![v("cart", 1)]);

    moto.stop();
    let before = repo.counters();
    let err = watcher.poll().await.unwrap_err();
    assert!(matches!(&err, Error::Store { operation: "LIST", .. }), "{err}");
    assert!(err.to_string().starts_with("s3://models/m/: LIST failed"), "{err}");
    assert_eq!(repo.counters().since(&before).errors, 1);
    assert_eq!(watcher.served(), vec![v("cart", 1)], "what was served is kept");

    moto.restart();
    assert_eq!(repo.publish("cart", &one).await.unwrap(), 1);
    assert_eq!(repo.publish("cart", &two).await.unwrap(), 2);
    let changes = watcher.poll().await.unwrap();
    assert_eq!(changes.added, vec![v("cart", 2)]);
    assert!(changes.removed.is_empty() && changes.refused.is_empty(), "{changes:?}");
}

/// A store without conditional create is refused by publish rather than risking two writers on
/// one version (S3 with `aws_conditional_put=disabled`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn publish_needs_conditional_create() {
    let moto = support::Moto::start();
    let repo = moto.repository_with("m", &[("aws_conditional_put", "disabled")]);
    let src = tempfile::tempdir().unwrap();
    let err = repo.publish("cart", &version_folder(src.path(), "cart", &[("L0", b"x")])).await.unwrap_err();
    assert!(matches!(err, Error::NoConditionalCreate { .. }), "{err}");
    assert!(err.to_string().starts_with("s3://models/m/cart/1/.claim: the store has no conditional create"), "{err}");
    assert!(repo.list().await.unwrap().served.is_empty());
}

/// moto answers a second `If-None-Match: *` create of one key with an error that object_store
/// reports as `AlreadyExists`, and keeps the first object: what publishing relies on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn moto_has_conditional_create() {
    use object_store::{ObjectStoreExt as _, PutMode, PutOptions};
    let moto = support::Moto::start();
    let store = moto.repository("m").object_store().clone();
    let key = object_store::path::Path::from("k");
    let create = || PutOptions { mode: PutMode::Create, ..Default::default() };
    store.put_opts(&key, b"first".to_vec().into(), create()).await.unwrap();
    let second = store.put_opts(&key, b"second".to_vec().into(), create()).await.unwrap_err();
    assert!(matches!(second, object_store::Error::AlreadyExists { .. }), "{second}");
    assert_eq!(store.get(&key).await.unwrap().bytes().await.unwrap().as_ref(), b"first");
}

/// A folder that does not match its manifest, or names another model, is not published.
#[tokio::test]
async fn publish_refuses_a_bad_folder() {
    let root = tempfile::tempdir().unwrap();
    let repo = Repository::open(root.path().join("repo").to_str().unwrap(), Default::default()).unwrap();
    let folder = version_folder(&root.path().join("src"), "cart", &[("L0", b"x")]);
    let err = repo.publish("other", &folder).await.unwrap_err();
    assert!(err.to_string().contains("the manifest names model `cart` version 1"), "{err}");
    std::fs::write(folder.join("L0.onnx"), b"y").unwrap();
    let err = repo.publish("cart", &folder).await.unwrap_err();
    assert!(err.to_string().contains("L0.onnx: sha256 mismatch"), "{err}");
    let err = repo.publish("Cart", &folder).await.unwrap_err();
    assert!(matches!(err, Error::InvalidName { .. }), "{err}");
    assert!(repo.list().await.unwrap().served.is_empty());
}

#[test]
fn locations() {
    let open = |l: &str, store: Vec<(String, String)>| {
        Repository::open(l, prr_repository::Options { store, ..Default::default() })
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    assert_eq!(
        open("ftp://x/y", vec![]),
        "model repository `ftp://x/y`: unknown scheme `ftp://` (a local folder, s3://, gs:// or az://)"
    );
    assert_eq!(open("s3:///prefix", vec![]), "model repository `s3:///prefix`: no bucket or container name");
    let dir = tempfile::tempdir().unwrap();
    let local = dir.path().to_str().unwrap();
    assert!(
        open(local, vec![("aws_region".into(), "x".into())])
            .ends_with("store options apply to object-store URLs, not to a local folder")
    );
    assert!(open("s3://b/p", vec![("no_such_key".into(), "x".into())]).contains("store option `no_such_key`"));
    #[cfg(not(feature = "gcp"))]
    assert!(open("gs://b", vec![]).ends_with("gs:// needs prr-repository built with the `gcp` feature"));
}

/// An object over the size limit is refused without being read, and does not fail the poll.
#[tokio::test]
async fn objects_over_the_size_limit() {
    let root = tempfile::tempdir().unwrap();
    let location = root.path().join("repo");
    let location = location.to_str().unwrap();
    let writer = Repository::open(location, Default::default()).unwrap();
    let folder = version_folder(&root.path().join("src"), "cart", &[("L0", &[1u8; 2000])]);
    writer.publish("cart", &folder).await.unwrap();
    let limited = |max_file_bytes| {
        Repository::open(location, prr_repository::Options { max_file_bytes, ..Default::default() }).unwrap()
    };

    let err = limited(1000).fetch("cart", 1, &root.path().join("out")).await.unwrap_err();
    assert!(
        err.to_string().ends_with("cart/1/L0.onnx: module file of `L0` is 2000 bytes, over the limit of 1000 bytes"),
        "{err}"
    );
    assert!(!root.path().join("out").exists());

    let listing = limited(100).list().await.unwrap();
    assert!(listing.served.is_empty());
    assert!(listing.refused[0].reason.starts_with("the manifest is "), "{:?}", listing.refused);
    assert!(listing.refused[0].reason.ends_with(" bytes, over the limit of 100 bytes"), "{:?}", listing.refused);
}
