//! The monitor's accuracy against the camera's resolution: the demo cell (demo/run.toml and its
//! scenario, the static part before its push at 6 s) seen by cameras of more pixels with the
//! same field of view, the same sensor noise (grey levels) and the same blur in px.
//!
//! Each frame goes through the appliance's own steady-state path
//! (`FramePipeline::process_tracked`); each component's view is its world_from_component
//! (camera_from_world⁻¹ · camera_from_component), compared with the scenario's truth. Printed
//! per size and component: the views, the spread of one view (std over the frames: what the
//! drift filter averages and its thresholds must clear), the mean error (what averaging does
//! not remove), both for position (mm) and rotation (deg), and the predicted one-view position
//! std of the rig in the camera frame (`vision::uncertainty::pose_sigma`, median).
//!
//! ```text
//! cargo run --release --example resolution_accuracy [-- FRAMES [WxH,WxH,...]]
//! ```
//!
//! FRAMES defaults to 24 (at most 60: the push comes at frame 60); sizes default to
//! 1280x720,4608x2592. A 12 MP frame takes a few seconds to render; frames render on every
//! core.

use std::path::Path;
use std::time::Instant;

use cellwatch::config::run::RunConfig;
use cellwatch::geometry::Pose;
use cellwatch::sim::scenario::{Scenario, ScenarioRenderer};
use cellwatch::vision::uncertainty::pose_sigma;
use cellwatch::vision::{FramePipeline, GreyImage};
use nalgebra::Vector3;

/// The demo scenario's push of fixture-a comes at 6 s, frame 60 at 10 fps.
const STATIC_FRAMES: usize = 60;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let frames: usize = match args.first() {
        Some(a) => match a.parse() {
            Ok(n) if (2..=STATIC_FRAMES).contains(&n) => n,
            _ => fail(&format!("FRAMES '{a}': a whole number 2..={STATIC_FRAMES}")),
        },
        None => 24,
    };
    let sizes: Vec<(u32, u32)> = args
        .get(1)
        .map_or("1280x720,4608x2592", String::as_str)
        .split(',')
        .map(|s| parse_size(s).unwrap_or_else(|| fail(&format!("size '{s}': WxH, px"))))
        .collect();
    println!(
        "{:<10} {:<10} {:>5} {:>11} {:>10} {:>12} {:>11} {:>14}",
        "frame", "component", "views", "std mm", "mean mm", "std deg", "mean deg", "predicted mm"
    );
    for size in sizes {
        measure(size, frames);
    }
}

fn fail(message: &str) -> ! {
    eprintln!("resolution_accuracy: {message}");
    std::process::exit(2)
}

fn parse_size(s: &str) -> Option<(u32, u32)> {
    let (w, h) = s.trim().split_once('x')?;
    Some((w.parse().ok()?, h.parse().ok()?))
}

/// The demo config with its camera at `width_px` x `height_px` (demo/run.toml's intrinsics
/// scale with the size: the same field of view).
fn demo_config(width_px: u32, height_px: u32) -> (RunConfig, String) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("demo/run.toml");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| fail(&format!("{e}")));
    let demo_size = "width_px = 1280\nheight_px = 720\n";
    if !text.contains(demo_size) {
        fail("demo/run.toml's camera size is no longer 1280x720 where this looks for it");
    }
    let text = text.replace(
        demo_size,
        &format!("width_px = {width_px}\nheight_px = {height_px}\n"),
    );
    let config = RunConfig::from_toml_str(&text, &path).unwrap_or_else(|e| fail(&format!("{e}")));
    let scenario_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("demo/scenario.toml");
    let scenario =
        std::fs::read_to_string(&scenario_path).unwrap_or_else(|e| fail(&format!("{e}")));
    (config, scenario)
}

/// Renders `count` frames on every core, in order.
fn render_frames(renderer: &ScenarioRenderer, count: usize) -> Vec<GreyImage> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut frames: Vec<Option<GreyImage>> = (0..count).map(|_| None).collect();
    std::thread::scope(|scope| {
        for (t, chunk) in frames.chunks_mut(count.div_ceil(threads)).enumerate() {
            let first = t * count.div_ceil(threads);
            scope.spawn(move || {
                for (i, slot) in chunk.iter_mut().enumerate() {
                    let image = renderer
                        .render((first + i) as u64)
                        .unwrap_or_else(|e| fail(&format!("render: {e}")));
                    *slot = Some(image);
                }
            });
        }
    });
    frames.into_iter().map(|f| f.expect("rendered")).collect()
}

