//! Calibration from images: the joint adjustment's mathematics on exact synthetic corners, its
//! Jacobian, and the whole pipeline on rendered sessions with known truth.

use cellwatch::geometry::{exp_so3, pose_from_parts, rotation_angle_deg, rotation_matrix, Pose};
use cellwatch::robot::RobotModel;
use cellwatch::sim::virtual_cell::VirtualCell;
use cellwatch::solve::bundle::{
    self, BundleOptions, BundleState, CornerObservation, CornerRig, ImageObservation, Projection,
};
use cellwatch::vision::CameraModel;
use nalgebra::{DVector, Point3, Vector2, Vector3};

struct Cam(CameraModel);
impl Projection for Cam {
    fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.0.project(p).map(|q| Vector2::new(q.x, q.y))
    }

    /// The focal lengths and the principal point, for the refined adjustment's derivatives.
    fn intrinsics(&self) -> Vec<f64> {
        vec![self.0.fx_px, self.0.fy_px, self.0.cx_px, self.0.cy_px]
    }

    fn with_intrinsics(&self, v: &[f64]) -> Option<Self> {
        let c = &self.0;
        CameraModel::new(
            c.width_px,
            c.height_px,
            v[0],
            v[1],
            v[2],
            v[3],
            c.distortion,
        )
        .ok()
        .map(Cam)
    }
}

/// Exact corner observations of a virtual cell along a path.
fn exact_images(cell: &VirtualCell, path: &[Vec<f64>]) -> Vec<ImageObservation> {
    let mut images = Vec::new();
    for (pose, q) in path.iter().enumerate() {
        for (k, cam) in cell.cameras.iter().enumerate() {
            let base_from_flange = cell.robot.base_from_flange(q);
            let camera_from_tool = cam.camera_from_world
                * cell.world_from_base
                * base_from_flange
                * cell.flange_from_tool;
            let mut corners = Vec::new();
            for (rig, kind, camera_from_rig) in [
                (&cell.world_rig, CornerRig::World, cam.camera_from_world),
                (&cell.tool_rig, CornerRig::Tool, camera_from_tool),
            ] {
                for m in &rig.markers {
                    for (corner, c) in m.corners_mm.iter().enumerate() {
                        let uv = cam
                            .model
                            .project(&(camera_from_rig * Point3::from(*c)).coords)
                            .unwrap();
                        corners.push(CornerObservation {
                            rig: kind,
                            marker_id: m.id,
                            corner: corner as u8,
                            rig_point_mm: *c,
                            pixel: Vector2::new(uv.x, uv.y),
                        });
                    }
                }
            }
            images.push(ImageObservation {
                camera: k,
                stop: pose as i64,
                base_from_flange,
                corners,
            });
        }
    }
    images
}

fn perturbed(p: &Pose, mm: f64, rad: f64) -> Pose {
    *p * pose_from_parts(
        &exp_so3(&Vector3::new(rad, -rad, 0.5 * rad)),
        &Vector3::new(mm, -0.5 * mm, 0.7 * mm),
    )
}

fn truth_state(cell: &VirtualCell) -> BundleState {
    BundleState {
        camera_from_world: cell.cameras.iter().map(|c| c.camera_from_world).collect(),
        world_from_base: cell.world_from_base,
        flange_from_tool: cell.flange_from_tool,
    }
}

