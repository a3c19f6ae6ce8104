//! One observation as a JSON file — what `ecovla forward --obs` and the parity fixtures use:
//! `{"images": ["third_person.png", null, ...], "state": [...], "prompt": "..."}`, image
//! paths relative to the file, `null` for an absent camera (a 0×0 image; adapters with
//! camera masks mask it out, the others refuse it).

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::folder::{read_rgb, EpisodeError};
use ecovla_core::observation::{Observation, RgbImage};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ObservationFile {
    images: Vec<Option<PathBuf>>,
    #[serde(default)]
    state: Vec<f32>,
    prompt: String,
}

/// Reads an observation file; image paths resolve against its directory.
pub fn read_observation(path: &Path) -> Result<Observation, EpisodeError> {
    let invalid = |detail: String| EpisodeError::Invalid {
        path: path.to_path_buf(),
        detail,
    };
    let text = std::fs::read_to_string(path).map_err(|source| EpisodeError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let file: ObservationFile = serde_json::from_str(&text).map_err(|e| {
        invalid(format!(
            "not an observation file ({e}); expected {{\"images\": [...], \"state\": [...], \"prompt\": \"...\"}}"
        ))
    })?;
    if file.images.iter().all(Option::is_none) {
        return Err(invalid("`images` lists no image".into()));
    }
    let base = path.parent().unwrap_or(Path::new(""));
    let images = file
        .images
        .iter()
        .map(|p| match p {
            Some(p) => read_rgb(&base.join(p)),
            None => Ok(RgbImage::black(0, 0)),
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Observation {
        images,
        state: file.state,
        prompt: file.prompt,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn null_is_an_absent_camera_and_bad_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        crate::write_png(&dir.path().join("a.png"), &RgbImage::black(4, 3)).unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let ok = write(
            "ok.json",
            r#"{"images": ["a.png", null], "state": [0.5], "prompt": "go"}"#,
        );
        let o = read_observation(&ok).unwrap();
        assert_eq!((o.images[0].width, o.images[1].width), (4, 0));
        assert_eq!((o.state, o.prompt.as_str()), (vec![0.5], "go"));
        for (name, text, want) in [
            (
                "none.json",
                r#"{"images": [null], "prompt": "go"}"#,
                "lists no image",
            ),
            (
                "bad.json",
                r#"{"image": [], "prompt": "go"}"#,
                "not an observation file",
            ),
        ] {
            let e = read_observation(&write(name, text))
                .unwrap_err()
                .to_string();
            assert!(e.contains(name) && e.contains(want), "{e}");
        }
    }
}
