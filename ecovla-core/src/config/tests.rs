use super::*;

fn parse(text: &str) -> Result<Config, ConfigError> {
    Config::parse(text, Path::new("test.toml"))
}

/// The line, the column and the message of an invalid config.
fn invalid(text: &str) -> (usize, String) {
    match parse(text) {
        Err(ConfigError::Invalid { line, message, .. }) => (line, message),
        other => panic!("expected an invalid-config error, got {other:?}"),
    }
}

const FULL: &str = r#"
[model]
adapter = "openvla-oft"
path = "checkpoints/openvla-7b-oft-finetuned-libero-spatial"
unnorm_key = "libero_spatial_no_noops"
device = "cpu"
seed = 7
threads = 2

[pruning]
method = "eap"
ratio = 0.4
skip_layers = [31, 0]
channel_multiple = 64

[pruning.eap]
sensitivity = 80.0
window = 16
inertia = 0.9
momentum = 0.95
calibration = "calib/oft-spatial.safetensors"

[orchestration]
mode = "sync"

[plugin]
path = "target/release/libmy_adapter.so"
"#;

#[test]
fn full_file_parses_every_field() {
    let c = parse(FULL).unwrap();
    assert_eq!(c.model.adapter, "openvla-oft");
    assert_eq!(
        c.model.path.as_deref(),
        Some(Path::new(
            "checkpoints/openvla-7b-oft-finetuned-libero-spatial"
        ))
    );
    assert_eq!(
        c.model.unnorm_key.as_deref(),
        Some("libero_spatial_no_noops")
    );
    assert_eq!(c.model.device, DeviceKind::Cpu);
    assert_eq!(c.model.seed, 7);
    assert_eq!(c.model.threads, 2);
    assert_eq!(c.pruning.method, PruningMethod::Eap);
    assert_eq!(c.pruning.ratio, 0.4);
    assert_eq!(c.pruning.skip_layers, vec![0, 31]);
    assert_eq!(c.pruning.channel_multiple, 64);
    assert_eq!(c.pruning.eap.sensitivity, 80.0);
    assert_eq!(c.pruning.eap.window, 16);
    assert_eq!(c.pruning.eap.inertia, 0.9);
    assert_eq!(c.pruning.eap.momentum, 0.95);
    assert_eq!(c.orchestration.mode, OrchestrationMode::Sync);
    assert_eq!(
        c.plugin.unwrap().path,
        PathBuf::from("target/release/libmy_adapter.so")
    );
}

#[test]
fn minimal_file_takes_the_documented_defaults() {
    let c = parse("[model]\nadapter = \"pi05\"\n").unwrap();
    assert_eq!(c.model.path, None);
    assert_eq!(c.model.device, DeviceKind::Cpu);
    assert_eq!(c.model.seed, 0);
    assert_eq!(c.pruning, PruningConfig::default());
    assert_eq!(c.pruning.method, PruningMethod::None);
    assert_eq!(c.pruning.ratio, 0.25);
    assert_eq!(c.pruning.channel_multiple, 1);
    assert_eq!(c.pruning.eap.sensitivity, 5.0);
    assert_eq!(c.pruning.eap.window, 32);
    assert_eq!(c.pruning.eap.inertia, 0.7);
    assert_eq!(c.pruning.eap.momentum, 0.99);
    assert_eq!(c.orchestration.mode, OrchestrationMode::Interleaved);
    assert!(c.plugin.is_none());
}

#[test]
fn integers_are_accepted_where_floats_are_expected() {
    let c = parse("[model]\nadapter = \"x\"\n[pruning.eap]\nsensitivity = 80\n").unwrap();
    assert_eq!(c.pruning.eap.sensitivity, 80.0);
}

