//! The Intelligent Driver Model (Treiber, Hennecke, Helbing 2000,
//! "Congested traffic states in empirical observations and microscopic
//! simulations", Phys. Rev. E 62, 1805): the longitudinal control of every
//! NPC vehicle.
//!
//! ```text
//! a_IDM = a [ 1 - (v / v0)^delta - (s* / s)^2 ],
//! s*    = s0 + max(0, v T + v dv / (2 sqrt(a b)))
//! ```
//!
//! with `s` the bumper-to-bumper gap to the leader and `dv = v - v_leader`
//! the closing speed. Without a leader the interaction term is dropped.

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};

/// IDM parameters; units in the names.
///
/// The paper's Table I (motorway) uses v0 = 120 km/h, T = 1.6 s, s0 = 2 m,
/// a = 0.73 m/s^2, b = 1.67 m/s^2, delta = 4. We keep its s0 = 2 m and
/// delta = 4 and take the urban values for the rest (T = 1.5 s, a = 1.0
/// m/s^2, b = 1.5 m/s^2, within the city ranges collected in
/// `../shared/REFERENCES.md`), since coral's towns are urban streets with
/// junctions every ~100 m, where the motorway `a` makes starts at green
/// lights sluggish.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IdmParams {
    /// Desired speed v0, m/s; `None`: the speed limit of the lane the NPC is
    /// on (what CARLA's Traffic Manager does by default).
    pub desired_speed_mps: Option<f64>,
    /// Desired time headway T, s.
    pub time_headway_s: f64,
    /// Minimum (jam) gap s0, m.
    pub min_gap_m: f64,
    /// Maximum acceleration a, m/s^2.
    pub max_accel_mps2: f64,
    /// Comfortable deceleration b, m/s^2.
    pub comfort_decel_mps2: f64,
    /// Acceleration exponent delta.
    pub exponent: f64,
}

impl Default for IdmParams {
    fn default() -> Self {
        IdmParams {
            desired_speed_mps: None,
            time_headway_s: 1.5,
            min_gap_m: 2.0,
            max_accel_mps2: 1.0,
            comfort_decel_mps2: 1.5,
            exponent: 4.0,
        }
    }
}

