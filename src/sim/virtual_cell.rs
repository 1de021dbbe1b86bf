//! The built-in virtual cell: a robot, a world rig on the table (frame b), the paper's 3D
//! gridboard on the flange (frame e), one or more cameras about 1.2 m away, and a path of
//! joint sets whose poses all show both rigs whole. It renders complete sessions with known
//! truth for `cellwatch simulate`, the tests and the demo.
//!
//! Placement works for any robot: the base is put where the nominal joint set brings the tool
//! rig 330 mm from the world rig, facing the same way (up), so an explicit modified-DH table
//! gets a cell as usable as a preset's.

use crate::store::image_file::save_grey_png;
use std::path::Path;

use nalgebra::{Matrix3, Point3, Vector3};
use rand::Rng;
use serde_json::{json, Value};

use crate::geometry::{exp_so3, pose_from_parts, rotation_matrix, Pose};
use crate::robot::RobotModel;
use crate::store::session::{self, NewFrame, SessionError, SessionHeader};
use crate::vision::render::faces_camera;
use crate::vision::{
    render, true_corners_px, CameraModel, DictionaryKind, Distortion, MarkerPatterns,
    RenderOptions, Rig, RigInScene,
};

pub const WORLD_RIG: &str = "world";
pub const TOOL_RIG: &str = "tool";

/// One camera of the cell.
#[derive(Debug, Clone)]
pub struct VirtualCamera {
    pub name: String,
    pub model: CameraModel,
    /// c_from_b: where the camera sees the world rig from.
    pub camera_from_world: Pose,
}

#[derive(Debug, Clone)]
pub struct VirtualCell {
    pub robot: RobotModel,
    /// b_from_0: the robot base in the world rig's frame.
    pub world_from_base: Pose,
    /// 6_from_e
    pub flange_from_tool: Pose,
    pub cameras: Vec<VirtualCamera>,
    pub world_rig: Rig,
    pub tool_rig: Rig,
    /// The joint set the path varies around.
    pub nominal_q_rad: Vec<f64>,
}

/// Where a path's acceptance test draws the line.
const IMAGE_MARGIN_PX: f64 = 12.0;
const MAX_VIEW_ANGLE_DEG: f64 = 65.0;
const MIN_MARKER_SIDE_PX: f64 = 20.0;

/// The default camera: 1280x720, a 72 deg horizontal field of view, mild distortion.
pub fn default_camera_model(width_px: u32, height_px: u32) -> CameraModel {
    let scale = width_px as f64 / 1280.0;
    let distortion =
        Distortion::from_slice(&[0.05, -0.08, 0.0005, -0.0003, 0.02]).expect("five coefficients");
    CameraModel::new(
        width_px,
        height_px,
        900.0 * scale,
        900.0 * scale,
        (width_px as f64 - 1.0) / 2.0 + 3.0,
        (height_px as f64 - 1.0) / 2.0 - 2.0,
        distortion,
    )
    .expect("valid default camera")
}

/// c_from_b of a camera at `position_mm` (in b) looking at `target_mm`, image "down" along -z of b.
pub fn camera_looking_at(position_mm: Vector3<f64>, target_mm: Vector3<f64>) -> Pose {
    let z = (target_mm - position_mm).normalize();
    let x = z.cross(&Vector3::z()).normalize();
    let y = z.cross(&x);
    let world_from_camera = Matrix3::from_columns(&[x, y, z]);
    let rotation = world_from_camera.transpose();
    pose_from_parts(&rotation, &(-rotation * position_mm))
}

/// A healthy (far from singular) joint set for a robot: the published one for the `ur3` table,
/// elbow up and wrist bent for UR's standard-DH presets, a generic bent arm otherwise.
fn nominal_joints(robot: &RobotModel) -> Vec<f64> {
    if robot.name == "ur3" {
        return crate::sim::synthetic::PUBLISHED_UR3_NOMINAL_Q_RAD.to_vec();
    }
    let generic = [0.3, -1.9, 1.9, -1.2, -1.57, 0.4];
    (0..robot.dof())
        .map(|i| generic[i % generic.len()])
        .collect()
}

