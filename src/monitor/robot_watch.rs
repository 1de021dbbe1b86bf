//! The robot watched like a fixture: with a calibration in force (world_from_base b_from_0 and
//! flange_from_tool 6_from_e) and the joints, each still stop of the robot predicts where the
//! tool rig stands in the world frame, world_from_base * base_from_flange(q) * flange_from_tool,
//! and the camera measures it (world_from_tool = inverse(camera_from_world) * camera_from_tool).
//! Where the base stands now is solved from the recent stops with the reduced model, positions
//! only: the tool point of each stop in the base frame (from the joints and the calibrated
//! tool) against the same point measured in the world frame, a rigid fit of the point sets
//! (the SVD solution of the orthogonal Procrustes problem). Positions only, because a rig's
//! orientation error reaches the base through the arm's lever (a single stop's full pose put
//! the base 1.1 mm rms off with 0.03 deg of view noise), while the spread of the stops over the
//! workspace fixes the base's rotation from positions alone. With fewer than three stops, or
//! stops on a line, only the base's translation is solved (its rotation kept). The solved base
//! against the calibrated one is the base shift. A shift beyond `threshold_mm` or `threshold_deg` on
//! `persist_stops` stops in a row is one `robot_moved` event with the estimated shift; back
//! within `hysteresis` of the thresholds on as many stops is `returned`.
//!
//! Pure: stops come in as values, no clock (stops are counted, not timed), no IO. Must not
//! touch: the joint feed, stillness (the caller hands in still stops), the camera, MQTT.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::geometry::Pose;

/// Most stops the estimate averages.
pub const MAX_RECENT_STOPS: usize = 16;

/// Thresholds and counts; the defaults are documented per field.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotWatchOptions {
    /// Base shift that is an alarm, mm (default 1.5, as a component's).
    pub threshold_mm: f64,
    /// ... or turn, deg (default 0.5).
    pub threshold_deg: f64,
    /// Stops the base is solved from (default 8, at most [`MAX_RECENT_STOPS`]).
    pub recent_stops: usize,
    /// Stops in a row beyond (or back within) the thresholds before an event (default 3).
    pub persist_stops: usize,
    /// Back within this fraction of the thresholds is `returned` (default 0.6).
    pub hysteresis: f64,
}

impl Default for RobotWatchOptions {
    fn default() -> Self {
        RobotWatchOptions {
            threshold_mm: 1.5,
            threshold_deg: 0.5,
            recent_stops: 8,
            persist_stops: 3,
            hysteresis: 0.6,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("robot watch option {field}: {message}")]
pub struct RobotWatchError {
    pub field: &'static str,
    pub message: String,
}

/// The robot base's state, like a component's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotState {
    pub moved: bool,
    /// Estimated base position now minus the calibrated one, in b, mm.
    pub offset_mm: [f64; 3],
    pub distance_mm: f64,
    pub angle_deg: f64,
    /// rms of the stops' tool positions about the fitted base, mm: the noise of one stop.
    pub noise_mm: f64,
    /// Stops in the estimate.
    pub stops: usize,
}

/// What a stop changed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobotEvent {
    Moved(RobotState),
    Returned(RobotState),
}

/// The watch over one robot.
#[derive(Debug, Clone)]
pub struct RobotWatch {
    options: RobotWatchOptions,
    world_from_base: Pose,
    flange_from_tool: Pose,
    /// (tool point in the base frame, the same point measured in the world frame), mm.
    recent: heapless::Deque<(Vector3<f64>, Vector3<f64>), MAX_RECENT_STOPS>,
    state: RobotState,
    /// Stops in a row on the other side of the thresholds than the status.
    contrary: usize,
}

