//! Which criterion ends an episode, given the consecutive-step counters.
//!
//! Goal and collision end an episode in both modes. Training adds the
//! per-stage tolerances of the paper's termination table (and, where a
//! tuned config sets it, a count of red lights run); evaluation uses only
//! its fixed stuck criterion, so it counts red lights without ending on
//! them. The step limit truncates in both. The
//! optional lane-departure and overspeed criteria (off unless configured;
//! the E2E PPO baseline's environment sets them) are part of that
//! environment's definition, so they apply in both modes too; so does the
//! optional stopped criterion (the CuRLA-inspired baseline's).

use crate::config::{EnvConfig, Mode, TerminationReason};

/// Consecutive-step counters after the current step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    pub sidewalk: u32,
    pub off_road: u32,
    pub off_route: u32,
    pub opposite_lane: u32,
    pub stuck: u32,
    /// Red lights run so far in the episode (not consecutive).
    pub red_lights: u32,
    /// Steps taken in the episode.
    pub steps: u32,
}

/// Instantaneous values the optional criteria test, after the current step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Snapshot {
    /// `Q::LaneOffset`, m.
    pub lane_offset_m: f64,
    pub speed_mps: f64,
}

/// The reason the episode ends on this step, if any. Order of precedence:
/// goal, collision, lane departure, overspeed (the immediate criteria), the
/// violation criteria in the table's order, then red lights run, timeout.
pub fn check(cfg: &EnvConfig, goal: bool, collision: bool, c: &Counters, now: &Snapshot) -> Option<TerminationReason> {
    use TerminationReason as R;
    if goal {
        return Some(R::Goal);
    }
    if collision {
        return Some(R::Collision);
    }
    if cfg.lane_departure_m.is_some_and(|m| now.lane_offset_m.abs() > m) {
        return Some(R::LaneDeparture);
    }
    if cfg.overspeed_mps.is_some_and(|v| now.speed_mps > v) {
        return Some(R::Overspeed);
    }
    if cfg.stopped_steps.is_some_and(|n| c.stuck >= n) {
        return Some(R::Stuck);
    }
    let over = |tol: Option<u32>, n: u32| tol.is_some_and(|t| n >= t);
    let violation = match cfg.mode {
        Mode::Eval => (c.stuck >= cfg.eval_stuck_steps).then_some(R::Stuck),
        Mode::Train => {
            let t = &cfg.stage.tolerances;
            [
                (t.sidewalk_steps, c.sidewalk, R::Sidewalk),
                (t.off_road_steps, c.off_road, R::OffRoad),
                (t.off_route_steps, c.off_route, R::OffRoute),
                (t.opposite_lane_steps, c.opposite_lane, R::OppositeLane),
                (t.stuck_steps, c.stuck, R::Stuck),
                (t.red_lights, c.red_lights, R::RedLight),
            ]
            .into_iter()
            .find_map(|(tol, n, r)| over(tol, n).then_some(r))
        }
    };
    violation.or_else(|| (c.steps >= cfg.max_steps).then_some(R::Timeout))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{StageParams, Tolerances};

    /// The paper's stages as `configs/coral.toml` gives them.
    pub(crate) fn paper_stages() -> Vec<StageParams> {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/coral.toml");
        let text = std::fs::read_to_string(path).expect("configs/coral.toml is readable");
        let table: toml::Table = toml::from_str(&text).expect("configs/coral.toml parses");
        table["stage"].clone().try_into().expect("stages match StageParams")
    }

    #[test]
    fn config_holds_the_paper_termination_table() {
        let s = paper_stages();
        assert_eq!(s.len(), 5);
        let row = |f: fn(&Tolerances) -> Option<u32>| s.iter().map(|st| f(&st.tolerances)).collect::<Vec<_>>();
        // Table "Stage-Dependent Termination Tolerances" of the paper.
        assert_eq!(row(|t| t.sidewalk_steps), [None, Some(45), Some(40), Some(22), Some(14)]);
        assert_eq!(row(|t| t.off_road_steps), [Some(150), Some(90), Some(55), Some(28), Some(18)]);
        assert_eq!(row(|t| t.off_route_steps), [None, Some(110), Some(65), Some(35), Some(32)]);
        assert_eq!(row(|t| t.opposite_lane_steps), [Some(120), Some(80), Some(45), Some(22), Some(14)]);
        assert_eq!(row(|t| t.stuck_steps), [None, None, Some(260), Some(190), Some(130)]);
    }

    #[test]
    fn each_stage_ends_exactly_at_its_tolerance() {
        type Field = fn(&mut Counters) -> &mut u32;
        type Tol = fn(&Tolerances) -> Option<u32>;
        let criteria: [(Field, Tol, TerminationReason); 5] = [
            (|c| &mut c.sidewalk, |t| t.sidewalk_steps, TerminationReason::Sidewalk),
            (|c| &mut c.off_road, |t| t.off_road_steps, TerminationReason::OffRoad),
            (|c| &mut c.off_route, |t| t.off_route_steps, TerminationReason::OffRoute),
            (|c| &mut c.opposite_lane, |t| t.opposite_lane_steps, TerminationReason::OppositeLane),
            (|c| &mut c.stuck, |t| t.stuck_steps, TerminationReason::Stuck),
        ];
        for (k, stage) in paper_stages().into_iter().enumerate() {
            let cfg = EnvConfig { stage, ..Default::default() };
            for (field, tol, reason) in criteria {
                let mut c = Counters { steps: 10, ..Default::default() };
                match tol(&cfg.stage.tolerances) {
                    Some(n) => {
                        *field(&mut c) = n - 1;
                        assert_eq!(check(&cfg, false, false, &c, &Snapshot::default()), None, "stage {k} {reason:?} at {}", n - 1);
                        *field(&mut c) = n;
                        assert_eq!(check(&cfg, false, false, &c, &Snapshot::default()), Some(reason), "stage {k} {reason:?} at {n}");
                    }
                    None => {
                        *field(&mut c) = 4999;
                        assert_eq!(check(&cfg, false, false, &c, &Snapshot::default()), None, "stage {k} {reason:?} is inactive");
                    }
                }
            }
        }
    }

    #[test]
    fn precedence_and_timeout() {
        let cfg = EnvConfig::default();
        let c = Counters { steps: 5000, ..Default::default() };
        assert_eq!(check(&cfg, true, true, &c, &Snapshot::default()), Some(TerminationReason::Goal));
        assert_eq!(check(&cfg, false, true, &c, &Snapshot::default()), Some(TerminationReason::Collision));
        assert_eq!(check(&cfg, false, false, &c, &Snapshot::default()), Some(TerminationReason::Timeout));
        let c = Counters { steps: 4999, ..Default::default() };
        assert_eq!(check(&cfg, false, false, &c, &Snapshot::default()), None);
    }

    #[test]
    fn evaluation_uses_fixed_criteria() {
        let mut stage = StageParams::default();
        stage.tolerances.sidewalk_steps = Some(1);
        let cfg = EnvConfig { mode: Mode::Eval, stage, ..Default::default() };
        let mut c = Counters { sidewalk: 100, off_road: 100, stuck: 599, steps: 700, ..Default::default() };
        assert_eq!(check(&cfg, false, false, &c, &Snapshot::default()), None);
        c.stuck = 600;
        assert_eq!(check(&cfg, false, false, &c, &Snapshot::default()), Some(TerminationReason::Stuck));
    }

    #[test]
    fn red_lights_end_a_training_episode_at_the_tolerance_only() {
        use TerminationReason as R;
        let mut stage = StageParams::default();
        stage.tolerances.red_lights = Some(2);
        let train = EnvConfig { stage, ..Default::default() };
        let now = Snapshot::default();
        let at = |cfg: &EnvConfig, n: u32| check(cfg, false, false, &Counters { red_lights: n, steps: 10, ..Default::default() }, &now);
        assert_eq!(at(&train, 1), None);
        assert_eq!(at(&train, 2), Some(R::RedLight));
        // Evaluation counts violations but never ends on them (the paper's protocol).
        let eval = EnvConfig { mode: Mode::Eval, stage, ..Default::default() };
        assert_eq!(at(&eval, 5), None);
        // Off in the paper's stages and by default.
        assert!(paper_stages().iter().all(|s| s.tolerances.red_lights.is_none()));
        assert_eq!(at(&EnvConfig::default(), 5), None);
        // After the table's criteria, before the timeout.
        let c = Counters { off_road: 10_000, red_lights: 2, steps: 10_000, ..Default::default() };
        let mut both = train.clone();
        both.stage.tolerances.off_road_steps = Some(1);
        assert_eq!(check(&both, false, false, &c, &now), Some(R::OffRoad));
        assert_eq!(check(&train, false, false, &c, &now), Some(R::RedLight));
    }

    #[test]
    fn stopped_criterion_ends_as_stuck_in_every_stage_and_mode() {
        for mode in [Mode::Train, Mode::Eval] {
            // Stage 0 has no stuck tolerance; evaluation's is 600 steps.
            let cfg = EnvConfig { mode, stopped_steps: Some(100), ..Default::default() };
            assert_eq!(cfg.stage.tolerances.stuck_steps, None);
            let now = Snapshot::default();
            let c = Counters { stuck: 99, steps: 200, ..Default::default() };
            assert_eq!(check(&cfg, false, false, &c, &now), None, "{mode:?}");
            let c = Counters { stuck: 100, steps: 200, ..Default::default() };
            assert_eq!(check(&cfg, false, false, &c, &now), Some(TerminationReason::Stuck), "{mode:?}");
            assert_eq!(check(&cfg, true, false, &c, &now), Some(TerminationReason::Goal), "{mode:?}: goal first");
            let off = EnvConfig { mode, ..Default::default() };
            assert_eq!(check(&off, false, false, &c, &now), None, "{mode:?}: off by default");
        }
        let e = EnvConfig::from_json(r#"{"stopped_steps": 0}"#).unwrap_err().to_string();
        assert!(e.contains("stopped_steps"), "{e}");
    }

    #[test]
    fn lane_departure_and_overspeed_are_off_by_default() {
        let cfg = EnvConfig::default();
        let c = Counters { steps: 10, ..Default::default() };
        let wild = Snapshot { lane_offset_m: -50.0, speed_mps: 80.0 };
        assert_eq!(check(&cfg, false, false, &c, &wild), None);
    }

    #[test]
    fn lane_departure_and_overspeed_end_strictly_beyond_their_limits_in_both_modes() {
        use TerminationReason as R;
        for mode in [Mode::Train, Mode::Eval] {
            let cfg = EnvConfig { mode, lane_departure_m: Some(3.0), overspeed_mps: Some(10.0), ..Default::default() };
            let c = Counters { steps: 10, ..Default::default() };
            let at = |d: f64, v: f64| check(&cfg, false, false, &c, &Snapshot { lane_offset_m: d, speed_mps: v });
            assert_eq!(at(3.0, 5.0), None, "{mode:?}: at the limit is not beyond it");
            assert_eq!(at(-3.0, 10.0), None, "{mode:?}");
            assert_eq!(at(3.01, 5.0), Some(R::LaneDeparture), "{mode:?}: left");
            assert_eq!(at(-3.01, 5.0), Some(R::LaneDeparture), "{mode:?}: right (the sign does not matter)");
            assert_eq!(at(0.0, 10.01), Some(R::Overspeed), "{mode:?}");
            // Precedence: goal, collision, lane departure, overspeed, then the rest.
            let both = Snapshot { lane_offset_m: 4.0, speed_mps: 11.0 };
            assert_eq!(check(&cfg, true, true, &c, &both), Some(R::Goal));
            assert_eq!(check(&cfg, false, true, &c, &both), Some(R::Collision));
            assert_eq!(check(&cfg, false, false, &c, &both), Some(R::LaneDeparture));
            let stuck = Counters { stuck: 10_000, steps: 10_000, ..Default::default() };
            let fast = Snapshot { lane_offset_m: 0.0, speed_mps: 11.0 };
            assert_eq!(check(&cfg, false, false, &stuck, &fast), Some(R::Overspeed), "{mode:?}: before stuck and timeout");
        }
    }
}
