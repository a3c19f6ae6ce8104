//! A recorded episode on disk: image frames per camera plus the states and the prompt.
//!
//! ```text
//! my-episode/
//!   episode.json        {"prompt": "put the bowl on the plate",
//!                        "cameras": ["third_person", "wrist"]}
//!   states.jsonl        one JSON array of numbers per step (optional: no file = empty
//!                       state); or "states": [[…], …] inside episode.json
//!   third_person/       000000.png, 000001.png, …   (PNG or JPEG, any names: sorted)
//!   wrist/              000000.jpg, …               (the same number of frames)
//! ```
//! Frames are matched across cameras by their position in name order. Every camera must
//! hold the same number of frames, and the states (when given) one per frame.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use thiserror::Error;

use ecovla_core::observation::{Observation, RgbImage};

#[derive(Debug, Error)]
pub enum EpisodeError {
    #[error("cannot read {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {detail}", path.display())]
    Invalid { path: PathBuf, detail: String },
    #[error("cannot decode image {}: {detail}", path.display())]
    Image { path: PathBuf, detail: String },
    #[error(
        "image {} declares {width}×{height} pixels, more than ecovla reads ({MAX_IMAGE_SIDE} \
         a side, {MAX_IMAGE_PIXELS} in all)",
        path.display()
    )]
    ImageTooLarge {
        path: PathBuf,
        width: u32,
        height: u32,
    },
    #[error(
        "image {} is {bytes} bytes, more than ecovla reads ({MAX_IMAGE_FILE_BYTES})",
        path.display()
    )]
    ImageFileTooLarge { path: PathBuf, bytes: u64 },
}

/// The largest image a frame or an observation may declare, checked from its header before
/// anything is decoded: 16384 pixels a side, 64 Mi pixels in all (a 4K camera frame has
/// 8.3 M).
pub const MAX_IMAGE_SIDE: u32 = 16_384;
pub const MAX_IMAGE_PIXELS: u64 = 64 << 20;
/// The largest image file read into memory (an uncompressed 64 Mi-pixel RGBA frame).
pub const MAX_IMAGE_FILE_BYTES: u64 = 256 << 20;
/// What a decoder may allocate: 64 Mi pixels of 16-bit RGBA.
const MAX_DECODE_ALLOC: u64 = MAX_IMAGE_PIXELS * 8;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EpisodeFile {
    prompt: String,
    cameras: Vec<String>,
    #[serde(default)]
    states: Option<Vec<Vec<f32>>>,
}

/// A folder episode: frames are decoded lazily, one step at a time.
#[derive(Debug, Clone)]
pub struct FolderEpisode {
    root: PathBuf,
    prompt: String,
    cameras: Vec<String>,
    /// `frames[c][t]`: the file of camera `c` at step `t`.
    frames: Vec<Vec<PathBuf>>,
    states: Vec<Vec<f32>>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> EpisodeError + '_ {
    move |source| EpisodeError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn invalid(path: &Path, detail: impl Into<String>) -> EpisodeError {
    EpisodeError::Invalid {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

impl FolderEpisode {
    /// Reads `episode.json`, lists every camera's frames and reads the states.
    pub fn open(root: &Path) -> Result<Self, EpisodeError> {
        let meta_path = root.join("episode.json");
        let text = std::fs::read_to_string(&meta_path).map_err(io(&meta_path))?;
        let meta: EpisodeFile = serde_json::from_str(&text)
            .map_err(|e| invalid(&meta_path, format!("not a valid episode file: {e}")))?;
        if meta.cameras.is_empty() {
            return Err(invalid(&meta_path, "`cameras` names no camera"));
        }
        let mut frames = Vec::with_capacity(meta.cameras.len());
        for cam in &meta.cameras {
            let dir = root.join(cam);
            let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
                .map_err(io(&dir))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    matches!(
                        p.extension()
                            .and_then(|e| e.to_str())
                            .map(str::to_ascii_lowercase)
                            .as_deref(),
                        Some("png" | "jpg" | "jpeg")
                    )
                })
                .collect();
            files.sort();
            if files.is_empty() {
                return Err(invalid(&dir, "holds no .png/.jpg/.jpeg frames"));
            }
            frames.push(files);
        }
        let steps = frames[0].len();
        for (cam, f) in meta.cameras.iter().zip(&frames) {
            if f.len() != steps {
                return Err(invalid(
                    &root.join(cam),
                    format!(
                        "holds {} frames, camera `{}` holds {steps}",
                        f.len(),
                        meta.cameras[0]
                    ),
                ));
            }
        }
        let states_path = root.join("states.jsonl");
        let states = match (meta.states, states_path.exists()) {
            (Some(_), true) => {
                return Err(invalid(
                    root,
                    "states are given both in episode.json and in states.jsonl",
                ))
            }
            (Some(s), false) => s,
            (None, true) => read_jsonl_states(&states_path)?,
            (None, false) => vec![Vec::new(); steps],
        };
        if states.len() != steps {
            return Err(invalid(
                root,
                format!("{} states for {steps} frames", states.len()),
            ));
        }
        Ok(Self {
            root: root.to_path_buf(),
            prompt: meta.prompt,
            cameras: meta.cameras,
            frames,
            states,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn cameras(&self) -> &[String] {
        &self.cameras
    }

    pub fn len(&self) -> usize {
        self.frames[0].len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The observation at step `t` (decodes the frames).
    pub fn frame(&self, t: usize) -> Result<Observation, EpisodeError> {
        let images = self
            .frames
            .iter()
            .map(|f| read_rgb(&f[t]))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Observation {
            images,
            state: self.states[t].clone(),
            prompt: self.prompt.clone(),
        })
    }
}

fn read_jsonl_states(path: &Path) -> Result<Vec<Vec<f32>>, EpisodeError> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str::<Vec<f32>>(l).map_err(|e| {
                invalid(
                    path,
                    format!("line {}: expected a JSON array of numbers: {e}", i + 1),
                )
            })
        })
        .collect()
}

/// Decodes a PNG or JPEG file to 8-bit RGB.
pub fn read_rgb(path: &Path) -> Result<RgbImage, EpisodeError> {
    let bytes = std::fs::metadata(path).map_err(io(path))?.len();
    if bytes > MAX_IMAGE_FILE_BYTES {
        return Err(EpisodeError::ImageFileTooLarge {
            path: path.to_path_buf(),
            bytes,
        });
    }
    decode_rgb(&std::fs::read(path).map_err(io(path))?, path)
}

/// Decodes PNG or JPEG bytes (read from `path`, which errors name) to 8-bit RGB, refusing
/// an image larger than [`MAX_IMAGE_SIDE`] / [`MAX_IMAGE_PIXELS`] before decoding it.
pub fn decode_rgb(bytes: &[u8], path: &Path) -> Result<RgbImage, EpisodeError> {
    let image_error = |e: image::ImageError| EpisodeError::Image {
        path: path.to_path_buf(),
        detail: e.to_string(),
    };
    let reader = || {
        image::ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(io(path))
    };
    let (width, height) = reader()?.into_dimensions().map_err(image_error)?;
    if width > MAX_IMAGE_SIDE
        || height > MAX_IMAGE_SIDE
        || width as u64 * height as u64 > MAX_IMAGE_PIXELS
    {
        return Err(EpisodeError::ImageTooLarge {
            path: path.to_path_buf(),
            width,
            height,
        });
    }
    let mut decoder = reader()?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_DECODE_ALLOC);
    decoder.limits(limits);
    let img = decoder.decode().map_err(image_error)?.to_rgb8();
    let (w, h) = img.dimensions();
    Ok(RgbImage {
        width: w as usize,
        height: h as usize,
        data: img.into_raw(),
    })
}

