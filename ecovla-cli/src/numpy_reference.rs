//! `ecovla bench kernels --compare numpy`: the numpy/OpenBLAS figure of a dense f32 GEMM,
//! timed by `tools/bench_numpy_gemm.py` in a child process right after ecovla's own case of
//! the same shape, so that the two see the same machine (shape by shape, alternating).
//!
//! The child runs without `OPENBLAS_CORETYPE` and `OPENBLAS_L2_SIZE` (a machine may set
//! them to pin OpenBLAS to a slower kernel or a wrong cache size) and with its BLAS pinned
//! to ecovla's thread count; it reports which OpenBLAS kernel ran. Where ecovla's kernels
//! are forced to a lower instruction set (`bench kernels --isa avx2`), the child's
//! OpenBLAS is pinned to the kernel of the same set (`coretype`), so that both sides use
//! the same instructions on the same CPU.

use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// Where the reference script lives in the source tree.
pub const DEFAULT_SCRIPT: &str =
    concat!(env!("CARGO_MANIFEST_DIR"), "/../tools/bench_numpy_gemm.py");

/// How to run the reference.
#[derive(Debug, Clone)]
pub struct NumpyReference {
    pub python: PathBuf,
    pub script: PathBuf,
    pub threads: usize,
    pub runs: usize,
    /// `OPENBLAS_CORETYPE` for the child (`None`: unset, OpenBLAS picks its kernel).
    pub coretype: Option<&'static str>,
}

/// One timed shape.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NumpyFigure {
    pub gflops: f64,
    pub median_s: f64,
    /// The BLAS that ran: library, version and kernel (threadpoolctl's report).
    pub library: String,
}

#[derive(Deserialize)]
struct ScriptOutput {
    library: String,
    cases: Vec<ScriptCase>,
}

#[derive(Deserialize)]
struct ScriptCase {
    m: usize,
    k: usize,
    n: usize,
    median_s: f64,
    gflops: f64,
}

impl NumpyReference {
    /// Times `Y = X Wᵀ` for `X` `m × k` and `W` `n × k` in f32.
    pub fn gemm(&self, m: usize, k: usize, n: usize) -> Result<NumpyFigure> {
        let what = || {
            format!(
                "`--compare numpy` runs `{} {}`",
                self.python.display(),
                self.script.display()
            )
        };
        if !self.script.is_file() {
            bail!(
                "{}: the script is not there (pass --numpy-script PATH)",
                what()
            );
        }
        let mut child = Command::new(&self.python);
        child
            .arg(&self.script)
            .args(["--threads", &self.threads.to_string()])
            .args(["--runs", &self.runs.max(1).to_string()])
            .args(["--m", &m.to_string()])
            .args(["--only", &format!("{k},{n}")])
            .env_remove("OPENBLAS_L2_SIZE")
            .env("OPENBLAS_NUM_THREADS", self.threads.to_string())
            .env("OMP_NUM_THREADS", self.threads.to_string());
        match self.coretype {
            Some(core) => child.env("OPENBLAS_CORETYPE", core),
            None => child.env_remove("OPENBLAS_CORETYPE"),
        };
        let out = child.output().with_context(|| {
            format!(
                "{}: cannot start {} (pass --python PATH: a Python with numpy)",
                what(),
                self.python.display()
            )
        })?;
        if !out.status.success() {
            let stderr = String::from_utf8_lossy(&out.stderr);
            let tail: Vec<&str> = stderr.lines().rev().take(8).collect();
            bail!(
                "{}: it failed ({}):\n{}",
                what(),
                out.status,
                tail.into_iter().rev().collect::<Vec<_>>().join("\n")
            );
        }
        parse(&out.stdout, m, k, n).with_context(what)
    }
}

/// The script's JSON for the one shape asked.
fn parse(stdout: &[u8], m: usize, k: usize, n: usize) -> Result<NumpyFigure> {
    let out: ScriptOutput =
        serde_json::from_slice(stdout).context("its output is not the expected JSON")?;
    let case = out
        .cases
        .iter()
        .find(|c| (c.m, c.k, c.n) == (m, k, n))
        .with_context(|| format!("its output has no case m={m} k={k} n={n}"))?;
    if !(case.gflops.is_finite() && case.gflops > 0.0 && case.median_s > 0.0) {
        bail!("its case m={m} k={k} n={n} has no valid timing");
    }
    Ok(NumpyFigure {
        gflops: case.gflops,
        median_s: case.median_s,
        library: out.library,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scripts_json_is_read_for_the_shape_asked() {
        let json = br#"{"threads": 2, "library": "openblas 0.3.31 (Haswell)", "cases": [
            {"op": "gemm", "m": 37, "k": 64, "n": 96, "weight_dtype": "f32", "sparsity": "none",
             "ratio": 0.0, "median_s": 0.0001, "min_s": 0.00009, "gflops": 4.5, "runs": 3}]}"#;
        let f = parse(json, 37, 64, 96).unwrap();
        assert_eq!((f.gflops, f.median_s), (4.5, 0.0001));
        assert_eq!(f.library, "openblas 0.3.31 (Haswell)");
        let e = parse(json, 37, 96, 64).unwrap_err();
        assert!(e.to_string().contains("k=96"), "{e}");
        assert!(parse(b"not json", 1, 1, 1).is_err());
    }

    #[test]
    fn a_missing_python_or_script_is_named() {
        let r = NumpyReference {
            python: "/nonexistent/python3".into(),
            script: DEFAULT_SCRIPT.into(),
            threads: 1,
            runs: 1,
            coretype: None,
        };
        let e = format!("{:#}", r.gemm(4, 4, 4).unwrap_err());
        assert!(
            e.contains("/nonexistent/python3") && e.contains("--python"),
            "{e}"
        );
        let r = NumpyReference {
            script: "/nonexistent/bench.py".into(),
            ..r
        };
        let e = format!("{:#}", r.gemm(4, 4, 4).unwrap_err());
        assert!(e.contains("/nonexistent/bench.py"), "{e}");
    }

    /// The real script with the machine's numpy, when it has one (CI's venv step runs
    /// `--compare numpy` with its own Python as well).
    #[test]
    fn the_real_script_times_a_shape_when_numpy_is_installed() {
        let python = PathBuf::from(std::env::var_os("ECOVLA_PYTHON").unwrap_or("python3".into()));
        let has_numpy = Command::new(&python)
            .args(["-c", "import numpy"])
            .output()
            .is_ok_and(|o| o.status.success());
        if !has_numpy {
            eprintln!(
                "SKIPPED: {} cannot import numpy (set ECOVLA_PYTHON to a Python with numpy)",
                python.display()
            );
            return;
        }
        let r = NumpyReference {
            python,
            script: DEFAULT_SCRIPT.into(),
            threads: 1,
            runs: 2,
            coretype: None,
        };
        let f = r.gemm(7, 16, 24).unwrap();
        assert!(f.gflops > 0.0 && !f.library.is_empty(), "{f:?}");
        // A pinned kernel is the one that runs (OpenBLAS names it; another BLAS ignores it).
        if f.library.to_lowercase().contains("openblas") {
            let pinned = NumpyReference {
                coretype: Some("Haswell"),
                ..r
            };
            let f = pinned.gemm(7, 16, 24).unwrap();
            assert!(f.library.contains("Haswell"), "{f:?}");
        }
    }
}