#[test]
fn joint_adjustment_recovers_exact_corners_from_a_perturbed_start() {
    let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 2, 1280, 720);
    let path = cell
        .path(15, 0.35, &mut cellwatch::sim::synthetic::rng_from_seed(3))
        .unwrap();
    let images = exact_images(&cell, &path);
    let projections: Vec<Cam> = cell.cameras.iter().map(|c| Cam(c.model)).collect();
    let truth = truth_state(&cell);
    let start = BundleState {
        camera_from_world: truth
            .camera_from_world
            .iter()
            .map(|p| perturbed(p, 5.0, 0.01))
            .collect(),
        world_from_base: perturbed(&truth.world_from_base, 10.0, 0.02),
        flange_from_tool: perturbed(&truth.flange_from_tool, 3.0, 0.03),
    };
    let result = bundle::adjust(&images, &projections, &start, &BundleOptions::default()).unwrap();
    assert!(result.termination.converged(), "{:?}", result.termination);
    let s = &result.state;
    assert!(
        (s.world_from_base.translation.vector - truth.world_from_base.translation.vector).norm()
            < 1e-6
    );
    assert!(
        (s.flange_from_tool.translation.vector - truth.flange_from_tool.translation.vector).norm()
            < 1e-6
    );
    assert!(
        rotation_angle_deg(
            &(rotation_matrix(&s.world_from_base).transpose()
                * rotation_matrix(&truth.world_from_base))
        ) < 1e-7
    );
    assert!(result.rms_px < 1e-6, "{}", result.rms_px);
}

#[test]
fn joint_adjustment_jacobian_matches_central_differences() {
    let cell = VirtualCell::new(RobotModel::preset("ur5e").unwrap(), 2, 1280, 720);
    let path = cell
        .path(3, 0.35, &mut cellwatch::sim::synthetic::rng_from_seed(4))
        .unwrap();
    let images = exact_images(&cell, &path);
    let projections: Vec<Cam> = cell.cameras.iter().map(|c| Cam(c.model)).collect();
    let t = truth_state(&cell);
    let state = BundleState {
        camera_from_world: t
            .camera_from_world
            .iter()
            .map(|p| perturbed(p, 5.0, 0.01))
            .collect(),
        world_from_base: perturbed(&t.world_from_base, 10.0, 0.02),
        flange_from_tool: perturbed(&t.flange_from_tool, 3.0, 0.03),
    };
    // Fixed cameras, then with their intrinsics refined (those columns and the priors' rows).
    let prior = bundle::IntrinsicsPrior {
        std: vec![vec![9.0, 9.0, 12.0, 7.0]; projections.len()],
        corner_std_px: 0.03,
    };
    for prior in [None, Some(&prior)] {
        let at = |step: Option<&DVector<f64>>| {
            bundle::residual_and_jacobian_refining(&images, &projections, &state, prior, step)
                .unwrap()
        };
        let (_, jac) = at(None);
        let h = 1e-6;
        for k in 0..jac.ncols() {
            let mut step = DVector::zeros(jac.ncols());
            step[k] = h;
            let (plus, _) = at(Some(&step));
            step[k] = -h;
            let (minus, _) = at(Some(&step));
            let numeric = (plus - minus) / (2.0 * h);
            let rel = (&numeric - jac.column(k)).norm() / jac.column(k).norm().max(1e-12);
            // The projection's own derivative is a central difference, so 1e-6 is the bar
            // here too.
            assert!(
                rel < 1e-6,
                "column {k} (refined: {}): relative difference {rel:e}",
                prior.is_some()
            );
        }
    }
}

// ---- the whole pipeline on rendered sessions ----

use cellwatch::app::calibrate::calibrate_session;
use cellwatch::calibrate::{CalibrateOptions, Calibration};
use cellwatch::store::session::Session;
use cellwatch::vision::RenderOptions;

use crate::support::{cellwatch, cellwatch_json, scratch_dir};

struct Errors {
    base_mm: f64,
    base_deg: f64,
    tool_mm: f64,
}

fn errors(c: &Calibration, cell: &VirtualCell) -> Errors {
    let s = &c.solution;
    Errors {
        base_mm: (s.base_translation_mm - cell.world_from_base.translation.vector).norm(),
        base_deg: rotation_angle_deg(
            &(s.base_rotation.transpose() * rotation_matrix(&cell.world_from_base)),
        ),
        tool_mm: (s.tool_translation_mm - cell.flange_from_tool.translation.vector).norm(),
    }
}

