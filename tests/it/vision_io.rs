//! Vision input and output: camera YAML files, rig tables and their validation, bad image
//! files, the `detect` command's JSON and the printable rig SVG.

use cellwatch::store::image_file::{load_grey, save_grey_png};
use std::path::Path;

use cellwatch::geometry::{exp_so3, pose_from_parts};
use cellwatch::vision::dictionary::{DictionaryKind, MarkerPatterns};
use cellwatch::vision::rig::{rigs_from_toml_str, rigs_to_toml};
use cellwatch::vision::{render, CameraModel, Distortion, RenderOptions, Rig, RigInScene};
use nalgebra::Vector3;

use crate::support::{cellwatch, cellwatch_json, scratch_dir};

const CAMERA_YAML: &str = "%YAML:1.0
---
calibration_time: \"Mon 01 Jan 2024\"
image_width: 1280
image_height: 720
flags: 0
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1.1000000000000000e+03, 0., 6.4130000000000000e+02, 0.,
       1.1000000000000000e+03, 3.5820000000000000e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -1.2e-01, 5.0e-02, 4.0e-04, -3.0e-04, 0. ]
avg_reprojection_error: 0.21
";

fn camera_error(text: &str) -> String {
    CameraModel::from_yaml_str(text, Path::new("camera.yaml"))
        .unwrap_err()
        .to_string()
}

#[test]
fn camera_yaml_reads_opencv_files_and_round_trips() {
    let cam = CameraModel::from_yaml_str(CAMERA_YAML, Path::new("camera.yaml")).unwrap();
    assert_eq!((cam.width_px, cam.height_px), (1280, 720));
    assert_eq!(
        (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px),
        (1100.0, 1100.0, 641.3, 358.2)
    );
    assert_eq!(
        cam.distortion.coefficients(),
        &[-0.12, 0.05, 0.0004, -0.0003, 0.0]
    );
    let back = CameraModel::from_yaml_str(&cam.to_yaml_string(), Path::new("x.yaml")).unwrap();
    assert_eq!(back, cam);
    for n in [8usize, 12, 14] {
        let coeffs: Vec<f64> = (0..n).map(|i| 0.001 * i as f64).collect();
        let c = CameraModel {
            distortion: Distortion::from_slice(&coeffs).unwrap(),
            ..cam
        };
        let back = CameraModel::from_yaml_str(&c.to_yaml_string(), Path::new("x.yaml")).unwrap();
        assert_eq!(back.distortion.coefficients().len(), n);
        assert_eq!(back, c);
    }
}

#[test]
fn camera_yaml_errors_name_the_problem() {
    let e = camera_error(&CAMERA_YAML.replace("camera_matrix", "camera_matrx"));
    assert!(
        e.contains("camera.yaml") && e.contains("missing 'camera_matrix'"),
        "{e}"
    );
    let e = camera_error(&CAMERA_YAML.replace("   rows: 3\n   cols: 3", "   rows: 2\n   cols: 3"));
    assert!(e.contains("2x3 matrix but 9 data values"), "{e}");
    let e = camera_error(&CAMERA_YAML.replace(
        "1.1000000000000000e+03, 0., 6.41",
        "-1.1000000000000000e+03, 0., 6.41",
    ));
    assert!(
        e.contains("focal length fx") && e.contains("positive"),
        "{e}"
    );
    let e = camera_error(
        &CAMERA_YAML
            .replace("cols: 5", "cols: 6")
            .replace("0. ]\navg", "0., 0. ]\navg"),
    );
    assert!(e.contains("6 distortion coefficients"), "{e}");
    let e = camera_error(&CAMERA_YAML.replace("5.0e-02", "abc"));
    assert!(
        e.contains("'abc' is not a number") && e.contains("line 17"),
        "{e}"
    );
    let e = camera_error("image_width: 3\n");
    assert!(e.contains("%YAML"), "{e}");
    let e = camera_error(&CAMERA_YAML.replace("image_width: 1280", "image_width: 0"));
    assert!(e.contains("image_width"), "{e}");
}

fn dict() -> DictionaryKind {
    DictionaryKind::from_name("DICT_6X6_250").unwrap()
}

const RIG_TOML: &str = r#"
[[board]]
name = "world"
dictionary = "DICT_6X6_250"
[[board.marker]]
id = 0
corners_mm = [[-80, 80, 0], [-10, 80, 0], [-10, 10, 0], [-80, 10, 0]]
[[board.marker]]
id = 1
corners_mm = [[10, 80, 0], [80, 80, 0], [80, 10, 0], [10, 10, 0]]
"#;

