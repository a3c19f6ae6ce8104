//! From an openpi request to the adapter's [`Observation`]: the `[serve]` keys (a preset of
//! openpi's example clients, overridden field by field) pick the camera images, the state
//! arrays (concatenated) and the prompt. Images are `uint8` (or float in [0, 1], scaled by
//! 255 and truncated as openpi's `_parse_image`) HWC or CHW (`shape[0] == 3`) arrays of any
//! size; the adapter's own preprocessing resizes them.

use ecovla_core::config::ServeConfig;
use ecovla_core::observation::{Observation, RgbImage};
use rmpv::Value;

use crate::wire::{self, DType, WireError};

/// How many cameras a model reads, as its summary states it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cameras {
    /// Exactly this many (summary dim `cameras`), all required.
    Exactly(usize),
    /// Up to this many slots, the first required and the others absent when their key is
    /// missing (summary dim `camera_slots`: π0.5 masks absent cameras).
    Slots(usize),
    /// Unstated: every configured key, all required.
    All,
}

impl Cameras {
    pub fn of(summary: &ecovla_core::model::ModelSummary) -> Self {
        match (summary.dim("cameras"), summary.dim("camera_slots")) {
            (Some(n), _) => Cameras::Exactly(n),
            (None, Some(n)) => Cameras::Slots(n),
            (None, None) => Cameras::All,
        }
    }
}

/// The request keys one connection reads.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyMap {
    /// The camera keys the model reads, in its camera order.
    pub images: Vec<String>,
    /// How many of `images` must be present (the rest become absent cameras).
    pub required_images: usize,
    pub state: Vec<String>,
    pub prompt: String,
    pub default_prompt: Option<String>,
}

impl KeyMap {
    /// The keys of `serve` for a model reading `cameras`. State keys are read when present
    /// (the adapter checks the state it needs).
    pub fn new(serve: &ServeConfig, cameras: Cameras) -> Self {
        let mut images = serve.image_keys();
        let required = match cameras {
            Cameras::Exactly(n) => {
                images.truncate(n.max(1));
                images.len()
            }
            Cameras::Slots(n) => {
                images.truncate(n.max(1));
                1.min(images.len())
            }
            Cameras::All => images.len(),
        };
        Self {
            images,
            required_images: required,
            state: serve.state_keys(),
            prompt: serve.prompt_key(),
            default_prompt: serve.default_prompt.clone(),
        }
    }

    /// The observation of one request.
    pub fn observation(&self, request: &Value) -> Result<Observation, WireError> {
        if !matches!(request, Value::Map(_)) {
            return Err(WireError::Value(format!(
                "a request is a map of observation keys, found {}",
                wire::kind(request)
            )));
        }
        let get = |key: &str| {
            wire::lookup(request, key).ok_or_else(|| {
                WireError::Value(format!(
                    "missing key `{key}` (this server reads {}; set [serve] keys or preset)",
                    self.describe()
                ))
            })
        };
        let mut images = Vec::with_capacity(self.images.len());
        for (i, k) in self.images.iter().enumerate() {
            match wire::lookup(request, k) {
                Some(v) => images.push(image(v, k)?),
                None if i >= self.required_images => images.push(RgbImage::black(0, 0)),
                None => {
                    get(k)?;
                }
            }
        }
        // Absent cameras at the end are not sent at all.
        while images.last().is_some_and(|im| im.width == 0) {
            images.pop();
        }
        let mut state = Vec::new();
        for k in &self.state {
            let Some(v) = wire::lookup(request, k) else {
                continue;
            };
            let a = wire::as_array(v, k)?;
            if a.dtype == DType::Bool && a.numel() > 0 {
                return Err(WireError::Value(format!(
                    "`{k}`: a bool array is not a state"
                )));
            }
            state.extend(a.to_f64().into_iter().map(|v| v as f32));
        }
        let prompt_value = match (wire::lookup(request, &self.prompt), &self.default_prompt) {
            (Some(v), _) => v,
            (None, Some(d)) => &Value::from(d.as_str()),
            (None, None) => get(&self.prompt)?,
        };
        let prompt = match prompt_value {
            Value::String(s) => s
                .as_str()
                .ok_or_else(|| WireError::Value(format!("`{}` is not valid UTF-8", self.prompt)))?
                .to_string(),
            other => {
                return Err(WireError::Value(format!(
                    "`{}` must be a string, found {}",
                    self.prompt,
                    wire::kind(other)
                )))
            }
        };
        Ok(Observation {
            images,
            state,
            prompt,
        })
    }

