//! The `ecovla` binary end to end: `forward` on the tiny OpenVLA-OFT fixture against the
//! PyTorch reference, `run` / `calibrate` / `bench` on the built-in demo with their JSON and
//! safetensors outputs, and the errors a user sees for bad input.

mod common;

use std::path::{Path, PathBuf};

use common::{ecovla, fails, ok, repo};

use ecovla_checkpoint::Checkpoint;

fn fixtures() -> PathBuf {
    repo().join("adapters/openvla-oft/tests/fixtures")
}

/// max |a − b| over two tensors' values.
fn max_abs_diff(a: &ecovla_kernels::Tensor, b: &ecovla_kernels::Tensor) -> f32 {
    let (a, b) = (a.to_f32_vec().unwrap(), b.to_f32_vec().unwrap());
    a.iter()
        .zip(&b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
}

fn write_config(dir: &Path, text: &str) -> PathBuf {
    let path = dir.join("config.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn forward_on_the_fixture_matches_the_pytorch_reference() {
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(
        dir.path(),
        &format!(
            "[model]\nadapter = \"openvla-oft\"\npath = \"{}\"\nunnorm_key = \"libero_spatial_no_noops\"\n",
            fixtures().join("tiny-oft").display()
        ),
    );
    let dump = dir.path().join("obs0.safetensors");
    let stdout = ok(ecovla()
        .args(["forward", "--config"])
        .arg(&config)
        .arg("--obs")
        .arg(fixtures().join("obs/obs0.json"))
        .arg("--dump")
        .arg(&dump));
    assert!(stdout.contains("actions"), "{stdout}");
    let got = Checkpoint::open(&dump).unwrap();
    let want = Checkpoint::open(fixtures().join("expected/tiny-oft/obs0.safetensors")).unwrap();
    assert_eq!(
        got.get("tokens.ids").unwrap().to_i64_vec().unwrap(),
        want.get("tokens.ids").unwrap().to_i64_vec().unwrap()
    );
    // The adapter's parity test states the tolerances; here the dump names and the action
    // tolerance of the issue (max abs error ≤ 1e-4) are checked through the CLI.
    for name in [
        "vision.features",
        "projector.out",
        "llm.hidden_last",
        "head.input",
        "actions.normalized",
        "actions",
    ] {
        let (g, mut w) = (got.get(name).unwrap(), want.get(name).unwrap());
        let picked;
        if name == "llm.hidden_last" {
            // ecovla computes the last layer only at the rows the head reads, and names them.
            let rows = got
                .get("llm.hidden_last.rows")
                .unwrap()
                .to_i64_vec()
                .unwrap();
            let cols = w.shape()[1];
            let v = w.to_f32_vec().unwrap();
            let v = &v[rows[0] as usize * cols..rows[1] as usize * cols];
            picked = ecovla_kernels::Tensor::from_f32(vec![v.len() / cols, cols], v).unwrap();
            w = &picked;
        }
        assert_eq!(g.shape(), w.shape(), "{name}");
        let scale = w
            .to_f32_vec()
            .unwrap()
            .iter()
            .fold(1.0f32, |m, v| m.max(v.abs()));
        let err = max_abs_diff(g, w);
        let tol = if name.starts_with("actions") {
            1e-4
        } else {
            2e-5 * scale
        };
        assert!(err <= tol, "{name}: max abs error {err} > {tol}");
    }
}

#[test]
fn forward_with_noise_on_the_pi05_fixture_matches_lerobot() {
    let pi05 = repo().join("adapters/pi05/tests/fixtures");
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(
        dir.path(),
        &format!(
            "[model]\nadapter = \"pi05\"\npath = \"{}\"\n",
            pi05.join("tiny-pi05").display()
        ),
    );
    let forward = |noise: &Path, dump: &Path| {
        let mut c = ecovla();
        c.args(["forward", "--config"])
            .arg(&config)
            .arg("--obs")
            .arg(pi05.join("obs/obs0.json"))
            .arg("--noise")
            .arg(noise)
            .arg("--dump")
            .arg(dump);
        c
    };
    let dump = dir.path().join("obs0.safetensors");
    let stdout = ok(&mut forward(&pi05.join("obs/noise0.safetensors"), &dump));
    let got = Checkpoint::open(&dump).unwrap();
    let want = Checkpoint::open(pi05.join("expected/obs0.safetensors")).unwrap();
    // The issue's dump names; the adapter's parity test checks every tensor's tolerance.
    for name in [
        "tokens.ids",
        "vision.features",
        "projector.out",
        "prefix.kv.layer0.k",
        "expert.velocity.step0",
        "actions.normalized",
        "actions",
    ] {
        assert!(stdout.contains(name), "{name} not listed: {stdout}");
    }
    for name in ["actions.normalized", "actions"] {
        let (g, w) = (got.get(name).unwrap(), want.get(name).unwrap());
        assert_eq!(g.shape(), w.shape(), "{name}");
        let err = max_abs_diff(g, w);
        assert!(err <= 1e-4, "{name}: max abs error {err} > 1e-4");
    }

    // A noise file of the wrong shape is an error naming the file and the expected shape.
    let bad = dir.path().join("bad-noise.safetensors");
    let t = ecovla_kernels::tensor::Tensor::from_f32(vec![1, 10, 32], &[0.0; 320]).unwrap();
    ecovla_checkpoint::write_safetensors(&bad, &[("noise".to_string(), t)], Default::default())
        .unwrap();
    let err = fails(&mut forward(&bad, &dir.path().join("x.safetensors")));
    assert!(
        err.contains("bad-noise.safetensors") && err.contains("[50, 32]"),
        "{err}"
    );
    // The OpenVLA-OFT head draws no noise: an explicit noise is refused, not ignored.
    let oft = write_config(dir.path(), "[model]\nadapter = \"openvla-oft\"\n");
    let err = fails(
        ecovla()
            .args(["forward", "--config"])
            .arg(&oft)
            .arg("--obs")
            .arg(fixtures().join("obs/obs0.json"))
            .arg("--noise")
            .arg(pi05.join("obs/noise0.safetensors"))
            .arg("--dump")
            .arg(dir.path().join("y.safetensors")),
    );
    assert!(err.contains("initial noise"), "{err}");
}

#[test]
fn run_calibrate_and_bench_on_the_demo_write_their_reports() {
    let dir = tempfile::tempdir().unwrap();
    let demo = repo().join("configs/openvla-oft-demo.toml");

    // calibrate → a file the run can load.
    let calib = dir.path().join("calib.safetensors");
    ok(ecovla()
        .args(["calibrate", "--config"])
        .arg(&demo)
        .args(["--synthetic", "3", "--out"])
        .arg(&calib));
    let c = Checkpoint::open(&calib).unwrap();
    assert!(c.contains("layer0.mlp.energy") && c.contains("layer0.attn.energy"));

    let config = write_config(
        dir.path(),
        &format!(
            "[model]\nadapter = \"openvla-oft\"\n[pruning]\nmethod = \"eap\"\nratio = 0.4\n[pruning.eap]\nsensitivity = 20\ncalibration = \"{}\"\n",
            calib.display()
        ),
    );
    let json = dir.path().join("run.json");
    let dump = dir.path().join("dump.safetensors");
    let stdout = ok(ecovla()
        .args(["run", "--config"])
        .arg(&config)
        .args(["--steps", "8", "--json"])
        .arg(&json)
        .arg("--dump-pruning")
        .arg(&dump));
    assert!(stdout.contains("triggers"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["steps"].as_array().unwrap().len(), 8);
    let step0 = &report["steps"][0];
    for key in [
        "step",
        "similarity",
        "threshold",
        "triggered",
        "mode",
        "latency_ms",
        "flops",
        "kept_fraction",
    ] {
        assert!(step0.get(key).is_some(), "step report lacks {key}");
    }
    assert_eq!(step0["mode"], "dense");
    for key in ["steps", "triggers", "trigger_rate", "latency_ms", "flops"] {
        assert!(report["summary"].get(key).is_some(), "summary lacks {key}");
    }
    let d = Checkpoint::open(&dump).unwrap();
    assert!(d.contains("layer0.mlp.weight_norm"));
    assert!(d.contains("step0.layer0.mlp.kept") && d.contains("step0.layer0.attn.history_prev"));
    // With calibration, step 0's history_prev is the calibration mean.
    assert_eq!(
        d.get("step0.layer0.mlp.history_prev")
            .unwrap()
            .to_f32_vec()
            .unwrap(),
        c.get("layer0.mlp.energy").unwrap().to_f32_vec().unwrap()
    );

    let bench = dir.path().join("bench.json");
    ok(ecovla()
        .args(["bench", "--config"])
        .arg(&demo)
        .args([
            "--methods",
            "none,eap",
            "--ratios",
            "0.25",
            "--orchestrations",
            "interleaved",
            "--steps",
            "3",
            "--rounds",
            "2",
            "--json",
        ])
        .arg(&bench));
    let b: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&bench).unwrap()).unwrap();
    assert_eq!(b["adapter"], "openvla-oft");
    assert!(
        b["device"].as_str().unwrap().starts_with("cpu ("),
        "{}",
        b["device"]
    );
    assert_eq!(b["rounds"], 2);
    let rows = b["results"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["method"], "none");
    for key in [
        "method",
        "ratio",
        "orchestration",
        "dense_step_ms",
        "sparse_step_ms",
        "all_steps_ms",
        "dense_flops",
        "sparse_flops",
        "speedup_sparse",
        "speedup_all",
        "trigger_rate",
        "i2o_delta_ms",
    ] {
        assert!(rows[1].get(key).is_some(), "bench row lacks {key}");
    }
    // One speedup per round (steps 1 and 2 are sparse after the step-0 trigger).
    let per_round = rows[1]["speedup_sparse_rounds"].as_array().unwrap();
    assert_eq!(per_round.len(), 2, "{per_round:?}");
}

/// `device = "wgpu"` end to end: `run` from the config, `bench --device wgpu`, and the
/// error for a GPU that is not there. Skipped (loudly) where wgpu finds no adapter, unless
/// `ECOVLA_REQUIRE_WGPU` is set, as CI sets it.
#[test]
fn run_and_bench_on_a_gpu_name_it_and_a_missing_gpu_is_an_error() {
    if ecovla_kernels::wgpu::adapters().is_empty() {
        assert!(
            std::env::var_os("ECOVLA_REQUIRE_WGPU").is_none(),
            "ECOVLA_REQUIRE_WGPU is set but wgpu finds no adapter"
        );
        eprintln!("SKIPPED: no wgpu adapter on this machine");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(
        dir.path(),
        "[model]\nadapter = \"openvla-oft\"\ndevice = \"wgpu\"\n[pruning]\nmethod = \"eap\"\n",
    );
    let json = dir.path().join("run.json");
    ok(ecovla()
        .args(["run", "--config"])
        .arg(&config)
        .args(["--steps", "2", "--json"])
        .arg(&json));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["steps"].as_array().unwrap().len(), 2);

    let bench = dir.path().join("bench.json");
    ok(ecovla()
        .args(["bench", "--config"])
        .arg(repo().join("configs/openvla-oft-demo.toml"))
        .args([
            "--device",
            "wgpu",
            "--methods",
            "none",
            "--steps",
            "1",
            "--rounds",
            "1",
        ])
        .arg("--json")
        .arg(&bench));
    let b: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&bench).unwrap()).unwrap();
    assert!(
        b["device"].as_str().unwrap().starts_with("wgpu ("),
        "{}",
        b["device"]
    );

    let config = write_config(
        dir.path(),
        "[model]\nadapter = \"openvla-oft\"\ndevice = \"wgpu\"\n[model.wgpu]\nadapter = \"no such gpu 4321\"\n",
    );
    let err = fails(ecovla().args(["run", "--config"]).arg(&config));
    assert!(
        err.contains("no such gpu 4321") && err.contains("wgpu found"),
        "{err}"
    );
}

