//! `Camera::render` must not allocate in steady state: a counting global
//! allocator (this test binary only) checks it over many frames, with and
//! without agents in view.

use coral_sim::camera::{Camera, CameraConfig, SemanticClass};
use coral_sim::geom::{heading_vec, Vec2};
use coral_sim::traffic::{AgentBody, AgentKind, VEHICLE_HEIGHT_M};
use coral_sim::world::World;

mod common;

#[global_allocator]
static GLOBAL: common::Counting = common::Counting;

#[test]
fn render_does_not_allocate() {
    let world = World::town(coral_sim::town::DEFAULT_PRESET, 0).unwrap();
    // Poses on the driving lanes all over the town, looking along them.
    let poses: Vec<(Vec2, f64)> = world
        .map
        .driving_lanes()
        .step_by(7)
        .map(|l| (l.centerline.point_at(0.5 * l.length()), l.centerline.heading_at(0.5 * l.length())))
        .collect();
    assert!(poses.len() > 40);
    world.ground_raster();
    let mut cam = Camera::new(CameraConfig { enabled: true, ..Default::default() }).unwrap();
    let mut frame = vec![0u8; cam.width() * cam.height()];
    // Warm-up: lets the scratch lists grow to this town's density.
    for &(p, yaw) in &poses {
        cam.render(&world, p, yaw, &mut frame).unwrap();
    }
    let mut buildings = 0usize;
    let allocs = common::fewest_allocations(3, || {
        for k in 0..1000 {
            let (p, yaw) = poses[k % poses.len()];
            cam.render(&world, p, yaw, &mut frame).unwrap();
            buildings += frame.iter().filter(|&&c| c == coral_sim::camera::SemanticClass::Building as u8).count();
        }
    });
    assert!(buildings > 0);
    assert_eq!(allocs, 0, "render allocated {allocs} times in each of 3 x 1000 frames");

    // With agents: an NPC 12 m ahead of every pose and one 30 m ahead, so
    // that each frame sees some (and the hit lists grow with them).
    let agents: Vec<AgentBody> = poses
        .iter()
        .flat_map(|&(p, yaw)| {
            [12.0, 30.0].map(|d| AgentBody {
                kind: AgentKind::Vehicle,
                center: p + heading_vec(yaw) * d,
                yaw_rad: yaw,
                dir: heading_vec(yaw),
                half_length_m: 2.4,
                half_width_m: 1.05,
                height_m: VEHICLE_HEIGHT_M,
                speed_mps: 0.0,
            })
        })
        .collect();
    for &(p, yaw) in &poses {
        cam.render_with_agents(&world, &agents, p, yaw, &mut frame).unwrap();
    }
    let mut vehicles = 0usize;
    let allocs = common::fewest_allocations(3, || {
        for k in 0..1000 {
            let (p, yaw) = poses[k % poses.len()];
            cam.render_with_agents(&world, &agents, p, yaw, &mut frame).unwrap();
            vehicles += frame.iter().filter(|&&c| c == SemanticClass::Vehicle as u8).count();
        }
    });
    assert!(vehicles > 0);
    assert_eq!(allocs, 0, "render_with_agents allocated {allocs} times in each of 3 x 1000 frames");
}
