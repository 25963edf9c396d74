//! The path scenarios' shapes and what following them is measured by: the true trajectory's
//! cross-track error against the path, the follower's against its own estimated pose, the end
//! position's error and the estimate's drift from the truth.

use epersist_firmware::Path;
use serde::Serialize;

use crate::metrics::Trace;

/// The 1 m square, turning left at each corner, from the start back to it (5 waypoints).
pub fn square() -> Path {
    from_points(&[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 0.0]])
}

/// Segments per circle of [`figure_eight`]: 1 + 2 × 15 waypoints fit the path's 32, and a
/// 15-gon of radius 0.5 m lies within 1.1 cm of its circle.
pub const EIGHT_SEGMENTS: usize = 15;

/// Radius of each loop of [`figure_eight`], m.
pub const EIGHT_RADIUS: f32 = 0.5;

/// A figure-eight of two 0.5 m circles meeting at the start, where the robot points along
/// both: the left loop (counterclockwise) first, then the right one (clockwise), as a polygon
/// of [`EIGHT_SEGMENTS`] segments a loop (31 waypoints).
pub fn figure_eight() -> Path {
    let mut points = vec![[0.0, 0.0]];
    for side in [1.0f32, -1.0] {
        for k in 1..=EIGHT_SEGMENTS {
            // Around the centre (0, side · r), starting from the origin below (or above) it.
            let a = std::f32::consts::TAU * k as f32 / EIGHT_SEGMENTS as f32;
            let (s, c) = a.sin_cos();
            points.push([EIGHT_RADIUS * s, side * EIGHT_RADIUS * (1.0 - c)]);
        }
    }
    // The loops' last points are the origin exactly.
    let n = points.len();
    points[n / 2] = [0.0, 0.0];
    points[n - 1] = [0.0, 0.0];
    from_points(&points)
}

fn from_points(points: &[[f32; 2]]) -> Path {
    let mut p = Path::new();
    for &w in points {
        p.push(w)
            .expect("the scenarios' shapes fit the path's bounds");
    }
    p
}

/// A trajectory's cross-track error against a path, point by point: RMS and largest, m.
#[derive(Debug, Clone)]
pub struct CrossTrack {
    path: Path,
    sum_sq: f64,
    worst: f64,
    samples: u32,
}

impl CrossTrack {
    /// Measures against `path`, its waypoints in the frame the points come in.
    pub fn new(path: Path) -> Self {
        Self {
            path,
            sum_sq: 0.0,
            worst: 0.0,
            samples: 0,
        }
    }

    /// Adds one point of the trajectory.
    pub fn add(&mut self, point: [f32; 2]) {
        let e = self
            .path
            .project(point)
            .map_or(0.0, |p| f64::from(p.distance));
        self.sum_sq += e * e;
        self.worst = self.worst.max(e);
        self.samples += 1;
    }

    /// RMS of the error so far, m.
    pub fn rms(&self) -> f64 {
        (self.sum_sq / f64::from(self.samples.max(1))).sqrt()
    }

    /// The largest error so far, m.
    pub fn worst(&self) -> f64 {
        self.worst
    }
}

/// How well one episode followed its path, from its [`Trace`] (the truth and the loop's
/// estimate in the waypoints' frame), counted from the start to the path's end (or the
/// episode's, if never reached).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PathMetrics {
    /// The follower reached the last waypoint.
    pub completed: bool,
    /// Seconds from the start until it did; None if it never did.
    pub time_s: Option<f64>,
    /// RMS distance of the true position from the path, m.
    pub cross_track_rms_m: f64,
    /// Largest distance of the true position from the path, m.
    pub cross_track_max_m: f64,
    /// RMS distance of the loop's estimated position from the path: the follower's own error, m.
    pub follower_rms_m: f64,
    /// Distance of the true position from the last waypoint at the end, m.
    pub final_error_m: f64,
    /// Distance of the estimated position from the true one at the end: the dead reckoning's
    /// drift, m.
    pub estimate_drift_m: f64,
}

impl PathMetrics {
    /// The metrics of `trace` against `path`.
    pub fn of(trace: &Trace, path: &Path) -> Self {
        let n = trace.t.len();
        let done = trace.path_done.iter().position(|d| *d);
        let end = done.unwrap_or(n.saturating_sub(1));
        let (mut truth, mut estimate) = (CrossTrack::new(*path), CrossTrack::new(*path));
        for i in 0..n.min(end + 1) {
            truth.add([trace.x_m[i] as f32, trace.y_m[i] as f32]);
            estimate.add([trace.est_x_m[i] as f32, trace.est_y_m[i] as f32]);
        }
        let goal = path.points().last().copied().unwrap_or([0.0, 0.0]);
        // The end sample (none in an empty trace: 0).
        let at_end = |x: &[f64]| x.get(end).copied().unwrap_or(0.0);
        let (tx, ty) = (at_end(&trace.x_m), at_end(&trace.y_m));
        let (ex, ey) = (at_end(&trace.est_x_m), at_end(&trace.est_y_m));
        Self {
            completed: done.is_some(),
            time_s: done.map(|i| trace.t[i] - trace.t[0]),
            cross_track_rms_m: truth.rms(),
            cross_track_max_m: truth.worst(),
            follower_rms_m: estimate.rms(),
            final_error_m: (tx - f64::from(goal[0])).hypot(ty - f64::from(goal[1])),
            estimate_drift_m: (ex - tx).hypot(ey - ty),
        }
    }
}

