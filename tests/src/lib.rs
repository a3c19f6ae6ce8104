//! Workspace-level integration tests live in `tests/tests/`; this library holds what several
//! of them share.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The workspace root (the parent of this crate).
pub fn workspace_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the workspace root")
}

/// The plugin crates the dylib tests load, by package name.
pub const PLUGIN_PACKAGES: &[&str] = &[
    "ecovla-example-vit-llama-mlp",
    "ecovla-test-plugin-no-entry",
    "ecovla-test-plugin-bad-abi",
    "ecovla-test-plugin-bad-version",
    "ecovla-openvla-oft-plugin",
    "ecovla-pi05-plugin",
];

/// The command [`plugin_dir`] runs (also what `docs/adding-an-architecture.md` shows), with
/// the target directory and extra packages appended by the caller.
pub fn plugin_build_args(packages: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = ["build", "--locked", "--offline", "--lib"]
        .map(String::from)
        .to_vec();
    for p in packages {
        args.push("-p".into());
        args.push((*p).into());
    }
    args
}

/// Builds the plugin `cdylib`s once per test process, with the same cargo that runs the
/// tests, into a target directory of their own under `tmp` (an integration test's
/// `env!("CARGO_TARGET_TMPDIR")`, so it works from a clean clone and with any outer target
/// dir), and returns the directory holding the shared libraries.
pub fn plugin_dir(tmp: &Path) -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| build_plugins(tmp, PLUGIN_PACKAGES))
}

/// `cargo build --lib -p …` of `packages` into `tmp/plugins`; panics with cargo's output
/// when the build fails.
pub fn build_plugins(tmp: &Path, packages: &[&str]) -> PathBuf {
    let target = tmp.join("plugins");
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let out = Command::new(cargo)
        .args(plugin_build_args(packages))
        .arg("--target-dir")
        .arg(&target)
        .current_dir(workspace_root())
        .env_remove("CARGO_TARGET_DIR")
        .output()
        .expect("running cargo to build the plugins");
    assert!(
        out.status.success(),
        "building the plugins failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    target.join("debug")
}

/// The shared library file of a `cdylib` crate (`libname.so`, `libname.dylib`,
/// `name.dll`), given its package name.
pub fn library_path(dir: &Path, package: &str) -> PathBuf {
    dir.join(format!(
        "{}{}{}",
        std::env::consts::DLL_PREFIX,
        package.replace('-', "_"),
        std::env::consts::DLL_SUFFIX
    ))
}