/// Encodes an RGB image as PNG (tools and tests write episodes with it).
pub fn write_png(path: &Path, img: &RgbImage) -> Result<(), EpisodeError> {
    image::save_buffer(
        path,
        &img.data,
        img.width as u32,
        img.height as u32,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| EpisodeError::Image {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Phase, PhaseKind, SyntheticConfig, SyntheticEpisode};

    fn crc32(bytes: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &b in bytes {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 == 1 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }

    /// A PNG that is only a signature and a header chunk declaring `w`×`h` RGB pixels, and
    /// an image-data chunk of a few bytes.
    fn png_header(w: u32, h: u32) -> Vec<u8> {
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut chunk = |kind: &[u8], data: &[u8]| {
            out.extend((data.len() as u32).to_be_bytes());
            let mut body = kind.to_vec();
            body.extend(data);
            out.extend(&body);
            out.extend(crc32(&body).to_be_bytes());
        };
        let mut ihdr = w.to_be_bytes().to_vec();
        ihdr.extend(h.to_be_bytes());
        ihdr.extend([8, 2, 0, 0, 0]);
        chunk(b"IHDR", &ihdr);
        chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00]);
        chunk(b"IEND", &[]);
        out
    }

    #[test]
    fn an_absurd_declared_image_size_is_refused_before_decoding() {
        let dir = tempfile::tempdir().unwrap();
        for (w, h) in [(100_000, 100_000), (16_384, 16_384), (20_000, 10)] {
            let path = dir.path().join(format!("{w}x{h}.png"));
            std::fs::write(&path, png_header(w, h)).unwrap();
            let err = read_rgb(&path).unwrap_err();
            assert!(
                matches!(err, EpisodeError::ImageTooLarge { width, height, .. }
                    if (width, height) == (w, h)),
                "{err}"
            );
            let text = err.to_string();
            assert!(
                text.contains(&format!("{w}x{h}.png")) && text.contains("16384"),
                "{text}"
            );
        }
        // Refused from the header: this process never held such an image (its whole peak
        // resident set, every test of this binary included, stays small).
        let status = std::fs::read_to_string("/proc/self/status").unwrap();
        let peak_kib: u64 = status
            .lines()
            .find_map(|l| l.strip_prefix("VmHWM:"))
            .and_then(|v| v.split_whitespace().next()?.parse().ok())
            .unwrap();
        assert!(peak_kib < 96 << 10, "peak RSS {peak_kib} KiB");
        // Within the limits, the same crafted file reaches the decoder, which refuses its
        // missing pixel data.
        let path = dir.path().join("small.png");
        std::fs::write(&path, png_header(64, 64)).unwrap();
        assert!(matches!(
            read_rgb(&path).unwrap_err(),
            EpisodeError::Image { .. }
        ));
    }

    /// Writes `steps` synthetic frames as a folder episode.
    fn write_episode(dir: &Path, steps: usize, states_jsonl: bool) -> SyntheticEpisode {
        let mut c = SyntheticConfig::standard(2);
        c.width = 40;
        c.height = 30;
        c.phases = vec![Phase {
            kind: PhaseKind::SlowDrift,
            steps,
        }];
        let e = SyntheticEpisode::new(c);
        std::fs::create_dir_all(dir.join("third_person")).unwrap();
        std::fs::create_dir_all(dir.join("wrist")).unwrap();
        let mut lines = String::new();
        for t in 0..steps {
            let f = e.frame(t);
            write_png(&dir.join(format!("third_person/{t:06}.png")), &f.images[0]).unwrap();
            write_png(&dir.join(format!("wrist/{t:06}.png")), &f.images[1]).unwrap();
            lines += &serde_json::to_string(&f.state).unwrap();
            lines += "\n";
        }
        let meta = if states_jsonl {
            std::fs::write(dir.join("states.jsonl"), lines).unwrap();
            r#"{"prompt": "put the red block in the bowl", "cameras": ["third_person", "wrist"]}"#
                .to_string()
        } else {
            r#"{"prompt": "p", "cameras": ["third_person", "wrist"]}"#.to_string()
        };
        std::fs::write(dir.join("episode.json"), meta).unwrap();
        e
    }

    #[test]
    fn reads_frames_states_and_prompt_losslessly() {
        let dir = tempfile::tempdir().unwrap();
        let synthetic = write_episode(dir.path(), 3, true);
        let e = FolderEpisode::open(dir.path()).unwrap();
        assert_eq!(e.len(), 3);
        assert_eq!(e.cameras(), ["third_person", "wrist"]);
        for t in 0..3 {
            let (a, b) = (e.frame(t).unwrap(), synthetic.frame(t));
            assert_eq!(a.images, b.images, "PNG round trip is lossless");
            assert_eq!(a.state, b.state);
            assert_eq!(a.prompt, "put the red block in the bowl");
        }
    }

    #[test]
    fn jpeg_frames_decode() {
        let dir = tempfile::tempdir().unwrap();
        write_episode(dir.path(), 2, true);
        let png = dir.path().join("wrist/000001.png");
        let original = read_rgb(&png).unwrap();
        std::fs::remove_file(&png).unwrap();
        let jpg = dir.path().join("wrist/000001.jpg");
        let file = std::fs::File::create(&jpg).unwrap();
        image::codecs::jpeg::JpegEncoder::new_with_quality(file, 95)
            .encode(
                &original.data,
                original.width as u32,
                original.height as u32,
                image::ExtendedColorType::Rgb8,
            )
            .unwrap();
        let e = FolderEpisode::open(dir.path()).unwrap();
        let decoded = &e.frame(1).unwrap().images[1];
        assert_eq!((decoded.width, decoded.height), (40, 30));
        let mean_err = decoded
            .data
            .iter()
            .zip(&original.data)
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / original.data.len() as f64;
        assert!(mean_err < 6.0, "JPEG q95 stays close: {mean_err}");
    }

    #[test]
    fn missing_states_give_empty_states() {
        let dir = tempfile::tempdir().unwrap();
        write_episode(dir.path(), 2, false);
        let e = FolderEpisode::open(dir.path()).unwrap();
        assert!(e.frame(1).unwrap().state.is_empty());
    }

    #[test]
    fn bad_episodes_name_the_file_and_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let err = FolderEpisode::open(dir.path()).unwrap_err().to_string();
        assert!(err.contains("episode.json"), "{err}");

        write_episode(dir.path(), 3, true);
        std::fs::remove_file(dir.path().join("wrist/000002.png")).unwrap();
        let err = FolderEpisode::open(dir.path()).unwrap_err().to_string();
        assert!(err.contains("wrist") && err.contains("2 frames"), "{err}");

        let dir = tempfile::tempdir().unwrap();
        write_episode(dir.path(), 2, true);
        std::fs::write(dir.path().join("states.jsonl"), "[1, 2]\n{\"x\": 1}\n").unwrap();
        let err = FolderEpisode::open(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("states.jsonl") && err.contains("line 2"),
            "{err}"
        );

        let dir = tempfile::tempdir().unwrap();
        write_episode(dir.path(), 2, true);
        std::fs::write(dir.path().join("third_person/000001.png"), b"not a png").unwrap();
        let e = FolderEpisode::open(dir.path()).unwrap();
        let err = e.frame(1).unwrap_err().to_string();
        assert!(err.contains("000001.png"), "{err}");

        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("episode.json"),
            r#"{"prompt": "p", "cams": []}"#,
        )
        .unwrap();
        let err = FolderEpisode::open(dir.path()).unwrap_err().to_string();
        assert!(err.contains("cams"), "{err}");
    }
}
