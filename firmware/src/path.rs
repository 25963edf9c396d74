//! A desired path and its follower: waypoints in the pose's frame ([`crate::pose`]), and pure
//! pursuit (Coulter 1992) turning them into the forward speed and yaw rate the balance loop is
//! to hold, slowing where the path turns.
//!
//! The paper's conclusion names the limit this lifts: "The robot cannot move on the desired
//! path." The follower is pure geometry on the estimated pose, so the chip, the simulator and
//! evaluation run the same code; how well the robot then holds the speed and yaw rate asked of
//! it is the balance loop's part.

use crate::pose::Pose;

/// The most waypoints a path holds (the link sends one per line).
pub const MAX_WAYPOINTS: usize = 32;

/// The largest coordinate a waypoint may have, m: far beyond what dead reckoning without
/// encoders can hold, and small enough that no sum of segment lengths loses precision.
pub const MAX_COORDINATE: f32 = 100.0;

/// Why a waypoint was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PathError {
    /// The path holds [`MAX_WAYPOINTS`] already.
    Full,
    /// A coordinate is NaN or infinite.
    NonFinite,
    /// A coordinate is beyond ±[`MAX_COORDINATE`].
    OutOfRange,
}

/// Waypoints `[x, y]` (m) in the pose's frame, followed in order as straight segments.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Path {
    points: [[f32; 2]; MAX_WAYPOINTS],
    len: usize,
}

impl Default for Path {
    fn default() -> Self {
        Self::new()
    }
}

/// Where a position lies against a path: the nearest point's segment and arc length along the
/// path, and the distance to it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// The segment (from waypoint `segment` to `segment + 1`) the nearest point lies on.
    pub segment: usize,
    /// Arc length from the first waypoint to the nearest point, m.
    pub along: f32,
    /// Distance from the position to the nearest point, m (the cross-track error).
    pub distance: f32,
}

impl Path {
    /// An empty path.
    pub const fn new() -> Self {
        Self {
            points: [[0.0; 2]; MAX_WAYPOINTS],
            len: 0,
        }
    }

    /// Appends a waypoint (a repeat of the last one is accepted and adds nothing); a full path, a
    /// non-finite or an out-of-range coordinate is refused and the path is unchanged.
    pub fn push(&mut self, point: [f32; 2]) -> Result<(), PathError> {
        if point.iter().any(|v| !v.is_finite()) {
            return Err(PathError::NonFinite);
        }
        if point.iter().any(|v| v.abs() > MAX_COORDINATE) {
            return Err(PathError::OutOfRange);
        }
        // A repeat of the last waypoint (a line sent again after a lost reply) adds nothing: a
        // zero-length segment would only stall the follower's search.
        if self.points().last() == Some(&point) {
            return Ok(());
        }
        let slot = self.points.get_mut(self.len).ok_or(PathError::Full)?;
        *slot = point;
        self.len += 1;
        Ok(())
    }

    /// Forgets every waypoint.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// The waypoints, in order.
    pub fn points(&self) -> &[[f32; 2]] {
        &self.points[..self.len]
    }

    /// Number of waypoints.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True without waypoints.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The segments' total length, m.
    pub fn length(&self) -> f32 {
        self.points().windows(2).map(|w| dist(w[0], w[1])).sum()
    }

    /// The point at arc length `along` (clamped to the path), or None for an empty path.
    pub fn point_at(&self, along: f32) -> Option<[f32; 2]> {
        let pts = self.points();
        let first = *pts.first()?;
        let mut left = along.max(0.0);
        for w in pts.windows(2) {
            let l = dist(w[0], w[1]);
            if left <= l && l > 0.0 {
                let t = left / l;
                return Some([lerp(w[0][0], w[1][0], t), lerp(w[0][1], w[1][1], t)]);
            }
            left -= l;
        }
        Some(*pts.last().unwrap_or(&first))
    }

