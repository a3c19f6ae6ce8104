//! A deterministic synthetic scene stream that exercises the EAP trigger the way a robot
//! camera does: phases of stillness, slow drift, fast motion, a cut to a new scene, and
//! lighting flicker, with known boundaries so tests can assert where the trigger fires.
//!
//! A scene is a vertical background gradient plus a handful of coloured discs and boxes
//! (the "objects") and one dark disc that moves like a gripper. Every camera renders the
//! same scene through its own fixed offset and zoom. Every frame carries small per-pixel
//! sensor noise (±`noise` grey levels), so even a still phase has similarities that vary
//! from frame to frame — which is what makes the trigger's quantile meaningful there.
//! Everything derives from `seed` through a counter-based hash, so frame `t` is the same
//! whether or not frames before it were generated.

use ecovla_core::observation::{Observation, RgbImage};

/// What the scene does during a phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseKind {
    /// Nothing moves; only sensor noise changes.
    Still,
    /// Objects and gripper drift by about half a pixel per frame.
    SlowDrift,
    /// The gripper sweeps across the image and objects move several pixels per frame.
    FastMotion,
    /// The first frame shows a new scene (new objects, colours, background), then it is
    /// still.
    Cut,
    /// Global brightness oscillates by ±25% with a period of 4 frames.
    Flicker,
}

impl PhaseKind {
    /// The kind's name as it is serialized (`slow_drift`, …).
    pub fn name(self) -> &'static str {
        match self {
            Self::Still => "still",
            Self::SlowDrift => "slow_drift",
            Self::FastMotion => "fast_motion",
            Self::Cut => "cut",
            Self::Flicker => "flicker",
        }
    }
}

/// A phase of `steps` frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Phase {
    pub kind: PhaseKind,
    pub steps: usize,
}

/// The stream's parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticConfig {
    pub seed: u64,
    pub width: usize,
    pub height: usize,
    /// Number of cameras (each renders the scene with its own offset and zoom).
    pub cameras: usize,
    /// Length of the proprioceptive state vector.
    pub state_dim: usize,
    pub prompt: String,
    /// Per-pixel noise amplitude in grey levels.
    pub noise: u8,
    pub phases: Vec<Phase>,
}

impl SyntheticConfig {
    /// A 224×224 two-camera episode that visits every phase kind:
    /// still 24, slow drift 16, fast motion 12, cut (+still) 24, flicker 12, still 12.
    pub fn standard(seed: u64) -> Self {
        use PhaseKind::*;
        let phase = |kind, steps| Phase { kind, steps };
        Self {
            seed,
            width: 224,
            height: 224,
            cameras: 2,
            state_dim: 8,
            prompt: "put the red block in the bowl".into(),
            noise: 3,
            phases: vec![
                phase(Still, 24),
                phase(SlowDrift, 16),
                phase(FastMotion, 12),
                phase(Cut, 24),
                phase(Flicker, 12),
                phase(Still, 12),
            ],
        }
    }

    /// Total frames over all phases.
    pub fn steps(&self) -> usize {
        self.phases.iter().map(|p| p.steps).sum()
    }
}

/// Where frame `t` falls in the phase list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PhaseAt {
    pub index: usize,
    pub kind: PhaseKind,
    /// Frame index within the phase.
    pub offset: usize,
    /// The phase's first frame in the episode.
    pub start: usize,
}

#[derive(Debug, Clone, Copy)]
struct Object {
    x: f32,
    y: f32,
    radius: f32,
    color: [f32; 3],
    square: bool,
    vx: f32,
    vy: f32,
}

#[derive(Debug, Clone)]
struct Scene {
    top: [f32; 3],
    bottom: [f32; 3],
    objects: Vec<Object>,
}

/// The stream itself. [`SyntheticEpisode::frame`] is random access.
#[derive(Debug, Clone)]
pub struct SyntheticEpisode {
    config: SyntheticConfig,
}

impl SyntheticEpisode {
    pub fn new(config: SyntheticConfig) -> Self {
        Self { config }
    }

    pub fn config(&self) -> &SyntheticConfig {
        &self.config
    }

