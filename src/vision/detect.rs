//! Marker detection: ArUco detection with OpenCV
//! (`cv::aruco::detectMarkers`, CORNER_REFINE_NONE) followed by the edge-line corner
//! refinement of `corners`. Per-frame results live in fixed-capacity `heapless` lists: a frame
//! with more than [`MAX_MARKERS`] markers keeps the first ones and counts the rest as dropped.

use opencv::core::{Mat, Point2f, Ptr, Vector};
use opencv::prelude::DetectorParametersTrait;

use super::camera::CameraModel;
use super::corners::refine_corners;
use super::dictionary::DictionaryKind;
use super::image::GreyImage;
use super::rig::Rig;
use super::VisionError;

/// Capacity of the per-frame marker list.
pub const MAX_MARKERS: usize = 64;

impl GreyImage {
    /// A borrowed OpenCV header over the pixels (no copy).
    fn as_mat(&self) -> Result<opencv::boxed_ref::BoxedRef<'_, Mat>, VisionError> {
        Mat::new_rows_cols_with_data(self.height() as i32, self.width() as i32, self.data())
            .map_err(|e| VisionError::opencv("Mat", e))
    }
}

/// One detected marker: dictionary, id and corners (px, OpenCV order TL, TR, BR, BL,
/// pixel-centre convention).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectedMarker {
    pub dictionary: DictionaryKind,
    pub id: u32,
    pub corners_px: [[f64; 2]; 4],
    /// Whether the edge-line refinement succeeded (otherwise the corners are OpenCV's).
    pub refined: bool,
}

/// The markers of one frame.
#[derive(Debug, Clone, Default)]
pub struct Detections {
    pub markers: heapless::Vec<DetectedMarker, MAX_MARKERS>,
    /// Markers detected beyond the capacity and dropped.
    pub dropped: usize,
}

/// Corner refinement applied after OpenCV's detection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CornerRefinement {
    /// OpenCV's corners as detected (CORNER_REFINE_NONE).
    None,
    /// The unbiased edge-line fit of `corners` (default).
    EdgeLines,
    /// OpenCV's CORNER_REFINE_SUBPIX (cornerSubPix): for comparison only; it pulls the
    /// L-corners of a blurred marker towards its centre.
    OpenCvSubpix,
}

/// How a large frame is searched for markers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decimation {
    /// Frames at least [`DECIMATION_MIN_WIDTH_PX`] twice over are searched on a copy reduced
    /// by the largest power of two that keeps it that wide (a 4608x2592 frame at 4x, 1152x648),
    /// and every marker's corners refined on the full frame (default).
    Auto,
    /// Searched at full resolution.
    Off,
}

/// The narrowest a reduced copy is made (px): markers a 1280x720 camera detects on the same
/// cell are as many pixels there, so what the detection finds does not change, and its cost
/// is that of a 720p frame.
pub const DECIMATION_MIN_WIDTH_PX: u32 = 1152;

impl Decimation {
    /// The reduction for a frame `width_px` wide (1: none).
    pub fn factor_for(self, width_px: u32) -> u32 {
        let mut factor = 1;
        if self == Decimation::Auto {
            while width_px / (2 * factor) >= DECIMATION_MIN_WIDTH_PX {
                factor *= 2;
            }
        }
        factor
    }
}

/// ArUco detector for a fixed set of dictionaries, with reused OpenCV buffers.
pub struct Detector {
    dictionaries: Vec<(DictionaryKind, Ptr<opencv::aruco::Dictionary>)>,
    params: Ptr<opencv::aruco::DetectorParameters>,
    refinement: CornerRefinement,
    camera: Option<CameraModel>,
    decimation: Decimation,
    /// The reduced copy of a large frame, reused.
    reduced: GreyImage,
    scratch: DetectBuffers,
}

/// OpenCV's output buffers of `detectMarkers`, reused from frame to frame.
struct DetectBuffers {
    corners: Vector<Vector<Point2f>>,
    ids: Vector<i32>,
    rejected: Vector<Vector<Point2f>>,
}

impl DetectBuffers {
    /// OpenCV's `detectMarkers` of one dictionary into these buffers.
    fn detect(
        &mut self,
        mat: &impl opencv::core::ToInputArray,
        dict: &Ptr<opencv::aruco::Dictionary>,
        params: &Ptr<opencv::aruco::DetectorParameters>,
    ) -> Result<(), VisionError> {
        opencv::aruco::detect_markers(
            mat,
            dict,
            &mut self.corners,
            &mut self.ids,
            params,
            &mut self.rejected,
        )
        .map_err(|e| VisionError::opencv("detectMarkers", e))
    }
}

impl Detector {
    /// A detector for these dictionaries (duplicates ignored).
    pub fn new(dictionaries: &[DictionaryKind]) -> Result<Self, VisionError> {
        let mut list: Vec<(DictionaryKind, Ptr<opencv::aruco::Dictionary>)> = Vec::new();
        for d in dictionaries {
            if !list.iter().any(|(k, _)| k == d) {
                list.push((*d, d.opencv()?));
            }
        }
        let mut params = opencv::aruco::DetectorParameters::create()
            .map_err(|e| VisionError::opencv("DetectorParameters", e))?;
        params.set_corner_refinement_method(opencv::aruco::CORNER_REFINE_NONE);
        Ok(Detector {
            dictionaries: list,
            params,
            refinement: CornerRefinement::EdgeLines,
            camera: None,
            decimation: Decimation::Auto,
            reduced: GreyImage::filled(1, 1, 0),
            scratch: DetectBuffers {
                corners: Vector::new(),
                ids: Vector::new(),
                rejected: Vector::new(),
            },
        })
    }

