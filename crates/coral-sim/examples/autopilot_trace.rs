//! Replays one autopilot episode in the autopilot test's traffic and prints
//! its last steps with the road users near the ego: how a failure of
//! `tests/autopilot.rs` is analysed.
//!
//! `cargo run -p coral-sim --release --example autopilot_trace -- <town> <seed> [steps]`
//! where <town> is a built-in preset or a path to an .xodr file; with
//! TRACE_ROUTE set it first prints the route's waypoints (lane, option).

use std::sync::Arc;

use coral_sim::agents::{autopilot_action, AutopilotParams};
use coral_sim::config::{EnvConfig, Mode};
use coral_sim::env::Env;
use coral_sim::quantities::{Q, NAMES};
use coral_sim::traffic::TrafficConfig;
use coral_sim::world::World;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let town = &args[1];
    let seed: u64 = args[2].parse().unwrap();
    let last: usize = args.get(3).map_or(80, |s| s.parse().unwrap());
    let w = if town.ends_with(".xodr") {
        World::from_xodr(std::path::Path::new(town), &Default::default()).unwrap()
    } else {
        World::town(town, 0).unwrap()
    };
    let traffic = TrafficConfig::benchmark();
    let mut c = EnvConfig { mode: Mode::Eval, traffic, ..Default::default() };
    c.stage.d_min_m = 100.0;
    c.stage.d_max_m = 150.0;
    let mut env = Env::new(Arc::new(w), c).unwrap();
    let spec = env.sample_episode(seed).unwrap();
    let mut obs = vec![0.0f32; env.obs_dim()];
    let mut q = vec![0.0f32; NAMES.len()];
    if std::env::var_os("TRACE_ROUTE").is_some() {
        for w in &spec.route.waypoints {
            let lane = env.world().map.lane(w.lane);
            println!("wp d={:6.1} ({:7.2},{:7.2}) h={:6.3} lane={:?} road={} src={} junction={:?} {:?}",
                     w.distance_m, w.x, w.y, w.heading_rad, w.lane, lane.road_id, lane.source_lane, lane.junction, w.option);
        }
    }
    env.reset(spec, &mut obs).unwrap();
    let p = AutopilotParams::default();
    let mut lines = Vec::new();
    loop {
        let view = env.autopilot_view().unwrap();
        let a = autopilot_action(&view, &p);
        let (s, ahead, zone, light) = (view.s_m, view.agent_ahead, view.zone_wait_m, view.light);
        let done = env.step(a, &mut obs, &mut q).unwrap();
        let st = *env.vehicle().state();
        let mut l = format!(
            "t{:4} s={s:6.1} pos=({:7.2},{:7.2}) yaw={:6.3} v={:5.2} act=({:+.2},{:.2},{:.2}) lat={:+.2} lane_off={:+.2} ahead={ahead:?} zone={zone:?} light={light:?} stuck={}",
            q[Q::EpisodeStep as usize], st.position.x, st.position.y, st.yaw_rad, st.speed_mps,
            a.steer, a.throttle, a.brake, q[Q::LateralDeviation as usize], q[Q::LaneOffset as usize], q[Q::StuckSteps as usize]
        );
        for b in env.traffic().bodies() {
            let d = (b.center - st.position).norm();
            if d < 12.0 {
                l += &format!("\n      {:?} c=({:7.2},{:7.2}) yaw={:6.3} v={:4.2} d={d:4.1}", b.kind, b.center.x, b.center.y, b.yaw_rad, b.speed_mps);
                let mut hits = Vec::new();
                env.world().map.lanes_at(&b.center, &mut hits);
                for h in &hits {
                    let lane = env.world().map.lane(h.lane);
                    l += &format!(" [{:?} {:?} j={:?} t={:+.2}]", h.lane, lane.kind, lane.junction, h.t);
                }
            }
        }
        lines.push(l);
        if let Some(r) = done {
            let start = lines.len().saturating_sub(last);
            for l in &lines[start..] {
                println!("{l}");
            }
            println!("{:?}", env.summary());
            println!("ended {r:?}");
            break;
        }
    }
}
