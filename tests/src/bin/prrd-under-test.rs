//! `prrd` built inside prr-tests, so that the process tests can run the real binary
//! (`CARGO_BIN_EXE_prrd-under-test`) without building another package; `make test` gives it to
//! the Python and duel-game tests too. It is `server/src/main.rs` (the same allocator) under
//! another name.

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
fn main() -> std::process::ExitCode {
    prr_server::cli::main()
}
