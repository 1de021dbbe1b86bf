//! Camera source specifications: the `[camera] source` forms (`images:<dir>`,
//! `sim:default`, `sim:<scenario.toml>`, `v4l2:/dev/videoN`, `libcamera:<index>`) parsed, with
//! paths resolved against the config's directory. The one type both configs validate into and
//! [`super::open`] makes a source from.
//!
//! Must not touch: opening anything (that is [`super::open`]'s).

use std::fmt;
use std::path::{Path, PathBuf};

use super::CaptureError;

/// A parsed `[camera] source` value. Paths are resolved against the config file's directory.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraSourceSpec {
    /// `images:<dir>`
    Images(PathBuf),
    /// `sim:<scenario>`
    Sim(SimScenario),
    /// `v4l2:/dev/videoN`: a V4L2 camera (`v4l2`).
    V4l2(PathBuf),
    /// `libcamera:<index>`: a libcamera camera (`libcamera`, cargo feature `libcamera`).
    Libcamera(u32),
}

/// The virtual cells `sim:` can render.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SimScenario {
    /// [`crate::sim::virtual_cell::VirtualCell::new`] for the config's robot, one camera.
    Default,
    /// A scenario file (`crate::sim::scenario`): the appliance's virtual cell with its
    /// timeline of moves.
    File(PathBuf),
}

/// The schemes the parser knows but this build has no source for yet.
const NOT_YET: [&str; 1] = ["video"];

impl CameraSourceSpec {
    /// Parses `scheme:rest`; `base_dir` is the directory relative paths are relative to.
    pub fn parse(spec: &str, base_dir: &Path) -> Result<Self, CaptureError> {
        let bad = |message: String| CaptureError::Spec {
            spec: spec.to_string(),
            message,
        };
        let Some((scheme, rest)) = spec.split_once(':') else {
            return Err(bad(
                "expected <scheme>:<argument>, e.g. images:frames or sim:default".into(),
            ));
        };
        match scheme {
            "images" => {
                if rest.trim().is_empty() {
                    return Err(bad("images: needs a directory, e.g. images:frames".into()));
                }
                Ok(CameraSourceSpec::Images(base_dir.join(rest)))
            }
            "sim" => match rest {
                "default" => Ok(CameraSourceSpec::Sim(SimScenario::Default)),
                "" => Err(bad("sim: needs a scenario: default, or a scenario file (sim:scenario.toml)".into())),
                file => Ok(CameraSourceSpec::Sim(SimScenario::File(base_dir.join(file)))),
            },
            "v4l2" => {
                if !rest.starts_with('/') {
                    return Err(bad("v4l2: needs a device path, e.g. v4l2:/dev/video0".into()));
                }
                Ok(CameraSourceSpec::V4l2(PathBuf::from(rest)))
            }
            "libcamera" => rest
                .parse::<u32>()
                .map(CameraSourceSpec::Libcamera)
                .map_err(|_| bad(format!("libcamera: needs a camera index, e.g. libcamera:0 (got '{rest}')"))),
            s if NOT_YET.contains(&s) => Err(bad(format!(
                "'{s}:' sources are not supported by this build yet; use v4l2:, libcamera:, images: or sim:"
            ))),
            other => Err(bad(format!(
                "unknown scheme '{other}' (expected v4l2:/dev/videoN, libcamera:<index>, \
                 images:<dir> or sim:<scenario>)"
            ))),
        }
    }
}

impl CameraSourceSpec {
    /// Whether frames come from a live camera (timed by the monotonic clock) rather than from
    /// a recording or a rendered cell (timed by their frame index).
    pub fn is_live(&self) -> bool {
        matches!(
            self,
            CameraSourceSpec::V4l2(_) | CameraSourceSpec::Libcamera(_)
        )
    }
}

impl fmt::Display for CameraSourceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CameraSourceSpec::Images(dir) => write!(f, "images:{}", dir.display()),
            CameraSourceSpec::Sim(SimScenario::Default) => write!(f, "sim:default"),
            CameraSourceSpec::Sim(SimScenario::File(p)) => write!(f, "sim:{}", p.display()),
            CameraSourceSpec::V4l2(p) => write!(f, "v4l2:{}", p.display()),
            CameraSourceSpec::Libcamera(i) => write!(f, "libcamera:{i}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_bad_ones_say_why() {
        let base = Path::new("/etc/cell");
        assert_eq!(
            CameraSourceSpec::parse("images:frames", base).unwrap(),
            CameraSourceSpec::Images(PathBuf::from("/etc/cell/frames"))
        );
        assert_eq!(
            CameraSourceSpec::parse("images:/abs/dir", base).unwrap(),
            CameraSourceSpec::Images(PathBuf::from("/abs/dir"))
        );
        assert_eq!(
            CameraSourceSpec::parse("sim:default", base).unwrap(),
            CameraSourceSpec::Sim(SimScenario::Default)
        );
        assert_eq!(
            CameraSourceSpec::parse("sim:scenario.toml", base).unwrap(),
            CameraSourceSpec::Sim(SimScenario::File(PathBuf::from("/etc/cell/scenario.toml")))
        );
        assert_eq!(
            CameraSourceSpec::parse("v4l2:/dev/video0", base).unwrap(),
            CameraSourceSpec::V4l2(PathBuf::from("/dev/video0"))
        );
        assert_eq!(
            CameraSourceSpec::parse("libcamera:1", base).unwrap(),
            CameraSourceSpec::Libcamera(1)
        );
        for (spec, needle) in [
            ("webcam:0", "unknown scheme 'webcam'"),
            ("frames", "expected <scheme>:<argument>"),
            ("images:", "needs a directory"),
            ("sim:", "needs a scenario"),
            ("v4l2:video0", "needs a device path"),
            ("libcamera:first", "needs a camera index"),
            ("video:run.mp4", "not supported by this build"),
        ] {
            let e = CameraSourceSpec::parse(spec, base).unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains(spec), "{spec}: {e}");
        }
    }
}
