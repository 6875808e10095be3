//! Writes a random model of the shipped model's shape (27 observations, 4 actions, modules L0,
//! L1.1 and L1.2, tasks key1 and key2) for benchmarks: `prr-test-model ROOT [NAME] [VERSION] [SEED]`.
use std::path::PathBuf;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(root) = args.first().map(PathBuf::from) else {
        eprintln!("usage: prr-test-model ROOT [NAME] [VERSION] [SEED]");
        return ExitCode::from(64);
    };
    let name = args.get(1).map_or("fetch-the-key", String::as_str);
    let parse = |i: usize, default: u64| args.get(i).map_or(Ok(default), |s| s.parse::<u64>());
    let (Ok(version), Ok(seed)) = (parse(2, 1), parse(3, 1)) else {
        eprintln!("prr-test-model: VERSION and SEED must be numbers");
        return ExitCode::from(64);
    };
    match prr_tests::save_test_model(&root, name, version as u32, seed) {
        Ok(dir) => {
            println!("{}", dir.display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("prr-test-model: {e}");
            ExitCode::FAILURE
        }
    }
}
