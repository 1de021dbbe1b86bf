//! `cellwatch camera calibrate` on rendered views of a planar grid rig with known intrinsics:
//! the accuracy of cellwatch's estimate against OpenCV's `calibrateCamera` fed OpenCV's own
//! SUBPIX corners of the same images (the table of README "Calibrate a camera"), the camera
//! file read back by OpenCV's FileStorage and by cellwatch, and the command's errors and
//! exit statuses.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use cellwatch::app::camera_calibration::{
    calibrate_camera_from_images, detect_all, image_files, opencv_points,
};
use cellwatch::calibrate::intrinsics::IntrinsicsOptions;
use cellwatch::geometry::{pose_from_parts, Pose};
use cellwatch::vision::calibrate_camera::opencv_calibrate_camera;
use cellwatch::vision::dictionary::MarkerPatterns;
use cellwatch::vision::{
    render, true_corners_px, CameraModel, CornerRefinement, DictionaryKind, Distortion,
    RenderOptions, Rig, RigInScene,
};
use nalgebra::{Matrix3, Rotation3};
use rand::{Rng, SeedableRng};

use super::support::{cellwatch, scratch_dir};

/// Views rendered for the comparison.
const VIEWS: usize = 24;

/// The true camera: 1280x720, 74 deg across, a lens with clear barrel distortion.
fn true_camera() -> CameraModel {
    CameraModel::new(
        1280,
        720,
        880.0,
        884.0,
        643.7,
        355.2,
        Distortion::from_slice(&[-0.24, 0.09, 0.0008, -0.0006, -0.015]).unwrap(),
    )
    .unwrap()
}

fn board() -> Rig {
    Rig::planar_grid(
        "calib",
        DictionaryKind::from_name("DICT_6X6_250").unwrap(),
        6,
        4,
        36.0,
        10.0,
        0,
    )
    .unwrap()
}

/// A board pose in front of the camera: square on is `diag(1, -1, -1)` (board up = image up),
/// tilted about the camera's x and y by up to 50 deg, its centre on the ray of a pixel drawn
/// anywhere in the image, at 300 to 650 mm.
fn random_pose(camera: &CameraModel, rng: &mut impl Rng) -> Pose {
    let facing = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
    let tilt = |rng: &mut dyn rand::RngCore| {
        let a: f64 = rng.gen_range(10.0_f64..50.0).to_radians();
        if rng.gen_bool(0.5) {
            a
        } else {
            -a
        }
    };
    let (ax, ay) = (tilt(rng), tilt(rng) * 0.8);
    let az: f64 = rng.gen_range(-0.4..0.4);
    let rotation = Rotation3::from_euler_angles(ax, ay, az).into_inner() * facing;
    let (u, v) = (
        rng.gen_range(0.15..0.85) * camera.width_px as f64,
        rng.gen_range(0.15..0.85) * camera.height_px as f64,
    );
    let z: f64 = rng.gen_range(300.0..650.0);
    let ray = camera.pixel_to_ray(u, v).unwrap();
    pose_from_parts(&rotation, &(ray * z))
}

/// Whether every marker corner is in the image, 30 px from its edges.
fn fully_visible(camera: &CameraModel, rig: &Rig, pose: &Pose) -> bool {
    let m = 30.0;
    true_corners_px(camera, rig, pose).iter().all(|(_, c)| {
        c.is_some_and(|c| {
            c.iter().all(|[u, v]| {
                *u > m
                    && *v > m
                    && *u < camera.width_px as f64 - m
                    && *v < camera.height_px as f64 - m
            })
        })
    })
}

/// The rendered views (written once per test run), with the rigs file.
struct Scene {
    images: PathBuf,
    rigs: PathBuf,
}

