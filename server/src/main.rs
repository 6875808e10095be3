//! `prrd`: see [`prr_server::cli`].
fn main() -> std::process::ExitCode {
    prr_server::cli::main()
}