    pub fn len(&self) -> usize {
        self.config.steps()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The phase of frame `t` (the last phase for `t` past the end).
    pub fn phase_at(&self, t: usize) -> PhaseAt {
        let mut start = 0;
        for (index, p) in self.config.phases.iter().enumerate() {
            if t < start + p.steps || index + 1 == self.config.phases.len() {
                return PhaseAt {
                    index,
                    kind: p.kind,
                    offset: t - start,
                    start,
                };
            }
            start += p.steps;
        }
        PhaseAt {
            index: 0,
            kind: PhaseKind::Still,
            offset: t,
            start: 0,
        }
    }

    /// Frames at which the scene is replaced (the first frame of every `Cut` phase).
    pub fn cut_frames(&self) -> Vec<usize> {
        let mut start = 0;
        let mut out = Vec::new();
        for p in &self.config.phases {
            if p.kind == PhaseKind::Cut {
                out.push(start);
            }
            start += p.steps;
        }
        out
    }

    /// The observation at frame `t`.
    pub fn frame(&self, t: usize) -> Observation {
        let (scene, time) = self.scene_at(t);
        let brightness = match self.phase_at(t).kind {
            PhaseKind::Flicker => {
                let phase = self.phase_at(t).offset as f32 * std::f32::consts::FRAC_PI_2;
                1.0 + 0.25 * phase.sin()
            }
            _ => 1.0,
        };
        let images = (0..self.config.cameras)
            .map(|cam| self.render(&scene, time, cam, brightness, t))
            .collect();
        let state = (0..self.config.state_dim)
            .map(|i| (0.05 * t as f32 + i as f32).sin() * 0.5 + self.noise(t, i, 9999, 0) * 0.01)
            .collect();
        Observation {
            images,
            state,
            prompt: self.config.prompt.clone(),
        }
    }

    /// The scene in force at `t` and the motion time within it: the scene is regenerated
    /// at every cut; motion time advances by the phase's speed per frame.
    fn scene_at(&self, t: usize) -> (Scene, f32) {
        let mut scene_id = 0u64;
        let mut time = 0.0f32;
        let mut start = 0;
        for p in &self.config.phases {
            if p.kind == PhaseKind::Cut && t >= start {
                scene_id += 1;
                time = 0.0;
            }
            let speed = match p.kind {
                PhaseKind::SlowDrift => 0.5,
                PhaseKind::FastMotion => 6.0,
                _ => 0.0,
            };
            let frames = (t.saturating_sub(start)).min(p.steps) as f32;
            if t >= start {
                time += speed * frames;
            }
            start += p.steps;
            if t < start {
                break;
            }
        }
        (self.make_scene(scene_id), time)
    }

    fn make_scene(&self, scene_id: u64) -> Scene {
        let r = |i: u64| self.unit(scene_id, i);
        let (w, h) = (self.config.width as f32, self.config.height as f32);
        let color = |i: u64| [r(i), r(i + 1), r(i + 2)].map(|c| 40.0 + 200.0 * c);
        let n_objects = 4 + (r(10) * 3.0) as u64;
        let mut objects: Vec<Object> = (0..n_objects)
            .map(|o| {
                let b = 100 + 10 * o;
                let angle = r(b + 6) * std::f32::consts::TAU;
                Object {
                    x: w * (0.15 + 0.7 * r(b)),
                    y: h * (0.15 + 0.7 * r(b + 1)),
                    radius: w.min(h) * (0.06 + 0.08 * r(b + 2)),
                    color: color(b + 3),
                    square: r(b + 7) > 0.5,
                    vx: angle.cos(),
                    vy: angle.sin(),
                }
            })
            .collect();
        // The gripper: dark, sweeps horizontally faster than the objects drift.
        objects.push(Object {
            x: w * 0.2,
            y: h * 0.3,
            radius: w.min(h) * 0.09,
            color: [30.0, 30.0, 35.0],
            square: false,
            vx: 2.0,
            vy: 0.7,
        });
        Scene {
            top: color(1),
            bottom: color(4),
            objects,
        }
    }

    fn render(
        &self,
        scene: &Scene,
        time: f32,
        camera: usize,
        brightness: f32,
        t: usize,
    ) -> RgbImage {
        let (w, h) = (self.config.width, self.config.height);
        let zoom = 1.0 + 0.25 * camera as f32;
        let (ox, oy) = (camera as f32 * 17.0, camera as f32 * -11.0);
        let (wf, hf) = (w as f32, h as f32);
        // Object positions at this time, wrapped into the frame.
        let placed: Vec<(f32, f32, &Object)> = scene
            .objects
            .iter()
            .map(|o| {
                let x = (o.x + o.vx * time).rem_euclid(wf);
                let y = (o.y + o.vy * time).rem_euclid(hf);
                (x, y, o)
            })
            .collect();
        let mut img = RgbImage::black(w, h);
        let noise = self.config.noise as f32;
        for py in 0..h {
            for px in 0..w {
                // Scene coordinates seen by this camera.
                let sx = (px as f32 - wf / 2.0) / zoom + wf / 2.0 + ox;
                let sy = (py as f32 - hf / 2.0) / zoom + hf / 2.0 + oy;
                let g = (sy / hf).clamp(0.0, 1.0);
                let mut c = [0usize, 1, 2].map(|i| scene.top[i] * (1.0 - g) + scene.bottom[i] * g);
                for &(x, y, o) in &placed {
                    let (dx, dy) = (sx - x, sy - y);
                    let inside = if o.square {
                        dx.abs() < o.radius && dy.abs() < o.radius
                    } else {
                        dx * dx + dy * dy < o.radius * o.radius
                    };
                    if inside {
                        c = o.color;
                    }
                }
                let i = 3 * (py * w + px);
                for (ch, &value) in c.iter().enumerate() {
                    let n = noise * (2.0 * self.noise(t, i + ch, camera as u64, 1) - 1.0);
                    img.data[i + ch] = (value * brightness + n).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        img
    }

    /// A uniform number in [0, 1) for (scene, index): fixed per scene.
    fn unit(&self, scene: u64, i: u64) -> f32 {
        hash01(self.config.seed, scene.wrapping_mul(0x9E37_79B9) ^ i, 0)
    }

    /// Per-frame noise in [0, 1).
    fn noise(&self, t: usize, i: usize, stream: u64, salt: u64) -> f32 {
        hash01(
            self.config.seed ^ (stream << 48) ^ (salt << 40),
            t as u64,
            i as u64,
        )
    }
}

/// SplitMix64-style counter hash to [0, 1).
fn hash01(seed: u64, a: u64, b: u64) -> f32 {
    let mut z = seed
        .wrapping_add(a.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(b.wrapping_mul(0xD1B5_4A32_D192_ED03));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 40) as f32 / (1u64 << 24) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phase_names_are_their_serialized_form() {
        use PhaseKind::*;
        for k in [Still, SlowDrift, FastMotion, Cut, Flicker] {
            assert_eq!(serde_json::to_value(k).unwrap(), k.name());
        }
    }

    fn small(seed: u64) -> SyntheticEpisode {
        let mut c = SyntheticConfig::standard(seed);
        c.width = 48;
        c.height = 40;
        SyntheticEpisode::new(c)
    }

    #[test]
    fn frames_are_deterministic_and_random_access() {
        let a = small(3);
        let b = small(3);
        assert_eq!(a.frame(30), b.frame(30));
        let _ = a.frame(5);
        assert_eq!(a.frame(30), b.frame(30));
        assert_ne!(a.frame(30), small(4).frame(30));
        let f = a.frame(0);
        assert_eq!(f.images.len(), 2);
        assert_eq!(f.images[0].data.len(), 48 * 40 * 3);
        assert_eq!(f.state.len(), 8);
        assert_ne!(f.images[0], f.images[1], "cameras see different views");
    }

    #[test]
    fn phases_are_located_by_frame() {
        let e = small(0);
        assert_eq!(e.len(), 100);
        assert_eq!(e.phase_at(0).kind, PhaseKind::Still);
        assert_eq!(e.phase_at(24).kind, PhaseKind::SlowDrift);
        let p = e.phase_at(53);
        assert_eq!((p.kind, p.offset, p.start), (PhaseKind::Cut, 1, 52));
        assert_eq!(e.cut_frames(), vec![52]);
    }

    /// Mean absolute pixel difference between consecutive frames of camera 0.
    fn diff(e: &SyntheticEpisode, t: usize) -> f64 {
        let (a, b) = (e.frame(t - 1), e.frame(t));
        let (a, b) = (&a.images[0].data, &b.images[0].data);
        a.iter()
            .zip(b)
            .map(|(x, y)| (*x as f64 - *y as f64).abs())
            .sum::<f64>()
            / a.len() as f64
    }

    #[test]
    fn phases_move_the_scene_as_named() {
        let e = small(1);
        let still = diff(&e, 10);
        let drift = diff(&e, 30);
        let fast = diff(&e, 45);
        let cut = diff(&e, 52);
        let after_cut = diff(&e, 60);
        let flicker = diff(&e, 80);
        // Sensor noise alone: two independent uniform(−3, 3) values differ by 2a/3 = 2 grey
        // levels on average.
        assert!(still < 2.5, "still {still}");
        assert!(after_cut < 2.5, "after cut {after_cut}");
        assert!(drift > still, "drift {drift} vs still {still}");
        assert!(fast > 2.0 * drift, "fast {fast} vs drift {drift}");
        assert!(cut > fast, "cut {cut} vs fast {fast}");
        assert!(flicker > 4.0 * still, "flicker {flicker}");
    }
}
