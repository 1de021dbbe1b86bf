//! The held-out error (k-fold over the poses) is honest: on synthetic logs it matches the error
//! of the full fit's prediction on fresh poses it never saw, where the residual rms flatters a
//! fit with few poses; `identify` and `calibrate` report it (`held_out` in the JSON, a line
//! beside the residual rms); and the published logs' figures, per camera. With it, the likely
//! mistakes `identify` names, and the quality gate.

use cellwatch::robot::RobotModel;
use cellwatch::sim::synthetic::{self, Recording, PUBLISHED_UR3_NOMINAL_Q_RAD};
use cellwatch::solve::holdout::{k_fold, subset, HoldOutOptions, Predictor};
use cellwatch::solve::paper::{self, PaperOptions};
use cellwatch::solve::rigid::{self, RigidOptions};
use cellwatch::solve::{self, Observation, Solution};
use cellwatch::store::measurement_log::{write_native, MeasurementLog};

use crate::support::{cellwatch, cellwatch_json, scratch_dir, vsb_dataset};

fn recording(stops: usize, frames: usize) -> Recording {
    Recording {
        stops,
        measurements_per_stop: frames,
        nominal_q_rad: Some(PUBLISHED_UR3_NOMINAL_Q_RAD.to_vec()),
        ..Recording::default()
    }
}

/// Root mean square of the tool position prediction error norms of `fit` on `observations`.
fn prediction_rms_mm(fit: &Solution, observations: &[Observation]) -> f64 {
    let p = Predictor::of(fit);
    (observations
        .iter()
        .map(|o| (p.position_mm(&o.base_from_flange) - o.position_mm).norm_squared())
        .sum::<f64>()
        / observations.len() as f64)
        .sqrt()
}

struct Figures {
    residual_rms_mm: f64,
    held_out_rms_mm: f64,
    /// The full fit's prediction error on 200 fresh noisy poses (1 measurement each).
    fresh_rms_mm: f64,
}

/// The synthetic UR3 cell like the published one (0.5 mm, 0.2 deg noise), a log of `stops`
/// poses with `frames` measurements each, fitted with the rigid model (identify's default).
fn figures(stops: usize, frames: usize, seed: u64) -> Figures {
    let cell = synthetic::published_like_ur3_cell();
    let mut rng = synthetic::rng_from_seed(seed);
    let obs = solve::observations(
        &cell.robot,
        &cell.record(&recording(stops, frames), &mut rng),
    );
    let options = RigidOptions::default();
    let full = rigid::solve(&obs, &options).unwrap();
    let held_out = k_fold(&obs, &HoldOutOptions::default(), |train| {
        rigid::solve(&subset(&obs, train), &options)
    })
    .unwrap();
    assert_eq!(held_out.poses, stops);
    assert_eq!(held_out.measurements, stops * frames);
    let fresh = solve::observations(&cell.robot, &cell.record(&recording(200, 1), &mut rng));
    Figures {
        residual_rms_mm: full.rms_mm,
        held_out_rms_mm: held_out.rms_mm,
        fresh_rms_mm: prediction_rms_mm(&full, &fresh),
    }
}

/// With 10 measurements per pose (as the published experiment records), every log of 8, 15 and
/// 40 poses (seeds 1 to 10 each) has a held-out rms within 25 % of the full fit's error on 200
/// fresh poses. With one measurement per pose the held-out rms of one log rests on only 8 to 40
/// errors (for 8 poses its own spread is about 14 %, 1 sigma), so there the claim is made of
/// the median over 40 logs (seeds 1 to 40), which is within 25 % too.
#[test]
fn the_held_out_rms_is_within_25_percent_of_the_error_on_200_fresh_poses() {
    for stops in [8, 15, 40] {
        for seed in 1..=10 {
            let f = figures(stops, 10, seed);
            let ratio = f.held_out_rms_mm / f.fresh_rms_mm;
            assert!(
                (ratio - 1.0).abs() <= 0.25,
                "{stops} poses x 10, seed {seed}: held-out {:.3} mm, fresh {:.3} mm",
                f.held_out_rms_mm,
                f.fresh_rms_mm
            );
        }
        let mut ratios: Vec<f64> = (1..=40)
            .map(|seed| {
                let f = figures(stops, 1, seed);
                f.held_out_rms_mm / f.fresh_rms_mm
            })
            .collect();
        ratios.sort_by(f64::total_cmp);
        let median = ratios[20];
        println!(
            "{stops} poses x 1: held-out / fresh over 40 logs: min {:.3}, median {median:.3}, max {:.3}",
            ratios[0], ratios[39]
        );
        assert!(
            (median - 1.0).abs() <= 0.25,
            "{stops} poses x 1: {ratios:?}"
        );
    }
}