    /// The nearest point to `p` of segments `from..=to` (clamped to the path) at arc length
    /// `min_along` or beyond; None for a path of fewer than two waypoints. Searching a window
    /// rather than every segment keeps a follower on its part of a path that crosses itself (a
    /// figure-eight), and the least arc length on its way back along a path that returns over
    /// itself (out and back).
    pub fn project_ahead(
        &self,
        p: [f32; 2],
        from: usize,
        to: usize,
        min_along: f32,
    ) -> Option<Projection> {
        let pts = self.points();
        if pts.len() < 2 {
            return None;
        }
        let last = pts.len() - 2;
        let mut before: f32 = pts
            .windows(2)
            .take(from.min(last))
            .map(|w| dist(w[0], w[1]))
            .sum();
        let mut best: Option<Projection> = None;
        for segment in from.min(last)..=to.min(last) {
            let (a, b) = (pts[segment], pts[segment + 1]);
            let l = dist(a, b);
            let t = if l > 0.0 {
                (((p[0] - a[0]) * (b[0] - a[0]) + (p[1] - a[1]) * (b[1] - a[1])) / (l * l))
                    .clamp(0.0, 1.0)
            } else {
                0.0
            };
            // On a segment that reaches `min_along`, the nearest point at or beyond it.
            let t = if before + t * l < min_along && l > 0.0 {
                ((min_along - before) / l).clamp(t, 1.0)
            } else {
                t
            };
            let q = [lerp(a[0], b[0], t), lerp(a[1], b[1], t)];
            let d = dist(p, q);
            if before + t * l >= min_along && best.is_none_or(|b| d < b.distance) {
                best = Some(Projection {
                    segment,
                    along: before + t * l,
                    distance: d,
                });
            }
            before += l;
        }
        best
    }

    /// The nearest point of the whole path to `p` ([`Self::project_ahead`] every segment):
    /// the cross-track error evaluation measures a trajectory by.
    pub fn project(&self, p: [f32; 2]) -> Option<Projection> {
        self.project_ahead(p, 0, MAX_WAYPOINTS, f32::NEG_INFINITY)
    }
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    libm::hypotf(b[0] - a[0], b[1] - a[1])
}

fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

/// How the follower drives a path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FollowerConfig {
    /// Forward speed on straight stretches, m/s.
    pub speed: f32,
    /// How far ahead along the path the pursued point lies, m.
    pub lookahead: f32,
    /// The largest yaw rate asked for, rad/s.
    pub max_yaw_rate: f32,
    /// The path is complete within this distance of its last waypoint, m.
    pub goal_tolerance: f32,
}

impl Default for FollowerConfig {
    /// 0.1 m/s (the speed the path issue's acceptance runs at), a 0.12 m lookahead, 1 rad/s,
    /// 3 cm at the goal.
    fn default() -> Self {
        Self {
            speed: 0.1,
            lookahead: 0.12,
            max_yaw_rate: 1.0,
            goal_tolerance: 0.03,
        }
    }
}

/// What the follower asks of the balance loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Guidance {
    /// Hold this forward speed (m/s) and yaw rate (rad/s, counterclockwise).
    Drive {
        /// Forward speed, m/s.
        speed: f32,
        /// Yaw rate, rad/s.
        yaw_rate: f32,
    },
    /// The last waypoint is reached: stand still.
    Done,
}

/// Pure pursuit along a [`Path`], keeping its progress so that it never skips ahead to a later
/// part of the path that passes nearby.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Follower {
    config: FollowerConfig,
    segment: usize,
    along: f32,
    done: bool,
}

impl Follower {
    /// A follower at the start of a path.
    pub fn new(config: FollowerConfig) -> Self {
        Self {
            config,
            segment: 0,
            along: 0.0,
            done: false,
        }
    }

    /// Back to the path's start.
    pub fn restart(&mut self) {
        *self = Self::new(self.config);
    }

    /// Arc length reached along the path, m.
    pub fn along(&self) -> f32 {
        self.along
    }