impl RobotWatch {
    pub fn new(
        options: RobotWatchOptions,
        world_from_base: Pose,
        flange_from_tool: Pose,
    ) -> Result<Self, RobotWatchError> {
        for (field, v) in [
            ("threshold_mm", options.threshold_mm),
            ("threshold_deg", options.threshold_deg),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(RobotWatchError {
                    field,
                    message: format!("{v} must be a positive number"),
                });
            }
        }
        if !(1..=MAX_RECENT_STOPS).contains(&options.recent_stops) {
            return Err(RobotWatchError {
                field: "recent_stops",
                message: format!("{} must be 1 to {MAX_RECENT_STOPS}", options.recent_stops),
            });
        }
        if options.persist_stops == 0 {
            return Err(RobotWatchError {
                field: "persist_stops",
                message: "must be at least 1".into(),
            });
        }
        if !(options.hysteresis > 0.0 && options.hysteresis < 1.0) {
            return Err(RobotWatchError {
                field: "hysteresis",
                message: format!("{} must be between 0 and 1", options.hysteresis),
            });
        }
        Ok(RobotWatch {
            options,
            world_from_base,
            flange_from_tool,
            recent: heapless::Deque::new(),
            state: RobotState {
                moved: false,
                offset_mm: [0.0; 3],
                distance_mm: 0.0,
                angle_deg: 0.0,
                noise_mm: 0.0,
                stops: 0,
            },
            contrary: 0,
        })
    }

    pub fn state(&self) -> &RobotState {
        &self.state
    }

    /// A new calibration in force: the watch starts over from it.
    pub fn set_calibration(&mut self, world_from_base: Pose, flange_from_tool: Pose) {
        self.world_from_base = world_from_base;
        self.flange_from_tool = flange_from_tool;
        self.recent.clear();
        self.contrary = 0;
        self.state.moved = false;
        self.state.stops = 0;
    }

    /// One still stop: the flange pose from the joints (base_from_flange(q)) and the tool rig's
    /// measured pose in the world frame.
    pub fn on_stop(
        &mut self,
        base_from_flange: &Pose,
        world_from_tool: &Pose,
    ) -> Option<RobotEvent> {
        let model = (base_from_flange * self.flange_from_tool)
            .translation
            .vector;
        let measured = world_from_tool.translation.vector;
        if self.recent.len() >= self.options.recent_stops {
            self.recent.pop_front();
        }
        // Capacity checked above.
        let _ = self.recent.push_back((model, measured));
        self.estimate();
        let o = self.options.clone();
        let angle_deg = self.state.angle_deg;
        let beyond = self.state.distance_mm > o.threshold_mm || angle_deg > o.threshold_deg;
        let within = self.state.distance_mm <= o.hysteresis * o.threshold_mm
            && angle_deg <= o.hysteresis * o.threshold_deg;
        let contrary = if self.state.moved { within } else { beyond };
        self.contrary = if contrary { self.contrary + 1 } else { 0 };
        if self.contrary < o.persist_stops {
            return None;
        }
        self.contrary = 0;
        self.state.moved = !self.state.moved;
        // The stops before the change show the base where it was: the event's shift (and the
        // watch from now on) is solved from the stops since the change alone, not blended with
        // those before it.
        for _ in 0..self.change_point(o.persist_stops) {
            self.recent.pop_front();
        }
        self.estimate();
        Some(if self.state.moved {
            RobotEvent::Moved(self.state)
        } else {
            RobotEvent::Returned(self.state)
        })
    }
}

impl RobotWatch {
    /// Where among the recent stops the base changed: the split into an earlier and a later
    /// run (the later of at least `min_tail` stops) whose tool position differences from the
    /// calibration's prediction scatter least about their two means (a least-squares change
    /// point). Returns how many stops come before the change.
    fn change_point(&self, min_tail: usize) -> usize {
        let r: heapless::Vec<Vector3<f64>, MAX_RECENT_STOPS> = self
            .recent
            .iter()
            .map(|(m, w)| w - (self.world_from_base * nalgebra::Point3::from(*m)).coords)
            .collect();
        let scatter = |part: &[Vector3<f64>]| {
            if part.is_empty() {
                return 0.0;
            }
            let mean = part.iter().sum::<Vector3<f64>>() / part.len() as f64;
            part.iter().map(|x| (x - mean).norm_squared()).sum::<f64>()
        };
        let last = r.len().saturating_sub(min_tail.max(1));
        (0..=last)
            .min_by(|a, b| {
                let cost = |j: usize| scatter(&r[..j]) + scatter(&r[j..]);
                cost(*a).total_cmp(&cost(*b))
            })
            .unwrap_or(0)
    }

