//! The observation vector's layout: one table, read by the simulator when it
//! writes observations and exported to Python so that the policy slices its
//! four streams by name.
//!
//! `[telemetry 4, route 26, rules 5, lidar n]` as in the paper's observation
//! section; 99 values at 64 LiDAR bins. Every entry is `raw / scale`, clipped
//! to `[lo, hi]`.

use serde::{Deserialize, Serialize};

/// The four streams of the multi-stream policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Stream {
    Telemetry,
    Route,
    Rules,
    Lidar,
}

impl Stream {
    pub const ALL: [Stream; 4] = [Stream::Telemetry, Stream::Route, Stream::Rules, Stream::Lidar];
    pub fn name(self) -> &'static str {
        match self {
            Stream::Telemetry => "telemetry",
            Stream::Route => "route",
            Stream::Rules => "rules",
            Stream::Lidar => "lidar",
        }
    }
}

/// One observation entry (or, for waypoints and LiDAR, a repeated group).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Field {
    pub name: &'static str,
    pub stream: Stream,
    /// How many consecutive values this field occupies.
    pub count: usize,
    /// Raw quantity divided by this gives the observed value.
    pub scale: f64,
    pub lo: f64,
    pub hi: f64,
    pub unit: &'static str,
    pub doc: &'static str,
}

/// Normalisation constants. The paper does not give them; these keep each
/// value of a typical urban episode within about [-1, 1].
pub mod scale {
    /// Speed normaliser, m/s (CARLA towns: 30-50 km/h limits).
    pub const SPEED_MPS: f64 = 10.0;
    /// Ego-frame waypoint offsets: 10 waypoints at 2 m span 20 m.
    pub const WAYPOINT_M: f64 = 20.0;
    /// Lateral deviation normaliser: about half a lane width.
    pub const LATERAL_M: f64 = 2.0;
    /// Goal position and distance normaliser: the longest curriculum route.
    pub const GOAL_M: f64 = 150.0;
    /// Curvature gain: the reward's 12 m curvature gain, so 1.0 means a
    /// 12 m radius turn.
    pub const CURVATURE_M: f64 = 12.0;
    /// Distance to the trigger region beyond which a light is not shown.
    pub const LIGHT_M: f64 = 50.0;
}

/// Number of future route waypoints in the observation.
pub const N_WAYPOINTS: usize = 10;

const FIELDS_FIXED: [Field; 13] = [
    Field { name: "speed", stream: Stream::Telemetry, count: 1, scale: scale::SPEED_MPS, lo: 0.0, hi: 3.0, unit: "m/s", doc: "vehicle speed" },
    Field { name: "steer", stream: Stream::Telemetry, count: 1, scale: 1.0, lo: -1.0, hi: 1.0, unit: "", doc: "last applied steering command" },
    Field { name: "throttle", stream: Stream::Telemetry, count: 1, scale: 1.0, lo: 0.0, hi: 1.0, unit: "", doc: "last applied throttle command" },
    Field { name: "brake", stream: Stream::Telemetry, count: 1, scale: 1.0, lo: 0.0, hi: 1.0, unit: "", doc: "last applied brake command" },
    Field { name: "waypoints", stream: Stream::Route, count: 2 * N_WAYPOINTS, scale: scale::WAYPOINT_M, lo: -3.0, hi: 3.0, unit: "m", doc: "ego-frame (x forward, y left) offsets of the next 10 route waypoints, interleaved x0, y0, x1, y1, ...; the goal repeats past the route's end" },
    Field { name: "lateral_deviation", stream: Stream::Route, count: 1, scale: scale::LATERAL_M, lo: -3.0, hi: 3.0, unit: "m", doc: "signed lateral offset from the route, left positive" },
    Field { name: "goal_x", stream: Stream::Route, count: 1, scale: scale::GOAL_M, lo: -2.0, hi: 2.0, unit: "m", doc: "goal position, ego frame, forward" },
    Field { name: "goal_y", stream: Stream::Route, count: 1, scale: scale::GOAL_M, lo: -2.0, hi: 2.0, unit: "m", doc: "goal position, ego frame, left" },
    Field { name: "goal_distance", stream: Stream::Route, count: 1, scale: scale::GOAL_M, lo: 0.0, hi: 2.0, unit: "m", doc: "remaining route distance to the goal" },
    Field { name: "heading_alignment", stream: Stream::Route, count: 1, scale: 1.0, lo: -1.0, hi: 1.0, unit: "", doc: "cosine of the angle between vehicle heading and route direction" },
    Field { name: "curvature", stream: Stream::Route, count: 1, scale: 1.0 / scale::CURVATURE_M, lo: -1.0, hi: 1.0, unit: "1/m", doc: "route curvature at the vehicle, left positive, times 12 m" },
    Field { name: "light_state", stream: Stream::Rules, count: 3, scale: 1.0, lo: 0.0, hi: 1.0, unit: "", doc: "one-hot red, yellow, green of the light governing the route ahead (all 0 when none within 50 m)" },
    Field { name: "light_distance", stream: Stream::Rules, count: 1, scale: scale::LIGHT_M, lo: 0.0, hi: 1.0, unit: "m", doc: "distance along the route to the next light's trigger region (0 inside it, 1 when none)" },
];