fn render_session(
    name: &str,
    cell: &VirtualCell,
    poses: usize,
    frames: u32,
    seed: u64,
) -> std::path::PathBuf {
    let dir = scratch_dir(name);
    let path = cell
        .path(
            poses,
            0.35,
            &mut cellwatch::sim::synthetic::rng_from_seed(seed),
        )
        .unwrap();
    let options = RenderOptions {
        seed,
        ..RenderOptions::default()
    };
    cell.write_session(&dir, &path, frames, &options, &mut |_, _| {})
        .unwrap();
    dir
}

fn check_accuracy(name: &str, robot: RobotModel, seeds: std::ops::Range<u64>) {
    for seed in seeds {
        let cell = VirtualCell::new(robot.clone(), 1, 1280, 720);
        let dir = render_session(&format!("{name}_{seed}"), &cell, 40, 2, seed);
        let session = Session::read(&dir).unwrap();
        assert_eq!(
            session.robot, cell.robot,
            "the session stores the robot model"
        );
        let c = calibrate_session(&session, &CalibrateOptions::default(), &mut |_, _| {}).unwrap();
        let e = errors(&c, &cell);
        // How far each image's tool rig is from where its joints put it with the initial fit:
        // a clean session stays well inside the limit that rejects an image's joints.
        let joint_mm = c
            .used
            .iter()
            .map(|u| {
                let predicted = c.initial.world_from_base()
                    * cell.robot.base_from_flange(&u.q_rad)
                    * c.initial.flange_from_tool();
                (predicted.translation.vector - u.world_from_tool.translation.vector).norm()
            })
            .fold(0.0, f64::max);
        eprintln!(
            "{name} seed {seed}: base {:.3} mm {:.4} deg, tool {:.3} mm, rms {:.3} px, {} images, tool rig at most {joint_mm:.2} mm from its joints' prediction",
            e.base_mm,
            e.base_deg,
            e.tool_mm,
            c.bundle.rms_px,
            c.used.len()
        );
        assert_eq!(c.used.len(), 80, "{name} seed {seed}: {:?}", c.rejected);
        assert!(
            joint_mm < 0.5 * CalibrateOptions::default().max_joint_disagreement_mm,
            "{name} seed {seed}: {joint_mm} mm"
        );
        assert!(c.solution.converged(), "{:?}", c.solution.termination);
        assert!(
            e.base_mm <= 0.3 && e.base_deg <= 0.04 && e.tool_mm <= 0.1,
            "{name} seed {seed}: base {:.3} mm {:.4} deg, tool {:.3} mm",
            e.base_mm,
            e.base_deg,
            e.tool_mm
        );
        // The reported standard deviations cover the true errors.
        let truth = [
            cell.world_from_base.translation.vector,
            cell.flange_from_tool.translation.vector,
        ];
        for (names, est, t) in [
            (["x0", "y0", "z0"], c.solution.base_translation_mm, truth[0]),
            (["xe", "ye", "ze"], c.solution.tool_translation_mm, truth[1]),
        ] {
            for (i, n) in names.iter().enumerate() {
                let std = c.solution.parameter(n).unwrap().std.unwrap();
                assert!(
                    (est[i] - t[i]).abs() <= 3.0 * std,
                    "{name} seed {seed} {n}: error {:.4} mm > 3 x std {std:.4}",
                    est[i] - t[i]
                );
            }
        }
    }
}

#[test]
fn calibrate_recovers_the_default_ur3_cell_on_four_seeds() {
    check_accuracy("ur3", RobotModel::preset("ur3").unwrap(), 1..5);
}

