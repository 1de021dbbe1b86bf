//! Marker rigs: any rigid set of ArUco markers, each given by the rig-frame coordinates (mm) of
//! its four corners in OpenCV's detector order (top-left, top-right, bottom-right, bottom-left
//! of the printed marker, seen from the front). Owns their validation, the `[[board]]` TOML
//! tables of session.toml / rigs files, and generators for planar grids, cubes and the paper's
//! 3D gridboard. Pure; reading a file is the only IO.
#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > 0.0)` is meant: it also rejects NaN.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use nalgebra::{Rotation3, Unit, Vector3};
use serde::Deserialize;

use super::dictionary::DictionaryKind;
use super::VisionError;

/// One marker of a rig: its id in the rig's dictionary and its corners in the rig frame (mm),
/// ordered top-left, top-right, bottom-right, bottom-left as seen from the front.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigMarker {
    pub id: u32,
    pub corners_mm: [Vector3<f64>; 4],
}

impl RigMarker {
    /// Mean side length (mm) of the marker's black square.
    pub fn side_mm(&self) -> f64 {
        (0..4)
            .map(|i| (self.corners_mm[(i + 1) % 4] - self.corners_mm[i]).norm())
            .sum::<f64>()
            / 4.0
    }

    /// Centre of the marker (mm, rig frame).
    pub fn centre_mm(&self) -> Vector3<f64> {
        self.corners_mm.iter().sum::<Vector3<f64>>() / 4.0
    }

    /// Unit vector along the printed marker's rows (left to right), rig frame.
    pub fn right(&self) -> Vector3<f64> {
        (self.corners_mm[1] - self.corners_mm[0] + self.corners_mm[2] - self.corners_mm[3])
            .normalize()
    }

    /// Unit vector along the printed marker's columns, from bottom to top, rig frame.
    pub fn up(&self) -> Vector3<f64> {
        (self.corners_mm[0] - self.corners_mm[3] + self.corners_mm[1] - self.corners_mm[2])
            .normalize()
    }

    /// Unit normal of the printed side (points from the paper towards a viewer in front).
    pub fn front_normal(&self) -> Vector3<f64> {
        self.right().cross(&self.up()).normalize()
    }

    /// A marker of side `side_mm` centred at `centre_mm` with the given in-plane axes
    /// (`right` x `up` is the front normal).
    pub fn from_centre(
        id: u32,
        centre_mm: Vector3<f64>,
        right: Vector3<f64>,
        up: Vector3<f64>,
        side_mm: f64,
    ) -> Self {
        let (r, u) = (
            right.normalize() * side_mm / 2.0,
            up.normalize() * side_mm / 2.0,
        );
        RigMarker {
            id,
            corners_mm: [
                centre_mm - r + u,
                centre_mm + r + u,
                centre_mm + r - u,
                centre_mm - r - u,
            ],
        }
    }

    /// Why the four corners are not a planar square, if they are not.
    fn shape_problem(&self) -> Option<String> {
        let c = &self.corners_mm;
        if c.iter().any(|p| !p.iter().all(|v| v.is_finite())) {
            return Some("a corner coordinate is not a finite number".into());
        }
        for p in c {
            for v in p.iter() {
                if let Err(e) = crate::limits::position_mm(*v) {
                    return Some(format!("a corner coordinate {e}"));
                }
            }
        }
        let sides: Vec<f64> = (0..4).map(|i| (c[(i + 1) % 4] - c[i]).norm()).collect();
        let side = sides.iter().sum::<f64>() / 4.0;
        if !(side > 1e-6) {
            return Some("the corners coincide (zero size)".into());
        }
        let tol = 1e-3 * side + 0.01;
        let off_plane = (c[3] - c[0])
            .dot(&(c[1] - c[0]).cross(&(c[2] - c[0])).normalize())
            .abs();
        if !off_plane.is_finite() || off_plane > tol {
            return Some(format!("the corners are not planar (bottom-left is {off_plane:.3} mm off the plane of the others)"));
        }
        let diag = [(c[2] - c[0]).norm(), (c[3] - c[1]).norm()];
        if sides.iter().any(|s| (s - side).abs() > tol)
            || diag.iter().any(|d| (d - side * 2f64.sqrt()).abs() > tol)
        {
            return Some(format!(
                "the corners are not a square: sides {:.3}, {:.3}, {:.3}, {:.3} mm, diagonals {:.3}, {:.3} mm",
                sides[0], sides[1], sides[2], sides[3], diag[0], diag[1]
            ));
        }
        None
    }
}

/// A rigid set of markers from one dictionary; its frame is the frame the corners are given in.
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    pub name: String,
    pub dictionary: DictionaryKind,
    pub markers: Vec<RigMarker>,
}