impl VirtualCell {
    /// The default cell for a robot, with `camera_count` cameras (1 or more).
    pub fn new(robot: RobotModel, camera_count: usize, width_px: u32, height_px: u32) -> Self {
        let dictionary = DictionaryKind::from_name("DICT_6X6_250").expect("predefined dictionary");
        let world_rig =
            Rig::planar_grid(WORLD_RIG, dictionary, 3, 3, 70.0, 20.0, 0).expect("valid grid");
        let tool_rig = Rig::gridboard_3d(TOOL_RIG, dictionary, 10).expect("valid gridboard");
        let flange_from_tool = pose_from_parts(
            &exp_so3(&Vector3::new(0.01, -0.015, 0.3)),
            &Vector3::new(1.0, -0.5, 66.0),
        );
        let nominal_q_rad = nominal_joints(&robot);
        // b_from_e at the nominal joints: 330 mm from the world rig, facing up, turned a little.
        let world_from_tool_nominal = pose_from_parts(
            &exp_so3(&Vector3::new(0.05, -0.04, 0.4)),
            &Vector3::new(290.0, 150.0, 60.0),
        );
        let robot_from_tool_nominal = robot.base_from_flange(&nominal_q_rad) * flange_from_tool;
        let world_from_base = world_from_tool_nominal * robot_from_tool_nominal.inverse();
        let target = Vector3::new(145.0, 75.0, 30.0);
        let positions = [
            Vector3::new(600.0, -500.0, 1000.0),
            Vector3::new(-650.0, 300.0, 950.0),
            Vector3::new(900.0, 500.0, 950.0),
        ];
        let cameras = (0..camera_count.max(1))
            .map(|i| {
                let p = positions[i % positions.len()]
                    + Vector3::new(0.0, 0.0, 40.0 * (i / positions.len()) as f64);
                VirtualCamera {
                    name: if camera_count <= 1 {
                        "camera".into()
                    } else {
                        format!("cam{}", i + 1)
                    },
                    model: default_camera_model(width_px, height_px),
                    camera_from_world: camera_looking_at(p, target),
                }
            })
            .collect();
        VirtualCell {
            robot,
            world_from_base,
            flange_from_tool,
            cameras,
            world_rig,
            tool_rig,
            nominal_q_rad,
        }
    }

    /// b_from_e at joint angles `q_rad`.
    pub fn world_from_tool(&self, q_rad: &[f64]) -> Pose {
        self.world_from_base * self.robot.base_from_flange(q_rad) * self.flange_from_tool
    }

    /// Whether camera `camera` sees every marker of `rig` at `camera_from_rig` whole, facing it,
    /// large enough; returns the projected bounding box (min u, min v, max u, max v) if so.
    fn rig_visible(
        &self,
        camera: &VirtualCamera,
        rig: &Rig,
        camera_from_rig: &Pose,
    ) -> Option<[f64; 4]> {
        let model = &camera.model;
        let mut bbox = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
        for (k, (_, corners)) in true_corners_px(model, rig, camera_from_rig)
            .into_iter()
            .enumerate()
        {
            let corners = corners?;
            if !faces_camera(rig, k, camera_from_rig) {
                return None;
            }
            let m = &rig.markers[k];
            let centre = camera_from_rig * Point3::from(m.centre_mm());
            let normal = camera_from_rig.rotation * m.front_normal();
            let cos_view = (-centre.coords.normalize()).dot(&normal);
            if cos_view < MAX_VIEW_ANGLE_DEG.to_radians().cos() {
                return None;
            }
            for i in 0..4 {
                let [u, v] = corners[i];
                if u < IMAGE_MARGIN_PX
                    || v < IMAGE_MARGIN_PX
                    || u > model.width_px as f64 - 1.0 - IMAGE_MARGIN_PX
                    || v > model.height_px as f64 - 1.0 - IMAGE_MARGIN_PX
                {
                    return None;
                }
                let [u2, v2] = corners[(i + 1) % 4];
                if ((u2 - u).powi(2) + (v2 - v).powi(2)).sqrt() < MIN_MARKER_SIDE_PX {
                    return None;
                }
                bbox = [
                    bbox[0].min(u),
                    bbox[1].min(v),
                    bbox[2].max(u),
                    bbox[3].max(v),
                ];
            }
        }
        Some(bbox)
    }

    /// Whether every camera sees both rigs whole and apart at these joints.
    pub fn sees_both(&self, q_rad: &[f64]) -> bool {
        let world_from_tool = self.world_from_tool(q_rad);
        self.cameras.iter().all(|cam| {
            let (Some(w), Some(t)) = (
                self.rig_visible(cam, &self.world_rig, &cam.camera_from_world),
                self.rig_visible(
                    cam,
                    &self.tool_rig,
                    &(cam.camera_from_world * world_from_tool),
                ),
            ) else {
                return false;
            };
            // Apart, with a margin, so neither rig hides part of the other.
            let gap = 8.0;
            w[2] + gap < t[0] || t[2] + gap < w[0] || w[3] + gap < t[1] || t[3] + gap < w[1]
        })
    }

    /// A path of `poses` joint sets around the nominal one that all see both rigs.
    pub fn path(
        &self,
        poses: usize,
        spread_rad: f64,
        rng: &mut impl Rng,
    ) -> Result<Vec<Vec<f64>>, String> {
        let mut out = Vec::with_capacity(poses);
        let mut tries = 0usize;
        while out.len() < poses {
            tries += 1;
            if tries > 500 * poses.max(10) {
                return Err(format!(
                    "found only {} of {poses} joint sets that show both rigs to every camera",
                    out.len()
                ));
            }
            let q: Vec<f64> = self
                .nominal_q_rad
                .iter()
                .map(|q| q + rng.gen_range(-spread_rad..=spread_rad))
                .collect();
            if self.sees_both(&q) {
                out.push(q);
            }
        }
        Ok(out)
    }