    /// Whether the path is complete.
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// The speed and yaw rate to hold at `pose` (a path of one waypoint is driven to as a
    /// path from where the robot stands).
    pub fn guide(&mut self, path: &Path, pose: Pose) -> Guidance {
        let here = [pose.x, pose.y];
        let (Some(goal), false) = (path.points().last().copied(), self.done) else {
            self.done = true;
            return Guidance::Done;
        };
        let total = path.length();
        // The nearest point on this segment or the next two, never behind the progress made and
        // at most a lookahead beyond it (a short closed path's last segment passes its start).
        if let Some(p) = path.project_ahead(here, self.segment, self.segment + 2, self.along)
            && p.along <= self.along + self.config.lookahead
        {
            self.segment = p.segment;
            self.along = p.along;
        }
        let to_goal = dist(here, goal);
        if to_goal <= self.config.goal_tolerance && total - self.along <= self.config.lookahead {
            self.done = true;
            return Guidance::Done;
        }
        let target = path
            .point_at(self.along + self.config.lookahead)
            .unwrap_or(goal);
        // The pursued point in the robot's frame (x ahead, y to the left).
        let (s, c) = libm::sincosf(pose.heading);
        let (dx, dy) = (target[0] - here[0], target[1] - here[1]);
        let (ax, ay) = (c * dx + s * dy, -s * dx + c * dy);
        let bearing = libm::atan2f(ay, ax);
        // Slow where the path turns (the pursued point off to the side) and near the goal;
        // past ±90° stand and turn towards it.
        let remaining = (total - self.along).max(to_goal);
        let mut speed = self.config.speed * libm::cosf(bearing).max(0.0);
        speed = speed.min(self.config.speed * (remaining / self.config.lookahead).min(1.0));
        let l2 = (ax * ax + ay * ay).max(1e-6);
        let curvature = 2.0 * ay / l2;
        let max = self.config.max_yaw_rate;
        let yaw_rate = if ax <= 0.0 {
            max.copysign(ay)
        } else {
            (speed.max(0.3 * self.config.speed) * curvature).clamp(-max, max)
        };
        Guidance::Drive { speed, yaw_rate }
    }
}

#[cfg(test)]
mod tests {
    extern crate std;

    use super::*;

    #[test]
    fn waypoints_beyond_the_limits_are_refused_and_leave_the_path_as_it_was() {
        let mut p = Path::new();
        assert_eq!(p.push([f32::NAN, 0.0]), Err(PathError::NonFinite));
        assert_eq!(p.push([0.0, f32::INFINITY]), Err(PathError::NonFinite));
        assert_eq!(p.push([0.0, 100.5]), Err(PathError::OutOfRange));
        assert!(p.is_empty());
        for k in 0..MAX_WAYPOINTS {
            p.push([k as f32 * 0.1, 0.0]).unwrap();
        }
        assert_eq!(p.push([0.0, 0.0]), Err(PathError::Full));
        assert_eq!(p.len(), MAX_WAYPOINTS);
        assert!((p.length() - 3.1).abs() < 1e-4);
        p.clear();
        assert!(p.is_empty() && p.length() == 0.0);
    }

    #[test]
    fn out_and_back_a_repeated_waypoint_and_a_small_triangle_are_each_driven_to_their_end() {
        let path = |points: &[[f32; 2]]| {
            let mut p = Path::new();
            for w in points {
                p.push(*w).unwrap();
            }
            p
        };
        // Out to 1 m and back along the same line.
        let (rms, _, done) = drive(&path(&[[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]), 60.0);
        assert!(done.is_some(), "out and back: not done, RMS {rms}");
        // A waypoint sent three times counts once.
        let repeated = path(&[[0.0, 0.0], [0.5, 0.0], [0.5, 0.0], [0.5, 0.0], [0.5, 0.5]]);
        assert_eq!(repeated.len(), 3);
        assert!(
            drive(&repeated, 60.0).2.is_some(),
            "repeated waypoint: not done"
        );
        // A closed triangle whose last segment passes near the start: not done at the start.
        let triangle = path(&[[0.0, 0.0], [0.6, 0.0], [0.3, 0.4], [0.0, 0.0]]);
        let (_, _, done) = drive(&triangle, 60.0);
        let t = done.expect("triangle: not done");
        assert!(t > 0.8 * triangle.length() / 0.1, "done too soon: {t} s");
    }

    #[test]
    fn the_projection_finds_the_nearest_point_and_its_arc_length() {
        let mut p = Path::new();
        for w in [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]] {
            p.push(w).unwrap();
        }
        let q = p.project([0.5, 0.2]).unwrap();
        assert_eq!(q.segment, 0);
        assert!((q.along - 0.5).abs() < 1e-6 && (q.distance - 0.2).abs() < 1e-6);
        let q = p.project([1.3, 0.6]).unwrap();
        assert_eq!(q.segment, 1);
        assert!((q.along - 1.6).abs() < 1e-6 && (q.distance - 0.3).abs() < 1e-6);
        assert_eq!(p.point_at(1.25), Some([1.0, 0.25]));
        assert_eq!(p.point_at(9.0), Some([1.0, 1.0]));
    }