/// 8 poses of one measurement: 48 equations for 12 unknowns. The residual rms flatters the fit
/// (it is below the error on fresh poses); the held-out rms does not (it is above the residual
/// in every one of 40 logs).
#[test]
fn the_held_out_rms_is_above_the_residual_where_the_fit_overfits() {
    for seed in 1..=40 {
        let f = figures(8, 1, seed);
        assert!(
            f.held_out_rms_mm > f.residual_rms_mm && f.residual_rms_mm < f.fresh_rms_mm,
            "seed {seed}: residual {:.3} mm, held-out {:.3} mm, fresh {:.3} mm",
            f.residual_rms_mm,
            f.held_out_rms_mm,
            f.fresh_rms_mm
        );
    }
}

/// A model with its options, as a function of the observations it is fitted to.
type Fit = dyn Fn(&[Observation]) -> Solution;

/// The published logs, per camera: residual rms beside held-out rms, for both models. Run with
/// `--nocapture` to see the figures.
#[test]
fn published_logs_residual_and_held_out_rms_per_camera() {
    let robot = RobotModel::preset("ur3").unwrap();
    for file in ["simB.csv", "expA-cam1.csv", "expA-cam2.csv"] {
        let Some(path) = vsb_dataset(file) else {
            return;
        };
        let log = MeasurementLog::read(&path).unwrap();
        let obs = solve::observations(&robot, &log.measurements);
        let fits: [(&str, &Fit); 2] = [
            ("rigid", &|o| {
                rigid::solve(o, &RigidOptions::default()).unwrap()
            }),
            ("paper", &|o| {
                paper::solve(o, &PaperOptions::default()).unwrap()
            }),
        ];
        for (name, fit) in fits {
            let full = fit(&obs);
            let h = k_fold(&obs, &HoldOutOptions::default(), |train| {
                Ok::<_, String>(fit(&subset(&obs, train)))
            })
            .unwrap();
            println!(
                "{file} {name}: residual rms {:.3} mm, held-out rms {:.3} mm (max {:.3} mm, {} folds over {} poses, {} measurements)",
                full.rms_mm, h.rms_mm, h.max_mm, h.folds.len(), h.poses, h.measurements
            );
            // 250 poses for 12 or 15 unknowns: hardly any overfitting, so the two agree closely.
            assert!(h.rms_mm >= full.rms_mm && h.rms_mm < 1.1 * full.rms_mm);
        }
    }
}