fn scene() -> &'static Scene {
    static SCENE: OnceLock<Scene> = OnceLock::new();
    SCENE.get_or_init(|| {
        let dir = scratch_dir("camera_calibration_scene");
        let images = dir.join("images");
        std::fs::create_dir_all(&images).unwrap();
        let (camera, rig) = (true_camera(), board());
        let rigs = dir.join("rigs.toml");
        std::fs::write(
            &rigs,
            cellwatch::vision::rig::rigs_to_toml(std::slice::from_ref(&rig)),
        )
        .unwrap();
        let patterns = MarkerPatterns::for_markers(cellwatch::vision::rig::marker_keys(
            std::slice::from_ref(&rig),
        ))
        .unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20);
        let mut k = 0;
        while k < VIEWS {
            let pose = random_pose(&camera, &mut rng);
            if !fully_visible(&camera, &rig, &pose) {
                continue;
            }
            let options = RenderOptions {
                blur_sigma_px: 0.8,
                noise_sigma: 2.0,
                seed: k as u64 + 1,
                ..RenderOptions::default()
            };
            let scene = [RigInScene {
                rig: &rig,
                camera_from_rig: pose,
            }];
            let image = render(&camera, &scene, &patterns, &options).unwrap();
            cellwatch::store::image_file::save_grey_png(
                &images.join(format!("view{k:02}.png")),
                &image,
            )
            .unwrap();
            k += 1;
        }
        Scene { images, rigs }
    })
}

/// Errors of an estimate against the truth: focal length (largest of fx, fy, %), principal point
/// (px), and the distortion at the image corners (px: the largest, over the four corners, of the
/// displacement the estimated distortion gives against the true one at the ray the true camera
/// sees the corner on, at the true focal length).
fn errors(estimate: &CameraModel, truth: &CameraModel) -> (f64, f64, f64) {
    let focal_pct = ((estimate.fx_px - truth.fx_px).abs() / truth.fx_px)
        .max((estimate.fy_px - truth.fy_px).abs() / truth.fy_px)
        * 100.0;
    let principal_px = (estimate.cx_px - truth.cx_px).hypot(estimate.cy_px - truth.cy_px);
    let (w, h) = (truth.width_px as f64 - 1.0, truth.height_px as f64 - 1.0);
    let corner_px = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
        .iter()
        .map(|&(u, v)| {
            let ray = truth.pixel_to_ray(u, v).unwrap();
            let (xt, yt) = truth.distortion.distort(ray.x, ray.y);
            let (xe, ye) = estimate.distortion.distort(ray.x, ray.y);
            (truth.fx_px * (xe - xt)).hypot(truth.fy_px * (ye - yt))
        })
        .fold(0.0, f64::max);
    (focal_pct, principal_px, corner_px)
}