    /// The keys as a sentence, for errors and the metadata.
    pub fn describe(&self) -> String {
        let mut keys: Vec<&str> = self.images.iter().map(String::as_str).collect();
        keys.extend(self.state.iter().map(String::as_str));
        keys.push(&self.prompt);
        keys.iter()
            .map(|k| format!("`{k}`"))
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// The keys as a msgpack map (the metadata's `observation_keys`).
    pub fn to_value(&self) -> Value {
        let list = |v: &[String]| Value::Array(v.iter().map(|s| Value::from(s.as_str())).collect());
        Value::Map(vec![
            (Value::from("images"), list(&self.images)),
            (Value::from("state"), list(&self.state)),
            (Value::from("prompt"), Value::from(self.prompt.as_str())),
        ])
    }
}

/// An RGB image from a `[H, W, 3]` or `[3, H, W]` array.
fn image(value: &Value, key: &str) -> Result<RgbImage, WireError> {
    let a = wire::as_array(value, key)?;
    let bad = |d: String| WireError::Value(format!("`{key}`: {d}"));
    let (h, w, chw) = match a.shape[..] {
        [3, h, w] if w != 3 => (h, w, true),
        [h, w, 3] => (h, w, false),
        _ => {
            return Err(bad(format!(
                "an image is [H, W, 3] or [3, H, W], found shape {:?}",
                a.shape
            )))
        }
    };
    if h == 0 || w == 0 {
        return Err(bad("an empty image".into()));
    }
    let bytes: Vec<u8> = match a.dtype {
        DType::U8 => a.data,
        DType::F16 | DType::F32 | DType::F64 => a
            .to_f64()
            .iter()
            .map(|&v| (255.0 * v).clamp(0.0, 255.0) as u8)
            .collect(),
        other => return Err(bad(format!("images are uint8 or float, found {other:?}"))),
    };
    let data = if chw {
        let plane = h * w;
        (0..plane)
            .flat_map(|i| (0..3).map(move |c| (c, i)))
            .map(|(c, i)| bytes[c * plane + i])
            .collect()
    } else {
        bytes
    };
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::NdArray;

    fn u8_array(shape: &[usize], data: Vec<u8>) -> Value {
        let mut v = NdArray::encode_f32(&[], shape);
        if let Value::Map(m) = &mut v {
            m[1].1 = Value::Binary(data);
            m[2].1 = Value::from("|u1");
        }
        v
    }

    fn libero(image: Value) -> Value {
        Value::Map(vec![
            (Value::from("observation/image"), image.clone()),
            (Value::from("observation/wrist_image"), image),
            (
                Value::from("observation/state"),
                NdArray::encode_f32(&[0.5; 8], &[8]),
            ),
            (Value::from("prompt"), Value::from("pick up the bowl")),
        ])
    }

    #[test]
    fn the_libero_preset_reads_openpis_keys() {
        let keys = KeyMap::new(&ServeConfig::default(), Cameras::All);
        let img = u8_array(&[2, 2, 3], (0..12).collect());
        let obs = keys.observation(&libero(img)).unwrap();
        assert_eq!(obs.images.len(), 2);
        assert_eq!((obs.images[0].width, obs.images[0].height), (2, 2));
        assert_eq!(obs.images[0].data, (0..12).collect::<Vec<u8>>());
        assert_eq!(obs.state, vec![0.5; 8]);
        assert_eq!(obs.prompt, "pick up the bowl");
        // A one-camera model reads the first key only.
        assert_eq!(
            KeyMap::new(&ServeConfig::default(), Cameras::Exactly(1))
                .images
                .len(),
            1
        );
    }

    #[test]
    fn chw_images_are_transposed() {
        let keys = KeyMap::new(&ServeConfig::default(), Cameras::Exactly(1));
        // Channel planes R = 1, G = 2, B = 3 over a 1 × 2 image.
        let img = u8_array(&[3, 1, 2], vec![1, 1, 2, 2, 3, 3]);
        let obs = keys.observation(&libero(img)).unwrap();
        assert_eq!(obs.images[0].data, vec![1, 2, 3, 1, 2, 3]);
    }

    #[test]
    fn bad_requests_name_the_key() {
        let keys = KeyMap::new(&ServeConfig::default(), Cameras::All);
        let err = |v: &Value| keys.observation(v).unwrap_err().to_string();
        let e = err(&Value::Map(vec![]));
        assert!(e.contains("missing key `observation/image`"), "{e}");
        let e = err(&libero(u8_array(&[2, 2, 4], vec![0; 16])));
        assert!(
            e.contains("`observation/image`") && e.contains("[2, 2, 4]"),
            "{e}"
        );
        let mut req = libero(u8_array(&[2, 2, 3], vec![0; 12]));
        if let Value::Map(m) = &mut req {
            m[3].1 = Value::from(3);
        }
        assert!(err(&req).contains("`prompt` must be a string"));
        assert!(err(&Value::from(1)).contains("a map"));
    }

    #[test]
    fn aloha_slots_mask_missing_cameras_and_the_default_prompt_fills_in() {
        let serve = ServeConfig {
            preset: ecovla_core::config::ServePreset::Aloha,
            default_prompt: Some("Transfer cube".into()),
            ..ServeConfig::default()
        };
        let keys = KeyMap::new(&serve, Cameras::Slots(3));
        // openpi's ALOHA sim client: one CHW camera under `images`, the state, no prompt.
        let req = Value::Map(vec![
            (
                Value::from("images"),
                Value::Map(vec![(
                    Value::from("cam_high"),
                    u8_array(&[3, 2, 2], vec![7; 12]),
                )]),
            ),
            (Value::from("state"), NdArray::encode_f32(&[0.0; 14], &[14])),
        ]);
        let obs = keys.observation(&req).unwrap();
        assert_eq!(obs.images.len(), 1);
        assert_eq!(
            (obs.state.len(), obs.prompt.as_str()),
            (14, "Transfer cube")
        );
        // Without the first camera it is an error naming it.
        let e = keys
            .observation(&Value::Map(vec![(Value::from("state"), Value::from(1))]))
            .unwrap_err();
        assert!(e.to_string().contains("images.cam_high"), "{e}");
    }
}

#[cfg(test)]
mod seed_tests {
    use super::*;

    /// The fuzz corpus's seeds (`tools/make_fuzz_seeds.py`) are valid requests.
    #[test]
    fn the_fuzz_seeds_are_valid_requests() {
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/serve_request");
        let libero = std::fs::read(dir.join("seed-libero.msgpack")).unwrap();
        let obs = KeyMap::new(&ServeConfig::default(), Cameras::All)
            .observation(&wire::decode(&libero).unwrap())
            .unwrap();
        assert_eq!((obs.images.len(), obs.state.len()), (2, 8));
        let aloha = std::fs::read(dir.join("seed-aloha.msgpack")).unwrap();
        let serve = ServeConfig {
            preset: ecovla_core::config::ServePreset::Aloha,
            default_prompt: Some("p".into()),
            ..ServeConfig::default()
        };
        let obs = KeyMap::new(&serve, Cameras::Slots(3))
            .observation(&wire::decode(&aloha).unwrap())
            .unwrap();
        assert_eq!((obs.images.len(), obs.state.len()), (1, 14));
    }
}