    /// The base solved from the recent stops, into the state (the status is kept).
    fn estimate(&mut self) {
        let now = fit_base(
            self.recent.iter(),
            &self.world_from_base,
            self.options.threshold_mm / 4.0,
        );
        let offset = now.translation.vector - self.world_from_base.translation.vector;
        let angle_deg = (now.rotation * self.world_from_base.rotation.inverse())
            .angle()
            .to_degrees();
        let noise_mm = residual_rms_mm(self.recent.iter(), &now);
        self.state = RobotState {
            moved: self.state.moved,
            offset_mm: [offset.x, offset.y, offset.z],
            distance_mm: offset.norm(),
            angle_deg,
            noise_mm,
            stops: self.recent.len(),
        };
    }
}

/// A stop's tool position noise assumed when judging whether the stops fix the base's
/// rotation, mm (a rendered 1280 x 720 cell gives 0.1 to 0.2).
const STOP_NOISE_MM: f64 = 0.5;

/// world_from_base from (point in base, point in world) pairs: the rigid fit when the points
/// fix the rotation well enough, else the translation alone with `calibrated`'s rotation.
/// "Well enough": the rotation's uncertainty from the points' spread (about the worst axis,
/// `STOP_NOISE_MM` / sqrt of the spread across it) moves the base origin, `lever` mm away from
/// the points, by at most `max_origin_noise_mm`. Stops close together (a production program
/// in a small area) fix the translation well and the rotation badly: a 3-stop rigid fit put a
/// still base 2.5 mm and 0.2 deg off in the rendered cell.
fn fit_base<'a>(
    pairs: impl Iterator<Item = &'a (Vector3<f64>, Vector3<f64>)> + Clone,
    calibrated: &Pose,
    max_origin_noise_mm: f64,
) -> Pose {
    let n = pairs.clone().count().max(1) as f64;
    let model_mean: Vector3<f64> = pairs.clone().map(|p| p.0).sum::<Vector3<f64>>() / n;
    let world_mean: Vector3<f64> = pairs.clone().map(|p| p.1).sum::<Vector3<f64>>() / n;
    let mut cross = Matrix3::zeros();
    let mut scatter = Matrix3::zeros();
    for (m, w) in pairs {
        cross += (w - world_mean) * (m - model_mean).transpose();
        scatter += (m - model_mean) * (m - model_mean).transpose();
    }
    let svd = cross.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return translation_only(&model_mean, &world_mean, calibrated);
    };
    let mut spread = scatter.symmetric_eigenvalues();
    spread.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    // About the axis of the largest spread the rotation is fixed by the other two.
    let rotation_sigma_rad = STOP_NOISE_MM / (spread[1] + spread[2]).max(1e-12).sqrt();
    let lever_mm = model_mean.norm();
    if rotation_sigma_rad * lever_mm > max_origin_noise_mm {
        return translation_only(&model_mean, &world_mean, calibrated);
    }
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let rotation = Rotation3::from_matrix_unchecked(u * d * v_t);
    let rotation = UnitQuaternion::from_rotation_matrix(&rotation);
    Pose::from_parts((world_mean - rotation * model_mean).into(), rotation)
}

fn translation_only(
    model_mean: &Vector3<f64>,
    world_mean: &Vector3<f64>,
    calibrated: &Pose,
) -> Pose {
    Pose::from_parts(
        (world_mean - calibrated.rotation * model_mean).into(),
        calibrated.rotation,
    )
}

