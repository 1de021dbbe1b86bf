//! `/snapshot.png` and `/snapshot.jpg`: the latest frame with its overlays, drawn and encoded
//! on the web worker that asked, never on the frame loop. Owns the overlay drawing (marker
//! outlines and ids, rig axes, each component's status colour and distance against its
//! threshold, the world rig) and the cache of the last encoding per format.
//!
//! Why a cache held under its lock: encoding a 1280x720 PNG costs tens of ms on the box; a
//! page polled by ten clients would otherwise encode ten times per poll. The first request
//! encodes, the others wait on the lock and take its result while it is younger than
//! [`CACHE_S`], so at most a few encodings run per second whatever the clients do.
//!
//! Must not touch: the frame loop's buffers beyond the slot's lock (`live`), sockets.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use nalgebra::{Point3, Vector3};

use super::live::{LiveFrame, LiveView, Setup};
use crate::monitor::{ComponentState, Status};

/// An encoding younger than this (s) is served again.
pub const CACHE_S: f64 = 0.25;

/// The two formats served.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Png,
    Jpeg,
}

impl Format {
    pub fn content_type(self) -> &'static str {
        match self {
            Format::Png => "image/png",
            Format::Jpeg => "image/jpeg",
        }
    }
}

#[derive(Debug, Default)]
struct Cached {
    at: Option<Instant>,
    bytes: Arc<Vec<u8>>,
}

/// The last encoding of each format.
#[derive(Debug, Default)]
pub struct SnapshotCache {
    png: Mutex<Cached>,
    jpeg: Mutex<Cached>,
}

impl SnapshotCache {
    /// The encoded snapshot, from the cache when it is fresh; `None` before the first frame.
    pub fn get(&self, view: &LiveView, format: Format) -> Result<Option<Arc<Vec<u8>>>, String> {
        view.demand();
        let cell = match format {
            Format::Png => &self.png,
            Format::Jpeg => &self.jpeg,
        };
        let mut cached = cell.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(at) = cached.at {
            if at.elapsed().as_secs_f64() < CACHE_S {
                return Ok(Some(cached.bytes.clone()));
            }
        }
        // Copy out of the slot first: the loop's slot is held only for the copy.
        let Some(frame) = view.with_frame(|f| (f.seq > 0).then(|| f.clone())) else {
            return Ok(None);
        };
        let rgb = draw(view.setup(), &frame);
        let bytes = encode(&rgb, format)?;
        view.requests
            .snapshots_encoded
            .fetch_add(1, Ordering::Relaxed);
        cached.at = Some(Instant::now());
        cached.bytes = Arc::new(bytes);
        Ok(Some(cached.bytes.clone()))
    }
}

fn encode(rgb: &image::RgbImage, format: Format) -> Result<Vec<u8>, String> {
    let mut out = std::io::Cursor::new(Vec::new());
    let result = match format {
        Format::Png => rgb.write_to(&mut out, image::ImageFormat::Png),
        Format::Jpeg => {
            let encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 80);
            rgb.write_with_encoder(encoder)
        }
    };
    result.map_err(|e| format!("cannot encode the snapshot: {e}"))?;
    Ok(out.into_inner())
}

type Rgb = [u8; 3];
const GREEN: Rgb = [40, 220, 60];
const ORANGE: Rgb = [255, 150, 0];
const RED: Rgb = [255, 40, 40];
const BLUE: Rgb = [60, 120, 255];
const YELLOW: Rgb = [255, 230, 0];
const GREY: Rgb = [170, 170, 170];
const WHITE: Rgb = [255, 255, 255];
const CYAN: Rgb = [0, 220, 230];

/// The colour of a component's status: ok green, moved red, missing grey, no reference yet
/// yellow.
pub fn status_colour(state: Option<&ComponentState>) -> Rgb {
    match state {
        None => GREY,
        Some(s) if !s.has_reference && s.status != Status::Missing => YELLOW,
        Some(s) => match s.status {
            Status::Ok => GREEN,
            Status::Moved => RED,
            Status::Missing => GREY,
        },
    }
}