/// Path metrics over a controller's episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PathSummary {
    /// Fraction of episodes that completed the path.
    pub completed_rate: f64,
    /// Mean time to complete over the completed episodes, s.
    pub time_s: Option<f64>,
    /// Mean of the episodes' true cross-track RMS, m.
    pub cross_track_rms_m: f64,
    /// Largest true cross-track error of any episode, m.
    pub cross_track_max_m: f64,
    /// Mean of the episodes' follower error RMS (estimate against path), m.
    pub follower_rms_m: f64,
    /// Mean final position error, m.
    pub final_error_m: f64,
    /// Mean drift of the estimated position from the truth at the end, m.
    pub estimate_drift_m: f64,
}

impl PathSummary {
    /// Summarises per-episode path metrics (None for none).
    pub fn of(m: &[PathMetrics]) -> Option<Self> {
        if m.is_empty() {
            return None;
        }
        let n = m.len() as f64;
        let mean = |f: &dyn Fn(&PathMetrics) -> f64| m.iter().map(f).sum::<f64>() / n;
        let times: Vec<f64> = m.iter().filter_map(|e| e.time_s).collect();
        Some(Self {
            completed_rate: m.iter().filter(|e| e.completed).count() as f64 / n,
            time_s: (!times.is_empty()).then(|| times.iter().sum::<f64>() / times.len() as f64),
            cross_track_rms_m: mean(&|e| e.cross_track_rms_m),
            cross_track_max_m: m.iter().map(|e| e.cross_track_max_m).fold(0.0, f64::max),
            follower_rms_m: mean(&|e| e.follower_rms_m),
            final_error_m: mean(&|e| e.final_error_m),
            estimate_drift_m: mean(&|e| e.estimate_drift_m),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::Sample;

    #[test]
    fn the_eight_is_two_closed_loops_of_the_asked_radius_within_the_path_bound() {
        let p = figure_eight();
        assert_eq!(p.points().len(), 1 + 2 * EIGHT_SEGMENTS);
        let circle = std::f32::consts::TAU * EIGHT_RADIUS;
        // A 15-gon's perimeter is within 1 % of its circle's.
        assert!(
            (p.length() - 2.0 * circle).abs() < 0.01 * 2.0 * circle,
            "{}",
            p.length()
        );
        assert_eq!(p.points()[EIGHT_SEGMENTS], [0.0, 0.0]);
        // Left loop above the x axis, right loop below.
        assert!(p.points()[1..EIGHT_SEGMENTS].iter().all(|w| w[1] > 0.0));
        assert!(
            p.points()[EIGHT_SEGMENTS + 1..2 * EIGHT_SEGMENTS]
                .iter()
                .all(|w| w[1] < 0.0)
        );
        assert_eq!(square().length(), 4.0);
    }

    #[test]
    fn a_known_trajectory_gives_known_path_metrics() {
        // Along the square's first side 0.1 m to its right (outside it), the estimate on it;
        // done at t = 2.
        let mut tr = Trace::default();
        for i in 0..5 {
            tr.push(Sample {
                t: f64::from(i),
                x_m: 0.25 * f64::from(i),
                y_m: -0.1,
                est_x_m: 0.25 * f64::from(i),
                est_y_m: 0.0,
                path_done: i >= 2,
                ..Sample::default()
            });
        }
        let m = PathMetrics::of(&tr, &square());
        assert!(m.completed);
        assert_eq!(m.time_s, Some(2.0));
        // Samples 0..=2, all 0.1 m off (the first one from the start corner).
        assert!((m.cross_track_rms_m - 0.1).abs() < 1e-6, "{m:?}");
        assert!((m.cross_track_max_m - 0.1).abs() < 1e-6);
        assert!(m.follower_rms_m < 1e-9);
        // The end is at (0.5, −0.1), the square's last waypoint the start.
        assert!((m.final_error_m - 0.5f64.hypot(0.1)).abs() < 1e-6);
        assert!((m.estimate_drift_m - 0.1).abs() < 1e-6);
        let s = PathSummary::of(&[
            m,
            PathMetrics {
                completed: false,
                time_s: None,
                ..m
            },
        ])
        .unwrap();
        assert_eq!((s.completed_rate, s.time_s), (0.5, Some(2.0)));
        assert!(PathSummary::of(&[]).is_none());
    }
}