    /// The truth as JSON: base (b_from_0), tool (6_from_e), camera_from_b per camera.
    pub fn truth_json(&self) -> Value {
        let cameras: Vec<Value> = self
            .cameras
            .iter()
            .map(|c| json!({"name": c.name, "camera_from_b": pose_json(&c.camera_from_world)}))
            .collect();
        json!({
            "robot": self.robot.name,
            "base": pose_json(&self.world_from_base),
            "tool": pose_json(&self.flange_from_tool),
            "camera_from_b": pose_json(&self.cameras[0].camera_from_world),
            "cameras": cameras,
        })
    }

    /// Renders a whole session: `frames` images per pose and camera, each with its own noise.
    /// `progress` is called after each pose with (done, total).
    pub fn write_session(
        &self,
        dir: &Path,
        path: &[Vec<f64>],
        frames: u32,
        render_options: &RenderOptions,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<(), SessionError> {
        let rigs = [self.world_rig.clone(), self.tool_rig.clone()];
        let cameras: Vec<(String, CameraModel)> = self
            .cameras
            .iter()
            .map(|c| (c.name.clone(), c.model))
            .collect();
        session::create(
            dir,
            &SessionHeader {
                robot_toml: session::robot_toml(&self.robot),
                cameras: &cameras,
                rigs: &rigs,
                world_rig: WORLD_RIG,
                tool_rig: TOOL_RIG,
                dof: self.robot.dof(),
            },
        )?;
        let patterns = MarkerPatterns::for_markers(crate::vision::rig::marker_keys(&rigs))?;
        let several = self.cameras.len() > 1;
        for (pose, q) in path.iter().enumerate() {
            let world_from_tool = self.world_from_tool(q);
            let mut rows = Vec::new();
            let mut names = Vec::new();
            for (c, cam) in self.cameras.iter().enumerate() {
                let scene = [
                    RigInScene {
                        rig: &self.world_rig,
                        camera_from_rig: cam.camera_from_world,
                    },
                    RigInScene {
                        rig: &self.tool_rig,
                        camera_from_rig: cam.camera_from_world * world_from_tool,
                    },
                ];
                for frame in 0..frames {
                    let options = RenderOptions {
                        seed: render_options.seed
                            ^ ((pose as u64) << 20 | (c as u64) << 12 | frame as u64)
                                .wrapping_mul(0x9E37_79B9),
                        ..*render_options
                    };
                    let image = render(&cam.model, &scene, &patterns, &options)?;
                    let name = if several {
                        format!("images/{}_pose{pose:03}_f{frame}.png", cam.name)
                    } else {
                        format!("images/pose{pose:03}_f{frame}.png")
                    };
                    save_grey_png(&dir.join(&name), &image)?;
                    names.push((name, frame, c));
                }
            }
            for (name, frame, c) in &names {
                rows.push(NewFrame {
                    pose: pose as i64,
                    frame: *frame,
                    image: name,
                    camera: several.then_some(self.cameras[*c].name.as_str()),
                    q_rad: q,
                });
            }
            session::append_pose(dir, &rows)?;
            progress(pose + 1, path.len());
        }
        session::write_atomically(
            &dir.join("truth.json"),
            (serde_json::to_string_pretty(&self.truth_json()).expect("JSON") + "\n").as_bytes(),
        )
    }
}

/// A pose as JSON: translation (mm) and row-major rotation.
pub fn pose_json(p: &Pose) -> Value {
    let r = rotation_matrix(p);
    json!({"translation_mm": [p.translation.x, p.translation.y, p.translation.z],
           "rotation": [[r[(0, 0)], r[(0, 1)], r[(0, 2)]], [r[(1, 0)], r[(1, 1)], r[(1, 2)]], [r[(2, 0)], r[(2, 1)], r[(2, 2)]]]})
}

/// Reads a pose written by [`pose_json`].
pub fn pose_from_json(v: &Value) -> Option<Pose> {
    let t = v["translation_mm"].as_array()?;
    let r = v["rotation"].as_array()?;
    let num = |x: &Value| x.as_f64();
    let translation = Vector3::new(num(&t[0])?, num(&t[1])?, num(&t[2])?);
    let mut m = Matrix3::zeros();
    for i in 0..3 {
        let row = r.get(i)?.as_array()?;
        for j in 0..3 {
            m[(i, j)] = num(row.get(j)?)?;
        }
    }
    Some(pose_from_parts(&m, &translation))
}