/// A canvas: the grey frame as RGB, with lines and text drawn at a scale that suits its size.
struct Canvas {
    image: image::RgbImage,
    /// Line thickness and text scale, px.
    scale: i64,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: Rgb) {
        let (w, h) = (self.image.width() as i64, self.image.height() as i64);
        if x >= 0 && y >= 0 && x < w && y < h {
            self.image.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    }

    fn dot(&mut self, x: i64, y: i64, c: Rgb) {
        let r = self.scale / 2;
        for dy in -r..=(self.scale - 1 - r) {
            for dx in -r..=(self.scale - 1 - r) {
                self.put(x + dx, y + dy, c);
            }
        }
    }

    fn line(&mut self, a: [f64; 2], b: [f64; 2], c: Rgb) {
        if !(a.iter().chain(&b).all(|v| v.is_finite() && v.abs() < 1e6)) {
            return;
        }
        let steps = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as i64).max(1);
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let x = a[0] + t * (b[0] - a[0]);
            let y = a[1] + t * (b[1] - a[1]);
            self.dot(x.round() as i64, y.round() as i64, c);
        }
    }

    /// Text `s` times the font's 8 px, with a dark backing so it reads on any background;
    /// `at` is its top left, moved inside the image when the text would leave it.
    fn text(&mut self, at: [f64; 2], text: &str, c: Rgb, s: i64) {
        if !(at[0].is_finite() && at[1].is_finite()) {
            return;
        }
        let n = text.chars().count() as i64;
        let (w, h) = (self.image.width() as i64, self.image.height() as i64);
        let x0 = (at[0].round() as i64).min(w - n * 8 * s - s).max(s);
        let y0 = (at[1].round() as i64).min(h - 9 * s).max(s);
        for y in (y0 - s)..(y0 + 9 * s) {
            for x in (x0 - s)..(x0 + n * 8 * s + s) {
                if let Some(p) = self.pixel_mut(x, y) {
                    *p = [p[0] / 4, p[1] / 4, p[2] / 4];
                }
            }
        }
        for (i, ch) in text.chars().enumerate() {
            let glyph = font8x8::legacy::BASIC_LEGACY
                .get(ch as usize)
                .copied()
                .unwrap_or(font8x8::legacy::BASIC_LEGACY['?' as usize]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        for dy in 0..s {
                            for dx in 0..s {
                                self.put(
                                    x0 + (i as i64 * 8 + col) * s + dx,
                                    y0 + row as i64 * s + dy,
                                    c,
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    fn pixel_mut(&mut self, x: i64, y: i64) -> Option<&mut [u8; 3]> {
        let (w, h) = (self.image.width() as i64, self.image.height() as i64);
        (x >= 0 && y >= 0 && x < w && y < h)
            .then(|| &mut self.image.get_pixel_mut(x as u32, y as u32).0)
    }
}

/// The frame with its overlays.
pub fn draw(setup: &Setup, frame: &LiveFrame) -> image::RgbImage {
    let (w, h) = (frame.image.width(), frame.image.height());
    let grey = frame.image.data();
    let image = image::RgbImage::from_fn(w, h, |x, y| {
        let g = grey[(y * w + x) as usize];
        image::Rgb([g, g, g])
    });
    let mut canvas = Canvas {
        image,
        scale: (w as i64 / 640).clamp(1, 6),
    };
    let camera = &setup.camera;
    // Markers: green when the pose used them, orange when not (no rig, rejected, no pose).
    for m in &frame.observation.markers {
        let colour = if m.used { GREEN } else { ORANGE };
        for k in 0..4 {
            canvas.line(m.corners_px[k], m.corners_px[(k + 1) % 4], colour);
        }
        // The first corner (the printed top left) marked, and the id beside it.
        let c0 = m.corners_px[0];
        canvas.dot(c0[0].round() as i64, c0[1].round() as i64, CYAN);
        let s = canvas.scale as f64;
        let small = (canvas.scale / 2).max(1);
        canvas.text(
            [c0[0] + 3.0 * s, c0[1] + 3.0 * s],
            &m.id.to_string(),
            YELLOW,
            small,
        );
    }
    // Rig axes (x red, y green, z blue) at each rig's origin, half its largest extent long.
    for pose in &frame.observation.poses {
        let Some(rig) = setup.rigs.get(pose.rig_index) else {
            continue;
        };
        let extent = rig
            .markers
            .iter()
            .flat_map(|m| m.corners_mm.iter())
            .map(|c| c.norm())
            .fold(0.0f64, f64::max)
            .max(10.0);
        let length = extent;
        let at = |v: Vector3<f64>| {
            let p = pose.camera_from_rig * Point3::from(v);
            camera.project(&p.coords).map(|q| [q.x, q.y])
        };
        let Some(origin) = at(Vector3::zeros()) else {
            continue;
        };
        for (axis, colour) in [
            (Vector3::x(), RED),
            (Vector3::y(), GREEN),
            (Vector3::z(), BLUE),
        ] {
            if let Some(end) = at(axis * length) {
                canvas.line(origin, end, colour);
            }
        }
        // Labels go under the rig's markers, left-aligned with them.
        let (mut left, mut bottom) = (f64::INFINITY, f64::NEG_INFINITY);
        for m in frame
            .observation
            .markers
            .iter()
            .filter(|m| m.rig == Some(pose.rig_index))
        {
            for c in &m.corners_px {
                left = left.min(c[0]);
                bottom = bottom.max(c[1]);
            }
        }
        if !left.is_finite() {
            (left, bottom) = (origin[0], origin[1]);
        }
        let s = canvas.scale;
        let label_at = [left, bottom + 4.0 * s as f64];
        let second = [left, bottom + 15.0 * s as f64];
        if pose.rig_index == setup.world_rig {
            let name = if rig.name == "world" {
                "world".to_string()
            } else {
                format!("world ({})", rig.name)
            };
            let mark = if frame.usable[pose.rig_index] {
                ""
            } else {
                " not usable"
            };
            canvas.text(label_at, &format!("{name}{mark}"), CYAN, s);
            continue;
        }
        match setup
            .components
            .iter()
            .enumerate()
            .find(|(_, c)| c.rig_index == pose.rig_index)
        {
            Some((i, c)) => {
                let state = frame.states.get(i).and_then(|s| s.as_ref());
                let colour = status_colour(state);
                let (first, detail) = match state {
                    Some(st) if st.has_reference => (
                        format!("{} {}", c.name, st.status.as_str()),
                        format!(
                            "{:.2}/{:.2} mm {:.2}/{:.2} deg",
                            st.distance_mm, c.threshold_mm, st.angle_deg, c.threshold_deg
                        ),
                    ),
                    Some(st) => (
                        format!("{} {}", c.name, st.status.as_str()),
                        "no reference yet".to_string(),
                    ),
                    None => (c.name.clone(), "no state".to_string()),
                };
                canvas.text(label_at, &first, colour, s);
                canvas.text(second, &detail, colour, s);
                // The status colour as a frame around the component's markers.
                for m in frame
                    .observation
                    .markers
                    .iter()
                    .filter(|m| m.rig == Some(pose.rig_index))
                {
                    let grow = |k: usize| {
                        let ctr = centre(&m.corners_px);
                        let p = m.corners_px[k];
                        [
                            ctr[0] + 1.15 * (p[0] - ctr[0]),
                            ctr[1] + 1.15 * (p[1] - ctr[1]),
                        ]
                    };
                    for k in 0..4 {
                        canvas.line(grow(k), grow((k + 1) % 4), colour);
                    }
                }
            }
            None => canvas.text(label_at, &rig.name, WHITE, s),
        }
    }
    let s = canvas.scale;
    canvas.text(
        [4.0 * s as f64, 4.0 * s as f64],
        &format!(
            "{} frame {} t {:.1} s",
            setup.device_id, frame.index, frame.monitor_s
        ),
        WHITE,
        s,
    );
    canvas.image
}

fn centre(c: &[[f64; 2]; 4]) -> [f64; 2] {
    [
        (c[0][0] + c[1][0] + c[2][0] + c[3][0]) / 4.0,
        (c[0][1] + c[1][1] + c[2][1] + c[3][1]) / 4.0,
    ]
}
