//! Inputs found by the fuzz targets in fuzz/ (scripts/fuzz.sh), each replayed through the same
//! public entry point with its bytes inline. A test here is `#[ignore]`d while its fix is
//! pending in a module this branch does not own; the reason names the finding and the file.
//! Remove the `#[ignore]` with the fix: the test must then pass.

use std::path::Path;

use cellwatch::store::measurement_log::{write_native, MeasurementLog};
use cellwatch::vision::camera::CameraModel;
use cellwatch::vision::rig::{rigs_from_toml_str, rigs_to_toml};

/// Found by the `rigs` target (after 62,000 runs of a first 5 s trial, and again in the 600 s
/// run, both times as `0.01e308`): a corner coordinate of 1e306 mm (finite) is accepted, and
/// `rigs_to_toml` (what `rig print` and session.toml hold) writes it as `inf`, which no reader
/// accepts: `round_mm` multiplies by 1e9, which overflows beyond 1.8e299 mm. A coordinate that
/// far out of any cell must be rejected when read (`limits::position_mm`).
#[test]
fn fuzz_rig_corner_beyond_any_cell_is_rejected_or_written_back_readably() {
    let text = "[[board]]\nname = \"a\"\ndictionary = \"DICT_4X4_50\"\n[[board.marker]]\nid = 3\n\
                corners_mm = [[-20.0, 20.0, 0.0], [20.0, 21.0, 0.0], [20.0, -20.0, 0.01e308], \
                [-20.0, -20.0, 0.0]]\n";
    if let Ok(rigs) = rigs_from_toml_str(text, Path::new("rigs.toml")) {
        let written = rigs_to_toml(&rigs);
        if let Err(e) = rigs_from_toml_str(&written, Path::new("rewritten.toml")) {
            panic!("a rig that reads was written back unreadably: {e}\n{written}");
        }
    }
}

/// Found by the `camera_yaml` target (13 crashing inputs in 600 s, every one this overflow; the
/// first had `rows: 00000000000000000000000000000000000000007429938585244124958`): `rows * cols`
/// of a matrix overflows in camera.rs `parse_file_storage`, a panic where overflow checks are
/// on (tests, debug builds); in release the product wraps and the size check compares against
/// the wrong number.
#[test]
fn fuzz_camera_matrix_of_overflowing_size_is_an_error() {
    let text = "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n\
                camera_matrix: !!opencv-matrix\n   rows: 4294967296\n   cols: 4294967296\n   \
                dt: d\n   data: [ ]\n";
    let e = CameraModel::from_yaml_str(text, Path::new("camera.yaml")).unwrap_err();
    assert!(e.to_string().contains("camera.yaml"), "{e}");
}

/// Found by reading the published layout's scaling, confirmed with the `measurement_log`
/// target: x = 1e306 m is a finite number, times 1000 it is an infinite position in mm that the
/// log accepts (and `write_native` writes as `inf`, which no reader accepts).
#[test]
fn fuzz_published_position_beyond_any_cell_is_rejected() {
    let text = b"nextPos,x,y,z,alfa,beta,gama,j1,j2,j3,j4,j5,j6\n0,1e306,0,0,0,0,0,0,0,0,0,0,0\n";
    if let Ok(log) = MeasurementLog::parse(text, "log.csv") {
        let m = &log.measurements[0];
        assert!(
            m.position_mm.iter().all(|v| v.is_finite()),
            "position {:?} read from a finite x",
            m.position_mm
        );
        let written = write_native(&log.measurements);
        MeasurementLog::parse(written.as_bytes(), "rewritten.csv").unwrap();
    }
}

