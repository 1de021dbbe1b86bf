//! The drift monitor: from the rig poses of each frame to the events a cell engineer is told
//! about. Pure and explicit: [`Monitor::step`] takes the time (s, on an injected clock) and one
//! frame's [`View`] and returns the events of that step; there is no clock, no IO and no
//! allocation per step (fixed-capacity windows and event lists).
//!
//! What it tracks:
//! - each component's pose in the world frame b, world_from_component = inverse(camera_from_world)
//!   * camera_from_component, from the same frame where the world rig is seen (otherwise with
//!   the last known camera_from_world: the camera is fixed), filtered over `window_s` (and at
//!   least `min_views` views, so a slow frame rate does not make it noisier) by the per-axis
//!   median (`window`); a rig seen by only some of its markers still gives a pose;
//! - the camera itself (camera_from_world), so a bumped camera is told apart from a moved world
//!   rig.
//!
//! Each component's status is `ok`, `moved` or `missing`:
//! - `ok -> moved` when the filtered pose leaves its reference by more than the component's
//!   `threshold_mm` or `threshold_deg` for `persist_s` (event `moved`); `moved -> ok` when it is
//!   back within `hysteresis` times the thresholds for `persist_s` (event `returned`);
//! - `missing` when no usable view came for `missing_after_s` (event `missing`; an arm or a
//!   person passing by hides a rig for seconds, which is no alarm), and `found` when it is seen
//!   again (its ok/moved alarm state carries on: a component that was moved and comes back
//!   moved is not alarmed twice);
//! - without a reference (first start, empty store) the first `establish_s` of steady views
//!   establish it (event `reference_established`).
//!
//! The layout as a whole:
//! - the camera moved (camera_from_world changed by more than the camera thresholds for
//!   `persist_s`, the components staying where they were in b): one `camera_moved` event with
//!   how far the camera moved in b; no component alarm, since everything is measured relative
//!   to the world rig; the camera reference follows;
//! - the world rig moved (camera_from_world changed and the components' poses in b changed as
//!   that motion predicts), or every component moved together by one rigid motion (two or more
//!   components): one `reference_moved` event, no component alarms; the references are carried
//!   over into the new world frame, so later moves are measured from there.
//!
//! Each component's state reports its measured noise (robust spread of one view, mm and deg),
//! so a user can see the margin between the noise and the thresholds.
//!
//! Must not touch: pixels, OpenCV, files, MQTT, names on the wire (components are indices
//! here; the shell maps them to names and event ids).

pub mod robot_watch;
pub mod window;

use nalgebra::UnitQuaternion;

use crate::geometry::Pose;
use window::{Summary, Window};

/// Most components one monitor watches.
pub const MAX_COMPONENTS: usize = 32;
/// Most events one step can produce (every component changing at once, plus the layout).
pub const MAX_EVENTS_PER_STEP: usize = MAX_COMPONENTS + 4;

/// The events of one step.
pub type Events = heapless::Vec<MonitorEvent, MAX_EVENTS_PER_STEP>;

/// Timing and layout thresholds; the defaults are documented per field.
#[derive(Debug, Clone, PartialEq)]
pub struct MonitorOptions {
    /// Span of the median filter, s (default 1.0: at 10 fps ten views).
    pub window_s: f64,
    /// Fewest views the filter holds (default 8): at a frame rate below `min_views / window_s`
    /// (a slow core, a loaded box) it reaches back for the last `min_views` views, up to
    /// [`REACH_WINDOWS`] windows, so its estimate is as steady as at the nominal rate and the
    /// noise does not cross a threshold a faster box holds; a move is then told later.
    pub min_views: usize,
    /// How long a change must last before it is an event, s (default 0.4; with the filter a
    /// move is told within 1 s: the median follows a move after half the window).
    pub persist_s: f64,
    /// Without a usable view this long a component is `missing`, s (default 30: a robot arm
    /// or a person passing in front of a rig is not an alarm).
    pub missing_after_s: f64,
    /// A moved component has returned once within this fraction of its thresholds (default
    /// 0.6), so a component sitting at the threshold does not flap.
    pub hysteresis: f64,
    /// Steady views this long establish a missing reference, s (default 1).
    pub establish_s: f64,
    /// The camera (or the world rig) has moved beyond this, mm (default 10: the camera's
    /// position in b is the least certain number of a view, since the rotation noise acts on
    /// the whole camera distance; 0.1 deg at 1.3 m is 2.3 mm).
    pub camera_threshold_mm: f64,
    /// ... or turned beyond this, deg (default 0.5).
    pub camera_threshold_deg: f64,
}

