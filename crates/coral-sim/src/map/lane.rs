//! Lanes: type, geometry in lane coordinates (s, t), marks and graph links.

use serde::{Deserialize, Serialize};

use crate::geom::{Polyline, Projection, Vec2};

/// Index of a lane in [`crate::map::Map::lanes`].
pub type LaneId = u32;

/// What a lane is for; mirrors the OpenDRIVE lane types the simulator needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LaneType {
    Driving,
    Sidewalk,
    Shoulder,
    Parking,
    Biking,
    /// Border, median, curb strip, restricted: paved but not for driving.
    Border,
    Other,
}

impl LaneType {
    pub const ALL: [LaneType; 7] = [
        LaneType::Driving,
        LaneType::Sidewalk,
        LaneType::Shoulder,
        LaneType::Parking,
        LaneType::Biking,
        LaneType::Border,
        LaneType::Other,
    ];

    pub fn name(self) -> &'static str {
        match self {
            LaneType::Driving => "driving",
            LaneType::Sidewalk => "sidewalk",
            LaneType::Shoulder => "shoulder",
            LaneType::Parking => "parking",
            LaneType::Biking => "biking",
            LaneType::Border => "border",
            LaneType::Other => "other",
        }
    }
}

/// The painted mark along one side of a lane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MarkType {
    None,
    Solid,
    Broken,
    DoubleSolid,
    /// Solid on this lane's side, broken on the far side (no crossing from here).
    SolidBroken,
    /// Broken on this lane's side, solid on the far side (crossing allowed from here).
    BrokenSolid,
}

impl MarkType {
    /// Whether crossing the mark counts as a lane invasion (CARLA's lane
    /// invasion sensor reports every painted mark it crosses).
    pub fn is_painted(self) -> bool {
        self != MarkType::None
    }

    /// Whether a lane change across this mark, starting on the side the mark
    /// was recorded for, is legal.
    pub fn allows_change(self) -> bool {
        matches!(self, MarkType::None | MarkType::Broken | MarkType::BrokenSolid)
    }
}

/// A lane of the map. Driving lanes run in their direction of travel: the
/// centerline starts at the lane's entry and `t > 0` is to the driver's left.
#[derive(Debug, Clone)]
pub struct Lane {
    pub id: LaneId,
    /// Road this lane belongs to (the OpenDRIVE road id, or the generator's).
    pub road_id: i64,
    /// The lane's id within its road (OpenDRIVE convention: negative right of
    /// the reference line, positive left).
    pub source_lane: i32,
    pub kind: LaneType,
    pub centerline: Polyline,
    /// Width at each centerline vertex, metres (linear in between).
    pub widths: Vec<f64>,
    pub left_mark: MarkType,
    pub right_mark: MarkType,
    /// Junction this lane lies in (connecting lanes of a junction).
    pub junction: Option<u32>,
    pub successors: Vec<LaneId>,
    pub predecessors: Vec<LaneId>,
    /// Same-direction neighbour on the left / right.
    pub left: Option<LaneId>,
    pub right: Option<LaneId>,
    /// Oncoming lane adjacent on the left (the other side of the centre line).
    pub opposite: Option<LaneId>,
    pub speed_limit_mps: f64,
    pub left_boundary: Polyline,
    pub right_boundary: Polyline,
}

impl Lane {
    pub fn length(&self) -> f64 {
        self.centerline.length()
    }

    /// Lane width at arc length `s`, metres.
    pub fn width_at(&self, s: f64) -> f64 {
        let i = self.centerline.segment_at(s);
        let cum = self.centerline.cum_lengths();
        let u = ((s - cum[i]) / (cum[i + 1] - cum[i])).clamp(0.0, 1.0);
        self.widths[i] + (self.widths[i + 1] - self.widths[i]) * u
    }

    /// Lane coordinates of `p`: s along the centerline, t to the left.
    pub fn frame(&self, p: &Vec2) -> Projection {
        self.centerline.project(p)
    }

