//! `Lidar::scan` must not allocate in steady state: a counting global
//! allocator (this test binary only) checks it over many scans.

use coral_sim::geom::Vec2;
use coral_sim::lidar::{Lidar, LidarConfig};
use coral_sim::scene::{Obstacle, ObstacleClass, ObstacleShape, Scene};
use coral_sim::traffic::{AgentBody, AgentKind};

mod common;

#[global_allocator]
static GLOBAL: common::Counting = common::Counting;

#[test]
fn scan_does_not_allocate() {
    let mut obstacles = Vec::new();
    for i in 0..40 {
        for j in 0..40 {
            let (x, y) = (i as f64 * 5.0 - 100.0, j as f64 * 5.0 - 100.0);
            obstacles.push(Obstacle {
                shape: if (i + j) % 2 == 0 {
                    ObstacleShape::Circle { center: [x, y], radius_m: 0.3 }
                } else {
                    ObstacleShape::Box { center: [x, y], half_length_m: 1.0, half_width_m: 0.5, yaw_rad: 0.3 }
                },
                height_m: 2.0,
                class: ObstacleClass::Pole,
            });
        }
    }
    let scene = Scene::new(obstacles).unwrap();
    let mut lidar = Lidar::new(LidarConfig::default()).unwrap();
    let mut out = vec![0.0f32; 64];
    // Warm-up: lets the candidate buffer grow to this scene's density.
    for k in 0..50 {
        lidar.scan(&scene, Vec2::new(k as f64 * 0.7 - 20.0, 2.5), k as f64 * 0.1, &mut out).unwrap();
    }
    let mut acc = 0.0f32;
    let allocs = common::fewest_allocations(3, || {
        for k in 0..1000 {
            let p = Vec2::new((k % 50) as f64 * 0.7 - 20.0, 2.5);
            lidar.scan(&scene, p, (k % 50) as f64 * 0.1, &mut out).unwrap();
            acc += out.iter().sum::<f32>();
        }
    });
    assert!(acc > 0.0);
    assert_eq!(allocs, 0, "scan allocated {allocs} times in each of 3 x 1000 scans");

    // With 30 NPC bodies around the sensor.
    let agents: Vec<AgentBody> = (0..30)
        .map(|k| {
            let yaw = k as f64 * 0.7;
            AgentBody {
                kind: AgentKind::Vehicle,
                center: Vec2::new((k % 6) as f64 * 8.0 - 20.0, (k / 6) as f64 * 6.0 - 12.0),
                yaw_rad: yaw,
                dir: Vec2::new(yaw.cos(), yaw.sin()),
                half_length_m: 2.4,
                half_width_m: 1.05,
                height_m: 1.5,
                speed_mps: 0.0,
            }
        })
        .collect();
    let mut with_agents = 0.0f32;
    let allocs = common::fewest_allocations(3, || {
        for k in 0..1000 {
            let p = Vec2::new((k % 50) as f64 * 0.7 - 20.0, 2.5);
            lidar.scan_with_agents(&scene, &agents, p, (k % 50) as f64 * 0.1, &mut out).unwrap();
            with_agents += out.iter().sum::<f32>();
        }
    });
    assert!(with_agents > 0.0);
    assert_eq!(allocs, 0, "scan with agents allocated {allocs} times in each of 3 x 1000 scans");
}