#[test]
fn calibrate_recovers_a_ur5e_given_as_an_explicit_table_on_four_seeds() {
    let ur5e = RobotModel::preset("ur5e").unwrap();
    let rows: Vec<Vec<f64>> = ur5e
        .joints
        .iter()
        .map(|j| vec![j.alpha_prev_rad, j.a_prev_mm, j.d_mm, j.theta_offset_rad])
        .collect();
    check_accuracy(
        "explicit",
        RobotModel::from_mdh_rows("my-ur5e", &rows, "test").unwrap(),
        11..15,
    );
}

#[test]
fn two_cameras_solve_at_least_as_well_as_either_alone() {
    let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 2, 1280, 720);
    let dir = render_session("two_cameras", &cell, 30, 1, 7);
    let both = Session::read(&dir).unwrap();
    assert_eq!(both.cameras.len(), 2);
    let joint = calibrate_session(&both, &CalibrateOptions::default(), &mut |_, _| {}).unwrap();
    let together = errors(&joint, &cell);
    let agreement = joint
        .solution
        .findings
        .iter()
        .find(|f| f.starts_with("the cameras agree on the base within"));
    assert!(agreement.is_some(), "{:?}", joint.solution.findings);
    for k in 0..2 {
        let mut alone = both.clone();
        alone.frames.retain(|f| f.camera == k);
        for f in &mut alone.frames {
            f.camera = 0;
        }
        alone.cameras = vec![both.cameras[k].clone()];
        let e = errors(
            &calibrate_session(&alone, &CalibrateOptions::default(), &mut |_, _| {}).unwrap(),
            &cell,
        );
        eprintln!(
            "camera {k} alone: base {:.3} mm; together {:.3} mm",
            e.base_mm, together.base_mm
        );
        assert!(
            together.base_mm <= e.base_mm * 1.05 + 0.02,
            "together {:.3} mm vs camera {k} alone {:.3} mm",
            together.base_mm,
            e.base_mm
        );
    }
}

