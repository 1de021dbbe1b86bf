//! `cellwatch camera calibrate --live` on a rendered camera: a board (made with `rig new`)
//! presented at a sequence of still poses over the image, near and far, tilted, as a
//! technician would hold it; the views the session takes, the targets it reports, the camera
//! file against the camera the scene was rendered with, and the errors of a bad session.

use std::path::Path;

use cellwatch::config::run::RunConfig;
use cellwatch::sim::virtual_cell::camera_looking_at;
use cellwatch::vision::CameraModel;
use nalgebra::{Matrix3, Rotation3, Vector3};

use super::support::{cellwatch, scratch_dir};

const CAMERA_POSITION_MM: [f64; 3] = [0.0, -250.0, 800.0];
/// How long the board is held at each pose, s (10 frames at 10 fps).
const HOLD_S: f64 = 1.0;

/// A pose to present the board at: where its centre appears (shares of the image's width
/// and height), how far along that ray (mm), and its tilt from square on (about the board's
/// own x or y axis, deg).
struct Present {
    u: f64,
    v: f64,
    depth_mm: f64,
    about_x_deg: f64,
    about_y_deg: f64,
}

fn present(u: f64, v: f64, depth_mm: f64, about_x_deg: f64, about_y_deg: f64) -> Present {
    Present {
        u,
        v,
        depth_mm,
        about_x_deg,
        about_y_deg,
    }
}

/// The session's poses: the four corners tilted, the four edges tilted the other way, the
/// centre near, far and tilted four ways, and the corners again square on and farther.
fn poses() -> Vec<Present> {
    let mut p = vec![
        present(0.2, 0.25, 650.0, 25.0, 0.0),
        present(0.8, 0.25, 650.0, 0.0, -25.0),
        present(0.2, 0.75, 650.0, 0.0, 25.0),
        present(0.8, 0.75, 650.0, -25.0, 0.0),
        present(0.5, 0.25, 750.0, -20.0, 0.0),
        present(0.5, 0.75, 750.0, 20.0, 0.0),
        present(0.2, 0.5, 750.0, 0.0, 20.0),
        present(0.8, 0.5, 750.0, 0.0, -20.0),
        present(0.5, 0.5, 600.0, 0.0, 0.0),
        present(0.5, 0.5, 900.0, 0.0, 0.0),
    ];
    for (ax, ay) in [(30.0, 0.0), (-30.0, 0.0), (0.0, 30.0), (0.0, -30.0)] {
        p.push(present(0.5, 0.5, 750.0, ax, ay));
    }
    for (u, v) in [(0.25, 0.3), (0.75, 0.3), (0.25, 0.7), (0.75, 0.7)] {
        p.push(present(u, v, 850.0, 0.0, 0.0));
    }
    p
}