impl Rig {
    /// A validated rig: at least one marker, unique ids held by the dictionary, every marker a
    /// planar square.
    pub fn new(
        name: &str,
        dictionary: DictionaryKind,
        markers: Vec<RigMarker>,
    ) -> Result<Self, VisionError> {
        let rig = Rig {
            name: name.to_string(),
            dictionary,
            markers,
        };
        rig.validate()?;
        Ok(rig)
    }

    /// Checks the rig; the error names the rig, the marker and what is wrong.
    pub fn validate(&self) -> Result<(), VisionError> {
        let err = |message: String| VisionError::Rig {
            rig: self.name.clone(),
            message,
        };
        if self.name.trim().is_empty() {
            return Err(err("the rig has an empty name".into()));
        }
        // A name is one line of text: it is shown in logs, reports and SVG labels.
        if let Some(c) = self.name.chars().find(|c| c.is_control()) {
            return Err(err(format!(
                "the rig's name has a control character (U+{:04X}); a name is one line of text",
                c as u32
            )));
        }
        if self.markers.is_empty() {
            return Err(err("the rig has no markers".into()));
        }
        let mut seen = HashSet::new();
        for (k, m) in self.markers.iter().enumerate() {
            if !seen.insert(m.id) {
                return Err(err(format!("marker {k}: id {} appears twice", m.id)));
            }
            if m.id >= self.dictionary.count {
                return Err(err(format!(
                    "marker {k}: id {} is not in {} (it holds ids 0..{})",
                    m.id,
                    self.dictionary.name,
                    self.dictionary.count - 1
                )));
            }
            if let Some(problem) = m.shape_problem() {
                return Err(err(format!("marker {k} (id {}): {problem}", m.id)));
            }
        }
        if let Some(k) = self.mirrored_marker() {
            let m = &self.markers[k];
            return Err(err(format!(
                "marker {k} (id {}) lies in the plane of the rig's other markers but faces the other way: its corners are mirrored (they run round the other way). No camera sees it together with the others, so it would never be used. List the corners top-left, top-right, bottom-right, bottom-left of the printed marker as seen from its front; a marker on the back of a board lies the board's thickness behind the front ones",
                m.id
            )));
        }
        Ok(())
    }

    /// In a rig whose corners all lie in one plane (within 0.01 mm), the index of a marker that
    /// faces the other way from the rest (the first of the minority; on a tie, the first that
    /// faces away from marker 0). Such a marker cannot be seen together with the others: its
    /// corners were listed mirrored. Rigs that are not flat can face any way.
    fn mirrored_marker(&self) -> Option<usize> {
        let first = self.markers.first()?;
        let (n, p0) = (first.front_normal(), first.corners_mm[0]);
        let flat = self
            .markers
            .iter()
            .all(|m| m.corners_mm.iter().all(|p| (p - p0).dot(&n).abs() < 0.01));
        if !flat {
            return None;
        }
        let away = |m: &RigMarker| m.front_normal().dot(&n) < 0.0;
        let facing_away = self.markers.iter().filter(|m| away(m)).count();
        if facing_away == 0 {
            return None;
        }
        if facing_away > self.markers.len() - facing_away {
            Some(0)
        } else {
            self.markers.iter().position(away)
        }
    }

    /// The marker with this id.
    pub fn marker(&self, id: u32) -> Option<&RigMarker> {
        self.markers.iter().find(|m| m.id == id)
    }

    /// Whether every corner lies on one plane (within 0.01 mm) with all markers facing the
    /// same way: the rig can be printed on one sheet and its pose has the planar ambiguity.
    pub fn is_planar(&self) -> bool {
        let n = self.markers[0].front_normal();
        let p0 = self.markers[0].corners_mm[0];
        self.markers.iter().all(|m| {
            m.front_normal().dot(&n) > 1.0 - 1e-6
                && m.corners_mm.iter().all(|p| (p - p0).dot(&n).abs() < 0.01)
        })
    }

    /// A planar grid of `cols` x `rows` markers of side `marker_mm` separated by `gap_mm`,
    /// centred on the rig origin in its z = 0 plane, x to the right, y up, facing +z. Ids
    /// start at `first_id` in the top-left corner and run along rows.
    pub fn planar_grid(
        name: &str,
        dictionary: DictionaryKind,
        cols: u32,
        rows: u32,
        marker_mm: f64,
        gap_mm: f64,
        first_id: u32,
    ) -> Result<Self, VisionError> {
        let pitch = marker_mm + gap_mm;
        let mut markers = Vec::new();
        for r in 0..rows {
            for c in 0..cols {
                let centre = Vector3::new(
                    (c as f64 - (cols as f64 - 1.0) / 2.0) * pitch,
                    ((rows as f64 - 1.0) / 2.0 - r as f64) * pitch,
                    0.0,
                );
                markers.push(RigMarker::from_centre(
                    first_id + r * cols + c,
                    centre,
                    Vector3::x(),
                    Vector3::y(),
                    marker_mm,
                ));
            }
        }
        Rig::new(name, dictionary, markers)
    }

