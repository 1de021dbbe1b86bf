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
//! Each at the demo's 1280x720 and, the same cell seen by a camera of more pixels (the same
//! field of view), at 1920x1080 and 4608x2592 (a 12 MP sensor such as the Raspberry Pi Camera
//! Module 3's); `CELLWATCH_BENCH_SIZES=1280x720` runs one size, and `cargo test` (which runs
//! each bench once, as a check) the 720p one only.
//!
//! The goal is `steady_state_loop` at least 3x faster than `full_frame_detect_markers`. fps on
//! one core: `taskset -c 0 cargo bench --bench monitor`, then 1000 / median ms; on the box's
//! CPU, the bench binary under `scripts/cpu-quota.sh 25` (its wall time is the box's).

use criterion::{black_box, criterion_group, criterion_main, Criterion};

use cellwatch::app::appliance::Appliance;
use cellwatch::app::run::{appliance_options, open_source, FrameWork};
use cellwatch::appliance::Now;
use cellwatch::config::run::RunConfig;
use cellwatch::geometry::Pose;
use cellwatch::monitor::{ComponentSpec, Monitor, MonitorOptions, View};
use cellwatch::vision::{FramePipeline, GreyImage};

/// Frames of the demo scenario before its push (the cell is static in them); fewer at 12 MP,
/// whose render takes seconds.
const FRAMES: usize = 20;
const FRAMES_ABOVE_4_MP: usize = 6;

/// The image sizes measured, px.
const SIZES: &[(u32, u32)] = &[(1280, 720), (1920, 1080), (4608, 2592)];

struct Cell {
    config: RunConfig,
    frames: Vec<GreyImage>,
}

/// The demo cell seen at `width_px` x `height_px`.
fn demo_cell((width_px, height_px): (u32, u32)) -> Cell {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("demo/run.toml");
    let text = std::fs::read_to_string(&path).expect("demo/run.toml");
    let demo_size = "width_px = 1280\nheight_px = 720\n";
    assert!(
        text.contains(demo_size),
        "demo/run.toml's camera size moved"
    );
    let text = text.replace(
        demo_size,
        &format!("width_px = {width_px}\nheight_px = {height_px}\n"),
    );
    let config = RunConfig::from_toml_str(&text, &path).expect("demo/run.toml");
    let mut source = open_source(&config, &Default::default()).expect("the demo scenario");
    let count = match width_px as f64 * height_px as f64 > 4e6 {
        true => FRAMES_ABOVE_4_MP,
        false => FRAMES,
    };
    let frames = (0..count)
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
    let sizes: Vec<(u32, u32)> = match std::env::var("CELLWATCH_BENCH_SIZES") {
        Ok(list) => list
            .split(',')
            .map(|s| {
                let (w, h) = s.split_once('x').expect("CELLWATCH_BENCH_SIZES: WxH,WxH");
                (
                    w.trim().parse().expect("width"),
                    h.trim().parse().expect("height"),
                )
            })
            .collect(),
        // `cargo test --all-targets` runs each bench once to check it works (no `--bench`
        // argument): the 720p cell is enough for that, and the larger renders take a minute.
        Err(_) if !std::env::args().any(|a| a == "--bench") => SIZES[..1].to_vec(),
        Err(_) => SIZES.to_vec(),
    };
    for size in sizes {
        bench_size(c, size);
    }
}

fn bench_size(c: &mut Criterion, size: (u32, u32)) {
    let cell = demo_cell(size);
    let mut group = c.benchmark_group(format!("monitor_{}x{}_four_rigs", size.0, size.1));
    let pixels = size.0 as f64 * size.1 as f64;
    // Fewer, longer samples at 12 MP: a full-frame detection there takes a good part of a second.
    group.sample_size(if pixels > 4e6 { 10 } else { 40 });
    group.measurement_time(std::time::Duration::from_secs(8));

    let mut bare = FramePipeline::new(*cell.config.camera.model(), cell.config.rig_list()).unwrap();
    let found = bare
        .detector_mut()
        .detect_opencv_only(&cell.frames[0])
        .unwrap();
    eprintln!(
        "{} frames of the demo cell at {}x{}, {found} markers per frame",
        cell.frames.len(),
        size.0,
        size.1
    );
    let mut k = 0;
    group.bench_function("full_frame_detect_markers", |b| {
        b.iter(|| {
            k = (k + 1) % cell.frames.len();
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
            k = (k + 1) % cell.frames.len();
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
            k = (k + 1) % cell.frames.len();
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