#[test]
fn identify_reports_the_held_out_error_in_its_json_and_text() {
    let dir = scratch_dir("holdout-identify");
    let cell = synthetic::published_like_ur3_cell();
    let log = cell.record(&recording(12, 2), &mut synthetic::rng_from_seed(5));
    let path = dir.join("log.csv");
    std::fs::write(&path, write_native(&log)).unwrap();
    let path = path.to_str().unwrap();

    let v = cellwatch_json(&["identify", "--robot", "ur3", "--log", path, "--json"]);
    let h = &v["held_out"];
    assert_eq!(h["poses"], 12);
    assert_eq!(h["measurements"], 24);
    let folds = h["folds"].as_array().unwrap();
    assert_eq!(folds.len(), 5);
    let mut left_out: Vec<i64> = folds
        .iter()
        .flat_map(|f| {
            f["poses"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| p.as_i64().unwrap())
        })
        .collect();
    left_out.sort_unstable();
    assert_eq!(left_out, (0..12).collect::<Vec<_>>());
    let (rms, max) = (h["rms_mm"].as_f64().unwrap(), h["max_mm"].as_f64().unwrap());
    assert!(
        rms > v["rms_mm"].as_f64().unwrap() && max >= rms && rms < 3.0,
        "{h}"
    );
    // The contract's keys are all still there.
    for key in [
        "model",
        "converged",
        "iterations",
        "measurements",
        "rms_mm",
        "base",
        "tool",
        "parameters",
        "std",
        "condition_number",
        "findings",
    ] {
        assert!(v.get(key).is_some(), "{key} missing");
    }

    let out = cellwatch(&["identify", "--robot", "ur3", "--log", path]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        line_after_residual(&text)
            .starts_with(&format!("held-out rms {rms:.3} mm, max {max:.3} mm")),
        "{text}"
    );

    let out = cellwatch(&[
        "identify",
        "--robot",
        "ur3",
        "--log",
        path,
        "--json",
        "--no-held-out",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["held_out"].is_null(), "{}", v["held_out"]);

    // Three poses: the rigid model solves them, but no fold's two poses do; `held_out` is null
    // and a finding says why.
    let few = dir.join("three.csv");
    std::fs::write(&few, write_native(&log[..6])).unwrap();
    let v = cellwatch_json(&[
        "identify",
        "--robot",
        "ur3",
        "--log",
        few.to_str().unwrap(),
        "--json",
    ]);
    assert!(v["held_out"].is_null(), "{}", v["held_out"]);
    let findings = v["findings"].to_string();
    assert!(
        findings.contains("no held-out error: fold 1 (poses 0 left out) could not be fitted: "),
        "{findings}"
    );
}

/// Two of the likely mistakes made on purpose in a log file: `identify` names them in its
/// first finding (the JSON `findings`), with what it tried. (Joints in degrees do not reach the
/// solver through a log file: the reader refuses joints beyond two turns and says "degrees?".)
#[test]
fn identify_names_a_likely_mistake_in_its_findings() {
    let dir = scratch_dir("holdout-mistakes");
    let cell = synthetic::published_like_ur3_cell();
    let clean = cell.record(&recording(20, 1), &mut synthetic::rng_from_seed(9));
    let metres: Vec<_> = clean
        .iter()
        .cloned()
        .map(|mut m| {
            m.position_mm /= 1000.0;
            m
        })
        .collect();
    let inverted = cellwatch::calibrate::mistakes::inverted(&clean);
    for (name, log, robot, words) in [
        (
            "metres.csv",
            metres,
            "ur3",
            "the positions look like metres",
        ),
        (
            "inverted.csv",
            inverted,
            "ur3",
            "the measured poses look inverted",
        ),
        (
            "ur3-as-ur10.csv",
            clean.clone(),
            "ur10",
            "the data fits the robot model ur3, not ur10",
        ),
        ("clean.csv", clean.clone(), "ur3", ""),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, write_native(&log)).unwrap();
        let out = cellwatch(&[
            "identify",
            "--robot",
            robot,
            "--log",
            path.to_str().unwrap(),
            "--json",
        ]);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let findings: Vec<&str> = v["findings"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f.as_str().unwrap())
            .collect();
        if words.is_empty() {
            assert!(
                findings
                    .iter()
                    .all(|f| !f.contains("mistake") && !f.contains("tried")),
                "{name}: {findings:?}"
            );
        } else {
            let f = findings[0];
            assert!(
                f.starts_with(&format!("likely mistake: {words}"))
                    && f.contains("; tried: joints as degrees"),
                "{name}: {findings:?}"
            );
        }
    }
}

/// The published logs, with every mistake tried on purpose (suspect threshold 0): none is
/// named; their residuals (0.8 to 5.3 mm) are the camera's and the model's, not a unit mistake.
#[test]
fn the_published_logs_name_no_likely_mistake_even_when_every_one_is_tried() {
    use cellwatch::calibrate::mistakes::{likely_mistake, MistakeOptions};
    let robot = RobotModel::preset("ur3").unwrap();
    let options = MistakeOptions {
        suspect_rms_mm: 0.0,
        ..MistakeOptions::default()
    };
    for file in ["simB.csv", "expA-cam1.csv", "expA-cam2.csv"] {
        let Some(path) = vsb_dataset(file) else {
            return;
        };
        let log = MeasurementLog::read(&path).unwrap();
        let rigid_options = RigidOptions::default();
        let fit = rigid::solve(
            &solve::observations(&robot, &log.measurements),
            &rigid_options,
        )
        .unwrap();
        let report = likely_mistake(&log.measurements, &robot, &fit, &options, &mut |o| {
            rigid::solve(o, &rigid_options)
        })
        .unwrap();
        println!("{file}: {}", report.finding());
        assert_eq!(report.named, None, "{file}: {}", report.finding());
        assert_eq!(report.attempts.len(), 9);
    }
}