impl Default for MonitorOptions {
    fn default() -> Self {
        MonitorOptions {
            window_s: 1.0,
            min_views: 8,
            persist_s: 0.4,
            missing_after_s: 30.0,
            hysteresis: 0.6,
            establish_s: 1.0,
            camera_threshold_mm: 10.0,
            camera_threshold_deg: 0.5,
        }
    }
}

/// A bad option or component, naming the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MonitorError {
    #[error("monitor option {field}: {message}")]
    Option {
        field: &'static str,
        message: String,
    },
    #[error("component '{component}': {message}")]
    Component { component: String, message: String },
    #[error("component {index} does not exist (the monitor watches {count})")]
    NoSuchComponent { index: usize, count: usize },
}

impl MonitorOptions {
    pub fn validate(&self) -> Result<(), MonitorError> {
        let positive = |field: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(MonitorError::Option {
                    field,
                    message: format!("{v} must be a positive number"),
                })
            }
        };
        positive("window_s", self.window_s)?;
        if !(1..=window::WINDOW_CAPACITY).contains(&self.min_views) {
            return Err(MonitorError::Option {
                field: "min_views",
                message: format!("{} must be 1..={}", self.min_views, window::WINDOW_CAPACITY),
            });
        }
        positive("persist_s", self.persist_s)?;
        positive("missing_after_s", self.missing_after_s)?;
        positive("establish_s", self.establish_s)?;
        positive("camera_threshold_mm", self.camera_threshold_mm)?;
        positive("camera_threshold_deg", self.camera_threshold_deg)?;
        if !(self.hysteresis > 0.0 && self.hysteresis <= 1.0) {
            return Err(MonitorError::Option {
                field: "hysteresis",
                message: format!("{} must be in (0, 1]", self.hysteresis),
            });
        }
        Ok(())
    }
}

/// One watched component: its thresholds.
#[derive(Debug, Clone, PartialEq)]
pub struct ComponentSpec {
    pub name: String,
    pub threshold_mm: f64,
    pub threshold_deg: f64,
}

/// What one frame showed: camera_from_world when the world rig was seen, and for each
/// component (by index) camera_from_component when its rig gave a usable pose.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    pub camera_from_world: Option<Pose>,
    pub camera_from_component: &'a [Option<Pose>],
}

/// A component's status on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Ok,
    Moved,
    Missing,
}

impl Status {
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::Moved => "moved",
            Status::Missing => "missing",
        }
    }
}

/// What happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventKind {
    Moved,
    Returned,
    Missing,
    Found,
    ReferenceMoved,
    ReferenceEstablished,
    CameraMoved,
}

impl EventKind {
    /// The `type` of the event on the wire (interfaces.md).
    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::Moved => "moved",
            EventKind::Returned => "returned",
            EventKind::Missing => "missing",
            EventKind::Found => "found",
            EventKind::ReferenceMoved => "reference_moved",
            EventKind::ReferenceEstablished => "reference_established",
            EventKind::CameraMoved => "camera_moved",
        }
    }
}

/// One event of a step. `component` is `None` for the layout's events (camera, reference).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MonitorEvent {
    pub kind: EventKind,
    pub component: Option<usize>,
    /// How far from the reference (or how far the camera or world rig moved), mm.
    pub distance_mm: f64,
    /// The rotation from the reference, deg.
    pub angle_deg: f64,
    /// The position offset from the reference in the world frame b, mm.
    pub offset_mm: [f64; 3],
    /// When, s on the monitor's clock.
    pub at_s: f64,
}

