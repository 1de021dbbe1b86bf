//! Which frames of a live camera become views of `camera calibrate --live`, and when there
//! are enough: a view is taken when the board has held still for [`STILL_FRAMES`] frames (its
//! corners moved less than `still_px` between frames: no motion blur, no rolling-shutter skew)
//! and stands far enough from every view already taken ([`MIN_NOVELTY`] in the measure of
//! [`ViewSpot::distance`]: where it is in the image, how big, how tilted). The coverage
//! targets are the offline calibration's findings turned round: what would make no finding is
//! what the live session asks for.
//!
//! Pure: a frame's sight of the board comes in as values, a decision goes out. No clock, no
//! IO. Must not touch: detection, the images, the adjustment.

use nalgebra::Vector3;

use super::{Coverage, MIN_COVERAGE_PCT, MIN_RADIUS_PCT, MIN_TILT_DEG};

/// Frames in a row the board must hold still before one is taken.
pub const STILL_FRAMES: usize = 3;
/// Default largest mean corner shift between two frames that counts as still, px.
pub const DEFAULT_STILL_PX: f64 = 0.5;
/// A still board closer than this to a view already taken (in [`ViewSpot::distance`]) is not
/// taken again: about a tenth of the image across, or 8 deg more tilt.
pub const MIN_NOVELTY: f64 = 0.15;
/// Views the live session asks for (the offline finding asks for at least 10).
pub const TARGET_VIEWS: usize = 15;
/// Views tilted beyond [`MIN_TILT_DEG`] the session asks for: the focal length's lever.
pub const TARGET_TILTED_VIEWS: usize = 3;
/// Precision the session asks of fx and fy: their standard deviation, % of the value.
pub const TARGET_FOCAL_STD_PCT: f64 = 0.1;
/// ... and of cx and cy, px.
pub const TARGET_PRINCIPAL_STD_PX: f64 = 1.0;

/// One board marker seen in a frame: its id and corners (px, OpenCV order).
pub type SeenMarker = (u32, [[f64; 2]; 4]);

/// Where a view stands among the others.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewSpot {
    /// The centre of its corners, as a share of the image's width and height (0..1).
    pub x: f64,
    pub y: f64,
    /// The square root of its corners' bounding box area over the image's area (0..1).
    pub size: f64,
    /// The board normal's x and y in the camera frame: the sines of its tilt about the image's
    /// vertical and horizontal axes (0 without a pose).
    pub tilt_x: f64,
    pub tilt_y: f64,
}

impl ViewSpot {
    /// The spot of `markers` (at least one) in a `width_px` x `height_px` image, with the
    /// board's unit normal in the camera frame when its pose is known.
    pub fn of(
        markers: &[SeenMarker],
        normal: Option<&Vector3<f64>>,
        width_px: u32,
        height_px: u32,
    ) -> ViewSpot {
        let (w, h) = (width_px as f64, height_px as f64);
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        let (mut sum, mut n) = ([0.0; 2], 0.0);
        for c in markers.iter().flat_map(|(_, c)| c) {
            for k in 0..2 {
                lo[k] = lo[k].min(c[k]);
                hi[k] = hi[k].max(c[k]);
                sum[k] += c[k];
            }
            n += 1.0;
        }
        let area = ((hi[0] - lo[0]).max(0.0) * (hi[1] - lo[1]).max(0.0)) / (w * h);
        // The normal faces the camera or away: the tilt's sign follows the side it leans to.
        let (tilt_x, tilt_y) = match normal {
            Some(n) if n.z <= 0.0 => (n.x, n.y),
            Some(n) => (-n.x, -n.y),
            None => (0.0, 0.0),
        };
        ViewSpot {
            x: sum[0] / n / w,
            y: sum[1] / n / h,
            size: area.sqrt(),
            tilt_x,
            tilt_y,
        }
    }

    /// How different two views are: the sum of the differences of position, size and tilt
    /// (each about 0..1).
    pub fn distance(&self, other: &ViewSpot) -> f64 {
        (self.x - other.x).abs()
            + (self.y - other.y).abs()
            + (self.size - other.size).abs()
            + (self.tilt_x - other.tilt_x).abs()
            + (self.tilt_y - other.tilt_y).abs()
    }

    /// Angle between the board's normal and the optical axis, deg.
    pub fn tilt_deg(&self) -> f64 {
        self.tilt_x.hypot(self.tilt_y).min(1.0).asin().to_degrees()
    }
}

/// What one frame decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// Fewer of the board's markers than a view needs.
    NotSeen,
    /// Seen, but moving (or still for fewer than [`STILL_FRAMES`] frames).
    Moving,
    /// Still, but too like view `k` (an index into the views taken).
    LikeView(usize),
    /// Take this frame as the next view.
    Take(ViewSpot),
}

/// The picker (see the module docs).
#[derive(Debug, Clone)]
pub struct ViewPicker {
    width_px: u32,
    height_px: u32,
    still_px: f64,
    min_markers: usize,
    last: Vec<SeenMarker>,
    still_frames: usize,
    taken: Vec<ViewSpot>,
}