#[test]
fn unknown_keys_are_named_with_their_line() {
    let (line, msg) = invalid("[model]\nadapter = \"x\"\n\n[pruning]\nratoi = 0.3\n");
    assert_eq!(line, 5);
    assert!(msg.contains("ratoi"), "{msg}");

    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[pruning.eap]\nwindwo = 4\n");
    assert_eq!(line, 4);
    assert!(msg.contains("windwo"), "{msg}");

    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[pruning.eapp]\n");
    assert_eq!(line, 3);
    assert!(msg.contains("eapp"), "{msg}");

    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[serving]\nport = 1\n");
    assert_eq!(line, 3);
    assert!(msg.contains("serving"), "{msg}");
}

#[test]
fn out_of_range_values_name_the_key_the_range_and_the_line() {
    let cases: &[(&str, usize, &str)] = &[
        (
            "[pruning]\nratio = 1.0",
            4,
            "`pruning.ratio` must be in [0, 1)",
        ),
        ("[pruning]\nratio = -0.1", 4, "`pruning.ratio`"),
        ("[pruning]\nratio = nan", 4, "`pruning.ratio`"),
        (
            "[pruning]\nchannel_multiple = 0",
            4,
            "`pruning.channel_multiple`",
        ),
        (
            "[pruning]\nskip_layers = [1, -2]",
            4,
            "`pruning.skip_layers`",
        ),
        ("[pruning]\nskip_layers = [3, 3]", 4, "layer 3 twice"),
        (
            "[pruning.eap]\nsensitivity = 100.5",
            4,
            "`pruning.eap.sensitivity` must be in [0, 100]",
        ),
        (
            "[pruning.eap]\nsensitivity = -1",
            4,
            "`pruning.eap.sensitivity`",
        ),
        (
            "[pruning.eap]\ninertia = 1",
            4,
            "`pruning.eap.inertia` must be in [0, 1)",
        ),
        (
            "[pruning.eap]\nmomentum = 1.5",
            4,
            "`pruning.eap.momentum` must be in [0, 1)",
        ),
        (
            "[pruning.eap]\nwindow = 1",
            4,
            "`pruning.eap.window` must be an integer >= 2",
        ),
        ("[pruning.eap]\nwindow = -4", 4, "`pruning.eap.window`"),
    ];
    for (tail, want_line, want_msg) in cases {
        let text = format!("[model]\nadapter = \"x\"\n{tail}\n");
        let (line, msg) = invalid(&text);
        assert!(msg.contains(want_msg), "{tail:?}: {msg}");
        assert_eq!(line, *want_line, "{tail:?}: {msg}");
    }
    let (line, msg) = invalid("[model]\nadapter = \"x\"\nseed = -1\n");
    assert_eq!(line, 3);
    assert!(msg.contains("`model.seed`"), "{msg}");
}

#[test]
fn boundary_values_are_accepted() {
    let c = parse(
        "[model]\nadapter = \"x\"\n[pruning]\nratio = 0.0\n[pruning.eap]\nsensitivity = 100\nwindow = 2\ninertia = 0\nmomentum = 0.0\n",
    )
    .unwrap();
    assert_eq!(c.pruning.ratio, 0.0);
    assert_eq!(c.pruning.eap.sensitivity, 100.0);
    assert_eq!(c.pruning.eap.window, 2);
}

#[test]
fn wrong_enum_values_and_types_are_errors() {
    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[pruning]\nmethod = \"magnitude\"\n");
    assert_eq!(line, 4);
    assert!(msg.contains("magnitude") && msg.contains("eap"), "{msg}");

    let (line, msg) = invalid("[model]\nadapter = \"x\"\ndevice = \"cuda\"\n");
    assert_eq!(line, 3);
    assert!(msg.contains("cuda") && msg.contains("wgpu"), "{msg}");

    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[orchestration]\nmode = \"async\"\n");
    assert_eq!(line, 4);
    assert!(msg.contains("async"), "{msg}");

    let (line, _) = invalid("[model]\nadapter = \"x\"\n[pruning]\nratio = \"a lot\"\n");
    assert_eq!(line, 4);
}

#[test]
fn missing_model_table_or_adapter_is_an_error() {
    let (_, msg) = invalid("[pruning]\nratio = 0.2\n");
    assert!(msg.contains("model"), "{msg}");
    let (_, msg) = invalid("[model]\npath = \"x\"\n");
    assert!(msg.contains("adapter"), "{msg}");
}

