//! The cost of an idle poll with 1 and 100 versions present, on moto's S3 server (from
//! scripts/setup.sh) and on a local folder: `cargo run --release -p prr-repository --example
//! poll_cost`. Prints a Markdown table for docs/model-repository.md.
#[path = "../tests/support/mod.rs"]
mod support;

use std::time::{Duration, Instant};

use prr_repository::{Counters, Repository, Watcher};

/// Idle polls timed per row.
const POLLS: u32 = 50;

/// Publishes `versions` versions, polls once, then times [`POLLS`] idle polls: (median, max, the
/// requests of one idle poll).
async fn measure(repo: Repository, versions: u32, src: &std::path::Path) -> (Duration, Duration, Counters) {
    let folder = support::version_folder(src, "cart", &[("L0", &[7u8; 4096]), ("L1.1", &[8u8; 4096])]);
    for _ in 0..versions {
        repo.publish("cart", &folder).await.unwrap();
    }
    let mut watcher = Watcher::new(repo.clone());
    assert_eq!(watcher.poll().await.unwrap().added.len(), versions as usize);
    let mut times = Vec::new();
    let before = repo.counters();
    for _ in 0..POLLS {
        let t = Instant::now();
        assert!(watcher.poll().await.unwrap().is_empty());
        times.push(t.elapsed());
    }
    let total = repo.counters().since(&before);
    let per_poll = Counters {
        lists: total.lists / u64::from(POLLS),
        gets: total.gets / u64::from(POLLS),
        puts: total.puts / u64::from(POLLS),
        deletes: total.deletes / u64::from(POLLS),
        errors: total.errors / u64::from(POLLS),
        http_requests: total.http_requests / u64::from(POLLS),
        lost_creates: 0,
    };
    times.sort();
    (times[times.len() / 2], times[times.len() - 1], per_poll)
}

// Public: tests/src/bin/bench-propagation.rs prints this table too.
#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
pub async fn main() {
    let moto = support::Moto::start();
    let local = tempfile::tempdir().unwrap();
    let src = tempfile::tempdir().unwrap();
    println!("| store | versions | objects | idle poll median | max | LISTs | GETs | HTTP requests |");
    println!("|---|---|---|---|---|---|---|---|");
    for versions in [1, 100] {
        let rows = [
            ("moto (S3)", moto.repository(&format!("bench-{versions}"))),
            (
                "local folder",
                Repository::open(local.path().join(versions.to_string()).to_str().unwrap(), Default::default())
                    .unwrap(),
            ),
        ];
        for (name, repo) in rows {
            let (median, max, c) = measure(repo, versions, &src.path().join(format!("{name}-{versions}"))).await;
            println!(
                "| {name} | {versions} | {} | {:.2} ms | {:.2} ms | {} | {} | {} |",
                versions * 4,
                median.as_secs_f64() * 1e3,
                max.as_secs_f64() * 1e3,
                c.lists,
                c.gets,
                c.http_requests
            );
        }
    }
}