    /// A cube of edge `edge_mm` centred on the rig origin with one marker of side `marker_mm`
    /// centred on each of five faces: +z (top, id `first_id`), then +x, +y, -x, -y. The -z face
    /// is left free for mounting. Side markers are upright (their "up" is +z); the top marker's
    /// "up" is +y.
    pub fn cube(
        name: &str,
        dictionary: DictionaryKind,
        edge_mm: f64,
        marker_mm: f64,
        first_id: u32,
    ) -> Result<Self, VisionError> {
        let h = edge_mm / 2.0;
        let faces: [(Vector3<f64>, Vector3<f64>); 5] = [
            (Vector3::z(), Vector3::y()),
            (Vector3::x(), Vector3::z()),
            (Vector3::y(), Vector3::z()),
            (-Vector3::x(), Vector3::z()),
            (-Vector3::y(), Vector3::z()),
        ];
        let markers = faces
            .iter()
            .enumerate()
            .map(|(k, (normal, up))| {
                // right x up = normal, so right = up x normal.
                let right = up.cross(normal);
                RigMarker::from_centre(first_id + k as u32, normal * h, right, *up, marker_mm)
            })
            .collect();
        Rig::new(name, dictionary, markers)
    }

    /// Three faces of a cube of edge `edge_mm` meeting at one corner, a marker of side
    /// `marker_mm` centred on each: +z (id `first_id`, "up" +y), +x and +y (upright, "up" +z).
    /// A camera off the (+x, +y, +z) diagonal sees all three at once, at different angles,
    /// so the pose holds where one face is seen edge-on: a tool rig for the flange.
    pub fn three_face(
        name: &str,
        dictionary: DictionaryKind,
        edge_mm: f64,
        marker_mm: f64,
        first_id: u32,
    ) -> Result<Self, VisionError> {
        let cube = Self::cube(name, dictionary, edge_mm, marker_mm, first_id)?;
        let markers = cube.markers.into_iter().take(3).collect();
        Rig::new(name, dictionary, markers)
    }

    /// The paper's 3D gridboard: five 70 mm markers, one flat at the origin facing +z, four
    /// centred 100 mm out along +x, +y, -x, -y (ids `first_id` + 0, 1, 2, 3, 4 in that order).
    /// Each outer marker is tilted 15 deg about the axis through its centre tangent to the
    /// circle, with its OUTER edge lowered (towards -z), so the outer markers face slightly
    /// outwards. All markers keep "up" roughly along +y.
    pub fn gridboard_3d(
        name: &str,
        dictionary: DictionaryKind,
        first_id: u32,
    ) -> Result<Self, VisionError> {
        Self::gridboard_3d_with(name, dictionary, first_id, 70.0, 100.0, 15f64.to_radians())
    }

    /// [`Rig::gridboard_3d`] with its dimensions as parameters (mm, rad).
    pub fn gridboard_3d_with(
        name: &str,
        dictionary: DictionaryKind,
        first_id: u32,
        marker_mm: f64,
        offset_mm: f64,
        tilt_rad: f64,
    ) -> Result<Self, VisionError> {
        let mut markers = vec![RigMarker::from_centre(
            first_id,
            Vector3::zeros(),
            Vector3::x(),
            Vector3::y(),
            marker_mm,
        )];
        let outward = [Vector3::x(), Vector3::y(), -Vector3::x(), -Vector3::y()];
        for (k, u) in outward.iter().enumerate() {
            // Rotating by +tilt about z x u maps u to u cos - z sin: the outer edge goes down.
            let axis = Unit::new_normalize(Vector3::z().cross(u));
            let rot = Rotation3::from_axis_angle(&axis, tilt_rad);
            markers.push(RigMarker::from_centre(
                first_id + 1 + k as u32,
                u * offset_mm,
                rot * Vector3::x(),
                rot * Vector3::y(),
                marker_mm,
            ));
        }
        Rig::new(name, dictionary, markers)
    }
}