#[test]
fn malformed_toml_reports_the_line() {
    let (line, _) = invalid("[model]\nadapter = \"x\"\n[pruning\nratio = 0.2\n");
    assert_eq!(line, 3);
    let (line, _) = invalid("[model]\nadapter = \"x\nseed = 1\n");
    assert_eq!(line, 2);
}

#[test]
fn load_resolves_relative_paths_against_the_config_directory() {
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("configs");
    std::fs::create_dir(&sub).unwrap();
    let file = sub.join("c.toml");
    std::fs::write(&file, FULL).unwrap();
    let c = Config::load(&file).unwrap();
    assert_eq!(
        c.model.path.unwrap(),
        sub.join("checkpoints/openvla-7b-oft-finetuned-libero-spatial")
    );
    assert_eq!(
        c.pruning.eap.calibration.unwrap(),
        sub.join("calib/oft-spatial.safetensors")
    );
    assert_eq!(
        c.plugin.unwrap().path,
        sub.join("target/release/libmy_adapter.so")
    );
}

#[test]
fn load_names_a_missing_file() {
    let err = Config::load(Path::new("/nonexistent/ecovla.toml")).unwrap_err();
    assert!(matches!(err, ConfigError::Io { .. }));
    assert!(
        err.to_string().contains("/nonexistent/ecovla.toml"),
        "{err}"
    );
}

#[test]
fn error_display_is_path_line_column_message() {
    let err = parse("[model]\nadapter = \"x\"\n[pruning]\nratio = 2.0\n").unwrap_err();
    let s = err.to_string();
    assert!(s.starts_with("test.toml:4:"), "{s}");
    assert!(
        s.contains("`pruning.ratio` must be in [0, 1), found 2"),
        "{s}"
    );
}

#[test]
fn demo_sizes_parse_and_validate() {
    let c = parse(
        "[model]\nadapter = \"x\"\n[model.demo]\nllm = { hidden = 256, layers = 4, heads = 4, intermediate = 688 }\nvision = { hidden = 64, layers = 2, heads = 2, intermediate = 256, head_dim = 32 }\n",
    )
    .unwrap();
    let d = c.model.demo.unwrap();
    let llm = d.llm.unwrap();
    assert_eq!(
        (llm.hidden, llm.layers, llm.kv_heads(), llm.head_dim()),
        (256, 4, 4, 64)
    );
    assert_eq!(d.vision.unwrap().head_dim(), 32);
    assert!(d.expert.is_none());
    let (line, msg) = invalid(
        "[model]\nadapter = \"x\"\n[model.demo]\nllm = { hidden = 0, layers = 4, heads = 4, intermediate = 8 }\n",
    );
    assert_eq!(line, 4);
    assert!(msg.contains("positive"), "{msg}");
    let (_, msg) = invalid(
        "[model]\nadapter = \"x\"\n[model.demo]\nllm = { hidden = 8, layers = 4, heads = 4, intermediate = 8, width = 3 }\n",
    );
    assert!(msg.contains("width"), "{msg}");
}

#[test]
fn tokens_take_fastv_with_its_defaults_and_name_bad_values() {
    let c = parse("[model]\nadapter = \"x\"\n").unwrap();
    assert_eq!(c.tokens.method, TokenMethodName::None);
    let c = parse("[model]\nadapter = \"x\"\n[tokens]\nmethod = \"fastv\"\n").unwrap();
    assert_eq!(c.tokens.method, TokenMethodName::Fastv);
    assert_eq!((c.tokens.fastv.layer, c.tokens.fastv.ratio), (2, 0.5));
    let c = parse("[model]\nadapter = \"x\"\n[tokens.fastv]\nlayer = 3\nratio = 0.75\n").unwrap();
    assert_eq!((c.tokens.fastv.layer, c.tokens.fastv.ratio), (3, 0.75));

    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[tokens.fastv]\nratio = 1.0\n");
    assert_eq!(line, 4);
    assert!(
        msg.contains("tokens.fastv.ratio") && msg.contains("[0, 1)"),
        "{msg}"
    );
    let (_, msg) = invalid("[model]\nadapter = \"x\"\n[tokens.fastv]\nlayer = 0\n");
    assert!(msg.contains("tokens.fastv.layer"), "{msg}");
    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[tokens]\nmethod = \"tome\"\n");
    assert_eq!(line, 4);
    assert!(msg.contains("tome") && msg.contains("fastv"), "{msg}");
    // A config without [tokens] serializes without it (plugins receive the same text).
    let text = toml::to_string(&parse("[model]\nadapter = \"x\"\n").unwrap()).unwrap();
    assert!(!text.contains("tokens"), "{text}");
}