#[test]
fn calibrate_cli_prints_json_with_images_and_rejected_and_bad_sessions_exit_2() {
    let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 640, 360);
    let dir = render_session("cli_session", &cell, 12, 1, 3);
    // One unreadable image is rejected with its reason, not fatal.
    std::fs::write(dir.join("images/pose011_f0.png"), b"not a png").unwrap();
    let v = cellwatch_json(&["calibrate", dir.to_str().unwrap(), "--json"]);
    assert_eq!(v["model"], "bundle");
    assert_eq!(v["images"].as_array().unwrap().len(), 11);
    let rejected = v["rejected"].as_array().unwrap();
    assert_eq!(rejected.len(), 1);
    assert!(
        rejected[0]["reason"]
            .as_str()
            .unwrap()
            .starts_with("unreadable"),
        "{rejected:?}"
    );

    let fails = |what: &str, expected: &[&str]| {
        let out = cellwatch(&["calibrate", dir.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{what}: {err}");
        for e in expected {
            assert!(err.contains(e), "{what}: expected '{e}' in {err}");
        }
    };
    let toml = std::fs::read_to_string(dir.join("session.toml")).unwrap();
    let poses = std::fs::read_to_string(dir.join("poses.csv")).unwrap();

    std::fs::rename(dir.join("images/pose003_f0.png"), dir.join("gone.png")).unwrap();
    fails(
        "missing image",
        &["poses.csv:5:", "images/pose003_f0.png", "does not exist"],
    );
    std::fs::rename(dir.join("gone.png"), dir.join("images/pose003_f0.png")).unwrap();

    std::fs::write(dir.join("poses.csv"), poses.replacen(",q6", "", 1)).unwrap();
    fails(
        "joint count",
        &["poses.csv:1:", "5 joint columns", "6 joints"],
    );
    std::fs::write(dir.join("poses.csv"), &poses).unwrap();

    std::fs::write(
        dir.join("session.toml"),
        toml.replacen("board = \"tool\"", "board = \"flange\"", 1),
    )
    .unwrap();
    fails(
        "unknown rig",
        &[
            "session.toml",
            "[tool] board = \"flange\" names no [[board]]",
        ],
    );

    std::fs::write(
        dir.join("session.toml"),
        toml.replacen("[[board.marker]]\nid = 0", "[[board.marker]]\nid = 999", 1),
    )
    .unwrap();
    fails("marker id outside the dictionary", &["session.toml", "999"]);

    let no_markers: String = {
        // The tool rig with its markers removed.
        let (head, tail) = toml.split_at(toml.find("name = \"tool\"").unwrap());
        format!(
            "{head}name = \"tool\"\ndictionary = \"DICT_6X6_250\"\n{}",
            &tail[tail.find("\n\n").map_or(tail.len(), |i| i)..]
        )
    };
    std::fs::write(dir.join("session.toml"), no_markers).unwrap();
    fails("rig without markers", &["session.toml", "tool"]);
    std::fs::write(dir.join("session.toml"), &toml).unwrap();

    std::fs::write(dir.join("camera.yaml"), "%YAML:1.0\nimage_width: 640\n").unwrap();
    fails("unreadable camera.yaml", &["camera.yaml"]);
}

#[test]
fn a_world_rig_seen_square_by_the_camera_is_as_accurate() {
    // Marker edges parallel to the pixel grid: the case where an edge locator that depends on
    // the sub-pixel phase leaves a bias that the static world rig never averages out (it put
    // the base 1.2 mm off before the edge points were located by area).
    let mut cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 1280, 720);
    cell.cameras[0].camera_from_world = cellwatch::sim::virtual_cell::camera_looking_at(
        Vector3::new(145.0, -400.0, 1150.0),
        Vector3::new(145.0, 75.0, 30.0),
    );
    let dir = render_session("square_camera", &cell, 25, 1, 5);
    let c = calibrate_session(
        &Session::read(&dir).unwrap(),
        &CalibrateOptions::default(),
        &mut |_, _| {},
    )
    .unwrap();
    let e = errors(&c, &cell);
    eprintln!(
        "camera square to the world rig: base {:.3} mm {:.4} deg, tool {:.3} mm",
        e.base_mm, e.base_deg, e.tool_mm
    );
    assert!(
        e.base_mm <= 0.3 && e.base_deg <= 0.04 && e.tool_mm <= 0.1,
        "base {:.3} mm {:.4} deg, tool {:.3} mm",
        e.base_mm,
        e.base_deg,
        e.tool_mm
    );
}

/// `image` with a white border of `extra` px on the right and at the bottom: the markers stay
/// where they were, so only the size tells it is not the camera's image.
fn padded(image: &cellwatch::vision::GreyImage, extra: u32) -> cellwatch::vision::GreyImage {
    let (w, h) = (image.width() + extra, image.height() + extra);
    let mut data = vec![255u8; (w * h) as usize];
    for y in 0..image.height() {
        for x in 0..image.width() {
            data[(y * w + x) as usize] = image.get(x, y);
        }
    }
    cellwatch::vision::GreyImage::new(w, h, data).unwrap()
}