#[derive(Deserialize)]
struct RawRigFile {
    #[serde(default)]
    board: Vec<RawBoard>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBoard {
    name: String,
    dictionary: String,
    #[serde(default)]
    marker: Vec<RawMarker>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMarker {
    id: i64,
    corners_mm: Vec<Vec<f64>>,
}

/// Parses and validates the `[[board]]` tables of a TOML text; `path` names it in errors.
pub fn rigs_from_toml_str(text: &str, path: &Path) -> Result<Vec<Rig>, VisionError> {
    let err = |message: String| VisionError::RigFile {
        path: path.to_path_buf(),
        message,
    };
    let raw: RawRigFile =
        toml::from_str(text).map_err(|e| err(e.to_string().trim_end().to_string()))?;
    let mut rigs = Vec::new();
    for (b, board) in raw.board.iter().enumerate() {
        let at = format!("[[board]] {} ('{}')", b + 1, board.name);
        let dictionary = DictionaryKind::from_name(&board.dictionary)
            .map_err(|e| err(format!("{at}: dictionary: {e}")))?;
        let mut markers = Vec::new();
        for (k, m) in board.marker.iter().enumerate() {
            let at = format!("{at}, [[board.marker]] {}", k + 1);
            if m.id < 0 || m.id > u32::MAX as i64 {
                return Err(err(format!(
                    "{at}: id {} must be a non-negative whole number",
                    m.id
                )));
            }
            if m.corners_mm.len() != 4 || m.corners_mm.iter().any(|c| c.len() != 3) {
                return Err(err(format!(
                    "{at} (id {}): corners_mm must be four [x, y, z] corners (mm)",
                    m.id
                )));
            }
            let c =
                |i: usize| Vector3::new(m.corners_mm[i][0], m.corners_mm[i][1], m.corners_mm[i][2]);
            markers.push(RigMarker {
                id: m.id as u32,
                corners_mm: [c(0), c(1), c(2), c(3)],
            });
        }
        let rig =
            Rig::new(&board.name, dictionary, markers).map_err(|e| err(format!("{at}: {e}")))?;
        rigs.push(rig);
    }
    validate_rig_set(&rigs).map_err(|e| err(e.to_string()))?;
    Ok(rigs)
}

/// Checks a set of rigs that are detected together: unique names, and no (dictionary, id)
/// used by two rigs (a detection could not be assigned).
pub fn validate_rig_set(rigs: &[Rig]) -> Result<(), VisionError> {
    let mut names = HashSet::new();
    let mut owner: HashMap<(i32, u32), &str> = HashMap::new();
    for rig in rigs {
        if !names.insert(rig.name.as_str()) {
            return Err(VisionError::Rig {
                rig: rig.name.clone(),
                message: "two rigs have this name".into(),
            });
        }
        for m in &rig.markers {
            if let Some(other) = owner.insert((rig.dictionary.opencv_id, m.id), &rig.name) {
                return Err(VisionError::Rig {
                    rig: rig.name.clone(),
                    message: format!(
                        "marker id {} of {} is also used by rig '{other}'",
                        m.id, rig.dictionary.name
                    ),
                });
            }
        }
    }
    Ok(())
}

/// The rigs as `[[board]]` TOML tables (what [`rigs_from_toml_str`] reads).
pub fn rigs_to_toml(rigs: &[Rig]) -> String {
    let mut s = String::new();
    for rig in rigs {
        // The name as a TOML string: a quote or a backslash in it is escaped.
        s.push_str(&format!(
            "[[board]]\nname = {}\ndictionary = \"{}\"\n",
            toml::Value::String(rig.name.clone()),
            rig.dictionary.name
        ));
        for m in &rig.markers {
            let c: Vec<String> = m
                .corners_mm
                .iter()
                .map(|p| {
                    format!(
                        "[{:?}, {:?}, {:?}]",
                        round_mm(p.x),
                        round_mm(p.y),
                        round_mm(p.z)
                    )
                })
                .collect();
            s.push_str(&format!(
                "[[board.marker]]\nid = {}\ncorners_mm = [{}]\n",
                m.id,
                c.join(", ")
            ));
        }
        s.push('\n');
    }
    s
}

/// Rounds to 1e-9 mm so generated coordinates print without float noise (e.g. 1e-15 for 0).
fn round_mm(v: f64) -> f64 {
    let r = (v * 1e9).round() / 1e9;
    if r == 0.0 {
        0.0
    } else {
        r
    }
}

/// Every marker of a rig set as (dictionary, id), for [`crate::vision::MarkerPatterns::for_markers`].
pub fn marker_keys(rigs: &[Rig]) -> impl Iterator<Item = (DictionaryKind, u32)> + '_ {
    rigs.iter()
        .flat_map(|rig| rig.markers.iter().map(move |m| (rig.dictionary, m.id)))
}