#[test]
fn tokens_take_vla_cache_with_its_defaults_and_name_bad_values() {
    let c = parse("[model]\nadapter = \"x\"\n[tokens]\nmethod = \"vla-cache\"\n").unwrap();
    assert_eq!(c.tokens.method, TokenMethodName::VlaCache);
    let v = &c.tokens.vla_cache;
    assert_eq!(
        (v.similarity, v.static_top_k, v.relevant_top_k),
        (0.996, 150, 100)
    );
    assert_eq!(
        (v.attention_layer, v.locations.clone(), v.growth),
        (15, vec![2, 6, 9, 11], 0.55)
    );
    let c = parse(
        "[model]\nadapter = \"x\"\n[tokens.vla-cache]\nlocations = [1, 3]\nattention_layer = 4\n",
    )
    .unwrap();
    assert_eq!(
        (
            c.tokens.vla_cache.locations.clone(),
            c.tokens.vla_cache.attention_layer
        ),
        (vec![1, 3], 4)
    );

    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[tokens.vla-cache]\nsimilarity = 1.5\n");
    assert_eq!(line, 4);
    assert!(
        msg.contains("tokens.vla-cache.similarity") && msg.contains("[0, 1]"),
        "{msg}"
    );
    let (_, msg) = invalid("[model]\nadapter = \"x\"\n[tokens.vla-cache]\nstatic_top_k = 0\n");
    assert!(msg.contains("tokens.vla-cache.static_top_k"), "{msg}");
    let (_, msg) = invalid("[model]\nadapter = \"x\"\n[tokens.vla-cache]\ngrowth = -1.0\n");
    assert!(msg.contains("tokens.vla-cache.growth"), "{msg}");
    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[tokens.vla-cache]\ntop_k = 3\n");
    assert_eq!(line, 4);
    assert!(msg.contains("top_k"), "{msg}");
}

#[test]
fn model_wgpu_picks_the_adapter_and_power_and_rejects_unknown_keys() {
    let c = parse(
        "[model]\nadapter = \"openvla-oft\"\ndevice = \"wgpu\"\n[model.wgpu]\nadapter = \"RTX\"\npower = \"low\"\n",
    )
    .unwrap();
    assert_eq!(c.model.device, DeviceKind::Wgpu);
    assert_eq!(c.model.wgpu.adapter.as_deref(), Some("RTX"));
    assert_eq!(c.model.wgpu.power, GpuPower::Low);
    // The defaults: any adapter, a discrete GPU first.
    let c = parse("[model]\nadapter = \"x\"\ndevice = \"wgpu\"\n").unwrap();
    assert_eq!(c.model.wgpu, WgpuConfig::default());
    assert_eq!(c.model.wgpu.power, GpuPower::High);

    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[model.wgpu]\npower = \"max\"\n");
    assert_eq!(line, 4);
    assert!(
        msg.contains("max") && msg.contains("high") && msg.contains("low"),
        "{msg}"
    );
    let (line, msg) = invalid("[model]\nadapter = \"x\"\n[model.wgpu]\nbackend = \"vulkan\"\n");
    assert_eq!(line, 4);
    assert!(msg.contains("backend"), "{msg}");
}