#[test]
fn bad_input_gets_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let err = fails(ecovla().args(["run", "--config", "/nonexistent/c.toml"]));
    assert!(err.contains("/nonexistent/c.toml"), "{err}");

    let config = write_config(dir.path(), "[model]\nadapter = \"openvla\"\n");
    let err = fails(ecovla().args(["run", "--config"]).arg(&config));
    assert!(
        err.contains("unknown adapter `openvla`") && err.contains("openvla-oft"),
        "{err}"
    );

    let config = write_config(
        dir.path(),
        "[model]\nadapter = \"openvla-oft\"\n[pruning]\nratio = 1.5\n",
    );
    let err = fails(ecovla().args(["run", "--config"]).arg(&config));
    assert!(
        err.contains(":4:") && err.contains("pruning.ratio"),
        "{err}"
    );

    let config = write_config(
        dir.path(),
        &format!(
            "[model]\nadapter = \"openvla-oft\"\npath = \"{}\"\n",
            dir.path().join("missing").display()
        ),
    );
    let err = fails(ecovla().args(["run", "--config"]).arg(&config));
    assert!(err.contains("missing"), "{err}");

    let demo = repo().join("configs/openvla-oft-demo.toml");
    let obs = dir.path().join("obs.json");
    std::fs::write(&obs, r#"{"images": ["nope.png"], "prompt": "x"}"#).unwrap();
    let err = fails(
        ecovla()
            .args(["forward", "--config"])
            .arg(&demo)
            .arg("--obs")
            .arg(&obs)
            .arg("--dump")
            .arg(dir.path().join("o.safetensors")),
    );
    assert!(err.contains("nope.png"), "{err}");
}

