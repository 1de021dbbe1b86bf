//! Cost of the vision hot path on rendered frames (1280x720 and 1920x1080) showing a world rig,
//! a cube rig and three component rigs: OpenCV's bare `detectMarkers` (CORNER_REFINE_NONE)
//! against the full per-frame work of the frame pipeline (`FramePipeline::process`: size check,
//! detection, edge-line corner refinement, every rig's pose and the corner correspondences).
//! The refinement and poses must add less than 25 %.

use criterion::{black_box, criterion_group, criterion_main, Criterion};

use cellwatch::geometry::{exp_so3, pose_from_parts, Pose};
use cellwatch::vision::corners::refine_corners;
use cellwatch::vision::detect::CornerRefinement;
use cellwatch::vision::dictionary::{DictionaryKind, MarkerPatterns};
use cellwatch::vision::{
    render, CameraModel, Distortion, FramePipeline, GreyImage, RenderOptions, Rig, RigInScene,
};
use nalgebra::Vector3;

fn pose(tilt: [f64; 3], t: [f64; 3]) -> Pose {
    let facing = exp_so3(&Vector3::new(std::f64::consts::PI, 0.0, 0.0));
    pose_from_parts(
        &(facing * exp_so3(&Vector3::new(tilt[0], tilt[1], tilt[2]))),
        &Vector3::new(t[0], t[1], t[2]),
    )
}

fn scene(width: u32, height: u32) -> (CameraModel, Vec<Rig>, GreyImage) {
    let d = DictionaryKind::from_name("DICT_6X6_250").unwrap();
    let f = 1100.0 * width as f64 / 1280.0;
    let camera = CameraModel::new(
        width,
        height,
        f,
        f,
        width as f64 / 2.0,
        height as f64 / 2.0,
        Distortion::from_slice(&[-0.12, 0.05, 0.0, 0.0, 0.0]).unwrap(),
    )
    .unwrap();
    let rigs = vec![
        Rig::planar_grid("world", d, 2, 2, 70.0, 20.0, 0).unwrap(),
        Rig::cube("tool", d, 110.0, 70.0, 10).unwrap(),
        Rig::gridboard_3d("fixture-a", d, 20).unwrap(),
        Rig::planar_grid("fixture-b", d, 2, 1, 60.0, 15.0, 30).unwrap(),
        Rig::planar_grid("fixture-c", d, 1, 1, 80.0, 0.0, 40).unwrap(),
    ];
    let diag = exp_so3(&(Vector3::new(1.0, -1.0, 0.0).normalize() * (1.0f64 / 3f64.sqrt()).acos()));
    let poses = [
        pose([0.2, -0.1, 0.1], [-300.0, 120.0, 1200.0]),
        pose([0.1, 0.1, 0.3], [0.0, 0.0, 900.0]) * pose_from_parts(&diag, &Vector3::zeros()),
        pose([-0.1, 0.2, -0.2], [330.0, 80.0, 1100.0]),
        pose([0.3, 0.0, 0.0], [-250.0, -170.0, 1000.0]),
        pose([0.0, -0.3, 0.4], [250.0, -170.0, 1000.0]),
    ];
    let patterns = MarkerPatterns::for_markers(cellwatch::vision::rig::marker_keys(&rigs)).unwrap();
    let items: Vec<RigInScene> = rigs
        .iter()
        .zip(poses)
        .map(|(r, p)| RigInScene {
            rig: r,
            camera_from_rig: p,
        })
        .collect();
    let img = render(&camera, &items, &patterns, &RenderOptions::default()).unwrap();
    (camera, rigs, img)
}

fn bench(c: &mut Criterion) {
    for (w, h) in [(1280u32, 720u32), (1920, 1080)] {
        let (camera, rigs, img) = scene(w, h);
        let mut pipeline = FramePipeline::new(camera, &rigs).unwrap();
        let observation = pipeline.process(&img).unwrap();
        eprintln!(
            "{w}x{h}: {} markers, {} rig poses, {} correspondences",
            observation.markers.len(),
            observation.poses.len(),
            observation.correspondences.len()
        );
        let det = pipeline.detections().clone();
        let mut group = c.benchmark_group(format!("vision_{w}x{h}"));
        group.sample_size(30);
        group.bench_function("opencv_detect_markers", |b| {
            b.iter(|| {
                black_box(
                    pipeline
                        .detector_mut()
                        .detect_opencv_only(black_box(&img))
                        .unwrap(),
                )
            })
        });
        group.bench_function("detect_and_refine", |b| {
            b.iter(|| black_box(pipeline.detector_mut().detect(black_box(&img)).unwrap()))
        });
        // The refinement alone on the detector's raw corners: pure CPU, the steadiest number on
        // a loaded machine.
        pipeline.set_refinement(CornerRefinement::None);
        let raw = pipeline.detector_mut().detect(&img).unwrap();
        pipeline.set_refinement(CornerRefinement::EdgeLines);
        group.bench_function("edge_refinement_only", |b| {
            b.iter(|| {
                for m in &raw.markers {
                    black_box(refine_corners(
                        &img,
                        &m.corners_px,
                        m.dictionary.cells(),
                        Some(&camera),
                    ));
                }
            })
        });
        // Exactly the work added to a bare detection: refining the raw corners, then every
        // rig's pose. Single-threaded pure CPU, so it is the steadiest measure of the overhead
        // on a loaded machine (the end-to-end pair below is shown too).
        group.bench_function("added_refinement_and_poses", |b| {
            b.iter(|| {
                let mut refined = raw.clone();
                for m in refined.markers.iter_mut() {
                    if let Some(c) =
                        refine_corners(&img, &m.corners_px, m.dictionary.cells(), Some(&camera))
                    {
                        m.corners_px = c;
                    }
                }
                black_box(pipeline.estimator().estimate(&rigs, &refined))
            })
        });
        group.bench_function("rig_poses_only", |b| {
            b.iter(|| black_box(pipeline.estimator().estimate(&rigs, black_box(&det))))
        });
        // The whole per-frame work, as every consumer runs it.
        group.bench_function("detect_refine_and_rig_poses", |b| {
            b.iter(|| black_box(pipeline.process(black_box(&img)).unwrap().poses.len()))
        });
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