/// One component's views: error of position (mm, in the world frame) and rotation (a small
/// rotation vector, deg) against the truth, and the predicted position std (mm).
#[derive(Default)]
struct Errors {
    position_mm: Vec<Vector3<f64>>,
    rotation_deg: Vec<Vector3<f64>>,
    predicted_mm: Vec<f64>,
}

fn measure((width_px, height_px): (u32, u32), frames: usize) {
    let (config, scenario_text) = demo_config(width_px, height_px);
    let names: Vec<&str> = config.rig_list().iter().map(|r| r.name.as_str()).collect();
    let scenario = Scenario::from_toml_str(&scenario_text, "demo/scenario.toml", &names)
        .unwrap_or_else(|e| fail(&format!("{e}")));
    let renderer = ScenarioRenderer::new(
        scenario,
        *config.camera.model(),
        &config.rig_list()[config.world_rig],
        config.rig_list(),
    )
    .unwrap_or_else(|e| fail(&format!("{e}")));
    let started = Instant::now();
    let images = render_frames(&renderer, frames);
    eprintln!(
        "{width_px}x{height_px}: {frames} frames rendered in {:.1} s",
        started.elapsed().as_secs_f64()
    );

    let mut pipeline = FramePipeline::new(*config.camera.model(), config.rig_list())
        .unwrap_or_else(|e| fail(&format!("{e}")));
    let camera = *config.camera.model();
    let mut errors: Vec<Errors> = config
        .components
        .iter()
        .map(|_| Errors::default())
        .collect();
    for (index, image) in images.iter().enumerate() {
        let truth = renderer.scenario().at(renderer.time_of(index as u64));
        let observation = pipeline
            .process_tracked(image)
            .unwrap_or_else(|e| fail(&format!("frame {index}: {e}")));
        let Some(world) = observation.pose_of(config.world_rig) else {
            continue;
        };
        let camera_from_world = world.camera_from_rig;
        for (k, component) in config.components.iter().enumerate() {
            let Some(view) = observation.pose_of(component.rig_index) else {
                continue;
            };
            let world_from_component: Pose = camera_from_world.inverse() * view.camera_from_rig;
            let true_pose = truth.world_from_component[k];
            let error = true_pose.inverse() * world_from_component;
            errors[k]
                .position_mm
                .push(world_from_component.translation.vector - true_pose.translation.vector);
            errors[k]
                .rotation_deg
                .push(error.rotation.scaled_axis().map(f64::to_degrees));
            if let Some(sigma) = pose_sigma(
                &camera,
                &view.camera_from_rig,
                observation.correspondences_of(component.rig_index),
                view.rms_px,
            ) {
                errors[k].predicted_mm.push(sigma.position_mm);
            }
        }
    }
    for (component, e) in config.components.iter().zip(&errors) {
        let (std_mm, mean_mm) = spread(&e.position_mm);
        let (std_deg, mean_deg) = spread(&e.rotation_deg);
        println!(
            "{:<10} {:<10} {:>5} {:>11.4} {:>10.4} {:>12.5} {:>11.5} {:>14.4}",
            format!("{width_px}x{height_px}"),
            component.spec.name,
            e.position_mm.len(),
            std_mm,
            mean_mm,
            std_deg,
            mean_deg,
            median(&e.predicted_mm)
        );
    }
}

/// The rms distance of the vectors from their mean (the spread of one view) and the length of
/// the mean (its error against the truth).
fn spread(values: &[Vector3<f64>]) -> (f64, f64) {
    if values.len() < 2 {
        return (f64::NAN, f64::NAN);
    }
    let mean: Vector3<f64> = values.iter().sum::<Vector3<f64>>() / values.len() as f64;
    let sum_sq: f64 = values.iter().map(|v| (v - mean).norm_squared()).sum();
    ((sum_sq / (values.len() - 1) as f64).sqrt(), mean.norm())
}

fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    sorted[sorted.len() / 2]
}