fn rig_error(text: &str) -> String {
    rigs_from_toml_str(text, Path::new("rigs.toml"))
        .unwrap_err()
        .to_string()
}

#[test]
fn rigs_parse_validate_and_generate() {
    let rigs = rigs_from_toml_str(RIG_TOML, Path::new("rigs.toml")).unwrap();
    assert_eq!(rigs.len(), 1);
    assert_eq!(rigs[0].markers.len(), 2);
    assert!(rigs[0].is_planar());
    assert!((rigs[0].markers[0].side_mm() - 70.0).abs() < 1e-12);
    assert!((rigs[0].markers[0].front_normal() - Vector3::z()).norm() < 1e-12);

    let e = rig_error(&RIG_TOML.replace("id = 1", "id = 0"));
    assert!(
        e.contains("rigs.toml") && e.contains("id 0 appears twice"),
        "{e}"
    );
    let e = rig_error(&RIG_TOML.replace("id = 1", "id = 250"));
    assert!(
        e.contains("id 250 is not in DICT_6X6_250") && e.contains("0..249"),
        "{e}"
    );
    let e = rig_error(&RIG_TOML.replace("[80, 10, 0], [10, 10, 0]", "[80, 20, 0], [10, 10, 0]"));
    assert!(e.contains("not a square"), "{e}");
    let e = rig_error(&RIG_TOML.replace("[80, 10, 0], [10, 10, 0]", "[80, 10, 0], [10, 10, 5]"));
    assert!(e.contains("not planar"), "{e}");
    let e = rig_error(&RIG_TOML.replace("DICT_6X6_250", "DICT_6X6_251"));
    assert!(e.contains("unknown dictionary 'DICT_6X6_251'"), "{e}");
    let e = rig_error(&RIG_TOML.replace("corners_mm = [[10", "corner_mm = [[10"));
    assert!(e.contains("rigs.toml"), "{e}");

    let grid = Rig::planar_grid("grid", dict(), 3, 2, 50.0, 10.0, 0).unwrap();
    assert!(grid.is_planar() && grid.markers.len() == 6);
    let cube = Rig::cube("cube", dict(), 100.0, 70.0, 10).unwrap();
    assert!(!cube.is_planar());
    for m in &cube.markers {
        // Every face marker sits on its face, centred, facing outwards.
        assert!(
            (m.centre_mm().norm() - 50.0).abs() < 1e-9
                && (m.front_normal() - m.centre_mm() / 50.0).norm() < 1e-9
        );
    }
    let b3 = Rig::gridboard_3d("b3", dict(), 20).unwrap();
    assert_eq!(b3.markers.len(), 5);
    let outer = &b3.markers[1]; // +x
    assert!((outer.centre_mm() - Vector3::new(100.0, 0.0, 0.0)).norm() < 1e-9);
    assert!((outer.front_normal().dot(&Vector3::z()).acos().to_degrees() - 15.0).abs() < 1e-9);
    // Outer edge lowered: the +x edge (TR, BR) is below the inner one.
    assert!(outer.corners_mm[1].z < 0.0 && outer.corners_mm[0].z > 0.0);

    let text = rigs_to_toml(&[grid.clone(), cube.clone(), b3.clone()]);
    let back = rigs_from_toml_str(&text, Path::new("gen.toml")).unwrap();
    assert_eq!(back.len(), 3);
    for (a, b) in back.iter().zip([&grid, &cube, &b3]) {
        for (ma, mb) in a.markers.iter().zip(&b.markers) {
            assert!(ma
                .corners_mm
                .iter()
                .zip(&mb.corners_mm)
                .all(|(p, q)| (p - q).norm() < 1e-6));
        }
    }
    // A marker in the plane of the others but facing the other way: its corners are listed
    // mirrored (a negative size along x). No camera can see it with the rest, so it is an error
    // naming the rig and the marker, not a marker dropped at every detection.
    let e = rig_error(&RIG_TOML.replace(
        "[[10, 80, 0], [80, 80, 0], [80, 10, 0], [10, 10, 0]]",
        "[[80, 80, 0], [10, 80, 0], [10, 10, 0], [80, 10, 0]]",
    ));
    assert!(
        e.contains("rigs.toml")
            && e.contains("'world'")
            && e.contains("id 1")
            && e.contains("mirrored"),
        "{e}"
    );
    // The same marker on the back of a 2 mm board is a two-sided rig, not a mistake.
    rigs_from_toml_str(
        &RIG_TOML.replace(
            "[[10, 80, 0], [80, 80, 0], [80, 10, 0], [10, 10, 0]]",
            "[[80, 80, -2], [10, 80, -2], [10, 10, -2], [80, 10, -2]]",
        ),
        Path::new("rigs.toml"),
    )
    .unwrap();

    // Two rigs may not share a marker of the same dictionary.
    let e = rig_error(&format!(
        "{RIG_TOML}\n{}",
        RIG_TOML.replace("\"world\"", "\"other\"")
    ));
    assert!(e.contains("also used by rig 'world'"), "{e}");
}