/// Found while writing the `measure_config` target (its binary runs out of memory at 2 GiB on
/// `intrinsics = "/dev/zero"`): the config's files are read whole, whatever they are, so a FIFO
/// blocks forever and a device never ends. Here a FIFO: reading must fail (not a regular file)
/// instead of waiting for a writer. If it hangs, the test opens the FIFO itself to free it.
#[test]
fn fuzz_config_naming_a_fifo_is_an_error_not_a_hang() {
    use std::sync::mpsc::channel;
    use std::time::Duration;

    let dir = crate::support::scratch_dir("fuzz_config_fifo");
    let fifo = dir.join("camera.yaml");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .expect("run mkfifo");
    assert!(made.success(), "mkfifo {}", fifo.display());
    let config = dir.join("measure.toml");
    let text = "[robot]\nmodel = \"ur3\"\n\n[camera]\nsource = \"sim:default\"\nintrinsics = \"camera.yaml\"\n";
    let (tx, rx) = channel();
    std::thread::spawn(move || {
        let result = cellwatch::app::measure::MeasureConfig::from_toml_str(text, &config);
        let _ = tx.send(result.map(|_| ()).map_err(|e| e.to_string()));
    });
    match rx.recv_timeout(Duration::from_secs(5)) {
        Ok(result) => {
            let e = result.expect_err("a FIFO is no camera file");
            assert!(e.contains("camera.yaml"), "{e}");
        }
        Err(_) => {
            drop(std::fs::OpenOptions::new().write(true).open(&fifo));
            panic!("reading a config whose intrinsics name a FIFO still waits after 5 s");
        }
    }
}

/// Found by the `measurement_log` target (6 inputs in its 1800 s run on the final code of
/// this stop, all this property): a log whose rows differ only beyond the native log's
/// precision (q2 3.162619238052 and 3.16261923805215 rad), or only in a column it does not
/// keep (`q31` after `q1,q2`), parsed as distinct measurements, and `write_native` then wrote
/// them alike, which the reader refuses as a repeat. A repeat is now what the native log
/// would write alike, so such a log is refused when read and every log that reads is
/// written back readably.
#[test]
fn fuzz_rows_alike_to_the_native_precision_are_one_measurement_written_twice() {
    let text = "pose,x_mm,y_mm,z_mm,q1,q2,q31\n\
                0,421.710680,163.619198,-0.420017,4.955166207090,3.055347854707,0.9\n\
                1,458.190698,-19.809416,-137.241149,4.993978612629,3.162619238052,0.1\n\
                1,458.190698,-19.809416,-137.241149,4.993978612629,3.16261923805215,7\n";
    let e = MeasurementLog::parse(text.as_bytes(), "log.csv")
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("log.csv:4: repeats line 3"), "{e}");
    // Rows apart by more than the precision stay two measurements, and read back as such.
    let apart = text.replace("3.16261923805215,7", "3.162619238062,7");
    let log = MeasurementLog::parse(apart.as_bytes(), "log.csv").unwrap();
    let written = write_native(&log.measurements);
    let again = MeasurementLog::parse(written.as_bytes(), "rewritten.csv")
        .unwrap_or_else(|e| panic!("{e}\n{written}"));
    assert_eq!(again.measurements.len(), 3);
}

/// Found by the rigs target: a name with an escaped control character (`\b`, `\n`) parsed, and
/// rigs_to_toml wrote it back raw, which no TOML reader takes. Such a name is refused, naming
/// the character; a quote or a backslash in a name is written back escaped.
#[test]
fn fuzz_rig_names_with_control_characters_are_refused_and_quotes_written_back_escaped() {
    let rig = |name: &str| {
        format!(
            "[[board]]\nname = {name}\ndictionary = \"DICT_6X6_250\"\n[[board.marker]]\nid = 0\n\
             corners_mm = [[0.0, 50.0, 0.0], [50.0, 50.0, 0.0], [50.0, 0.0, 0.0], [0.0, 0.0, 0.0]]\n"
        )
    };
    for (name, code) in [(r#""a\bb""#, "U+0008"), (r#""a\nb""#, "U+000A")] {
        let e = rigs_from_toml_str(&rig(name), Path::new("rigs.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("control character") && e.contains(code), "{e}");
    }
    let rigs = rigs_from_toml_str(&rig(r#""tool \"A\" \\ 2""#), Path::new("rigs.toml")).unwrap();
    assert_eq!(rigs[0].name, r#"tool "A" \ 2"#);
    let again = rigs_from_toml_str(&rigs_to_toml(&rigs), Path::new("rewritten.toml")).unwrap();
    assert_eq!(again[0].name, rigs[0].name);
}
