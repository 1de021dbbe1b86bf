//! The frame pipeline of one camera: from an image to rig poses and identified corners. Built
//! once per camera (the detector for the rigs' dictionaries with the camera model for the
//! edge fit, the pose estimator, the table of which rig owns which marker), then
//! [`FramePipeline::process`] is called per image. Calibrate, measure, `detect`, the benches and
//! the monitor all go through it, so they see the same corners, poses and checks.
//!
//! Per image it owns: the image-size check ([`check_image_size`], the one check shared by every
//! consumer: an image of another size than the camera model's is another camera or mode, and
//! its pixels would be read with the wrong intrinsics), detection and corner refinement
//! (`detect`, `corners`), every rig's pose (`pose`), and the identity of each corner a pose
//! used: rig, marker id, corner index, its rig-frame point and its pixel ([`Correspondence`]),
//! so nothing downstream recovers identity by comparing coordinates. Each detected marker says
//! whether its corners were refined and whether its rig's pose used it ([`ObservedMarker`]).
//!
//! The steady state allocates nothing on the Rust heap: the observation is kept in the
//! pipeline and refilled (fixed-capacity `heapless` lists), and the detection list is reused
//! (a counting-allocator test below holds the line; OpenCV's own buffers are outside it).
//!
//! Must not touch: files, clocks, and what the observations are used for.

use nalgebra::Vector3;

use super::camera::CameraModel;
use super::corners::refine_corners;
use super::detect::{CornerRefinement, DetectedMarker, Detections, Detector, MAX_MARKERS};
use super::dictionary::{DictionaryKind, MarkerPatterns};
use super::image::GreyImage;
use super::pose::{PoseEstimator, PoseOptions, RigPose, RigPoses};
use super::rig::{validate_rig_set, Rig};
use super::tracking::marker_is_at;
use super::VisionError;

/// Capacity of the per-frame correspondence list: four corners of every marker of a frame.
pub const MAX_CORRESPONDENCES: usize = 4 * MAX_MARKERS;

/// One corner a rig's pose used: which corner of which marker of which rig, where it is on the
/// rig and where it was seen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// Index of the rig in the pipeline's rig list.
    pub rig: usize,
    pub marker_id: u32,
    /// 0..4: top-left, top-right, bottom-right, bottom-left of the printed marker.
    pub corner: u8,
    /// The corner in the rig frame (mm).
    pub rig_point_mm: Vector3<f64>,
    /// Where it was seen (px, pixel-centre convention).
    pub pixel: [f64; 2],
}

/// One detected marker of a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservedMarker {
    pub dictionary: DictionaryKind,
    pub id: u32,
    /// Corners (px), OpenCV order TL, TR, BR, BL.
    pub corners_px: [[f64; 2]; 4],
    /// Whether the edge-line refinement succeeded (otherwise the corners are OpenCV's).
    pub refined: bool,
    /// Index of the rig the marker belongs to, `None` for a marker of no rig.
    pub rig: Option<usize>,
    /// Whether its rig's pose used it: false for a marker of no rig, of a rig without a pose,
    /// one the pose rejected as an outlier (a marker seen nearly edge-on can come out pixels
    /// off), and a second detection of an id already seen in the frame.
    pub used: bool,
}

/// What one frame shows.
#[derive(Debug, Clone, Default)]
pub struct FrameObservation {
    /// Every detected marker, in detection order.
    pub markers: heapless::Vec<ObservedMarker, MAX_MARKERS>,
    /// Markers detected beyond [`MAX_MARKERS`] and dropped.
    pub dropped: usize,
    /// The pose of every rig with a visible marker, in rig order.
    pub poses: RigPoses,
    /// The corners each pose used: rig by rig (in rig order), markers in detection order,
    /// corners 0..4.
    pub correspondences: heapless::Vec<Correspondence, MAX_CORRESPONDENCES>,
}

impl FrameObservation {
    /// The pose of rig `rig` (index in the pipeline's list), if it was found.
    pub fn pose_of(&self, rig: usize) -> Option<&RigPose> {
        self.poses.iter().find(|p| p.rig_index == rig)
    }

    /// The corners the pose of rig `rig` used.
    pub fn correspondences_of(&self, rig: usize) -> impl Iterator<Item = &Correspondence> {
        self.correspondences.iter().filter(move |c| c.rig == rig)
    }
}

