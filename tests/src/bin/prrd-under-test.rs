//! `prrd` built inside prr-tests, so that the process tests can run the real binary
//! (`CARGO_BIN_EXE_prrd-under-test`) without building another package.
fn main() -> std::process::ExitCode {
    prr_server::cli::main()
}
