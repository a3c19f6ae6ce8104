//! Replacing a file all or nothing. Every file ecovla writes — run and bench JSON, dumps,
//! calibration, reports — goes through [`write_atomically`]: the content is written to a
//! temporary file in the destination's folder (`.{name}.*.partial`), flushed to disk, and
//! renamed over the destination only once complete. A run that fails or is killed while
//! writing leaves the previous file untouched; a killed one may leave its `.partial`
//! file behind, which is safe to delete.

use std::fs::File;
use std::io::Write;
use std::path::Path;

use crate::CheckpointError;

/// Replaces `path` with what `fill` writes. `fill` gets the temporary file's path (for
/// writers that open it themselves) and an open handle to it.
pub fn write_atomically(
    path: &Path,
    fill: impl FnOnce(&Path, &mut File) -> Result<(), CheckpointError>,
) -> Result<(), CheckpointError> {
    // tempfile's errors name the temporary file, whose name is random; the destination is
    // what the user asked for, so errors name it and say only what went wrong.
    let io = |e: std::io::Error| CheckpointError::io(path, without_temp_name(e));
    let name = path.file_name().ok_or_else(|| {
        io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "the path names no file",
        ))
    })?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(".{}.", name.to_string_lossy()))
        .suffix(".partial")
        .tempfile_in(dir)
        .map_err(io)?;
    let tmp_path = tmp.path().to_path_buf();
    fill(&tmp_path, tmp.as_file_mut())?;
    let file = tmp.as_file();
    // A temporary file is private (0600); what ecovla writes is for reading.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        file.set_permissions(std::fs::Permissions::from_mode(0o644))
            .map_err(io)?;
    }
    file.sync_all().map_err(io)?;
    tmp.persist(path).map_err(|e| io(e.error))?;
    Ok(())
}

/// The OS error under `e` (tempfile wraps it with the temporary file's name), else `e`'s
/// kind alone.
fn without_temp_name(e: std::io::Error) -> std::io::Error {
    if e.raw_os_error().is_some() {
        return e;
    }
    let os = e
        .get_ref()
        .and_then(|inner| inner.source())
        .and_then(|s| s.downcast_ref::<std::io::Error>())
        .and_then(std::io::Error::raw_os_error);
    match os {
        Some(code) => std::io::Error::from_raw_os_error(code),
        None => std::io::Error::new(e.kind(), e.kind().to_string()),
    }
}

/// Replaces `path` with `contents`.
pub fn write_file_atomically(path: &Path, contents: &[u8]) -> Result<(), CheckpointError> {
    write_atomically(path, |_, file| {
        file.write_all(contents)
            .map_err(|e| CheckpointError::io(path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::process::{Command, Stdio};
    use std::time::{Duration, Instant};

    fn partial_files(dir: &Path) -> Vec<std::path::PathBuf> {
        std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.to_string_lossy().ends_with(".partial"))
            .collect()
    }

    #[test]
    fn replaces_the_file_and_leaves_nothing_behind() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.json");
        std::fs::write(&path, "old").unwrap();
        write_file_atomically(&path, b"new").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new");
        assert!(partial_files(dir.path()).is_empty());
    }

    #[test]
    fn a_failed_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.json");
        std::fs::write(&path, "old").unwrap();
        let err = write_atomically(&path, |_, f| {
            f.write_all(b"half of the n").unwrap();
            Err(CheckpointError::Write {
                file: path.clone(),
                detail: "the writer failed".into(),
            })
        })
        .unwrap_err();
        assert!(err.to_string().contains("the writer failed"), "{err}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "old");
        assert!(partial_files(dir.path()).is_empty());
        let err = write_file_atomically(&dir.path().join("missing/x.json"), b"x").unwrap_err();
        let text = err.to_string();
        assert!(text.contains("missing/x.json"), "{text}");
        // The same failure reads the same every time: no random temporary name in it.
        assert!(!text.contains(".partial"), "{text}");
    }

    const CHILD_ENV: &str = "ECOVLA_ATOMIC_WRITE_CHILD";

    /// Not a test on its own: the process [`a_write_killed_midway_keeps_the_old_file`]
    /// starts and kills. It writes 1 MiB chunks slowly, forever, to the file `CHILD_ENV`
    /// names.
    #[test]
    #[ignore = "run by a_write_killed_midway_keeps_the_old_file"]
    fn slow_writer_child() {
        let Some(path) = std::env::var_os(CHILD_ENV) else {
            return;
        };
        let chunk = vec![b'n'; 1 << 20];
        let _ = write_atomically(Path::new(&path), |_, f| loop {
            f.write_all(&chunk).unwrap();
            f.flush().unwrap();
            std::thread::sleep(Duration::from_millis(20));
        });
    }

    #[test]
    fn a_write_killed_midway_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("dump.safetensors");
        std::fs::write(&path, "the previous, complete file").unwrap();
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "atomic::tests::slow_writer_child", "--ignored"])
            .env(CHILD_ENV, &path)
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        // Wait until the child is well into its write: a few MiB in the partial file.
        let start = Instant::now();
        loop {
            let written: u64 = partial_files(dir.path())
                .iter()
                .filter_map(|p| std::fs::metadata(p).ok())
                .map(|m| m.len())
                .sum();
            if written >= 3 << 20 {
                break;
            }
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "the child never started writing"
            );
            assert!(child.try_wait().unwrap().is_none(), "the child exited");
            std::thread::sleep(Duration::from_millis(10));
        }
        child.kill().unwrap();
        child.wait().unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "the previous, complete file"
        );
        // The killed write's partial file is what it leaves, under a name that says so.
        let left = partial_files(dir.path());
        assert_eq!(left.len(), 1, "{left:?}");
        assert!(left[0]
            .file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with(".dump.safetensors."));
    }
}