/// The image must have the camera model's size: one check for every consumer.
pub fn check_image_size(camera: &CameraModel, image: &GreyImage) -> Result<(), VisionError> {
    if image.width() == camera.width_px && image.height() == camera.height_px {
        return Ok(());
    }
    Err(VisionError::ImageSize {
        width: image.width(),
        height: image.height(),
        camera_width: camera.width_px,
        camera_height: camera.height_px,
    })
}

/// Which rig owns a (dictionary, id).
#[derive(Debug, Clone, Copy)]
struct Owner {
    dictionary: i32,
    id: u32,
    rig: usize,
}

/// The per-frame work of one camera, built once.
pub struct FramePipeline {
    camera: CameraModel,
    rigs: Vec<Rig>,
    /// Sorted by (dictionary, id).
    owners: Vec<Owner>,
    detector: Detector,
    estimator: PoseEstimator,
    detections: Detections,
    observation: FrameObservation,
    /// The bit pattern of every rig marker, to confirm a tracked marker.
    patterns: MarkerPatterns,
    /// The markers of the last full-frame detection (refined ones), at their latest corners.
    tracked: heapless::Vec<DetectedMarker, MAX_MARKERS>,
    /// Tracked frames since the last full-frame detection.
    since_full: u32,
    tracking: TrackingOptions,
    last_path: FramePath,
}

impl FramePipeline {
    /// A pipeline for this camera and these rigs (validated: at least one, each valid, no
    /// marker shared by two rigs), with the default pose options.
    pub fn new(camera: CameraModel, rigs: &[Rig]) -> Result<Self, VisionError> {
        Self::with_options(camera, rigs, PoseOptions::default())
    }

    pub fn with_options(
        camera: CameraModel,
        rigs: &[Rig],
        options: PoseOptions,
    ) -> Result<Self, VisionError> {
        camera.validate()?;
        if rigs.is_empty() {
            return Err(VisionError::Usage(
                "the frame pipeline needs at least one rig".into(),
            ));
        }
        for rig in rigs {
            rig.validate()?;
        }
        validate_rig_set(rigs)?;
        let mut owners: Vec<Owner> = rigs
            .iter()
            .enumerate()
            .flat_map(|(r, rig)| {
                rig.markers.iter().map(move |m| Owner {
                    dictionary: rig.dictionary.opencv_id,
                    id: m.id,
                    rig: r,
                })
            })
            .collect();
        owners.sort_by_key(|o| (o.dictionary, o.id));
        let mut detector = Detector::for_rigs(rigs)?;
        detector.set_camera(Some(camera));
        Ok(FramePipeline {
            camera,
            rigs: rigs.to_vec(),
            owners,
            detector,
            estimator: PoseEstimator::new(&camera, options)?,
            detections: Detections::default(),
            observation: FrameObservation::default(),
            patterns: MarkerPatterns::for_markers(super::rig::marker_keys(rigs))?,
            tracked: heapless::Vec::new(),
            since_full: 0,
            tracking: TrackingOptions::default(),
            last_path: FramePath::Full,
        })
    }

    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    pub fn rigs(&self) -> &[Rig] {
        &self.rigs
    }

    /// The last frame's observation (empty before the first).
    pub fn observation(&self) -> &FrameObservation {
        &self.observation
    }

    /// The last frame's raw detections (before rig assignment), e.g. to test the pose
    /// estimator on altered corners.
    pub fn detections(&self) -> &Detections {
        &self.detections
    }

    pub fn estimator(&self) -> &PoseEstimator {
        &self.estimator
    }

    /// The detector, e.g. for OpenCV's bare detection in the benchmarks.
    pub fn detector_mut(&mut self) -> &mut Detector {
        &mut self.detector
    }

    /// Chooses the corner refinement (default: the edge-line fit).
    pub fn set_refinement(&mut self, refinement: CornerRefinement) {
        self.detector.set_refinement(refinement);
    }

    /// Processes one image with a full-frame detection: the size check first (so a wrong image
    /// is never reported as "rig not detected"), then detection, rig poses and correspondences.
    /// The result stays in the pipeline until the next call.
    pub fn process(&mut self, image: &GreyImage) -> Result<&FrameObservation, VisionError> {
        check_image_size(&self.camera, image)?;
        self.detect_full_frame(image)?;
        self.observe();
        Ok(&self.observation)
    }

