//! The repository poll's cost (prr-repository's `poll_cost` example: idle polls with 1 and 100
//! versions), then version propagation over one trainer and three serving replicas on moto's S3
//! server: submits small jobs one after another and prints, for each, the time from its SUCCEEDED
//! (WatchJob) to served by every replica (`GetAction` with version 0 answering with it), then p50
//! and max. `make bench-propagation` builds it with `prrd-under-test` and runs it.
use std::time::Duration;

use clap::Parser;
use prr_tests::cluster::{Cluster, Options, small_transfer};

// Its fixture exports more than the example uses.
#[allow(unused_imports)]
#[path = "../../../repository/examples/poll_cost.rs"]
mod poll_cost;

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Version propagation: job end to served by every replica.
#[derive(Parser)]
struct Args {
    /// Jobs, one after another: one version each.
    #[arg(long, default_value_t = 10)]
    versions: u32,
    /// Serving replicas.
    #[arg(long, default_value_t = 3)]
    replicas: usize,
    /// `--repository-poll-secs` of every prrd, in milliseconds.
    #[arg(long, default_value_t = 1000)]
    poll_ms: u64,
}

fn ms(d: Duration) -> String {
    format!("{:.0} ms", d.as_secs_f64() * 1e3)
}

fn main() {
    let args = Args::parse();
    println!("repository poll cost, idle (repository/examples/poll_cost.rs):");
    poll_cost::main();
    println!();
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build();
    runtime.expect("a tokio runtime").block_on(propagation(args));
}

async fn propagation(args: Args) {
    let poll = Duration::from_millis(args.poll_ms);
    let mut cluster = Cluster::start(Options { replicas: args.replicas, trainer: true, poll }).await;
    println!(
        "version propagation: 1 trainer, {} serving replicas, moto on loopback, --repository-poll-secs {}",
        args.replicas,
        ms(poll)
    );
    println!("| version | job (submit to SUCCEEDED) | SUCCEEDED to served by every replica | each replica |");
    println!("|---|---|---|---|");
    let mut all = Vec::new();
    for i in 0..args.versions {
        let submitted = std::time::Instant::now();
        let (job, ended) = cluster.run_job(small_transfer(&format!("bench{i}"), u64::from(i))).await;
        assert_eq!(job.state, prr_proto::v1::JobState::Succeeded as i32, "{job:?}");
        let took = cluster.wait_served(job.result_version, ended, Duration::from_secs(120)).await;
        let every = *took.iter().max().expect("a replica");
        let each: Vec<String> = took.iter().map(|d| ms(*d)).collect();
        println!("| {} | {} | {} | {} |", job.result_version, ms(ended - submitted), ms(every), each.join(", "));
        all.push(every);
    }
    all.sort();
    // Nearest rank.
    let p50 = all[all.len().div_ceil(2) - 1];
    println!(
        "version propagation, job end to served by every replica, over {} versions: p50 {}, max {}",
        all.len(),
        ms(p50),
        ms(*all.last().expect("a version"))
    );
}
