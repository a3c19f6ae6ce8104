//! `docs/adding-an-architecture.md` promises that every command in it is run by a test or by
//! CI. This test reads the guide's ```sh blocks and, line by line:
//!
//! - `cargo build …` and `cargo run …` are executed here, in the guide's order, from the
//!   workspace root, into a target directory of their own (`--target-dir` under
//!   `CARGO_TARGET_TMPDIR`; `target/` in the command's arguments is rewritten to it);
//! - `cargo test -p PKG …` (optionally behind `VAR=value`) must name a workspace member,
//!   which CI's `cargo test --workspace` (in `.ci/run`) runs;
//! - anything else fails the test: a new kind of command needs a way to be checked first.

use std::path::{Path, PathBuf};
use std::process::Command;

use ecovla_tests::workspace_root;

fn guide() -> String {
    std::fs::read_to_string(workspace_root().join("docs/adding-an-architecture.md")).unwrap()
}

/// The command lines of the guide's ```sh blocks, in order.
fn shell_commands(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut in_sh = false;
    for line in text.lines() {
        let t = line.trim();
        if let Some(info) = t.strip_prefix("```") {
            in_sh = !in_sh && matches!(info.trim(), "sh" | "bash" | "shell" | "console");
            continue;
        }
        if in_sh && !t.is_empty() && !t.starts_with('#') {
            out.push(t.trim_start_matches("$ ").to_string());
        }
    }
    out
}

fn workspace_packages() -> Vec<String> {
    let root = workspace_root();
    let manifest: toml::Table = std::fs::read_to_string(root.join("Cargo.toml"))
        .unwrap()
        .parse()
        .unwrap();
    let members = manifest["workspace"]["members"].as_array().unwrap();
    members
        .iter()
        .map(|m| {
            let text =
                std::fs::read_to_string(root.join(m.as_str().unwrap()).join("Cargo.toml")).unwrap();
            let t: toml::Table = text.parse().unwrap();
            t["package"]["name"].as_str().unwrap().to_string()
        })
        .collect()
}

#[test]
fn the_guide_has_the_commands_it_promises() {
    let cmds = shell_commands(&guide());
    assert!(cmds
        .iter()
        .any(|c| c.starts_with("cargo build -p ecovla-example-vit-llama-mlp")));
    assert!(cmds.iter().any(|c| c.contains(" models --plugin ")));
    assert!(cmds
        .iter()
        .any(|c| c.contains(" run --config ") && c.contains("--plugin")));
    assert!(cmds
        .iter()
        .any(|c| c.contains("cargo test -p ecovla-tests --test plugins")));
}

#[test]
fn every_cargo_test_in_the_guide_is_covered_by_ci() {
    let ci = std::fs::read_to_string(workspace_root().join(".ci/run")).unwrap();
    assert!(
        ci.contains("cargo test --workspace"),
        ".ci/run runs the workspace tests"
    );
    let packages = workspace_packages();
    for cmd in shell_commands(&guide()) {
        let words: Vec<&str> = cmd
            .split_whitespace()
            .skip_while(|w| w.contains('=') && !w.starts_with('-'))
            .collect();
        if words.get(..2) != Some(&["cargo", "test"][..]) {
            continue;
        }
        let p = words
            .iter()
            .position(|w| *w == "-p")
            .and_then(|i| words.get(i + 1))
            .unwrap_or_else(|| panic!("`{cmd}`: name the package with -p"));
        assert!(
            packages.iter().any(|k| k == p),
            "`{cmd}`: {p} is not a workspace member"
        );
    }
}

#[test]
fn every_build_and_run_command_in_the_guide_succeeds() {
    let target: PathBuf = Path::new(env!("CARGO_TARGET_TMPDIR")).join("plugins");
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let mut ran = 0;
    for cmd in shell_commands(&guide()) {
        let words: Vec<&str> = cmd.split_whitespace().collect();
        // `VAR=value cargo test …` is a cargo test too.
        let bare: Vec<&str> = words
            .iter()
            .copied()
            .skip_while(|w| w.contains('='))
            .collect();
        match bare.get(..2) {
            Some(["cargo", "test"]) => continue,
            Some(["cargo", "build"]) | Some(["cargo", "run"]) if bare.len() == words.len() => {}
            _ => panic!("`{cmd}` is neither run by this test nor covered by CI"),
        }
        let rest = words[2..].iter().map(|w| {
            // Paths into the default target dir go to this test's target dir.
            match w.strip_prefix("target/") {
                Some(tail) => target.join(tail).display().to_string(),
                None => (*w).to_string(),
            }
        });
        let out = Command::new(&cargo)
            .arg(words[1])
            .args(["--locked", "--offline", "--target-dir"])
            .arg(&target)
            .args(rest)
            .current_dir(workspace_root())
            .env_remove("CARGO_TARGET_DIR")
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "`{cmd}` failed:\n{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        if cmd.contains(" models --plugin ") {
            assert!(
                stdout.contains("vit-llama-mlp")
                    && stdout.contains("plugin ")
                    && stdout.contains("static"),
                "{stdout}"
            );
            // Listing a plugin says what loading one means.
            assert!(
                stdout.contains("a plugin is native code")
                    && stdout.contains("with your user's rights"),
                "{stdout}"
            );
        }
        if cmd.contains(" run --config ") {
            assert!(
                stdout.contains("vit-llama-mlp") && stdout.contains("steps"),
                "{stdout}"
            );
        }
        ran += 1;
    }
    assert_eq!(ran, 3, "the guide's build, models and run commands");
}
