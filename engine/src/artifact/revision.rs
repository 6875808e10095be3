//! The git revision this build was made from. `build.rs` records it at build time (vergen-gitcl
//! runs `git` there), so it does not depend on the folder the program later runs in.

/// `git rev-parse HEAD` of the source tree this crate was built from, or `unknown` when it was
/// built without git (from a source tarball, or with no `git` on PATH).
pub const GIT_REVISION: &str = env!("VERGEN_GIT_SHA");

/// [`GIT_REVISION`], as [`Provenance::git_revision`](super::Provenance::git_revision) records it.
pub fn git_revision() -> String {
    GIT_REVISION.to_string()
}