    /// A detector for the dictionaries these rigs use.
    pub fn for_rigs(rigs: &[Rig]) -> Result<Self, VisionError> {
        let d: Vec<DictionaryKind> = rigs.iter().map(|r| r.dictionary).collect();
        Self::new(&d)
    }

    /// Gives the camera model: the edge fit then works in undistorted pixels (see `corners`).
    pub fn set_camera(&mut self, camera: Option<CameraModel>) {
        self.camera = camera;
    }

    /// Chooses the corner refinement (default: edge lines).
    pub fn set_refinement(&mut self, refinement: CornerRefinement) {
        self.refinement = refinement;
        self.params.set_corner_refinement_method(match refinement {
            CornerRefinement::OpenCvSubpix => opencv::aruco::CORNER_REFINE_SUBPIX,
            _ => opencv::aruco::CORNER_REFINE_NONE,
        });
    }

    /// Chooses how large frames are searched (default [`Decimation::Auto`]).
    pub fn set_decimation(&mut self, decimation: Decimation) {
        self.decimation = decimation;
    }

    /// Only OpenCV's `detectMarkers` for every dictionary, results discarded: the baseline the
    /// refinement's cost is measured against.
    pub fn detect_opencv_only(&mut self, image: &GreyImage) -> Result<usize, VisionError> {
        let mat = image.as_mat()?;
        let mut n = 0;
        for (_, dict) in &self.dictionaries {
            self.scratch.detect(&mat, dict, &self.params)?;
            n += self.scratch.ids.len();
        }
        Ok(n)
    }

    /// Detects the markers of every dictionary and refines their corners.
    pub fn detect(&mut self, image: &GreyImage) -> Result<Detections, VisionError> {
        let mut out = Detections::default();
        self.detect_into(image, &mut out)?;
        Ok(out)
    }

    /// [`Detector::detect`] into a list the caller keeps (cleared first): what a frame loop
    /// reuses.
    pub fn detect_into(
        &mut self,
        image: &GreyImage,
        out: &mut Detections,
    ) -> Result<(), VisionError> {
        out.markers.clear();
        out.dropped = 0;
        // A large frame is searched on its reduced copy; OpenCV's corners there are mapped
        // back (pixel u of the copy is centred on factor u + (factor - 1) / 2) and the edge fit
        // works on the full frame (from the copy's own fit). OpenCV's SUBPIX refinement would refine on the copy: it
        // always searches the full frame.
        let factor = match self.refinement {
            CornerRefinement::OpenCvSubpix => 1,
            _ => self.decimation.factor_for(image.width()),
        };
        let searched = if factor > 1 {
            image.decimate_into(factor, &mut self.reduced);
            &self.reduced
        } else {
            image
        };
        let (scale, offset) = (factor as f64, (factor as f64 - 1.0) / 2.0);
        let mat = searched.as_mat()?;
        for (kind, dict) in &self.dictionaries {
            self.scratch.detect(&mat, dict, &self.params)?;
            for (k, id) in self.scratch.ids.iter().enumerate() {
                let quad = self
                    .scratch
                    .corners
                    .get(k)
                    .map_err(|e| VisionError::opencv("detectMarkers", e))?;
                if quad.len() != 4 || id < 0 {
                    continue;
                }
                let mut found = [[0.0; 2]; 4];
                for (j, p) in quad.iter().enumerate() {
                    found[j] = [p.x as f64, p.y as f64];
                }
                let to_full =
                    |c: [[f64; 2]; 4]| c.map(|[x, y]| [scale * x + offset, scale * y + offset]);
                let c = to_full(found);
                let (corners_px, refined) = match self.refinement {
                    CornerRefinement::None | CornerRefinement::OpenCvSubpix => (c, false),
                    CornerRefinement::EdgeLines => {
                        let refine = |c: &[[f64; 2]; 4]| {
                            refine_corners(image, c, kind.cells(), self.camera.as_ref())
                        };
                        // A reduced copy's corners are up to a few full-frame pixels off,
                        // more than the fit starts from at full resolution: they are refined
                        // on the copy first (no camera model: its curvature over a copy's
                        // marker is far below a pixel there), then on the full frame.
                        let start = if factor > 1 {
                            refine_corners(&self.reduced, &found, kind.cells(), None)
                                .map_or(c, to_full)
                        } else {
                            c
                        };
                        match refine(&start).or_else(|| refine(&c)) {
                            Some(r) => (r, true),
                            None => (c, false),
                        }
                    }
                };
                let m = DetectedMarker {
                    dictionary: *kind,
                    id: id as u32,
                    corners_px,
                    refined,
                };
                if out.markers.push(m).is_err() {
                    out.dropped += 1;
                }
            }
        }
        Ok(())
    }
}
