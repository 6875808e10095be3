//! `prrctl`: see the library, [`prrctl`].

// mimalloc, as prrd: `prrctl bench` runs on the same cores as the daemon it measures.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = prrctl::Cli::parse();
    let runtime = match tokio::runtime::Runtime::new() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("prrctl: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut stdout = std::io::stdout();
    match runtime.block_on(prrctl::run(cli, &mut stdout)) {
        Ok(code) => ExitCode::from(u8::try_from(code).unwrap_or(1)),
        Err(e) => {
            eprintln!("prrctl: {e:#}");
            ExitCode::FAILURE
        }
    }
}
