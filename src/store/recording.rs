//! Recordings of `cellwatch record`: a directory of frames (`frame000000.png`, ...) and
//! `timestamps.csv` (`frame,t_s`: seconds since the first frame), which `images:DIR` plays back
//! with its own timing.
//!
//! Must not touch: the frames' pixels (`image_file`), detection.

use std::path::Path;

/// The timestamps file of a recording.
pub const TIMESTAMPS_FILE: &str = "timestamps.csv";

/// The frame times of a recording (`timestamps.csv` in its directory): `Ok(None)` when it
/// has none, an error naming the file and line when the file is there but unusable.
pub fn read_timestamps(dir: &Path) -> Result<Option<Vec<f64>>, String> {
    let path = dir.join(TIMESTAMPS_FILE);
    if !path.exists() {
        return Ok(None);
    }
    let text =
        super::read_file::read_text(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut times = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let bad = |what: &str| format!("{}:{}: {what}", path.display(), i + 1);
        let t: f64 = line
            .split(',')
            .nth(1)
            .and_then(|t| t.trim().parse().ok())
            .ok_or_else(|| bad("expected frame,t_s with t_s in seconds"))?;
        crate::limits::time_s(t).map_err(|e| bad(&e.to_string()))?;
        if times.last().is_some_and(|last| t < *last) {
            return Err(bad("the time goes back"));
        }
        times.push(t);
    }
    Ok(Some(times))
}

/// The time of frame `index` of a recording with these `times` (one per frame, from
/// [`read_timestamps`]), s: its own line's, and beyond the last line the last time plus
/// `1 / fps` a frame, so the clock never goes back (`index / fps` could, after a recording that
/// ran slower than its fps).
pub fn frame_time_s(times: &[f64], index: u64, fps: f64) -> f64 {
    match times.get(index as usize) {
        Some(t) => *t,
        None => match times.last() {
            Some(last) => last + (index + 1 - times.len() as u64) as f64 / fps,
            None => index as f64 / fps,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames beyond timestamps.csv go on from its last time, never back.
    #[test]
    fn frames_beyond_the_recorded_times_go_on_from_the_last_one() {
        let times = [0.0, 0.5, 100.0];
        assert_eq!(frame_time_s(&times, 1, 10.0), 0.5);
        assert_eq!(frame_time_s(&times, 2, 10.0), 100.0);
        assert!((frame_time_s(&times, 3, 10.0) - 100.1).abs() < 1e-9);
        assert!((frame_time_s(&times, 5, 10.0) - 100.3).abs() < 1e-9);
        assert!((frame_time_s(&[], 5, 10.0) - 0.5).abs() < 1e-9);
    }

    #[test]
    fn a_recordings_times_are_read_and_a_bad_file_is_named_with_its_line() {
        let dir = std::env::temp_dir().join(format!("cw-recording-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(read_timestamps(&dir), Ok(None), "no file");
        std::fs::write(
            dir.join(TIMESTAMPS_FILE),
            "frame,t_s\n0,0.000000\n1,0.250000\n2,0.300000\n",
        )
        .unwrap();
        assert_eq!(read_timestamps(&dir), Ok(Some(vec![0.0, 0.25, 0.3])));
        for bad in [
            "frame,t_s\n0,1.0\n1,0.5\n",
            "frame,t_s\n0,x\n",
            "frame,t_s\n0,NaN\n",
        ] {
            std::fs::write(dir.join(TIMESTAMPS_FILE), bad).unwrap();
            let e = read_timestamps(&dir).unwrap_err();
            assert!(e.contains("timestamps.csv:"), "{bad:?}: {e}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
