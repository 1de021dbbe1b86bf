//! A fixed-capacity window of recent pose samples and its robust summary: per axis of the
//! position and of the rotation vector (relative to an anchor rotation), the mean of the samples
//! within 3 robust sigmas of the median, and a robust spread (1.4826 * median absolute deviation
//! per axis). The median's cut keeps one misdetected frame from moving the estimate; the fixed capacity keeps the steady state free of allocation.
//! Pure; no clock (times come in as numbers).

use nalgebra::{UnitQuaternion, Vector3};

use crate::geometry::Pose;

/// Most samples a window holds (at 30 fps that is about two seconds; older ones are dropped).
pub const WINDOW_CAPACITY: usize = 64;

/// One sample: when (s, on the monitor's clock) and the pose.
#[derive(Debug, Clone, Copy)]
struct Sample {
    t_s: f64,
    pose: Pose,
}

/// Recent samples within a time span, oldest first.
#[derive(Debug, Clone, Default)]
pub struct Window {
    samples: heapless::Deque<Sample, WINDOW_CAPACITY>,
}

/// The robust summary of a window.
#[derive(Debug, Clone, Copy)]
pub struct Summary {
    /// Per-axis median position and median rotation (about the anchor).
    pub pose: Pose,
    /// Robust standard deviation of a position sample, mm (norm over the three axes).
    pub spread_mm: f64,
    /// Robust standard deviation of a rotation sample, deg (norm over the three axes).
    pub spread_deg: f64,
    /// Samples summarised.
    pub count: usize,
    /// Time between the oldest and the newest sample, s.
    pub span_s: f64,
}

impl Window {
    /// Adds a sample taken at `t_s`, dropping the oldest when full.
    pub fn push(&mut self, t_s: f64, pose: Pose) {
        if self.samples.is_full() {
            self.samples.pop_front();
        }
        // Cannot fail: there is room now.
        let _ = self.samples.push_back(Sample { t_s, pose });
    }

    /// Drops samples older than `t_s`.
    pub fn drop_before(&mut self, t_s: f64) {
        while self.samples.front().is_some_and(|s| s.t_s < t_s) {
            self.samples.pop_front();
        }
    }

    /// Drops samples older than `t_s`, except that while the newest sample is not older, the
    /// newest `keep` samples stay as long as they are not older than `oldest_s`. At a low frame
    /// rate the window so reaches back for enough views that its estimate is as steady as at
    /// the nominal rate; a window whose newest view is old empties as [`Window::drop_before`].
    pub fn drop_before_keeping(&mut self, t_s: f64, keep: usize, oldest_s: f64) {
        if self.samples.back().is_none_or(|s| s.t_s < t_s) {
            self.samples.clear();
            return;
        }
        while self
            .samples
            .front()
            .is_some_and(|s| s.t_s < t_s && (self.samples.len() > keep || s.t_s < oldest_s))
        {
            self.samples.pop_front();
        }
    }

