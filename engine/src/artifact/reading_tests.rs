//! Careful reading of model folders: non-regular files, size limits, symlinks leaving the root.
use std::fs;
use std::os::unix::fs::symlink;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::manifest::sha256_hex;
use super::tests::saved;
use super::*;
use crate::error::Error;

/// Makes a FIFO at `path` (nobody ever writes to it).
fn mkfifo(path: &Path) {
    let status = std::process::Command::new("mkfifo").arg(path).status().expect("mkfifo runs");
    assert!(status.success(), "mkfifo {}", path.display());
}

/// Runs `f` on a thread and fails the test if it has not returned within 10 s (a FIFO that
/// blocks the reader would hang it for ever).
fn promptly<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    rx.recv_timeout(Duration::from_secs(10)).expect("the read returned instead of blocking")
}

fn refusal(dir: &Path, limits: &ReadLimits) -> (PathBuf, String) {
    match read(dir, limits) {
        Err(Error::Artifact { path, reason }) => (path, reason),
        other => panic!("expected an artifact error, got {other:?}"),
    }
}

#[test]
fn fifos_are_refused_without_blocking() {
    for file in [MANIFEST, "L1.1.onnx"] {
        let (root, dir) = saved(false);
        fs::remove_file(dir.join(file)).unwrap();
        mkfifo(&dir.join(file));
        let limits = ReadLimits::within(root.path());
        let started = Instant::now();
        let (path, reason) = promptly(move || refusal(&dir, &limits));
        assert!(started.elapsed() < Duration::from_secs(5));
        assert_eq!(path.file_name().unwrap(), file);
        assert!(reason.contains("is a FIFO, not a regular file"), "{reason}");
    }
}

#[test]
fn devices_sockets_and_folders_are_refused() {
    let (_root, dir) = saved(false);
    // No root: the symlink may point anywhere, but what it points to must be a regular file.
    fs::remove_file(dir.join("L0.onnx")).unwrap();
    symlink("/dev/zero", dir.join("L0.onnx")).unwrap();
    let (path, reason) = promptly(move || refusal(&dir, &ReadLimits::default()));
    assert_eq!(path.file_name().unwrap(), "L0.onnx");
    assert!(reason.contains("a character device"), "{reason}");

    let (_root, dir) = saved(false);
    fs::remove_file(dir.join("L1.2.onnx")).unwrap();
    let _socket = std::os::unix::net::UnixListener::bind(dir.join("L1.2.onnx")).unwrap();
    let (path, reason) = refusal(&dir, &ReadLimits::default());
    assert_eq!(path, dir.join("L1.2.onnx"));
    assert!(reason.contains("a socket"), "{reason}");

    let (_root, dir) = saved(false);
    fs::remove_file(dir.join(MANIFEST)).unwrap();
    fs::create_dir(dir.join(MANIFEST)).unwrap();
    let (path, reason) = refusal(&dir, &ReadLimits::default());
    assert_eq!(path, dir.join(MANIFEST));
    assert!(reason.contains("a folder"), "{reason}");
}

#[test]
fn files_over_the_limit_are_refused() {
    let (_root, dir) = saved(false);
    let size = fs::metadata(dir.join("L0.onnx")).unwrap().len();
    let manifest = fs::metadata(dir.join(MANIFEST)).unwrap().len();
    assert!(size > manifest, "L0.onnx is the biggest file");
    let limits = ReadLimits { max_file_bytes: size - 1, root: None };
    let (path, reason) = refusal(&dir, &limits);
    assert_eq!(path, dir.join("L0.onnx"));
    assert!(reason.contains(&format!("is {size} bytes, over the limit of {} bytes", size - 1)), "{reason}");
    assert!(reason.contains("--max-model-file-mb"), "{reason}");
    // At the limit it loads.
    read(&dir, &ReadLimits { max_file_bytes: size, root: None }).unwrap();
}

#[test]
fn symlinks_leaving_the_root_are_refused_and_those_inside_work() {
    let (root, dir) = saved(false);
    let outside = tempfile::tempdir().unwrap();
    let limits = ReadLimits::within(root.path());
    // A module file linked to a copy inside the root loads; the same copy outside does not.
    let inside = root.path().join("shared-L0.onnx");
    fs::rename(dir.join("L0.onnx"), &inside).unwrap();
    symlink(&inside, dir.join("L0.onnx")).unwrap();
    let folder = read(&dir, &limits).unwrap();
    assert_eq!(folder.modules[0].bytes, fs::read(&inside).unwrap());
    let away = outside.path().join("L0.onnx");
    fs::rename(&inside, &away).unwrap();
    fs::remove_file(dir.join("L0.onnx")).unwrap();
    symlink(&away, dir.join("L0.onnx")).unwrap();
    let (path, reason) = refusal(&dir, &limits);
    assert_eq!(path, dir.join("L0.onnx"));
    assert!(reason.contains("outside the models root"), "{reason}");
    // Without a root the link is followed.
    read(&dir, &ReadLimits::default()).unwrap();

    // A whole version folder linked from outside.
    let (root, dir) = saved(false);
    let elsewhere = outside.path().join("7");
    fs::rename(&dir, &elsewhere).unwrap();
    let linked = root.path().join("corrupt").join("7");
    symlink(&elsewhere, &linked).unwrap();
    let (path, reason) = refusal(&linked, &ReadLimits::within(root.path()));
    assert_eq!(path, linked);
    assert!(reason.contains("outside the models root"), "{reason}");
}

#[test]
fn the_bytes_returned_are_the_bytes_checked() {
    let (root, dir) = saved(false);
    let folder = read(&dir, &ReadLimits::within(root.path())).unwrap();
    let manifest = read_manifest(&dir).unwrap();
    assert_eq!(folder.modules.len(), 3);
    for (file, entry) in folder.modules.iter().zip(&manifest.modules) {
        assert_eq!(file.path, dir.join(&entry.file));
        assert_eq!(sha256_hex(&file.bytes), entry.sha256);
        assert_eq!(file.bytes, fs::read(&file.path).unwrap());
    }
    // Changing the files afterwards changes nothing read.
    fs::write(dir.join("L0.onnx"), b"replaced").unwrap();
    assert_eq!(sha256_hex(&folder.modules[0].bytes), manifest.modules[0].sha256);
}
