//! Vision: camera files, rigs, rendered-image detection accuracy (corner rms and radial bias),
//! rig pose accuracy, the planar ambiguity, outlier markers and bad image files.

use cellwatch::geometry::{exp_so3, pose_from_parts, Pose};
use cellwatch::vision::detect::CornerRefinement;
use cellwatch::vision::dictionary::{DictionaryKind, MarkerPatterns};
use cellwatch::vision::render::{faces_camera, render, true_corners_px, RenderOptions, RigInScene};
use cellwatch::vision::{CameraModel, Distortion, FrameObservation, FramePipeline, Rig};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn camera_720p() -> CameraModel {
    CameraModel::new(
        1280,
        720,
        1100.0,
        1100.0,
        641.3,
        358.2,
        Distortion::from_slice(&[-0.12, 0.05, 0.0004, -0.0003, 0.0]).unwrap(),
    )
    .unwrap()
}

fn dict() -> DictionaryKind {
    DictionaryKind::from_name("DICT_6X6_250").unwrap()
}

/// camera_from_rig looking at the rig origin from `distance_mm`, tilted by up to `tilt_deg`.
fn random_pose(rng: &mut ChaCha8Rng, distance_mm: f64, tilt_deg: f64, shift_mm: f64) -> Pose {
    let tilt = Vector3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 0.0)
        * tilt_deg.to_radians();
    let spin = rng.gen_range(-0.5..0.5);
    // Rig facing the camera: rig z towards the camera means camera_from_rig rotates z to -z.
    let facing = exp_so3(&Vector3::new(std::f64::consts::PI, 0.0, 0.0));
    let r = facing * exp_so3(&tilt) * exp_so3(&Vector3::new(0.0, 0.0, spin));
    let t = Vector3::new(
        rng.gen_range(-1.0..1.0) * shift_mm,
        rng.gen_range(-1.0..1.0) * shift_mm * 0.6,
        distance_mm,
    );
    pose_from_parts(&r, &t)
}

struct CornerStats {
    errors: Vec<f64>,
    radial: Vec<f64>,
}

/// Detection error of every visible marker against the exact projected corners.
fn corner_errors(
    camera: &CameraModel,
    rigs: &[(Rig, Pose)],
    det: &FrameObservation,
    stats: &mut CornerStats,
) -> usize {
    let mut matched = 0;
    for (rig, pose) in rigs {
        for (k, (id, truth)) in true_corners_px(camera, rig, pose).into_iter().enumerate() {
            let Some(truth) = truth else { continue };
            if !faces_camera(rig, k, pose) {
                continue;
            }
            let Some(d) = det
                .markers
                .iter()
                .find(|m| m.id == id && m.dictionary == rig.dictionary)
            else {
                continue;
            };
            matched += 1;
            let centre = [
                truth.iter().map(|c| c[0]).sum::<f64>() / 4.0,
                truth.iter().map(|c| c[1]).sum::<f64>() / 4.0,
            ];
            for (got, want) in d.corners_px.iter().zip(&truth) {
                let e = [got[0] - want[0], got[1] - want[1]];
                let r = [want[0] - centre[0], want[1] - centre[1]];
                let rn = (r[0] * r[0] + r[1] * r[1]).sqrt();
                stats.errors.push((e[0] * e[0] + e[1] * e[1]).sqrt());
                stats.radial.push((e[0] * r[0] + e[1] * r[1]) / rn);
            }
        }
    }
    matched
}