#[test]
fn calibrate_rejects_images_whose_size_is_not_the_cameras() {
    use cellwatch::store::image_file::{load_grey, save_grey_png};
    let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 640, 360);
    let dir = render_session("size_session", &cell, 12, 1, 3);
    let p2 = dir.join("images/pose002_f0.png");
    save_grey_png(&p2, &padded(&load_grey(&p2).unwrap(), 20)).unwrap();
    save_grey_png(
        &dir.join("images/pose005_f0.png"),
        &cellwatch::vision::GreyImage::filled(1, 1, 128),
    )
    .unwrap();
    let v = cellwatch_json(&["calibrate", dir.to_str().unwrap(), "--json"]);
    assert_eq!(
        v["images"].as_array().unwrap().len(),
        10,
        "{}",
        v["rejected"]
    );
    let reason = |image: &str| -> String {
        v["rejected"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["image"] == image)
            .unwrap_or_else(|| panic!("{image} not rejected: {}", v["rejected"]))["reason"]
            .as_str()
            .unwrap()
            .to_string()
    };
    let r = reason("images/pose002_f0.png");
    assert!(r.contains("660x380 px") && r.contains("640x360 px"), "{r}");
    // The size is checked first: a 1x1 image is not "world rig not detected".
    let r = reason("images/pose005_f0.png");
    assert!(r.contains("1x1 px") && r.contains("640x360 px"), "{r}");

    // A camera file for another resolution: no image is used, and the error says why.
    let yaml = std::fs::read_to_string(dir.join("camera.yaml")).unwrap();
    std::fs::write(
        dir.join("camera.yaml"),
        yaml.replace("image_width: 640", "image_width: 1280")
            .replace("image_height: 360", "image_height: 720"),
    )
    .unwrap();
    let out = cellwatch(&["calibrate", dir.to_str().unwrap(), "--json"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("640x360 px") && err.contains("1280x720 px"),
        "{err}"
    );
    std::fs::write(dir.join("camera.yaml"), yaml).unwrap();

    // A directory where poses.csv names an image is not "does not exist".
    std::fs::remove_file(dir.join("images/pose007_f0.png")).unwrap();
    std::fs::create_dir(dir.join("images/pose007_f0.png")).unwrap();
    let out = cellwatch(&["calibrate", dir.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("images/pose007_f0.png") && err.contains("is a directory"),
        "{err}"
    );
}

#[test]
fn calibrate_rejects_an_image_whose_joints_belong_to_another_stop() {
    let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 640, 360);
    let dir = render_session("wrong_joints", &cell, 12, 1, 4);
    let mut session = Session::read(&dir).unwrap();
    // Pose 3's image recorded with the joints of pose 8 (a second run writing into the session).
    session.frames[3].q_rad = session.frames[8].q_rad.clone();
    let c = calibrate_session(&session, &CalibrateOptions::default(), &mut |_, _| {}).unwrap();
    let rejected = c
        .rejected
        .iter()
        .find(|r| r.image == "images/pose003_f0.png")
        .unwrap_or_else(|| panic!("not rejected: {:?}", c.rejected));
    eprintln!("{}: {}", rejected.image, rejected.reason);
    assert!(rejected.reason.contains("joints"), "{}", rejected.reason);
    assert_eq!(c.rejected.len(), 1, "{:?}", c.rejected);
    assert_eq!(c.used.len(), 11);
    let e = errors(&c, &cell);
    assert!(
        e.base_mm <= 1.0 && e.tool_mm <= 0.3,
        "base {:.3} mm, tool {:.3} mm",
        e.base_mm,
        e.tool_mm
    );
}