/// rms distance (mm) of the measured points from the fitted base's prediction: the noise of
/// one stop's tool position.
fn residual_rms_mm<'a>(
    pairs: impl Iterator<Item = &'a (Vector3<f64>, Vector3<f64>)> + Clone,
    world_from_base: &Pose,
) -> f64 {
    let n = pairs.clone().count();
    if n < 2 {
        return 0.0;
    }
    let sum: f64 = pairs
        .map(|(m, w)| (world_from_base * nalgebra::Point3::from(*m)).coords - w)
        .map(|r| r.norm_squared())
        .sum();
    (sum / n as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::RobotModel;
    use nalgebra::Translation3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    struct Cell {
        robot: RobotModel,
        world_from_base: Pose,
        flange_from_tool: Pose,
        rng: ChaCha8Rng,
    }

    impl Cell {
        fn new(seed: u64) -> Cell {
            Cell {
                robot: RobotModel::preset("ur3").unwrap(),
                world_from_base: Pose::from_parts(
                    Translation3::new(431.3, 554.9, -461.2),
                    UnitQuaternion::from_euler_angles(0.01, -0.02, 0.3),
                ),
                flange_from_tool: Pose::from_parts(
                    Translation3::new(-0.9, 0.3, 67.2),
                    UnitQuaternion::from_euler_angles(0.0, 0.0, -1.57),
                ),
                rng: ChaCha8Rng::seed_from_u64(seed),
            }
        }

        /// A random still stop: the flange pose from the joints and the tool rig's pose as the
        /// camera measures it, with the base truly at `world_from_base_now`. The noise is one
        /// rendered view's (0.46-0.54 mm and 0.06-0.08 deg in the tests of `run`), not the
        /// smaller one of a stop's frames averaged: 0.3 mm per axis and 0.05 deg.
        fn stop(&mut self, world_from_base_now: &Pose) -> (Pose, Pose) {
            let q: Vec<f64> = (0..6).map(|_| self.rng.gen_range(-1.5..1.5)).collect();
            let base_from_flange = self.robot.base_from_flange(&q);
            let truth = world_from_base_now * base_from_flange * self.flange_from_tool;
            let mm = Normal::new(0.0, 0.3).unwrap();
            let rad = Normal::new(0.0, 0.05f64.to_radians()).unwrap();
            let mut g = || mm.sample(&mut self.rng);
            let noise_t = Translation3::new(g(), g(), g());
            let mut h = || rad.sample(&mut self.rng);
            let noise_r = UnitQuaternion::from_scaled_axis(Vector3::new(h(), h(), h()));
            (base_from_flange, truth * Pose::from_parts(noise_t, noise_r))
        }
    }

    #[test]
    fn a_static_robot_over_a_thousand_still_stops_gives_no_event() {
        let mut cell = Cell::new(1);
        let mut watch = RobotWatch::new(
            RobotWatchOptions::default(),
            cell.world_from_base,
            cell.flange_from_tool,
        )
        .unwrap();
        let truth = cell.world_from_base;
        let mut worst: f64 = 0.0;
        for k in 0..1000 {
            let (f, t) = cell.stop(&truth);
            assert_eq!(watch.on_stop(&f, &t), None, "stop {k}: {:?}", watch.state());
            worst = worst.max(watch.state().distance_mm);
        }
        let s = watch.state();
        eprintln!(
            "static robot: largest estimated shift {worst:.3} mm, tool position noise {:.3} mm",
            s.noise_mm
        );
        assert!(worst < 1.0, "{worst} mm");
    }

    #[test]
    fn a_base_moved_by_2_mm_is_one_robot_moved_with_the_shift() {
        let mut cell = Cell::new(2);
        let mut watch = RobotWatch::new(
            RobotWatchOptions::default(),
            cell.world_from_base,
            cell.flange_from_tool,
        )
        .unwrap();
        let calibrated = cell.world_from_base;
        for _ in 0..20 {
            let (f, t) = cell.stop(&calibrated);
            assert_eq!(watch.on_stop(&f, &t), None);
        }
        let shift = Vector3::new(1.2, -1.6, 0.0); // 2 mm
        let moved = Pose::from_parts(
            (calibrated.translation.vector + shift).into(),
            calibrated.rotation,
        );
        let mut events = Vec::new();
        for _ in 0..40 {
            let (f, t) = cell.stop(&moved);
            events.extend(watch.on_stop(&f, &t));
        }
        assert_eq!(events.len(), 1, "{events:?}");
        let RobotEvent::Moved(s) = events[0] else {
            panic!("{events:?}");
        };
        let err = (Vector3::from(s.offset_mm) - shift).norm();
        eprintln!(
            "base moved by 2 mm: estimated {:?} mm, error {err:.3} mm",
            s.offset_mm
        );
        assert!(err < 0.5, "estimated {:?}, error {err} mm", s.offset_mm);
        // Put back: one `returned`.
        let mut back = Vec::new();
        for _ in 0..20 {
            let (f, t) = cell.stop(&calibrated);
            back.extend(watch.on_stop(&f, &t));
        }
        assert!(matches!(back[..], [RobotEvent::Returned(_)]), "{back:?}");
    }

    #[test]
    fn a_new_calibration_starts_the_watch_over() {
        let mut cell = Cell::new(3);
        let mut watch = RobotWatch::new(
            RobotWatchOptions::default(),
            cell.world_from_base,
            cell.flange_from_tool,
        )
        .unwrap();
        let moved = Pose::from_parts(Translation3::new(5.0, 0.0, 0.0), UnitQuaternion::identity())
            * cell.world_from_base;
        let mut events = 0;
        for _ in 0..10 {
            let (f, t) = cell.stop(&moved);
            events += watch.on_stop(&f, &t).is_some() as usize;
        }
        assert_eq!(events, 1);
        watch.set_calibration(moved, cell.flange_from_tool);
        for _ in 0..10 {
            let (f, t) = cell.stop(&moved);
            assert_eq!(watch.on_stop(&f, &t), None);
        }
        assert!(!watch.state().moved);
    }

    #[test]
    fn the_fit_recovers_a_turned_and_shifted_base_exactly_and_one_stop_gives_its_translation() {
        let calibrated = Pose::identity();
        let now = Pose::from_parts(
            Translation3::new(3.0, -2.0, 1.0),
            UnitQuaternion::from_euler_angles(0.01, 0.0, 0.02),
        );
        let model = [
            Vector3::new(300.0, 0.0, 100.0),
            Vector3::new(0.0, 250.0, 50.0),
            Vector3::new(-200.0, -100.0, 300.0),
            Vector3::new(100.0, 100.0, 0.0),
        ];
        let pairs: Vec<(Vector3<f64>, Vector3<f64>)> = model
            .iter()
            .map(|m| (*m, (now * nalgebra::Point3::from(*m)).coords))
            .collect();
        let fit = fit_base(pairs.iter(), &calibrated, 0.375);
        assert!((fit.translation.vector - now.translation.vector).norm() < 1e-9);
        assert!((fit.rotation * now.rotation.inverse()).angle() < 1e-12);
        // One stop: the rotation cannot be told, the translation is solved with the calibrated one.
        let fit = fit_base(pairs[..1].iter(), &now, 0.375);
        assert!((fit.translation.vector - now.translation.vector).norm() < 1e-9);
        // Stops within 30 mm of each other, 400 mm from the base: their rotation would move the
        // base origin by several tenths of a mm per 0.5 mm of noise; the translation alone is
        // solved, with the calibrated rotation.
        let shifted =
            Pose::from_parts(Translation3::new(0.0, 2.0, 0.0), UnitQuaternion::identity());
        let clustered: Vec<(Vector3<f64>, Vector3<f64>)> = [
            Vector3::new(400.0, 0.0, 100.0),
            Vector3::new(420.0, 15.0, 100.0),
            Vector3::new(405.0, 30.0, 110.0),
        ]
        .iter()
        .map(|m| {
            (
                *m,
                (shifted * nalgebra::Point3::from(*m)).coords + Vector3::new(0.2, 0.0, -0.2),
            )
        })
        .collect();
        let fit = fit_base(clustered.iter(), &calibrated, 0.25);
        assert_eq!(fit.rotation, calibrated.rotation);
        assert!((fit.translation.vector - Vector3::new(0.2, 2.0, -0.2)).norm() < 1e-9);
    }

    #[test]
    fn bad_options_name_the_field() {
        let p = Pose::identity();
        for (options, field) in [
            (
                RobotWatchOptions {
                    threshold_mm: -1.0,
                    ..Default::default()
                },
                "threshold_mm",
            ),
            (
                RobotWatchOptions {
                    threshold_deg: f64::NAN,
                    ..Default::default()
                },
                "threshold_deg",
            ),
            (
                RobotWatchOptions {
                    recent_stops: 0,
                    ..Default::default()
                },
                "recent_stops",
            ),
            (
                RobotWatchOptions {
                    persist_stops: 0,
                    ..Default::default()
                },
                "persist_stops",
            ),
            (
                RobotWatchOptions {
                    hysteresis: 1.0,
                    ..Default::default()
                },
                "hysteresis",
            ),
        ] {
            assert_eq!(RobotWatch::new(options, p, p).unwrap_err().field, field);
        }
    }
}
