//! What the `ecovla` binary's test files share: the binary, the repository, and running a
//! command that must succeed or must fail with an error message (never a panic).

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn ecovla() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ecovla"))
}

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Runs `cmd`, asserting success; returns stdout.
pub fn ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("running ecovla");
    assert!(
        out.status.success(),
        "{cmd:?} failed:\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Runs `cmd`, asserting failure; returns stderr.
pub fn fails(cmd: &mut Command) -> String {
    let out = cmd.output().expect("running ecovla");
    assert!(!out.status.success(), "{cmd:?} unexpectedly succeeded");
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        !err.contains("panicked"),
        "a panic is not an error message: {err}"
    );
    err
}
