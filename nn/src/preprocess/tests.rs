//! Resize and normalization against goldens written by Pillow and torchvision
//! (`tests/fixtures/preprocess/make_resize_golden.py`): bit-exact, no tolerance.

use std::path::PathBuf;

use serde_json::json;

use super::*;
use ecovla_core::observation::RgbImage;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/preprocess")
        .join(name)
}

fn load_png(name: &str) -> RgbImage {
    let img = image::open(fixture(name))
        .unwrap_or_else(|e| panic!("{name}: {e}"))
        .to_rgb8();
    RgbImage {
        width: img.width() as usize,
        height: img.height() as usize,
        data: img.into_raw(),
    }
}

/// The golden `[6 × 256]` map from an 8-bit value to the processor's f32 per channel.
fn normalize_table() -> Vec<f32> {
    let bytes = std::fs::read(fixture("normalize_table.f32")).unwrap();
    let table: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert_eq!(table.len(), 6 * 256);
    table
}

/// What OFT's `preprocessor_config.json` holds (bf16-rounded tvf params, `docs/architectures.md#prismatic-vision`).
fn oft_preprocessor_config() -> serde_json::Value {
    json!({
        "auto_map": {"AutoImageProcessor": "processing_prismatic.PrismaticImageProcessor"},
        "image_processor_type": "PrismaticImageProcessor",
        "image_resize_strategy": "resize-naive",
        "input_sizes": [[3, 224, 224], [3, 224, 224]],
        "interpolations": ["bicubic", "bicubic"],
        "means": [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]],
        "stds": [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]],
        "tvf_crop_params": [{"output_size": [224, 224]}, {"output_size": [224, 224]}],
        "tvf_do_letterbox": false,
        "tvf_letterbox_fill": null,
        "tvf_normalize_params": [
            {"inplace": false, "mean": [0.484375, 0.455078125, 0.40625],
             "std": [0.228515625, 0.2236328125, 0.224609375]},
            {"inplace": false, "mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5]}
        ],
        "tvf_resize_params": [
            {"antialias": true, "interpolation": 3, "max_size": null, "size": [224, 224]},
            {"antialias": true, "interpolation": 3, "max_size": null, "size": [224, 224]}
        ],
        "use_fused_vision_backbone": true
    })
}

#[test]
fn bicubic_resize_is_bit_exact_with_pillow() {
    let cases = [
        ("square256", 224, 224),
        ("small100x60", 224, 224),
        ("wide300x200", 224, 224),
        ("small100x60", 37, 60),
        ("square256", 256, 101),
    ];
    for (name, w, h) in cases {
        let input = load_png(&format!("{name}.png"));
        let want = load_png(&format!("{name}_to_{w}x{h}.png"));
        let got = resize_bicubic(&input, w, h);
        assert_eq!((got.width, got.height), (w, h));
        let diff = got
            .data
            .iter()
            .zip(&want.data)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(diff, 0, "{name} → {w}×{h}: {diff} bytes differ from Pillow");
    }
}

#[test]
fn same_size_resize_is_a_copy() {
    let img = load_png("small100x60.png");
    assert_eq!(resize_bicubic(&img, 100, 60), img);
}

#[test]
fn config_reads_the_stored_bf16_tvf_params() {
    let t = PrismaticImageTransform::from_preprocessor_config(&oft_preprocessor_config()).unwrap();
    assert_eq!(t.size, 224);
    // Exact bf16 values, compared in f64 (each is an exact f32 too).
    assert_eq!(t.dino_mean.map(f64::from), [0.484375, 0.455078125, 0.40625]);
    assert_eq!(
        t.dino_std.map(f64::from),
        [0.228515625, 0.2236328125, 0.224609375]
    );
    assert_eq!((t.siglip_mean, t.siglip_std), ([0.5; 3], [0.5; 3]));
}

#[test]
fn config_refuses_what_is_not_implemented() {
    let mut c = oft_preprocessor_config();
    c["tvf_do_letterbox"] = json!(true);
    let e = PrismaticImageTransform::from_preprocessor_config(&c).unwrap_err();
    assert!(e.to_string().contains("tvf_do_letterbox"), "{e}");

    let mut c = oft_preprocessor_config();
    c["tvf_resize_params"][1]["interpolation"] = json!(2);
    let e = PrismaticImageTransform::from_preprocessor_config(&c).unwrap_err();
    assert!(
        e.to_string().contains("tvf_resize_params[1].interpolation"),
        "{e}"
    );

    let mut c = oft_preprocessor_config();
    c["tvf_normalize_params"][0]["std"] = json!([0.2, 0.2]);
    let e = PrismaticImageTransform::from_preprocessor_config(&c).unwrap_err();
    assert!(e.to_string().contains("tvf_normalize_params[0].std"), "{e}");

    let mut c = oft_preprocessor_config();
    c["tvf_crop_params"][0]["output_size"] = json!([200, 200]);
    let e = PrismaticImageTransform::from_preprocessor_config(&c).unwrap_err();
    assert!(e.to_string().contains("tvf_crop_params[0]"), "{e}");
}

#[test]
fn size_falls_back_to_input_sizes() {
    let mut c = oft_preprocessor_config();
    c.as_object_mut().unwrap().remove("tvf_resize_params");
    c.as_object_mut().unwrap().remove("tvf_crop_params");
    c["input_sizes"] = json!([[3, 112, 112], [3, 112, 112]]);
    let t = PrismaticImageTransform::from_preprocessor_config(&c).unwrap();
    assert_eq!(t.size, 112);
}

/// Resize golden + per-value golden = torchvision's full `pixel_values`, bit for bit.
#[test]
fn transform_matches_torchvision_pixel_values() {
    let t = PrismaticImageTransform::from_preprocessor_config(&oft_preprocessor_config()).unwrap();
    let table = normalize_table();
    for name in ["square256", "small100x60", "wide300x200"] {
        let resized = load_png(&format!("{name}_to_224x224.png"));
        let mut out = vec![0.0; t.values_per_image()];
        t.apply(&load_png(&format!("{name}.png")), &mut out);
        let plane = 224 * 224;
        for ch in 0..6 {
            for (i, &got) in out[ch * plane..(ch + 1) * plane].iter().enumerate() {
                let v = resized.data[3 * i + ch % 3] as usize;
                let want = table[ch * 256 + v];
                assert_eq!(
                    got.to_bits(),
                    want.to_bits(),
                    "{name} channel {ch} pixel {i}: {got} vs {want}"
                );
            }
        }
    }
}

#[test]
fn two_images_stack_per_image_dino_then_siglip() {
    let t = PrismaticImageTransform {
        size: 2,
        dino_mean: [0.0; 3],
        dino_std: [1.0; 3],
        siglip_mean: [1.0; 3],
        siglip_std: [1.0; 3],
    };
    let solid = |v: [u8; 3]| RgbImage {
        width: 2,
        height: 2,
        data: v.repeat(4),
    };
    let mut out = Vec::new();
    t.apply_all(&[solid([255, 0, 51]), solid([0, 255, 102])], &mut out);
    assert_eq!(out.len(), 2 * 6 * 4);
    let per_channel: Vec<f32> = out.chunks_exact(4).map(|c| c[0]).collect();
    let want = [
        1.0, 0.0, 0.2, 0.0, -1.0, -0.8, // image 0: dino rgb, siglip rgb
        0.0, 1.0, 0.4, -1.0, 0.0, -0.6, // image 1
    ];
    for (g, w) in per_channel.iter().zip(want) {
        assert!((g - w).abs() < 1e-6, "{per_channel:?}");
    }
}
