//! What the fuzz targets share: the readers that take a path get the fuzzer's bytes as a
//! file in a fresh temporary folder, and what loads is touched, so a reader that defers its
//! checks to first use is exercised too.

use std::path::{Path, PathBuf};

use ecovla_checkpoint::Checkpoint;

/// A temporary folder holding `files` (name, bytes); dropped with the returned guard.
pub fn folder(files: &[(&str, &[u8])]) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("a temporary folder");
    for (name, bytes) in files {
        let path = dir.path().join(name);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).expect("a subfolder");
        }
        std::fs::write(&path, bytes).expect("writing a fuzz input");
    }
    let root = dir.path().to_path_buf();
    (dir, root)
}

/// Opens `path` as a checkpoint with a 256 MiB memory cap and reads every tensor it holds.
pub fn load_checkpoint(path: &Path) {
    let options = ecovla_checkpoint::LoadOptions::default().memory_cap(256 << 20);
    let Ok(ckpt) = Checkpoint::open_with(path, &options) else {
        return;
    };
    for (_, t) in ckpt.iter() {
        if t.numel() <= 1 << 16 {
            let _ = t.to_f32_vec();
        }
        let _ = t.weight_view();
    }
}