/// A PNG written by hand (stored deflate blocks), any bit depth and colour type, so the test
/// makes odd files without an image library.
fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    bit_depth: u8,
    colour_type: u8,
    raw_rows: &[u8],
) {
    fn crc32(data: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
    fn chunk(out: &mut Vec<u8>, kind: &[u8], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend_from_slice(data);
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc32(&body).to_be_bytes());
    }
    let mut z = vec![0x78, 0x01];
    let blocks: Vec<&[u8]> = raw_rows.chunks(65535).collect();
    for (i, b) in blocks.iter().enumerate() {
        z.push(if i + 1 == blocks.len() { 1 } else { 0 });
        z.extend_from_slice(&(b.len() as u16).to_le_bytes());
        z.extend_from_slice(&(!(b.len() as u16)).to_le_bytes());
        z.extend_from_slice(b);
    }
    if blocks.is_empty() {
        z.extend_from_slice(&[1, 0, 0, 0xFF, 0xFF]);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &x in raw_rows {
        a = (a + x as u32) % 65521;
        b = (b + a) % 65521;
    }
    z.extend_from_slice(&((b << 16) | a).to_be_bytes());
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = width.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[bit_depth, colour_type, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &z);
    chunk(&mut out, b"IEND", &[]);
    std::fs::write(path, out).unwrap();
}

#[test]
fn bad_images_give_clear_errors_or_documented_conversions() {
    let dir = scratch_dir("vision_bad_images");
    let err = |name: &str| load_grey(&dir.join(name)).unwrap_err().to_string();

    let e = err("missing.png");
    assert!(
        e.contains("missing.png") && e.contains("cannot read"),
        "{e}"
    );
    std::fs::write(dir.join("empty.png"), b"").unwrap();
    assert!(err("empty.png").contains("empty"));

    // A valid 8-bit grey PNG, then the same bytes cut short and scrambled.
    let (w, h) = (40u32, 30u32);
    let rows: Vec<u8> = (0..h)
        .flat_map(|y| {
            std::iter::once(0u8).chain((0..w).map(move |x| ((x * 5 + y * 3) % 256) as u8))
        })
        .collect();
    write_png(&dir.join("ok.png"), w, h, 8, 0, &rows);
    let ok = load_grey(&dir.join("ok.png")).unwrap();
    assert_eq!((ok.width(), ok.height(), ok.get(3, 2)), (40, 30, 21));
    let bytes = std::fs::read(dir.join("ok.png")).unwrap();
    std::fs::write(dir.join("truncated.png"), &bytes[..bytes.len() / 2]).unwrap();
    let e = err("truncated.png");
    assert!(e.contains("truncated.png") && e.contains("decode"), "{e}");
    let mut scrambled = bytes.clone();
    for b in scrambled[40..].iter_mut() {
        *b ^= 0x5A;
    }
    std::fs::write(dir.join("corrupt.png"), &scrambled).unwrap();
    assert!(err("corrupt.png").contains("decode"));
    std::fs::write(dir.join("text.png"), b"this is not an image at all").unwrap();
    assert!(err("text.png").contains("decode"));

    write_png(&dir.join("zero.png"), 0, 0, 8, 0, &[]);
    assert!(err("zero.png").contains("0x0"), "{}", err("zero.png"));
    write_png(&dir.join("huge.png"), 20000, 20000, 8, 0, &[0, 0, 0]);
    let e = err("huge.png");
    assert!(e.contains("20000x20000") && e.contains("limit"), "{e}");

    // 16-bit grey: scaled to 8 bits (65535 -> 255, 32896 -> 128).
    let rows16: Vec<u8> = (0..h)
        .flat_map(|_| {
            std::iter::once(0u8).chain((0..w).flat_map(|x| {
                if x < 20 {
                    [0xFFu8, 0xFF]
                } else {
                    [0x80, 0x80]
                }
            }))
        })
        .collect();
    write_png(&dir.join("deep.png"), w, h, 16, 0, &rows16);
    let g = load_grey(&dir.join("deep.png")).unwrap();
    assert_eq!((g.get(0, 0), g.get(30, 5)), (255, 128));

    // 4-channel RGBA: converted to grey, alpha ignored.
    let rgba: Vec<u8> = (0..h)
        .flat_map(|_| std::iter::once(0u8).chain((0..w).flat_map(|_| [200u8, 200, 200, 10])))
        .collect();
    write_png(&dir.join("rgba.png"), w, h, 8, 6, &rgba);
    let g = load_grey(&dir.join("rgba.png")).unwrap();
    assert_eq!(g.get(5, 5), 200);
}

fn write_session(dir: &Path) -> (CameraModel, Rig) {
    let camera = CameraModel::new(
        1280,
        720,
        1100.0,
        1100.0,
        641.3,
        358.2,
        Distortion::from_slice(&[-0.12, 0.05, 0.0004, -0.0003, 0.0]).unwrap(),
    )
    .unwrap();
    cellwatch::store::camera_file::write(&dir.join("camera.yaml"), &camera).unwrap();
    let world = Rig::planar_grid("world", dict(), 2, 2, 70.0, 20.0, 0).unwrap();
    // A complete session.toml: the tool rig is not in the images, which detect reports as such.
    let tool = Rig::gridboard_3d("tool", dict(), 10).unwrap();
    let session = format!(
        "[robot]\nmodel = \"ur3\"\n[camera]\nintrinsics = \"camera.yaml\"\n[world]\nboard = \"world\"\n[tool]\nboard = \"tool\"\n\n{}",
        rigs_to_toml(&[world.clone(), tool])
    );
    std::fs::write(dir.join("session.toml"), session).unwrap();
    std::fs::write(
        dir.join("rigs.toml"),
        rigs_to_toml(std::slice::from_ref(&world)),
    )
    .unwrap();
    (camera, world)
}

#[test]
fn detect_command_prints_the_interface_json_and_fails_on_unreadable_images() {
    let dir = scratch_dir("vision_detect_cli");
    let (camera, world) = write_session(&dir);
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let facing = exp_so3(&Vector3::new(std::f64::consts::PI, 0.0, 0.0))
        * exp_so3(&Vector3::new(0.2, -0.15, 0.1));
    let truth = pose_from_parts(&facing, &Vector3::new(30.0, -20.0, 1200.0));
    let patterns = MarkerPatterns::for_markers(cellwatch::vision::rig::marker_keys(
        std::slice::from_ref(&world),
    ))
    .unwrap();
    let img = render(
        &camera,
        &[RigInScene {
            rig: &world,
            camera_from_rig: truth,
        }],
        &patterns,
        &RenderOptions::default(),
    )
    .unwrap();
    save_grey_png(&dir.join("images/pose000_f0.png"), &img).unwrap();
    std::fs::write(
        dir.join("images/broken.png"),
        b"\x89PNG\r\n\x1a\nnot really",
    )
    .unwrap();

    let good = dir.join("images/pose000_f0.png");
    let v = cellwatch_json(&[
        "detect",
        good.to_str().unwrap(),
        "--session",
        dir.to_str().unwrap(),
        "--json",
    ]);
    let entry = &v["images"][0];
    assert_eq!(entry["image"], good.to_str().unwrap());
    assert_eq!(entry["markers"].as_array().unwrap().len(), 4);
    assert_eq!(
        entry["markers"][0]["corners_px"].as_array().unwrap().len(),
        4
    );
    let rig = &entry["rigs"][0];
    assert_eq!(rig["name"], "world");
    assert_eq!(rig["markers"], 4);
    assert_eq!(rig["ambiguous"], false);
    assert!(rig["rms_px"].as_f64().unwrap() < 0.1);
    let t: Vec<f64> = rig["camera_from_rig"]["translation_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert!(
        (Vector3::new(t[0], t[1], t[2]) - truth.translation.vector).norm() < 3.0,
        "{t:?}"
    );
    assert_eq!(
        rig["camera_from_rig"]["rotation"].as_array().unwrap().len(),
        3
    );
    // Every marker says whether its corners were refined and whether its rig's pose used it.
    for m in entry["markers"].as_array().unwrap() {
        assert_eq!(m["refined"], true, "{m}");
        assert_eq!(m["used"], true, "{m}");
    }

    // One world marker glued 6 mm off its place, and a stray marker of no rig: both are
    // listed, neither is used.
    let mut moved = world.clone();
    for c in moved.markers[3].corners_mm.iter_mut() {
        c.x += 6.0;
    }
    let stray = Rig::planar_grid("stray", dict(), 1, 1, 60.0, 0.0, 100).unwrap();
    let stray_pose = pose_from_parts(&facing, &Vector3::new(-300.0, 150.0, 1300.0));
    let patterns = MarkerPatterns::for_markers(cellwatch::vision::rig::marker_keys(&[
        world.clone(),
        stray.clone(),
    ]))
    .unwrap();
    let img = render(
        &camera,
        &[
            RigInScene {
                rig: &moved,
                camera_from_rig: truth,
            },
            RigInScene {
                rig: &stray,
                camera_from_rig: stray_pose,
            },
        ],
        &patterns,
        &RenderOptions::default(),
    )
    .unwrap();
    let odd = dir.join("images/moved.png");
    save_grey_png(&odd, &img).unwrap();
    let out = cellwatch(&[
        "detect",
        odd.to_str().unwrap(),
        "--session",
        dir.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let entry = &v["images"][0];
    let markers = entry["markers"].as_array().unwrap();
    assert_eq!(markers.len(), 5, "{entry}");
    for m in markers {
        let unused = m["id"] == 3 || m["id"] == 100;
        assert_eq!(m["used"], !unused, "{m}");
        assert_eq!(m["refined"], true, "{m}");
    }
    assert_eq!(entry["rigs"][0]["markers"], 3, "{entry}");

    // --camera/--rigs, a broken and a missing image: entries with "error", exit status 2.
    let broken = dir.join("images/broken.png");
    let missing = dir.join("images/missing.png");
    let out = cellwatch(&[
        "detect",
        broken.to_str().unwrap(),
        good.to_str().unwrap(),
        missing.to_str().unwrap(),
        "--camera",
        dir.join("camera.yaml").to_str().unwrap(),
        "--rigs",
        dir.join("rigs.toml").to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let images = v["images"].as_array().unwrap();
    assert_eq!(images.len(), 3);
    assert!(images[0]["error"].as_str().unwrap().contains("decode"));
    assert_eq!(images[1]["rigs"][0]["markers"], 4);
    assert!(images[2]["error"].as_str().unwrap().contains("missing.png"));

    // A directory, and an image of another size than the camera's: named as such.
    let tiny = dir.join("images/tiny.png");
    save_grey_png(&tiny, &cellwatch::vision::GreyImage::filled(1, 1, 128)).unwrap();
    let out = cellwatch(&[
        "detect",
        dir.join("images").to_str().unwrap(),
        tiny.to_str().unwrap(),
        "--session",
        dir.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let e = v["images"][0]["error"].as_str().unwrap();
    assert!(e.contains("is a directory"), "{e}");
    let e = v["images"][1]["error"].as_str().unwrap();
    assert!(
        e.contains("tiny.png") && e.contains("1x1 px") && e.contains("1280x720 px"),
        "{e}"
    );

    // Text output names the rig.
    let out = cellwatch(&[
        "detect",
        good.to_str().unwrap(),
        "--session",
        dir.to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("rig world: 4 markers"));
}

#[test]
fn rig_print_writes_an_svg_at_millimetre_scale() {
    let dir = scratch_dir("vision_rig_print");
    let (_, _) = write_session(&dir);
    let svg_path = dir.join("world.svg");
    let out = cellwatch(&[
        "rig",
        "print",
        "--rigs",
        dir.join("rigs.toml").to_str().unwrap(),
        "--out",
        svg_path.to_str().unwrap(),
        "--margin-mm",
        "20",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let svg = std::fs::read_to_string(&svg_path).unwrap();
    // 160 mm of markers + 2 x 20 mm margin wide; viewBox in the same millimetres.
    assert!(svg.contains(r#"width="200.000mm""#), "{}", &svg[..300]);
    assert!(svg.contains(r#"viewBox="0 0 200.000 "#));
    for id in 0..4 {
        assert!(svg.contains(&format!(">id {id}</text>")));
    }
    assert!(svg.contains(r#"stroke="red""#) && svg.contains(r#"stroke="green""#));
    // Non-planar rigs are refused with a reason.
    let cube = Rig::cube("cube", dict(), 100.0, 70.0, 10).unwrap();
    std::fs::write(dir.join("cube.toml"), rigs_to_toml(&[cube])).unwrap();
    let out = cellwatch(&[
        "rig",
        "print",
        "--rigs",
        dir.join("cube.toml").to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("z = 0 plane"));
}