impl MonitorEvent {
    /// An event without a displacement (missing, a new reference).
    fn bare(kind: EventKind, component: Option<usize>, at_s: f64) -> MonitorEvent {
        MonitorEvent {
            kind,
            component,
            distance_mm: 0.0,
            angle_deg: 0.0,
            offset_mm: [0.0; 3],
            at_s,
        }
    }
}

/// A component's state for the retained state topic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ComponentState {
    pub status: Status,
    /// Filtered position minus reference position in b, mm (zero without a reference).
    pub offset_mm: [f64; 3],
    pub distance_mm: f64,
    pub angle_deg: f64,
    /// Robust spread of one view's position, mm (exponentially averaged over recent windows).
    pub noise_mm: f64,
    /// Robust spread of one view's rotation, deg.
    pub noise_deg: f64,
    /// Whether a reference pose exists.
    pub has_reference: bool,
    /// When it was last seen, s on the monitor's clock.
    pub last_seen_s: Option<f64>,
    /// Views in the filter now (0 when not seen within the window).
    pub views: usize,
    /// The smallest move this component's views can tell, mm and deg: [`MIN_DETECTABLE_RMS`]
    /// times the rms of its filtered offset while it was not alarmed (over about
    /// [`OFFSET_AVERAGING_S`]); a threshold below it gives false alarms. `None` until
    /// [`OFFSET_KNOWN_AFTER_S`] of offsets were observed.
    pub min_detectable_mm: Option<f64>,
    pub min_detectable_deg: Option<f64>,
}

/// The smallest move a component can tell, in rms of its filtered offset from the reference
/// while it stands still: for noise alike on three axes, 3 rms are about 5 standard deviations
/// along one axis. Measured, not modelled: consecutive views' errors are not independent (a
/// tracked marker's corners are refined from the last frame's) and the reference is itself a
/// filtered estimate, so one view's spread over sqrt(views) promises more than the box holds.
pub const MIN_DETECTABLE_RMS: f64 = 3.0;

/// The offset's mean square is averaged over this long, s on the monitor's clock (a plain mean
/// until then).
pub const OFFSET_AVERAGING_S: f64 = 30.0;

/// It is reported once this much of it was observed, s.
pub const OFFSET_KNOWN_AFTER_S: f64 = 10.0;

/// The layout's reference: where each component belongs in b, and camera_from_world.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub world_from_component: Vec<Option<Pose>>,
    pub camera_from_world: Option<Pose>,
}

/// A reference is established once the window's estimate is this fraction of the thresholds
/// or better (one view's spread / sqrt(views in the window)).
pub const ESTABLISH_FRACTION: f64 = 0.25;

/// How much one view may scatter (mm or deg, the same unit as `threshold`) for a reference
/// to be established, with `views` views in the window: what a user can check a threshold
/// against before the box runs.
pub fn establishing_scatter_limit(threshold: f64, views: f64) -> f64 {
    ESTABLISH_FRACTION * threshold * views.max(1.0).sqrt()
}

/// How far back, in windows (`window_s`), the filter reaches for its `min_views` views.
pub const REACH_WINDOWS: f64 = 10.0;

/// How many views the filter holds at `fps` frames per s: the span's, or `min_views` where
/// the span holds fewer (as many as [`REACH_WINDOWS`] windows give).
pub fn views_in_window(options: &MonitorOptions, fps: f64) -> f64 {
    let span = fps * options.window_s;
    span.max((options.min_views as f64).min(span * REACH_WINDOWS))
}

/// The weight of a new window's spread in the noise average.
const NOISE_AVERAGING: f64 = 0.1;

/// One tracked pose (a component's world_from_component, or the camera's camera_from_world).
#[derive(Debug, Clone, Default)]
struct Track {
    window: Window,
    reference: Option<Pose>,
    current: Option<Summary>,
    /// Since when the current change has lasted (the pending transition), s.
    pending_since_s: Option<f64>,
    last_seen_s: Option<f64>,
    noise_mm: f64,
    noise_deg: f64,
    noise_known: bool,
}

