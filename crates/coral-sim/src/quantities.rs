//! Per-step quantities: everything the reward, termination and metrics need,
//! as one row of f32 per env (booleans as 0/1), so that Python computes the
//! stage-aware reward vectorised over a `(n_envs, N_QUANTITIES)` array.

/// Column indices of the quantity row. The order is the column order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(usize)]
pub enum Q {
    /// Vehicle speed, m/s.
    Speed,
    /// Applied (clamped) commands of this step.
    Steer,
    Throttle,
    Brake,
    /// Front-wheel angle after the actuator rate limit, rad.
    SteerAngle,
    /// Longitudinal acceleration over the step, m/s^2.
    Accel,
    /// 1 on the step the footprint touched an obstacle.
    Collision,
    /// Lane markings crossed this step (0, 1, rarely 2).
    LaneInvasions,
    /// 1 while the vehicle centre is on a sidewalk.
    Sidewalk,
    /// 1 while the vehicle centre is off every driving lane and sidewalk.
    OffRoad,
    /// 1 while the vehicle is off route by the adaptive criterion.
    OffRoute,
    /// 1 while the vehicle centre is on an oncoming lane (outside junctions).
    OppositeLane,
    /// Consecutive-step counters of the four violations above and of stuck.
    SidewalkSteps,
    OffRoadSteps,
    OffRouteSteps,
    OppositeLaneSteps,
    StuckSteps,
    /// State of the light governing the route ahead: 0 none, 1 green,
    /// 2 yellow, 3 red.
    LightState,
    /// Route distance to the next light's trigger region, m (0 inside it;
    /// -1 when no light lies ahead).
    LightDistance,
    /// Route distance to the next stop line, m (-1 when none ahead).
    StopLineDistance,
    /// 1 while the light ahead is red and its stop line is within the stop
    /// zone (20 m).
    InStopZone,
    /// 1 on the step a stop line was crossed on red.
    RedViolation,
    /// 1 on the first step a red light was met within the stop zone.
    RedEncounter,
    /// 1 on the step a stop line was crossed on green after its light was
    /// met red within the stop zone (the reward pays its resume bonus only
    /// where the car had also stopped there).
    RedResume,
    /// Remaining route distance d_t, m.
    RouteRemaining,
    /// Progress d_{t-1} - d_t, m.
    Progress,
    /// Initial route distance d0, m.
    RouteInitial,
    /// Lateral deviation from the route, m, left positive.
    LateralDeviation,
    /// Heading error vehicle - route, rad, in (-pi, pi].
    HeadingError,
    /// Cosine alignment between vehicle heading and route direction.
    RouteAlignment,
    /// Angle from the vehicle heading to the next waypoint, rad.
    WaypointAngle,
    /// Route curvature at the vehicle, 1/m, left positive.
    Curvature,
    /// Width of the lane under the route at the vehicle, m.
    LaneWidth,
    /// 1 while the vehicle is inside a junction.
    InJunction,
    /// 1 when the vehicle is within the goal radius of the final waypoint.
    GoalReached,
    /// Signed lateral offset of the vehicle centre from the centreline of the
    /// driving lane it is on (of those under it, the one whose direction best
    /// matches the heading), m, left of that lane's travel direction
    /// positive. Off every driving lane: the offset from the last driving
    /// lane the centre was on (projected onto it, so it keeps growing as the
    /// car leaves the road). Lane-centred, unlike `LateralDeviation`.
    LaneOffset,
    /// Vehicle heading minus that lane's direction at the vehicle, rad, in
    /// (-pi, pi] (about pi on an oncoming lane).
    LaneHeadingError,
    /// What the footprint touched on a collision step: 0 nothing, 1 a static
    /// obstacle, 2 a vehicle (3 will be a pedestrian).
    CollisionKind,
    /// Bumper-to-bumper route distance to the nearest agent ahead on the
    /// ego's route (an agent whose centre is on a lane the route runs
    /// along, ahead of the ego's centre), m; -1 when there is none.
    AgentAheadDistance,
    /// Ego speed minus that agent's speed along the route, m/s (positive:
    /// closing in); 0 when there is none.
    AgentClosingSpeed,
    /// `AgentAheadDistance / AgentClosingSpeed` while closing in, s (0 when
    /// the bodies touch); -1 when not closing or no agent is ahead.
    TimeToCollision,
    /// Steps taken in the current episode (after this step).
    EpisodeStep,
}

pub const N_QUANTITIES: usize = Q::EpisodeStep as usize + 1;

/// Column names, in column order (Python reads these).
pub const NAMES: [&str; N_QUANTITIES] = [
    "speed",
    "steer",
    "throttle",
    "brake",
    "steer_angle",
    "accel",
    "collision",
    "lane_invasions",
    "sidewalk",
    "off_road",
    "off_route",
    "opposite_lane",
    "sidewalk_steps",
    "off_road_steps",
    "off_route_steps",
    "opposite_lane_steps",
    "stuck_steps",
    "light_state",
    "light_distance",
    "stop_line_distance",
    "in_stop_zone",
    "red_violation",
    "red_encounter",
    "red_resume",
    "route_remaining",
    "progress",
    "route_initial",
    "lateral_deviation",
    "heading_error",
    "route_alignment",
    "waypoint_angle",
    "curvature",
    "lane_width",
    "in_junction",
    "goal_reached",
    "lane_offset",
    "lane_heading_error",
    "collision_kind",
    "agent_ahead_distance",
    "agent_closing_speed",
    "time_to_collision",
    "episode_step",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_cover_every_column() {
        assert_eq!(NAMES.len(), N_QUANTITIES);
        assert_eq!(NAMES[Q::Speed as usize], "speed");
        assert_eq!(NAMES[Q::RedViolation as usize], "red_violation");
        assert_eq!(NAMES[Q::LaneOffset as usize], "lane_offset");
        assert_eq!(NAMES[Q::LaneHeadingError as usize], "lane_heading_error");
        assert_eq!(NAMES[Q::CollisionKind as usize], "collision_kind");
        assert_eq!(NAMES[Q::TimeToCollision as usize], "time_to_collision");
        assert_eq!(NAMES[Q::EpisodeStep as usize], "episode_step");
        let mut sorted = NAMES.to_vec();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted.len(), N_QUANTITIES);
    }
}