impl IdmParams {
    /// Checks every field; errors name the field (under `traffic.idm.`).
    pub fn validate(&self) -> Result<()> {
        let pos = |f: &str, v: f64| -> Result<()> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(SimError::config(format!("traffic.idm.{f}"), v, "must be finite and > 0"))
            }
        };
        if let Some(v) = self.desired_speed_mps {
            pos("desired_speed_mps", v)?;
        }
        pos("time_headway_s", self.time_headway_s)?;
        pos("max_accel_mps2", self.max_accel_mps2)?;
        pos("comfort_decel_mps2", self.comfort_decel_mps2)?;
        pos("exponent", self.exponent)?;
        if !(self.min_gap_m.is_finite() && self.min_gap_m >= 0.0) {
            return Err(SimError::config("traffic.idm.min_gap_m", self.min_gap_m, "must be finite and >= 0"));
        }
        Ok(())
    }

    /// The IDM acceleration, m/s^2, at speed `v_mps` with desired speed
    /// `v0_mps`, for a leader at bumper-to-bumper gap `gap_m` closing at
    /// `dv_mps` (None: free road). A gap at or below zero gives the
    /// strongest braking the formula can express at a tiny positive gap;
    /// the caller's position guard keeps the gap from closing.
    #[inline]
    pub fn accel(&self, v_mps: f64, v0_mps: f64, leader: Option<(f64, f64)>) -> f64 {
        let interaction = leader.map_or(0.0, |(gap_m, dv_mps)| self.interaction(v_mps, gap_m, dv_mps));
        self.max_accel_mps2 * (self.free_term(v_mps, v0_mps) - interaction)
    }

    /// `1 - (v / v0)^delta` (-1 for a desired speed of zero).
    #[inline]
    pub fn free_term(&self, v_mps: f64, v0_mps: f64) -> f64 {
        if v0_mps <= 0.0 {
            return -1.0;
        }
        let x = v_mps / v0_mps;
        // delta = 4 (the default) without powf: it is the IDM's hot spot.
        let p = if self.exponent == 4.0 {
            let x2 = x * x;
            x2 * x2
        } else {
            x.powf(self.exponent)
        };
        1.0 - p
    }

    /// `(s* / s)^2` for a leader at gap `gap_m` closing at `dv_mps`. The
    /// acceleration towards several leaders is the minimum over them, i.e.
    /// the free term less the largest interaction.
    #[inline]
    pub fn interaction(&self, v_mps: f64, gap_m: f64, dv_mps: f64) -> f64 {
        let s_star = self.min_gap_m
            + (v_mps * self.time_headway_s
                + v_mps * dv_mps / (2.0 * (self.max_accel_mps2 * self.comfort_decel_mps2).sqrt()))
            .max(0.0);
        let r = s_star / gap_m.max(1e-3);
        r * r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_road_matches_the_formula() {
        let p = IdmParams::default();
        // At rest: full acceleration a.
        assert_eq!(p.accel(0.0, 10.0, None), 1.0);
        // At half the desired speed: a (1 - 0.5^4) = 0.9375.
        assert!((p.accel(5.0, 10.0, None) - 0.9375).abs() < 1e-12);
        // At the desired speed: zero; above it: braking.
        assert!(p.accel(10.0, 10.0, None).abs() < 1e-12);
        assert!(p.accel(12.0, 10.0, None) < 0.0);
        // The delta = 4 fast path agrees with powf.
        let q = IdmParams { exponent: 4.000000001, ..p };
        assert!((p.accel(7.3, 11.0, None) - q.accel(7.3, 11.0, None)).abs() < 1e-8);
    }

    #[test]
    fn following_matches_a_hand_computation() {
        let p = IdmParams::default();
        // v = 10, leader 20 m ahead at 8 m/s (dv = 2):
        // s* = 2 + 10*1.5 + 10*2/(2 sqrt(1.5)) = 17 + 8.16497 = 25.16497
        // a = 1 (1 - 1^4 ... with v0 = 14: 1 - (10/14)^4) - (s*/20)^2
        let s_star = 2.0 + 15.0 + 20.0 / (2.0 * 1.5f64.sqrt());
        let want = 1.0 - (10.0f64 / 14.0).powi(4) - (s_star / 20.0).powi(2);
        assert!((p.accel(10.0, 14.0, Some((20.0, 2.0))) - want).abs() < 1e-12);
        // Equilibrium at rest: a stopped car s0 behind a stopped leader stays.
        assert!(p.accel(0.0, 14.0, Some((2.0, 0.0))).abs() < 1e-12);
        // Closer than s0: it would back off (the caller clamps v >= 0).
        assert!(p.accel(0.0, 14.0, Some((1.0, 0.0))) < 0.0);
        // An opening gap (leader faster) asks for less headway than a closing one.
        assert!(p.accel(10.0, 14.0, Some((20.0, -2.0))) > p.accel(10.0, 14.0, Some((20.0, 2.0))));
    }

    #[test]
    fn bad_values_name_the_field() {
        let p = IdmParams { time_headway_s: 0.0, ..Default::default() };
        assert!(p.validate().unwrap_err().to_string().contains("traffic.idm.time_headway_s"));
        let p = IdmParams { desired_speed_mps: Some(f64::NAN), ..Default::default() };
        assert!(p.validate().unwrap_err().to_string().contains("traffic.idm.desired_speed_mps"));
        let p = IdmParams { min_gap_m: -1.0, ..Default::default() };
        assert!(p.validate().unwrap_err().to_string().contains("traffic.idm.min_gap_m"));
        IdmParams::default().validate().unwrap();
    }
}
