//! The camera sources: pixel-format conversions on real byte buffers (hand-built YUYV, UYVY,
//! GREY, NV12, YU12; MJPEG frames encoded by the `image` crate), and the device paths: their
//! errors for missing and wrong devices, and a real capture where a `/dev/video*` camera is
//! there.

use std::io::Cursor;
use std::path::Path;

use cellwatch::capture::convert::{ConvertError, Converter, FrameLayout, PixelFormat};
use cellwatch::capture::v4l2::{CameraOptions, V4l2Source};
use cellwatch::capture::{CaptureError, FrameSource};
use cellwatch::vision::GreyImage;

/// A test scene, px: a gradient with a few hard-edged blocks (like tags).
fn scene(w: u32, h: u32) -> Vec<u8> {
    let mut v = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            let g = 40 + (x * 160 / w) as u8;
            let block = (x / 40 + y / 40) % 5 == 0;
            v.push(if block { 230 } else { g });
        }
    }
    v
}

/// JPEG bytes of a grey scene written as RGB (so the file has chroma, like a camera's MJPEG).
fn encode_jpeg(grey: &[u8], w: u32, h: u32, quality: u8) -> Vec<u8> {
    let rgb: Vec<u8> = grey.iter().flat_map(|&g| [g, g, g]).collect();
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut Cursor::new(&mut out), quality)
        .encode(&rgb, w, h, image::ExtendedColorType::Rgb8)
        .unwrap();
    out
}

/// The JPEG with its Huffman-table segments (FF C4) left out, as UVC cameras send MJPEG.
fn strip_huffman_tables(jpeg: &[u8]) -> Vec<u8> {
    let mut out = jpeg[..2].to_vec();
    let mut i = 2;
    loop {
        assert_eq!(jpeg[i], 0xFF, "marker expected at {i}");
        let marker = jpeg[i + 1];
        if marker == 0xDA {
            out.extend_from_slice(&jpeg[i..]);
            return out;
        }
        let len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
        if marker != 0xC4 {
            out.extend_from_slice(&jpeg[i..i + 2 + len]);
        }
        i += 2 + len;
    }
}

fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn yuyv_and_uyvy_give_the_y_of_each_pixel_with_padded_rows() {
    // 4x2 px, rows padded to 12 bytes (8 used). Y = 10*row + column + 1, chroma 0x80/0x7F.
    let (w, h, stride) = (4u32, 2u32, 12u32);
    let mut yuyv = vec![0xEEu8; (stride * h) as usize];
    let mut uyvy = yuyv.clone();
    let mut want = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let luma = (10 * y + x + 1) as u8;
            want.push(luma);
            let i = (y * stride + 2 * x) as usize;
            let chroma = if x % 2 == 0 { 0x80 } else { 0x7F };
            yuyv[i] = luma;
            yuyv[i + 1] = chroma;
            uyvy[i] = chroma;
            uyvy[i + 1] = luma;
        }
    }
    let mut conv = Converter::new();
    let mut out = GreyImage::filled(1, 1, 0);
    for (format, bytes) in [(PixelFormat::Yuyv, &yuyv), (PixelFormat::Uyvy, &uyvy)] {
        let layout = FrameLayout {
            format,
            width_px: w,
            height_px: h,
            stride_bytes: stride,
        };
        conv.convert(&layout, bytes, &mut out).unwrap();
        assert_eq!((out.width(), out.height()), (w, h));
        assert_eq!(out.data(), &want[..], "{format}");
    }
}

#[test]
fn grey_nv12_and_yu12_copy_the_y_plane() {
    let (w, h) = (6u32, 4u32);
    let stride = 8u32;
    // Y plane with padding, then chroma bytes that must not show up.
    let mut bytes = Vec::new();
    let mut want = Vec::new();
    for y in 0..h {
        for x in 0..stride {
            let v = if x < w { (y * 20 + x) as u8 } else { 0xFF };
            if x < w {
                want.push(v);
            }
            bytes.push(v);
        }
    }
    bytes.extend(std::iter::repeat_n(0x80u8, (stride * h / 2) as usize));
    let mut conv = Converter::new();
    let mut out = GreyImage::filled(1, 1, 0);
    for format in [PixelFormat::Grey, PixelFormat::Nv12, PixelFormat::Yu12] {
        let layout = FrameLayout {
            format,
            width_px: w,
            height_px: h,
            stride_bytes: stride,
        };
        conv.convert(&layout, &bytes, &mut out).unwrap();
        assert_eq!(out.data(), &want[..], "{format}");
    }
    // NV12 needs its chroma plane: the Y plane alone is short.
    let layout = FrameLayout {
        format: PixelFormat::Nv12,
        width_px: w,
        height_px: h,
        stride_bytes: stride,
    };
    let e = conv
        .convert(&layout, &bytes[..(stride * h) as usize], &mut out)
        .unwrap_err();
    assert!(
        e.to_string().contains("NV12") && e.to_string().contains("needs at least 48 bytes, got 32"),
        "{e}"
    );
}

