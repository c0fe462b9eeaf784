//! Traffic lights: controllers with a fixed cycle, signal groups with phase
//! offsets, and the stop lines and trigger regions of the lanes they govern.

use serde::{Deserialize, Serialize};

use super::lane::LaneId;
use crate::geom::Vec2;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LightState {
    Green,
    Yellow,
    Red,
}

impl LightState {
    pub fn name(self) -> &'static str {
        match self {
            LightState::Green => "green",
            LightState::Yellow => "yellow",
            LightState::Red => "red",
        }
    }
}

/// Durations of one signal group's phases, seconds. The cycle length is
/// their sum; every group of a controller shares it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LightTiming {
    pub green_s: f64,
    pub yellow_s: f64,
    pub red_s: f64,
}

impl LightTiming {
    /// CARLA's defaults (10 s green, 3 s yellow) for a two-group junction.
    pub const CARLA_TWO_GROUP: LightTiming = LightTiming { green_s: 10.0, yellow_s: 3.0, red_s: 13.0 };

    pub fn cycle_s(&self) -> f64 {
        self.green_s + self.yellow_s + self.red_s
    }

    /// Timing for `groups` groups taking turns: each is red while the others
    /// run green and yellow.
    pub fn for_groups(green_s: f64, yellow_s: f64, groups: usize) -> LightTiming {
        let red_s = (groups.max(2) - 1) as f64 * (green_s + yellow_s);
        LightTiming { green_s, yellow_s, red_s }
    }
}

/// A set of lights that change together in a fixed cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct LightController {
    pub id: u32,
    pub timing: LightTiming,
    /// Offset of each signal group into the cycle: group g turns green when
    /// `(t + episode_offset) mod cycle == group_offsets_s[g]`.
    pub group_offsets_s: Vec<f64>,
}

impl LightController {
    /// State of signal group `group` at controller time `t_s` (episode time
    /// plus the episode's phase offset for this controller).
    pub fn state(&self, group: u32, t_s: f64) -> LightState {
        let cycle = self.timing.cycle_s();
        let off = self.group_offsets_s.get(group as usize).copied().unwrap_or(0.0);
        let phase = (t_s - off).rem_euclid(cycle);
        if phase < self.timing.green_s {
            LightState::Green
        } else if phase < self.timing.green_s + self.timing.yellow_s {
            LightState::Yellow
        } else {
            LightState::Red
        }
    }

    /// Seconds until this group's state next changes, from `t_s`.
    pub fn time_to_change(&self, group: u32, t_s: f64) -> f64 {
        let cycle = self.timing.cycle_s();
        let off = self.group_offsets_s.get(group as usize).copied().unwrap_or(0.0);
        let phase = (t_s - off).rem_euclid(cycle);
        let g = self.timing.green_s;
        let gy = g + self.timing.yellow_s;
        if phase < g {
            g - phase
        } else if phase < gy {
            gy - phase
        } else {
            cycle - phase
        }
    }
}

/// Where a governed lane must stop: arc length `s` of the stop line on
/// `lane`; the trigger region is the `trigger_length_m` before it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StopLine {
    pub lane: LaneId,
    pub s: f64,
    pub trigger_length_m: f64,
}

/// One traffic light (signal head) governing one or more incoming lanes.
#[derive(Debug, Clone, PartialEq)]
pub struct TrafficLight {
    pub id: u32,
    /// Source id (OpenDRIVE signal id or the generator's numbering).
    pub source_id: String,
    pub controller: u32,
    pub group: u32,
    /// Where the head stands (for rendering), metres.
    pub position: Vec2,
    pub stop_lines: Vec<StopLine>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_groups_alternate() {
        let c = LightController { id: 0, timing: LightTiming::CARLA_TWO_GROUP, group_offsets_s: vec![0.0, 13.0] };
        assert_eq!(c.state(0, 0.0), LightState::Green);
        assert_eq!(c.state(1, 0.0), LightState::Red);
        assert_eq!(c.state(0, 10.5), LightState::Yellow);
        assert_eq!(c.state(0, 13.0), LightState::Red);
        assert_eq!(c.state(1, 13.0), LightState::Green);
        assert_eq!(c.state(1, 24.0), LightState::Yellow);
        assert_eq!(c.state(0, 26.0), LightState::Green);
        // Never both green at once.
        for k in 0..520 {
            let t = k as f64 * 0.05;
            assert!(!(c.state(0, t) == LightState::Green && c.state(1, t) == LightState::Green), "t={t}");
        }
        assert!((c.time_to_change(0, 4.0) - 6.0).abs() < 1e-12);
        assert!((c.time_to_change(0, 11.0) - 2.0).abs() < 1e-12);
        assert!((c.time_to_change(0, 20.0) - 6.0).abs() < 1e-12);
    }

    #[test]
    fn timing_for_groups() {
        let t = LightTiming::for_groups(10.0, 3.0, 3);
        assert_eq!(t.red_s, 26.0);
        assert_eq!(t.cycle_s(), 39.0);
    }
}