/// `calibrate` reports the held-out error of its joint adjustment the same way: `held_out` in
/// the JSON (every pose left out once), and the line after the residual rms.
#[test]
fn calibrate_reports_the_held_out_error_in_its_json_and_text() {
    let dir = scratch_dir("holdout-calibrate");
    let session = dir.join("session");
    let d = session.to_str().unwrap();
    let out = cellwatch(&[
        "simulate", "--out", d, "--poses", "12", "--frames", "2", "--seed", "4",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = cellwatch_json(&["calibrate", d, "--json"]);
    let h = &v["held_out"];
    assert_eq!(h["poses"], 12, "{h}");
    assert_eq!(h["folds"].as_array().unwrap().len(), 5);
    let measurements = v["images"].as_array().unwrap().len() as u64;
    assert_eq!(h["measurements"].as_u64(), Some(measurements));
    let rms = h["rms_mm"].as_f64().unwrap();
    // A clean rendered session: each held-out pose is predicted within a millimetre.
    assert!(rms > 0.0 && h["max_mm"].as_f64().unwrap() < 1.0, "{h}");
    assert!(v.get("reprojection_rms_px").is_some() && v.get("rejected").is_some());

    let out = cellwatch(&["calibrate", d]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        line_after_residual(&text).starts_with(&format!("held-out rms {rms:.3} mm")),
        "{text}"
    );

    let report = dir.join("report");
    let out = cellwatch(&["calibrate", d, "--report", report.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let html = std::fs::read_to_string(report.join("index.html")).unwrap();
    assert!(
        html.contains(&format!("; held-out rms {rms:.3} mm, max ")),
        "no held-out line"
    );

    let out = cellwatch(&["calibrate", d, "--json", "--no-held-out"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["held_out"].is_null());
}

// ---- the quality gate ----

use cellwatch::app::calibrate::calibrate_session;
use cellwatch::calibrate::gate::Gate;
use cellwatch::calibrate::CalibrateOptions;
use cellwatch::sim::virtual_cell::VirtualCell;
use cellwatch::store::session::Session;
use cellwatch::vision::RenderOptions;

fn calibrate_path(
    name: &str,
    cell: &VirtualCell,
    path: &[Vec<f64>],
) -> cellwatch::calibrate::Calibration {
    let dir = scratch_dir(name);
    cell.write_session(&dir, path, 2, &RenderOptions::default(), &mut |_, _| {})
        .unwrap();
    let session = Session::read(&dir).unwrap();
    calibrate_session(&session, &CalibrateOptions::default(), &mut |_, _| {}).unwrap()
}

/// A good rendered session (20 poses over the default spread) passes the default gate.
#[test]
fn the_gate_passes_a_good_synthetic_calibration() {
    let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 1280, 720);
    let path = cell
        .path(20, 0.35, &mut synthetic::rng_from_seed(3))
        .unwrap();
    let c = calibrate_path("gate-good", &cell, &path);
    let verdict = Gate::default().check(&c);
    assert!(
        verdict.pass && verdict.failures.is_empty(),
        "{:?}",
        verdict.failures
    );
    // The same calibration against a held-out limit it cannot meet fails, naming it.
    let strict = Gate {
        max_held_out_rms_mm: 0.001,
        ..Gate::default()
    };
    let v = strict.check(&c);
    assert!(
        !v.pass && v.failures.len() == 1 && v.failures[0].starts_with("held-out rms "),
        "{v:?}"
    );
}

/// A path too small to determine the base: only the last wrist joint turns, so the flange never
/// moves and a turn of the base about (and a shift along) that axis changes no measurement. The
/// gate fails and names the base parameters that are not determined.
#[test]
fn the_gate_fails_a_path_too_small_to_determine_the_base_naming_the_parameter() {
    let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 1280, 720);
    let start = cell
        .path(1, 0.35, &mut synthetic::rng_from_seed(5))
        .unwrap()
        .remove(0);
    let path: Vec<Vec<f64>> = (-4..=4)
        .map(|k| {
            let mut q = start.clone();
            q[5] += 0.12 * k as f64;
            q
        })
        .filter(|q| cell.sees_both(q))
        .collect();
    assert!(path.len() >= 7, "{} poses visible", path.len());
    let c = calibrate_path("gate-wrist-only", &cell, &path);
    let verdict = Gate::default().check(&c);
    println!("{:#?}", verdict.failures);
    assert!(!verdict.pass);
    assert!(
        verdict
            .failures
            .iter()
            .any(|f| f.starts_with("base parameter ")
                && (f.contains("not determined") || f.contains("above the limit"))),
        "{:?}",
        verdict.failures
    );
}

/// The line of a command's text output that follows its `residual rms` line (where the
/// held-out line belongs).
fn line_after_residual(text: &str) -> &str {
    let mut lines = text.lines().skip_while(|l| !l.starts_with("residual rms"));
    lines.next().expect("a residual rms line");
    lines.next().expect("a line after the residual rms")
}