#[test]
fn short_and_odd_raw_buffers_name_format_and_sizes() {
    let mut conv = Converter::new();
    let mut out = GreyImage::filled(1, 1, 0);
    let layout = FrameLayout::packed(PixelFormat::Yuyv, 1280, 720);
    let e = conv.convert(&layout, &[0u8; 1000], &mut out).unwrap_err();
    assert_eq!(
        e,
        ConvertError::Short {
            format: PixelFormat::Yuyv,
            width_px: 1280,
            height_px: 720,
            stride_bytes: 2560,
            expected: 1280 * 720 * 2,
            got: 1000
        }
    );
    let text = e.to_string();
    assert!(
        text.contains("YUYV frame of 1280x720 px")
            && text.contains("1843200")
            && text.contains("got 1000"),
        "{text}"
    );
    let odd = FrameLayout::packed(PixelFormat::Yuyv, 641, 480);
    let e = conv
        .convert(&odd, &[0u8; 641 * 480 * 2], &mut out)
        .unwrap_err();
    assert!(
        e.to_string()
            .contains("YUYV frame of 641x480 px: an odd width"),
        "{e}"
    );
    let narrow = FrameLayout {
        format: PixelFormat::Grey,
        width_px: 640,
        height_px: 480,
        stride_bytes: 600,
    };
    let e = conv
        .convert(&narrow, &[0u8; 640 * 480], &mut out)
        .unwrap_err();
    assert!(
        e.to_string()
            .contains("stride of 600 bytes is shorter than a row (640 bytes)"),
        "{e}"
    );
}

#[test]
fn mjpeg_decodes_to_grey_within_tolerance_and_without_huffman_tables() {
    let (w, h) = (320u32, 240u32);
    let truth = scene(w, h);
    let jpeg = encode_jpeg(&truth, w, h, 90);
    let layout = FrameLayout::packed(PixelFormat::Mjpeg, w, h);
    let mut conv = Converter::new();
    let mut out = GreyImage::filled(1, 1, 0);
    conv.convert(&layout, &jpeg, &mut out).unwrap();
    assert_eq!((out.width(), out.height()), (w, h));
    let err = mean_abs_diff(out.data(), &truth);
    assert!(err < 2.0, "mean error {err:.2} grey levels");
    let with_tables = out.data().to_vec();

    // The same frame as a UVC camera sends it: no DHT segment, the standard tables implied.
    let bare = strip_huffman_tables(&jpeg);
    assert!(bare.len() < jpeg.len() && !bare.windows(2).any(|p| p == [0xFF, 0xC4]));
    conv.convert(&layout, &bare, &mut out).unwrap();
    assert_eq!(
        out.data(),
        &with_tables[..],
        "the spliced standard tables decode identically"
    );

    // Drivers pad MJPEG buffers with zeros after the end marker.
    let mut padded = jpeg.clone();
    padded.extend_from_slice(&[0u8; 4096]);
    conv.convert(&layout, &padded, &mut out).unwrap();
    assert_eq!(out.data(), &with_tables[..]);
}

#[test]
fn truncated_wrong_size_and_garbage_mjpeg_frames_are_errors() {
    let (w, h) = (320u32, 240u32);
    let jpeg = encode_jpeg(&scene(w, h), w, h, 90);
    let layout = FrameLayout::packed(PixelFormat::Mjpeg, w, h);
    let mut conv = Converter::new();
    let mut out = GreyImage::filled(w, h, 0);

    let half = &jpeg[..jpeg.len() / 2];
    let e = conv
        .convert(&layout, half, &mut out)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("MJPEG frame of {} bytes", half.len())) && e.contains("truncated"),
        "{e}"
    );
    let e = conv
        .convert(&layout, &[0u8; 500], &mut out)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("MJPEG frame of 500 bytes") && e.contains("start-of-image"),
        "{e}"
    );
    let e = conv
        .convert(&layout, &[], &mut out)
        .unwrap_err()
        .to_string();
    assert!(e.contains("MJPEG frame of 0 bytes"), "{e}");

    for (sw, sh) in [(640, 480), (160, 120)] {
        let other = FrameLayout::packed(PixelFormat::Mjpeg, sw, sh);
        let e = conv.convert(&other, &jpeg, &mut out).unwrap_err();
        assert_eq!(
            e,
            ConvertError::MjpegSize {
                width_px: sw,
                height_px: sh,
                got_width_px: 320,
                got_height_px: 240
            }
        );
        assert!(
            e.to_string()
                .contains(&format!("stream was set to {sw}x{sh} px")),
            "{e}"
        );
    }

    // Headers intact, the entropy-coded data overwritten by a marker-free pattern.
    let mut corrupt = jpeg.clone();
    let sos = corrupt.windows(2).position(|p| p == [0xFF, 0xDA]).unwrap();
    let n = corrupt.len();
    for b in &mut corrupt[sos + 20..n - 2] {
        *b = 0x00;
    }
    // Either refused or decoded; never a panic, and the image keeps its size.
    let _ = conv.convert(&layout, &corrupt, &mut out);
    assert_eq!((out.width(), out.height()), (w, h));
}