impl Track {
    fn update(&mut self, now_s: f64, sample: Option<Pose>, o: &MonitorOptions) {
        if let Some(pose) = sample {
            self.window.push(now_s, pose);
            self.last_seen_s = Some(now_s);
        }
        self.window.drop_before_keeping(
            now_s - o.window_s,
            o.min_views,
            now_s - REACH_WINDOWS * o.window_s,
        );
        let anchor = match (&self.reference, &sample) {
            (Some(r), _) => r.rotation,
            (None, Some(p)) => p.rotation,
            (None, None) => self
                .current
                .map_or(UnitQuaternion::identity(), |c| c.pose.rotation),
        };
        self.current = self.window.summary(&anchor);
        if let Some(c) = self.current.filter(|c| c.count >= 3) {
            if self.noise_known {
                self.noise_mm += NOISE_AVERAGING * (c.spread_mm - self.noise_mm);
                self.noise_deg += NOISE_AVERAGING * (c.spread_deg - self.noise_deg);
            } else {
                (self.noise_mm, self.noise_deg, self.noise_known) =
                    (c.spread_mm, c.spread_deg, true);
            }
        }
    }

    /// (offset in the tracked frame's parent, distance mm, angle deg) of the filtered pose
    /// from the reference.
    fn offset(&self) -> Option<([f64; 3], f64, f64)> {
        let (r, c) = (self.reference?, self.current?);
        let d = c.pose.translation.vector - r.translation.vector;
        let angle = (c.pose.rotation * r.rotation.inverse())
            .angle()
            .to_degrees();
        Some(([d.x, d.y, d.z], d.norm(), angle))
    }
}

