//! OpenCV's predefined ArUco dictionaries: their names, marker sizes and id counts (a pure
//! table, used to validate rigs without OpenCV), and the marker bit patterns, read once from
//! OpenCV (`cv::aruco::drawMarker`) for the renderer and the SVG printer, which then work on
//! plain Rust data.

use std::collections::HashMap;

use opencv::core::{Mat, MatTraitConst};

use super::VisionError;

/// One of OpenCV's predefined dictionaries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct DictionaryKind {
    /// OpenCV's name, e.g. `DICT_6X6_250`.
    pub name: &'static str,
    /// The value of `cv::aruco::PREDEFINED_DICTIONARY_NAME`.
    pub opencv_id: i32,
    /// Data bits per side (6 for 6X6), not counting the one-cell black border.
    pub marker_bits: u32,
    /// Number of markers: ids 0..count-1.
    pub count: u32,
}

const TABLE: [(&str, i32, u32, u32); 21] = [
    ("DICT_4X4_50", 0, 4, 50),
    ("DICT_4X4_100", 1, 4, 100),
    ("DICT_4X4_250", 2, 4, 250),
    ("DICT_4X4_1000", 3, 4, 1000),
    ("DICT_5X5_50", 4, 5, 50),
    ("DICT_5X5_100", 5, 5, 100),
    ("DICT_5X5_250", 6, 5, 250),
    ("DICT_5X5_1000", 7, 5, 1000),
    ("DICT_6X6_50", 8, 6, 50),
    ("DICT_6X6_100", 9, 6, 100),
    ("DICT_6X6_250", 10, 6, 250),
    ("DICT_6X6_1000", 11, 6, 1000),
    ("DICT_7X7_50", 12, 7, 50),
    ("DICT_7X7_100", 13, 7, 100),
    ("DICT_7X7_250", 14, 7, 250),
    ("DICT_7X7_1000", 15, 7, 1000),
    ("DICT_ARUCO_ORIGINAL", 16, 5, 1024),
    ("DICT_APRILTAG_16h5", 17, 4, 30),
    ("DICT_APRILTAG_25h9", 18, 5, 35),
    ("DICT_APRILTAG_36h10", 19, 6, 2320),
    ("DICT_APRILTAG_36h11", 20, 6, 587),
];

impl DictionaryKind {
    /// Looks up an OpenCV predefined dictionary by name (exact, or ignoring case).
    pub fn from_name(name: &str) -> Result<Self, VisionError> {
        TABLE
            .iter()
            .find(|(n, ..)| n.eq_ignore_ascii_case(name.trim()))
            .map(|&(name, opencv_id, marker_bits, count)| DictionaryKind {
                name,
                opencv_id,
                marker_bits,
                count,
            })
            .ok_or_else(|| VisionError::UnknownDictionary(name.to_string()))
    }

    /// Every predefined dictionary of OpenCV 4.6.
    pub fn all() -> impl Iterator<Item = DictionaryKind> {
        TABLE
            .iter()
            .map(|&(name, opencv_id, marker_bits, count)| DictionaryKind {
                name,
                opencv_id,
                marker_bits,
                count,
            })
    }

    /// Cells per side of the printed marker including its one-cell black border.
    pub fn cells(&self) -> u32 {
        self.marker_bits + 2
    }

    pub(crate) fn opencv(
        &self,
    ) -> Result<opencv::core::Ptr<opencv::aruco::Dictionary>, VisionError> {
        opencv::aruco::get_predefined_dictionary_i32(self.opencv_id)
            .map_err(|e| VisionError::opencv("getPredefinedDictionary", e))
    }
}

/// The printed cells of one marker, border included: `cells` x `cells`, row-major from the
/// top-left as seen from the front; `true` is black.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerPattern {
    pub cells: u32,
    pub black: Vec<bool>,
}

impl MarkerPattern {
    /// Whether the cell at (column, row) is black.
    #[inline]
    pub fn is_black(&self, col: u32, row: u32) -> bool {
        self.black[(row * self.cells + col) as usize]
    }

    /// The pattern of one marker, from OpenCV's dictionary.
    pub fn from_opencv(dictionary: DictionaryKind, id: u32) -> Result<Self, VisionError> {
        if id >= dictionary.count {
            return Err(VisionError::Usage(format!(
                "id {id} is not in {} (ids 0..{})",
                dictionary.name,
                dictionary.count - 1
            )));
        }
        let dict = dictionary.opencv()?;
        let cells = dictionary.cells();
        let mut img = Mat::default();
        // One pixel per cell: the drawn image is the bit grid itself.
        opencv::aruco::draw_marker(&dict, id as i32, cells as i32, &mut img, 1)
            .map_err(|e| VisionError::opencv("drawMarker", e))?;
        let mut black = Vec::with_capacity((cells * cells) as usize);
        for r in 0..cells as i32 {
            for c in 0..cells as i32 {
                let v = *img
                    .at_2d::<u8>(r, c)
                    .map_err(|e| VisionError::opencv("drawMarker", e))?;
                black.push(v < 128);
            }
        }
        Ok(MarkerPattern { cells, black })
    }
}

/// Bit patterns of the markers of a set of rigs, keyed by (dictionary, id).
#[derive(Debug, Clone, Default)]
pub struct MarkerPatterns {
    patterns: HashMap<(i32, u32), MarkerPattern>,
}

impl MarkerPatterns {
    /// Reads the patterns of the given markers (dictionary, id) from OpenCV, each once; a rig
    /// set's markers are [`crate::vision::rig::marker_keys`].
    pub fn for_markers(
        markers: impl IntoIterator<Item = (DictionaryKind, u32)>,
    ) -> Result<Self, VisionError> {
        let mut p = MarkerPatterns::default();
        for (dictionary, id) in markers {
            let key = (dictionary.opencv_id, id);
            if let std::collections::hash_map::Entry::Vacant(e) = p.patterns.entry(key) {
                e.insert(MarkerPattern::from_opencv(dictionary, id)?);
            }
        }
        Ok(p)
    }

    /// Adds a pattern given as data (e.g. a custom test pattern).
    pub fn insert(&mut self, dictionary: DictionaryKind, id: u32, pattern: MarkerPattern) {
        self.patterns.insert((dictionary.opencv_id, id), pattern);
    }

    /// The pattern of one marker, if loaded.
    pub fn get(&self, dictionary: DictionaryKind, id: u32) -> Option<&MarkerPattern> {
        self.patterns.get(&(dictionary.opencv_id, id))
    }
}