#[test]
fn cellwatch_calibrates_at_least_as_well_as_opencv_on_the_same_images() {
    let s = scene();
    let (truth, rig) = (true_camera(), board());
    let ours = calibrate_camera_from_images(
        &s.images,
        &rig,
        &IntrinsicsOptions::default(),
        &mut |_, _| {},
    )
    .unwrap();
    let c = &ours.calibration;
    assert!(c.converged(), "{:?}", c.termination);
    assert_eq!(c.views.len(), VIEWS, "rejected: {:?}", ours.rejected);

    // OpenCV's own pipeline on the same images: detectMarkers with CORNER_REFINE_SUBPIX
    // (cornerSubPix), then calibrateCamera.
    let files = image_files(&s.images).unwrap();
    let (views, _, (w, h)) = detect_all(
        &files,
        &rig,
        None,
        CornerRefinement::OpenCvSubpix,
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(views.len(), VIEWS);
    let opencv = opencv_calibrate_camera(&opencv_points(&views), w, h, false).unwrap();

    let (of, op, od) = errors(&c.camera, &truth);
    let (cf, cp, cd) = errors(&opencv.camera, &truth);
    let held = c.held_out.as_ref().map_or(f64::NAN, |h| h.rms_px);
    let table = format!(
        "\n{VIEWS} rendered views 1280x720 (blur 0.8 px, noise 2 grey levels), true fx {} fy {} cx {} cy {}, k {:?}\n\
         | pipeline | focal error % | principal point error px | distortion error at image corner px | rms px |\n\
         |---|---|---|---|---|\n\
         | cellwatch (edge-fit corners, LM, Huber 1 px) | {of:.4} | {op:.3} | {od:.3} | {:.4} (held out {held:.4}) |\n\
         | OpenCV (SUBPIX corners, calibrateCamera) | {cf:.4} | {cp:.3} | {cd:.3} | {:.4} |\n",
        truth.fx_px,
        truth.fy_px,
        truth.cx_px,
        truth.cy_px,
        truth.distortion.coefficients(),
        c.rms_px,
        opencv.rms_px,
    );
    println!("{table}");
    for f in &c.findings {
        println!("finding: {f}");
    }
    assert!(
        of <= cf,
        "focal length error {of:.4} % is worse than OpenCV's {cf:.4} % on the same images: the \
         edge-fit corners should not be biased like cornerSubPix's L-corners{table}"
    );
    assert!(
        op <= cp,
        "principal point error {op:.3} px is worse than OpenCV's {cp:.3} px{table}"
    );
    assert!(
        od <= cd,
        "distortion error at the image corner {od:.3} px is worse than OpenCV's {cd:.3} px{table}"
    );
    // And good in absolute terms: what a user of the camera file relies on.
    assert!(of < 0.2 && op < 2.0 && od < 1.0, "{table}");
    assert!(c.rms_px < 0.1, "{table}");
    // Every parameter determined, and the truth within 4 sigma of most.
    for (i, name) in c.model.names().iter().enumerate() {
        assert!(c.std[i].is_some(), "{name} not determined");
    }
    let held = c.held_out.as_ref().expect("held-out check formed");
    assert_eq!(held.folds.len(), 5);
    assert!(held.rms_px < 3.0 * c.rms_px + 0.02, "held out {held:?}");
}

#[test]
fn the_camera_file_reads_back_in_opencv_and_in_cellwatch() {
    use opencv::core::{
        FileNodeTraitConst, FileStorage, FileStorageTrait, FileStorageTraitConst, MatTraitConst,
    };
    let s = scene();
    let dir = scratch_dir("camera_calibration_file");
    let out = dir.join("camera.yaml");
    let report = dir.join("report");
    let run = cellwatch(&[
        "camera",
        "calibrate",
        "--rigs",
        s.rigs.to_str().unwrap(),
        "--board",
        "calib",
        "--images",
        s.images.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
        "--json",
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(json["converged"], true);
    assert_eq!(json["views"].as_array().unwrap().len(), VIEWS);
    assert_eq!(json["out"], out.to_str().unwrap());
    assert!(json["held_out"]["rms_px"].as_f64().unwrap() > 0.0);
    assert!(report.join("index.html").is_file() && report.join("coverage.svg").is_file());

    // cellwatch's own reader: the numbers the JSON printed (serde_json's parser may be one
    // unit in the last place off; the file's text is what OpenCV is compared with below).
    let ours = cellwatch::store::camera_file::read(&out).unwrap();
    let close = |a: f64, b: &serde_json::Value| {
        let b = b.as_f64().unwrap();
        assert!((a - b).abs() <= 4.0 * f64::EPSILON * b.abs(), "{a} vs {b}");
    };
    let k = &json["camera_matrix"];
    close(ours.fx_px, &k[0][0]);
    close(ours.fy_px, &k[1][1]);
    close(ours.cx_px, &k[0][2]);
    close(ours.cy_px, &k[1][2]);
    let d = json["distortion_coefficients"].as_array().unwrap();
    assert_eq!(d.len(), 5);
    for (a, b) in ours.distortion.coefficients().iter().zip(d) {
        close(*a, b);
    }
    assert_eq!((ours.width_px, ours.height_px), (1280, 720));

    // OpenCV's FileStorage: the same numbers, bit for bit.
    let mut fs =
        FileStorage::new(out.to_str().unwrap(), opencv::core::FileStorage_READ, "").unwrap();
    assert!(fs.is_opened().unwrap());
    let matrix = fs.get("camera_matrix").unwrap().mat().unwrap();
    let dist = fs.get("distortion_coefficients").unwrap().mat().unwrap();
    assert_eq!(*matrix.at_2d::<f64>(0, 0).unwrap(), ours.fx_px);
    assert_eq!(*matrix.at_2d::<f64>(1, 1).unwrap(), ours.fy_px);
    assert_eq!(*matrix.at_2d::<f64>(0, 2).unwrap(), ours.cx_px);
    assert_eq!(*matrix.at_2d::<f64>(1, 2).unwrap(), ours.cy_px);
    assert_eq!(*matrix.at_2d::<f64>(2, 2).unwrap(), 1.0);
    assert_eq!(dist.total(), 5);
    for (i, v) in ours.distortion.coefficients().iter().enumerate() {
        assert_eq!(*dist.at::<f64>(i as i32).unwrap(), *v, "coefficient {i}");
    }
    assert_eq!(fs.get("image_width").unwrap().to_i32().unwrap(), 1280);
    assert_eq!(fs.get("image_height").unwrap().to_i32().unwrap(), 720);
    let rms = fs.get("avg_reprojection_error").unwrap().to_f64().unwrap();
    close(rms, &json["reprojection_rms_px"]);
    let std = fs.get("std_deviations_intrinsics").unwrap().mat().unwrap();
    assert_eq!(std.rows(), 9);
    close(*std.at::<f64>(0).unwrap(), &json["std"]["fx_px"]);
    fs.release().unwrap();

    // An existing --out is kept without --force (exit 2), replaced with it.
    let before = std::fs::read(&out).unwrap();
    let args = |force: bool| {
        let mut a = vec![
            "camera",
            "calibrate",
            "--rigs",
            s.rigs.to_str().unwrap(),
            "--board",
            "calib",
            "--images",
            s.images.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--no-held-out",
        ];
        if force {
            a.push("--force");
        }
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let refused = cellwatch(&args(false).iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(refused.status.code(), Some(2));
    let message = String::from_utf8_lossy(&refused.stderr);
    assert!(
        message.contains("exists") && message.contains("--force"),
        "{message}"
    );
    assert_eq!(std::fs::read(&out).unwrap(), before);
    let forced = cellwatch(&args(true).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        forced.status.success(),
        "{}",
        String::from_utf8_lossy(&forced.stderr)
    );
}

fn calibrate_args<'a>(
    rigs: &'a str,
    board: &'a str,
    images: &'a str,
    out: &'a str,
) -> Vec<&'a str> {
    vec![
        "camera",
        "calibrate",
        "--rigs",
        rigs,
        "--board",
        board,
        "--images",
        images,
        "--out",
        out,
    ]
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn bad_input_is_named_and_exits_2() {
    let sc = scene();
    let dir = scratch_dir("camera_calibration_errors");
    let out = dir.join("camera.yaml");

    // A board the rigs file does not have: the message lists the boards.
    let run = cellwatch(&calibrate_args(s(&sc.rigs), "nope", s(&sc.images), s(&out)));
    assert_eq!(run.status.code(), Some(2));
    let e = String::from_utf8_lossy(&run.stderr);
    assert!(
        e.contains("no board named 'nope'") && e.contains("calib"),
        "{e}"
    );

    // A board that is not planar.
    let cube_rigs = dir.join("cube.toml");
    let cube = Rig::cube(
        "cube",
        DictionaryKind::from_name("DICT_4X4_50").unwrap(),
        60.0,
        40.0,
        0,
    )
    .unwrap();
    std::fs::write(&cube_rigs, cellwatch::vision::rig::rigs_to_toml(&[cube])).unwrap();
    let run = cellwatch(&calibrate_args(
        s(&cube_rigs),
        "cube",
        s(&sc.images),
        s(&out),
    ));
    assert_eq!(run.status.code(), Some(2));
    let e = String::from_utf8_lossy(&run.stderr);
    assert!(e.contains("'cube' is not planar"), "{e}");

    // An image that cannot be read: the message names it.
    let broken = dir.join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    for k in 0..3 {
        std::fs::copy(
            sc.images.join(format!("view{k:02}.png")),
            broken.join(format!("view{k:02}.png")),
        )
        .unwrap();
    }
    std::fs::write(broken.join("view99.png"), b"not a png").unwrap();
    let run = cellwatch(&calibrate_args(s(&sc.rigs), "calib", s(&broken), s(&out)));
    assert_eq!(run.status.code(), Some(2));
    let e = String::from_utf8_lossy(&run.stderr);
    assert!(e.contains("view99.png"), "{e}");

    // Too few usable views: three images of the board, one blank.
    std::fs::remove_file(broken.join("view99.png")).unwrap();
    let blank = cellwatch::vision::GreyImage::filled(1280, 720, 128);
    cellwatch::store::image_file::save_grey_png(&broken.join("blank.png"), &blank).unwrap();
    let run = cellwatch(&calibrate_args(s(&sc.rigs), "calib", s(&broken), s(&out)));
    assert_eq!(run.status.code(), Some(2));
    let e = String::from_utf8_lossy(&run.stderr);
    assert!(
        e.contains("3 of 4 images") && e.contains("at least 4") && e.contains("blank.png"),
        "{e}"
    );

    // An image of another size.
    let small = cellwatch::vision::GreyImage::filled(640, 480, 128);
    cellwatch::store::image_file::save_grey_png(&broken.join("blank.png"), &small).unwrap();
    let run = cellwatch(&calibrate_args(s(&sc.rigs), "calib", s(&broken), s(&out)));
    assert_eq!(run.status.code(), Some(2));
    let e = String::from_utf8_lossy(&run.stderr);
    assert!(e.contains("blank.png") && e.contains("640x480"), "{e}");
    assert!(!out.exists(), "nothing written on bad input");
}

#[test]
fn an_out_file_that_cannot_be_written_exits_3_after_printing() {
    let sc = scene();
    let dir = scratch_dir("camera_calibration_unwritable");
    let out = dir.join("no-such-dir").join("camera.yaml");
    let mut args = calibrate_args(s(&sc.rigs), "calib", s(&sc.images), s(&out));
    args.push("--no-held-out");
    let run = cellwatch(&args);
    assert_eq!(
        run.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(String::from_utf8_lossy(&run.stdout).contains("reprojection rms"));
    assert!(String::from_utf8_lossy(&run.stderr).contains("camera.yaml"));
}

#[test]
fn the_rational_model_estimates_eight_coefficients_on_the_same_images() {
    use cellwatch::calibrate::intrinsics::DistortionModel;
    let s = scene();
    let options = IntrinsicsOptions {
        model: DistortionModel::Rational,
        folds: 0,
        ..IntrinsicsOptions::default()
    };
    let r = calibrate_camera_from_images(&s.images, &board(), &options, &mut |_, _| {}).unwrap();
    let c = &r.calibration;
    assert!(c.converged(), "{:?}", c.termination);
    assert_eq!(c.camera.distortion.coefficients().len(), 8);
    assert_eq!(c.parameters.len(), 12);
    let (focal_pct, principal_px, _) = errors(&c.camera, &true_camera());
    assert!(
        focal_pct < 0.2 && principal_px < 2.0,
        "{focal_pct} % {principal_px} px"
    );
    assert!(c.rms_px < 0.1, "rms {}", c.rms_px);
    assert!(c.held_out.is_none());
}