const FIELD_STOP_ZONE: Field = Field { name: "stop_zone", stream: Stream::Rules, count: 1, scale: 1.0, lo: 0.0, hi: 1.0, unit: "", doc: "1 while the light ahead is red and its stop line is within 20 m" };

const FIELD_STOP_LINE: Field = Field { name: "stop_line_distance", stream: Stream::Rules, count: 1, scale: scale::LIGHT_M, lo: 0.0, hi: 1.0, unit: "m", doc: "distance along the route to the next light's stop line (1 when none within 50 m); an opt-in rule value, not the paper's" };

/// Observation values beyond the paper's, each off by default (the paper's
/// 99 values at 64 bins).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObsOptions {
    /// A sixth rule value: the route distance to the next light's stop line.
    /// The paper's light distance runs to the trigger region, so it reads 0
    /// over the last metres before the line, where a stop is decided.
    pub stop_line_distance: bool,
}

/// The layout for a given LiDAR bin count and options.
#[derive(Debug, Clone, Serialize)]
pub struct ObsLayout {
    pub fields: Vec<Field>,
    pub n_lidar: usize,
}

impl ObsLayout {
    /// The paper's layout.
    pub fn new(n_lidar: usize) -> ObsLayout {
        ObsLayout::with_options(n_lidar, ObsOptions::default())
    }

    pub fn with_options(n_lidar: usize, opts: ObsOptions) -> ObsLayout {
        let mut fields: Vec<Field> = FIELDS_FIXED.to_vec();
        fields.push(FIELD_STOP_ZONE);
        if opts.stop_line_distance {
            fields.push(FIELD_STOP_LINE);
        }
        fields.push(Field {
            name: "lidar",
            stream: Stream::Lidar,
            count: n_lidar,
            scale: 1.0,
            lo: 0.0,
            hi: 1.0,
            unit: "",
            doc: "minimum obstacle distance per sector over the range, right to left over the forward 180 degrees (1 = nothing in range)",
        });
        ObsLayout { fields, n_lidar }
    }

    pub fn dim(&self) -> usize {
        self.fields.iter().map(|f| f.count).sum()
    }

    /// Offset of the first value of `name`.
    pub fn offset(&self, name: &str) -> Option<usize> {
        let mut off = 0;
        for f in &self.fields {
            if f.name == name {
                return Some(off);
            }
            off += f.count;
        }
        None
    }

    /// (start, end) of a stream's contiguous slice.
    pub fn stream_range(&self, stream: Stream) -> (usize, usize) {
        let mut off = 0;
        let mut start = None;
        for f in &self.fields {
            match (start, f.stream == stream) {
                (None, true) => start = Some(off),
                (Some(s), false) => return (s, off),
                _ => {}
            }
            off += f.count;
        }
        (start.unwrap_or(off), off)
    }