    /// A unicycle whose speed and yaw rate follow the commands with a 0.2 s lag (the balance
    /// loop's answer is no faster), driven along `path` from the origin facing +x: the RMS and
    /// largest cross-track error of its trajectory, and the seconds it took (None: not done in
    /// `limit` s).
    fn drive(path: &Path, limit: f32) -> (f32, f32, Option<f32>) {
        let (dt, lag) = (0.005f32, 0.2f32);
        let mut f = Follower::new(FollowerConfig::default());
        let (mut pose, mut v, mut w) = (Pose::default(), 0.0f32, 0.0f32);
        let (mut sq, mut worst, mut n) = (0.0f32, 0.0f32, 0u32);
        let steps = (limit / dt) as u32;
        for k in 0..steps {
            let (speed, yaw_rate) = match f.guide(path, pose) {
                Guidance::Drive { speed, yaw_rate } => (speed, yaw_rate),
                Guidance::Done => {
                    let rms = libm::sqrtf(sq / n.max(1) as f32);
                    return (rms, worst, Some(k as f32 * dt));
                }
            };
            v += (speed - v) * dt / lag;
            w += (yaw_rate - w) * dt / lag;
            pose.advance(w, v, dt);
            let e = path.project([pose.x, pose.y]).unwrap().distance;
            sq += e * e;
            worst = worst.max(e);
            n += 1;
        }
        (libm::sqrtf(sq / n.max(1) as f32), worst, None)
    }

    #[test]
    fn pure_pursuit_drives_the_square_and_the_figure_eight_within_a_few_centimetres() {
        // The path issue's square: 1 m sides, turning left.
        let mut square = Path::new();
        for w in [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 0.0]] {
            square.push(w).unwrap();
        }
        let (rms, worst, done) = drive(&square, 120.0);
        std::println!("square: RMS {rms} m, max {worst} m, done after {done:?} s");
        assert!(done.is_some(), "the square was not completed");
        assert!(
            rms < 0.03 && worst < 0.1,
            "square: RMS {rms} m, max {worst} m"
        );
        // A figure-eight of two 0.5 m circles meeting at the origin, 15 waypoints each and the
        // origin again: the left circle counterclockwise, then the right one clockwise; the path
        // crosses itself at the origin.
        let mut eight = Path::new();
        let step = core::f32::consts::TAU / 15.0;
        for k in 0..15 {
            let a = -core::f32::consts::FRAC_PI_2 + k as f32 * step;
            eight
                .push([0.5 * libm::cosf(a), 0.5 + 0.5 * libm::sinf(a)])
                .unwrap();
        }
        for k in 0..15 {
            let a = core::f32::consts::FRAC_PI_2 - k as f32 * step;
            eight
                .push([0.5 * libm::cosf(a), -0.5 + 0.5 * libm::sinf(a)])
                .unwrap();
        }
        eight.push([0.0, 0.0]).unwrap();
        let (rms, worst, done) = drive(&eight, 200.0);
        std::println!("figure-eight: RMS {rms} m, max {worst} m, done after {done:?} s");
        assert!(done.is_some(), "the figure-eight was not completed");
        assert!(
            rms < 0.03 && worst < 0.1,
            "figure-eight: RMS {rms} m, max {worst} m"
        );
    }
}
