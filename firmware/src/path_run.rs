//! A path being driven: the waypoints and the follower's progress, applied to
//! the control loop tick by tick. The board's [`crate::app::Robot`] runs it for `PATH START`,
//! and the simulator runs the same for evaluation's path scenarios.

use crate::control::{ControlLoop, PolicyFn};
use crate::path::{Follower, FollowerConfig, Guidance, Path};

/// The waypoints and, while one runs, the follower driving them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PathRun {
    path: Path,
    follower: Option<Follower>,
    done: bool,
}

/// What a path is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PathState {
    /// Not started, or stopped before its end.
    Idle,
    /// Being followed.
    Running,
    /// Its last waypoint was reached.
    Done,
}

impl PathState {
    /// The name `PATH?` reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::Idle => "idle",
            Self::Running => "running",
            Self::Done => "done",
        }
    }
}

impl PathRun {
    /// The waypoints.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The waypoints, to add to or clear (a running path keeps following what they become).
    pub fn path_mut(&mut self) -> &mut Path {
        &mut self.path
    }

    /// Idle, running or done.
    pub fn state(&self) -> PathState {
        match (self.follower, self.done) {
            (Some(_), _) => PathState::Running,
            (None, true) => PathState::Done,
            (None, false) => PathState::Idle,
        }
    }

    /// Arc length reached along the path, m (all of it once done).
    pub fn along(&self) -> f32 {
        match (self.follower, self.done) {
            (Some(f), _) => f.along(),
            (None, true) => self.path.length(),
            (None, false) => 0.0,
        }
    }

    /// Starts following from where `control`'s robot stands: its place and heading become the
    /// waypoints' origin.
    pub fn start<P: PolicyFn>(&mut self, control: &mut ControlLoop<P>) {
        control.reset_pose();
        self.follower = Some(Follower::new(FollowerConfig::default()));
        self.done = false;
    }

    /// Stops a running path: speed and turn back to zero (the waypoints are kept).
    pub fn stop<P: PolicyFn>(&mut self, control: &mut ControlLoop<P>) {
        if self.follower.take().is_some() {
            control.balance_mut().set_speed_setpoint(0.0);
            control.set_yaw_rate(0.0);
        }
    }

    /// Stops a running path and forgets the waypoints.
    pub fn clear<P: PolicyFn>(&mut self, control: &mut ControlLoop<P>) {
        self.stop(control);
        self.path.clear();
        self.done = false;
    }

    /// One tick of a running path, after `control` sensed: the follower's speed as the
    /// setpoint and its yaw rate the loop's to hold, from the loop's pose;
    /// at the path's end, standing still. Does nothing unless running.
    pub fn tick<P: PolicyFn>(&mut self, control: &mut ControlLoop<P>) {
        let Some(follower) = self.follower.as_mut() else {
            return;
        };
        match follower.guide(&self.path, control.pose()) {
            Guidance::Drive { speed, yaw_rate } => {
                control.balance_mut().set_speed_setpoint(speed);
                control.set_yaw_rate(yaw_rate);
            }
            Guidance::Done => {
                self.stop(control);
                self.done = true;
            }
        }
    }
}