fn render_scene(
    camera: &CameraModel,
    rigs: &[(Rig, Pose)],
    options: &RenderOptions,
) -> cellwatch::vision::GreyImage {
    let list: Vec<Rig> = rigs.iter().map(|(r, _)| r.clone()).collect();
    let patterns = MarkerPatterns::for_markers(cellwatch::vision::rig::marker_keys(&list)).unwrap();
    let scene: Vec<RigInScene> = rigs
        .iter()
        .map(|(r, p)| RigInScene {
            rig: r,
            camera_from_rig: *p,
        })
        .collect();
    render(camera, &scene, &patterns, options).unwrap()
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// camera_from_rig of the world grid (left), the cube (middle) and the 3-D board (right) of
/// the corner tests, drawn from `rng`.
fn three_rig_poses(rng: &mut ChaCha8Rng) -> [Pose; 3] {
    let mut p_world = random_pose(rng, 1200.0, 25.0, 150.0);
    p_world.translation.vector.x -= 250.0;
    // Seen along a body diagonal: three faces at about 55 deg, none grazing.
    let diag = exp_so3(&(Vector3::new(1.0, -1.0, 0.0).normalize() * (1.0f64 / 3f64.sqrt()).acos()));
    let mut p_cube =
        random_pose(rng, 900.0, 15.0, 50.0) * pose_from_parts(&diag, &Vector3::zeros());
    p_cube.translation.vector.x += 150.0;
    let mut p_b3 = random_pose(rng, 1000.0, 25.0, 50.0);
    p_b3.translation.vector.x += 420.0;
    p_b3.translation.vector.y += 80.0;
    [p_world, p_cube, p_b3]
}

#[test]
fn rendered_corners_are_accurate_and_unbiased() {
    let camera = camera_720p();
    let world = Rig::planar_grid("world", dict(), 2, 2, 70.0, 20.0, 0).unwrap();
    let cube = Rig::cube("cube", dict(), 110.0, 70.0, 10).unwrap();
    let board3d = Rig::gridboard_3d("board3d", dict(), 20).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut stats = CornerStats {
        errors: vec![],
        radial: vec![],
    };
    let all = [world.clone(), cube.clone(), board3d.clone()];
    let mut pipeline = FramePipeline::new(camera, &all).unwrap();
    // OpenCV's own sub-pixel refinement on the same frames, for comparison.
    let mut subpix = FramePipeline::new(camera, &all).unwrap();
    subpix.set_refinement(CornerRefinement::OpenCvSubpix);
    let mut subpix_stats = CornerStats {
        errors: vec![],
        radial: vec![],
    };
    for frame in 0..3 {
        let [p_world, p_cube, p_b3] = three_rig_poses(&mut rng);
        let rigs = vec![
            (world.clone(), p_world),
            (cube.clone(), p_cube),
            (board3d.clone(), p_b3),
        ];
        let options = RenderOptions {
            seed: frame,
            ..RenderOptions::default()
        };
        let img = render_scene(&camera, &rigs, &options);
        let matched = corner_errors(&camera, &rigs, pipeline.process(&img).unwrap(), &mut stats);
        corner_errors(
            &camera,
            &rigs,
            subpix.process(&img).unwrap(),
            &mut subpix_stats,
        );
        assert!(
            matched >= 8,
            "frame {frame}: only {matched} markers matched"
        );
    }
    let (rms_px, bias_px) = (
        rms(&stats.errors),
        stats.radial.iter().sum::<f64>() / stats.radial.len() as f64,
    );
    eprintln!(
        "corner error rms {rms_px:.4} px, mean radial bias {bias_px:+.4} px over {} corners",
        stats.errors.len()
    );
    let (sub_rms, sub_bias) = (
        rms(&subpix_stats.errors),
        subpix_stats.radial.iter().sum::<f64>() / subpix_stats.radial.len() as f64,
    );
    eprintln!(
        "OpenCV CORNER_REFINE_SUBPIX on the same frames: rms {sub_rms:.4} px, mean radial bias {sub_bias:+.4} px"
    );
    assert!(rms_px <= 0.12, "corner rms {rms_px}");
    assert!(bias_px.abs() <= 0.03, "radial bias {bias_px}");
    // The reason for the edge fit: SUBPIX pulls corners inwards (negative radial bias).
    assert!(
        sub_bias < bias_px - 0.05,
        "SUBPIX bias {sub_bias}, edge fit {bias_px}"
    );
}

#[test]
fn a_12_mp_frame_searched_at_a_quarter_finds_the_same_markers_as_accurately() {
    // The scene of `rendered_corners_are_accurate_and_unbiased` through a 4608x2592 camera of
    // the same field of view (3.6 times the focal length): detection on the 1152x648 copy,
    // the edge fit on the full frame, against the search at full resolution.
    use cellwatch::vision::detect::Decimation;
    let scale = 4608.0 / 1280.0;
    let c720 = camera_720p();
    let camera = CameraModel::new(
        4608,
        2592,
        c720.fx_px * scale,
        c720.fy_px * scale,
        (c720.cx_px + 0.5) * scale - 0.5,
        (c720.cy_px + 0.5) * scale - 0.5,
        c720.distortion,
    )
    .unwrap();
    let world = Rig::planar_grid("world", dict(), 2, 2, 70.0, 20.0, 0).unwrap();
    let cube = Rig::cube("cube", dict(), 110.0, 70.0, 10).unwrap();
    let board3d = Rig::gridboard_3d("board3d", dict(), 20).unwrap();
    let all = [world.clone(), cube.clone(), board3d.clone()];
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let [p_world, p_cube, p_b3] = three_rig_poses(&mut rng);
    let rigs = vec![(world, p_world), (cube, p_cube), (board3d, p_b3)];
    let options = RenderOptions {
        supersampling: 2,
        // The 720p optics' blur, in this sensor's pixels.
        blur_sigma_px: RenderOptions::default().blur_sigma_px * scale,
        ..RenderOptions::default()
    };
    let img = render_scene(&camera, &rigs, &options);
    let mut results = Vec::new();
    for decimation in [Decimation::Off, Decimation::Auto] {
        let mut pipeline = FramePipeline::new(camera, &all).unwrap();
        pipeline.detector_mut().set_decimation(decimation);
        let mut stats = CornerStats {
            errors: vec![],
            radial: vec![],
        };
        let matched = corner_errors(&camera, &rigs, pipeline.process(&img).unwrap(), &mut stats);
        let markers = &pipeline.detections().markers;
        let refined = markers.iter().filter(|m| m.refined).count();
        assert!(markers.len() >= matched);
        let rms_px = rms(&stats.errors);
        eprintln!(
            "4608x2592, search {decimation:?} (factor {}): {} markers detected, {matched} matched, {refined} refined, corner rms {rms_px:.4} px",
            decimation.factor_for(4608),
            markers.len()
        );
        results.push((matched, refined, rms_px));
    }
    let ((full_matched, _, full_rms), (quarter_matched, quarter_refined, quarter_rms)) =
        (results[0], results[1]);
    assert_eq!(Decimation::Auto.factor_for(4608), 4);
    assert!(
        full_matched >= 8,
        "{full_matched} markers at full resolution"
    );
    assert_eq!(quarter_matched, full_matched, "the same markers");
    assert_eq!(
        quarter_refined, quarter_matched,
        "every marker's corners from the edge fit"
    );
    assert!(
        quarter_rms <= 1.05 * full_rms + 0.005,
        "corner rms {quarter_rms} px searched at a quarter, {full_rms} px at full resolution"
    );
}

/// Position (mm) of the camera in the rig frame and rotation error (deg) between two poses.
fn pose_errors(est: &Pose, truth: &Pose) -> (f64, f64) {
    let pos = (est.inverse().translation.vector - truth.inverse().translation.vector).norm();
    let rot = (est.rotation.inverse() * truth.rotation)
        .angle()
        .to_degrees();
    (pos, rot)
}

#[test]
fn world_rig_pose_at_1200_mm_is_within_a_millimetre() {
    let camera = camera_720p();
    let world = Rig::planar_grid("world", dict(), 2, 2, 70.0, 20.0, 0).unwrap();
    let mut pipeline = FramePipeline::new(camera, std::slice::from_ref(&world)).unwrap();
    let mut subpix = FramePipeline::new(camera, std::slice::from_ref(&world)).unwrap();
    subpix.set_refinement(CornerRefinement::OpenCvSubpix);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut pos, mut rot, mut pos_subpix) = (vec![], vec![], vec![]);
    for frame in 0..6 {
        let truth = random_pose(&mut rng, 1200.0, 30.0, 250.0);
        let img = render_scene(
            &camera,
            &[(world.clone(), truth)],
            &RenderOptions {
                seed: 100 + frame,
                ..RenderOptions::default()
            },
        );
        let poses = &pipeline.process(&img).unwrap().poses;
        assert_eq!(poses.len(), 1, "frame {frame}: world rig not found");
        let p = &poses[0];
        assert_eq!(p.markers_used.len(), 4);
        let (e_pos, e_rot) = pose_errors(&p.camera_from_rig, &truth);
        eprintln!("frame {frame}: camera position error {e_pos:.3} mm, rotation {e_rot:.4} deg, rms {:.3} px, ratio {:.1}, ambiguous {}", p.rms_px, p.ambiguity_ratio, p.ambiguous);
        pos.push(e_pos);
        rot.push(e_rot);
        if let Some(p) = subpix.process(&img).unwrap().poses.first() {
            pos_subpix.push(pose_errors(&p.camera_from_rig, &truth).0);
        }
    }
    let (mp, mr) = (median(pos), median(rot));
    let mp_subpix = median(pos_subpix);
    eprintln!("median camera position error {mp:.3} mm, rotation {mr:.4} deg (OpenCV SUBPIX corners: {mp_subpix:.3} mm)");
    assert!(mp < mp_subpix, "edge-fit corners should beat SUBPIX");
    assert!(mp <= 1.0, "median position error {mp} mm");
    assert!(mr <= 0.1, "median rotation error {mr} deg");
}