    /// Processes one image of a static scene, the appliance's steady state: each marker of the
    /// last full-frame detection is looked for where it was (its corners refined from their
    /// last place by the same edge-line fit as the full path, then confirmed by its bit
    /// pattern, `tracking`), and the frame falls back to a full-frame detection when any of
    /// them is not confirmed, when nothing is tracked yet, and every
    /// [`TrackingOptions::full_detection_every`] frames (which is how a marker that comes
    /// back into view, or a new one, is found). A marker the full detection could not refine
    /// is not tracked: the next full detection looks for it again. [`FramePipeline::last_path`]
    /// says which path the frame took.
    pub fn process_tracked(&mut self, image: &GreyImage) -> Result<&FrameObservation, VisionError> {
        check_image_size(&self.camera, image)?;
        let due = self.since_full + 1 >= self.tracking.full_detection_every;
        if self.tracked.is_empty() || due || !self.track(image) {
            self.detect_full_frame(image)?;
            self.tracked.clear();
            for m in self.detections.markers.iter().filter(|m| m.refined) {
                // Same capacity as the detections.
                let _ = self.tracked.push(*m);
            }
            self.since_full = 0;
            self.last_path = FramePath::Full;
        } else {
            self.since_full += 1;
            self.last_path = FramePath::Tracked;
        }
        self.observe();
        Ok(&self.observation)
    }

    /// Which path the last frame took.
    pub fn last_path(&self) -> FramePath {
        self.last_path
    }

    /// The tracking options (how often a full-frame detection runs regardless).
    pub fn set_tracking(&mut self, tracking: TrackingOptions) {
        self.tracking = tracking;
    }

    fn detect_full_frame(&mut self, image: &GreyImage) -> Result<(), VisionError> {
        self.detector.detect_into(image, &mut self.detections)
    }

    /// Every tracked marker refined from where it was and confirmed, into the detections;
    /// false (detections unspecified) as soon as one is not.
    fn track(&mut self, image: &GreyImage) -> bool {
        self.detections.markers.clear();
        self.detections.dropped = 0;
        for m in self.tracked.iter_mut() {
            let Some(pattern) = self.patterns.get(m.dictionary, m.id) else {
                return false;
            };
            let cells = m.dictionary.cells();
            let Some(corners) = refine_corners(image, &m.corners_px, cells, Some(&self.camera))
            else {
                return false;
            };
            if !marker_is_at(image, &corners, pattern) {
                return false;
            }
            // The scene may creep: the next frame starts from where the marker is now.
            m.corners_px = corners;
            let _ = self.detections.markers.push(*m);
        }
        true
    }

    /// Rig poses, the markers' rig assignment and the correspondences, from the detections.
    fn observe(&mut self) {
        let obs = &mut self.observation;
        obs.poses = self.estimator.estimate(&self.rigs, &self.detections);
        obs.markers.clear();
        obs.correspondences.clear();
        obs.dropped = self.detections.dropped;
        let markers = &self.detections.markers;
        for (n, d) in markers.iter().enumerate() {
            let owner = self
                .owners
                .binary_search_by_key(&(d.dictionary.opencv_id, d.id), |o| (o.dictionary, o.id))
                .ok()
                .map(|i| self.owners[i]);
            // The pose took the first detection of an id; a second copy is not what it used.
            let first = !markers[..n]
                .iter()
                .any(|e| e.dictionary == d.dictionary && e.id == d.id);
            let used = first
                && owner.is_some_and(|o| {
                    obs.poses
                        .iter()
                        .any(|p| p.rig_index == o.rig && p.markers_used.contains(&d.id))
                });
            // Both lists have MAX_MARKERS places, as the detections do.
            let _ = obs.markers.push(ObservedMarker {
                dictionary: d.dictionary,
                id: d.id,
                corners_px: d.corners_px,
                refined: d.refined,
                rig: owner.map(|o| o.rig),
                used,
            });
        }
        for pose in &obs.poses {
            let rig = &self.rigs[pose.rig_index];
            for m in obs
                .markers
                .iter()
                .filter(|m| m.used && m.rig == Some(pose.rig_index))
            {
                let Some(marker) = rig.marker(m.id) else {
                    continue;
                };
                for (k, (point, pixel)) in marker.corners_mm.iter().zip(&m.corners_px).enumerate() {
                    let _ = obs.correspondences.push(Correspondence {
                        rig: pose.rig_index,
                        marker_id: m.id,
                        corner: k as u8,
                        rig_point_mm: *point,
                        pixel: *pixel,
                    });
                }
            }
        }
    }
}

/// Which path a frame took through [`FramePipeline::process_tracked`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FramePath {
    /// OpenCV's detection over the whole frame.
    Full,
    /// Every known marker found where it was.
    Tracked,
}