/// Whether two poses (a_from_x) agree within mm and deg.
fn close(a: &Pose, b: &Pose, mm: f64, deg: f64) -> bool {
    (a.translation.vector - b.translation.vector).norm() <= mm
        && (a.rotation * b.rotation.inverse()).angle().to_degrees() <= deg
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Alarm {
    Ok,
    Moved,
}

#[derive(Debug, Clone)]
struct Component {
    spec: ComponentSpec,
    track: Track,
    alarm: Alarm,
    missing: bool,
    offset_spread: OffsetSpread,
}

/// The running mean square of a component's filtered offset (distance mm, angle deg) while it
/// is not alarmed: what its noise does to the number compared with the thresholds.
#[derive(Debug, Clone, Default)]
struct OffsetSpread {
    mean_square_mm2: f64,
    mean_square_deg2: f64,
    observed_s: f64,
    last_s: Option<f64>,
}

impl OffsetSpread {
    fn add(&mut self, now_s: f64, distance_mm: f64, angle_deg: f64, window_s: f64) {
        let dt = self
            .last_s
            .map_or(0.0, |t| (now_s - t).clamp(0.0, window_s));
        self.last_s = Some(now_s);
        if dt <= 0.0 {
            return;
        }
        self.observed_s += dt;
        let w = (dt / self.observed_s.min(OFFSET_AVERAGING_S)).min(1.0);
        self.mean_square_mm2 += w * (distance_mm * distance_mm - self.mean_square_mm2);
        self.mean_square_deg2 += w * (angle_deg * angle_deg - self.mean_square_deg2);
    }

    /// A gap (alarmed, unseen): the next offset starts a new interval.
    fn pause(&mut self) {
        self.last_s = None;
    }

    /// The smallest detectable move and turn, once known.
    fn min_detectable(&self) -> Option<(f64, f64)> {
        (self.observed_s >= OFFSET_KNOWN_AFTER_S).then(|| {
            (
                MIN_DETECTABLE_RMS * self.mean_square_mm2.sqrt(),
                MIN_DETECTABLE_RMS * self.mean_square_deg2.sqrt(),
            )
        })
    }
}

/// The drift machine (see the module docs).
#[derive(Debug, Clone)]
pub struct Monitor {
    options: MonitorOptions,
    components: Vec<Component>,
    camera: Track,
    /// The last camera_from_world known, for frames where the world rig is hidden.
    camera_last: Option<Pose>,
    started_s: Option<f64>,
    now_s: f64,
}

/// The result of a rebaseline.
#[derive(Debug, Clone, Default)]
pub struct Rebaselined {
    pub events: Events,
    /// Components left as they were because no current view of them exists.
    pub not_visible: heapless::Vec<usize, MAX_COMPONENTS>,
}

impl Monitor {
    /// A monitor of `components`, starting from `layout` (the stored reference; `None`
    /// entries are established from the first steady views).
    pub fn new(
        options: MonitorOptions,
        components: Vec<ComponentSpec>,
        layout: Option<&Layout>,
    ) -> Result<Monitor, MonitorError> {
        options.validate()?;
        if components.len() > MAX_COMPONENTS {
            return Err(MonitorError::Option {
                field: "components",
                message: format!(
                    "{} components; at most {MAX_COMPONENTS} can be watched",
                    components.len()
                ),
            });
        }
        for c in &components {
            for (what, v) in [
                ("threshold_mm", c.threshold_mm),
                ("threshold_deg", c.threshold_deg),
            ] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(MonitorError::Component {
                        component: c.name.clone(),
                        message: format!("{what} = {v} must be a positive number"),
                    });
                }
            }
        }
        let mut camera = Track::default();
        let mut comps: Vec<Component> = components
            .into_iter()
            .map(|spec| Component {
                spec,
                track: Track::default(),
                alarm: Alarm::Ok,
                missing: false,
                offset_spread: OffsetSpread::default(),
            })
            .collect();
        if let Some(layout) = layout {
            camera.reference = layout.camera_from_world;
            for (c, r) in comps.iter_mut().zip(&layout.world_from_component) {
                c.track.reference = *r;
            }
        }
        Ok(Monitor {
            options,
            components: comps,
            camera_last: camera.reference,
            camera,
            started_s: None,
            now_s: f64::NEG_INFINITY,
        })
    }

    pub fn options(&self) -> &MonitorOptions {
        &self.options
    }

    pub fn component_count(&self) -> usize {
        self.components.len()
    }

    pub fn spec(&self, index: usize) -> Option<&ComponentSpec> {
        self.components.get(index).map(|c| &c.spec)
    }

    /// Whether the camera's reference (camera_from_world) is known.
    pub fn has_camera_reference(&self) -> bool {
        self.camera.reference.is_some()
    }

    /// The reference layout in force (to store it).
    pub fn layout(&self) -> Layout {
        Layout {
            world_from_component: self.components.iter().map(|c| c.track.reference).collect(),
            camera_from_world: self.camera.reference,
        }
    }

    /// Restores a component's `moved` alarm after a restart (from the store), so a component
    /// that was moved and still is raises no second alarm.
    pub fn restore_moved(&mut self, index: usize) -> Result<(), MonitorError> {
        let count = self.components.len();
        let c = self
            .components
            .get_mut(index)
            .ok_or(MonitorError::NoSuchComponent { index, count })?;
        c.alarm = Alarm::Moved;
        Ok(())
    }

    /// Whether component `index` is alarmed as moved (whatever its visibility).
    pub fn is_moved(&self, index: usize) -> bool {
        self.components
            .get(index)
            .is_some_and(|c| c.alarm == Alarm::Moved)
    }

    /// The state of component `index` for publication.
    pub fn state(&self, index: usize) -> Option<ComponentState> {
        let c = self.components.get(index)?;
        let (offset_mm, distance_mm, angle_deg) = c.track.offset().unwrap_or(([0.0; 3], 0.0, 0.0));
        let views = c.track.current.map_or(0, |s| s.count);
        let detectable = c.offset_spread.min_detectable();
        Some(ComponentState {
            status: if c.missing {
                Status::Missing
            } else if c.alarm == Alarm::Moved {
                Status::Moved
            } else {
                Status::Ok
            },
            offset_mm,
            distance_mm,
            angle_deg,
            noise_mm: c.track.noise_mm,
            noise_deg: c.track.noise_deg,
            has_reference: c.track.reference.is_some(),
            last_seen_s: c.track.last_seen_s,
            views,
            min_detectable_mm: detectable.map(|(mm, _)| mm),
            min_detectable_deg: detectable.map(|(_, deg)| deg),
        })
    }

    /// The filtered world_from_component of a component seen within the window.
    pub fn current_pose(&self, index: usize) -> Option<Pose> {
        self.components.get(index)?.track.current.map(|c| c.pose)
    }

    /// The filtered camera_from_world, when the world rig was seen within the window.
    pub fn camera_from_world(&self) -> Option<Pose> {
        self.camera.current.map(|c| c.pose)
    }

    /// Accepts the current layout as the reference: every component (`None`) or one. A
    /// component without a current view keeps its reference and is listed in `not_visible`.
    pub fn rebaseline(&mut self, which: Option<usize>) -> Result<Rebaselined, MonitorError> {
        if let Some(i) = which {
            if i >= self.components.len() {
                return Err(MonitorError::NoSuchComponent {
                    index: i,
                    count: self.components.len(),
                });
            }
        }
        let mut out = Rebaselined::default();
        let now = self.now_s;
        for (i, c) in self.components.iter_mut().enumerate() {
            if which.is_some_and(|w| w != i) {
                continue;
            }
            match c.track.current {
                Some(cur) => {
                    c.track.reference = Some(cur.pose);
                    c.track.pending_since_s = None;
                    c.alarm = Alarm::Ok;
                    let _ = out.events.push(MonitorEvent::bare(
                        EventKind::ReferenceEstablished,
                        Some(i),
                        now,
                    ));
                }
                None => {
                    let _ = out.not_visible.push(i);
                }
            }
        }
        if which.is_none() {
            if let Some(cur) = self.camera.current {
                self.camera.reference = Some(cur.pose);
                self.camera.pending_since_s = None;
            }
        }
        Ok(out)
    }

    /// One frame at `now_s` (s on the monitor's clock; a time earlier than the last step's is
    /// taken as the last step's). `view.camera_from_component` has one entry per component
    /// (missing entries count as not seen).
    pub fn step(&mut self, now_s: f64, view: &View) -> Events {
        let now = if now_s.is_finite() {
            now_s.max(self.now_s)
        } else {
            self.now_s
        };
        self.now_s = now;
        let started = *self.started_s.get_or_insert(now);
        let o = self.options.clone();
        let mut events = Events::new();

        // The camera first: components are placed with its pose.
        self.camera.update(now, view.camera_from_world, &o);
        if let Some(p) = view.camera_from_world {
            self.camera_last = Some(p);
        }
        let camera_from_world = view.camera_from_world.or(self.camera_last);
        for (i, c) in self.components.iter_mut().enumerate() {
            let sample = match (
                view.camera_from_component.get(i).copied().flatten(),
                camera_from_world,
            ) {
                (Some(c_from_comp), Some(c_from_w)) => Some(c_from_w.inverse() * c_from_comp),
                _ => None,
            };
            c.track.update(now, sample, &o);
        }

        self.step_camera(now, &o, &mut events);
        let camera_undecided = self.camera.pending_since_s.is_some();
        self.step_components(now, started, camera_undecided, &o, &mut events);
        events
    }

    fn step_camera(&mut self, now: f64, o: &MonitorOptions, events: &mut Events) {
        let Some(cur) = self.camera.current else {
            self.camera.pending_since_s = None;
            return;
        };
        let Some(reference) = self.camera.reference else {
            // Steady views for establish_s (pending_since_s counts them while no reference).
            let since = *self.camera.pending_since_s.get_or_insert(now);
            if now - since >= o.establish_s && cur.count >= 3 {
                self.camera.reference = Some(cur.pose);
                self.camera.pending_since_s = None;
            }
            return;
        };
        // How far the camera moved in b: world_from_camera's translation.
        let moved_mm =
            (cur.pose.inverse().translation.vector - reference.inverse().translation.vector).norm();
        let turned_deg = (cur.pose.rotation * reference.rotation.inverse())
            .angle()
            .to_degrees();
        let exceeds = moved_mm > o.camera_threshold_mm || turned_deg > o.camera_threshold_deg;
        if !exceeds {
            self.camera.pending_since_s = None;
            return;
        }
        let since = *self.camera.pending_since_s.get_or_insert(now);
        if now - since < o.persist_s {
            return;
        }
        // Persistent: did the world rig move (the components in b follow its motion) or the
        // camera (the components stay where they were in b)?
        let world_old_from_world_new = reference.inverse() * cur.pose;
        let world_new_from_world_old = world_old_from_world_new.inverse();
        let (mut followed, mut stayed) = (0usize, 0usize);
        for c in &self.components {
            let (Some(r), Some(now_pose)) = (c.track.reference, c.track.current) else {
                continue;
            };
            let (mm, deg) = (c.spec.threshold_mm, c.spec.threshold_deg);
            if close(&now_pose.pose, &r, mm, deg) {
                stayed += 1;
            } else if close(&now_pose.pose, &(world_new_from_world_old * r), mm, deg) {
                followed += 1;
            }
        }
        let t = world_old_from_world_new.translation.vector;
        if followed > 0 && followed >= stayed {
            let _ = events.push(MonitorEvent {
                kind: EventKind::ReferenceMoved,
                component: None,
                distance_mm: t.norm(),
                angle_deg: world_old_from_world_new.rotation.angle().to_degrees(),
                offset_mm: [t.x, t.y, t.z],
                at_s: now,
            });
            for c in &mut self.components {
                if let Some(r) = c.track.reference {
                    c.track.reference = Some(world_new_from_world_old * r);
                }
                // The window straddles the move; start afresh in the new frame.
                c.track.window.clear();
                c.track.current = None;
                c.track.pending_since_s = None;
            }
        } else {
            let d = cur.pose.inverse().translation.vector - reference.inverse().translation.vector;
            let _ = events.push(MonitorEvent {
                kind: EventKind::CameraMoved,
                component: None,
                distance_mm: moved_mm,
                angle_deg: turned_deg,
                offset_mm: [d.x, d.y, d.z],
                at_s: now,
            });
        }
        self.camera.reference = Some(cur.pose);
        self.camera.pending_since_s = None;
    }

    fn step_components(
        &mut self,
        now: f64,
        started: f64,
        camera_undecided: bool,
        o: &MonitorOptions,
        events: &mut Events,
    ) {
        // Visibility and references first; collect who is ready to change its alarm.
        let mut ready: heapless::Vec<usize, MAX_COMPONENTS> = heapless::Vec::new();
        for (i, c) in self.components.iter_mut().enumerate() {
            let seen = c.track.current.is_some();
            if seen && c.missing {
                c.missing = false;
                let (offset_mm, distance_mm, angle_deg) =
                    c.track.offset().unwrap_or(([0.0; 3], 0.0, 0.0));
                let _ = events.push(MonitorEvent {
                    kind: EventKind::Found,
                    component: Some(i),
                    distance_mm,
                    angle_deg,
                    offset_mm,
                    at_s: now,
                });
            }
            if !seen {
                c.track.pending_since_s = None;
                c.offset_spread.pause();
                let unseen_since = c.track.last_seen_s.unwrap_or(started);
                if !c.missing && now - unseen_since >= o.missing_after_s {
                    c.missing = true;
                    let _ = events.push(MonitorEvent::bare(EventKind::Missing, Some(i), now));
                }
                continue;
            }
            let cur = c.track.current.expect("seen");
            let (mm, deg) = (c.spec.threshold_mm, c.spec.threshold_deg);
            if c.track.reference.is_none() {
                // Steady views for establish_s (pending_since_s counts them while no
                // reference). What must be small is the uncertainty of the reference (the
                // window's estimate: one view's spread / sqrt(views)), a quarter of the
                // thresholds; one view's noise may well be half a threshold. A component being
                // moved into place spreads far more and starts the count again.
                let n = (cur.count as f64).sqrt();
                if cur.spread_mm / n > ESTABLISH_FRACTION * mm
                    || cur.spread_deg / n > ESTABLISH_FRACTION * deg
                {
                    c.track.pending_since_s = None;
                    continue;
                }
                let since = *c.track.pending_since_s.get_or_insert(now);
                if now - since >= o.establish_s && cur.count >= 3 {
                    c.track.reference = Some(cur.pose);
                    c.track.pending_since_s = None;
                    let _ = events.push(MonitorEvent::bare(
                        EventKind::ReferenceEstablished,
                        Some(i),
                        now,
                    ));
                }
                continue;
            }
            let (_, d, a) = c.track.offset().expect("reference and view");
            match c.alarm {
                Alarm::Ok => c.offset_spread.add(now, d, a, o.window_s),
                Alarm::Moved => c.offset_spread.pause(),
            }
            let changing = match c.alarm {
                Alarm::Ok => d > mm || a > deg,
                Alarm::Moved => d < o.hysteresis * mm && a < o.hysteresis * deg,
            };
            if !changing {
                c.track.pending_since_s = None;
                continue;
            }
            let since = *c.track.pending_since_s.get_or_insert(now);
            if now - since >= o.persist_s && !camera_undecided {
                let _ = ready.push(i);
            }
        }
        if ready.is_empty() {
            return;
        }
        if self.all_moved_together(&ready) {
            let first = &self.components[ready[0]].track;
            let motion =
                first.current.expect("ready").pose * first.reference.expect("ready").inverse();
            let t = motion.translation.vector;
            let _ = events.push(MonitorEvent {
                kind: EventKind::ReferenceMoved,
                component: None,
                distance_mm: t.norm(),
                angle_deg: motion.rotation.angle().to_degrees(),
                offset_mm: [t.x, t.y, t.z],
                at_s: now,
            });
            for c in &mut self.components {
                if let Some(cur) = c.track.current {
                    c.track.reference = Some(cur.pose);
                }
                c.track.pending_since_s = None;
            }
            return;
        }
        for i in ready {
            let c = &mut self.components[i];
            let (offset_mm, distance_mm, angle_deg) = c.track.offset().expect("ready");
            let kind = match c.alarm {
                Alarm::Ok => {
                    c.alarm = Alarm::Moved;
                    EventKind::Moved
                }
                Alarm::Moved => {
                    c.alarm = Alarm::Ok;
                    EventKind::Returned
                }
            };
            c.track.pending_since_s = None;
            let _ = events.push(MonitorEvent {
                kind,
                component: Some(i),
                distance_mm,
                angle_deg,
                offset_mm,
                at_s: now,
            });
        }
    }

    /// Two or more components, every one with a reference seen now and changing away from
    /// an ok alarm, all by one rigid motion of b: the layout moved, not each component.
    fn all_moved_together(&self, ready: &[usize]) -> bool {
        let with_reference: heapless::Vec<&Component, MAX_COMPONENTS> = self
            .components
            .iter()
            .filter(|c| c.track.reference.is_some())
            .collect();
        if with_reference.len() < 2 || ready.is_empty() {
            return false;
        }
        let mut first: Option<(Pose, f64, f64)> = None;
        for c in with_reference {
            let (Some(cur), Some(r)) = (c.track.current, c.track.reference) else {
                return false;
            };
            if c.alarm != Alarm::Ok || c.track.pending_since_s.is_none() {
                return false;
            }
            let motion = cur.pose * r.inverse();
            match first {
                None => first = Some((motion, c.spec.threshold_mm, c.spec.threshold_deg)),
                Some((m, mm, deg)) => {
                    // The same motion moves every reference to where it is seen now.
                    let predicted = m * r;
                    if !close(
                        &cur.pose,
                        &predicted,
                        mm.min(c.spec.threshold_mm),
                        deg.min(c.spec.threshold_deg),
                    ) {
                        return false;
                    }
                }
            }
        }
        true
    }
}

#[cfg(test)]
mod tests;