    /// Whether `p` lies on segment `i` of this lane's surface.
    ///
    /// A point belongs to segment i when its foot point lies inside the
    /// segment and |t| <= w/2; at interior vertices a disc of radius w/2
    /// closes the wedge-shaped gap on the outside of a bend. The lane's two
    /// end caps stay flat so that a lane does not bulge past its end.
    #[inline]
    pub fn segment_contains(&self, p: &Vec2, i: usize) -> Option<(f64, f64)> {
        let pts = self.centerline.points();
        let cum = self.centerline.cum_lengths();
        let a = pts[i];
        let len = cum[i + 1] - cum[i];
        let d = (pts[i + 1] - a) / len;
        let ap = p - a;
        let u = ap.dot(&d);
        let t = crate::geom::cross(&d, &ap);
        if (0.0..=len).contains(&u) {
            let w = self.widths[i] + (self.widths[i + 1] - self.widths[i]) * (u / len);
            if t.abs() <= 0.5 * w {
                return Some((cum[i] + u, t));
            }
            return None;
        }
        // Outer wedge at the segment's start vertex (interior vertices only):
        // points before this segment that are also past the end of the
        // previous one. Requiring both keeps the disc from reaching behind a
        // lane whose first segment is shorter than half its width.
        if u < 0.0 && i > 0 {
            let r = 0.5 * self.widths[i];
            let prev = pts[i - 1];
            let len_prev = cum[i] - cum[i - 1];
            let beyond_prev = (p - prev).dot(&((a - prev) / len_prev)) > len_prev;
            if beyond_prev && ap.norm_squared() <= r * r {
                return Some((cum[i], t.signum() * ap.norm()));
            }
        }
        None
    }

    /// Whether the lane's surface contains `p`; returns (s, t) if so.
    pub fn contains(&self, p: &Vec2) -> Option<(f64, f64)> {
        (0..self.centerline.points().len() - 1).find_map(|i| self.segment_contains(p, i))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn straight_lane(len: f64, width: f64) -> Lane {
        let c = Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(len, 0.0)]).unwrap();
        Lane {
            id: 0,
            road_id: 0,
            source_lane: -1,
            kind: LaneType::Driving,
            left_boundary: c.offset(|_| width / 2.0),
            right_boundary: c.offset(|_| -width / 2.0),
            centerline: c,
            widths: vec![width, width],
            left_mark: MarkType::Broken,
            right_mark: MarkType::Solid,
            junction: None,
            successors: vec![],
            predecessors: vec![],
            left: None,
            right: None,
            opposite: None,
            speed_limit_mps: 13.9,
        }
    }

    #[test]
    fn contains_respects_width_and_ends() {
        let l = straight_lane(20.0, 3.5);
        assert_eq!(l.contains(&Vec2::new(5.0, 1.7)), Some((5.0, 1.7)));
        assert!(l.contains(&Vec2::new(5.0, 1.8)).is_none());
        assert!(l.contains(&Vec2::new(-0.1, 0.0)).is_none());
        assert!(l.contains(&Vec2::new(20.1, 0.0)).is_none());
    }

    #[test]
    fn bend_has_no_gap_on_the_outside() {
        let c = Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(10.0, 0.0), Vec2::new(10.0, 10.0)]).unwrap();
        let mut l = straight_lane(10.0, 3.0);
        l.widths = vec![3.0, 3.0, 3.0];
        l.centerline = c;
        // Outer corner region, beyond both segments' extents.
        assert!(l.contains(&Vec2::new(11.0, -1.0)).is_some());
        assert!(l.contains(&Vec2::new(12.0, -2.0)).is_none());
    }

    #[test]
    fn short_first_segment_does_not_reach_behind_the_start() {
        let mut l = straight_lane(10.0, 3.5);
        l.centerline = Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(0.5, 0.0), Vec2::new(10.0, 0.0)]).unwrap();
        l.widths = vec![3.5, 3.5, 3.5];
        assert!(l.contains(&Vec2::new(-1.0, 0.0)).is_none());
        assert!(l.contains(&Vec2::new(0.2, 1.0)).is_some());
    }

    #[test]
    fn width_interpolates() {
        let mut l = straight_lane(10.0, 3.0);
        l.widths = vec![3.0, 4.0];
        assert!((l.width_at(5.0) - 3.5).abs() < 1e-12);
    }

    #[test]
    fn mark_rules() {
        assert!(MarkType::Broken.allows_change());
        assert!(!MarkType::Solid.allows_change());
        assert!(!MarkType::SolidBroken.allows_change());
        assert!(MarkType::BrokenSolid.allows_change());
        assert!(!MarkType::None.is_painted());
    }
}