/// How the steady state tracks markers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrackingOptions {
    /// A full-frame detection at least every this many frames (default
    /// [`DEFAULT_FULL_DETECTION_EVERY`]); 1 = every frame.
    pub full_detection_every: u32,
}

/// Default of [`TrackingOptions::full_detection_every`]: at 10 fps a marker that comes back
/// into view is found within a second, and the full detection's cost is spread over ten
/// frames.
pub const DEFAULT_FULL_DETECTION_EVERY: u32 = 10;

impl Default for TrackingOptions {
    fn default() -> Self {
        TrackingOptions {
            full_detection_every: DEFAULT_FULL_DETECTION_EVERY,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::alloc_count::{allocations_during, CountingAllocator};
    use crate::geometry::{exp_so3, pose_from_parts};
    use crate::vision::dictionary::MarkerPatterns;
    use crate::vision::{render, Distortion, RenderOptions, RigInScene};

    #[global_allocator]
    static GLOBAL: CountingAllocator = CountingAllocator;

    fn allocations_of(f: impl FnOnce()) -> usize {
        allocations_during(f).1
    }

    /// A world grid, a cube and a 3D gridboard in one 1280x720 frame.
    fn scene() -> (CameraModel, Vec<Rig>, Vec<crate::geometry::Pose>, GreyImage) {
        frame(1)
    }

    /// The scene rendered with noise seed `seed`: the same static cell, another frame.
    fn frame(seed: u64) -> (CameraModel, Vec<Rig>, Vec<crate::geometry::Pose>, GreyImage) {
        let d = DictionaryKind::from_name("DICT_6X6_250").unwrap();
        let camera = CameraModel::new(
            1280,
            720,
            1100.0,
            1100.0,
            641.3,
            358.2,
            Distortion::from_slice(&[-0.12, 0.05, 0.0004, -0.0003, 0.0]).unwrap(),
        )
        .unwrap();
        let rigs = vec![
            Rig::planar_grid("world", d, 2, 2, 70.0, 20.0, 0).unwrap(),
            Rig::cube("cube", d, 110.0, 70.0, 10).unwrap(),
            Rig::gridboard_3d("board", d, 20).unwrap(),
        ];
        let facing = exp_so3(&Vector3::new(std::f64::consts::PI, 0.0, 0.0));
        let diag =
            exp_so3(&(Vector3::new(1.0, -1.0, 0.0).normalize() * (1.0f64 / 3f64.sqrt()).acos()));
        let poses = vec![
            pose_from_parts(
                &(facing * exp_so3(&Vector3::new(0.2, -0.1, 0.1))),
                &Vector3::new(-300.0, 100.0, 1200.0),
            ),
            pose_from_parts(&(facing * diag), &Vector3::new(50.0, -20.0, 900.0)),
            pose_from_parts(
                &(facing * exp_so3(&Vector3::new(-0.1, 0.2, -0.2))),
                &Vector3::new(330.0, 80.0, 1100.0),
            ),
        ];
        let options = RenderOptions {
            seed,
            ..RenderOptions::default()
        };
        let image = render_at(&camera, &rigs, &poses, &options);
        (camera, rigs, poses, image)
    }

    /// The rigs rendered at `poses` (camera_from_rig).
    fn render_at(
        camera: &CameraModel,
        rigs: &[Rig],
        poses: &[crate::geometry::Pose],
        options: &RenderOptions,
    ) -> GreyImage {
        let patterns = MarkerPatterns::for_markers(crate::vision::rig::marker_keys(rigs)).unwrap();
        let items: Vec<RigInScene> = rigs
            .iter()
            .zip(poses)
            .map(|(r, p)| RigInScene {
                rig: r,
                camera_from_rig: *p,
            })
            .collect();
        render(camera, &items, &patterns, options).unwrap()
    }

    #[test]
    fn every_corner_keeps_its_identity_and_lies_where_the_pose_projects_it() {
        let (camera, rigs, _, image) = scene();
        let mut pipeline = FramePipeline::new(camera, &rigs).unwrap();
        let obs = pipeline.process(&image).unwrap();
        assert_eq!(obs.poses.len(), 3);
        assert!(obs.markers.iter().all(|m| m.refined && m.used));
        let used: usize = obs.poses.iter().map(|p| p.markers_used.len()).sum();
        assert_eq!(obs.correspondences.len(), 4 * used);
        for c in &obs.correspondences {
            let rig = &rigs[c.rig];
            assert_eq!(
                rig.marker(c.marker_id).unwrap().corners_mm[c.corner as usize],
                c.rig_point_mm
            );
            let pose = obs.pose_of(c.rig).unwrap();
            let q = camera
                .project(&(pose.camera_from_rig * nalgebra::Point3::from(c.rig_point_mm)).coords)
                .unwrap();
            let e = ((q.x - c.pixel[0]).powi(2) + (q.y - c.pixel[1]).powi(2)).sqrt();
            assert!(
                e < 0.5,
                "rig {} marker {} corner {}: {e} px",
                c.rig,
                c.marker_id,
                c.corner
            );
        }
    }

    #[test]
    fn the_size_is_checked_before_anything_is_detected() {
        let (camera, rigs, _, _) = scene();
        let mut pipeline = FramePipeline::new(camera, &rigs).unwrap();
        let e = pipeline
            .process(&GreyImage::filled(1, 1, 128))
            .unwrap_err()
            .to_string();
        assert!(e.contains("1x1 px") && e.contains("1280x720 px"), "{e}");
    }

    #[test]
    fn the_steady_state_allocates_nothing() {
        // The counter sees an allocation of this thread.
        let one = allocations_of(|| drop(std::hint::black_box(Vec::<u8>::with_capacity(8))));
        assert_eq!(one, 1);
        let (camera, rigs, _, image) = scene();
        let mut pipeline = FramePipeline::new(camera, &rigs).unwrap();
        // The first frame may size OpenCV's buffers and ours.
        pipeline.process(&image).unwrap();
        let n = allocations_of(|| {
            for _ in 0..3 {
                let obs = pipeline.process(&image).unwrap();
                assert_eq!(obs.poses.len(), 3);
            }
        });
        assert_eq!(n, 0, "{n} heap allocations in 3 steady-state frames");
    }

    /// rms distance (px) of the observed corners from the true ones.
    fn corner_error_px(
        camera: &CameraModel,
        rigs: &[Rig],
        poses: &[crate::geometry::Pose],
        obs: &FrameObservation,
    ) -> f64 {
        let (mut sum, mut n) = (0.0, 0);
        for m in &obs.markers {
            let r = m.rig.unwrap();
            let truth = crate::vision::true_corners_px(camera, &rigs[r], &poses[r]);
            let (_, Some(t)) = truth.iter().find(|(id, _)| *id == m.id).unwrap() else {
                panic!("marker {} behind the camera", m.id);
            };
            for (c, t) in m.corners_px.iter().zip(t) {
                sum += (c[0] - t[0]).powi(2) + (c[1] - t[1]).powi(2);
                n += 1;
            }
        }
        (sum / n as f64).sqrt()
    }

    #[test]
    fn the_tracked_path_finds_every_marker_as_accurately_as_the_full_path() {
        let (camera, rigs, poses, first) = frame(1);
        let mut tracked = FramePipeline::new(camera, &rigs).unwrap();
        let mut full = FramePipeline::new(camera, &rigs).unwrap();
        tracked.process_tracked(&first).unwrap();
        assert_eq!(tracked.last_path(), FramePath::Full);
        for seed in 2..6 {
            let (_, _, _, image) = frame(seed);
            let t = tracked.process_tracked(&image).unwrap().clone();
            assert_eq!(tracked.last_path(), FramePath::Tracked, "seed {seed}");
            let f = full.process(&image).unwrap();
            assert_eq!(t.markers.len(), f.markers.len());
            assert_eq!(t.poses.len(), 3);
            assert_eq!(t.correspondences.len(), f.correspondences.len());
            let (et, ef) = (
                corner_error_px(&camera, &rigs, &poses, &t),
                corner_error_px(&camera, &rigs, &poses, f),
            );
            eprintln!("seed {seed}: corner rms tracked {et:.4} px, full {ef:.4} px");
            // Same fit from a start a few hundredths of a pixel away: the same accuracy.
            assert!(
                et <= ef * 1.05 + 0.002,
                "seed {seed}: tracked {et:.4} px against full {ef:.4} px"
            );
            for (pt, pf) in t.poses.iter().zip(&f.poses) {
                let d = (pt.camera_from_rig.translation.vector
                    - pf.camera_from_rig.translation.vector)
                    .norm();
                assert!(d < 0.05, "rig {}: {d} mm between the paths", pt.rig_index);
            }
        }
    }

    #[test]
    fn a_marker_that_is_not_where_it_was_sends_the_frame_to_a_full_detection() {
        let (camera, rigs, _, image) = frame(1);
        let mut pipeline = FramePipeline::new(camera, &rigs).unwrap();
        let before = pipeline.process_tracked(&image).unwrap().markers.len();
        // Cover one marker of the cube (an arm in front of it) with flat grey.
        let m = pipeline
            .observation()
            .markers
            .iter()
            .find(|m| m.rig == Some(1))
            .copied()
            .unwrap();
        let mut covered = image.clone();
        let (xs, ys): (Vec<f64>, Vec<f64>) = m.corners_px.iter().map(|c| (c[0], c[1])).unzip();
        let (x0, x1) = (
            xs.iter().cloned().fold(f64::MAX, f64::min),
            xs.iter().cloned().fold(f64::MIN, f64::max),
        );
        let (y0, y1) = (
            ys.iter().cloned().fold(f64::MAX, f64::min),
            ys.iter().cloned().fold(f64::MIN, f64::max),
        );
        let w = covered.width();
        for y in (y0 as u32).saturating_sub(3)..(y1 as u32 + 4) {
            for x in (x0 as u32).saturating_sub(3)..(x1 as u32 + 4) {
                covered.data_mut()[(y * w + x) as usize] = 128;
            }
        }
        let obs = pipeline.process_tracked(&covered).unwrap().clone();
        assert_eq!(pipeline.last_path(), FramePath::Full);
        assert_eq!(obs.markers.len(), before - 1);
        assert!(obs.markers.iter().all(|o| o.id != m.id));
        // The covered marker is no longer tracked: the next covered frame is tracked...
        pipeline.process_tracked(&covered).unwrap();
        assert_eq!(pipeline.last_path(), FramePath::Tracked);
        // ...and once uncovered, the periodic full detection finds it again.
        let mut found_again = None;
        for k in 0..DEFAULT_FULL_DETECTION_EVERY {
            let obs = pipeline.process_tracked(&image).unwrap();
            if obs.markers.len() == before {
                found_again = Some(k);
                break;
            }
        }
        assert_eq!(pipeline.last_path(), FramePath::Full, "{found_again:?}");
    }

    #[test]
    fn a_full_detection_runs_every_n_frames_whatever_tracking_finds() {
        let (camera, rigs, _, image) = frame(1);
        let mut pipeline = FramePipeline::new(camera, &rigs).unwrap();
        pipeline.set_tracking(TrackingOptions {
            full_detection_every: 4,
        });
        let paths: Vec<FramePath> = (0..9)
            .map(|_| {
                pipeline.process_tracked(&image).unwrap();
                pipeline.last_path()
            })
            .collect();
        use FramePath::{Full as F, Tracked as T};
        assert_eq!(paths, [F, T, T, T, F, T, T, T, F]);
        pipeline.set_tracking(TrackingOptions {
            full_detection_every: 1,
        });
        pipeline.process_tracked(&image).unwrap();
        assert_eq!(pipeline.last_path(), FramePath::Full);
    }

    #[test]
    fn a_moved_marker_is_found_by_the_full_detection_it_falls_back_to() {
        // The cube pushed by 25 px in the image: far beyond the refinement's reach.
        let (camera, rigs, mut poses, image) = frame(1);
        let mut pipeline = FramePipeline::new(camera, &rigs).unwrap();
        pipeline.process_tracked(&image).unwrap();
        poses[1].translation.vector.x += 20.0;
        let moved = render_at(&camera, &rigs, &poses, &RenderOptions::default());
        let obs = pipeline.process_tracked(&moved).unwrap().clone();
        assert_eq!(pipeline.last_path(), FramePath::Full);
        let x = obs.pose_of(1).unwrap().camera_from_rig.translation.vector.x;
        assert!((x - poses[1].translation.vector.x).abs() < 0.5, "{x}");
    }

    #[test]
    fn the_tracked_steady_state_allocates_nothing() {
        let (camera, rigs, _, image) = scene();
        let mut pipeline = FramePipeline::new(camera, &rigs).unwrap();
        pipeline.process_tracked(&image).unwrap();
        let n = allocations_of(|| {
            for _ in 0..3 {
                pipeline.process_tracked(&image).unwrap();
                assert_eq!(pipeline.last_path(), FramePath::Tracked);
            }
        });
        assert_eq!(n, 0, "{n} heap allocations in 3 tracked frames");
    }
}