#[test]
fn cogact_forward_with_noise_matches_the_reference_and_the_demo_runs_every_command() {
    let cog = repo().join("adapters/cogact/tests/fixtures");
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(
        dir.path(),
        &format!(
            "[model]\nadapter = \"cogact\"\npath = \"{}\"\ntokenizer = \"{}\"\nunnorm_key = \"fractal20220817_data\"\n",
            cog.join("tiny-cogact").display(),
            cog.join("tokenizer/tokenizer.json").display()
        ),
    );
    // The reference file holds the noise it was sampled from (`noise`, [16, 7]).
    let expected = cog.join("expected/tiny-cogact/obs0.safetensors");
    let dump = dir.path().join("obs0.safetensors");
    let stdout = ok(ecovla()
        .args(["forward", "--config"])
        .arg(&config)
        .arg("--obs")
        .arg(cog.join("obs/obs0.json"))
        .arg("--noise")
        .arg(&expected)
        .arg("--dump")
        .arg(&dump));
    for name in [
        "cognition",
        "dit.eps.first",
        "ddim.x",
        "actions.raw",
        "actions",
    ] {
        assert!(stdout.contains(name), "{name} not listed: {stdout}");
    }
    let (got, want) = (
        Checkpoint::open(&dump).unwrap(),
        Checkpoint::open(&expected).unwrap(),
    );
    for name in ["cognition", "actions.normalized", "actions"] {
        let (g, w) = (got.get(name).unwrap(), want.get(name).unwrap());
        assert_eq!(g.numel(), w.numel(), "{name}");
        let err = max_abs_diff(g, w);
        assert!(err <= 1e-4, "{name}: max abs error {err} > 1e-4");
    }

    // The demo: run, calibrate, bench and models.
    let demo = repo().join("configs/cogact-demo.toml");
    let stdout = ok(ecovla()
        .args(["run", "--config"])
        .arg(&demo)
        .args(["--steps", "6"]));
    assert!(
        stdout.contains("1 cameras") && stdout.contains("triggers"),
        "{stdout}"
    );
    let calib = dir.path().join("calib.safetensors");
    ok(ecovla()
        .args(["calibrate", "--config"])
        .arg(&demo)
        .args(["--synthetic", "2", "--out"])
        .arg(&calib));
    assert!(Checkpoint::open(&calib)
        .unwrap()
        .contains("layer0.mlp.energy"));
    let stdout = ok(ecovla()
        .args(["bench", "--config"])
        .arg(&demo)
        .args([
            "--methods",
            "none,eap",
            "--ratios",
            "0.25",
            "--orchestrations",
            "interleaved",
        ])
        .args(["--steps", "3", "--rounds", "1"]));
    assert!(stdout.contains("eap"), "{stdout}");
    let stdout = ok(ecovla().arg("models"));
    assert!(stdout.contains("cogact"), "{stdout}");
}