#[test]
fn fronto_parallel_single_marker_is_never_silently_mirrored() {
    let camera = camera_720p();
    let rig = Rig::planar_grid("one", dict(), 1, 1, 70.0, 0.0, 5).unwrap();
    let mut pipeline = FramePipeline::new(camera, std::slice::from_ref(&rig)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut flagged = 0;
    for frame in 0..8 {
        // Fronto-parallel to within a few degrees at 0.6 to 1.2 m; the last two far and small
        // (25 px), where the two planar solutions are hard to tell apart.
        let distance_mm = if frame < 6 {
            rng.gen_range(600.0..1200.0)
        } else {
            3000.0
        };
        let truth = random_pose(
            &mut rng,
            distance_mm,
            [0.0, 1.0, 2.0, 4.0, 6.0, 8.0, 12.0, 20.0][frame as usize],
            100.0,
        );
        let img = render_scene(
            &camera,
            &[(rig.clone(), truth)],
            &RenderOptions {
                seed: 200 + frame,
                ..RenderOptions::default()
            },
        );
        let poses = &pipeline.process(&img).unwrap().poses;
        assert_eq!(poses.len(), 1);
        let p = &poses[0];
        let (_, e_rot) = pose_errors(&p.camera_from_rig, &truth);
        // The mirrored solution tilts the other way: several degrees off. Returning it (or
        // anything not clearly right) must come with ambiguous = true.
        if e_rot > 1.0 {
            assert!(
                p.ambiguous,
                "frame {frame}: pose {e_rot:.2} deg off without the ambiguity flag (ratio {})",
                p.ambiguity_ratio
            );
        }
        if p.ambiguous {
            flagged += 1;
            assert!(p.alternative.is_some());
        }
        eprintln!(
            "frame {frame}: rotation error {e_rot:.3} deg, ratio {:.2}, ambiguous {}",
            p.ambiguity_ratio, p.ambiguous
        );
    }
    eprintln!("{flagged} of 8 frames reported ambiguous");

    // A clearly tilted single marker is not ambiguous and is right.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut truth = random_pose(&mut rng, 500.0, 0.0, 0.0);
    truth.rotation *= nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(0.7, 0.3, 0.0));
    let img = render_scene(&camera, &[(rig.clone(), truth)], &RenderOptions::default());
    let p = &pipeline.process(&img).unwrap().poses[0];
    let (e_pos, e_rot) = pose_errors(&p.camera_from_rig, &truth);
    eprintln!(
        "tilted: {e_pos:.3} mm {e_rot:.3} deg ratio {:.1} ambiguous {}",
        p.ambiguity_ratio, p.ambiguous
    );
    assert!(
        !p.ambiguous && e_rot < 0.5,
        "tilted marker: {e_rot} deg, ambiguous {}",
        p.ambiguous
    );
}