    pub fn clear(&mut self) {
        self.samples.clear();
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The robust summary, rotations taken about `anchor` (use the reference rotation, so
    /// rotation vectors stay small and their per-axis median is meaningful); `None` when empty.
    pub fn summary(&self, anchor: &UnitQuaternion<f64>) -> Option<Summary> {
        let n = self.samples.len();
        if n == 0 {
            return None;
        }
        let mut axis = [[0.0f64; WINDOW_CAPACITY]; 6];
        for (i, s) in self.samples.iter().enumerate() {
            let t = s.pose.translation.vector;
            let r = (s.pose.rotation * anchor.inverse()).scaled_axis();
            for k in 0..3 {
                axis[k][i] = t[k];
                axis[k + 3][i] = r[k];
            }
        }
        let mut median = [0.0; 6];
        let mut sigma = [0.0; 6];
        let mut centre = [0.0; 6];
        for k in 0..6 {
            let values = &mut axis[k][..n];
            let mut sorted = [0.0f64; WINDOW_CAPACITY];
            sorted[..n].copy_from_slice(values);
            median[k] = median_in_place(&mut sorted[..n]);
            for (d, v) in sorted[..n].iter_mut().zip(values.iter()) {
                *d = (v - median[k]).abs();
            }
            sigma[k] = 1.4826 * median_in_place(&mut sorted[..n]);
            // The mean of the samples within 3 robust sigmas of the median: as robust to a
            // misdetected frame as the median, and less noisy (the median wastes a third of
            // the information in well-behaved noise).
            let limit = 3.0 * sigma[k].max(1e-9);
            let (mut sum, mut count) = (0.0, 0usize);
            for v in values.iter() {
                if (v - median[k]).abs() <= limit {
                    sum += v;
                    count += 1;
                }
            }
            centre[k] = if count > 0 {
                sum / count as f64
            } else {
                median[k]
            };
        }
        let median = centre;
        let rotation =
            UnitQuaternion::from_scaled_axis(Vector3::new(median[3], median[4], median[5]))
                * anchor;
        let pose = Pose::from_parts(
            Vector3::new(median[0], median[1], median[2]).into(),
            rotation,
        );
        let first = self.samples.front().map_or(0.0, |s| s.t_s);
        let last = self.samples.back().map_or(0.0, |s| s.t_s);
        Some(Summary {
            pose,
            spread_mm: Vector3::new(sigma[0], sigma[1], sigma[2]).norm(),
            spread_deg: Vector3::new(sigma[3], sigma[4], sigma[5])
                .norm()
                .to_degrees(),
            count: n,
            span_s: last - first,
        })
    }
}

/// The median of `values` (reordered in place; the mean of the middle two for an even count).
fn median_in_place(values: &mut [f64]) -> f64 {
    let n = values.len();
    let cmp = |a: &f64, b: &f64| a.total_cmp(b);
    let (_, upper, _) = values.select_nth_unstable_by(n / 2, cmp);
    let upper = *upper;
    if n % 2 == 1 {
        upper
    } else {
        let lower = values[..n / 2].iter().copied().fold(f64::MIN, f64::max);
        0.5 * (lower + upper)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    #[test]
    fn the_median_ignores_one_wild_sample() {
        let mut w = Window::default();
        for i in 0..9 {
            let x = if i == 4 { 50.0 } else { 1.0 + 0.01 * i as f64 };
            w.push(
                i as f64 * 0.1,
                Pose::from_parts(Translation3::new(x, 2.0, 3.0), UnitQuaternion::identity()),
            );
        }
        let s = w.summary(&UnitQuaternion::identity()).unwrap();
        assert!(
            (s.pose.translation.x - 1.045).abs() < 0.02,
            "{}",
            s.pose.translation.x
        );
        assert!(s.spread_mm < 0.1, "{}", s.spread_mm);
        assert_eq!(s.count, 9);
        assert!((s.span_s - 0.8).abs() < 1e-12);
        w.drop_before(0.45);
        assert_eq!(w.len(), 4);
    }

    #[test]
    fn a_slow_window_keeps_its_newest_views_within_the_reach() {
        let mut w = Window::default();
        // One view every 0.5 s: a 1 s window holds 2; keeping 8 within 10 s holds 8.
        for i in 0..30 {
            w.push(i as f64 * 0.5, Pose::identity());
        }
        w.drop_before_keeping(14.5 - 1.0, 8, 14.5 - 10.0);
        assert_eq!(w.len(), 8);
        // Within the span there are more than 8: the span decides.
        let mut fast = Window::default();
        for i in 0..30 {
            fast.push(i as f64 * 0.05, Pose::identity());
        }
        fast.drop_before_keeping(0.475, 8, 1.45 - 10.0);
        assert_eq!(fast.len(), 20);
        // The reach bounds what is kept: one view every 5 s keeps 3 within 10 s.
        let mut sparse = Window::default();
        for i in 0..10 {
            sparse.push(i as f64 * 5.0, Pose::identity());
        }
        sparse.drop_before_keeping(45.0 - 1.0, 8, 45.0 - 10.0);
        assert_eq!(sparse.len(), 3);
        // No view within the span: nothing is seen.
        sparse.drop_before_keeping(47.0 - 1.0, 8, 47.0 - 10.0);
        assert!(sparse.is_empty());
    }

    #[test]
    fn medians_of_even_and_odd_counts() {
        assert_eq!(median_in_place(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median_in_place(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median_in_place(&mut [7.0]), 7.0);
    }

    #[test]
    fn a_full_window_drops_its_oldest_sample() {
        let mut w = Window::default();
        for i in 0..(WINDOW_CAPACITY + 10) {
            w.push(i as f64, Pose::identity());
        }
        assert_eq!(w.len(), WINDOW_CAPACITY);
        let s = w.summary(&UnitQuaternion::identity()).unwrap();
        assert_eq!(s.span_s, (WINDOW_CAPACITY - 1) as f64);
    }
}