/// rigs.toml by `rig new`: the world rig and the calibration board (6 x 4 markers of 40 mm).
fn write_rigs(dir: &Path) {
    let rigs = dir.join("rigs.toml");
    for args in [
        &[
            "--name",
            "world",
            "grid",
            "--cols",
            "3",
            "--rows",
            "2",
            "--marker-mm",
            "60",
        ][..],
        &[
            "--name",
            "calib",
            "grid",
            "--cols",
            "6",
            "--rows",
            "4",
            "--marker-mm",
            "40",
        ][..],
    ] {
        let mut a = vec!["rig", "new", "--rigs", rigs.to_str().unwrap()];
        a.extend_from_slice(args);
        let out = cellwatch(&a);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// The run config (a 1280x720 camera given by its size: the default model, the truth) and a
/// scenario presenting the board at `poses` for HOLD_S each; the world rig is hidden.
fn write_cell(dir: &Path, poses: &[Present]) -> CameraModel {
    write_rigs(dir);
    std::fs::write(
        dir.join("run.toml"),
        "device_id = \"cal\"\nstate_dir = \"state\"\nrigs = \"rigs.toml\"\n\
         [camera]\nsource = \"sim:scenario.toml\"\nfps = 10.0\nwidth_px = 1280\nheight_px = 720\n\
         [world]\nboard = \"world\"\n\
         [[component]]\nname = \"calib\"\nboard = \"calib\"\n",
    )
    .unwrap();
    // The config reads its scenario: a still one first, to learn the camera.
    std::fs::write(dir.join("scenario.toml"), "fps = 10.0\n").unwrap();
    let camera = *RunConfig::from_file(&dir.join("run.toml"))
        .unwrap()
        .camera
        .model();
    let camera_from_room = camera_looking_at(Vector3::from(CAMERA_POSITION_MM), Vector3::zeros());
    let room_from_camera = camera_from_room.inverse();
    let axes = room_from_camera.rotation.to_rotation_matrix();
    let axes = axes.matrix();
    // Square on: the board's x along the image's, its y up the image, its face to the camera.
    let facing = Matrix3::from_columns(&[
        axes.column(0).into_owned(),
        -axes.column(1).into_owned(),
        -axes.column(2).into_owned(),
    ]);
    let placed: Vec<(Vector3<f64>, Rotation3<f64>)> = poses
        .iter()
        .map(|p| {
            let (u, v) = (p.u * camera.width_px as f64, p.v * camera.height_px as f64);
            let in_camera = Vector3::new(
                (u - camera.cx_px) / camera.fx_px * p.depth_mm,
                (v - camera.cy_px) / camera.fy_px * p.depth_mm,
                p.depth_mm,
            );
            let position = room_from_camera * nalgebra::Point3::from(in_camera);
            let tilt = Rotation3::from_euler_angles(
                p.about_x_deg.to_radians(),
                p.about_y_deg.to_radians(),
                0.0,
            );
            (
                position.coords,
                Rotation3::from_matrix_unchecked(facing) * tilt,
            )
        })
        .collect();
    let deg = |r: &Rotation3<f64>| {
        let a = r.scaled_axis() * 180.0 / std::f64::consts::PI;
        format!("[{:?}, {:?}, {:?}]", a.x, a.y, a.z)
    };
    let mm = |t: &Vector3<f64>| format!("[{:?}, {:?}, {:?}]", t.x, t.y, t.z);
    let mut text = format!(
        "fps = 10.0\nduration_s = {:?}\nsupersampling = 2\nnoise_sigma = 2.0\n\
         camera_position_mm = {}\ncamera_target_mm = [0.0, 0.0, 0.0]\n\
         [[hide]]\nrig = \"world\"\nfrom_s = 0.0\nto_s = 1000000.0\n\
         [[component]]\nrig = \"calib\"\ntranslation_mm = {}\nrotation_deg = {}\n",
        HOLD_S * poses.len() as f64,
        mm(&Vector3::from(CAMERA_POSITION_MM)),
        mm(&placed[0].0),
        deg(&placed[0].1)
    );
    // A move changes the pose it finds: the translation adds in room axes, the rotation
    // multiplies on the right (about the board's own origin).
    for (k, w) in placed.windows(2).enumerate() {
        let ((t0, r0), (t1, r1)) = (&w[0], &w[1]);
        text.push_str(&format!(
            "[[move]]\nat_s = {:?}\nrig = \"calib\"\ntranslation_mm = {}\nrotation_deg = {}\n",
            HOLD_S * (k + 1) as f64,
            mm(&(t1 - t0)),
            deg(&(r0.inverse() * r1))
        ));
    }
    std::fs::write(dir.join("scenario.toml"), text).unwrap();
    camera
}

/// `camera calibrate --live` of the cell in `dir`, board `calib`.
fn live_args(dir: &Path, images: &Path, out: &Path) -> Vec<String> {
    let p = |p: &Path| p.display().to_string();
    [
        "camera",
        "calibrate",
        "--live",
        "--config",
        &p(&dir.join("run.toml")),
        "--board",
        "calib",
        "--images",
        &p(images),
        "--out",
        &p(out),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn run_cellwatch(args: &[String]) -> std::process::Output {
    cellwatch(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

#[test]
fn a_live_session_on_a_rendered_camera_meets_its_targets_and_recovers_the_camera() {
    let dir = scratch_dir("camera_calibrate_live");
    let truth = write_cell(&dir, &poses());
    let (images, out) = (dir.join("views"), dir.join("camera.yaml"));
    let mut args = live_args(&dir, &images, &out);
    args.push("--json".into());
    let run = run_cellwatch(&args);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    let json: serde_json::Value = serde_json::from_slice(&run.stdout).expect("JSON");
    let live = &json["live"];
    println!("{live}\n{stderr}");
    assert_eq!(live["targets_met"], true, "{live}\n{stderr}");
    assert_eq!(live["ended"], "targets met");
    let views = live["views"].as_u64().unwrap() as usize;
    assert!(views >= 15, "{live}");
    // One view per pose at most: a board held still is taken once.
    assert!(views <= poses().len(), "{live}");
    let saved = std::fs::read_dir(&images).unwrap().count();
    assert_eq!(saved, views);
    assert_eq!(json["images"].as_u64().unwrap() as usize, views);
    assert!(stderr.contains("view 1 taken (view-001.png)"), "{stderr}");
    assert!(stderr.contains("still wanted"), "{stderr}");
    assert!(
        stderr.contains("coverage and precision targets met"),
        "{stderr}"
    );

    let estimate = cellwatch::store::camera_file::read(&out).unwrap();
    let focal_pct = ((estimate.fx_px - truth.fx_px) / truth.fx_px * 100.0).abs();
    let principal_px = (estimate.cx_px - truth.cx_px).hypot(estimate.cy_px - truth.cy_px);
    println!(
        "live: {views} views; fx {:.2} (truth {:.2}) px: {focal_pct:.3} %; principal point {principal_px:.2} px off",
        estimate.fx_px, truth.fx_px
    );
    assert!(focal_pct < 0.2, "{focal_pct} %");
    assert!(principal_px < 1.5, "{principal_px} px");

    // The views stay: the offline command on them gives the same camera.
    let again = dir.join("again.yaml");
    let offline = cellwatch(&[
        "camera",
        "calibrate",
        "--rigs",
        dir.join("rigs.toml").to_str().unwrap(),
        "--board",
        "calib",
        "--images",
        images.to_str().unwrap(),
        "--out",
        again.to_str().unwrap(),
    ]);
    assert!(
        offline.status.success(),
        "{}",
        String::from_utf8_lossy(&offline.stderr)
    );
    let again = cellwatch::store::camera_file::read(&again).unwrap();
    assert_eq!(again.fx_px, estimate.fx_px);
}

#[test]
fn a_live_session_that_ends_early_or_writes_into_old_views_is_refused() {
    let dir = scratch_dir("camera_calibrate_live_errors");
    let all = poses();
    // Three poses, then the scenario ends: 3 views, a calibration needs 4 (status 1).
    write_cell(&dir, &all[..3]);
    let (images, out) = (dir.join("views"), dir.join("camera.yaml"));
    let run = run_cellwatch(&live_args(&dir, &images, &out));
    let e = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{e}");
    assert!(
        e.contains("the live session ended (the source ended) with 3 views of board 'calib'")
            && e.contains("needs at least 4"),
        "{e}"
    );
    assert!(!out.exists());
    // The views it took are kept; a second session is refused the same directory (status 2).
    assert_eq!(std::fs::read_dir(&images).unwrap().count(), 3);
    let run = run_cellwatch(&live_args(&dir, &images, &out));
    let e = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{e}");
    assert!(e.contains("--images") && e.contains("not empty"), "{e}");
    // --live needs --config; --config conflicts with --rigs; a board the config lacks.
    let run = cellwatch(&[
        "camera",
        "calibrate",
        "--live",
        "--rigs",
        "r.toml",
        "--board",
        "calib",
        "--images",
        "v",
        "--out",
        "c.yaml",
    ]);
    assert_eq!(run.status.code(), Some(2));
    let fresh = dir.join("views2");
    let mut args = live_args(&dir, &fresh, &out);
    args[6] = "nope".into();
    let run = run_cellwatch(&args);
    let e = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{e}");
    assert!(
        e.contains("no board named 'nope'") && e.contains("calib"),
        "{e}"
    );
}