/// `calibrate --refine-intrinsics` on a rendered session: with the camera file's focal lengths
/// 1 % off, the fixed adjustment puts the base millimetres off and the refined one recovers
/// both the focal length and the base; with a right file, refining costs the base little.
#[test]
fn refining_the_focal_lengths_recovers_a_camera_file_one_percent_off() {
    let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 1280, 720);
    let dir = render_session("refine_intrinsics", &cell, 40, 2, 1);
    let true_fx = cell.cameras[0].model.fx_px;
    let right = Session::read(&dir).unwrap();
    let mut wrong = right.clone();
    for c in &mut wrong.cameras {
        c.model.fx_px *= 1.01;
        c.model.fy_px *= 1.01;
    }
    let mut options = CalibrateOptions::default();
    options.held_out.folds = 0;
    let refining = CalibrateOptions {
        refine_intrinsics: true,
        ..options.clone()
    };
    let run = |session: &Session, options: &CalibrateOptions| {
        let c = calibrate_session(session, options, &mut |_, _| {}).unwrap();
        assert!(c.solution.converged(), "{:?}", c.solution.termination);
        let fx = c.cameras[0]
            .refined
            .as_ref()
            .map(|(m, std)| (m.fx_px, std[0]));
        (
            errors(&c, &cell),
            fx,
            c.solution.parameter("x0").unwrap().std.unwrap(),
        )
    };
    let (fixed_right, _, _) = run(&right, &options);
    let (fixed_wrong, _, _) = run(&wrong, &options);
    let (refined_right, fx_right, x0_std) = run(&right, &refining);
    let (refined_wrong, fx_wrong, _) = run(&wrong, &refining);
    let (fx_right, fx_right_std) = fx_right.expect("refined");
    let (fx_wrong, fx_wrong_std) = fx_wrong.expect("refined");
    eprintln!(
        "camera file | fixed: base error | refined: base error | refined fx (true {true_fx:.1} px)"
    );
    eprintln!(
        "right       | {:.3} mm {:.4} deg | {:.3} mm {:.4} deg | {fx_right:.3} +- {fx_right_std:.3} px",
        fixed_right.base_mm, fixed_right.base_deg, refined_right.base_mm, refined_right.base_deg
    );
    eprintln!(
        "fx 1 % off  | {:.3} mm {:.4} deg | {:.3} mm {:.4} deg | {fx_wrong:.3} +- {fx_wrong_std:.3} px",
        fixed_wrong.base_mm, fixed_wrong.base_deg, refined_wrong.base_mm, refined_wrong.base_deg
    );
    assert!(
        fixed_wrong.base_mm > 5.0 * refined_wrong.base_mm,
        "a 1 % focal error should cost the fixed adjustment far more than the refined one"
    );
    assert!(
        refined_wrong.base_mm <= 0.3,
        "{:.3} mm",
        refined_wrong.base_mm
    );
    for (fx, std) in [(fx_right, fx_right_std), (fx_wrong, fx_wrong_std)] {
        assert!(
            (fx - true_fx).abs() <= 3.0 * std && std < 0.001 * true_fx,
            "refined fx {fx:.3} +- {std:.3} px against the true {true_fx:.3} px"
        );
    }
    // A right file: the refinement neither moves the focal length off nor trades the base for
    // it beyond its own (larger) std.
    assert!(
        refined_right.base_mm <= fixed_right.base_mm + 3.0 * x0_std,
        "refining a right camera file moved the base from {:.3} to {:.3} mm",
        fixed_right.base_mm,
        refined_right.base_mm
    );
    // The camera file's own std is the prior when it gives one: a file 1 % off that claims
    // 0.005 % holds the refinement near its wrong value (the file is believed, as asked); one
    // that claims 0.05 % (about what a calibration of 15 views gives) is outweighed by the
    // session's 40 poses; one that claims 2 % lets it go to the truth like the default.
    for (claimed, recovers) in [(0.00005, Some(false)), (0.0005, None), (0.02, Some(true))] {
        let mut claiming = wrong.clone();
        for c in &mut claiming.cameras {
            c.focal_std_px = Some([claimed * c.model.fx_px, claimed * c.model.fy_px]);
        }
        let c = calibrate_session(&claiming, &refining, &mut |_, _| {}).unwrap();
        let (model, _) = c.cameras[0].refined.as_ref().expect("refined");
        let (prior, from_file) = c.cameras[0].refined_prior.clone().expect("a prior");
        assert!(from_file);
        assert!((prior[0] - claimed * 1.01 * true_fx).abs() < 1e-6 * true_fx);
        let off = (model.fx_px - true_fx).abs() / true_fx;
        eprintln!(
            "fx 1 % off, file claims {:.3} % | refined fx {:.3} px ({:.3} % off)",
            100.0 * claimed,
            model.fx_px,
            100.0 * off
        );
        match recovers {
            Some(true) => assert!(off < 0.001, "{off}"),
            Some(false) => assert!(off > 0.008, "a tight prior should hold: {off}"),
            None => assert!(off < 0.01, "between the file and the truth: {off}"),
        }
    }
}