    /// Lower and upper bound of every value, for the observation space.
    pub fn bounds(&self) -> (Vec<f32>, Vec<f32>) {
        let mut lo = Vec::with_capacity(self.dim());
        let mut hi = Vec::with_capacity(self.dim());
        for f in &self.fields {
            for _ in 0..f.count {
                lo.push(f.lo as f32);
                hi.push(f.hi as f32);
            }
        }
        (lo, hi)
    }
}

/// Offsets used by the writer, fixed by the table above (the LiDAR's is
/// the paper layout's; optional rule values sit between the stop zone and
/// the LiDAR: [`lidar_offset`]).
pub(crate) mod off {
    pub const SPEED: usize = 0;
    pub const STEER: usize = 1;
    pub const THROTTLE: usize = 2;
    pub const BRAKE: usize = 3;
    pub const WAYPOINTS: usize = 4;
    pub const LATERAL: usize = 24;
    pub const GOAL_X: usize = 25;
    pub const GOAL_Y: usize = 26;
    pub const GOAL_DIST: usize = 27;
    pub const ALIGN: usize = 28;
    pub const CURV: usize = 29;
    pub const RED: usize = 30;
    pub const YELLOW: usize = 31;
    pub const GREEN: usize = 32;
    pub const LIGHT_DIST: usize = 33;
    pub const STOP_ZONE: usize = 34;
    pub const LIDAR: usize = 35;
    /// The optional stop-line distance, when on.
    pub const STOP_LINE: usize = 35;
}

/// Where the LiDAR bins start under `opts`.
pub(crate) fn lidar_offset(opts: ObsOptions) -> usize {
    off::LIDAR + opts.stop_line_distance as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_dimensions() {
        let l = ObsLayout::new(64);
        assert_eq!(l.dim(), 99);
        assert_eq!(l.stream_range(Stream::Telemetry), (0, 4));
        assert_eq!(l.stream_range(Stream::Route), (4, 30));
        assert_eq!(l.stream_range(Stream::Rules), (30, 35));
        assert_eq!(l.stream_range(Stream::Lidar), (35, 99));
        assert_eq!(ObsLayout::new(0).dim(), 35);
        assert_eq!(ObsLayout::new(32).dim(), 67);
        assert_eq!(ObsLayout::new(128).dim(), 163);
    }

    #[test]
    fn writer_offsets_match_table() {
        let l = ObsLayout::new(64);
        for (name, o) in [
            ("speed", off::SPEED), ("steer", off::STEER), ("throttle", off::THROTTLE), ("brake", off::BRAKE),
            ("waypoints", off::WAYPOINTS), ("lateral_deviation", off::LATERAL), ("goal_x", off::GOAL_X),
            ("goal_y", off::GOAL_Y), ("goal_distance", off::GOAL_DIST), ("heading_alignment", off::ALIGN),
            ("curvature", off::CURV), ("light_state", off::RED), ("light_distance", off::LIGHT_DIST),
            ("stop_zone", off::STOP_ZONE), ("lidar", off::LIDAR),
        ] {
            assert_eq!(l.offset(name), Some(o), "{name}");
        }
        assert_eq!(off::YELLOW, off::RED + 1);
        assert_eq!(off::GREEN, off::RED + 2);
    }

    #[test]
    fn stop_line_option_is_a_sixth_rule_value() {
        let opts = ObsOptions { stop_line_distance: true };
        let l = ObsLayout::with_options(64, opts);
        assert_eq!(l.dim(), 100);
        assert_eq!(l.stream_range(Stream::Rules), (30, 36));
        assert_eq!(l.stream_range(Stream::Lidar), (36, 100));
        assert_eq!(l.offset("stop_line_distance"), Some(off::STOP_LINE));
        assert_eq!(l.offset("lidar"), Some(lidar_offset(opts)));
        assert_eq!(lidar_offset(ObsOptions::default()), off::LIDAR);
        assert_eq!(ObsLayout::new(64).offset("stop_line_distance"), None);
    }
}
