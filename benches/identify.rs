//! Identification of 7500 measurements: the published 15-parameter model and the rigid model,
//! and the rigid model with its held-out error (what `identify` does by default).
//! The input is the two published expA logs (5000 measurements) when ../shared is present,
//! topped up with a synthetic UR3 log to 7500; without ../shared, 7500 synthetic ones.
//!
//! Run: `cargo bench --bench identify`.

use std::path::Path;

use cellwatch::robot::RobotModel;
use cellwatch::sim::synthetic::{self, Recording, PUBLISHED_UR3_NOMINAL_Q_RAD};
use cellwatch::solve::holdout::{k_fold, subset, HoldOutOptions};
use cellwatch::solve::{self, paper::PaperOptions, rigid::RigidOptions};
use cellwatch::store::measurement_log::MeasurementLog;
use criterion::{criterion_group, criterion_main, Criterion};

const MEASUREMENTS: usize = 7500;

fn load() -> Vec<solve::Observation> {
    let robot = RobotModel::preset("ur3").unwrap();
    let mut observations = Vec::new();
    for name in ["expA-cam1.csv", "expA-cam2.csv"] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/datasets/vsb-ur3")
            .join(name);
        if let Ok(log) = MeasurementLog::read(&path) {
            observations.extend(solve::observations(&robot, &log.measurements));
        }
    }
    let missing = MEASUREMENTS - observations.len();
    let cell = synthetic::published_like_ur3_cell();
    let recording = Recording {
        stops: missing,
        nominal_q_rad: Some(PUBLISHED_UR3_NOMINAL_Q_RAD.to_vec()),
        ..Recording::default()
    };
    let synthetic_log = cell.record(&recording, &mut synthetic::rng_from_seed(7));
    let mut shifted = synthetic_log;
    for m in &mut shifted {
        m.stop += 100_000; // stops of their own, not the expA ones
    }
    observations.extend(solve::observations(&robot, &shifted));
    eprintln!(
        "identify bench: {} measurements ({} synthetic)",
        observations.len(),
        missing
    );
    observations
}

/// The published expA-cam1 log three times over (7500 rows), stops renumbered: what
/// `identify` reads in the README's timing.
fn log_7500_bytes() -> Option<Vec<u8>> {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/datasets/vsb-ur3/expA-cam1.csv");
    let text = std::fs::read_to_string(path).ok()?;
    let mut lines = text.lines();
    let mut out = format!("{}\n", lines.next()?);
    let rows: Vec<&str> = lines.filter(|l| !l.trim().is_empty()).collect();
    for k in 0..3 {
        for row in &rows {
            let (pose, rest) = row.split_once(',')?;
            let pose: f64 = pose.parse().ok()?;
            out.push_str(&format!("{:.1},{rest}\n", pose + 1000.0 * k as f64));
        }
    }
    Some(out.into_bytes())
}

fn bench(c: &mut Criterion) {
    if let Some(bytes) = log_7500_bytes() {
        let robot = RobotModel::preset("ur3").unwrap();
        let mut group = c.benchmark_group("identify_phases_7500");
        group.sample_size(30);
        group.bench_function("parse", |b| {
            b.iter(|| MeasurementLog::parse(&bytes, "log7500.csv").unwrap())
        });
        let log = MeasurementLog::parse(&bytes, "log7500.csv").unwrap();
        group.bench_function("observations", |b| {
            b.iter(|| solve::observations(&robot, &log.measurements))
        });
        let observations = solve::observations(&robot, &log.measurements);
        group.bench_function("rigid", |b| {
            b.iter(|| solve::rigid::solve(&observations, &RigidOptions::default()).unwrap())
        });
        group.finish();
    }
    let observations = load();
    let mut group = c.benchmark_group("identify_7500");
    group.sample_size(20);
    group.bench_function("paper", |b| {
        b.iter(|| solve::paper::solve(&observations, &PaperOptions::default()).unwrap())
    });
    group.bench_function("rigid", |b| {
        b.iter(|| solve::rigid::solve(&observations, &RigidOptions::default()).unwrap())
    });
    let positions_only = RigidOptions {
        use_orientations: false,
        ..RigidOptions::default()
    };
    group.bench_function("rigid_positions_only", |b| {
        b.iter(|| solve::rigid::solve(&observations, &positions_only).unwrap())
    });
    // What `identify` does by default: the fit and its held-out error (5 more fits).
    let rigid = RigidOptions::default();
    group.bench_function("rigid_with_held_out", |b| {
        b.iter(|| {
            let fit = solve::rigid::solve(&observations, &rigid).unwrap();
            let held_out = k_fold(&observations, &HoldOutOptions::default(), |train| {
                solve::rigid::solve(&subset(&observations, train), &rigid)
            })
            .unwrap();
            (fit, held_out)
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