#[test]
fn a_marker_that_disagrees_with_its_rig_is_rejected() {
    let camera = camera_720p();
    let world = Rig::planar_grid("world", dict(), 3, 2, 70.0, 20.0, 0).unwrap();
    let mut pipeline = FramePipeline::new(camera, std::slice::from_ref(&world)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let truth = random_pose(&mut rng, 1000.0, 20.0, 100.0);
    let img = render_scene(
        &camera,
        &[(world.clone(), truth)],
        &RenderOptions::default(),
    );
    pipeline.process(&img).unwrap();
    let mut det = pipeline.detections().clone();
    assert_eq!(det.markers.len(), 6);
    // Marker 4 was moved on the rig by about 5 px in the image.
    let bad = det.markers.iter_mut().find(|m| m.id == 4).unwrap();
    for c in bad.corners_px.iter_mut() {
        c[0] += 5.0;
        c[1] -= 2.0;
    }
    let p = &pipeline.estimator().estimate(pipeline.rigs(), &det)[0];
    assert_eq!(p.markers_rejected.as_slice(), &[4]);
    assert_eq!(p.markers_used.len(), 5);
    let (e_pos, _) = pose_errors(&p.camera_from_rig, &truth);
    assert!(
        e_pos < 2.0 && p.rms_px < 0.1,
        "pose after rejection: {e_pos} mm, rms {} px",
        p.rms_px
    );
}

#[test]
fn more_markers_than_capacity_are_counted_not_a_panic() {
    let camera =
        CameraModel::new(1920, 1080, 900.0, 900.0, 960.0, 540.0, Distortion::none()).unwrap();
    let big = Rig::planar_grid("big", dict(), 12, 6, 30.0, 16.0, 0).unwrap();
    let truth = pose_from_parts(
        &exp_so3(&Vector3::new(std::f64::consts::PI, 0.0, 0.0)),
        &Vector3::new(0.0, 0.0, 520.0),
    );
    let img = render_scene(
        &camera,
        &[(big.clone(), truth)],
        &RenderOptions {
            noise_sigma: 1.0,
            ..RenderOptions::default()
        },
    );
    let mut pipeline = FramePipeline::new(camera, &[big]).unwrap();
    let det = pipeline.process(&img).unwrap();
    assert_eq!(det.markers.len(), cellwatch::vision::MAX_MARKERS);
    assert!(
        det.dropped >= 4,
        "72 markers, {} kept, {} dropped",
        det.markers.len(),
        det.dropped
    );
}

#[test]
fn camera_model_projects_as_opencv_project_points_for_every_distortion_model() {
    use cellwatch::vision::pose::opencv_project_points;
    // k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tau_x tau_y: each group large enough to move pixels.
    let all = [
        -0.12, 0.05, 0.0004, -0.0003, 0.01, 0.002, -0.001, 0.0005, 0.0012, -0.0008, 0.0006, 0.0009,
        0.01, -0.02,
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    // Across the image and somewhat beyond it (its corners are at about (0.58, 0.33) in
    // normalised coordinates), 0.3 to 3 m away.
    let points: Vec<Vector3<f64>> = (0..400)
        .map(|_| {
            let z = rng.gen_range(300.0..3000.0);
            Vector3::new(
                rng.gen_range(-0.7..0.7) * z,
                rng.gen_range(-0.45..0.45) * z,
                z,
            )
        })
        .collect();
    let camera = |n: usize| {
        CameraModel::new(
            1280,
            720,
            1100.0,
            1080.0,
            641.3,
            358.2,
            Distortion::from_slice(&all[..n]).unwrap(),
        )
        .unwrap()
    };
    // The first model is compared with no distortion at all.
    let mut previous = CameraModel {
        distortion: Distortion::none(),
        ..camera(4)
    };
    for n in [4, 5, 8, 12, 14] {
        let model = camera(n);
        let opencv = opencv_project_points(&model, &points).unwrap();
        let (mut worst, mut moved) = (0.0f64, 0.0f64);
        for (p, q) in points.iter().zip(&opencv) {
            let m = model.project(p).unwrap();
            worst = worst.max((m.x - q[0]).hypot(m.y - q[1]));
            let before = previous.project(p).unwrap();
            moved = moved.max((m.x - before.x).hypot(m.y - before.y));
        }
        eprintln!(
            "{n} coefficients: largest difference from projectPoints {worst:.2e} px; the added coefficients move pixels by up to {moved:.2} px"
        );
        assert!(
            worst < 1e-9,
            "{n} coefficients: {worst:e} px from projectPoints"
        );
        // The comparison covers the coefficients this model adds: they matter here.
        assert!(moved > 0.05, "{n}: {moved} px");
        previous = model;
    }
}