#[test]
fn the_output_buffer_is_reused_across_frames() {
    let (w, h) = (64u32, 48u32);
    let layout = FrameLayout::packed(PixelFormat::Yuyv, w, h);
    let bytes = vec![9u8; (w * h * 2) as usize];
    let jpeg = encode_jpeg(&scene(w, h), w, h, 90);
    let mjpeg = FrameLayout::packed(PixelFormat::Mjpeg, w, h);
    let mut conv = Converter::new();
    let mut out = GreyImage::filled(w, h, 0);
    let at = out.data().as_ptr();
    for _ in 0..3 {
        conv.convert(&layout, &bytes, &mut out).unwrap();
        conv.convert(&mjpeg, &jpeg, &mut out).unwrap();
        assert_eq!(out.data().as_ptr(), at, "the same pixel buffer every frame");
    }
}

fn options() -> CameraOptions {
    CameraOptions::new(640, 480, 10.0)
}

#[test]
fn v4l2_missing_device_names_it_and_what_to_do() {
    let e = V4l2Source::open(Path::new("/dev/video99"), &options()).unwrap_err();
    let text = e.to_string();
    assert!(
        text.starts_with("v4l2:/dev/video99: no such device")
            && text.contains("V4L2 devices here:")
            && text.contains("v4l2-ctl --list-devices"),
        "{text}"
    );
    // Through the frame-source error, the source is named once.
    let c: CaptureError = e.into();
    let text = c.to_string();
    assert!(
        text.starts_with("camera source 'v4l2:/dev/video99': no such device"),
        "{text}"
    );
}

#[test]
fn v4l2_refuses_what_is_not_a_capture_device() {
    // A character device that is no V4L2 device.
    let e = V4l2Source::open(Path::new("/dev/null"), &options())
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("v4l2:/dev/null: not a V4L2 device (VIDIOC_QUERYCAP"),
        "{e}"
    );
    // A plain file.
    let dir = crate::support::scratch_dir("cameras_plain_file");
    let file = dir.join("video0");
    std::fs::write(&file, b"not a camera").unwrap();
    let e = V4l2Source::open(&file, &options()).unwrap_err().to_string();
    assert!(
        e.contains("not a V4L2 device (not a character device file)"),
        "{e}"
    );
    // Options no camera can meet are refused before the device is touched.
    let mut bad = options();
    bad.fps = 0.0;
    let e = V4l2Source::open(Path::new("/dev/video99"), &bad)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("fps must be above 0 and at most 1000, got 0"),
        "{e}"
    );
}

/// Captures from every `/dev/video*` capture node that opens at 640x480. The build machines have
/// no camera: run it where one is (`cargo test --test it cameras::v4l2_real -- --ignored`); the
/// VM stage (`scripts/vm-test.sh`) runs the capture against real kernel drivers.
#[test]
#[ignore = "needs a V4L2 camera (/dev/video*); run with --ignored where one is"]
fn v4l2_real_capture_where_a_camera_is_there() {
    let mut nodes: Vec<_> = std::fs::read_dir("/dev")
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("video"))
        })
        .collect();
    nodes.sort();
    assert!(
        !nodes.is_empty(),
        "no /dev/video* here: this test needs a V4L2 camera"
    );
    let mut errors = Vec::new();
    let mut captured = 0;
    for node in &nodes {
        let mut source = match V4l2Source::open(node, &options()) {
            Ok(s) => s,
            Err(e) => {
                errors.push(e.to_string());
                continue;
            }
        };
        for i in 0..10u64 {
            let frame = source
                .next_frame()
                .unwrap_or_else(|e| panic!("{}: {e}", node.display()))
                .expect("a camera never ends");
            assert_eq!(frame.index, i);
            assert_eq!((frame.image.width(), frame.image.height()), (640, 480));
        }
        eprintln!("{}: 10 frames, {:?}", node.display(), source.negotiated());
        captured += 1;
    }
    assert!(captured > 0, "no /dev/video* node captured: {errors:#?}");
}

#[cfg(feature = "libcamera")]
#[test]
fn libcamera_unknown_index_names_it_and_the_cameras_found() {
    use cellwatch::capture::libcamera::LibcameraSource;
    let e = LibcameraSource::open(99, &options())
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("libcamera:99: no camera 99; cameras found: "),
        "{e}"
    );
}
