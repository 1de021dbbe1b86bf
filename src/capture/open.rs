//! The one place a frame source is made: [`open`] takes a validated [`CameraSourceSpec`] and
//! what every source form needs to know of the config ([`SourceSetup`]), and returns the
//! source. `cellwatch measure`, `run`, `record` and field recalibration all open their camera
//! here, so every form works in each of them: a recording (`images:`), a rendered cell (the
//! measurement cell `sim:default`, or a scenario file `sim:<file>`), a V4L2 camera, a
//! libcamera camera.
//!
//! Must not touch: validating configs (done before, in `config`), what the frames show.

use std::path::Path;

use super::images::ImageDirSource;
use super::render_thread::RenderThread;
use super::scenario::ScenarioSource;
use super::sim::{SharedJoints, SimSource};
use super::spec::{CameraSourceSpec, SimScenario};
use super::{v4l2, CaptureError, FrameSource};
use crate::robot::RobotModel;
use crate::sim::scenario::{Scenario, ScenarioRenderer};
use crate::sim::virtual_cell::VirtualCell;
use crate::vision::{CameraModel, RenderOptions, Rig};

/// What a source needs besides its spec.
#[derive(Debug, Clone, Copy)]
pub struct SourceSetup<'a> {
    /// The camera model the frames must match: its size is the capture size, and a rendered
    /// cell is seen through it.
    pub camera: &'a CameraModel,
    /// Frames a second asked of a camera (a recording keeps its own timing).
    pub fps: f64,
    /// A fixed exposure, µs, for a camera that has the control; `None` leaves it on auto.
    pub exposure_us: Option<u32>,
    /// The one pixel format asked of a V4L2 camera (`[camera] pixel_format`); `None`: the
    /// first of the preferred formats the camera offers at the size.
    pub pixel_format: Option<crate::capture::convert::PixelFormat>,
    /// The config's rigs, and which is the world rig: a rendered cell shows them.
    pub rigs: &'a [Rig],
    pub world_rig: usize,
    /// The robot and its tool rig (an index into `rigs`), when the config has a robot: the
    /// measurement cell (`sim:default`) renders it.
    pub robot: Option<(&'a RobotModel, usize)>,
    /// A rendered robot stands at these joints; the caller sets them to its latest reading.
    pub joints: &'a SharedJoints,
}

/// Opens the source `spec` names.
pub fn open(
    spec: &CameraSourceSpec,
    setup: &SourceSetup<'_>,
) -> Result<Box<dyn FrameSource>, CaptureError> {
    match spec {
        CameraSourceSpec::Images(dir) => Ok(Box::new(ImageDirSource::open(dir)?)),
        CameraSourceSpec::Sim(SimScenario::Default) => open_measurement_cell(setup),
        CameraSourceSpec::Sim(SimScenario::File(path)) => open_scenario(path, setup),
        CameraSourceSpec::V4l2(device) => {
            let options = camera_options(setup);
            Ok(Box::new(v4l2::V4l2Source::open(device, &options)?))
        }
        CameraSourceSpec::Libcamera(index) => open_libcamera(*index, setup),
    }
}

fn camera_options(setup: &SourceSetup<'_>) -> v4l2::CameraOptions {
    let mut options =
        v4l2::CameraOptions::new(setup.camera.width_px, setup.camera.height_px, setup.fps);
    options.exposure_us = setup.exposure_us;
    options.pixel_format = setup.pixel_format;
    options
}

/// `sim:default`: the virtual measurement cell (the world rig, the robot carrying the tool
/// rig), seen through the config's camera.
fn open_measurement_cell(setup: &SourceSetup<'_>) -> Result<Box<dyn FrameSource>, CaptureError> {
    let Some((robot, tool_rig)) = setup.robot else {
        return Err(CaptureError::Spec {
            spec: "sim:default".into(),
            message: "the measurement cell renders the robot: it needs [robot] and [tool] \
                      (a cell without a robot is a scenario file: sim:scenario.toml)"
                .into(),
        });
    };
    let model = *setup.camera;
    let mut cell = VirtualCell::new(robot.clone(), 1, model.width_px, model.height_px);
    cell.cameras[0].model = model;
    cell.world_rig = setup.rigs[setup.world_rig].clone();
    cell.tool_rig = setup.rigs[tool_rig].clone();
    let source = SimSource::new(cell, RenderOptions::default(), "default")?;
    // Rendered on a thread of its own, as a camera's driver delivers frames (`render_thread`).
    let source = Box::new(source.with_joints(setup.joints.clone()));
    Ok(Box::new(RenderThread::spawn(source)?))
}

/// `sim:<file>`: a scenario's cell with its timeline of moves.
fn open_scenario(
    path: &Path,
    setup: &SourceSetup<'_>,
) -> Result<Box<dyn FrameSource>, CaptureError> {
    let spec = || format!("sim:{}", path.display());
    let bad = |message: String| CaptureError::Spec {
        spec: spec(),
        message,
    };
    let text = crate::store::read_file::read_text(path)
        .map_err(|e| bad(format!("cannot read the scenario: {e}")))?;
    let names: Vec<&str> = setup.rigs.iter().map(|r| r.name.as_str()).collect();
    let scenario = Scenario::from_toml_str(&text, &path.display().to_string(), &names)
        .map_err(|e| bad(e.to_string()))?;
    let world = &setup.rigs[setup.world_rig];
    let renderer = ScenarioRenderer::new(scenario, *setup.camera, world, setup.rigs)
        .map_err(|e| bad(e.to_string()))?;
    let name = path
        .file_name()
        .map_or(String::new(), |n| n.to_string_lossy().into_owned());
    let source = ScenarioSource::with_joints(renderer, &name, setup.joints.clone());
    // A caller with a robot drives the rendered one from its live joint feed: the scene then
    // keeps the robot's clock (real time), as the run loop's monitor clock does.
    // So does a scenario that asks for it (`real_time = true`).
    let real_time = setup.robot.is_some() || source.renderer().scenario().real_time;
    let source = Box::new(if real_time {
        source.follow_real_time()
    } else {
        source
    });
    Ok(Box::new(RenderThread::spawn(source)?))
}

/// `libcamera:<index>`; without the cargo feature `libcamera` an error that says how to build
/// it.
fn open_libcamera(
    index: u32,
    setup: &SourceSetup<'_>,
) -> Result<Box<dyn FrameSource>, CaptureError> {
    #[cfg(feature = "libcamera")]
    {
        let options = camera_options(setup);
        Ok(Box::new(super::libcamera::LibcameraSource::open(
            index, &options,
        )?))
    }
    #[cfg(not(feature = "libcamera"))]
    {
        let _ = setup;
        Err(CaptureError::Spec {
            spec: format!("libcamera:{index}"),
            message: "this build has no libcamera support: build with --features libcamera".into(),
        })
    }
}
