//! `prrd`: see [`prr_server::cli`].

// mimalloc: gRPC serving allocates a few small buffers per call; glibc's malloc took ~9% of the
// async workers' time under load.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
fn main() -> std::process::ExitCode {
    prr_server::cli::main()
}