#[test]
fn a_gpu_that_matches_nothing_is_an_error_that_lists_what_was_found() {
    let c = parse(
        "[model]\nadapter = \"x\"\ndevice = \"wgpu\"\n[model.wgpu]\nadapter = \"no such gpu 9876\"\n",
    )
    .unwrap();
    let msg = c.model.open_device().unwrap_err().to_string();
    assert!(
        msg.contains("no such gpu 9876") && msg.contains("wgpu found"),
        "{msg}"
    );
}

#[test]
fn model_compute_parses_and_opens_only_where_it_runs() {
    let c = parse("[model]\nadapter = \"x\"\n").unwrap();
    assert_eq!(c.model.compute, ComputeKind::F32);
    assert!(!c.model.open_device().unwrap().describe().contains("bf16"));
    let c = parse("[model]\nadapter = \"x\"\ncompute = \"bf16\"\nthreads = 1\n").unwrap();
    assert_eq!(c.model.compute, ComputeKind::Bf16);
    match c.model.open_device() {
        Ok(device) => {
            assert!(ecovla_kernels::Compute::Bf16.is_supported());
            assert!(device.describe().contains("bf16 compute"), "{device:?}");
        }
        Err(e) => {
            assert!(!ecovla_kernels::Compute::Bf16.is_supported());
            let msg = e.to_string();
            assert!(msg.contains("bf16") && msg.contains("avx512bf16"), "{msg}");
        }
    }
    let c = parse("[model]\nadapter = \"x\"\ndevice = \"wgpu\"\ncompute = \"bf16\"\n").unwrap();
    let msg = c.model.open_device().unwrap_err().to_string();
    assert!(msg.contains("wgpu") && msg.contains("f32"), "{msg}");

    let (line, msg) = invalid("[model]\nadapter = \"x\"\ncompute = \"fp8\"\n");
    assert_eq!(line, 3);
    assert!(
        msg.contains("fp8") && msg.contains("f32") && msg.contains("bf16"),
        "{msg}"
    );
}

#[test]
fn model_isa_forces_the_kernels_or_names_what_the_cpu_lacks() {
    use ecovla_kernels::Isa;
    let c = parse("[model]\nadapter = \"x\"\nthreads = 1\n").unwrap();
    assert_eq!(c.model.isa, IsaKind::Auto);
    let auto = c.model.open_device().unwrap();
    assert_eq!(auto.as_cpu().unwrap().isa(), Isa::detect());
    for (name, isa) in [
        ("portable", Isa::Portable),
        ("avx2", Isa::Avx2Fma),
        ("avx512f", Isa::Avx512F),
    ] {
        let c = parse(&format!(
            "[model]\nadapter = \"x\"\nthreads = 1\nisa = \"{name}\"\n"
        ))
        .unwrap();
        match c.model.open_device() {
            Ok(device) => {
                assert!(isa.is_supported(), "{name} opened where the CPU lacks it");
                assert_eq!(device.as_cpu().unwrap().isa(), isa);
                assert!(device.describe().contains(isa.name()), "{device:?}");
            }
            Err(e) => {
                assert!(!isa.is_supported(), "{name}: {e}");
                let msg = e.to_string();
                assert!(
                    msg.contains(isa.name()) && msg.contains(isa.features()[0]),
                    "{msg}"
                );
            }
        }
    }
    let c = parse("[model]\nadapter = \"x\"\ndevice = \"wgpu\"\nisa = \"avx2\"\n").unwrap();
    let msg = c.model.open_device().unwrap_err().to_string();
    assert!(msg.contains("avx2") && msg.contains("CPU setting"), "{msg}");

    for isa in Isa::ALL {
        let kind = IsaKind::forcing(isa);
        assert_eq!(kind.kernels(), Some(isa));
        let c = parse(&format!(
            "[model]\nadapter = \"x\"\nisa = \"{}\"\n",
            kind.name()
        ));
        assert_eq!(c.unwrap().model.isa, kind);
    }
    let (line, msg) = invalid("[model]\nadapter = \"x\"\nisa = \"sse4\"\n");
    assert_eq!(line, 3);
    assert!(msg.contains("sse4") && msg.contains("avx2"), "{msg}");
}