impl ViewPicker {
    /// `min_markers`: markers a view needs; `still_px`: see [`DEFAULT_STILL_PX`].
    pub fn new(width_px: u32, height_px: u32, still_px: f64, min_markers: usize) -> ViewPicker {
        ViewPicker {
            width_px,
            height_px,
            still_px,
            min_markers: min_markers.max(1),
            last: Vec::new(),
            still_frames: 0,
            taken: Vec::new(),
        }
    }

    /// The views taken so far.
    pub fn taken(&self) -> &[ViewSpot] {
        &self.taken
    }

    /// One frame: the board's markers seen (with fitted corners) and its unit normal in the
    /// camera frame when its pose is known.
    pub fn on_frame(&mut self, markers: &[SeenMarker], normal: Option<&Vector3<f64>>) -> Decision {
        if markers.len() < self.min_markers {
            self.last.clear();
            self.still_frames = 0;
            return Decision::NotSeen;
        }
        let still = self
            .mean_shift_px(markers)
            .is_some_and(|shift| shift < self.still_px);
        self.still_frames = if still { self.still_frames + 1 } else { 1 };
        self.last.clear();
        self.last.extend_from_slice(markers);
        if self.still_frames < STILL_FRAMES {
            return Decision::Moving;
        }
        let spot = ViewSpot::of(markers, normal, self.width_px, self.height_px);
        let nearest = self
            .taken
            .iter()
            .enumerate()
            .map(|(k, t)| (k, t.distance(&spot)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match nearest {
            Some((k, d)) if d < MIN_NOVELTY => Decision::LikeView(k),
            _ => {
                self.taken.push(spot);
                Decision::Take(spot)
            }
        }
    }

    /// The mean shift of the corners of the markers this frame shares with the last, px;
    /// `None` when it shares fewer than a view needs.
    fn mean_shift_px(&self, markers: &[SeenMarker]) -> Option<f64> {
        let (mut sum, mut shared) = (0.0, 0);
        for (id, corners) in markers {
            let Some((_, before)) = self.last.iter().find(|(other, _)| other == id) else {
                continue;
            };
            shared += 1;
            for (a, b) in corners.iter().zip(before) {
                sum += (a[0] - b[0]).hypot(a[1] - b[1]);
            }
        }
        (shared >= self.min_markers).then(|| sum / (4 * shared) as f64)
    }
}

/// The coverage targets the views do not meet yet, each in words (empty: all met).
pub fn coverage_unmet(coverage: &Coverage, spots: &[ViewSpot], target_views: usize) -> Vec<String> {
    let mut unmet = Vec::new();
    if spots.len() < target_views {
        unmet.push(format!("views {} of {target_views}", spots.len()));
    }
    if coverage.cells_pct < MIN_COVERAGE_PCT {
        unmet.push(format!(
            "image cells {:.0} % of {MIN_COVERAGE_PCT:.0} % (show the board in the regions not yet covered)",
            coverage.cells_pct
        ));
    }
    if coverage.radius_pct < MIN_RADIUS_PCT {
        unmet.push(format!(
            "reach {:.0} % of {MIN_RADIUS_PCT:.0} % towards the image corners (bring the board into the corners)",
            coverage.radius_pct
        ));
    }
    let tilted = spots.iter().filter(|s| s.tilt_deg() > MIN_TILT_DEG).count();
    if tilted < TARGET_TILTED_VIEWS {
        unmet.push(format!(
            "views tilted beyond {MIN_TILT_DEG:.0} deg {tilted} of {TARGET_TILTED_VIEWS} (tilt the board, about both axes)"
        ));
    }
    unmet
}

/// The precision targets a calibration's parameters (in `PARAMETER_NAMES` order: fx, fy, cx,
/// cy first) do not meet, each in words (empty: all met). A standard deviation that is not
/// determined is unmet.
pub fn precision_unmet(parameters: &[f64], std: &[Option<f64>]) -> Vec<String> {
    let mut unmet = Vec::new();
    for (k, name) in ["fx", "fy"].iter().enumerate() {
        match (parameters.get(k), std.get(k).copied().flatten()) {
            (Some(&value), Some(s)) => {
                let pct = 100.0 * s / value.abs().max(1e-9);
                if pct > TARGET_FOCAL_STD_PCT {
                    unmet.push(format!("{name} std {pct:.3} % of {TARGET_FOCAL_STD_PCT} %"));
                }
            }
            _ => unmet.push(format!("{name} std not determined")),
        }
    }
    for (k, name) in [(2, "cx"), (3, "cy")] {
        match std.get(k).copied().flatten() {
            Some(s) if s > TARGET_PRINCIPAL_STD_PX => unmet.push(format!(
                "{name} std {s:.2} px of {TARGET_PRINCIPAL_STD_PX} px"
            )),
            Some(_) => {}
            None => unmet.push(format!("{name} std not determined")),
        }
    }
    unmet
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two markers side by side, `side` px, the first's top-left corner at (x, y).
    fn board(x: f64, y: f64, side: f64) -> Vec<SeenMarker> {
        (0..2u32)
            .map(|k| {
                let x0 = x + k as f64 * 1.5 * side;
                (
                    k,
                    [
                        [x0, y],
                        [x0 + side, y],
                        [x0 + side, y + side],
                        [x0, y + side],
                    ],
                )
            })
            .collect()
    }

    #[test]
    fn a_board_still_for_three_frames_is_taken_once_and_a_moving_one_never() {
        let mut p = ViewPicker::new(1000, 500, DEFAULT_STILL_PX, 2);
        // Moving 2 px a frame: never taken.
        for i in 0..10 {
            let d = p.on_frame(&board(100.0 + 2.0 * i as f64, 100.0, 50.0), None);
            assert_eq!(d, Decision::Moving, "frame {i}");
        }
        // Held still (0.1 px of jitter): the third still frame is taken.
        let held = [0.0, 0.1, -0.1, 0.05, 0.0];
        let decisions: Vec<Decision> = held
            .iter()
            .map(|j| p.on_frame(&board(300.0 + j, 100.0, 50.0), None))
            .collect();
        assert_eq!(decisions[0], Decision::Moving);
        assert_eq!(decisions[1], Decision::Moving);
        let Decision::Take(spot) = decisions[2] else {
            panic!("{decisions:?}")
        };
        assert!(
            (spot.x - 0.3625).abs() < 1e-3 && (spot.y - 0.25).abs() < 1e-3,
            "{spot:?}"
        );
        // Held on: the same spot is not taken again.
        assert_eq!(decisions[3], Decision::LikeView(0));
        assert_eq!(decisions[4], Decision::LikeView(0));
        assert_eq!(p.taken().len(), 1);
    }

    #[test]
    fn a_lost_board_starts_its_stillness_again_and_a_new_spot_or_tilt_is_taken() {
        let mut p = ViewPicker::new(1000, 500, DEFAULT_STILL_PX, 2);
        for _ in 0..3 {
            p.on_frame(&board(100.0, 100.0, 50.0), None);
        }
        assert_eq!(p.taken().len(), 1);
        // One marker only: not a view, and the count starts again.
        let one = &board(600.0, 300.0, 50.0)[..1];
        assert_eq!(p.on_frame(one, None), Decision::NotSeen);
        assert_eq!(
            p.on_frame(&board(600.0, 300.0, 50.0), None),
            Decision::Moving
        );
        assert_eq!(
            p.on_frame(&board(600.0, 300.0, 50.0), None),
            Decision::Moving
        );
        assert!(matches!(
            p.on_frame(&board(600.0, 300.0, 50.0), None),
            Decision::Take(_)
        ));
        // Back at the first spot, tilted 30 deg: new enough.
        let tilted = Vector3::new(0.5, 0.0, -(0.75f64).sqrt());
        for _ in 0..2 {
            p.on_frame(&board(100.0, 100.0, 50.0), Some(&tilted));
        }
        let Decision::Take(spot) = p.on_frame(&board(100.0, 100.0, 50.0), Some(&tilted)) else {
            panic!()
        };
        assert!((spot.tilt_deg() - 30.0).abs() < 1e-9, "{spot:?}");
        // A normal pointing away from the camera is the same tilt.
        let away = ViewSpot::of(&board(0.0, 0.0, 10.0), Some(&-tilted), 1000, 500);
        assert_eq!((away.tilt_x, away.tilt_y), (spot.tilt_x, spot.tilt_y));
    }

    #[test]
    fn the_targets_name_what_is_missing() {
        let spots = vec![
            ViewSpot {
                x: 0.5,
                y: 0.5,
                size: 0.3,
                tilt_x: 0.5,
                tilt_y: 0.0,
            };
            4
        ];
        let poor = Coverage {
            cells_pct: 30.0,
            radius_pct: 50.0,
        };
        let unmet = coverage_unmet(&poor, &spots, TARGET_VIEWS);
        assert_eq!(unmet.len(), 3, "{unmet:?}");
        assert!(unmet[0].starts_with("views 4 of 15"), "{unmet:?}");
        assert!(unmet[1].contains("image cells 30 %"), "{unmet:?}");
        assert!(unmet[2].contains("reach 50 %"), "{unmet:?}");
        let good = Coverage {
            cells_pct: 80.0,
            radius_pct: 90.0,
        };
        assert!(coverage_unmet(&good, &spots, 4).is_empty());
        let flat = vec![
            ViewSpot {
                tilt_x: 0.1,
                ..spots[0]
            };
            4
        ];
        assert!(coverage_unmet(&good, &flat, 4)[0].contains("tilted beyond 20 deg 0 of 3"));

        let parameters = [1000.0, 1000.0, 640.0, 360.0];
        let fine = [Some(0.5), Some(0.5), Some(0.4), Some(0.4)];
        assert!(precision_unmet(&parameters, &fine).is_empty());
        let loose = [Some(2.0), None, Some(0.4), Some(3.0)];
        let unmet = precision_unmet(&parameters, &loose);
        assert_eq!(
            unmet,
            vec![
                "fx std 0.200 % of 0.1 %".to_string(),
                "fy std not determined".to_string(),
                "cy std 3.00 px of 1 px".to_string()
            ]
        );
    }
}
