//! The appliance's steady-state frame loop against a full-frame detection, on the demo cell
//! (demo/run.toml: 1280x720, the world rig and three components, rendered by the `sim:`
//! scenario with its sensor noise, so every frame differs as a camera's would).
//!
//! - `full_frame_detect_markers`: OpenCV's bare `detectMarkers` over the whole frame, every
//!   dictionary (the floor of any full-frame path: no refinement, no poses);
//! - `full_frame_loop`: what the loop cost before tracking: `FramePipeline::process` (full
//!   detection, edge-line refinement, poses) plus the monitor's step;
//! - `steady_state_loop`: what `cellwatch run` does per frame in a static cell, its own
//!   per-frame work `app::run::FrameWork::frame`: `FramePipeline::process_tracked` (tracked
//!   markers, a full detection every `DEFAULT_FULL_DETECTION_EVERY` frames, which the mean
//!   includes), the views' checks, the monitor's step and the appliance's bookkeeping (no
//!   broker: nothing is published).
//!
//! The goal is `steady_state_loop` at least 3x faster than `full_frame_detect_markers`. fps on
//! one core: `taskset -c 0 cargo bench --bench monitor`, then 1000 / median ms.

use criterion::{black_box, criterion_group, criterion_main, Criterion};

use cellwatch::app::appliance::Appliance;
use cellwatch::app::run::{appliance_options, open_source, FrameWork};
use cellwatch::appliance::Now;
use cellwatch::config::run::RunConfig;
use cellwatch::geometry::Pose;
use cellwatch::monitor::{ComponentSpec, Monitor, MonitorOptions, View};
use cellwatch::vision::{FramePipeline, GreyImage};

/// Frames of the demo scenario before its push (the cell is static in them).
const FRAMES: usize = 20;

struct Cell {
    config: RunConfig,
    frames: Vec<GreyImage>,
}

fn demo_cell() -> Cell {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("demo/run.toml");
    let config = RunConfig::from_file(&path).expect("demo/run.toml");
    let mut source = open_source(&config, &Default::default()).expect("the demo scenario");
    let frames = (0..FRAMES)
        .map(|_| source.next_frame().unwrap().unwrap().image.clone())
        .collect();
    Cell { config, frames }
}

/// The loop before tracking: a full-frame detection per frame, then the monitor's step.
struct Loop {
    pipeline: FramePipeline,
    monitor: Monitor,
    world_rig: usize,
    component_rigs: Vec<usize>,
    views: Vec<Option<Pose>>,
    now_s: f64,
}

impl Loop {
    fn new(cell: &Cell) -> Loop {
        let c = &cell.config;
        let specs: Vec<ComponentSpec> = c.components.iter().map(|k| k.spec.clone()).collect();
        Loop {
            pipeline: FramePipeline::new(*c.camera.model(), c.rig_list()).unwrap(),
            monitor: Monitor::new(MonitorOptions::default(), specs, None).unwrap(),
            world_rig: c.world_rig,
            component_rigs: c.components.iter().map(|k| k.rig_index).collect(),
            views: vec![None; c.components.len()],
            now_s: 0.0,
        }
    }

    fn frame(&mut self, image: &GreyImage) -> usize {
        let obs = self.pipeline.process(image).unwrap();
        let world = obs.pose_of(self.world_rig).map(|p| p.camera_from_rig);
        for (slot, rig) in self.views.iter_mut().zip(&self.component_rigs) {
            *slot = obs.pose_of(*rig).map(|p| p.camera_from_rig);
        }
        self.now_s += 0.1;
        let events = self.monitor.step(
            self.now_s,
            &View {
                camera_from_world: world,
                camera_from_component: &self.views,
            },
        );
        events.len()
    }
}

fn bench(c: &mut Criterion) {
    let cell = demo_cell();
    let mut group = c.benchmark_group("monitor_1280x720_four_rigs");
    group.sample_size(40);
    group.measurement_time(std::time::Duration::from_secs(8));

    let mut bare = FramePipeline::new(*cell.config.camera.model(), cell.config.rig_list()).unwrap();
    let found = bare
        .detector_mut()
        .detect_opencv_only(&cell.frames[0])
        .unwrap();
    eprintln!(
        "{} frames of the demo cell, {found} markers per frame",
        cell.frames.len()
    );
    let mut k = 0;
    group.bench_function("full_frame_detect_markers", |b| {
        b.iter(|| {
            k = (k + 1) % FRAMES;
            black_box(
                bare.detector_mut()
                    .detect_opencv_only(black_box(&cell.frames[k]))
                    .unwrap(),
            )
        })
    });

    let mut full = Loop::new(&cell);
    group.bench_function("full_frame_loop", |b| {
        b.iter(|| {
            k = (k + 1) % FRAMES;
            black_box(full.frame(black_box(&cell.frames[k])))
        })
    });

    // The appliance without a broker, its state in a scratch directory.
    let state = std::env::temp_dir().join(format!("cw-bench-monitor-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&state);
    let mut options = appliance_options(&cell.config);
    options.state_interval_s = 1e9;
    let mut app = Appliance::open(&state, options, None, None).unwrap();
    let mut work = FrameWork::new(&cell.config).unwrap();
    let mut now_s = 0.0;
    let at = |s: f64| Now {
        monitor_s: s,
        unix_s: 1.8e9 + s,
    };
    // Into the steady state: tracking established, references established and stored.
    for _ in 0..3 {
        for image in &cell.frames {
            now_s += 0.1;
            work.frame(&mut app, image, at(now_s)).unwrap().unwrap();
        }
    }
    group.bench_function("steady_state_loop", |b| {
        b.iter(|| {
            k = (k + 1) % FRAMES;
            now_s += 0.1;
            let report = work
                .frame(&mut app, black_box(&cell.frames[k]), at(now_s))
                .unwrap()
                .unwrap();
            black_box(report.events)
        })
    });
    let _ = std::fs::remove_dir_all(&state);
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
